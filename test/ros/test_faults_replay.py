"""
Bad bags given to the installed replay: one line on stderr and exit 2; extra topics stay quiet.

Every bag here is a real rosbag2 directory, damaged the way disks and copies damage them. What a
crash leaves (no metadata.yaml, a stale one, an MCAP cut off after some chunks) is no bad bag:
the replay plays every complete message the MCAP holds and says so in one warning line each.
"""
import pathlib
import shutil

from geometry_msgs.msg import PointStamped
import numpy as np
import pytest
from roll_forecaster.data import bagio, bagread, bagwrite
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from sensor_msgs.msg import CameraInfo
import test_replay
from test_replay import collect, replay, wait_for

probe = test_replay.probe  # the answer-collecting node fixture


@pytest.fixture(scope='module')
def good_bag(tmp_path_factory):
    t = np.arange(0, 2.0, 0.01)
    gauges = {name: (t[::5], np.sin(t[::5])) for name in ('bow', 'port', 'starboard')}
    path = tmp_path_factory.mktemp('faulty_bags') / 'good'
    bagio.write_bag(path, t, 0.1 * np.sin(t), None, gauges, {'name': 'faults'})
    return path


def mcap_of(bag):
    (mcap,) = pathlib.Path(bag).glob('*.mcap')
    return mcap


def copy_of(bag, path):
    shutil.copytree(bag, path)
    return path


def truncated(bag, path):
    """Cut inside the bag's only chunk: not one complete message left (a later cut plays)."""
    mcap = mcap_of(copy_of(bag, path))
    mcap.write_bytes(mcap.read_bytes()[:200])
    return path


def corrupt_records(bag, path):
    mcap = mcap_of(copy_of(bag, path))
    data = bytearray(mcap.read_bytes())
    data[200:-200] = np.random.default_rng(1).bytes(len(data) - 400)
    mcap.write_bytes(bytes(data))
    return path


def corrupt_chunk(bag, path):
    """Overwrite bytes in the middle of the data, leaving the header and the summary whole."""
    mcap = mcap_of(copy_of(bag, path))
    data = bytearray(mcap.read_bytes())
    third = len(data) // 3
    data[third:2 * third] = np.random.default_rng(2).bytes(third)
    mcap.write_bytes(bytes(data))
    return path


