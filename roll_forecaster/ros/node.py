"""
The real-time roll forecaster: an rclpy node around the model artifact and the grid core.

It subscribes to ``imu`` and ``wave_height/<gauge>`` (sensor-data QoS with depth 50, overridable
by the standard ``qos_overrides`` parameters), places the channels on the model grid by header
stamps (``roll_forecaster.grid``, the same code the offline tools use) and at every grid tick whose
window all channels cover publishes ``roll_forecast`` and ``roll_forecast/trajectory``
(reliable, depth 10), and ``roll_forecast/interval`` when the model carries calibrated
intervals. d, p, dt and the channel order come from the model's metadata only. Inference runs on
one thread, without autograd, into a preallocated input tensor, at most one model call per
message callback. Invalid samples (``roll_forecaster.input_checks``) are kept as NaN, so no
forecast is ever made from a window that holds one; ``/diagnostics`` says what was rejected.

A managed (lifecycle) node (the standard ``~/change_state``, ``~/get_state`` and
``~/get_available_transitions`` services); an adapter, read top to bottom. Created, it declares
its parameters (``roll_forecaster.ros.parameters``). ``configure`` reads and checks them, builds
the ROS-free forecaster (``roll_forecaster.forecast.live``: the experts loaded and checked) and
the outputs, lifecycle publishers (``roll_forecaster.ros.publishing``); a bad parameter or model
fails it with a one-line reason, unconfigured. ``activate`` subscribes to the inputs and starts
the ``/diagnostics`` timer (``roll_forecaster.ros.diagnostics``: only while active); the
buffers, and any adaptive learning with them, are reset at every ``activate`` after the first,
so no window spans an inactive gap. ``deactivate`` unsubscribes and stops the timer;
``cleanup`` and ``shutdown`` release the forecaster and the publishers too. ``autostart``
(default) configures and activates at start, and a failure exits 2 with its reason. Each message
callback decodes its message, pushes the sample and publishes the forecasts it allows; a
parameter set at run time reaches the piece it sets. ``main`` spins the node between the
process helpers (``roll_forecaster.ros.process``).
"""

import struct
import sys
import time
import traceback

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from roll_forecaster import cli, threads
from roll_forecaster.data import bagio, cdr
from roll_forecaster.forecast import live
from roll_forecaster.forecast.feed import TICKS_PER_SAMPLE
from roll_forecaster.ros import process
from roll_forecaster.ros.diagnostics import Diagnostics
from roll_forecaster.ros.executor import LeanExecutor
from roll_forecaster.ros.parameters import (apply_parameter, check_parameter,
                                            declare_parameters, forecaster_arguments,
                                            read_parameters)
from roll_forecaster.ros.publishing import ForecastOutputs
from roll_forecaster.ros.signals import SignalStop
from sensor_msgs.msg import Imu

OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
# The exceedance limits: the last value kept for subscribers that come later (latched).
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Sensor-data QoS (best effort, volatile, keep last), with a history of 50 instead of 5: a stall
# of the node (a busy core, a page fault) up to 0.5 s of a 100 Hz IMU then loses no sample, where
# a lost run of samples longer than dt blocks d windows (d ticks without a forecast).
INPUT_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
WARN_THROTTLE = 5.0  # s between repeated log lines about the same kind of bad input
# The longest the spin waits without returning to Python: a node with a stopped clock (sim time
# after a replay) and silent inputs has nothing else to wake it, should a signal's wake be missed.
WAKE_PERIOD = 0.5  # s
# rclpy's default QoS event handlers (incompatible QoS or type warnings) are two waitables per
# publisher and subscription, which an executor re-adds to the wait set at every wake (18 of
# this node's 34 entities). The peer across a mismatch still warns, and /diagnostics names the
# publishers of an input that delivers nothing.
PUBLISHER_EVENTS = PublisherEventCallbacks(use_default_callbacks=False)
SUBSCRIPTION_EVENTS = SubscriptionEventCallbacks(use_default_callbacks=False)
EXECUTORS = {'lean': LeanExecutor, 'rclpy': SingleThreadedExecutor}
# What a user can fix (a parameter, a file): a failed transition with its one-line reason.
USER_ERRORS = (cli.UserError, FileNotFoundError, PermissionError, IsADirectoryError)
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE
REACHES = {'configure': 'inactive', 'activate': 'active', 'deactivate': 'inactive',
           'cleanup': 'unconfigured', 'shutdown': 'finalized'}


