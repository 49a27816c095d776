"""Waves: spectral moments vs theory, determinism, encounter frequency, gauge phase lags."""
import numpy as np
import pytest

from roll_forecaster import GAUGES
from roll_forecaster.sim import waves
from roll_forecaster.sim.ship import KCS_MODEL

HS, TP = 0.2215, 2.16
# Stated tolerances: a record of one full repeat period holds each component on its own FFT bin,
# so the generated moments equal the discrete sum (1e-9) and the band integral of eq. (16) to
# the midpoint rule (0.05 %); the band itself reproduces the paper's Table 3 within 0.2 %.
TOL_THEORY = 5e-4
TOL_PAPER = 2e-3


def full_period_record(field, dt=0.01):
    period = field.repeat_period
    n = int(np.ceil(period / dt))
    t = np.arange(n) * (period / n)
    return t, field.elevation_fixed(t)


@pytest.mark.parametrize('heading', [150.0, 120.0, 90.0])
def test_spectral_moments_match_theory(heading):
    field = waves.make_field(HS, TP, heading, KCS_MODEL.speed, n_components=240, seed=7)
    t, zeta = full_period_record(field)
    generated, _, _ = waves.periodogram_moments(t, zeta)
    lo, hi = field.omega[0] - field.d_omega / 2, field.omega[-1] + field.d_omega / 2
    for k in range(3):
        discrete = np.sum(0.5 * field.amplitude ** 2 * field.omega ** k)
        theory = waves.spectral_moment(k, HS, TP, lo, hi)
        assert generated[k] == pytest.approx(discrete, rel=1e-9)
        assert generated[k] == pytest.approx(theory, rel=TOL_THEORY)


def test_band_reproduces_the_papers_table3():
    wp = 2 * np.pi / TP
    lo, hi = waves.BAND[0] * wp, waves.BAND[1] * wp
    for k, paper in enumerate((0.003055, 0.01149, 0.049561)):
        assert waves.spectral_moment(k, HS, TP, lo, hi) == pytest.approx(paper, rel=TOL_PAPER)
    # the whole spectrum: m0 = Hs^2 / 16
    assert waves.spectral_moment(0, HS, TP) == pytest.approx(HS ** 2 / 16, rel=1e-4)


def test_deterministic_by_seed():
    t = np.linspace(0, 20, 2001)
    a = waves.make_field(HS, TP, 120, 2.0, seed=3).elevation(t, 1.0, 2.0)
    b = waves.make_field(HS, TP, 120, 2.0, seed=3).elevation(t, 1.0, 2.0)
    c = waves.make_field(HS, TP, 120, 2.0, seed=4).elevation(t, 1.0, 2.0)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 0.05
    s1 = waves.make_field(HS, TP, 120, 2.0, seed=3, spreading_s=10)
    s2 = waves.make_field(HS, TP, 120, 2.0, seed=3, spreading_s=10)
    np.testing.assert_array_equal(s1.mu, s2.mu)
    assert np.std(s1.mu) > 0.1


def single_component(heading, omega, speed):
    field = waves.make_field(HS, TP, heading, speed, n_components=2, seed=0)
    field.omega = np.array([omega])
    field.amplitude = np.array([0.05])
    field.phase = np.array([0.3])
    field.mu = np.array([np.deg2rad(heading)])
    return field


@pytest.mark.parametrize('heading,faster', [(180.0, True), (150.0, True), (90.0, None),
                                            (30.0, False)])
def test_encounter_frequency(heading, faster):
    omega, speed = 3.0, KCS_MODEL.speed
    field = single_component(heading, omega, speed)
    expected = omega - omega ** 2 / 9.81 * speed * np.cos(np.deg2rad(heading))
    assert field.omega_e[0] == pytest.approx(expected)
    # the frequency a ship-fixed gauge records (FFT peak of a long record) is omega_e
    t = np.arange(0, 400, 0.01)
    z = field.elevation(t, *GAUGES['bow'])[:, 0]
    spectrum = np.abs(np.fft.rfft(z * np.hanning(len(z))))
    measured = 2 * np.pi * np.fft.rfftfreq(len(z), 0.01)[np.argmax(spectrum)]
    assert measured == pytest.approx(abs(expected), abs=2 * np.pi / 400)
    if faster is True:
        assert expected > omega
    elif faster is False:
        assert expected < omega
    else:
        assert expected == pytest.approx(omega)


def phase_lead(field, a, b, t):
    """Phase (rad) by which gauge a leads gauge b for a single-component field."""
    za = field.elevation(t, *GAUGES[a])[:, 0]
    zb = field.elevation(t, *GAUGES[b])[:, 0]
    w = abs(field.omega_e[0])
    basis = np.exp(-1j * w * t)
    return float(np.angle(np.sum(zb * basis.conj()) / np.sum(za * basis.conj())))


def test_gauge_phase_lags_as_theory_predicts():
    t = np.arange(0, 200, 0.01)
    omega = 1.6  # long wave: the lag between gauges is less than half a period
    k = omega ** 2 / 9.81
    beam = single_component(90.0, omega, KCS_MODEL.speed)
    dy = GAUGES['port'][1] - GAUGES['starboard'][1]
    # beam seas from port: the weather-side (port) gauge sees the wave first, by k * dy
    assert phase_lead(beam, 'port', 'starboard', t) == pytest.approx(k * dy, abs=0.01)
    head = single_component(180.0, omega, KCS_MODEL.speed)
    dx = GAUGES['bow'][0] - GAUGES['port'][0]
    # head seas: the bow gauge first, by k * dx (side gauges together)
    assert phase_lead(head, 'bow', 'port', t) == pytest.approx(k * dx, abs=0.01)
    assert phase_lead(head, 'port', 'starboard', t) == pytest.approx(0.0, abs=1e-6)


def test_gauges_with_diffraction_keep_the_order():
    """The simulated gauges (incident + diffracted + radiated waves) lead as the wave travels."""
    from roll_forecaster.sim import hydro, scenarios

    model = hydro.HullModel()
    t = np.arange(0, 120, 0.05)
    k = 1.6 ** 2 / 9.81
    for heading, lead, lag, distance in ((90.0, 1, 2, GAUGES['port'][1] - GAUGES['starboard'][1]),
                                         (180.0, 0, 1, GAUGES['bow'][0])):
        field = single_component(heading, 1.6, KCS_MODEL.speed)
        z = scenarios.gauge_series(model, field, t)
        basis = np.exp(-1j * abs(field.omega_e[0]) * t)
        phase = np.angle(np.sum(z[:, lag] * basis.conj()) / np.sum(z[:, lead] * basis.conj()))
        assert 0.5 * k * distance < phase < 1.5 * k * distance
