"""
The real-time roll forecaster: an rclpy node around the model artifact and the grid core.

It subscribes to ``imu`` and ``wave_height/<gauge>`` (sensor-data QoS, overridable through the
standard ``qos_overrides`` parameters), places the channels on the model grid by header stamps
(``roll_forecaster.grid``, the same code the offline tools use) and at every grid tick whose
window all channels cover publishes ``roll_forecast`` and ``roll_forecast/trajectory``
(reliable, depth 10). d, p, dt and the channel order come from the model's metadata only.
Inference runs on one thread, without autograd, into a preallocated input tensor, at most one
model call per message callback.
"""

import math
import pathlib
import sys
import time

from ament_index_python.packages import get_package_share_directory, PackageNotFoundError
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
import rclpy
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.utilities import remove_ros_args
from rclpy.validate_topic_name import validate_topic_name
from roll_forecaster import artifact, cli, grid
from roll_forecaster.bagio import roll_from_quaternion
from roll_forecaster.ship import GAUGES
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
import torch
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

DEFAULT_MODEL = 'convlstmpnet_d20_p20.pt'
OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def default_model_path():
    """Return the shipped model: package share first, then the source tree."""
    try:
        share = pathlib.Path(get_package_share_directory('roll_forecaster'))
        if (share / 'models' / DEFAULT_MODEL).is_file():
            return str(share / 'models' / DEFAULT_MODEL)
    except PackageNotFoundError:
        pass
    return str(pathlib.Path(__file__).resolve().parents[1] / 'models' / DEFAULT_MODEL)


def _descriptor(description, read_only=True, low=None, high=None):
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


PARAMETERS = {
    'model_path': ('', _descriptor(
        'TorchScript model artifact; empty: the shipped ' + DEFAULT_MODEL)),
    'imu_topic': ('imu', _descriptor('sensor_msgs/Imu input; roll from the orientation')),
    'wave_height_topic': ('wave_height', _descriptor(
        'prefix of the PointStamped gauge inputs <prefix>/<gauge>, elevation in point.z')),
    'gauge_names': (list(GAUGES), _descriptor('wave gauges to subscribe to')),
    'forecast_topic': ('roll_forecast', _descriptor(
        'Float64MultiArray output; the JointTrajectory goes to <forecast_topic>/trajectory')),
    'max_input_staleness': (grid.DEFAULT_MAX_GAP, _descriptor(
        's: longest input dropout interpolated over, and the age at which /diagnostics calls '
        'an input stale', read_only=False, low=0.01, high=10.0)),
    'publish_trajectory': (True, _descriptor(
        'also publish the stamped JointTrajectory', read_only=False)),
    'diagnostics_period': (1.0, _descriptor(
        's between /diagnostics messages', read_only=False, low=0.1, high=60.0)),
}


def check_parameter(name, value):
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
    return None


