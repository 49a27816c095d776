"""Hull, hydrodynamics and the time-domain motions: checks against theory, not snapshots."""
import numpy as np
import pytest

from roll_forecaster.sim import hull, hydro, motion, restoring, validation, waves
from roll_forecaster.sim.hydro import ROLL
from roll_forecaster.sim.ship import KCS_MODEL


@pytest.fixture(scope='module')
def model():
    return hydro.HullModel(kg=0.25)


def test_hull_matches_table1():
    h = hull.kcs_like().hydrostatics()
    assert h['volume'] == pytest.approx(KCS_MODEL.displacement, rel=1e-5)
    assert h['cb'] == pytest.approx(0.6505, abs=5e-4)
    assert h['lcb_from_aft'] == pytest.approx(KCS_MODEL.lcg_from_aft, abs=1e-4)


def test_section_integrals_are_exact_for_a_box():
    # a 1 m x 0.5 m box section (z from -0.5 to +0.5), G at the waterline, heeled 10 deg
    y = np.array([0.5, 0.5, -0.5, -0.5])
    z = np.array([-0.5, 0.5, 0.5, -0.5])
    area, moment = restoring.clipped_section_integrals(y, z, 0.0, np.array([0.0]),
                                                       np.deg2rad([0.0, 10.0]))
    assert area[0, 0] == pytest.approx(0.5)
    assert moment[0, 0] == pytest.approx(0.0, abs=1e-12)
    # wall-sided formula: GZ = sin(phi) (KB + BM - KG + BM tan^2(phi) / 2), here per unit length
    phi = np.deg2rad(10.0)
    bm = 1.0 / 12.0 / 0.5
    gz = np.sin(phi) * (-0.25 + bm + bm * np.tan(phi) ** 2 / 2)
    assert -moment[0, 1] / area[0, 1] == pytest.approx(gz, rel=1e-9)


def test_gz_slope_is_gm(model):
    phi = np.deg2rad(1.0)
    gz = model.strips.calm_gz([phi])[0]
    assert gz / np.sin(phi) == pytest.approx(model.gm, rel=0.02)


def test_memory_kernel_reproduces_the_added_mass(model):
    a = model.added_mass_from_kernel(0.01)
    sel = (model.omega > 1.0) & (model.omega < 9.0)
    np.testing.assert_allclose(a[sel, ROLL, ROLL], model.added_mass[sel, ROLL, ROLL], rtol=0.02)
    # heave: the 2k-panel BEM has a residual irregular-frequency wobble near 7 rad/s
    low = (model.omega > 1.0) & (model.omega < 6.0)
    np.testing.assert_allclose(a[low, 1, 1], model.added_mass[low, 1, 1], rtol=0.03)


def test_roll_decay_period_and_damping(model):
    _, roll, period, decay = validation.roll_decay(model, 10.0, duration=30.0)
    assert period == pytest.approx(model.linear_roll_period(), rel=0.05)
    zetas = [z for _, z in decay]
    assert 0.005 < np.mean(zetas) < 0.08
    assert abs(roll[-1]) < 10.0


def test_deterministic_and_dt_converged(model):
    field = waves.make_field(0.2215, 2.16, 120.0, KCS_MODEL.speed, n_components=240, seed=5)
    opts = motion.MotionOptions(dt=0.01, warmup=10.0)
    a = motion.simulate_motion(model, field, 20.0, options=opts)
    b = motion.simulate_motion(model, field, 20.0, options=opts)
    np.testing.assert_array_equal(a.q, b.q)
    fine = motion.simulate_motion(model, field, 20.0,
                                  options=motion.MotionOptions(dt=0.005, warmup=10.0))
    rel = np.sqrt(np.mean((fine.roll[::2] - a.roll) ** 2)) / np.std(fine.roll)
    assert rel < 0.02


def test_roll_spectrum_peaks_where_the_transfer_function_says(model):
    """Small waves (linear regime), beam seas: the simulated roll peak = the linear RAO peak."""
    hs, tp, heading, speed = 0.05, 2.16, 90.0, KCS_MODEL.speed
    field = waves.make_field(hs, tp, heading, speed, n_components=800, seed=11)
    result = motion.simulate_motion(model, field, 300.0)
    om, spec = validation.welch(result.roll, 0.01, seg_seconds=60.0)
    grid = np.linspace(0.05, 8.0, 800)
    linear = validation.linear_roll_spectrum(model, hs, tp, heading, speed, grid,
                                             amplitude=np.std(result.roll) * np.sqrt(2))
    predicted = grid[np.argmax(linear)]
    measured = om[np.argmax(spec)]
    assert measured == pytest.approx(predicted, abs=0.12)
    # and the variance agrees with the linear prediction within 30 %
    assert np.var(result.roll) == pytest.approx(np.sum(linear * np.gradient(grid)), rel=0.3)


def test_roll_excitation_calibration_is_labelled_and_only_in_bow_seas(model):
    # the labelled calibration: 1 up to 120 deg, the table's gain at 150 deg, the BEM bare without
    w = np.array([2.2, 3.0])
    for heading, gain in ((90.0, 1.0), (120.0, 1.0), (150.0, hydro.ROLL_EXCITATION_GAIN[2][1]),
                          (210.0, hydro.ROLL_EXCITATION_GAIN[2][1]), (30.0, 1.0)):
        mu = np.full(2, np.deg2rad(heading))
        bare = model.excitation_transfer(w, mu, calibrated=False)
        calibrated = model.excitation_transfer(w, mu)
        np.testing.assert_allclose(calibrated[:, ROLL], gain * bare[:, ROLL])
        np.testing.assert_allclose(np.delete(calibrated, ROLL, 1), np.delete(bare, ROLL, 1))


def test_default_loading_gives_the_papers_roll_period():
    # paper: roll period "around 11 s" at full scale (1.96 s at 1:31.599)
    period = hydro.HullModel().linear_roll_period()
    assert period * np.sqrt(31.599) == pytest.approx(11.0, abs=0.4)


def test_fig7_check_passes_on_the_median():
    spread = [(s, -0.5 * w, 0.5 * w) for s, w in enumerate((10.0, 18.0, 30.0))]
    check = validation.fig7_check(150.0, spread)
    assert check['median'] == pytest.approx(1.0) and check['passed']
    assert not validation.fig7_check(150.0, spread[:1])['passed']
    assert validation.fig7_check(135.0, spread) is None
