"""
The installed node against the worst stamps a sensor sends: a clock that syncs, a fuzzed flood.

Issue 13: a driver that stamps from boot time and then jumps to wall-clock time used to hang
the node; now a forward jump restarts the grid, forecasts resume within d*dt + 1 s, the
``/diagnostics`` heartbeat never pauses, and SIGINT ends the node at once.
"""
import math
import signal
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from test_faults_node import (clean_stream, D, DT, gauge_message, GAUGE_NAMES, imu_message,
                              models, publish, reap, rig, start_node, tick_of, TIMEOUT,
                              wait_for, wait_until_connected, window_holds)
from trajectory_msgs.msg import JointTrajectory

__all__ = ['models', 'reap', 'rig']  # fixtures of test_faults_node, used here
PERIOD = 0.5  # s, the node's diagnostics_period in these tests


def timed(rig, msg_type, topic):
    """Subscribe; return the list of (monotonic arrival time, message)."""
    received = []
    rig.create_subscription(msg_type, topic, lambda m: received.append((time.monotonic(), m)),
                            10000)
    return received


def start_and_listen(install, models, rig):
    """Start the node with the default stamp policy; return (trajectories, diagnostics, node)."""
    trajectories = timed(rig, JointTrajectory, '/roll_forecast/trajectory')
    diagnostics = timed(rig, DiagnosticArray, '/diagnostics')
    node = start_node(install, models['plain'], '-p', f'diagnostics_period:={PERIOD}',
                      '-p', 'max_future_stamp:=1.0')
    wait_until_connected(rig, node)
    return trajectories, diagnostics, node


def stop_within(process):
    """SIGINT the node; return (exit code, seconds it took)."""
    start = time.monotonic()
    process.send_signal(signal.SIGINT)
    process.communicate(timeout=TIMEOUT)
    return process.returncode, time.monotonic() - start


def model_values(array):
    status = next(s for s in array.status if s.name.endswith(': model'))
    return {kv.key: kv.value for kv in status.values}


def test_a_sensor_clock_that_syncs_to_wall_time(colcon_install, models, rig):
    trajectories, diagnostics, node = start_and_listen(colcon_install, models, rig)
    publish(rig, clean_stream(0.01, 2.0), pace=1.0)  # 2 s stamped from boot (t = 0.01 s on)
    synced = time.time()
    synced_mono = time.monotonic()
    publish(rig, clean_stream(synced, 6.0), pace=1.0)  # then the driver's clock is wall time
    wait_for(lambda: trajectories and tick_of(trajectories[-1][1]) * DT > synced + 4.0, node)
    code, took = stop_within(node)
    assert code == 0 and took <= 1.0, (code, took)

    after = [(t, m) for t, m in trajectories if tick_of(m) * DT >= synced]
    first_arrival, first = after[0]
    assert tick_of(first) * DT - synced <= D * DT + 1.0  # in the stamps' clock
    assert first_arrival - synced_mono <= D * DT + 1.0  # and on the wall
    arrivals = [t for t, _ in diagnostics]
    assert max(np.diff(arrivals)) <= 2 * PERIOD, np.diff(arrivals).max()
    values = model_values(diagnostics[-1][1])
    assert int(values['clock_jumps_forward']) >= 1
    assert int(values['callbacks_over_budget']) >= 0 and float(values['tick_budget_ms']) == 20.0
    assert values['last_jump_input'] in ('imu', *(f'wave_height/{g}' for g in GAUGE_NAMES)) \
        or values['last_jump_input'].startswith('/')


def fuzzed(rng, now, count):
    """(stamp, topic, value) of malformed messages: wild stamps, impossible values."""
    events = []
    quaternions = [(0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0),
                   (0.0, 0.0, 0.0, math.inf), (1e308, 0.0, 0.0, 1.0)]
    elevations = [math.nan, math.inf, -math.inf, 1e308, -1e308]
    for _ in range(count):
        stamp = 0.0 if rng.random() < 0.1 else now + rng.uniform(-1000.0, 1000.0)
        topic = rng.choice(['imu', *GAUGE_NAMES])
        value = (quaternions[rng.integers(len(quaternions))] if topic == 'imu'
                 else elevations[rng.integers(len(elevations))])
        events.append((max(stamp, 0.0), topic, value))
    return events


def test_a_flood_of_fuzzed_messages_then_valid_data_with_faults(colcon_install, models, rig):
    trajectories, diagnostics, node = start_and_listen(colcon_install, models, rig)
    rng = np.random.default_rng(13)
    flood = fuzzed(rng, time.time(), 10000)
    flood_wall = time.time()  # a fuzzed stamp up to here + max_future_stamp is taken in
    flood_start = time.monotonic()
    for stamp, topic, value in flood:
        if topic == 'imu':
            rig.imu_pub.publish(imu_message(stamp, value))
        else:
            rig.gauge_pubs[topic].publish(gauge_message(stamp, value))
    start = time.time() + 0.3  # stamps stay within max_future_stamp of the node clock
    valid = clean_stream(start, 11.0)
    nan_at = [s for s, t, _ in valid if t == 'imu' and start + 3.0 < s < start + 3.3]
    valid = [(s, t, (math.nan, 0.0, 0.0, 1.0) if s in nan_at else v) for s, t, v in valid]
    silent = (start + 6.0, start + 7.0)  # the port gauge says nothing for 1 s
    valid = [e for e in valid if not (e[1] == 'port' and silent[0] < e[0] < silent[1])]
    publish(rig, valid, pace=1.0)
    wait_for(lambda: trajectories and tick_of(trajectories[-1][1]) * DT > start + 10.0, node)
    code, took = stop_within(node)
    assert code == 0 and took <= 1.0, (code, took)

    ticks = [tick_of(m) for _, m in trajectories]
    # No window touches a fuzzed sample the node took in (every one is malformed: it sits in
    # the grid as a rejected sample), a NaN IMU sample or the silent gauge. A fuzzed stamp
    # further ahead of the node clock than max_future_stamp never enters the grid at all.
    flood_stamps = np.sort([s for s, _, _ in flood if s <= flood_wall + 1.0])
    for k in ticks:
        low, high = np.searchsorted(flood_stamps, [(k - D) * DT, k * DT + DT])
        assert low == high, f'tick {k} forecast over a fuzzed sample'
    imu_stamps = np.array([s for s, t, _ in valid if t == 'imu'])
    assert not any(window_holds(k, imu_stamps, bad) for k in ticks for bad in nan_at)
    assert not any((k - D + 1) * DT < silent[1] and k * DT > silent[0] for k in ticks)
    # Forecasts in every valid phase: before the NaN samples, between them and the silence,
    # and after it.
    for low, high in ((start + 2.2, start + 3.0), (start + 5.5, start + 6.0),
                      (start + 9.2, start + 10.5)):
        assert any(low <= k * DT <= high for k in ticks), (low - start, high - start)
    arrivals = [t for t, _ in diagnostics if t > flood_start]
    assert max(np.diff(arrivals)) <= 2 * PERIOD, np.diff(arrivals).max()
