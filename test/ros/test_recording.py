"""
Recordings a crash cut short: every reader opens them, ``replay --reindex`` makes them whole.

ROS-free tests of ``data.bagread`` and ``data.bagwrite`` (a writer killed mid-run, a file cut at
every byte, missing, stale and empty metadata), then the installed ``replay --record`` killed
with SIGKILL mid-run, its recording read by the project's readers, scored as ``evaluate live``
does, and reindexed.
Every wait is on a condition (metadata.yaml counts, subscriptions), never a fixed sleep.
"""
import math
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

from builtin_interfaces.msg import Duration
from conftest import PARITY_RAD, REPO
import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio, bagread, bagwrite
from roll_forecaster.evaluation import recording, scoring
from roll_forecaster.training import artifact
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_typestore, Stores
import test_replay
import torch
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
import yaml

TIMEOUT = 60
D, P, DT = 20, 10, 0.1
probe = test_replay.probe  # the probe node fixture

# A child process writing the contract's /wave_height/bow: message i has stamp 1000 + i/100 s
# and elevation i, until it is killed.
WRITER = """
import sys, time
from roll_forecaster.data import bagio, bagwrite
from rosbags.typesys import get_typestore, Stores
ts = get_typestore(Stores.ROS2_JAZZY)
types = ts.types
writer = bagwrite.BagWriter(sys.argv[1], custom_data={'run': 'killed'}, flush_period=0.1)
writer.start_flushing()
connection = writer.add_connection(bagio.GAUGE_TOPICS['bow'], bagio.POINT_TYPE, ts)
i = 0
while True:
    sec, nanosec = 1000 + i // 100, (i % 100) * 10_000_000
    msg = types[bagio.POINT_TYPE](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
            frame_id='base_link'),
        point=types['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=float(i)))
    writer.write(connection, sec * 10**9 + nanosec, ts.serialize_cdr(msg, bagio.POINT_TYPE))
    i += 1
    time.sleep(0.001)
"""


def metadata_counts(bag):
    """{topic: count} as metadata.yaml says now ({} before it exists)."""
    try:
        info = yaml.safe_load((pathlib.Path(bag) / 'metadata.yaml').read_text())
    except FileNotFoundError:
        return {}
    info = info['rosbag2_bagfile_information']
    return {t['topic_metadata']['name']: t['message_count']
            for t in info['topics_with_message_count']}


def wait_for(condition, process=None):
    end = time.monotonic() + TIMEOUT
    while not condition():
        if process is not None:
            assert process.poll() is None, f'exited {process.returncode} before the condition'
        assert time.monotonic() < end, 'timed out'
        time.sleep(0.02)


def mcap_of(bag):
    (mcap,) = pathlib.Path(bag).glob('*.mcap')
    return mcap


def point(i):
    types = get_typestore(Stores.ROS2_JAZZY).types
    return types[bagio.POINT_TYPE](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=i, nanosec=0), frame_id='base_link'),
        point=types['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=float(i)))


def test_a_writer_killed_mid_run_leaves_every_flushed_message_readable(tmp_path):
    out = tmp_path / 'killed'
    env = dict(os.environ, PYTHONPATH=str(REPO))
    child = subprocess.Popen([sys.executable, '-c', WRITER, str(out)], env=env,
                             stderr=subprocess.PIPE)
    try:
        seen = set()  # metadata.yaml rewritten on the flush timer while messages come
        wait_for(lambda: seen.add(metadata_counts(out).get('/wave_height/bow', 0))
                 or len(seen - {0}) >= 3, child)
        known = max(seen)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=TIMEOUT)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=TIMEOUT)
    assert child.returncode == -signal.SIGKILL
    assert not bagread.ends_complete(mcap_of(out))  # no summary: cut off

    notes = []
    with bagread.open_bag(out, warn=notes.append) as bag:
        assert bag.message_count >= known and bag.custom == {'run': 'killed'}
        count = bag.message_count
    assert any('ends without its summary' in note for note in notes)
    t, z = bagio.read_bag(out).channels['wave_bow']
    np.testing.assert_array_equal(z, np.arange(count))  # every message, in order, none torn
    np.testing.assert_allclose(t, 1000 + np.arange(count) / 100)

    info = bagwrite.reindex(out)['rosbag2_bagfile_information']
    assert info['message_count'] == count and info['custom_data'] == {'run': 'killed'}
    assert bagread.ends_complete(mcap_of(out)) and (out / 'killed.mcap.cut').is_file()
    with Reader(out) as reader:  # stock rosbags, which reads metadata.yaml and the summary
        assert reader.message_count == count
        assert [c.msgcount for c in reader.connections] == [count]


