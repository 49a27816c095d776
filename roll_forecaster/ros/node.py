"""
The real-time roll forecaster: an rclpy node around the model artifact and the grid core.

It subscribes to ``imu`` and ``wave_height/<gauge>`` (sensor-data QoS, overridable through the
standard ``qos_overrides`` parameters), places the channels on the model grid by header stamps
(``roll_forecaster.grid``, the same code the offline tools use) and at every grid tick whose
window all channels cover publishes ``roll_forecast`` and ``roll_forecast/trajectory``
(reliable, depth 10), and ``roll_forecast/interval`` when the model carries calibrated
intervals. d, p, dt and the channel order come from the model's metadata only. Inference runs on
one thread, without autograd, into a preallocated input tensor, at most one model call per
message callback. Invalid samples (``roll_forecaster.input_checks``) are kept as NaN, so no
forecast is ever made from a window that holds one; ``/diagnostics`` says what was rejected.
"""

import math
import pathlib
import sys
import time

from ament_index_python.packages import get_package_share_directory, PackageNotFoundError
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
import rclpy
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.utilities import remove_ros_args
from rclpy.validate_topic_name import validate_topic_name
from roll_forecaster import cli
from roll_forecaster import GAUGES
from roll_forecaster.data import bagio, grid, input_checks
from roll_forecaster.forecast import artifact, conformal, runtime
from roll_forecaster.ros.executor import LeanExecutor
from rosbags.typesys import get_typestore, Stores
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
import torch
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

DEFAULT_MODEL = 'convlstmpnet_d20_p20.pt'
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
WARN_THROTTLE = 5.0  # s between repeated log lines about the same kind of bad input
SHUTDOWN_WAIT = 1.0  # s for a signal's context shutdown to show after an error in rclpy
# rclpy's default QoS event handlers (incompatible QoS or type warnings) are two waitables per
# publisher and subscription, which an executor re-adds to the wait set at every wake (18 of
# this node's 34 entities). The peer across a mismatch still warns, and /diagnostics names the
# publishers of an input that delivers nothing.
PUBLISHER_EVENTS = PublisherEventCallbacks(use_default_callbacks=False)
SUBSCRIPTION_EVENTS = SubscriptionEventCallbacks(use_default_callbacks=False)


EXECUTORS = {'lean': LeanExecutor, 'rclpy': SingleThreadedExecutor}


def default_model_path():
    """Return the shipped model: package share first, then the source tree."""
    try:
        share = pathlib.Path(get_package_share_directory('roll_forecaster'))
        if (share / 'models' / DEFAULT_MODEL).is_file():
            return str(share / 'models' / DEFAULT_MODEL)
    except PackageNotFoundError:
        pass
    return str(pathlib.Path(__file__).resolve().parents[2] / 'models' / DEFAULT_MODEL)


def _descriptor(description, read_only=True, low=None, high=None):
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


PARAMETERS = {
    'model_path': ('', _descriptor(
        'TorchScript model artifact; empty: the shipped ' + DEFAULT_MODEL)),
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
        's: longest input dropout interpolated over (never more than one grid step), and the '
        'age at which /diagnostics calls an input dropped out', read_only=False,
        low=0.01, high=10.0)),
    'max_roll': (input_checks.DEFAULT_MAX_ROLL, _descriptor(
        'rad: an IMU roll beyond this is rejected as physically impossible', read_only=False,
        low=0.1, high=math.pi)),
    'gauge_frozen_after': (input_checks.DEFAULT_FROZEN_AFTER, _descriptor(
        's: a gauge repeating one value this long is frozen; its samples are rejected',
        read_only=False, low=0.05, high=60.0)),
    'interval_level': (0.9, _descriptor(
        'coverage of the interval published on <forecast_topic>/interval; must be a level '
        'the model was calibrated for', read_only=False, low=0.01, high=0.99)),
    'publish_trajectory': (True, _descriptor(
        'also publish the stamped JointTrajectory', read_only=False)),
    'diagnostics_period': (1.0, _descriptor(
        's between /diagnostics messages', read_only=False, low=0.1, high=60.0)),
}


