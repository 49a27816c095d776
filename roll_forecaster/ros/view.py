"""
The live view: the node's topics served to Foxglove over WebSocket (``foxglove-sdk``).

``RollView`` subscribes to the IMU (sensor-data QoS, as the node does) and to the node's outputs
(reliable, as the node publishes them) and logs each message to a JSON channel of a Foxglove
WebSocket server, in degrees and unpacked from its array layout, so that Foxglove's panels plot
it without message-path arithmetic:

- ``/view/roll`` from ``imu``: ``stamp`` (s, the header's), ``roll_deg`` (the roll of the
  orientation quaternion);
- ``/view/forecast`` from ``roll_forecast``: ``forecast_deg``, the p steps;
- ``/view/trajectory`` from ``roll_forecast/trajectory``: ``stamp`` (t0, s), ``ahead_s`` and
  ``roll_deg`` of each step;
- ``/view/band`` from ``roll_forecast/interval``: ``lower_deg`` and ``upper_deg``, p each;
- ``/view/weights`` from ``roll_forecast/expert_weights``: ``mean_weight`` (per expert, the mean
  over the steps) and ``experts``, [{``label``, ``value`` (the mean), ``per_step``}];
- ``/view/quiescence`` from ``roll_forecast/exceedance``: ``quiescence`` (per limit L,
  P(abs(roll) <= L at every step)) and ``limits``, [{``label``, ``value`` (the quiescence),
  ``exceedance`` (the p values P(abs(roll) > L))}]; the label is the limit in degrees
  (``5°``) from the node's latched ``roll_forecast/exceedance_limits``, ``limit i`` while
  those are unknown or do not match the rows.

Every channel is advertised at start, before its first message; a message is built only while a
client subscribes to its channel. The log time of a message is the node's clock (the bag's time
with ``use_sim_time`` and a replay ``--clock``). A value that is not finite goes out as null.
The server binds 127.0.0.1 unless told otherwise. The topics are the node's parameters
``imu_topic`` and ``forecast_topic`` (their defaults, ``roll_forecaster.ros.parameters``).
"""

import json
import math
import sys

import foxglove
from rcl_interfaces.msg import ParameterDescriptor
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from roll_forecaster import cli, threads
from roll_forecaster.data.bagio import roll_from_quaternion
from roll_forecaster.ros import process
from roll_forecaster.ros.parameters import check_parameter, PARAMETERS
from roll_forecaster.ros.signals import SignalStop
from sensor_msgs.msg import Imu
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

DEFAULT_HOST = '127.0.0.1'  # loopback: nothing leaves this machine unless asked
DEFAULT_PORT = 8765  # Foxglove's default WebSocket port
# As the node: the IMU with sensor-data QoS (a history of 50), the outputs reliable.
IMU_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                     reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE)
OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)  # the node's limits
WAKE_PERIOD = 0.5  # s: the longest the spin waits without returning to Python
WARN_THROTTLE = 5.0  # s between repeated lines about messages that cannot be unpacked

_NUMBER = {'type': ['number', 'null']}
_NUMBERS = {'type': 'array', 'items': _NUMBER}


def _schema(title, description, properties):
    return {'type': 'object', 'title': f'roll_forecaster.view.{title}',
            'description': description, 'properties': properties}


def _entries(value_description, array_name, array_description):
    return {'type': 'array', 'items': {'type': 'object', 'properties': {
        'label': {'type': 'string'},
        'value': dict(_NUMBER, description=value_description),
        array_name: dict(_NUMBERS, description=array_description)}}}


# Foxglove channel -> (the node's topic under the forecast prefix or 'imu', its JSON schema).
CHANNELS = {
    '/view/roll': ('imu', _schema('Roll', 'measured roll of the IMU orientation', {
        'stamp': {'type': 'number', 'description': 's: the header stamp'},
        'roll_deg': _NUMBER})),
    '/view/forecast': ('', _schema('Forecast', 'the p forecast steps, dt apart', {
        'forecast_deg': _NUMBERS})),
    '/view/trajectory': ('/trajectory', _schema('Trajectory', 'the stamped forecast', {
        'stamp': {'type': 'number', 'description': 's: t0, the tick the forecast is made at'},
        'ahead_s': dict(_NUMBERS, description='s after t0 of each step'),
        'roll_deg': _NUMBERS})),
    '/view/band': ('/interval', _schema('Band', 'the interval at each step', {
        'lower_deg': _NUMBERS, 'upper_deg': _NUMBERS})),
    '/view/weights': ('/expert_weights', _schema('Weights', "the mixture's expert weights", {
        'mean_weight': dict(_NUMBERS, description='per expert, the mean over the steps'),
        'experts': _entries('mean over the steps', 'per_step', 'the weight at each step')})),
    '/view/quiescence': ('/exceedance', _schema(
        'Quiescence', 'per roll limit L (the order of the roll_limits parameter)', {
            'quiescence': dict(_NUMBERS, description='P(abs(roll) <= L at every step)'),
            'limits': _entries('P(abs(roll) <= L at every step)', 'exceedance',
                               'P(abs(roll) > L) at each step')})),
}


