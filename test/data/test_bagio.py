"""Bags: written with rosbags, read back with rosbags and independently with the mcap library."""
import pathlib

from mcap_reader import mcap_messages
import numpy as np
import pytest

from roll_forecaster import GAUGES
from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio

REPO = pathlib.Path(__file__).resolve().parents[2]
SHIPPED = [REPO / 'bags' / f'paper_{h}' for h in ('150', '120', '090')]


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('bags') / 'b'
    imu_t = np.arange(0, 10, 0.01)
    roll = 0.3 * np.sin(2.9 * imu_t)
    pitch = 0.05 * np.cos(3.1 * imu_t)
    gauge_t = np.arange(0, 10, 0.05)
    gauges = {g: (gauge_t, 0.1 * np.sin(gauge_t + i)) for i, g in enumerate(GAUGES)}
    omega = np.column_stack([2.9 * 0.3 * np.cos(2.9 * imu_t), np.zeros_like(imu_t),
                             np.zeros_like(imu_t)])
    scenario = bagio.write_bag(path, imu_t, roll, pitch, gauges,
                               {'heading_deg': 90.0, 'seed': 3, 'generator': 'test'},
                               angular_velocity=omega)
    return path, imu_t, roll, pitch, gauges, scenario


def test_rosbags_roundtrip(bag):
    path, imu_t, roll, _, gauges, scenario = bag
    series = bagio.read_bag(path)
    assert list(series.channels) == ['roll', 'wave_bow', 'wave_port', 'wave_starboard',
                                     'roll_rate']
    t, r = series.channels['roll']
    assert len(t) == len(imu_t)
    np.testing.assert_allclose(t - scenario['stamp_origin'], imu_t, atol=1e-6)
    np.testing.assert_allclose(r, roll, atol=1e-12)
    rate_t, rate = series.channels['roll_rate']  # angular_velocity.x, given: covariance 0
    np.testing.assert_array_equal(rate_t, t)
    np.testing.assert_array_equal(rate, 2.9 * 0.3 * np.cos(2.9 * imu_t))
    for g in GAUGES:
        gt, gz = series.channels[f'wave_{g}']
        np.testing.assert_allclose(gz, gauges[g][1])
        assert np.all(np.diff(gt) > 0)
    assert series.scenario['heading_deg'] == 90.0 and series.scenario['seed'] == 3
    assert series.scenario['stamp_origin'] == bagio.STAMP_ORIGIN


def test_mcap_library_reads_types_counts_and_stamps(bag):
    path, imu_t, roll, pitch, gauges, scenario = bag
    messages = mcap_messages(path)
    by_topic = {}
    for schema, topic, log_time, msg in messages:
        by_topic.setdefault(topic, []).append((schema, log_time, msg))
    assert sorted(by_topic) == ['/imu', '/wave_height/bow', '/wave_height/port',
                                '/wave_height/starboard']
    assert len(by_topic['/imu']) == len(imu_t)
    for g in GAUGES:
        entries = by_topic[f'/wave_height/{g}']
        assert len(entries) == len(gauges[g][0])
        assert {e[0] for e in entries} == {'geometry_msgs/msg/PointStamped'}
        x, y = GAUGES[g]
        point = entries[0][2].point
        assert point.x == pytest.approx(x) and point.y == pytest.approx(y)
        assert entries[0][2].header.frame_id == 'base_link'
    imu = by_topic['/imu']
    assert {e[0] for e in imu} == {'sensor_msgs/msg/Imu'}
    stamps = np.array([m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for _, _, m in imu])
    log_times = np.array([log for _, log, _ in imu])
    np.testing.assert_array_equal(stamps, log_times)  # log time = header stamp
    assert np.all(np.diff(stamps) > 0)
    assert np.all(np.diff([log for _, _, log, _ in messages]) >= 0)  # file in time order
    q = [(m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w) for _, _, m in imu]
    x, y, z, w = np.array(q).T
    np.testing.assert_allclose(bagio.roll_from_quaternion(x, y, z, w), roll, atol=1e-12)
    # intrinsic Z-Y-X pitch and zero yaw
    np.testing.assert_allclose(np.arcsin(np.clip(2 * (w * y - z * x), -1, 1)), pitch, atol=1e-12)
    np.testing.assert_allclose(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)), 0.0,
                               atol=1e-12)
    # angular velocity given: covariance known; linear acceleration not given: REP-145 -1
    assert imu[0][2].angular_velocity_covariance[0] == 0.0
    assert imu[0][2].linear_acceleration_covariance[0] == -1.0


