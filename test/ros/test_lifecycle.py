"""
The installed node as a managed (lifecycle) node, driven by lifecycle_msgs service clients here.

Real processes on loopback: the node runs as its installed executable with ``autostart:=false``;
a feeder thread in this process publishes IMU samples stamped on the node's clock (the wall
clock: no sim time) from start to end, and a probe collects the forecasts. Nothing here asserts
after a sleep: the test waits on services, on DDS matches and on messages, and the "no forecast
while not active" checks rest on the forecasts' own stamps (t0 of a tick is never earlier than
the samples its window was built from).
"""
import math
import signal
import subprocess
import threading
import time

from conftest import matched, spinning_node
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray
from test_node import D, DT, make_model
from trajectory_msgs.msg import JointTrajectory

TIMEOUT = 60
IMU_RATE = 50.0  # Hz
NODE = '/roll_forecaster'
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE_IMU = ['-p', 'qos_overrides./imu.subscription.reliability:=reliable',
                '-p', 'qos_overrides./imu.subscription.depth:=1000']
# Samples the feeder publishes in a phase that must give no forecast: a whole look-back window
# (d*dt) and one second more.
PHASE_SAMPLES = int((D * DT + 1.0) * IMU_RATE)


def start_node(install, *ros_args):
    return subprocess.Popen([str(install['lib'] / 'node'), '--ros-args', *ros_args],
                            env=install['env'], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def wait_for(condition, process, timeout=TIMEOUT):
    end = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None:
            raise AssertionError(f'node exited {process.returncode}: {process.communicate()}')
        assert time.monotonic() < end, 'timed out'
        time.sleep(0.005)


def answered(send, process, tries=12):
    """
    Return the result of ``send()``'s future, sending again if no answer came in 5 s.

    ``wait_for_service`` can return while the reply path is not matched yet (a discovery race):
    the first request is then lost and its future never completes. Only for requests that
    change nothing when repeated (queries, setting a parameter to a value); a lifecycle
    transition (``Lifecycle.change_to``) is sent once.
    """
    for _ in range(tries):
        future = send()
        try:
            wait_for(future.done, process, timeout=TIMEOUT / tries)
            return future.result()
        except AssertionError:
            if process.poll() is not None:
                raise
    raise AssertionError(f'no answer to {tries} requests')


def stop(process):
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 0, err
    return err


class Lifecycle:
    """Clients of the node's lifecycle services, on the probe node."""

    def __init__(self, probe, process, node=NODE):
        self.process = process
        self.change = probe.create_client(ChangeState, f'{node}/change_state')
        self.get = probe.create_client(GetState, f'{node}/get_state')
        self.transitions = probe.create_client(GetAvailableTransitions,
                                               f'{node}/get_available_transitions')
        for client in (self.change, self.get, self.transitions):
            assert client.wait_for_service(timeout_sec=TIMEOUT), client.srv_name
        self.state()  # a round trip before the first transition: discovery has settled

    def _call(self, client, request):
        future = client.call_async(request)
        wait_for(future.done, self.process)
        return future.result()

    def _query(self, client, request):
        return answered(lambda: client.call_async(request), self.process)

    def state(self):
        return self._query(self.get, GetState.Request()).current_state.label

    def available(self):
        answer = self._query(self.transitions, GetAvailableTransitions.Request())
        return {t.transition.label for t in answer.available_transitions}

    def change_to(self, transition):
        """Ask for ``transition``; return (success, wall time of the request, of the answer)."""
        request = ChangeState.Request(transition=Transition(id=transition))
        sent = time.time()
        success = self._call(self.change, request).success
        return success, sent, time.time()


class Feeder:
    """Publish IMU samples (a roll sine) at IMU_RATE, stamped with the wall clock, in a thread."""

    def __init__(self, probe):
        self.publisher = probe.create_publisher(Imu, '/imu', RELIABLE)
        self.sent = 0
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        message = Imu()
        message.header.frame_id = 'base_link'
        next_time = time.monotonic()
        while self.running:
            now = time.time()
            half = 0.05 * math.sin(2 * math.pi * now / 8.0)
            message.header.stamp.sec, message.header.stamp.nanosec = divmod(time.time_ns(), 10**9)
            message.orientation.x, message.orientation.w = math.sin(half), math.cos(half)
            self.publisher.publish(message)
            self.sent += 1
            next_time += 1.0 / IMU_RATE
            time.sleep(max(0.0, next_time - time.monotonic()))

    def publish_a_phase(self, process):
        """Return once a whole window and a second more of samples have been published."""
        target = self.sent + PHASE_SAMPLES
        wait_for(lambda: self.sent >= target, process)

    def close(self):
        self.running = False
        self.thread.join(timeout=5)


def t0(trajectory):
    return trajectory.header.stamp.sec + trajectory.header.stamp.nanosec * 1e-9


def test_transitions_drive_the_forecasting(colcon_install, tmp_path):
    model = make_model(tmp_path / 'roll.pt', ['roll'])
    with spinning_node('lifecycle_probe') as probe:
        arrivals = []  # (wall time of arrival, t0 of the forecast)
        probe.create_subscription(JointTrajectory, '/roll_forecast/trajectory',
                                  lambda m: arrivals.append((time.time(), t0(m))), RELIABLE)
        node = start_node(colcon_install, '-p', 'autostart:=false',
                          '-p', f'model_path:={model}', *RELIABLE_IMU)
        feeder = Feeder(probe)
        try:
            lifecycle = Lifecycle(probe, node)
            assert lifecycle.state() == 'unconfigured'
            assert lifecycle.available() == {'configure', 'shutdown'}
            feeder.publish_a_phase(node)  # unconfigured: nothing subscribes, nothing forecasts
            assert probe.count_subscribers('/imu') == 0 and not arrivals
            assert probe.count_publishers('/roll_forecast/trajectory') == 0

            assert lifecycle.change_to(Transition.TRANSITION_CONFIGURE)[0]
            assert lifecycle.state() == 'inactive'
            assert lifecycle.available() == {'activate', 'cleanup', 'shutdown'}
            # The outputs exist once configured: a consumer matches before the node activates.
            wait_for(lambda: matched(probe, '/roll_forecast/trajectory'), node)
            feeder.publish_a_phase(node)  # inactive: no forecast
            assert not arrivals and probe.count_subscribers('/imu') == 0

            figures = []
            for spell in range(2):
                success, requested, answered = lifecycle.change_to(Transition.TRANSITION_ACTIVATE)
                assert success and lifecycle.state() == 'active'
                wait_for(lambda: any(t > requested for t, _ in arrivals), node)
                first = min(t for t, _ in arrivals if t > requested)
                first_t0 = next(t0_ for t, t0_ in arrivals if t == first)
                figures.append((first - answered, first - requested))
                print(f'activation {spell + 1}: first forecast {first - answered:.3f} s after '
                      f'the activate answer ({first - requested:.3f} s after the request); '
                      f'd*dt = {D * DT:g} s, the goal d*dt + 0.5 s')
                # Its window was filled after the activation: no sample from before it.
                assert first_t0 - (D - 1) * DT > requested - 1e-3, (first_t0, requested)
                assert first - answered < D * DT + 10.0  # generous: a loaded machine
                target = len(arrivals) + 5
                wait_for(lambda: len(arrivals) >= target, node)
                assert lifecycle.available() == {'deactivate', 'shutdown'}

                success, _, deactivated = lifecycle.change_to(Transition.TRANSITION_DEACTIVATE)
                assert success and lifecycle.state() == 'inactive'
                feeder.publish_a_phase(node)  # inactive again: no forecast of a later tick
                assert not [t0_ for _, t0_ in arrivals if t0_ >= deactivated]

            assert lifecycle.change_to(Transition.TRANSITION_CLEANUP)[0]
            assert lifecycle.state() == 'unconfigured'
            wait_for(lambda: probe.count_publishers('/roll_forecast/trajectory') == 0, node)
            assert lifecycle.change_to(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)[0]
            assert lifecycle.state() == 'finalized'
            assert lifecycle.available() == set()
        finally:
            feeder.close()
            err = stop(node)
    assert 'Traceback' not in err and 'failed' not in err, err
    for line in ('configure: inactive', 'activate: active', 'deactivate: inactive',
                 'cleanup: unconfigured', 'shutdown: finalized'):
        assert line in err, err
    assert err.count(']: model window-linear d=20') == 2, err  # the ready line, each activation


def test_a_bad_parameter_or_model_fails_configure_with_one_line(colcon_install, tmp_path):
    not_a_model = tmp_path / 'notes.pt'
    not_a_model.write_text('not a model\n')
    with spinning_node('lifecycle_probe') as probe:
        node = start_node(colcon_install, '-p', 'autostart:=false', '-r', '__node:=managed',
                          '-p', f'model_path:={not_a_model}', '-p', 'max_input_staleness:=-1.0')
        try:
            lifecycle = Lifecycle(probe, node, '/managed')
            assert lifecycle.state() == 'unconfigured'
            assert not lifecycle.change_to(Transition.TRANSITION_CONFIGURE)[0]  # the parameter
            assert lifecycle.state() == 'unconfigured'
            client = AsyncParameterClient(probe, 'managed')
            assert client.wait_for_services(timeout_sec=TIMEOUT)
            result = answered(lambda: client.set_parameters(
                [Parameter('max_input_staleness', value=0.3)]), node)
            assert result.results[0].successful
            assert not lifecycle.change_to(Transition.TRANSITION_CONFIGURE)[0]  # now the model
            assert lifecycle.state() == 'unconfigured'
            assert lifecycle.available() == {'configure', 'shutdown'}
        finally:
            err = stop(node)
    failed = [line for line in err.splitlines() if 'configure failed' in line]
    assert len(failed) == 2 and 'Traceback' not in err, err
    assert 'max_input_staleness' in failed[0] and 'out of range' in failed[0], err
    assert f'{not_a_model}: not a TorchScript archive' in failed[1], err


def latched_limits(probe):
    """Subscribe to the node's latched exceedance limits; return the list of those received."""
    received = []
    probe.create_subscription(Float64MultiArray, '/roll_forecast/exceedance_limits',
                              lambda msg: received.append(msg), LATCHED)
    return received


def test_autostart_activates_and_roll_limits_are_checked(colcon_install, tmp_path):
    """The limits' checks, and the latched topic that names the exceedance rows' limits."""
    model = make_model(tmp_path / 'roll.pt', ['roll'])
    with spinning_node('lifecycle_probe') as probe:
        node = start_node(colcon_install, '-p', f'model_path:={model}')
        try:
            lifecycle = Lifecycle(probe, node)
            assert lifecycle.state() == 'active'
            client = AsyncParameterClient(probe, 'roll_forecaster')
            assert client.wait_for_services(timeout_sec=TIMEOUT)
            early = latched_limits(probe)  # after activation: the latched value, the defaults
            wait_for(lambda: early, node)
            assert list(early[0].data) == [math.radians(5.0), math.radians(10.0)]
            assert [(d.label, d.size) for d in early[0].layout.dim] == [('limit', 2)]

            def set_limits(limits):
                return answered(lambda: client.set_parameters(
                    [Parameter('roll_limits', value=limits)]), node).results[0]

            assert set_limits([0.05, 0.1, 0.2]).successful
            wait_for(lambda: list(early[-1].data) == [0.05, 0.1, 0.2], node)
            refused = set_limits([0.1, 0.1])
            assert not refused.successful and 'distinct' in refused.reason
            assert not set_limits([-0.1]).successful
            assert not set_limits([0.01 * (i + 1) for i in range(9)]).successful
            limits, autostart = answered(
                lambda: client.get_parameters(['roll_limits', 'autostart']), node).values
            assert list(limits.double_array_value) == [0.05, 0.1, 0.2] and autostart.bool_value
            late = latched_limits(probe)  # a consumer that comes later reads the rows' limits
            wait_for(lambda: late, node)
            assert list(late[0].data) == [0.05, 0.1, 0.2] and late[0].layout.dim[0].size == 3
            # Nothing was sent for the refused values (a set sent again sends its value again).
            assert all(list(m.data) == [0.05, 0.1, 0.2] for m in early[1:])
        finally:
            err = stop(node)
    assert ']: model window-linear' in err and ']: configure: ' not in err, err