def degrees(values):
    """Return ``values`` (rad) in degrees as a list; a value that is not finite is None."""
    return [math.degrees(v) if math.isfinite(v) else None for v in values]


def finite(values):
    """Return ``values`` as a list of floats; a value that is not finite is None."""
    return [float(v) if math.isfinite(v) else None for v in values]


def rows(message, what):
    """
    Unpack a two-dimensional ``Float64MultiArray`` by its layout: a list per outer index.

    ValueError with the reason when the layout does not describe the data.
    """
    dims = message.layout.dim
    data = message.data
    if len(dims) != 2 or dims[0].size * dims[1].size != len(data) or not dims[1].size:
        raise ValueError(f'{what}: layout {[(d.label, d.size) for d in dims]} does not '
                         f'describe {len(data)} values')
    step = dims[1].size
    return [list(data[i:i + step]) for i in range(0, len(data), step)]


def roll_message(msg):
    """Return the ``/view/roll`` message of a sensor_msgs/Imu."""
    q = msg.orientation
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return {'stamp': stamp, 'roll_deg': degrees([float(roll_from_quaternion(
        q.x, q.y, q.z, q.w))])[0]}


def forecast_message(msg):
    """Return the ``/view/forecast`` message of the node's ``roll_forecast``."""
    return {'forecast_deg': degrees(msg.data)}


def trajectory_message(msg):
    """Return the ``/view/trajectory`` message of the node's stamped JointTrajectory."""
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    points = [p for p in msg.points if len(p.positions)]
    return {'stamp': stamp,
            'ahead_s': [p.time_from_start.sec + p.time_from_start.nanosec * 1e-9
                        for p in points],
            'roll_deg': degrees([p.positions[0] for p in points])}


def band_message(msg):
    """Return the ``/view/band`` message of ``roll_forecast/interval`` (2p: lower, upper)."""
    bounds = rows(msg, 'interval')
    if len(bounds) != 2:
        raise ValueError(f'interval: {len(bounds)} bounds, not 2 (lower, upper)')
    lower, upper = bounds
    return {'lower_deg': degrees(lower), 'upper_deg': degrees(upper)}


def weights_message(msg):
    """Return the ``/view/weights`` message of ``roll_forecast/expert_weights`` (experts x p)."""
    experts = [finite(row) for row in rows(msg, 'expert_weights')]
    means = [sum(row) / len(row) if None not in row else None for row in experts]
    return {'mean_weight': means,
            'experts': [{'label': f'expert {i + 1}', 'value': mean, 'per_step': row}
                        for i, (mean, row) in enumerate(zip(means, experts))]}


def limit_labels(limits, n):
    """Return the labels of ``n`` exceedance rows: the ``limits`` [rad] in degrees if n match."""
    if limits is not None and len(limits) == n and all(map(math.isfinite, limits)):
        return [f'{math.degrees(limit):.4g}°' for limit in limits]
    return [f'limit {i + 1}' for i in range(n)]


def quiescence_message(msg, limits=None):
    """
    Return the ``/view/quiescence`` message of ``roll_forecast/exceedance``.

    Per limit, p exceedance probabilities and then the quiescence probability (layout
    [{limit, n_limits, n_limits (p + 1)}, {horizon, p + 1, p + 1}]); ``limits`` [rad] are those
    of ``roll_forecast/exceedance_limits``, or None.
    """
    table = [finite(row) for row in rows(msg, 'exceedance')]
    labels = limit_labels(limits, len(table))
    return {'quiescence': [row[-1] for row in table],
            'limits': [{'label': label, 'value': row[-1], 'exceedance': row[:-1]}
                       for label, row in zip(labels, table)]}


