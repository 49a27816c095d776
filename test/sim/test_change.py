"""
A sea that changes partway (``simulate --change-at``): the ship turns, the sea builds or eases.

Before the change the run is the steady run of the same seed; after a turn the excitation is
that of the steady run at the new heading, so the roll forgets the old sea and follows the
steady run's; after a ramp the sea holds the new Hs; the knots' weights interpolate linearly,
two at a time; the options are checked and the change is stored with the bag.
"""

import math

import numpy as np
import pytest

from roll_forecaster import simulate
from roll_forecaster.cli import UserError
from roll_forecaster.sim import change, scenarios, waves
from simulated import simulate_in_process

STEADY = ('--duration', 90, '--noise', 'none', '--seed', 7)


def run_of(tmp_path, name, *argv):
    args = simulate.parse_args([*map(str, (*STEADY, *argv)), '--out', str(tmp_path),
                                '--name', name, '--quiet'])
    scenario = scenarios.single_scenario(args)
    return scenario, scenarios.run_scenario(scenario)


@pytest.fixture(scope='module')
def turn(tmp_path_factory):
    """Simulate a turn from 90 to 150 deg at 3 deg/s from 30 s, and steady runs at 90 and 150."""
    out = tmp_path_factory.mktemp('turn')
    return {name: run_of(out, name, *argv) for name, argv in (
        ('turn', ('--heading', 90, '--change-at', 30, '--change-heading', 150)),
        ('steady_090', ('--heading', 90)), ('steady_150', ('--heading', 150)))}


def test_before_the_change_the_run_is_the_steady_one(turn):
    (_, changed), (_, steady) = turn['turn'], turn['steady_090']
    before = changed['imu_t'] < 30.0
    np.testing.assert_allclose(changed['roll'][before], steady['roll'][before], rtol=0,
                               atol=1e-12)
    gauges = changed['gauge_t'] < 30.0
    for name in scenarios.GAUGE_NAMES:
        np.testing.assert_allclose(changed['gauges'][name][gauges],
                                   steady['gauges'][name][gauges], rtol=0, atol=1e-12)


def test_after_a_turn_the_roll_forgets_the_old_sea_and_follows_the_new_heading(turn):
    scenario, changed = turn['turn']
    _, steady = turn['steady_150']
    assert scenario['change']['duration_s'] == pytest.approx(20.0)  # 60 deg at 3 deg/s
    end = change.ending(scenario['change'])
    # The same components at the new heading: the excitation after the turn is the steady
    # run's, and the roll's memory of the old sea decays (it halves about every 10 s here: the
    # slow sway-yaw of the course keeping holds it longest).

    def gap(lo):
        span = (changed['imu_t'] > lo) & (changed['imu_t'] < lo + 10.0)
        rms = np.sqrt(np.mean((changed['roll'][span] - steady['roll'][span]) ** 2))
        return rms / steady['roll'][span].std()
    assert gap(end + 30.0) < 0.05 and gap(end + 30.0) < 0.3 * gap(end)
    late = changed['imu_t'] > end + 30.0
    for name in scenarios.GAUGE_NAMES:
        after = changed['gauge_t'] > end
        np.testing.assert_allclose(changed['gauges'][name][after],
                                   steady['gauges'][name][after], rtol=0, atol=1e-9)
    # The beam sea rolled the ship much more than the quartering one does after the turn.
    early = changed['imu_t'] < 30.0
    assert changed['roll'][early].std() > 2 * changed['roll'][late].std()


def test_a_ramp_of_hs_and_tp_ends_in_the_new_sea(tmp_path):
    args = simulate.parse_args([*map(str, (
        *STEADY, '--heading', 120, '--change-at', 20, '--change-hs', 0.12, '--change-tp', 1.8,
        '--ramp', 30)), '--out', str(tmp_path), '--quiet'])
    scenario = scenarios.single_scenario(args)
    s = scenario

    def field_of(hs, tp, heading, band, components):
        return waves.make_field(hs, tp, heading, s['speed'], n_components=components,
                                seed=s['seed'], band=band)
    sea = change.make_sea(field_of, scenario)
    assert len(sea.knots) == change.SEA_KNOTS + 1 and sea.duration == 30.0
    for knot, (hs, tp) in ((sea.knots[0], (s['hs'], s['tp'])), (sea.knots[-1], (0.12, 1.8))):
        # Zeroth moment of the knot's components: Hs^2 / 16 (the band holds both spectra).
        assert 4 * math.sqrt(np.sum(knot.amplitude ** 2) / 2) == pytest.approx(hs, rel=0.03)
        assert knot.omega[np.argmax(knot.amplitude)] == pytest.approx(2 * np.pi / tp, rel=0.02)
    run = scenarios.run_scenario(scenario)
    bow = run['gauges']['bow']
    before, after = run['gauge_t'] < 20.0, run['gauge_t'] > 55.0
    assert bow[after].std() / bow[before].std() == pytest.approx(0.12 / s['hs'], rel=0.25)