def test_a_file_cut_at_any_byte_gives_every_message_of_its_complete_chunks(tmp_path):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    writer = bagwrite.BagWriter(tmp_path / 'whole', flush_period=3600)
    connection = writer.add_connection('/wave_height/bow', bagio.POINT_TYPE, typestore)
    flushed = [(0, 0)]  # (file size, messages on disk) after each flush
    for i in range(60):
        writer.write(connection, 10**9 + i, typestore.serialize_cdr(point(i), bagio.POINT_TYPE))
        if i % 7 == 6:
            writer.flush()
            flushed.append((mcap_of(tmp_path / 'whole').stat().st_size, i + 1))
    writer.close()
    data = mcap_of(tmp_path / 'whole').read_bytes()
    expected = [typestore.serialize_cdr(point(i), bagio.POINT_TYPE) for i in range(60)]
    cut_file = tmp_path / 'cut.mcap'
    for cut in list(range(0, len(data), 53)) + [len(data) - 1]:
        cut_file.write_bytes(data[:cut])
        with bagread.open_bag(cut_file, warn=None) as bag:
            got = [bytes(raw) for _, _, raw in bag.messages()]
        at_least = max(n for size, n in flushed if size <= cut)
        at_most = min((n for size, n in flushed if size > cut), default=60)
        assert at_least <= len(got) <= at_most and got == expected[:len(got)], cut


def test_missing_stale_or_misnamed_metadata_is_read_from_the_mcap(tmp_path):
    t = np.arange(0, 3.0, 0.01)
    gauges = {'bow': (t[::5], np.sin(t[::5]))}
    whole = tmp_path / 'whole'
    bagio.write_bag(whole, t, 0.1 * np.sin(t), None, gauges, {'name': 'meta-test'})
    reference = bagio.read_bag(whole)

    def damaged(name, change):
        path = tmp_path / name
        shutil.copytree(whole, path)
        change(path)
        notes = []
        series = bagio.read_bag(path)
        with bagread.open_bag(path, warn=notes.append):
            pass
        for channel, (stamps, values) in reference.channels.items():
            np.testing.assert_array_equal(series.channels[channel][0], stamps)
            np.testing.assert_array_equal(series.channels[channel][1], values)
        assert series.scenario['name'] == 'meta-test'  # from the MCAP's own metadata record
        return notes

    notes = damaged('missing', lambda p: (p / 'metadata.yaml').unlink())
    assert any('no metadata.yaml' in note for note in notes)

    def stale(path):
        text = (path / 'metadata.yaml').read_text()
        (path / 'metadata.yaml').write_text(text.replace('message_count: 360', 'message_count: 7'))
    assert any('stale' in note for note in damaged('stale', stale))

    def renamed(path):
        mcap_of(path).rename(path / 'other.mcap')
    notes = damaged('renamed', renamed)
    assert any('missing file' in note for note in notes)


def test_an_empty_or_headless_mcap_reads_as_no_messages_and_reindexes(tmp_path):
    for size in (0, 5):
        path = tmp_path / f'size{size}'
        path.mkdir()
        (path / f'size{size}.mcap').write_bytes(bagread.MCAP_MAGIC[:size])
        with bagread.open_bag(path, warn=None) as bag:
            assert bag.message_count == 0 and not bag.connections
        with pytest.raises(UserError, match='no /imu'):
            bagio.read_bag(path)
        assert bagwrite.reindex(path)['rosbag2_bagfile_information']['message_count'] == 0
        with Reader(path) as reader:
            assert reader.message_count == 0


def test_the_flush_timer_puts_messages_on_disk_without_a_flush_call(tmp_path):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    writer = bagwrite.BagWriter(tmp_path / 'timer', flush_period=0.05)
    writer.start_flushing()
    try:
        connection = writer.add_connection('/wave_height/bow', bagio.POINT_TYPE, typestore)
        for i in range(5):
            data = typestore.serialize_cdr(point(i), bagio.POINT_TYPE)
            writer.write(connection, 10**9 + i, data)
        wait_for(lambda: metadata_counts(tmp_path / 'timer').get('/wave_height/bow') == 5)
        with bagread.open_bag(tmp_path / 'timer', warn=None) as bag:
            assert bag.message_count == 5  # the MCAP on disk holds what metadata.yaml says
    finally:
        writer.close()
    with Reader(tmp_path / 'timer') as reader:
        assert reader.message_count == 5


class WindowLinear(torch.nn.Module):
    """A linear map of the flattened window: a cheap TorchScript forecaster to score."""

    def __init__(self):
        super().__init__()
        generator = torch.Generator().manual_seed(4)
        self.weight = torch.nn.Parameter(
            0.05 * torch.randn(D * len(CHANNELS), P, generator=generator))

    def forward(self, x):
        return x.reshape(x.shape[0], -1) @ self.weight