def test_without_angular_velocity_rep145_minus_one_and_no_roll_rate(tmp_path):
    imu_t = np.arange(0, 2, 0.01)
    path = tmp_path / 'no_omega'
    bagio.write_bag(path, imu_t, 0.1 * np.sin(imu_t), None, {}, {})
    (first,) = {m.angular_velocity_covariance[0] for _, _, _, m in mcap_messages(path)}
    assert first == -1.0  # REP-145: not provided
    assert list(bagio.read_bag(path).channels) == ['roll']


def test_angular_velocity_variance_on_the_covariance_diagonal(tmp_path):
    imu_t = np.arange(0, 1, 0.1)
    omega = np.column_stack([np.sin(imu_t), np.zeros_like(imu_t), np.zeros_like(imu_t)])
    bagio.write_bag(tmp_path / 'v', imu_t, 0 * imu_t, None, {}, {}, angular_velocity=omega,
                    angular_velocity_variance=4e-6)
    covariance = mcap_messages(tmp_path / 'v')[0][3].angular_velocity_covariance
    np.testing.assert_array_equal(covariance, np.diag([4e-6] * 3).ravel())
    t, rate = bagio.read_bag(tmp_path / 'v').channels['roll_rate']
    np.testing.assert_array_equal(rate, omega[:, 0])


def test_scenario_in_metadata(bag):
    import yaml
    path = bag[0]
    info = yaml.safe_load((path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    custom = info['custom_data']
    assert all(isinstance(v, str) for v in custom.values())
    assert custom['heading_deg'] == '90.0'
    assert info['storage_identifier'] == 'mcap'


def test_missing_corrupt_and_empty_bags_are_one_line_errors(tmp_path, bag):
    with pytest.raises(UserError, match='no such bag'):
        bagio.read_bag(tmp_path / 'nope')
    (tmp_path / 'plain').mkdir()
    with pytest.raises(UserError, match='not a rosbag2 directory'):
        bagio.read_bag(tmp_path / 'plain')
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'metadata.yaml').write_text((bag[0] / 'metadata.yaml').read_text())
    (mcap_file,) = bag[0].glob('*.mcap')
    (broken / mcap_file.name).write_bytes(mcap_file.read_bytes()[:500])
    with pytest.raises(UserError) as error:
        bagio.read_bag(broken)
    assert '\n' not in str(error.value)
    from rosbags.rosbag2 import Writer, StoragePlugin
    nothing = tmp_path / 'nothing'
    with Writer(nothing, version=9, storage_plugin=StoragePlugin.MCAP):
        pass
    with pytest.raises(UserError, match='no /imu'):
        bagio.read_bag(nothing)


@pytest.mark.parametrize('path', SHIPPED, ids=lambda p: p.name)
def test_shipped_paper_bags(path):
    assert (path / 'metadata.yaml').is_file(), f'{path} is missing'
    size = sum(f.stat().st_size for f in path.iterdir())
    assert size < 5 * 2 ** 20
    series = bagio.read_bag(path)
    t, roll = series.channels['roll']
    assert len(t) == 8001 and len(series.channels['wave_port'][0]) == 1601
    assert t[-1] - t[0] == pytest.approx(80.0)
    assert np.all(np.diff(t) > 0)
    assert series.scenario['duration'] == 80.0
    assert 'stand-in' in series.scenario['stand_in_for']
    assert series.scenario['generator'].startswith('roll_forecaster.simulate')
    messages = mcap_messages(path)
    assert len(messages) == 8001 + 3 * 1601
