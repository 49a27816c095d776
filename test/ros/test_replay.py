"""The installed replay tool as a separate process, observed over DDS by a probe node here."""
import re
import signal
import subprocess
import time

from conftest import spinning_node
from geometry_msgs.msg import PointStamped
import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from roll_forecaster.data import bagio
from roll_forecaster.ros import replay as replay_tool
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness, QosReliability,
                                QosTime)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu

TIMEOUT = 60
GAUGE = '/wave_height/bow'
PLAYED = ('/imu', '/wave_height/bow', '/wave_height/port', '/wave_height/starboard')
WAITED = re.compile(r'replay: waited (\d+\.\d\d) s for (.*)')


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    t = np.arange(0, 4.0, 0.01)
    t_gauge = np.arange(0, 4.0, 0.05)
    gauges = {name: (t_gauge, np.sin(t_gauge)) for name in ('bow', 'port', 'starboard')}
    path = tmp_path_factory.mktemp('replay') / 'bag'
    bagio.write_bag(path, t, 0.1 * np.sin(t), None, gauges, {'name': 'replay-test'})
    return path


@pytest.fixture
def probe():
    with spinning_node('replay_probe') as node:
        yield node


def collect(node, msg_type, topic, qos=100, raw=False):
    received = []
    node.create_subscription(msg_type, topic, received.append, qos, raw=raw)
    return received


def replay_command(install, *args):
    """Return the command line of the installed replay executable (as `ros2 run` finds it)."""
    return [str(install['lib'] / 'replay'), *map(str, args)]


def replay(install, *args, wait=True):
    """Run replay to its end; ``wait``: ``--wait-for-subscribers 30``, else replay's default."""
    extra = ['--wait-for-subscribers', '30'] if wait else []
    return subprocess.run(replay_command(install, *args, *extra), env=install['env'],
                          capture_output=True, text=True, timeout=TIMEOUT)


def bag_messages(path, topic):
    with Reader(path) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        return [bytes(data) for _, _, data in reader.messages(connections=connections)]


def stamp_of(data, msgtype='geometry_msgs/msg/PointStamped'):
    msg = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(data, msgtype)
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def wait_for(condition, describe=None):
    end = time.monotonic() + TIMEOUT
    while not condition():
        assert time.monotonic() < end, 'timed out' + (f': {describe()}' if describe else '')
        time.sleep(0.05)


def wait_lines(result):
    """Return the (seconds, what) of replay's lines saying how long it waited, and for what."""
    lines = (result.stdout + result.stderr).splitlines()
    return [(float(m[1]), m[2]) for m in map(WAITED.fullmatch, lines) if m]


def test_plays_the_recorded_bytes_in_order_and_records_what_it_played(
        colcon_install, bag, probe, tmp_path):
    raw = collect(probe, PointStamped, GAUGE, raw=True)
    for topic in ('/imu', '/wave_height/port', '/wave_height/starboard'):
        collect(probe, Imu if topic == '/imu' else PointStamped, topic)
    result = replay(colcon_install, bag, '--rate', '4', '--record', tmp_path / 'rec')
    assert result.returncode == 0, result.stderr
    assert 'replay: 100%' in result.stderr  # the progress line
    ((_, what),) = wait_lines(result)
    assert what == 'the subscribers of ' + ', '.join(PLAYED)
    wait_for(lambda: len(raw) == len(bag_messages(bag, GAUGE)))
    assert raw == bag_messages(bag, GAUGE)
    for topic in ('/imu', GAUGE):
        assert bag_messages(tmp_path / 'rec', topic) == bag_messages(bag, topic)


def test_start_offset_topic_selection_and_remapping(colcon_install, bag, probe):
    remapped = collect(probe, PointStamped, '/gauge/bow', raw=True)
    result = replay(colcon_install, bag, '--rate', '4', '--start-offset', '2', '--topics', GAUGE,
                    '--remap', f'{GAUGE}:=/gauge/bow')
    assert result.returncode == 0, result.stderr
    expected = [m for m in bag_messages(bag, GAUGE) if stamp_of(m) >= bagio.STAMP_ORIGIN + 2]
    wait_for(lambda: len(remapped) == len(expected))
    assert remapped == expected