@pytest.fixture(scope='module')
def voyage(tmp_path_factory):
    base = tmp_path_factory.mktemp('recording')
    t = np.arange(0, 40.0, 0.01)
    t_gauge = np.arange(0, 40.0, 0.05)
    gauges = {name: (t_gauge, 0.05 * np.sin(2 * np.pi * t_gauge / 1.5 + phase))
              for phase, name in enumerate(('bow', 'port', 'starboard'))}
    bag = base / 'voyage'
    bagio.write_bag(bag, t, 0.1 * np.sin(2 * np.pi * t / 8.0), None, gauges, {'name': 'rec'})
    model = base / 'model.pt'
    artifact.save(WindowLinear(), {'arch': 'window-linear', 'd': D, 'p': P, 'dt': DT,
                                   'channels': list(CHANNELS)}, model)
    module, meta = artifact.load(model)
    return {'bag': bag, 'model': model, 'offline': scoring.offline_forecasts(module, meta, bag)}


def trajectory(tick, forecast):
    msg = JointTrajectory(joint_names=['roll'])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(round(tick * DT * 1e9), 10**9)
    for step, value in enumerate(forecast, start=1):
        sec, nanosec = divmod(round(step * DT * 1e9), 10**9)
        msg.points.append(JointTrajectoryPoint(
            positions=[float(value)], time_from_start=Duration(sec=sec, nanosec=nanosec)))
    return msg


def test_replay_record_killed_with_sigkill_mid_run_is_read_scored_and_reindexed(
        colcon_install, voyage, probe, tmp_path):
    """The issue: a killed `replay --record` left a bag that `evaluate live` refused."""
    publisher = probe.create_publisher(JointTrajectory, '/roll_forecast/trajectory',
                                       QoSProfile(depth=100,
                                                  reliability=ReliabilityPolicy.RELIABLE))
    out = tmp_path / 'live'
    ticks = sorted(voyage['offline'])
    published = {}
    with open(tmp_path / 'replay.err', 'w') as err:
        process = subprocess.Popen(
            test_replay.replay_command(colcon_install, voyage['bag'], '--rate', '1',
                                       '--record', out),
            env=colcon_install['env'], stdout=subprocess.DEVNULL, stderr=err)
    try:
        wait_for(lambda: publisher.get_subscription_count() > 0, process)  # replay records it

        def enough():  # as forecasts would: one per tick, while the bag plays
            if len(published) < len(ticks) // 2:
                tick = ticks[len(published)]
                published[tick] = voyage['offline'][tick]
                publisher.publish(trajectory(tick, published[tick]))
            counts = metadata_counts(out)
            return (counts.get('/roll_forecast/trajectory', 0) >= 20
                    and counts.get('/imu', 0) >= 200)
        wait_for(enough, process)
        known = metadata_counts(out)
        assert process.poll() is None  # mid-run: the 40 s bag is still playing
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=TIMEOUT)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=TIMEOUT)
    assert process.returncode == -signal.SIGKILL
    assert not bagread.ends_complete(mcap_of(out))

    live, received, inputs = recording.read_recording(out, DT)  # the project's readers
    assert len(live) >= known['/roll_forecast/trajectory'] and set(live) <= set(published)
    for tick, forecast in live.items():
        np.testing.assert_array_equal(forecast, published[tick])
    roll_stamps = bagio.read_bag(out).channels['roll'][0]
    played = bagio.read_bag(voyage['bag']).channels['roll'][0]
    assert len(roll_stamps) >= known['/imu']
    np.testing.assert_array_equal(roll_stamps, played[:len(roll_stamps)])  # a prefix, in order

    score = scoring.score_live(out, voyage['bag'], voyage['model'])  # evaluate live's numbers
    # live = offline to the node's parity tolerance in radians: the live forecast and evaluate's
    # recomputation run the network by different calls (one window, a batch), whose float32
    # results may differ in the last bit on another CPU's kernels (issue 30).
    assert score['live_forecasts'] == len(live)
    assert score['max_abs_diff_rad'] <= PARITY_RAD
    live_rmse = score['live']['rmse_deg_per_step']
    np.testing.assert_allclose(live_rmse, score['offline_on_live_ticks']['rmse_deg_per_step'],
                               rtol=0, atol=math.degrees(PARITY_RAD))
    result = subprocess.run(
        [str(colcon_install['lib'] / 'evaluate'), 'live', str(out), str(voyage['bag']),
         '--model', str(voyage['model'])],
        env=colcon_install['env'], capture_output=True, text=True, timeout=TIMEOUT * 3)
    assert result.returncode == 0, result.stderr
    assert 'live: RMSE deg per step' in result.stdout
    assert 'evaluate: warning: ' in result.stderr and 'ends without its summary' in result.stderr

    result = subprocess.run(test_replay.replay_command(colcon_install, '--reindex', out),
                            env=colcon_install['env'], capture_output=True, text=True,
                            timeout=TIMEOUT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f'replay: reindexed {out}: ') and 'rewritten whole' in (
        result.stdout)
    with bagread.open_bag(out, warn=None) as bag:
        held = bag.topics
    assert sum(held.values()) >= sum(known.values())
    with Reader(out) as reader:  # stock rosbags reads it now: summary and metadata.yaml agree
        assert reader.message_count == sum(held.values())
        assert {c.topic: c.msgcount for c in reader.connections} == held
    assert recording.read_recording(out, DT)[0].keys() == live.keys()
