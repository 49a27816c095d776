"""The node's field reader of CDR bytes gives what rosbags' full decode gives, or refuses."""
import numpy as np
import pytest
from roll_forecaster.data import bagio, cdr
from rosbags.typesys import get_typestore, Stores

TYPES = get_typestore(Stores.ROS2_JAZZY)


def _stamp(sec, nanosec):
    return TYPES.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)


def _header(frame, sec, nanosec):
    return TYPES.types['std_msgs/msg/Header'](stamp=_stamp(sec, nanosec), frame_id=frame)


def _imu(frame, sec, nanosec, rng):
    vector = TYPES.types['geometry_msgs/msg/Vector3']
    quaternion = TYPES.types['geometry_msgs/msg/Quaternion']
    return TYPES.types[bagio.IMU_TYPE](
        header=_header(frame, sec, nanosec), orientation=quaternion(*rng.normal(size=4)),
        orientation_covariance=rng.normal(size=9), angular_velocity=vector(*rng.normal(size=3)),
        angular_velocity_covariance=rng.normal(size=9),
        linear_acceleration=vector(*rng.normal(size=3)),
        linear_acceleration_covariance=rng.normal(size=9))


# frame_id lengths 0-9 put the body at every alignment; both byte orders.
CASES = [(frame, little) for frame in ('', 'a', 'base_link', 'imu_link_0', 'x' * 9, 'ü')
         for little in (True, False)]


@pytest.mark.parametrize('frame, little', CASES)
def test_imu_fields_equal_the_full_decode(frame, little):
    rng = np.random.default_rng(len(frame))
    message = _imu(frame, 1_700_000_123, 987_654_321, rng)
    data = bytes(TYPES.serialize_cdr(message, bagio.IMU_TYPE, little_endian=little))
    full = TYPES.deserialize_cdr(data, bagio.IMU_TYPE)
    q = full.orientation
    assert cdr.imu(data) == (
        full.header.stamp.sec + full.header.stamp.nanosec * 1e-9, q.x, q.y, q.z, q.w,
        full.orientation_covariance[0], full.angular_velocity.x,
        full.angular_velocity_covariance[0])


@pytest.mark.parametrize('frame, little', CASES)
def test_point_fields_equal_the_full_decode(frame, little):
    point = TYPES.types['geometry_msgs/msg/Point'](x=1.5, y=-2.5, z=0.123456789)
    message = TYPES.types[bagio.POINT_TYPE](header=_header(frame, 5, 7), point=point)
    data = bytes(TYPES.serialize_cdr(message, bagio.POINT_TYPE, little_endian=little))
    assert cdr.point(data) == (5 + 7e-9, 0.123456789)


def test_what_is_no_such_message_is_refused():
    rng = np.random.default_rng(0)
    imu = bytes(TYPES.serialize_cdr(_imu('base_link', 1, 2, rng), bagio.IMU_TYPE))
    for bad in (b'', imu[:3], imu[:40], imu[:-1], b'\x00\x02' + imu[2:],
                imu[:12] + (10 ** 6).to_bytes(4, 'little') + imu[16:],
                imu[:16 + 9] + b'!' + imu[16 + 10:]):  # frame_id not NUL-terminated
        with pytest.raises(ValueError):
            cdr.imu(bad)
    with pytest.raises(ValueError):
        cdr.point(imu[:30])