class RollForecaster(Node):
    """Forecast roll p steps ahead at every grid tick from live IMU and wave gauge topics."""

    def __init__(self):
        super().__init__('roll_forecaster')
        self.assembler = None  # until the parameters are declared and the model is loaded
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
        gauges = [c[len('wave_'):] for c in self.channels if c != 'roll']
        if 'roll' not in self.channels:
            raise cli.UserError(
                f'{self.model_path}: model channels {list(self.channels)} lack roll')
        missing = [g for g in gauges if g not in value['gauge_names']]
        if missing:
            raise cli.UserError(
                f'{self.model_path}: model needs gauge(s) {missing} but gauge_names is '
                f"{list(value['gauge_names'])}")
        self.assembler = grid.WindowAssembler(
            self.channels, self.d, self.dt, max_gap=value['max_input_staleness'])
        self.window = torch.zeros(1, self.d, len(self.channels))
        self.window_array = self.window.numpy()[0]
        with torch.inference_mode():
            self.model(self.window)  # warm-up: the first call is the slow one
        self.publish_trajectory = value['publish_trajectory']
        self.received = dict.fromkeys(self.channels, 0)
        self.latencies = []
        self.forecasts = 0
        self.rate_since = time.monotonic()

        self.topics = {'roll': value['imu_topic']}
        qos_options = QoSOverridingOptions.with_default_policies()
        self.create_subscription(Imu, value['imu_topic'], self._on_imu,
                                 qos_profile_sensor_data, qos_overriding_options=qos_options)
        for gauge in gauges:
            topic = f"{value['wave_height_topic']}/{gauge}"
            self.topics[f'wave_{gauge}'] = topic
            self.create_subscription(
                PointStamped, topic, self._gauge_callback(f'wave_{gauge}'),
                qos_profile_sensor_data, qos_overriding_options=qos_options)
        self.forecast_pub = self.create_publisher(
            Float64MultiArray, value['forecast_topic'], OUTPUT_QOS)
        self.trajectory_pub = self.create_publisher(
            JointTrajectory, value['forecast_topic'] + '/trajectory', OUTPUT_QOS)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', OUTPUT_QOS)
        self.diagnostics_timer = self.create_timer(value['diagnostics_period'], self._diagnose)
        self.get_logger().info(
            f"model {self.meta['arch']} d={self.d} p={self.p} dt={self.dt} channels="
            f'{list(self.channels)} from {self.model_path}; inputs {self.topics}')

    def _on_set_parameters(self, parameters):
        for parameter in parameters:
            reason = check_parameter(parameter.name, parameter.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        for parameter in parameters:
            if self.assembler is None:
                break  # still declaring: __init__ reads the values itself
            if parameter.name == 'max_input_staleness':
                self.assembler.max_gap = parameter.value
            elif parameter.name == 'publish_trajectory':
                self.publish_trajectory = parameter.value
            elif parameter.name == 'diagnostics_period':
                self.diagnostics_timer.cancel()
                self.destroy_timer(self.diagnostics_timer)
                self.diagnostics_timer = self.create_timer(parameter.value, self._diagnose)
        return SetParametersResult(successful=True)

    @staticmethod
    def _stamp(header):
        return header.stamp.sec + header.stamp.nanosec * 1e-9

    def _on_imu(self, msg):
        if msg.orientation_covariance[0] == -1.0:
            return  # REP-145: this IMU gives no orientation
        q = msg.orientation
        self._add('roll', self._stamp(msg.header), float(roll_from_quaternion(q.x, q.y, q.z, q.w)))

    def _gauge_callback(self, channel):
        def on_gauge(msg):
            self._add(channel, self._stamp(msg.header), msg.point.z)
        return on_gauge

    def _add(self, channel, stamp, value):
        self.received[channel] += 1
        self.assembler.push(channel, stamp, value)
        tick = self.assembler.next_window(self.window_array)
        if tick is not None:
            self._forecast(tick)

    def _forecast(self, tick):
        start = time.perf_counter()
        with torch.inference_mode():
            roll = self.model(self.window)[0].tolist()
        self.latencies.append(time.perf_counter() - start)
        self.forecasts += 1
        message = Float64MultiArray(data=roll)
        message.layout.dim = [MultiArrayDimension(label='horizon', size=self.p, stride=self.p)]
        self.forecast_pub.publish(message)
        if self.publish_trajectory:
            t0_ns = tick * self.dt_ns
            trajectory = JointTrajectory(joint_names=['roll'])
            trajectory.header.frame_id = 'base_link'
            trajectory.header.stamp = Time(sec=t0_ns // 10**9, nanosec=t0_ns % 10**9)
            for step, value in enumerate(roll, start=1):
                ahead = step * self.dt_ns
                trajectory.points.append(JointTrajectoryPoint(
                    positions=[value],
                    time_from_start=Duration(sec=ahead // 10**9, nanosec=ahead % 10**9)))
            self.trajectory_pub.publish(trajectory)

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
            ok = stale <= staleness_limit
            status.level = DiagnosticStatus.OK if ok else DiagnosticStatus.WARN
            status.message = 'ok' if ok else 'stale'
            status.values = _key_values(
                topic=self.topics[channel], rate_hz=self.received[channel] / elapsed,
                staleness_s=stale, buffer_fill=self.assembler.fill(channel))
            self.received[channel] = 0
            array.status.append(status)
        latencies, self.latencies = self.latencies, []
        model = DiagnosticStatus(name=f'{name}: model', hardware_id=name,
                                 level=DiagnosticStatus.OK, message='ok')
        model.values = _key_values(
            arch=self.meta['arch'], d=self.d, p=self.p, dt=self.dt,
            channels=','.join(self.channels), path=self.model_path,
            inference_latency_mean_ms=1e3 * sum(latencies) / len(latencies) if latencies else 0.0,
            inference_latency_max_ms=1e3 * max(latencies, default=0.0),
            forecasts_published=self.forecasts, ticks_skipped=self.assembler.skipped_ticks,
            samples_out_of_order=self.assembler.out_of_order, restarts=self.assembler.restarts)
        array.status.append(model)
        self.diagnostics_pub.publish(array)


def _key_values(**values):
    return [KeyValue(key=k, value=f'{v:.6g}' if isinstance(v, float) else str(v))
            for k, v in values.items()]


@cli.run_main
def main(argv=None):
    """Run the node until SIGINT/SIGTERM (exit 0); a bad model or parameter exits 2."""
    args = sys.argv if argv is None else ['node', *argv]
    cli.parser(__doc__.strip().splitlines()[0] + ' Configure it with --ros-args '
               '(-p name:=value, --params-file config/roll_forecaster.yaml, -r remaps).'
               ).parse_args(remove_ros_args(args)[1:])
    torch.set_num_threads(1)  # one core: the hot path must not compete with the executor
    rclpy.init(args=args)
    node = None
    try:
        node = RollForecaster()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