class RollForecaster(LifecycleNode):
    """Forecast roll p steps ahead at every grid tick from live IMU and wave gauge topics."""

    def __init__(self):
        super().__init__('roll_forecaster')
        self.forecaster = self.outputs = self.diagnostics = self.diagnostics_timer = None
        self.refused = None  # {name: reason} of the values refused at declaration
        self.topics, self.subscriptions_by_channel, self.publishers_made = {}, {}, []
        self.active = self.was_active = self.autostarting = False
        self.failed = None  # what failed the last transition that failed
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._choose_clock)
        self.refused = declare_parameters(self)
        self.autostart = self.get_parameter('autostart').value

    def start(self):
        """Configure and activate (``autostart``); raise what failed, as before the lifecycle."""
        self.autostarting = True  # the caller reports a failure (one line on stderr, exit 2)
        try:
            for trigger in (self.trigger_configure, self.trigger_activate):
                if trigger() != SUCCESS:
                    raise self.failed
        finally:
            self.autostarting = False

    def _transition(self, name, step, undo=None):
        """Run ``step``: SUCCESS, or ``undo``, the reason logged and FAILURE (ERROR: a bug)."""
        try:
            step()
        except Exception as error:  # what fails a transition; autostart raises it again
            if undo is not None:
                undo()
            self.failed, user = error, isinstance(error, USER_ERRORS)
            reason = (f'{error.strerror}: {error.filename}' if isinstance(error, OSError)
                      else str(error)) if user else traceback.format_exc().rstrip()
            if not self.autostarting:  # autostart: main prints it as cli.run_main does
                self.get_logger().error(f'{name} failed: {reason}')
            return FAILURE if user else TransitionCallbackReturn.ERROR
        if not self.autostarting:
            self.get_logger().info(f'{name}: {REACHES[name]}')
        return SUCCESS

    def on_configure(self, state):
        """Read and check the parameters, load and check the experts, create the outputs."""
        return self._transition('configure', self._configure, self._release)

    def on_activate(self, state):
        """Subscribe to the inputs and start the diagnostics: forecasting starts."""
        result = self._transition('activate', self._activate, self._stop_forecasting)
        if result != SUCCESS:
            return result
        result = super().on_activate(state)  # the publishers are enabled from here on
        self.outputs.publish_limits()
        return result

    def on_deactivate(self, state):
        """Stop forecasting: no subscription, no diagnostics (buffers reset at activate)."""
        result = self._transition('deactivate', self._stop_forecasting)
        return super().on_deactivate(state) if result == SUCCESS else result

    def on_cleanup(self, state):
        """Release the forecaster, the outputs and every timer and subscription."""
        return self._transition('cleanup', self._release)

    def on_shutdown(self, state):
        """Release everything, from whatever state (finalized: the process waits for a signal)."""
        return self._transition('shutdown', self._release)

    def on_error(self, state):
        """Release everything after a transition raised: back to unconfigured."""
        self._release()
        return SUCCESS

    def _configure(self):
        value = read_parameters(self, self.refused)
        self.forecaster = live.LiveForecaster(*forecaster_arguments(value))
        fc = self.forecaster
        for expert in fc.candidates:  # a file run through torch says so, once
            if expert.load_warning:
                self.get_logger().warning(expert.load_warning)
        self._choose_clock()
        self.meta, self.p, self.dt = fc.meta, fc.p, fc.dt
        self.diagnostics = Diagnostics(self.get_fully_qualified_name(), value['tick_budget'])
        self.outputs = ForecastOutputs(self._publisher, value['forecast_topic'], fc,
                                       value['publish_trajectory'])
        self.diagnostics_pub = self._publisher(DiagnosticArray, '/diagnostics')
        self.inputs_logged = self.was_active = False
        self.left_out_logged = set()
        self._log_left_out()
        process.release_startup_memory()

    def _choose_clock(self, parameters=()):
        """
        Give the stamp check the node's clock: the system clock, or the ROS clock in sim time.

        The check reads the clock for every sample. ROS time without sim time is the system
        clock (CLOCK_REALTIME, as ``time.time_ns``), read in a tenth of the rcl call (rclpy's
        clock handle: 10 against 1 µs here, after the 10 ms between two IMU messages); with
        ``use_sim_time`` it is the rcl clock, which follows /clock. Set again after every
        parameter change of ``use_sim_time`` (rclpy's time source has switched by then).
        """
        fc = self.forecaster
        if fc is None or (parameters and all(p.name != 'use_sim_time' for p in parameters)):
            return
        clock = self.get_clock()
        if clock.ros_time_is_active:
            handle = clock.handle
            fc.intake.clock = lambda: handle.get_now().nanoseconds * 1e-9
        else:
            fc.intake.clock = lambda: time.time_ns() * 1e-9

    def _activate(self):
        fc = self.forecaster
        if self.was_active:
            fc.restart()  # a window never spans the inactive gap
        self.was_active = self.active = True
        self.subscribe(self.get_parameter('imu_topic').value,
                       self.get_parameter('wave_height_topic').value)
        self.diagnostics.start_period(fc)
        self.diagnostics_timer = self.create_timer(
            self.get_parameter('diagnostics_period').value, self.diagnose)
        self._log_ready()

    def _stop_forecasting(self):
        """Destroy the subscriptions and the diagnostics timer."""
        self.active = False
        for subscription in self.subscriptions_by_channel.values():
            self.destroy_subscription(subscription)
        self.subscriptions_by_channel = {}
        if self.diagnostics_timer is not None:
            self.destroy_timer(self.diagnostics_timer)
            self.diagnostics_timer = None

    def _release(self):
        """Stop forecasting, destroy the publishers and forget the forecaster."""
        self._stop_forecasting()
        for publisher in self.publishers_made:
            self.destroy_lifecycle_publisher(publisher)
        self.publishers_made = []
        self.forecaster = self.outputs = self.diagnostics = self.diagnostics_pub = None
        self.topics = {}

    def _publisher(self, message_type, topic, latched=False):
        publisher = self.create_lifecycle_publisher(
            message_type, topic, LATCHED_QOS if latched else OUTPUT_QOS,
            event_callbacks=PUBLISHER_EVENTS)
        self.publishers_made.append(publisher)
        return publisher

    def subscribe(self, imu_topic, wave_height_topic):
        """(Re-)subscribe to the inputs."""
        for subscription in self.subscriptions_by_channel.values():
            self.destroy_subscription(subscription)
        qos_options = QoSOverridingOptions.with_default_policies()
        gauges = self.forecaster.gauges
        topics = {'roll': imu_topic, 'roll_rate': imu_topic}  # the gyro rides on the IMU
        topics.update({f'wave_{g}': f'{wave_height_topic}/{g}' for g in gauges})
        self.subscriptions_by_channel = {'roll': self.create_subscription(
            Imu, imu_topic, self._decoding('roll', bagio.IMU_TYPE, cdr.imu, self._on_imu),
            INPUT_QOS, qos_overriding_options=qos_options,
            event_callbacks=SUBSCRIPTION_EVENTS, raw=True)}
        for gauge in gauges:
            channel = f'wave_{gauge}'
            self.subscriptions_by_channel[channel] = self.create_subscription(
                PointStamped, topics[channel],
                self._decoding(channel, bagio.POINT_TYPE, cdr.point,
                               self._gauge_callback(channel)),
                INPUT_QOS, qos_overriding_options=qos_options,
                event_callbacks=SUBSCRIPTION_EVENTS, raw=True)
        self.topics = topics

    def _decoding(self, channel, type_name, decode, callback):
        """
        Wrap ``callback`` to take the serialized message (a raw subscription) and decode it.

        ``decode`` (``roll_forecaster.data.cdr``) reads only the fields the node uses from the
        CDR bytes: 1-2 µs a message, where rosbags' full decode took 8 µs for an Imu and
        rclpy's message classes 19 µs. ``callback`` gets those fields.
        """
        clock = time.perf_counter
        diagnostics = self.diagnostics

        def on_message(data):
            start = clock()
            try:
                fields = decode(data)
            except (ValueError, struct.error) as error:  # a payload that is no such message
                self.forecaster.count_undecodable(channel, f'undecodable {type_name}: {error}')
                self._warn_rejected(channel, f'undecodable {type_name}: {error}')
            else:
                callback(*fields)
            elapsed = clock() - start
            if elapsed > diagnostics.tick_budget:  # the watchdog: counted, reported as WARN
                diagnostics.count_over_budget(elapsed)
        return on_message

    def _on_imu(self, stamp, x, y, z, w, orientation_cov0, rate_x, rate_cov0):
        if orientation_cov0 == -1.0:
            return  # REP-145: this IMU gives no orientation
        # REP-145: a covariance of -1 says the IMU gives no angular velocity.
        rate = None if rate_cov0 == -1.0 else rate_x
        fc = self.forecaster
        if fc.hold('roll', stamp, fc.push_imu, stamp, x, y, z, w, rate):
            return  # it completes no window: pushed with the sample that does
        self._release_held('roll', fc.push_imu, stamp, x, y, z, w, rate)
        self._publish_due()

    def _gauge_callback(self, channel):
        fc = self.forecaster
        push = fc.push_gauge

        def on_gauge(stamp, elevation):
            if fc.hold(channel, stamp, push, channel, stamp, elevation):
                return
            self._release_held(channel, push, channel, stamp, elevation)
            self._publish_due()
        return on_gauge

    def _warn_rejected(self, channel, reason):
        self.get_logger().warning(f'{self.topics[channel]}: sample rejected: {reason}',
                                  throttle_duration_sec=WARN_THROTTLE)

    def _release_held(self, *sample):
        """Push the samples held back (``LiveForecaster.hold``), then ``sample``; log them."""
        for channel, reason, restarted in self.forecaster.release(*sample):
            self._pushed(channel, reason, restarted)

    def _pushed(self, channel, reason, restarted):
        """Log what the forecaster made of a sample."""
        if reason:
            self._warn_rejected(channel, reason)
        if restarted:
            self.get_logger().warning(
                f'{self.topics[channel]}: stamp went back in time; buffers reset',
                throttle_duration_sec=WARN_THROTTLE)

    def _publish_due(self):
        """Publish the forecasts the samples in allow."""
        fc = self.forecaster
        if fc.chosen and not self.inputs_logged:
            self._log_ready()
            self.outputs.make_messages()  # the experts' count is known now
        not_finite = fc.not_finite
        for _ in range(TICKS_PER_SAMPLE):  # a sensor slower than the grid: several ticks
            tick = fc.forecast()
            if tick is None:
                break
            self.outputs.publish(tick, fc.roll)
            fc.learn()  # the truths that matured at this tick: after the forecast is out
        if fc.not_finite != not_finite:
            self.get_logger().error('the model returned a non-finite forecast; not published',
                                    throttle_duration_sec=WARN_THROTTLE)

    def _log_left_out(self):
        for name, why in self.forecaster.left_out.items():
            if name not in self.left_out_logged:
                self.left_out_logged.add(name)
                self.get_logger().warning(f'expert {name} left out: {why}')

    def _log_ready(self):
        """Say what forecasts, from which inputs (once they are chosen)."""
        fc = self.forecaster
        if not fc.chosen:
            rls = fc.settings.rls_expert or fc.settings.rls_stacked
            self.get_logger().info(
                f'waiting for inputs {self.topics} (the first {fc.settings.input_settle:g} s of '
                f'IMU stamps choose those present); experts: '
                f"{[e.name for e in fc.candidates] or 'none'}{' and in-situ RLS' if rls else ''}"
                f'; p={self.p} dt={self.dt}')
            return
        self.inputs_logged = True
        self._log_left_out()
        if fc.adaptive:
            self.get_logger().info(
                f'inputs present: {list(fc.inputs_present)} of {list(fc.inputs)}')
        if fc.stalled:
            self.get_logger().error(fc.stalled)
            return
        inputs = {c: self.topics[c] for c in fc.channels}
        self.get_logger().info(
            f"model {fc.meta['arch']} "
            f'd={fc.d} p={self.p} dt={self.dt} channels={list(fc.channels)} from '
            f'{fc.model_path}; experts {fc.names}; runtime {fc.runtime_note}; inputs {inputs}; '
            f'intervals: {fc.interval_source()}')

    def _on_set_parameters(self, parameters):
        fc = self.forecaster  # None while declaring and while unconfigured: configure reads them
        for parameter in parameters:
            reason = check_parameter(parameter.name, parameter.value,
                                     None if fc is None else fc.meta)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        if fc is not None and fc.intake.held:  # the samples before the change go in first
            self._release_held()
            if self.active:
                self._publish_due()
        for parameter in parameters:
            if self.refused is not None:  # after the declarations: a value set takes it back
                self.refused.pop(parameter.name, None)
            if fc is not None:
                apply_parameter(self, parameter.name, parameter.value)
        return SetParametersResult(successful=True)

    def diagnose(self):
        """Publish the /diagnostics of the period since the last (the timer, while active)."""
        self._release_held()  # every sample received is counted (and forecast from)
        self._publish_due()
        now = self.get_clock().now().nanoseconds * 1e-9
        staleness_limit = self.get_parameter('max_input_staleness').value
        self.diagnostics_pub.publish(self.diagnostics.report(
            self.forecaster, self.topics, now, self.get_clock().now().to_msg(), staleness_limit,
            self.count_publishers))