class RollView(Node):
    """Subscribe to the IMU and the forecaster's outputs; log them to Foxglove channels."""

    def __init__(self, context=None):
        super().__init__('roll_forecaster_view', context=context)
        topics = {}
        for name in ('imu_topic', 'forecast_topic'):
            default, descriptor = PARAMETERS[name]
            self.declare_parameter(name, default, ParameterDescriptor(
                description=descriptor.description, read_only=True))
            topics[name] = self.get_parameter(name).value
            reason = check_parameter(name, topics[name])
            if reason:
                raise cli.UserError(reason)
        self.channels = {name: foxglove.Channel(name, schema=schema)
                         for name, (_, schema) in CHANNELS.items()}
        self.topics = {}
        prefix = topics['forecast_topic']
        for channel, message_type, convert in (
                ('/view/roll', Imu, roll_message),
                ('/view/forecast', Float64MultiArray, forecast_message),
                ('/view/trajectory', JointTrajectory, trajectory_message),
                ('/view/band', Float64MultiArray, band_message),
                ('/view/weights', Float64MultiArray, weights_message),
                ('/view/quiescence', Float64MultiArray,
                 lambda msg: quiescence_message(msg, self.limits))):
            suffix = CHANNELS[channel][0]
            topic = topics['imu_topic'] if suffix == 'imu' else prefix + suffix
            qos = IMU_QOS if suffix == 'imu' else OUTPUT_QOS
            self.create_subscription(message_type, topic, self._logging(channel, convert), qos)
            self.topics[channel] = self.resolve_topic_name(topic)
        self.limits = None  # [rad], the node's roll_limits, once its latched message came
        self.create_subscription(Float64MultiArray, prefix + '/exceedance_limits',
                                 self._on_limits, LATCHED_QOS)

    def _on_limits(self, msg):
        self.limits = [float(limit) for limit in msg.data]

    def _logging(self, channel_name, convert):
        channel = self.channels[channel_name]
        clock = self.get_clock()

        def on_message(msg):
            if not channel.has_sinks():  # nobody watches this channel: nothing to build
                return
            try:
                payload = convert(msg)
            except ValueError as error:
                self.get_logger().warning(f'{channel_name}: {error}',
                                          throttle_duration_sec=WARN_THROTTLE)
                return
            now = clock.now().nanoseconds  # 0 under use_sim_time before the first /clock
            channel.log(json.dumps(payload, allow_nan=False), log_time=now or None)
        return on_message


def start_server(host, port):
    """Start the Foxglove WebSocket server; a host or port it cannot bind: UserError."""
    try:
        return foxglove.start_server(name='roll_forecaster view', host=host, port=port)
    except Exception as error:  # the SDK raises its own errors for an unusable address
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(
            error).__name__
        raise cli.UserError(f'cannot serve on {host}:{port} ({reason})') from None


@cli.run_main
def main(argv=None):
    """Serve the node's topics to Foxglove until SIGINT/SIGTERM (exit 0)."""
    args = sys.argv if argv is None else ['view', *argv]
    parser = cli.parser(
        __doc__.strip().splitlines()[0] + ' Choose the topics with --ros-args (-p '
        'imu_topic:=..., -p forecast_topic:=..., remaps), the clock with -p use_sim_time:=true.',
        prog='view')
    parser.add_argument('--host', default=DEFAULT_HOST,
                        help='address the WebSocket server binds (loopback by default)')
    parser.add_argument('--port', type=int, default=DEFAULT_PORT,
                        help='port of the WebSocket server; 0: a free port (printed)')
    options = parser.parse_args(remove_ros_args(args)[1:])
    threads.limit()  # one BLAS/OpenMP thread, also without the entry module
    if not 0 <= options.port <= 65535:
        raise cli.UserError(f'--port {options.port} is not a port (0-65535)')
    process.prepare()  # every thread's stack on a fatal signal
    stop = SignalStop()  # before rclpy.init: the signals end the spin in order (ros/signals.py)
    server = start_server(options.host, options.port)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = SingleThreadedExecutor()
    try:
        node = RollView()
        stop.wake_on(node)
        executor.add_node(node)
        print(f'view: serving {len(node.channels)} channels of '
              f'{sorted(set(node.topics.values()))} on ws://{options.host}:{server.port} '
              '(Foxglove: Open connection, Foxglove WebSocket)', flush=True)
        stop.spin(executor, WAKE_PERIOD)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        process.bound_shutdown()  # should a teardown block: every stack, then exit 1
        server.stop()
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    process.exit_now(0)
