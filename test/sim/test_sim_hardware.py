"""
Hardware-like simulated streams (``simulate`` with rates, jitter, dropouts, gyro noise, channels).

Property checks on the bag written: the rates asked for (median spacing), jitter within its
bound with strictly increasing stamps, no sample inside a dropout, left-out channels absent,
values that are the truth at the jittered instants, roll_rate read back as the simulator's
angular velocity x, and sensor noise of about the stated standard deviation.
"""

from mcap_reader import mcap_messages
import numpy as np
import pytest

from roll_forecaster import simulate
from roll_forecaster.cli import UserError
from roll_forecaster.data.dataset import load_series
from roll_forecaster.sim import scenarios, timing
import simulated

COMMON = ('--heading', 120, '--seed', 5, '--quiet')
# IMU just above the 10 Hz grid, a bow gauge below it, the port gauge above; starboard left out
HARDWARE = ('--duration', 40, '--imu-rate', 10.8, '--gauge-rate', 20, '--gauge-rates', 'bow=5',
            '--channels', 'roll,wave_bow,wave_port', '--jitter', 0.3, '--dropout', '5:1',
            '--dropout', '12:0.5:wave_port', '--noise-roll-deg', 0.5, '--noise-roll-bias-deg', 0,
            '--noise-gyro-dps', 0.2)
# the IMU alone at 200 Hz, Gaussian jitter, no gyro noise
IMU_ONLY = ('--duration', 10, '--imu-rate', 200, '--noise-roll-deg', 0.3,
            '--noise-roll-bias-deg', 0)
IMU_ONLY_HARDWARE = (*IMU_ONLY, '--imu-only', '--jitter', 0.1, '--jitter-dist', 'gauss')


def simulate_in_process(out, *argv):
    """Run ``simulate`` on one scenario of ``COMMON`` and ``argv`` (``simulated``)."""
    return simulated.simulate_in_process(out, *argv, common=COMMON)


@pytest.fixture(scope='module')
def hardware(tmp_path_factory):
    return simulate_in_process(tmp_path_factory.mktemp('hw'), *HARDWARE, '--name', 'hw')


@pytest.fixture(scope='module')
def imu_only(tmp_path_factory):
    out = tmp_path_factory.mktemp('imu')
    return (*simulate_in_process(out, *IMU_ONLY_HARDWARE, '--name', 'imu'), out)


def relative_stamps(bag, channel):
    stamps, values = bag.channels[channel]
    return stamps - bag.scenario['stamp_origin'], values


def test_the_scenario_says_how_the_bag_was_made(hardware):
    scenario, _, bag = hardware
    hw = bag.scenario['hardware']
    assert hw == scenario['hardware']
    assert hw['rates_hz'] == {'roll': 10.8, 'wave_bow': 5.0, 'wave_port': 20.0}
    assert hw['channels'] == ['roll', 'wave_bow', 'wave_port']
    assert hw['jitter_fraction'] == 0.3 and hw['jitter_distribution'] == 'uniform'
    assert hw['dropouts'] == [{'start_s': 5.0, 'duration_s': 1.0, 'channel': 'all'},
                              {'start_s': 12.0, 'duration_s': 0.5, 'channel': 'wave_port'}]
    assert hw['gyro_white_dps'] == 0.2 and '0.2 deg/s' in hw['angular_velocity']


def test_rates_are_the_requested_ones(hardware, imu_only):
    _, _, bag = hardware
    for channel, rate in (('roll', 10.8), ('wave_bow', 5.0), ('wave_port', 20.0)):
        t, _ = relative_stamps(bag, channel)
        assert np.median(np.diff(t)) == pytest.approx(1.0 / rate, rel=0.02), channel
        assert len(t) == pytest.approx(40 * rate, rel=0.06), channel
    t, _ = relative_stamps(imu_only[2], 'roll')
    assert np.median(np.diff(t)) == pytest.approx(1.0 / 200, rel=0.02)


@pytest.mark.parametrize('which', ['hardware', 'imu_only'])
def test_jitter_within_bounds_and_stamps_increase(which, request):
    scenario, _, bag = request.getfixturevalue(which)[:3]
    hw = scenario['hardware']
    for channel in hw['channels']:
        t, _ = relative_stamps(bag, channel)
        rate = hw['rates_hz'][channel]
        offset = t - np.round(t * rate) / rate
        bound = hw['jitter_fraction'] / rate
        assert np.all(np.diff(t) > 0), channel
        assert np.all(np.abs(offset) <= bound + 1e-6), channel
        assert np.all((t >= -1e-6) & (t <= scenario['duration'] + 1e-6))
        # the jitter is there, with the spread of its distribution
        spread = bound / np.sqrt(3) if hw['jitter_distribution'] == 'uniform' else bound / 2
        assert np.std(offset) == pytest.approx(spread, rel=0.25), channel


