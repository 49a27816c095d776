"""
rosbag2 MCAP bags of the contract: write what ``simulate`` makes, read any such bag back.

Topics: ``/imu`` (``sensor_msgs/msg/Imu``, roll and pitch in the orientation quaternion, yaw 0,
intrinsic Z-Y-X) and ``/wave_height/{bow,port,starboard}`` (``geometry_msgs/msg/PointStamped``,
``point.x``/``point.y`` = gauge position in ``base_link``, ``point.z`` = elevation). Header stamp =
log time = ``scenario['stamp_origin'] + t``. The scenario travels in the bag metadata
(``custom_data``): one key per scenario entry, each value JSON-encoded, plus the whole dict under
``scenario``.

``read_bag`` gives the channels ``roll``, ``wave_bow``, ``wave_port``, ``wave_starboard`` and,
where the IMU provides it, ``roll_rate`` (rad/s, ``angular_velocity.x``: the body x axis) from
the IMU messages whose ``angular_velocity_covariance[0]`` is not -1 (REP-145: -1 means the field
is not provided; ``write_bag`` sets it so when it gets no angular velocity).
"""

from dataclasses import dataclass, field
import json
import math
import pathlib

import numpy as np

from roll_forecaster import GAUGES
from roll_forecaster.cli import UserError
from roll_forecaster.data import bagread

STAMP_ORIGIN = 1_700_000_000  # s since the epoch, the default origin of simulated stamps
FRAME_ID = 'base_link'
IMU_TOPIC = '/imu'
GAUGE_TOPICS = {name: f'/wave_height/{name}' for name in ('bow', 'port', 'starboard')}
IMU_TYPE = 'sensor_msgs/msg/Imu'
POINT_TYPE = 'geometry_msgs/msg/PointStamped'
SCENARIO_KEY = 'scenario'


@dataclass
class BagSeries:
    """What a bag holds: ``channels[name] = (stamps_s float64[N], values[N])``, SI units."""

    channels: dict = field(default_factory=dict)
    scenario: dict = field(default_factory=dict)
    path: str = ''


def _typestore():
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