def check_intervals(intervals, p):
    """Return why a model's ``meta['intervals']`` cannot give bounds for p steps, or None."""
    try:
        levels = intervals['levels']
        usable = (intervals['scale'] in conformal.SCALES
                  and float(intervals['scale_floor_rad']) >= 0 and levels and all(
                      len(q) == p and all(math.isfinite(v) and v >= 0 for v in q)
                      for q in levels.values()))
    except (AttributeError, KeyError, TypeError, ValueError):
        usable = False
    return None if usable else (
        f'model metadata intervals are not a calibration of {p} steps (conformal.to_meta)')


def check_parameter(name, value, meta=None):
    """Return why ``value`` is not acceptable for parameter ``name``, or None."""
    if name in ('imu_topic', 'wave_height_topic', 'forecast_topic'):
        try:
            validate_topic_name(value)
        except Exception as error:  # rclpy raises InvalidTopicNameException with the reason
            return f'{name}: {error}'.splitlines()[0]
    if name == 'gauge_names':
        unknown = [g for g in value if g not in GAUGES]
        if unknown or len(set(value)) != len(value):
            return f'gauge_names {list(value)} must be distinct names from {list(GAUGES)}'
    if name == 'model_path' and value and not pathlib.Path(value).is_file():
        return f'model_path {value!r} is not a file'
    if name == 'interval_level' and meta is not None and 'intervals' in meta:
        levels = sorted(meta['intervals']['levels'])
        if f'{value:g}' not in levels:
            return f'interval_level {value:g}: the model is calibrated for levels {levels} only'
    return None