def test_no_samples_inside_dropouts(hardware):
    _, _, bag = hardware
    for channel in ('roll', 'wave_bow', 'wave_port', 'roll_rate'):
        t, _ = relative_stamps(bag, channel)
        assert not np.any((t >= 5.0) & (t <= 6.0)), channel
        assert np.any((t > 6.0) & (t < 7.0)), channel
    t, _ = relative_stamps(bag, 'wave_port')
    assert not np.any((t >= 12.0) & (t <= 12.5))
    for channel in ('roll', 'wave_bow'):  # the port gauge's dropout leaves the others alone
        t, _ = relative_stamps(bag, channel)
        assert np.any((t >= 12.0) & (t <= 12.5)), channel


def test_left_out_channels_are_absent(hardware, imu_only):
    _, _, bag = hardware
    assert list(bag.channels) == ['roll', 'wave_bow', 'wave_port', 'roll_rate']
    topics = {topic for _, topic, _, _ in mcap_messages(bag.path)}
    assert topics == {'/imu', '/wave_height/bow', '/wave_height/port'}
    _, _, bag, _ = imu_only
    assert list(bag.channels) == ['roll', 'roll_rate']
    assert {topic for _, topic, _, _ in mcap_messages(bag.path)} == {'/imu'}
    assert 'noise-free' in bag.scenario['hardware']['angular_velocity']


def test_values_are_the_truth_at_the_jittered_instants(hardware):
    _, run, bag = hardware
    streams = run['streams']
    for name in ('bow', 'port'):
        gauge = streams['gauges'][name]
        t, z = relative_stamps(bag, f'wave_{name}')
        np.testing.assert_allclose(t, gauge['t'], atol=1e-6)
        np.testing.assert_array_equal(z, gauge['z_sensor'])
        exact = scenarios.gauge_series(run['model'], run['field'], gauge['t'])
        np.testing.assert_allclose(gauge['z'], exact[:, scenarios.GAUGE_NAMES.index(name)],
                                   atol=1e-12)
    imu = streams['imu']
    motion = run['motion']
    at_stamp = np.interp(imu['t'], motion.t, motion.roll)  # linear from the 0.01 s step
    np.testing.assert_allclose(imu['roll'], at_stamp, atol=1e-4)
    nominal = np.round(imu['t'] * 10.8) / 10.8
    assert np.max(np.abs(imu['roll'] - np.interp(nominal, motion.t, motion.roll))) > 0.01
    rate = np.interp(imu['t'], motion.t, motion.angular_velocity_body()[:, 0])
    np.testing.assert_allclose(imu['angular_velocity'][:, 0], rate, atol=1e-3)


def test_roll_rate_is_the_simulators_angular_velocity_x(imu_only):
    _, run, bag, _ = imu_only
    imu = run['streams']['imu']
    t, rate = relative_stamps(bag, 'roll_rate')
    np.testing.assert_allclose(t, imu['t'], atol=1e-6)
    np.testing.assert_array_equal(rate, imu['angular_velocity'][:, 0])  # no gyro noise
    np.testing.assert_array_equal(imu['angular_velocity_sensor'], imu['angular_velocity'])
    np.testing.assert_array_equal(bag.channels['roll'][0], bag.channels['roll_rate'][0])


def test_noisy_imu_differs_from_truth_by_the_stated_std(hardware, imu_only):
    _, run, bag, _ = imu_only
    error = bag.channels['roll'][1] - run['streams']['imu']['roll']
    assert np.std(error) == pytest.approx(np.deg2rad(0.3), rel=0.1)
    assert abs(np.mean(error)) < np.deg2rad(0.3) / 10
    _, run, bag = hardware
    imu = run['streams']['imu']
    error = bag.channels['roll'][1] - imu['roll']
    assert np.std(error) == pytest.approx(np.deg2rad(0.5), rel=0.15)
    gyro = bag.channels['roll_rate'][1] - imu['angular_velocity'][:, 0]
    assert np.std(gyro) == pytest.approx(np.deg2rad(0.2), rel=0.15)
    gauge = bag.channels['wave_bow'][1] - run['streams']['gauges']['bow']['z']
    np.testing.assert_array_equal(gauge, 0.0)  # no gauge noise asked for