def quaternion_from_roll_pitch(roll, pitch):
    """(x, y, z, w) arrays of the intrinsic Z-Y-X rotation yaw 0, pitch, roll."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    return sr * cp, cr * sp, -sr * sp, cr * cp


def roll_of(x, y, z, w):
    """
    Roll (rad) of one quaternion (floats): the intrinsic Z-Y-X decomposition.

    ``math.atan2``, what the node computes for every IMU message, and so the bag reader too:
    the same bits live and offline. It costs a tenth of numpy's ``arctan2`` on two floats.
    """
    return math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))


def roll_from_quaternion(x, y, z, w):
    """Roll (rad) of quaternions (floats or arrays), element by element as ``roll_of``."""
    parts = np.broadcast_arrays(*(np.asarray(c, dtype=float) for c in (x, y, z, w)))
    if parts[0].ndim == 0:
        return roll_of(*map(float, parts))
    rolls = map(roll_of, *(c.ravel().tolist() for c in parts))
    return np.fromiter(rolls, float, parts[0].size).reshape(parts[0].shape)


def _stamps_ns(origin_s, t):
    """Integer nanosecond stamps origin + t, without float round-off on the large origin."""
    origin_ns = int(round(float(origin_s) * 1e9))
    return origin_ns + np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _encode_custom(scenario):
    custom = {str(key): json.dumps(value) for key, value in scenario.items()}
    custom[SCENARIO_KEY] = json.dumps(scenario)
    return custom


def write_bag(path, imu_t, roll, pitch, gauges, scenario, angular_velocity=None,
              linear_acceleration=None, orientation_variance=0.0, angular_velocity_variance=0.0):
    """
    Write a rosbag2 directory (metadata.yaml + one .mcap) at ``path`` (must not exist).

    ``imu_t`` [N] s, ``roll``/``pitch`` [N] rad; ``gauges = {'bow': (t, z), 'port': ...,
    'starboard': ...}`` (any subset). ``angular_velocity`` / ``linear_acceleration`` [N, 3] in
    base_link if the motion provides them; a field left out gets covariance[0] = -1 (REP-145).
    ``orientation_variance`` (rad^2) goes on the roll/pitch diagonal of the orientation
    covariance (0: unknown), ``angular_velocity_variance`` ((rad/s)^2) on the diagonal of the
    angular velocity covariance when it is given. ``scenario['stamp_origin']`` (s) is set to
    STAMP_ORIGIN if absent. Returns the scenario as stored.
    """
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from rosbags.rosbag2.errors import WriterError

    path = pathlib.Path(path)
    scenario = dict(scenario)
    scenario.setdefault('stamp_origin', STAMP_ORIGIN)
    origin = scenario['stamp_origin']
    imu_t = np.asarray(imu_t, dtype=np.float64)
    roll = np.asarray(roll, dtype=np.float64)
    pitch = np.zeros_like(roll) if pitch is None else np.asarray(pitch, dtype=np.float64)
    if not (imu_t.shape == roll.shape == pitch.shape) or imu_t.ndim != 1:
        raise ValueError('imu_t, roll and pitch must be 1-D arrays of one length')
    if np.any(np.diff(imu_t) <= 0):
        raise ValueError('imu_t must increase strictly')
    unknown_gauges = set(gauges) - set(GAUGE_TOPICS)
    if unknown_gauges:
        raise ValueError(
            f'unknown gauges {sorted(unknown_gauges)}; expected {sorted(GAUGE_TOPICS)}')

    ts = _typestore()
    types = ts.types
    header_t, time_t = types['std_msgs/msg/Header'], types['builtin_interfaces/msg/Time']
    quat_t = types['geometry_msgs/msg/Quaternion']
    vec_t = types['geometry_msgs/msg/Vector3']
    point_t = types['geometry_msgs/msg/Point']
    imu_msg_t, point_msg_t = types[IMU_TYPE], types[POINT_TYPE]

    def header(stamp_ns):
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return header_t(stamp=time_t(sec=sec, nanosec=nanosec), frame_id=FRAME_ID)

    qx, qy, qz, qw = quaternion_from_roll_pitch(roll, pitch)
    orientation_cov = np.zeros(9)
    orientation_cov[0] = orientation_cov[4] = float(orientation_variance)
    unknown_cov = np.zeros(9)
    unknown_cov[0] = -1.0
    zero_cov, zero_vec = np.zeros(9), vec_t(x=0.0, y=0.0, z=0.0)
    omega_known_cov = np.zeros(9)
    omega_known_cov[[0, 4, 8]] = float(angular_velocity_variance)

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    except WriterError as error:
        raise UserError(f'{path}: cannot write bag ({error})') from None
    except OSError as error:
        raise UserError(f'{path}: cannot write bag ({error.strerror})') from None
    try:
        writer.open()
    except (WriterError, OSError) as error:
        raise UserError(f'{path}: cannot write bag ({error})') from None
    try:
        for key, value in _encode_custom(scenario).items():
            writer.set_custom_data(key, value)
        imu_conn = writer.add_connection(IMU_TOPIC, IMU_TYPE, typestore=ts)
        gauge_conns = {name: writer.add_connection(GAUGE_TOPICS[name], POINT_TYPE, typestore=ts)
                       for name in gauges}
        # Interleave all messages in time order (log time = header stamp).
        events = [(stamp, 0, i, None) for i, stamp in enumerate(_stamps_ns(origin, imu_t))]
        for name, (t, z) in gauges.items():
            t, z = np.asarray(t, dtype=np.float64), np.asarray(z, dtype=np.float64)
            if t.shape != z.shape or t.ndim != 1:
                raise ValueError(f'gauge {name}: t and z must be 1-D arrays of one length')
            events += [(stamp, 1, i, name) for i, stamp in enumerate(_stamps_ns(origin, t))]
        events.sort(key=lambda event: (event[0], event[1]))
        gauge_data = {name: np.asarray(z, dtype=np.float64) for name, (_, z) in gauges.items()}
        for stamp, kind, i, name in events:
            if kind == 0:
                if angular_velocity is None:
                    omega, omega_cov = zero_vec, unknown_cov
                else:
                    omega = vec_t(*map(float, angular_velocity[i]))
                    omega_cov = omega_known_cov
                if linear_acceleration is None:
                    accel, accel_cov = zero_vec, unknown_cov
                else:
                    accel, accel_cov = vec_t(*map(float, linear_acceleration[i])), zero_cov
                msg = imu_msg_t(
                    header=header(stamp),
                    orientation=quat_t(x=float(qx[i]), y=float(qy[i]), z=float(qz[i]),
                                       w=float(qw[i])),
                    orientation_covariance=orientation_cov, angular_velocity=omega,
                    angular_velocity_covariance=omega_cov, linear_acceleration=accel,
                    linear_acceleration_covariance=accel_cov)
                writer.write(imu_conn, int(stamp), ts.serialize_cdr(msg, IMU_TYPE))
            else:
                x, y = GAUGES[name]
                point = point_t(x=float(x), y=float(y), z=float(gauge_data[name][i]))
                msg = point_msg_t(header=header(stamp), point=point)
                writer.write(gauge_conns[name], int(stamp), ts.serialize_cdr(msg, POINT_TYPE))
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return scenario


def _decode_custom(custom):
    if not custom:
        return {}
    if SCENARIO_KEY in custom:
        try:
            scenario = json.loads(custom[SCENARIO_KEY])
            if isinstance(scenario, dict):
                return scenario
        except ValueError:
            pass
    scenario = {}
    for key, value in custom.items():
        try:
            scenario[key] = json.loads(value)
        except (TypeError, ValueError):
            scenario[key] = value
    return scenario


def _channel_of(topic):
    """Channel name of a contract topic (namespaced topics too), or None."""
    if topic == IMU_TOPIC or topic.endswith(IMU_TOPIC):
        return 'roll'
    for name, gauge_topic in GAUGE_TOPICS.items():
        if topic == gauge_topic or topic.endswith(gauge_topic):
            return f'wave_{name}'
    return None


def read_bag(path):
    """
    Read a bag of the contract into a BagSeries.

    Roll comes from the IMU quaternion (Z-Y-X), stamps from header stamps (s); channels present
    only, in the order roll, wave_bow, wave_port, wave_starboard, roll_rate. ``roll_rate`` (rad/s)
    is ``angular_velocity.x`` (body x axis) of the IMU messages that provide it (REP-145:
    ``angular_velocity_covariance[0]`` is not -1). The MCAP is read itself
    (``bagread.open_bag``): a missing or stale metadata.yaml, or a recording cut off by a crash,
    still gives every complete message. A missing, corrupt or empty bag raises UserError with
    one line.
    """
    path = pathlib.Path(path)
    ts = _typestore()
    stamps, values = {}, {}
    with bagread.open_bag(path) as bag:
        custom = bag.custom
        try:
            wanted = []
            for conn in bag.connections:
                channel = _channel_of(conn.topic)
                expected = IMU_TYPE if channel == 'roll' else POINT_TYPE
                if channel is not None and conn.msgtype == expected:
                    wanted.append(conn)
            for conn, _, raw in bag.messages(connections=wanted) if wanted else ():
                channel = _channel_of(conn.topic)
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                if channel == 'roll':
                    q = msg.orientation
                    value = roll_of(q.x, q.y, q.z, q.w)
                    if msg.angular_velocity_covariance[0] != -1.0:  # REP-145: -1 = not given
                        stamps.setdefault('roll_rate', []).append(stamp)
                        values.setdefault('roll_rate', []).append(msg.angular_velocity.x)
                else:
                    value = msg.point.z
                stamps.setdefault(channel, []).append(stamp)
                values.setdefault(channel, []).append(value)
        except Exception as error:  # rosbags, mcap and CDR errors all mean an unreadable bag
            reason = (str(error).strip().splitlines()[0] if str(error).strip()
                      else type(error).__name__)
            raise UserError(f'{path}: cannot read bag ({reason})') from None
    if not stamps:
        raise UserError(f'{path}: bag holds no /imu or /wave_height/* messages')
    order = ('roll', 'wave_bow', 'wave_port', 'wave_starboard', 'roll_rate')
    channels = {}
    for name in order:
        if name in stamps:
            t = np.asarray(stamps[name], dtype=np.float64)
            v = np.asarray(values[name], dtype=np.float64)
            sort = np.argsort(t, kind='stable')
            channels[name] = (t[sort], v[sort])
    return BagSeries(channels=channels, scenario=_decode_custom(custom), path=str(path))