def corrupt_metadata(bag, path):
    copy_of(bag, path)
    (path / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed')
    return path


def empty(bag, path):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection('/imu', bagio.IMU_TYPE, typestore=typestore)
    return path


def with_topics(path, extra_type, extra_msg):
    """Write /wave_height/bow plus one extra topic, two messages each."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    if extra_type not in typestore.types:
        typestore.register(get_types_from_msg('float64 level', extra_type))
    point_t = typestore.types[bagio.POINT_TYPE]
    header_t, time_t = typestore.types['std_msgs/msg/Header'], typestore.types[
        'builtin_interfaces/msg/Time']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        gauge = writer.add_connection('/wave_height/bow', bagio.POINT_TYPE, typestore=typestore)
        extra = writer.add_connection('/extra', extra_type, typestore=typestore)
        for i in range(2):
            point = point_t(header=header_t(stamp=time_t(sec=i, nanosec=0), frame_id='base_link'),
                            point=typestore.types['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=i))
            writer.write(gauge, i * 10**8, typestore.serialize_cdr(point, bagio.POINT_TYPE))
            writer.write(extra, i * 10**8,
                         typestore.serialize_cdr(extra_msg(typestore), extra_type))
    return path


def unknown_type(bag, path):
    return with_topics(path, 'ship_sensors/msg/Tank',
                       lambda ts: ts.types['ship_sensors/msg/Tank'](level=1.0))


def camera_info(typestore):
    return typestore.types['sensor_msgs/msg/CameraInfo'](
        header=typestore.types['std_msgs/msg/Header'](
            stamp=typestore.types['builtin_interfaces/msg/Time'](sec=0, nanosec=0), frame_id=''),
        height=1, width=1, distortion_model='', d=np.zeros(0), k=np.zeros(9), r=np.zeros(9),
        p=np.zeros(12), binning_x=0, binning_y=0,
        roi=typestore.types['sensor_msgs/msg/RegionOfInterest'](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


BAD_BAGS = {
    'missing': (lambda bag, path: path, 'cannot read bag'),
    'truncated': (truncated, 'cannot read bag'),
    'corrupt records': (corrupt_records, 'cannot read bag'),
    'corrupt chunk': (corrupt_chunk, 'cannot read bag'),
    'corrupt metadata': (corrupt_metadata, 'cannot read bag'),
    'empty': (empty, 'bag holds no messages'),
    'unknown message type': (unknown_type, 'ship_sensors/msg/Tank is not installed'),
}


@pytest.mark.parametrize('kind', sorted(BAD_BAGS))
def test_a_bad_bag_ends_the_replay_with_one_line(colcon_install, good_bag, tmp_path, kind):
    make, reason = BAD_BAGS[kind]
    bag = make(good_bag, tmp_path / 'bag')
    result = replay(colcon_install, bag, '--rate', '0', wait=False)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert reason in lines[-1] and lines[-1].startswith('replay: error: ')
    assert 'Traceback' not in result.stderr
    # progress only (tqdm's leading carriage return reads as an empty line in text mode)
    assert [line for line in lines[:-1] if line.strip() and not line.startswith('replay:')] == []


def test_extra_and_unknown_topics_are_ignored_unless_selected(colcon_install, tmp_path, probe):
    gauge = collect(probe, PointStamped, '/wave_height/bow')
    extra = collect(probe, CameraInfo, '/extra')
    for bag in (unknown_type(None, tmp_path / 'unknown'),
                with_topics(tmp_path / 'camera', 'sensor_msgs/msg/CameraInfo', camera_info)):
        result = replay(colcon_install, bag, '--rate', '4', '--topics', '/wave_height/bow')
        assert result.returncode == 0, result.stderr
    wait_for(lambda: len(gauge) == 4)
    assert not extra
    result = replay(colcon_install, tmp_path / 'camera', '--rate', '4', '--topics', '/extra')
    assert result.returncode == 0, result.stderr
    wait_for(lambda: len(extra) == 2)


def crashed(path, count=40, flush_every=10):
    """Write a recording whose process died: chunks of ``flush_every`` messages, then a cut."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    types = typestore.types
    writer = bagwrite.BagWriter(path, flush_period=3600)
    gauge = writer.add_connection('/wave_height/bow', bagio.POINT_TYPE, typestore)
    for i in range(count):
        point = types[bagio.POINT_TYPE](
            header=types['std_msgs/msg/Header'](
                stamp=types['builtin_interfaces/msg/Time'](sec=i, nanosec=0), frame_id='b'),
            point=types['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=float(i)))
        writer.write(gauge, 10**9 + i * 10**7, typestore.serialize_cdr(point, bagio.POINT_TYPE))
        if i % flush_every == flush_every - 1:
            writer.flush()
    writer.file.stream.write(b'\x06' + b'\xff' * 20)  # the start of a chunk it never finished
    writer.file.stream.close()  # and never closed it
    return path


def test_a_crashed_recording_plays_every_complete_message_with_a_warning(
        colcon_install, tmp_path, probe):
    received = collect(probe, PointStamped, '/wave_height/bow', raw=True)
    bag = crashed(tmp_path / 'crashed')
    (bag / 'metadata.yaml').unlink()
    # At the bag's own pace (10 ms apart): at --rate 0 the 40 messages outran the publisher's
    # depth-10 history under load, and the probe missed some (1 full run in 4 failed here).
    result = replay(colcon_install, bag, '--rate', '1')
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if 'warning' in line]
    assert any('crashed.mcap ends without its summary' in line and '40 complete' in line
               for line in warnings), result.stderr
    assert any('no metadata.yaml' in line for line in warnings)
    wait_for(lambda: len(received) == 40)
    with bagread.open_bag(bag, warn=None) as reader:
        assert received == [bytes(raw) for _, _, raw in reader.messages()]
    result = replay(colcon_install, '--reindex', bag, wait=False)
    assert result.returncode == 0 and 'reindexed' in result.stdout, result.stderr
    result = replay(colcon_install, bag, '--rate', '1')
    assert result.returncode == 0 and 'warning' not in result.stderr, result.stderr
    wait_for(lambda: len(received) == 80)