def test_clock_follows_the_bag(colcon_install, bag, probe):
    clocks = collect(probe, Clock, '/clock', qos=QoSProfile(
        depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    imu = collect(probe, Imu, '/imu')
    result = replay(colcon_install, bag, '--rate', '4', '--clock', '--topics', '/imu')
    assert result.returncode == 0, result.stderr
    assert [what for _, what in wait_lines(result)] == ['the subscribers of /clock, /imu']
    wait_for(lambda: clocks and clocks[-1].clock.sec == bagio.STAMP_ORIGIN + 3)
    seconds = [c.clock.sec + c.clock.nanosec * 1e-9 for c in clocks]
    assert np.all(np.diff(seconds) >= 0)
    assert bagio.STAMP_ORIGIN <= seconds[0] and seconds[-1] < bagio.STAMP_ORIGIN + 4
    assert imu


def test_recorded_qos_is_offered_and_loop_plays_until_sigint(colcon_install, probe, tmp_path):
    qos = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.TRANSIENT_LOCAL,
              QosTime(0, 0), QosTime(0, 0), QosLiveliness.AUTOMATIC, QosTime(0, 0), False)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    point_t = typestore.types['geometry_msgs/msg/PointStamped']
    with Writer(tmp_path / 'qos', version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection('/latched', 'geometry_msgs/msg/PointStamped',
                                           typestore=typestore, offered_qos_profiles=[qos])
        for i in range(5):
            msg = point_t(header=typestore.types['std_msgs/msg/Header'](
                stamp=typestore.types['builtin_interfaces/msg/Time'](sec=i, nanosec=0),
                frame_id='base_link'), point=typestore.types['geometry_msgs/msg/Point'](
                x=0.0, y=0.0, z=float(i)))
            writer.write(connection, i * 10**8,
                         typestore.serialize_cdr(msg, 'geometry_msgs/msg/PointStamped'))
    received = collect(probe, PointStamped, '/latched', qos=qos_profile_sensor_data)
    process = subprocess.Popen(
        replay_command(colcon_install, tmp_path / 'qos', '--loop', '--rate', '2'),
        env=colcon_install['env'], stderr=subprocess.PIPE)
    wait_for(lambda: len(received) > 12)  # more than two passes of the five messages
    (info,) = probe.get_publishers_info_by_topic('/latched')
    assert info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    assert info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 0, err


def test_a_default_replay_delivers_every_message_from_the_first_to_a_running_subscriber(
        colcon_install, bag, probe):
    """The issue: without --wait-for-subscribers the first samples went out before the match."""
    types = {'/imu': bagio.IMU_TYPE, **{t: bagio.POINT_TYPE for t in PLAYED[1:]}}
    received = {t: collect(probe, Imu if t == '/imu' else PointStamped, t, qos=1000, raw=True)
                for t in PLAYED}
    expected = {t: bag_messages(bag, t) for t in PLAYED}
    # --clock: /clock is played too, but nobody here subscribes to it, so it is not waited for.
    result = replay(colcon_install, bag, '--rate', '2', '--clock', wait=False)
    assert result.returncode == 0, result.stderr
    ((seconds, what),) = wait_lines(result)
    assert what == 'the subscribers of ' + ', '.join(PLAYED)
    assert seconds < replay_tool.DEFAULT_WAIT  # matched, not the bound
    wait_for(lambda: all(len(received[t]) >= len(expected[t]) for t in PLAYED),
             lambda: {t: f'{len(received[t])} of {len(expected[t])}' for t in PLAYED})
    for topic in PLAYED:
        assert received[topic] == expected[topic], topic
        first = stamp_of(received[topic][0], types[topic])
        assert first == stamp_of(expected[topic][0], types[topic])


def test_a_default_replay_with_nobody_subscribing_waits_for_nobody_briefly(colcon_install, bag):
    result = replay(colcon_install, bag, '--rate', '0', '--clock', wait=False)
    assert result.returncode == 0, result.stderr
    ((seconds, what),) = wait_lines(result)
    assert what == 'nobody: no played topic has a subscriber in the graph'
    assert seconds < replay_tool.DEFAULT_WAIT  # the graph's window, not the bound


def test_a_subscriber_that_cannot_match_is_not_waited_for(colcon_install, bag, probe):
    # A transient-local reader never matches the volatile writer of a bag recorded volatile.
    collect(probe, PointStamped, GAUGE,
            qos=QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    wait_for(lambda: probe.count_subscribers(GAUGE) == 1)
    result = replay(colcon_install, bag, '--rate', '0', '--topics', GAUGE, wait=False)
    assert result.returncode == 0, result.stderr
    ((seconds, what),) = wait_lines(result)
    assert what == ('nobody: no played topic has a subscriber in the graph; not waited for: '
                    f'{GAUGE} (subscribed with another type or an incompatible QoS)')
    assert seconds < replay_tool.DEFAULT_WAIT


def test_wait_for_subscribers_0_does_not_wait_and_says_nothing(colcon_install, bag, probe):
    collect(probe, PointStamped, GAUGE)  # a subscriber it would otherwise wait for
    result = replay(colcon_install, bag, '--rate', '0', '--topics', GAUGE,
                    '--wait-for-subscribers', '0', wait=False)
    assert result.returncode == 0, result.stderr
    assert wait_lines(result) == [] and 'waited' not in result.stdout + result.stderr


@pytest.mark.parametrize('args, reason', [
    (['/no/such/bag'], 'cannot read bag'),
    (['BAG', '--rate', '-1'], 'must be >= 0'),
    (['BAG', '--topics', '/nope'], "no topic(s) ['/nope']"),
    (['BAG', '--remap', 'nonsense'], 'is not FROM:=TO'),
])
def test_bad_arguments_exit_non_zero_with_one_line(colcon_install, bag, args, reason):
    result = replay(colcon_install, *[bag if a == 'BAG' else a for a in args], wait=False)
    assert result.returncode == 2
    assert reason in result.stderr and len(result.stderr.strip().splitlines()) == 1
