"""
The installed node in its own process, fed over loopback DDS by a fault-injecting publisher here.

The publisher stamps every message itself, so the test knows which samples were bad and checks
each published forecast against them, independently of the node's own grid code.
"""
import math
import signal
import subprocess
import time

from conftest import matched, spinning_node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from roll_forecaster import CHANNELS
from roll_forecaster.data import bagio
from roll_forecaster.data.assembler import WindowAssembler
from roll_forecaster.data.segments import segments_from_bag
from roll_forecaster.forecast import conformal
from roll_forecaster.training import artifact
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray
from test_node import make_bag, replay, WindowLinear
import torch
from trajectory_msgs.msg import JointTrajectory

D, P, DT = 20, 10, 0.1
TIMEOUT = 60
GAUGE_NAMES = ('bow', 'port', 'starboard')
OUTPUTS = ('/diagnostics', '/roll_forecast', '/roll_forecast/trajectory',
           '/roll_forecast/interval', '/roll_forecast/expert_weights')
RELIABLE = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE)
# Every input reliable and deep on the node's side too, so each injected sample arrives.
RELIABLE_INPUTS = [arg for topic in ('/imu', *(f'/wave_height/{g}' for g in GAUGE_NAMES))
                   for arg in ('-p', f'qos_overrides.{topic}.subscription.reliability:=reliable',
                               '-p', f'qos_overrides.{topic}.subscription.depth:=10000')]
INTERVALS = conformal.to_meta({0.5: list(np.linspace(0.2, 0.6, P)),
                               0.9: list(np.linspace(0.5, 1.5, P))},
                              'roll_rms', 0.01, 200, 'test: made-up quantiles')


@pytest.fixture(scope='module')
def models(tmp_path_factory):
    base = tmp_path_factory.mktemp('fault_models')
    meta = {'arch': 'window-linear', 'd': D, 'p': P, 'dt': DT, 'channels': list(CHANNELS)}
    artifact.save(WindowLinear(len(CHANNELS)), meta, base / 'plain.pt')
    artifact.save(WindowLinear(len(CHANNELS)), dict(meta, intervals=INTERVALS),
                  base / 'intervals.pt')
    return {'plain': base / 'plain.pt', 'intervals': base / 'intervals.pt', 'dir': base}


@pytest.fixture
def rig():
    """Spin a node in this process (in a thread, in this test's domain): faults out, answers in."""
    with spinning_node('fault_injector') as node:
        node.imu_pub = node.create_publisher(Imu, '/imu', RELIABLE)
        node.gauge_pubs = {g: node.create_publisher(PointStamped, f'/wave_height/{g}', RELIABLE)
                           for g in GAUGE_NAMES}
        yield node


def collect(node, msg_type, topic):
    received = []
    subscription = node.create_subscription(msg_type, topic, received.append, 1000)
    return received, subscription


STARTED = []  # node processes of the running test


@pytest.fixture(autouse=True)
def reap():
    """Kill any node a failed test left running, so it cannot disturb the next test."""
    yield
    while STARTED:
        process = STARTED.pop()
        if process.poll() is None:
            process.kill()
            process.communicate()