def test_the_sea_after_a_ramp_from_the_start_is_the_changed_runs_wave_train(tmp_path):
    """``--change-from-start``: after the ramp the changed run's waves are its waves."""
    ramp = ('--heading', 120, '--change-at', 20, '--change-hs', 0.12, '--change-tp', 1.8,
            '--ramp', 20)
    scenario, changed = run_of(tmp_path, 'ease', *ramp)
    reference, start = run_of(tmp_path, 'from_start', *ramp, '--change-from-start')
    _, plain = run_of(tmp_path, 'steady', '--heading', 120, '--hs', 0.12, '--tp', 1.8)
    assert reference['change']['from_start'] and 'from_start' not in scenario['change']
    # labelled with the sea in force (what a training set or a heading calibration reads)
    assert (reference['hs'], reference['tp'], reference['heading_deg']) == (0.12, 1.8, 120.0)
    assert reference['components'] == scenario['components']
    after = changed['gauge_t'] > 40.0
    for name in scenarios.GAUGE_NAMES:
        np.testing.assert_allclose(changed['gauges'][name][after], start['gauges'][name][after],
                                   rtol=0, atol=1e-9)
    # the plain steady run of the new Hs and Tp draws other components: another wave train
    bow = plain['gauges']['bow'][after] - changed['gauges']['bow'][after]
    assert np.sqrt(np.mean(bow ** 2)) > 0.5 * changed['gauges']['bow'][after].std()
    late = changed['imu_t'] > 70.0  # the roll's memory of the rougher sea decays (30 s on)

    def gap(run):
        return np.sqrt(np.mean((changed['roll'][late] - run['roll'][late]) ** 2))
    assert gap(start) < 0.1 * start['roll'][late].std() < 0.2 * gap(plain)


def test_the_knots_weights_interpolate_two_at_a_time():
    knots = [waves.make_field(0.2, 2.0, 90.0 + 10 * j, 0.0, n_components=16, seed=1)
             for j in range(7)]
    sea = change.ChangingSea(knots, at=10.0, duration=20.0)
    t = np.linspace(0.0, 40.0, 4001)
    weights = sea.weights(t)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-12)
    assert ((weights > 0).sum(axis=1) <= 2).all()
    assert (weights[t < 10.0, 0] == 1).all() and (weights[t > 30.0, -1] == 1).all()
    heading = weights @ np.array([90.0 + 10 * j for j in range(7)])
    inside = (t >= 10) & (t <= 30)
    np.testing.assert_allclose(heading[inside], 90.0 + 3.0 * (t[inside] - 10.0), atol=1e-9)
    # Knots that are one sea give that sea, whatever the weights (the supports' even steps).
    same = change.ChangingSea([knots[0]] * 4, at=0.37, duration=1.3)
    stages = np.arange(401) * 0.005 - 0.5

    def inputs(field, times):
        return waves.synthesize(times, field.omega_e, field.complex_amplitudes())
    np.testing.assert_allclose(same.combine(stages, inputs, even=True), inputs(knots[0], stages),
                               rtol=0, atol=1e-12)


def test_the_change_is_stored_with_the_bag_and_its_hardware_streams_follow_it(tmp_path):
    scenario, run, bag = simulate_in_process(
        tmp_path, '--heading', 120, '--seed', 5, '--quiet', '--duration', 40, '--change-at', 10,
        '--change-heading', 150, '--turn-rate', 6, '--imu-rate', 10.8, '--jitter', 0.1,
        '--imu-only', '--name', 'turn')
    stored = bag.scenario['change']
    assert stored == scenario['change']
    assert stored['from']['heading_deg'] == 120.0 and stored['to']['heading_deg'] == 150.0
    assert stored['duration_s'] == pytest.approx(5.0) and stored['knots'] == 3
    stamps, _ = bag.channels['roll']
    assert np.all(np.diff(stamps) > 0) and 'wave_bow' not in bag.channels


@pytest.mark.parametrize('argv, message', [
    (('--change-heading', 150), 'need --change-at'),
    (('--change-from-start',), 'need --change-at'),
    (('--change-at', 10), 'nothing changes'),
    (('--change-at', -1, '--change-heading', 150), 'non-negative'),
    (('--change-at', 10, '--change-heading', 150, '--turn-rate', 0), 'positive'),
    (('--change-at', 10, '--change-heading', 200), '0..180'),
    (('--change-at', 10, '--change-hs', -0.1), 'positive'),
    (('--change-at', 10, '--change-heading', 150, '--validate'), 'steady sea'),
    (('--change-at', 10, '--change-heading', 150, '--preset', 'paper'), 'single scenario'),
])
def test_bad_change_options_end_with_one_line(tmp_path, argv, message):
    with pytest.raises(UserError, match=message):
        simulate.parse_args([*map(str, ('--heading', 120, *argv)), '--out', str(tmp_path)])


def test_a_steady_run_is_what_it_was():
    """Without a change the sea is the one field of make_field, as before."""
    args = simulate.parse_args(['--heading', '120', '--out', '/tmp/unused', '--seed', '3'])
    scenario = scenarios.single_scenario(args)
    assert 'change' not in scenario
    s = scenario

    def field_of(hs, tp, heading, band, components):
        return waves.make_field(hs, tp, heading, s['speed'], n_components=components,
                                seed=s['seed'], band=band)
    sea = change.make_sea(field_of, scenario)
    plain = waves.make_field(s['hs'], s['tp'], 120.0, s['speed'], n_components=s['components'],
                             seed=3)
    assert np.array_equal(sea.omega, plain.omega) and np.array_equal(sea.phase, plain.phase)