def test_gyro_variance_is_in_the_covariance(hardware):
    _, _, bag = hardware
    imu = [m for _, topic, _, m in mcap_messages(bag.path) if topic == '/imu']
    covariance = np.array(imu[0].angular_velocity_covariance)
    assert covariance[[0, 4, 8]] == pytest.approx([np.deg2rad(0.2) ** 2] * 3)
    assert imu[0].orientation_covariance[0] == pytest.approx(np.deg2rad(0.5) ** 2)


def test_grid_arrays_are_those_of_the_plain_run(imu_only, tmp_path):
    scenario, _, _, out = imu_only
    plain, _, _ = simulate_in_process(tmp_path, *IMU_ONLY, '--name', 'imu')
    assert 'hardware' not in plain
    for sub in ('', 'truth/'):
        a = load_series(out / f'{sub}imu.npz')
        b = load_series(tmp_path / f'{sub}imu.npz')
        assert a.channels == b.channels and len(a.channels) == 4
        np.testing.assert_array_equal(a.time, b.time)
        np.testing.assert_array_equal(a.values, b.values)
        assert a.scenario['hardware'] == scenario['hardware']


@pytest.mark.parametrize('rate,jitter,distribution', [
    (10.8, 0.5, 'uniform'), (5.0, 0.5, 'gauss'), (200.0, 0.08, 'uniform'), (33.0, 0.0, 'gauss')])
def test_instants_are_increasing_bounded_and_inside_the_record(rate, jitter, distribution):
    rng = np.random.default_rng(7)
    t = timing.instants(rate, 60.0, jitter, distribution, rng)
    nominal = np.arange(len(t)) * (1.0 / rate)  # k times the interval, as the nominal streams
    assert len(t) == int(60.0 * rate + 1e-9) + 1
    assert np.all(np.diff(t) >= timing.MIN_SPACING)
    assert np.all(np.abs(t - nominal) <= jitter / rate + 2 * timing.MIN_SPACING)
    assert t[0] >= 0.0 and t[-1] <= 60.0
    if jitter == 0:
        np.testing.assert_array_equal(t, nominal)


def test_keep_apart_only_moves_what_it_must():
    t = np.array([0.0, 1.0, 1.0, 1.0000001, 3.0])
    kept = timing.keep_apart(t, 1e-6)
    assert np.all(np.diff(kept) >= 1e-6 - 1e-15)
    assert kept[0] == 0.0 and kept[1] == 1.0 and kept[-1] == 3.0
    free = np.array([0.0, 0.5, 1.0])
    assert timing.keep_apart(free) is free


@pytest.mark.parametrize('args,needle', [
    (['--jitter', '0.6'], 'jitter'),
    (['--jitter', '-0.1'], 'jitter'),
    (['--dropout', '5'], 'dropout'),
    (['--dropout', '5:-1'], 'DURATION'),
    (['--dropout', 'x:1'], 'START'),
    (['--dropout', '5:1:wave_aft'], 'CHANNEL'),
    (['--gauge-rates', 'aft=5'], 'gauge-rates'),
    (['--gauge-rates', 'bow=0'], 'gauge-rates'),
    (['--gauge-rates', 'bow=5,bow=6'], 'twice'),
    (['--channels', 'wave_bow'], 'channels'),
    (['--channels', 'roll,wave_aft'], 'channels'),
    (['--imu-only', '--channels', 'roll,wave_bow'], 'imu-only'),
    (['--noise-gyro-dps', '-1'], 'gyro'),
    (['--preset', 'paper', '--jitter', '0.1'], 'single scenario'),
])
def test_bad_hardware_options_are_one_line_errors(args, needle, tmp_path):
    with pytest.raises(UserError, match=needle) as error:
        simulate.parse_args([*args, '--out', str(tmp_path)])
    assert '\n' not in str(error.value)


def test_without_the_options_there_is_no_hardware_entry(tmp_path):
    args = simulate.parse_args(['--out', str(tmp_path)])
    assert args.hardware is None
    assert 'hardware' not in scenarios.single_scenario(args)
    assert timing.from_args(simulate.parse_args(['--imu-only', '--out', str(tmp_path)]))