def start_node(install, model, *ros_args):
    process = subprocess.Popen(
        [str(install['lib'] / 'node'), '--ros-args', '-p', f'model_path:={model}',
         # The rig publishes faster than the wall clock (its stamps run ahead of the node's
         # clock); the stamp-ahead check has tests of its own (test_stamps, test_clock_sync).
         '-p', 'max_future_stamp:=1000000.0', *ros_args],
        env=install['env'], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    STARTED.append(process)
    return process


def wait_for(condition, process=None, timeout=TIMEOUT):
    end = time.monotonic() + timeout
    while not condition():
        if process is not None and process.poll() is not None:
            raise AssertionError(f'node exited {process.returncode}: {process.communicate()}')
        assert time.monotonic() < end, 'timed out'
        time.sleep(0.05)


def stop(process):
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 0, err
    return err


def wait_until_connected(rig, process):
    """
    Wait until the node matches the rig's publishers and the rig's subscriptions to the node.

    Both ways are DDS matches (rmw's matched counts), not the graph: a subscription that has not
    yet matched the node's publisher would miss the first forecasts.
    """
    wait_for(lambda: rig.imu_pub.get_subscription_count() > 0 and all(
        p.get_subscription_count() > 0 for p in rig.gauge_pubs.values())
        and rig.count_publishers('/roll_forecast/trajectory') > 0
        and matched(rig, *OUTPUTS), process)
    time.sleep(0.5)


def header(msg, stamp):
    msg.header.frame_id = 'base_link'
    msg.header.stamp.sec = math.floor(stamp)
    msg.header.stamp.nanosec = min(round((stamp - math.floor(stamp)) * 1e9), 10**9 - 1)
    return msg


def imu_message(stamp, quaternion):
    msg = header(Imu(), stamp)
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = quaternion
    return msg


def gauge_message(stamp, elevation):
    msg = header(PointStamped(), stamp)
    msg.point.z = elevation
    return msg


def stamp_of(msg):
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def roll_quaternion(roll):
    return tuple(float(v) for v in bagio.quaternion_from_roll_pitch(roll, 0.0))


def as_sent(stamp):
    """Return the stamp exactly as the node reads it back from sec and nanosec."""
    return stamp_of(header(Imu(), stamp))


def clean_stream(start, duration, imu_rate=100.0, gauge_rate=20.0):
    """(stamp, topic, value) events of a clean sea: roll and gauge sines, in stamp order."""
    events = [(as_sent(start + i / imu_rate + 0.0013), 'imu',
               roll_quaternion(0.1 * math.sin(i / imu_rate)))
              for i in range(int(duration * imu_rate))]
    events += [(as_sent(start + j / gauge_rate + 0.003), g,
                0.05 * math.sin(j / gauge_rate * 4 + n))
               for j in range(int(duration * gauge_rate)) for n, g in enumerate(GAUGE_NAMES)]
    return sorted(events, key=lambda e: e[0])


def publish(rig, events, pace=None):
    """Publish the events; ``pace`` (s of stamp per s of wall) paces them, else at once."""
    wall_start = time.monotonic()
    first = events[0][0]
    for stamp, topic, value in events:
        if pace:
            delay = wall_start + (stamp - first) / pace - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if topic == 'imu':
            rig.imu_pub.publish(imu_message(stamp, value))
        else:
            rig.gauge_pubs[topic].publish(gauge_message(stamp, value))


def tick_of(trajectory):
    return round(stamp_of(trajectory) / DT)


def forecast_of(trajectory):
    return np.array([point.positions[0] for point in trajectory.points])


def window_holds(tick, stamps, bad_stamp):
    """
    Tell whether the window of ``tick`` holds ``bad_stamp``, one sample of a channel's ``stamps``.

    It holds every sample from the last one at or before its first grid time to the first one
    at or after its last grid time: those it interpolates between, and all in between.
    """
    stamps = np.sort(stamps)
    first = stamps[max(np.searchsorted(stamps, (tick - D + 1) * DT, side='right') - 1, 0)]
    last = stamps[min(np.searchsorted(stamps, tick * DT, side='left'), len(stamps) - 1)]
    return bool(first <= bad_stamp <= last)


def expected_forecasts(model_path, events, rejected):
    """Feed the same samples, rejected ones as NaN, to the grid core and the model: {tick: f}."""
    module, meta = artifact.load(model_path)
    assembler = WindowAssembler(meta['channels'], D, DT)
    out = np.empty((D, len(meta['channels'])), dtype=np.float32)
    forecasts = {}
    for index, (stamp, topic, value) in enumerate(events):
        if topic == 'imu':
            sample = bagio.roll_from_quaternion(*value)
        else:
            sample = value
        channel = 'roll' if topic == 'imu' else f'wave_{topic}'
        assembler.push(channel, stamp, math.nan if index in rejected else float(sample))
        tick = assembler.next_window(out)
        while tick is not None:
            with torch.no_grad():
                forecasts[tick] = module(torch.from_numpy(out.copy())[None])[0].numpy()
            tick = assembler.next_window(out)
    return forecasts


def test_no_forecast_is_published_from_a_window_holding_a_rejected_sample(
        colcon_install, models, rig):
    trajectories, subscription = collect(rig, JointTrajectory, '/roll_forecast/trajectory')
    node = start_node(colcon_install, models['plain'], *RELIABLE_INPUTS)
    wait_until_connected(rig, node)
    start = math.floor(time.time()) + 0.0
    events = clean_stream(start, 24.0)
    faults = {  # stamp offset -> what the IMU or a gauge sends instead of its sample
        3.0013: ('imu', (math.nan, 0.0, 0.0, 1.0)),
        6.0513: ('imu', (0.0, 0.0, 0.0, 0.0)),
        9.0013: ('imu', (0.0, 0.0, 0.0, 2.0)),
        12.0813: ('imu', roll_quaternion(1.2)),
        15.003: ('bow', math.nan),
        18.053: ('starboard', math.inf)}
    rejected = set()
    for index, (stamp, topic, _) in enumerate(events):
        for offset, (fault_topic, bad) in faults.items():
            if topic == fault_topic and abs(stamp - start - offset) < 1e-5:
                events[index] = (stamp, topic, bad)
                rejected.add(index)
    assert len(rejected) == len(faults)
    publish(rig, events, pace=8.0)
    expected = expected_forecasts(models['plain'], events, rejected)
    wait_for(lambda: len(trajectories) >= len(expected), node)
    stop(node)
    rig.destroy_subscription(subscription)

    live = {tick_of(t): forecast_of(t) for t in trajectories}
    for index in rejected:
        bad_stamp, topic, _ = events[index]
        stamps = [stamp for stamp, other, _ in events if other == topic]
        assert not [tick for tick in live if window_holds(tick, stamps, bad_stamp)]
    assert set(live) == set(expected)
    for tick, forecast in live.items():
        np.testing.assert_allclose(forecast, expected[tick], atol=1e-5, rtol=0)
    # it resumed by itself after each fault: forecasts exist between every pair of faults
    for offset in faults:
        later = [t for t in live if offset + D * DT + 0.2 < t * DT - start < offset + 3.0]
        assert later, f'no forecast resumed after the fault at +{offset} s'


def test_time_faults_never_build_a_window_across_a_gap_or_a_jump(colcon_install, models, rig):
    trajectories, subscription = collect(rig, JointTrajectory, '/roll_forecast/trajectory')
    diagnostics, diag_subscription = collect(rig, DiagnosticArray, '/diagnostics')
    node = start_node(colcon_install, models['plain'], *RELIABLE_INPUTS,
                      '-p', 'diagnostics_period:=0.2')
    wait_until_connected(rig, node)
    start = math.floor(time.time()) + 0.0
    first = clean_stream(start, 8.0)
    duplicated = [e for e in first for _ in range(2 if e[1] == 'imu' else 1)]
    shuffled = list(duplicated)
    for i in range(100, len(shuffled) - 1, 50):  # neighbours swapped: out of order
        shuffled[i], shuffled[i + 1] = shuffled[i + 1], shuffled[i]
    gap = [e for e in shuffled if not (start + 4.0 <= e[0] < start + 4.25 and e[1] == 'port')]
    looped = clean_stream(start + 2.0, 6.0)  # the clock jumps 6 s back
    publish(rig, gap, pace=8.0)
    # Every forecast of the first stream is in before the clock jumps back (the node may lag the
    # rig): its last tick is the last grid time that every channel has a sample at or after.
    last_first = min(math.floor(max(e[0] for e in gap if e[1] == topic) / DT)
                     for topic in ('imu', *GAUGE_NAMES))
    wait_for(lambda: trajectories and tick_of(trajectories[-1]) >= last_first, node)
    publish(rig, looped, pace=8.0)
    wait_for(lambda: _jump(trajectories) is not None
             and tick_of(trajectories[-1]) * DT > start + 7.0, node)
    wait_for(lambda: diagnostics and int(_model_values(diagnostics[-1])['restarts']) >= 1, node)
    stop(node)
    rig.destroy_subscription(subscription)
    rig.destroy_subscription(diag_subscription)

    ticks = [tick_of(t) for t in trajectories]
    jump = _jump(trajectories)
    before, after = ticks[:jump], ticks[jump:]
    assert before[-1] == last_first
    assert before == sorted(set(before)) and after == sorted(set(after))  # one step back only
    port = [e[0] for e in gap if e[1] == 'port']
    gap_start = max(s for s in port if s < start + 4.0)
    gap_end = min(s for s in port if s > start + 4.0)
    assert not [tick for tick in before
                if (tick - D + 1) * DT < gap_end and tick * DT > gap_start]
    assert after[0] < before[-1]  # it forecast again after the jump
    # From post-jump data only. (Not compared with before[0]: under load the rig's first samples
    # can reach the node late, and its first forecast with them.)
    assert all((tick - D + 1) * DT >= start + 2.0 for tick in after)
    values = _model_values(diagnostics[-1])
    assert int(values['samples_out_of_order']) > 0 and int(values['ticks_skipped']) > 0


def _jump(trajectories):
    """Return the index of the first forecast not after its predecessor (the jump), or None."""
    ticks = [tick_of(t) for t in trajectories]
    return next((i for i in range(1, len(ticks)) if ticks[i] <= ticks[i - 1]), None)


def _model_values(array):
    status = next(s for s in array.status if s.name.endswith('model'))
    return {kv.key: kv.value for kv in status.values}


def _input_status(array, channel):
    return next(s for s in array.status if s.name.endswith(f'input {channel}'))


def test_diagnostics_warn_on_bad_imu_and_name_a_frozen_or_dropped_out_gauge(
        colcon_install, models, rig):
    diagnostics, subscription = collect(rig, DiagnosticArray, '/diagnostics')
    node = start_node(colcon_install, models['plain'], '-p', 'diagnostics_period:=0.2')
    wait_until_connected(rig, node)

    def seen(channel, level, text):
        return any(_input_status(a, channel).level == level
                   and text in _input_status(a, channel).message for a in diagnostics)

    start = time.time()
    events = clean_stream(start, 4.0)
    events = [(s, t, (math.nan, 0.0, 0.0, 1.0) if t == 'imu' and s > start + 1.5 and
               s < start + 2.0 else v) for s, t, v in events]
    events = [(s, t, 0.25 if t == 'port' and s > start + 1.0 else v) for s, t, v in events]
    events = [e for e in events if not (e[1] == 'starboard' and e[0] > start + 2.0)]
    publish(rig, events, pace=1.0)
    wait_for(lambda: seen('roll', DiagnosticStatus.WARN, 'samples rejected'), node)
    wait_for(lambda: seen('wave_port', DiagnosticStatus.ERROR, 'gauge port frozen'), node)
    wait_for(lambda: seen('wave_starboard', DiagnosticStatus.ERROR,
                          'gauge starboard dropped out'), node)
    stop(node)
    rig.destroy_subscription(subscription)
    last = _input_status(diagnostics[-1], 'roll')
    assert int({kv.key: kv.value for kv in last.values}['rejected_samples']) > 0


def test_an_input_whose_publisher_never_matches_is_reported_with_that_publisher(
        colcon_install, models, rig):
    """A wrong message type on the IMU topic: no QoS event handler logs it, /diagnostics does."""
    diagnostics, subscription = collect(rig, DiagnosticArray, '/diagnostics')
    wrong = rig.create_publisher(Float64MultiArray, '/imu_wrong_type', RELIABLE)
    node = start_node(colcon_install, models['plain'], '-p', 'diagnostics_period:=0.2',
                      '-p', 'imu_topic:=/imu_wrong_type')
    wait_for(lambda: any(
        'IMU dropped out (no message yet)' in _input_status(a, 'roll').message
        and '1 publisher(s) on /imu_wrong_type' in _input_status(a, 'roll').message
        for a in diagnostics), node)
    stop(node)
    rig.destroy_subscription(subscription)
    rig.destroy_publisher(wrong)


def test_a_1khz_imu_and_a_burst_of_10000_queued_messages(colcon_install, models, rig):
    trajectories, subscription = collect(rig, JointTrajectory, '/roll_forecast/trajectory')
    diagnostics, diag_subscription = collect(rig, DiagnosticArray, '/diagnostics')
    node = start_node(colcon_install, models['plain'], '-p', 'diagnostics_period:=0.2')
    wait_until_connected(rig, node)
    start = math.floor(time.time()) + 0.0
    publish(rig, clean_stream(start, 10.0, imu_rate=1000.0))  # 10,000 IMU messages at once
    calm = clean_stream(start + 10.0, 4.0, imu_rate=1000.0)
    publish(rig, calm, pace=2.0)  # then 1 kHz, paced
    wait_for(lambda: trajectories and tick_of(trajectories[-1]) * DT > start + 13.0, node)
    count = len(diagnostics)
    wait_for(lambda: len(diagnostics) > count + 2, node)  # still alive and reporting
    stop(node)
    rig.destroy_subscription(subscription)
    rig.destroy_subscription(diag_subscription)
    assert all(np.isfinite(forecast_of(t)).all() for t in trajectories)
    assert any(tick_of(t) * DT > start + 12.5 for t in trajectories)


def test_run_time_parameters_are_checked_and_topic_changes_resubscribe(
        colcon_install, models, rig):
    node = start_node(colcon_install, models['intervals'], '-r', '__node:=faulty')
    client = AsyncParameterClient(rig, 'faulty')
    assert client.wait_for_services(timeout_sec=TIMEOUT)

    def set_parameter(name, value):
        future = client.set_parameters([Parameter(name, value=value)])
        wait_for(future.done, node)
        return future.result().results[0]

    for name, value, reason in [
            ('interval_level', 0.8, 'calibrated for levels'),
            ('max_roll', -1.0, 'max_roll'),
            ('gauge_frozen_after', 0.0, 'gauge_frozen_after'),
            ('imu_topic', 'not a topic!', 'imu_topic'),
            ('max_input_staleness', 100.0, 'max_input_staleness')]:
        result = set_parameter(name, value)
        assert not result.successful and reason in result.reason, (name, result.reason)
    assert set_parameter('interval_level', 0.5).successful
    assert set_parameter('imu_topic', 'sensors/imu2').successful
    wait_for(lambda: rig.count_subscribers('/sensors/imu2') == 1, node)
    wait_for(lambda: rig.count_subscribers('/imu') == 0, node)
    assert set_parameter('wave_height_topic', 'waves').successful
    wait_for(lambda: rig.count_subscribers('/waves/bow') == 1, node)
    stop(node)


def test_intervals_bracket_the_forecast_and_equal_the_offline_bounds(
        colcon_install, models, rig):
    bag = make_bag(models['dir'] / 'interval_bag', 8.0)
    intervals, subscription = collect(rig, Float64MultiArray, '/roll_forecast/interval')
    trajectories, trajectory_subscription = collect(
        rig, JointTrajectory, '/roll_forecast/trajectory')
    diagnostics, diag_subscription = collect(rig, DiagnosticArray, '/diagnostics')
    node = start_node(colcon_install, models['intervals'], '-p', 'use_sim_time:=true',
                      '-p', 'diagnostics_period:=0.2', *RELIABLE_INPUTS)
    wait_for(lambda: rig.count_publishers('/roll_forecast/interval') > 0
             and matched(rig, *OUTPUTS), node)
    module, meta = artifact.load(models['intervals'])
    windows = {}
    for segment in segments_from_bag(bag, DT, meta['channels']):
        ticks = np.rint(segment.time / DT).astype(int)
        for end in range(D - 1, len(ticks)):
            windows[ticks[end]] = segment.values[end - D + 1:end + 1]
    replay(colcon_install, bag, '--clock', '--rate', '2')
    wait_for(lambda: len(intervals) == len(trajectories) >= 0.98 * len(windows), node)
    wait_for(lambda: len(diagnostics) > 2, node)
    stop(node)
    for subscription in (subscription, trajectory_subscription, diag_subscription):
        rig.destroy_subscription(subscription)

    dims = intervals[0].layout.dim
    assert [(d.label, d.size, d.stride) for d in dims] == [('bound', 2, 2 * P),
                                                           ('horizon', P, P)]
    for interval, trajectory in zip(intervals, trajectories):
        lower, upper = np.reshape(interval.data, (2, P))
        forecast = forecast_of(trajectory)
        assert np.all(lower < forecast) and np.all(forecast < upper)
        window = windows[tick_of(trajectory)]
        with torch.no_grad():
            offline = module(torch.tensor(window[None], dtype=torch.float32)).numpy()
        expected = conformal.bounds(offline, window[None, :, 0], INTERVALS, 0.9)
        np.testing.assert_allclose(lower, expected[0][0], atol=1e-5, rtol=0)
        np.testing.assert_allclose(upper, expected[1][0], atol=1e-5, rtol=0)
    values = _model_values(diagnostics[-1])
    assert values['interval_level'] == '0.9' and 'split_conformal' in values['intervals']


def test_without_calibration_the_band_waits_for_the_errors_and_diagnostics_say_so(
        colcon_install, models, rig):
    diagnostics, subscription = collect(rig, DiagnosticArray, '/diagnostics')
    node = start_node(colcon_install, models['plain'], '-p', 'diagnostics_period:=0.2')
    wait_for(lambda: rig.count_publishers('/roll_forecast') > 0 and len(diagnostics) > 0, node)
    stop(node)
    rig.destroy_subscription(subscription)
    # The band of a model without a calibration comes from the forecasts' own matured errors
    # (forecast.predictive), once there are interval_warmup of them; until then none.
    assert _model_values(diagnostics[-1])['intervals'] == (
        'none until 0/100 whole-horizon errors so far, then the newest 2000')
