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
"""

import ctypes
import ctypes.util
import faulthandler
import math
import pathlib
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
import rclpy
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
import rclpy.logging
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from rclpy.validate_topic_name import validate_topic_name
from roll_forecaster import ALL_CHANNELS, CHANNELS, cli, GAUGES
from roll_forecaster.data import bagio, grid, input_checks
from roll_forecaster.forecast import live
from roll_forecaster.ros import install, outputs
from roll_forecaster.ros.executor import LeanExecutor
from roll_forecaster.ros.signals import SignalStop
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray
import torch
from trajectory_msgs.msg import JointTrajectory

DEFAULT_MODEL = 'convlstmpnet_d20_p20.pt'
TYPESTORE = outputs.TYPESTORE  # rosbags' Jazzy types: the inputs' decoder, the outputs' encoder
OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
# Sensor-data QoS (best effort, volatile, keep last), with a history of 50 instead of 5: a stall
# of the node (a busy core, a page fault) up to 0.5 s of a 100 Hz IMU then loses no sample, where
# a lost run of samples longer than dt blocks d windows (d ticks without a forecast).
INPUT_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
WARN_THROTTLE = 5.0  # s between repeated log lines about the same kind of bad input
SHUTDOWN_DEADLINE = 10.0  # s from the end of the spin to the end of the process, at most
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
# Parameters that are settings of the ROS-free forecaster (roll_forecaster.forecast.live).
SETTINGS = ('runtime', 'gauge_names', 'channels', 'dt', 'lookback', 'horizon', 'input_settle',
            'max_input_staleness', 'gap_factor', 'max_roll', 'max_wave_elevation',
            'gauge_frozen_after', 'interval_level', 'max_future_stamp', 'rls_expert',
            'rls_long', 'rls_stacked', 'rls_forgetting', 'rls_ridge', 'rls_warmup',
            'mixture_discount', 'mixture_eta_scale', 'mixture_scale_free', 'mixture_warmup',
            'interval_adapt_rate', 'interval_warmup')
DEFAULT_EXPERTS = list(live.SHIPPED_EXPERTS)
DEFAULTS = live.Settings()


def default_model_path():
    """Return the shipped all-heading model: package share first, then the source tree."""
    return install.shipped_model(DEFAULT_MODEL)


def _descriptor(description, read_only=True, low=None, high=None):
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


PARAMETERS = {
    'model_path': ('', _descriptor(
        'one TorchScript model artifact, run alone (static); empty: the adaptive mixture of '
        'expert_models')),
    'expert_models': (DEFAULT_EXPERTS, _descriptor(
        'model artifacts of the adaptive mixture (paths, or names under the share models/); '
        'the first is the start; all with one dt and p; [] for the in-situ RLS experts alone '
        '(a ship without a trained model)')),
    'channels': (list(CHANNELS), _descriptor(
        f'inputs this vessel may have, from {list(ALL_CHANNELS)} (roll_rate: the IMU '
        'angular_velocity.x); adaptive: the node uses those that deliver in the first '
        'input_settle s, leaves out each expert that needs another, and the RLS experts use '
        'them all')),
    'dt': (DEFAULTS.dt, _descriptor(
        's: grid step when no model artifact fixes it (expert_models:=[])', low=1e-3, high=10.0)),
    'lookback': (DEFAULTS.lookback, _descriptor(
        'look-back steps d of the RLS experts when no model artifact fixes it')),
    'horizon': (DEFAULTS.horizon, _descriptor(
        'forecast steps p when no model artifact fixes it')),
    'input_settle': (DEFAULTS.input_settle, _descriptor(
        's of IMU stamps watched before the adaptive node chooses the inputs present',
        low=0.0, high=600.0)),
    'gap_factor': (DEFAULTS.gap_factor, _descriptor(
        "a spacing above this many of an input's nominal sample intervals (its running median) "
        'is a dropout, never interpolated over', low=1.0, high=100.0)),
    'interval_warmup': (DEFAULTS.interval_warmup, _descriptor(
        'adaptive intervals without a calibration: matured errors per step that start them')),
    'rls_expert': (True, _descriptor(
        'adaptive: add the in-situ recursive-least-squares ARX expert')),
    'rls_long': (True, _descriptor(
        'adaptive: add the in-situ RLS ARX on two look-back windows back to back (2d steps; '
        'it nests the ARX; needs rls_expert and d = p)')),
    'rls_stacked': (True, _descriptor(
        "adaptive: add the in-situ RLS expert on the window and the model experts' forecasts "
        '(linear stacking)')),
    'rls_forgetting': (DEFAULTS.rls_forgetting, _descriptor(
        'forgetting factor of the RLS expert, (0, 1]', low=0.9, high=1.0)),
    'rls_ridge': (DEFAULTS.rls_ridge, _descriptor(
        'ridge of the RLS prior (P = I / ridge)', low=1e-6, high=1e6)),
    'mixture_discount': (DEFAULTS.mixture_discount, _descriptor(
        "per-tick discount of the experts' squared errors, (0, 1]", low=0.9, high=1.0)),
    'rls_warmup': (DEFAULTS.rls_warmup, _descriptor(
        'RLS updates before the RLS expert joins the mixture (level with the best expert)')),
    'mixture_eta_scale': (DEFAULTS.mixture_eta_scale, _descriptor(
        'learning rate of the exponential weights, in units of 1 / (8 s) with s the best '
        "expert's discounted mean squared error (mixture_scale_free) or R^2 (largest roll "
        'seen, squared)', low=1e-3, high=1e4)),
    'mixture_scale_free': (DEFAULTS.mixture_scale_free, _descriptor(
        "learning rate per step from the best expert's error (true) or from the roll range "
        '(false: the exp-concave rate with its regret bound at mixture_eta_scale 1)')),
    'mixture_warmup': (DEFAULTS.mixture_warmup, _descriptor(
        'matured truths per step before the weights leave the first expert')),
    'interval_adapt_rate': (DEFAULTS.interval_adapt_rate, _descriptor(
        'adaptive intervals: quantile-tracking step as a fraction of the start quantile',
        low=1e-4, high=1.0)),
    'runtime': ('auto', _descriptor(
        'inference runtime: auto (ONNX Runtime when it reproduces the TorchScript output, '
        'else TorchScript), onnxruntime or torchscript')),
    'imu_topic': ('imu', _descriptor(
        'sensor_msgs/Imu input; roll from the orientation', read_only=False)),
    'wave_height_topic': ('wave_height', _descriptor(
        'prefix of the PointStamped gauge inputs <prefix>/<gauge>, elevation in point.z',
        read_only=False)),
    'gauge_names': (list(GAUGES), _descriptor('wave gauges to subscribe to')),
    'forecast_topic': ('roll_forecast', _descriptor(
        'Float64MultiArray output; the JointTrajectory goes to <forecast_topic>/trajectory')),
    'max_input_staleness': (grid.DEFAULT_MAX_GAP, _descriptor(
        's: the longest spacing of samples ever interpolated over (the ceiling of the gap '
        'rule), and the age at which /diagnostics calls an input dropped out', read_only=False,
        low=0.01, high=10.0)),
    'max_roll': (input_checks.DEFAULT_MAX_ROLL, _descriptor(
        'rad: an IMU roll beyond this is rejected as physically impossible', read_only=False,
        low=0.1, high=math.pi)),
    'max_wave_elevation': (input_checks.DEFAULT_MAX_ELEVATION, _descriptor(
        'm: a gauge elevation beyond this is rejected as physically impossible',
        read_only=False, low=0.01, high=1000.0)),
    'gauge_frozen_after': (input_checks.DEFAULT_FROZEN_AFTER, _descriptor(
        's: a gauge repeating one value this long is frozen; its samples are rejected',
        read_only=False, low=0.05, high=60.0)),
    'interval_level': (0.9, _descriptor(
        'coverage of the interval published on <forecast_topic>/interval; static: a level '
        'the model was calibrated for; adaptive: any level', read_only=False, low=0.01,
        high=0.99)),
    'max_future_stamp': (DEFAULTS.max_future_stamp, _descriptor(
        's: a header stamp further ahead of the node clock (sim time with use_sim_time) is '
        'rejected; a stamp that is not positive or not finite always is', read_only=False,
        low=0.0, high=1e9)),
    'tick_budget': (0.02, _descriptor(
        's: a message callback (decode, checks, at most one forecast and its publication) '
        'taking longer is counted and reported as WARN in /diagnostics', read_only=False,
        low=1e-4, high=10.0)),
    'publish_trajectory': (True, _descriptor(
        'also publish the stamped JointTrajectory', read_only=False)),
    'diagnostics_period': (1.0, _descriptor(
        's between /diagnostics messages', read_only=False, low=0.1, high=60.0)),
}


def check_parameter(name, value, meta=None):
    """Return why ``value`` is not acceptable for parameter ``name``, or None."""
    if value is None and isinstance(PARAMETERS.get(name, (None,))[0], list):
        value = []  # -p name:=[] is an untyped empty list (rclpy: not set)
    if name in ('imu_topic', 'wave_height_topic', 'forecast_topic'):
        try:
            validate_topic_name(value)
        except Exception as error:  # rclpy raises InvalidTopicNameException with the reason
            return f'{name}: {error}'.splitlines()[0]
    if name == 'model_path' and value and not pathlib.Path(value).is_file():
        return f'model_path {value!r} is not a file'
    return live.check_setting(name, value, meta)


class RollForecaster(Node):
    """Forecast roll p steps ahead at every grid tick from live IMU and wave gauge topics."""

    def __init__(self):
        super().__init__('roll_forecaster')
        self.forecaster = None  # until the parameters are declared and the model is loaded
        self.add_on_set_parameters_callback(self._on_set_parameters)
        value = {}
        for name, (default, descriptor) in PARAMETERS.items():
            try:
                self.declare_parameter(name, default, descriptor)
                value[name] = self.get_parameter(name).value
            except ParameterUninitializedException:  # -p name:=[] (an untyped empty list)
                if not isinstance(default, list):
                    raise cli.UserError(f'parameter {name} has no value') from None
                value[name] = []
            except (InvalidParameterTypeException, InvalidParameterValueException) as error:
                raise cli.UserError(str(error).splitlines()[0]) from None
        for name in ('channels', 'lookback', 'horizon', 'interval_warmup', 'rls_warmup'):
            reason = check_parameter(name, value[name])
            if reason:
                raise cli.UserError(reason)
        settings = live.Settings(**{name: value[name] for name in SETTINGS})
        settings.gauge_names, settings.channels = tuple(settings.gauge_names), tuple(
            settings.channels)
        if value['model_path']:
            settings.rls_expert = settings.rls_stacked = settings.rls_long = False
            models = [value['model_path']]
        else:
            models = [install.shipped_model(name) for name in value['expert_models']]
        self.forecaster = live.LiveForecaster(models, settings)
        fc = self.forecaster
        clock = self.get_clock()
        fc.clock = lambda: clock.now().nanoseconds * 1e-9
        self.meta, self.p, self.dt = fc.meta, fc.p, fc.dt
        self.dt_ns = round(self.dt * 1e9)
        self.publish_trajectory = value['publish_trajectory']
        self.tick_budget = value['tick_budget']
        self.over_budget = 0  # message callbacks (each at most one tick) over tick_budget
        self.over_budget_total = 0
        self.over_budget_longest = 0.0
        self.jumps_reported = 0
        self.rate_since = time.monotonic()
        self.topics = {}
        self.subscriptions_by_channel = {}
        self._subscribe(value['imu_topic'], value['wave_height_topic'])
        self.forecast_pub = self._publisher(Float64MultiArray, value['forecast_topic'])
        self.trajectory_pub = self._publisher(
            JointTrajectory, value['forecast_topic'] + '/trajectory')
        self.interval_pub = None
        if fc.intervals is not None or fc.adaptive:
            self.interval_pub = self._publisher(
                Float64MultiArray, value['forecast_topic'] + '/interval')
        self.weights_pub = None
        if fc.adaptive:
            self.weights_pub = self._publisher(
                Float64MultiArray, value['forecast_topic'] + '/expert_weights')
        self._make_output_messages()
        self.diagnostics_pub = self._publisher(DiagnosticArray, '/diagnostics')
        self.diagnostics_timer = self.create_timer(value['diagnostics_period'], self._diagnose)
        self.inputs_logged = False
        if fc.chosen:
            self._log_ready()
        else:
            rls = fc.settings.rls_expert or fc.settings.rls_stacked
            self.get_logger().info(
                f'waiting for inputs {self.topics} (the first {fc.settings.input_settle:g} s of '
                f'IMU stamps choose those present); experts: '
                f"{[e.name for e in fc.candidates] or 'none'}{' and in-situ RLS' if rls else ''}"
                f'; p={self.p} dt={self.dt}')
        self.left_out_logged = set()
        self._log_left_out()

    def _log_left_out(self):
        for name, why in self.forecaster.left_out.items():
            if name not in self.left_out_logged:
                self.left_out_logged.add(name)
                self.get_logger().warning(f'expert {name} left out: {why}')

    def _log_ready(self):
        """Say what forecasts, from which inputs (once they are chosen)."""
        fc = self.forecaster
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

    def _publisher(self, message_type, topic):
        return self.create_publisher(
            message_type, topic, OUTPUT_QOS, event_callbacks=PUBLISHER_EVENTS)

    def _make_output_messages(self):
        """Serialize the output messages once; each tick only writes its numbers into them."""
        p, experts = self.p, max(len(self.forecaster.names), 1)
        self.forecast_out = outputs.float64_array([('horizon', p, p)], p)
        self.interval_out = outputs.float64_array(
            [('bound', 2, 2 * p), ('horizon', p, p)], 2 * p)
        self.weights_out = outputs.float64_array(
            [('expert', experts, experts * p), ('horizon', p, p)], experts * p)
        self.trajectory_out = outputs.trajectory('roll', 'base_link', self.dt_ns, p)

    def _subscribe(self, imu_topic, wave_height_topic):
        """(Re-)subscribe to the inputs; a new source never shares a window with the old one."""
        for subscription in self.subscriptions_by_channel.values():
            self.destroy_subscription(subscription)
        qos_options = QoSOverridingOptions.with_default_policies()
        gauges = self.forecaster.gauges
        topics = {'roll': imu_topic}
        topics.update({f'wave_{g}': f'{wave_height_topic}/{g}' for g in gauges})
        self.subscriptions_by_channel = {'roll': self.create_subscription(
            Imu, imu_topic, self._decoding('roll', bagio.IMU_TYPE, self._on_imu),
            INPUT_QOS, qos_overriding_options=qos_options,
            event_callbacks=SUBSCRIPTION_EVENTS, raw=True)}
        for gauge in gauges:
            channel = f'wave_{gauge}'
            self.subscriptions_by_channel[channel] = self.create_subscription(
                PointStamped, topics[channel],
                self._decoding(channel, bagio.POINT_TYPE, self._gauge_callback(channel)),
                INPUT_QOS, qos_overriding_options=qos_options,
                event_callbacks=SUBSCRIPTION_EVENTS, raw=True)
        if self.topics:
            self.forecaster.restart()
        self.topics = topics

    def _decoding(self, channel, type_name, callback):
        """
        Wrap ``callback`` to take the serialized message (a raw subscription) and decode it.

        rosbags' CDR decoder, the one the bag tools use, gives the same fields as rclpy's
        message classes in about half the time (8 against 19 µs for an Imu); a no-op node on
        LeanExecutor used about 1.5 points less of a core at 100 Hz decoding this way.
        """
        decode = TYPESTORE.deserialize_cdr
        clock = time.perf_counter

        def on_message(data):
            start = clock()
            try:
                message = decode(data, type_name)
            except Exception as error:  # rosbags raises several kinds on a malformed payload
                self.forecaster.count_undecodable(channel, f'undecodable {type_name}: {error}')
                self._warn_rejected(channel, f'undecodable {type_name}: {error}')
            else:
                callback(message)
            elapsed = clock() - start
            if elapsed > self.tick_budget:  # the watchdog: counted, reported as WARN
                self.over_budget += 1
                self.over_budget_longest = max(self.over_budget_longest, elapsed)
        return on_message

    def _on_set_parameters(self, parameters):
        fc = self.forecaster
        for parameter in parameters:
            reason = check_parameter(parameter.name, parameter.value,
                                     None if fc is None else fc.meta)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        for parameter in parameters:
            if fc is None:
                break  # still declaring: __init__ reads the values itself
            if parameter.name == 'max_input_staleness':
                fc.set_max_input_staleness(parameter.value)
            elif parameter.name == 'tick_budget':
                self.tick_budget = parameter.value
            elif parameter.name == 'publish_trajectory':
                self.publish_trajectory = parameter.value
            elif parameter.name == 'diagnostics_period':
                self.diagnostics_timer.cancel()
                self.destroy_timer(self.diagnostics_timer)
                self.diagnostics_timer = self.create_timer(parameter.value, self._diagnose)
            elif parameter.name == 'max_future_stamp':
                fc.settings.max_future_stamp = parameter.value
            elif parameter.name == 'max_wave_elevation':
                fc.settings.max_wave_elevation = parameter.value
            elif parameter.name == 'max_roll':
                fc.settings.max_roll = parameter.value
            elif parameter.name == 'gauge_frozen_after':
                fc.set_gauge_frozen_after(parameter.value)
            elif parameter.name == 'interval_level':
                fc.set_interval_level(parameter.value)
            elif parameter.name == 'imu_topic':
                self._subscribe(parameter.value, self.get_parameter('wave_height_topic').value)
            elif parameter.name == 'wave_height_topic':
                self._subscribe(self.get_parameter('imu_topic').value, parameter.value)
        return SetParametersResult(successful=True)

    @staticmethod
    def _stamp(header):
        return header.stamp.sec + header.stamp.nanosec * 1e-9

    def _on_imu(self, msg):
        if msg.orientation_covariance[0] == -1.0:
            return  # REP-145: this IMU gives no orientation
        q = msg.orientation
        # REP-145: a covariance of -1 says the IMU gives no angular velocity.
        rate = None if msg.angular_velocity_covariance[0] == -1.0 else msg.angular_velocity.x
        restarts = self.forecaster.assembler.restarts
        reason = self.forecaster.push_imu(self._stamp(msg.header), q.x, q.y, q.z, q.w, rate)
        self._after_push('roll', reason, restarts)

    def _gauge_callback(self, channel):
        push = self.forecaster.push_gauge

        def on_gauge(msg):
            restarts = self.forecaster.assembler.restarts
            reason = push(channel, self._stamp(msg.header), msg.point.z)
            self._after_push(channel, reason, restarts)
        return on_gauge

    def _warn_rejected(self, channel, reason):
        self.get_logger().warning(f'{self.topics[channel]}: sample rejected: {reason}',
                                  throttle_duration_sec=WARN_THROTTLE)

    def _after_push(self, channel, reason, restarts):
        """Log what the forecaster made of a sample, then publish the forecast it allows."""
        fc = self.forecaster
        if reason:
            self._warn_rejected(channel, reason)
        if fc.assembler.restarts != restarts:
            self.get_logger().warning(
                f'{self.topics[channel]}: stamp went back in time; buffers reset',
                throttle_duration_sec=WARN_THROTTLE)
        if fc.chosen and not self.inputs_logged:
            self._log_ready()
            self._make_output_messages()  # the experts' count is known now
        not_finite = fc.not_finite
        for _ in range(live.TICKS_PER_SAMPLE):  # a sensor slower than the grid: several ticks
            tick = fc.forecast()
            if tick is None:
                break
            self._publish(tick, fc.roll)
            fc.learn()  # the truths that matured at this tick: after the forecast is out
        if fc.not_finite != not_finite:
            self.get_logger().error('the model returned a non-finite forecast; not published',
                                    throttle_duration_sec=WARN_THROTTLE)

    def _publish(self, tick, roll):
        # An output nobody subscribes to is not built (a consumer typically takes one form).
        if self.forecast_pub.get_subscription_count():
            self.forecast_out.values[:] = roll
            self.forecast_pub.publish(self.forecast_out.serialized())
        if self.interval_pub is not None and self.interval_pub.get_subscription_count():
            bounds = self.forecaster.interval()  # None until adaptive intervals have started
            if bounds is not None:
                self.interval_out.values[:self.p], self.interval_out.values[self.p:] = bounds
                self.interval_pub.publish(self.interval_out.serialized())
        if self.publish_trajectory and self.trajectory_pub.get_subscription_count():
            self.trajectory_out.set_stamp(*divmod(tick * self.dt_ns, 10**9))
            self.trajectory_out.values[:] = roll
            self.trajectory_pub.publish(self.trajectory_out.serialized())
        if self.weights_pub is not None and self.weights_pub.get_subscription_count():
            self.weights_out.values[:] = self.forecaster.expert_weights().ravel()
            self.weights_pub.publish(self.weights_out.serialized())

    def _interval_summary(self):
        return self.forecaster.interval_source()

    def _input_status(self, channel, stale, staleness_limit, rejected):
        """Return (level, message) for one input over the last diagnostics period."""
        fc = self.forecaster
        source = 'IMU' if channel == 'roll' else f"gauge {channel[len('wave_'):]}"
        if stale > staleness_limit:
            age = 'no message yet' if math.isinf(stale) else f'no message for {stale:.3g} s'
            topic = self.topics[channel]
            publishers = self.count_publishers(topic)
            cause = (f'{publishers} publisher(s) on {topic}: check their message type, QoS '
                     'and stamps against this node (ros2 topic info -v)' if publishers
                     else f'nothing publishes {topic}')
            return DiagnosticStatus.ERROR, f'{source} dropped out ({age}): no forecasts; {cause}'
        if channel != 'roll' and fc.frozen_since[channel] is not None:
            return DiagnosticStatus.ERROR, f'{source} frozen: {fc.rejected_reason[channel]}'
        if rejected:
            level = DiagnosticStatus.WARN if channel == 'roll' else DiagnosticStatus.ERROR
            return level, (f'{source}: {rejected} samples rejected '
                           f'({fc.rejected_reason[channel]}); no forecast over them')
        return DiagnosticStatus.OK, 'ok'

    def _diagnose(self):
        fc = self.forecaster
        now = self.get_clock().now().nanoseconds * 1e-9
        elapsed = max(time.monotonic() - self.rate_since, 1e-9)
        self.rate_since = time.monotonic()
        staleness_limit = self.get_parameter('max_input_staleness').value
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        name = self.get_fully_qualified_name()
        for channel in fc.channels:
            newest = fc.assembler.buffers[channel].newest
            stale = math.inf if newest is None else now - newest
            received, rejected = fc.take_period_counts(channel)
            status = DiagnosticStatus(name=f'{name}: input {channel}', hardware_id=name)
            status.level, status.message = self._input_status(
                channel, stale, staleness_limit, rejected)
            status.values = _key_values(
                topic=self.topics[channel], rate_hz=received / elapsed,
                staleness_s=stale, buffer_fill=fc.assembler.fill(channel),
                rejected_samples=fc.rejected_total[channel], rejected_last_period=rejected)
            array.status.append(status)
        latencies = fc.take_latencies()
        model = DiagnosticStatus(name=f'{name}: model', hardware_id=name,
                                 level=DiagnosticStatus.OK, message='ok')
        model.values = _key_values(
            arch=fc.meta['arch'], d=fc.d, p=self.p, dt=self.dt,
            channels=','.join(fc.channels), path=fc.model_path, runtime=fc.runtime_note,
            inference_latency_mean_ms=1e3 * sum(latencies) / len(latencies) if latencies else 0.0,
            inference_latency_max_ms=1e3 * max(latencies, default=0.0),
            forecasts_published=fc.forecasts, forecasts_not_finite=fc.not_finite,
            ticks_skipped=fc.assembler.skipped_ticks,
            samples_out_of_order=fc.assembler.out_of_order, restarts=fc.assembler.restarts,
            interval_level=fc.settings.interval_level if fc.intervals is not None else 'none',
            intervals=self._interval_summary(),
            inputs_present=','.join(fc.inputs_present) if fc.chosen else 'choosing',
            experts_left_out='; '.join(f'{n} {why}' for n, why in fc.left_out.items()) or 'none',
            samples_of_inputs_left_out=sum(fc.ignored.values()),
            warming_up_ticks=fc.warming_up)
        if not fc.chosen:
            watched, settle = fc.settle_progress()
            model.message = (f'choosing the inputs: {watched:.3g} of {settle:g} s of IMU stamps '
                             f'watched, waiting for {list(fc.inputs)}')
        elif fc.stalled:
            model.level, model.message = DiagnosticStatus.ERROR, fc.stalled
        elif fc.adaptive and not fc.mixture.active.any():
            updates = max((learner.updates for _, learner, _ in fc.learners), default=0)
            model.message = (f'warming up: RLS {updates}/{fc.settings.rls_warmup} updates, '
                             f'{fc.warming_up} ticks not published yet')
        if fc.adaptive:
            learning = fc.take_learn_latencies()
            ready = bool(fc.names)  # the experts exist once the inputs are chosen
            model.values += _key_values(
                learning_latency_mean_ms=1e3 * sum(learning) / len(learning) if learning else 0.0,
                learning_latency_max_ms=1e3 * max(learning, default=0.0),
                experts=','.join(fc.names) or 'none yet',
                expert_weight_mean=','.join(
                    f'{w:.4f}' for w in fc.expert_weights().mean(axis=1)) if ready else 'none',
                expert_trailing_rmse_deg=','.join(
                    f'{math.degrees(r):.4f}' for r in fc.mixture.trailing_rmse())
                if ready else 'none',
                rls_resets=','.join(str(learner.resets) for _, learner, _ in fc.learners)
                if ready and fc.learners else 'none')
        jumps = fc.assembler.jumps_forward - self.jumps_reported
        self.jumps_reported = fc.assembler.jumps_forward
        channel = fc.assembler.last_jump_channel
        model.values += _key_values(
            clock_jumps_forward=fc.assembler.jumps_forward,
            last_jump_input=self.topics.get(channel, 'none') if channel else 'none')
        if jumps:
            model.level = DiagnosticStatus.WARN
            model.message = (f'{jumps} forward clock jump(s) in the last period, the last on '
                             f'{self.topics.get(channel, channel)}: the grid restarted there')
        over, self.over_budget = self.over_budget, 0
        self.over_budget_total += over
        model.values += _key_values(
            callbacks_over_budget=self.over_budget_total, tick_budget_ms=1e3 * self.tick_budget,
            longest_callback_ms=1e3 * self.over_budget_longest)
        if over:
            model.level = DiagnosticStatus.WARN
            model.message = (f'{over} message callbacks over the {1e3 * self.tick_budget:.3g} ms '
                             f'budget in the last period (longest so far '
                             f'{1e3 * self.over_budget_longest:.3g} ms)')
        if fc.not_finite:
            model.level = DiagnosticStatus.ERROR
            model.message = f'{fc.not_finite} non-finite forecasts withheld'
        array.status.append(model)
        self.diagnostics_pub.publish(array)


def _key_values(**values):
    return [KeyValue(key=k, value=f'{v:.6g}' if isinstance(v, float) else str(v))
            for k, v in values.items()]


@cli.run_main
def main(argv=None):
    """Run the node until SIGINT/SIGTERM (exit 0); a bad model or parameter exits 2."""
    args = sys.argv if argv is None else ['node', *argv]
    parser = cli.parser(__doc__.strip().splitlines()[0] + ' Configure it with --ros-args '
                        '(-p name:=value, --params-file config/roll_forecaster.yaml, -r remaps).')
    parser.add_argument('--executor', choices=EXECUTORS, default='lean',
                        help='lean: roll_forecaster.ros.executor.LeanExecutor (less CPU); '
                        "rclpy: rclpy's SingleThreadedExecutor (default: %(default)s)")
    options = parser.parse_args(remove_ros_args(args)[1:])
    faulthandler.enable(all_threads=True)  # a fatal signal prints every thread's stack first
    torch.set_num_threads(1)  # one core: the hot path must not compete with the executor
    stop = SignalStop()  # before rclpy.init: the signals end the spin in order (ros/signals.py)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = EXECUTORS[options.executor]()
    try:
        node = RollForecaster()
        _release_startup_memory()
        stop.wake_on(node)
        executor.add_node(node)
        stop.spin(executor, WAKE_PERIOD)
    except ExternalShutdownException:
        pass
    finally:
        # Bounded shutdown: should rclpy's teardown block (two threads, one lock), faulthandler's
        # own C thread prints every thread's stack and ends the process (exit 1) after this.
        faulthandler.dump_traceback_later(SHUTDOWN_DEADLINE, exit=True)
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    exit_now(0)


def _release_startup_memory():
    """
    Give the heap freed after start-up back to the OS (glibc's ``malloc_trim``).

    Loading the experts builds their ONNX graphs, the fused graph and its checks in Python
    (tens of MB, freed once the sessions exist); glibc keeps freed heap mapped, so the node's
    RSS would carry it for the life of the process (22 MB of the default set here).
    """
    try:
        ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6').malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to give back this way
        pass


def exit_now(code):
    """
    End the process once the node is shut down and its logs are flushed, without teardown.

    Everything ROS is released in a few ms; the interpreter's own teardown (the finalizers of
    torch and ONNX Runtime) took another 1.0-1.3 s here, which a supervisor that stops the node
    with SIGINT or SIGTERM should not wait for (issue 13: exit 0 within 1 s in every state).
    """
    rclpy.logging.shutdown()
    cli.exit_without_teardown(code)


if __name__ == '__main__':
    sys.exit(main())