@cli.run_main
def main(argv=None):
    """Run the node until SIGINT/SIGTERM (exit 0); autostart: a bad model or parameter exits 2."""
    args = sys.argv if argv is None else ['node', *argv]
    parser = cli.parser(__doc__.strip().splitlines()[0] + ' Configure it with --ros-args '
                        '(-p name:=value, --params-file config/roll_forecaster.yaml, -r remaps).')
    parser.add_argument('--executor', choices=EXECUTORS, default='lean',
                        help='lean: roll_forecaster.ros.executor.LeanExecutor (less CPU); '
                        "rclpy: rclpy's SingleThreadedExecutor (default: %(default)s)")
    options = parser.parse_args(remove_ros_args(args)[1:])
    threads.limit()  # one BLAS/OpenMP thread, also when main is called without the entry module
    process.prepare()  # every thread's stack on a fatal signal
    stop = SignalStop()  # before rclpy.init: the signals end the spin in order (ros/signals.py)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = EXECUTORS[options.executor]()
    try:
        node = RollForecaster()
        if node.autostart:
            node.start()  # configure and activate; a failure exits 2 with its reason
        stop.wake_on(node)
        executor.add_node(node)
        stop.spin(executor, WAKE_PERIOD)
    except ExternalShutdownException:
        pass
    finally:
        process.bound_shutdown()  # should rclpy's teardown block: every stack, then exit 1
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    process.exit_now(0)


if __name__ == '__main__':
    sys.exit(main())