class RollForecaster(Node):
    """Forecast roll p steps ahead at every grid tick from live IMU and wave gauge topics."""

    def __init__(self):
        super().__init__('roll_forecaster')
        self.assembler = None  # until the parameters are declared and the model is loaded
        self.meta = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        try:
            for name, (default, descriptor) in PARAMETERS.items():
                self.declare_parameter(name, default, descriptor)
        except InvalidParameterValueException as error:
            raise cli.UserError(str(error).splitlines()[0]) from None
        value = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.model_path = value['model_path'] or default_model_path()
        self.model, self.meta = artifact.load(self.model_path)
        self.channels = tuple(self.meta['channels'])
        self.d, self.p, self.dt = self.meta['d'], self.meta['p'], float(self.meta['dt'])
        self.dt_ns = round(self.dt * 1e9)
        self.gauges = [c[len('wave_'):] for c in self.channels if c != 'roll']
        if 'roll' not in self.channels:
            raise cli.UserError(
                f'{self.model_path}: model channels {list(self.channels)} lack roll')
        missing = [g for g in self.gauges if g not in value['gauge_names']]
        if missing:
            raise cli.UserError(
                f'{self.model_path}: model needs gauge(s) {missing} but gauge_names is '
                f"{list(value['gauge_names'])}")
        self.intervals = self.meta.get('intervals')
        reason = None if self.intervals is None else check_intervals(self.intervals, self.p)
        reason = reason or check_parameter('interval_level', value['interval_level'], self.meta)
        if reason:
            raise cli.UserError(f'{self.model_path}: {reason}')
        self.interval_level = value['interval_level']
        self.max_roll = value['max_roll']
        self.assembler = grid.WindowAssembler(
            self.channels, self.d, self.dt, max_gap=min(value['max_input_staleness'], self.dt))
        self.window = torch.zeros(1, self.d, len(self.channels))
        self.window_array = self.window.numpy()[0]
        self.roll_column = self.channels.index('roll')
        if value['runtime'] not in runtime.RUNTIMES:
            raise cli.UserError(f"runtime {value['runtime']!r} is not one of {runtime.RUNTIMES}")
        try:
            self.runner, self.runtime_note = runtime.make_runner(
                self.model, self.meta, value['runtime'])
        except RuntimeError as error:
            raise cli.UserError(str(error)) from None
        self.window_input = self.window.numpy()  # [1, d, C] float32, filled in place
        self.runner(self.window_input)  # warm-up: the first call is the slow one
        self.publish_trajectory = value['publish_trajectory']
        self.received = dict.fromkeys(self.channels, 0)
        self.rejected = dict.fromkeys(self.channels, 0)
        self.rejected_total = dict.fromkeys(self.channels, 0)
        self.rejected_reason = dict.fromkeys(self.channels, '')
        self.frozen = {f'wave_{g}': input_checks.FrozenDetector(value['gauge_frozen_after'])
                       for g in self.gauges}
        self.frozen_since = dict.fromkeys(self.frozen)
        self.latencies = []
        self.forecasts = 0
        self.rejected_forecasts = 0
        self.rate_since = time.monotonic()

        self.topics = {}
        self.subscriptions_by_channel = {}
        self._subscribe(value['imu_topic'], value['wave_height_topic'])
        self.forecast_pub = self._publisher(Float64MultiArray, value['forecast_topic'])
        self.trajectory_pub = self._publisher(
            JointTrajectory, value['forecast_topic'] + '/trajectory')
        self.interval_pub = None
        if self.intervals is not None:
            self.interval_pub = self._publisher(
                Float64MultiArray, value['forecast_topic'] + '/interval')
        self._make_output_messages()
        self.diagnostics_pub = self._publisher(DiagnosticArray, '/diagnostics')
        self.diagnostics_timer = self.create_timer(value['diagnostics_period'], self._diagnose)
        self.get_logger().info(
            f"model {self.meta['arch']} d={self.d} p={self.p} dt={self.dt} channels="
            f'{list(self.channels)} from {self.model_path}; runtime {self.runtime_note}; inputs '
            f'{self.topics}; intervals: {self._interval_summary()}')

    def _publisher(self, message_type, topic):
        return self.create_publisher(
            message_type, topic, OUTPUT_QOS, event_callbacks=PUBLISHER_EVENTS)

    def _make_output_messages(self):
        """Build the output messages once; each tick only writes its numbers into them."""
        horizon = MultiArrayDimension(label='horizon', size=self.p, stride=self.p)
        self.forecast_msg = Float64MultiArray()
        self.forecast_msg.layout.dim = [horizon]
        self.interval_msg = Float64MultiArray()
        self.interval_msg.layout.dim = [
            MultiArrayDimension(label='bound', size=2, stride=2 * self.p), horizon]
        self.trajectory_msg = JointTrajectory(joint_names=['roll'])
        self.trajectory_msg.header.frame_id = 'base_link'
        for step in range(1, self.p + 1):
            sec, nanosec = divmod(step * self.dt_ns, 10**9)
            self.trajectory_msg.points.append(JointTrajectoryPoint(
                positions=[0.0], time_from_start=Duration(sec=sec, nanosec=nanosec)))

    def _subscribe(self, imu_topic, wave_height_topic):
        """(Re-)subscribe to the inputs; a new source never shares a window with the old one."""
        for subscription in self.subscriptions_by_channel.values():
            self.destroy_subscription(subscription)
        qos_options = QoSOverridingOptions.with_default_policies()
        topics = {'roll': imu_topic}
        topics.update({f'wave_{g}': f'{wave_height_topic}/{g}' for g in self.gauges})
        self.subscriptions_by_channel = {'roll': self.create_subscription(
            Imu, imu_topic, self._decoding('roll', bagio.IMU_TYPE, self._on_imu),
            qos_profile_sensor_data, qos_overriding_options=qos_options,
            event_callbacks=SUBSCRIPTION_EVENTS, raw=True)}
        for gauge in self.gauges:
            channel = f'wave_{gauge}'
            self.subscriptions_by_channel[channel] = self.create_subscription(
                PointStamped, topics[channel],
                self._decoding(channel, bagio.POINT_TYPE, self._gauge_callback(channel)),
                qos_profile_sensor_data, qos_overriding_options=qos_options,
                event_callbacks=SUBSCRIPTION_EVENTS, raw=True)
        if self.topics:
            self._restart()
        self.topics = topics

    def _decoding(self, channel, type_name, callback):
        """
        Wrap ``callback`` to take the serialized message (a raw subscription) and decode it.

        rosbags' CDR decoder, the one the bag tools use, gives the same fields as rclpy's
        message classes in about half the time (8 against 19 µs for an Imu); a no-op node on
        LeanExecutor used about 1.5 points less of a core at 100 Hz decoding this way.
        """
        decode = TYPESTORE.deserialize_cdr

        def on_message(data):
            try:
                message = decode(data, type_name)
            except Exception as error:  # rosbags raises several kinds on a malformed payload
                self._reject(channel, f'undecodable {type_name}: {error}')
                return
            callback(message)
        return on_message

    def _restart(self):
        self.assembler.restart()
        for detector in self.frozen.values():
            detector.reset()

    def _on_set_parameters(self, parameters):
        for parameter in parameters:
            reason = check_parameter(parameter.name, parameter.value, self.meta)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        for parameter in parameters:
            if self.assembler is None:
                break  # still declaring: __init__ reads the values itself
            if parameter.name == 'max_input_staleness':
                self.assembler.max_gap = min(parameter.value, self.dt)
            elif parameter.name == 'publish_trajectory':
                self.publish_trajectory = parameter.value
            elif parameter.name == 'diagnostics_period':
                self.diagnostics_timer.cancel()
                self.destroy_timer(self.diagnostics_timer)
                self.diagnostics_timer = self.create_timer(parameter.value, self._diagnose)
            elif parameter.name == 'max_roll':
                self.max_roll = parameter.value
            elif parameter.name == 'gauge_frozen_after':
                for detector in self.frozen.values():
                    detector.frozen_after = parameter.value
            elif parameter.name == 'interval_level':
                self.interval_level = parameter.value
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
        roll, reason = input_checks.imu_roll(q.x, q.y, q.z, q.w, self.max_roll)
        if reason:
            self._reject('roll', reason)
        self._add('roll', self._stamp(msg.header), roll)

    def _gauge_callback(self, channel):
        detector = self.frozen[channel]

        def on_gauge(msg):
            stamp, elevation = self._stamp(msg.header), msg.point.z
            reason = input_checks.gauge_fault(elevation)
            since = None if reason else detector.update(stamp, elevation)
            if since is not None:
                if self.frozen_since[channel] is None:
                    self.assembler.buffers[channel].invalidate_since(since)
                reason = f'frozen at {elevation:.6g} m since {since:.3f} s'
            self.frozen_since[channel] = since
            if reason:
                self._reject(channel, reason)
                elevation = math.nan
            self._add(channel, stamp, elevation)
        return on_gauge

    def _reject(self, channel, reason):
        self.rejected[channel] += 1
        self.rejected_total[channel] += 1
        self.rejected_reason[channel] = reason
        self.get_logger().warning(f'{self.topics[channel]}: sample rejected: {reason}',
                                  throttle_duration_sec=WARN_THROTTLE)

    def _add(self, channel, stamp, value):
        self.received[channel] += 1
        restarts = self.assembler.restarts
        self.assembler.push(channel, stamp, value)
        if self.assembler.restarts != restarts:
            for detector in self.frozen.values():
                detector.reset()
            self.get_logger().warning(
                f'{self.topics[channel]}: stamp {stamp:.3f} s went back in time; buffers reset',
                throttle_duration_sec=WARN_THROTTLE)
        tick = self.assembler.next_window(self.window_array)
        if tick is not None:
            self._forecast(tick)

    def _forecast(self, tick):
        start = time.perf_counter()
        forecast = self.runner(self.window_input)
        roll = forecast.tolist()
        self.latencies.append(time.perf_counter() - start)
        if not all(map(math.isfinite, roll)):
            self._reject_output()
            return
        self.forecasts += 1
        # An output nobody subscribes to is not built (a consumer typically takes one form).
        if self.forecast_pub.get_subscription_count():
            self.forecast_msg.data = roll
            self.forecast_pub.publish(self.forecast_msg)
        if self.interval_pub is not None and self.interval_pub.get_subscription_count():
            lower, upper = conformal.bounds(
                forecast[None], self.window_array[None, :, self.roll_column],
                self.intervals, self.interval_level)
            self.interval_msg.data = [*lower[0].tolist(), *upper[0].tolist()]
            self.interval_pub.publish(self.interval_msg)
        if self.publish_trajectory and self.trajectory_pub.get_subscription_count():
            stamp = self.trajectory_msg.header.stamp
            stamp.sec, stamp.nanosec = divmod(tick * self.dt_ns, 10**9)
            for point, value in zip(self.trajectory_msg.points, roll):
                point.positions[0] = value
            self.trajectory_pub.publish(self.trajectory_msg)

    def _reject_output(self):
        self.rejected_forecasts += 1
        self.get_logger().error('the model returned a non-finite forecast; not published',
                                throttle_duration_sec=WARN_THROTTLE)

    def _interval_summary(self):
        if self.intervals is None:
            return 'none: the model carries no calibration, nothing is published on .../interval'
        return (f"{self.intervals['method']} scale={self.intervals['scale']} "
                f'level={self.interval_level:g}')

    def _input_status(self, channel, stale, staleness_limit):
        """Return (level, message) for one input over the last diagnostics period."""
        source = 'IMU' if channel == 'roll' else f"gauge {channel[len('wave_'):]}"
        if stale > staleness_limit:
            age = 'no message yet' if math.isinf(stale) else f'no message for {stale:.3g} s'
            topic = self.topics[channel]
            publishers = self.count_publishers(topic)
            cause = (f'{publishers} publisher(s) on {topic}: check their message type, QoS '
                     'and stamps against this node (ros2 topic info -v)' if publishers
                     else f'nothing publishes {topic}')
            return DiagnosticStatus.ERROR, f'{source} dropped out ({age}): no forecasts; {cause}'
        if channel != 'roll' and self.frozen_since[channel] is not None:
            return DiagnosticStatus.ERROR, f'{source} frozen: {self.rejected_reason[channel]}'
        if self.rejected[channel]:
            level = DiagnosticStatus.WARN if channel == 'roll' else DiagnosticStatus.ERROR
            return level, (f'{source}: {self.rejected[channel]} samples rejected '
                           f'({self.rejected_reason[channel]}); no forecast over them')
        return DiagnosticStatus.OK, 'ok'

    def _diagnose(self):
        now = self.get_clock().now().nanoseconds * 1e-9
        elapsed = max(time.monotonic() - self.rate_since, 1e-9)
        self.rate_since = time.monotonic()
        staleness_limit = self.get_parameter('max_input_staleness').value
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        name = self.get_fully_qualified_name()
        for channel in self.channels:
            newest = self.assembler.buffers[channel].newest
            stale = math.inf if newest is None else now - newest
            status = DiagnosticStatus(name=f'{name}: input {channel}', hardware_id=name)
            status.level, status.message = self._input_status(channel, stale, staleness_limit)
            status.values = _key_values(
                topic=self.topics[channel], rate_hz=self.received[channel] / elapsed,
                staleness_s=stale, buffer_fill=self.assembler.fill(channel),
                rejected_samples=self.rejected_total[channel],
                rejected_last_period=self.rejected[channel])
            self.received[channel] = 0
            self.rejected[channel] = 0
            array.status.append(status)
        latencies, self.latencies = self.latencies, []
        model = DiagnosticStatus(name=f'{name}: model', hardware_id=name,
                                 level=DiagnosticStatus.OK, message='ok')
        model.values = _key_values(
            arch=self.meta['arch'], d=self.d, p=self.p, dt=self.dt,
            channels=','.join(self.channels), path=self.model_path, runtime=self.runtime_note,
            inference_latency_mean_ms=1e3 * sum(latencies) / len(latencies) if latencies else 0.0,
            inference_latency_max_ms=1e3 * max(latencies, default=0.0),
            forecasts_published=self.forecasts, forecasts_not_finite=self.rejected_forecasts,
            ticks_skipped=self.assembler.skipped_ticks,
            samples_out_of_order=self.assembler.out_of_order, restarts=self.assembler.restarts,
            interval_level=self.interval_level if self.intervals is not None else 'none',
            intervals=self._interval_summary())
        if self.rejected_forecasts:
            model.level = DiagnosticStatus.ERROR
            model.message = f'{self.rejected_forecasts} non-finite forecasts withheld'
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
    torch.set_num_threads(1)  # one core: the hot path must not compete with the executor
    rclpy.init(args=args)
    node = None
    executor = EXECUTORS[options.executor]()
    try:
        node = RollForecaster()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # SIGINT landing while rclpy converts a queued message surfaces as a pybind11
        # RuntimeError; rclpy's handler then shuts the context down (from its own thread).
        deadline = time.monotonic() + SHUTDOWN_WAIT
        while rclpy.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
        if rclpy.ok():
            raise
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
