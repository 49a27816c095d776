"""
The node's inputs read straight from their serialized (CDR) bytes: only the fields it uses.

A raw subscription hands the node each message as the bytes DDS carried: a 4-byte encapsulation
header (plain CDR, little- or big-endian), then the fields in order, each aligned to its size
from the end of the header. ``imu`` and ``point`` read the header stamp and the few numbers the
node uses at their computed offsets (``struct``), where rosbags' full decode builds every field
of the message (an Imu's three 3x3 covariances among them): 1-2 µs instead of 8-25 µs a
message here, on the node's hot path. A payload too short for its fields, with another
encapsulation, or a frame_id that is not a terminated string raises ValueError, which the node
counts as undecodable (docs/faults.md). test_cdr.py checks the fields equal rosbags' decode.
"""

import struct

# Encapsulation header -> struct byte order (CDR_BE, CDR_LE; XCDR2 and PL_CDR are not sent
# for these types by ROS 2 Jazzy's middlewares).
_ORDERS = {b'\x00\x00': '>', b'\x00\x01': '<'}
_STAMP = {order: struct.Struct(order + 'iII') for order in _ORDERS.values()}  # sec, nsec, len
# From the first 8-aligned field after frame_id: Imu orientation (x, y, z, w) and
# orientation_covariance[0]; then angular_velocity.x after 8 more doubles, its covariance[0]
# after 3 more; the whole Imu body is 37 doubles.
_IMU_ORIENTATION = {order: struct.Struct(order + '5d') for order in _ORDERS.values()}
_DOUBLE = {order: struct.Struct(order + 'd') for order in _ORDERS.values()}
_IMU_RATE_AT, _IMU_RATE_COV_AT, _IMU_BYTES = 13 * 8, 16 * 8, 37 * 8
_POINT_BYTES = 3 * 8


def _header(data, body_bytes):
    """Return (byte order, header stamp s, offset of the body) of a message; ValueError if bad."""
    order = _ORDERS.get(bytes(data[:2]))
    if order is None:
        raise ValueError(f'encapsulation {bytes(data[:2]).hex()} is not plain CDR')
    if len(data) < 16:
        raise ValueError(f'{len(data)} bytes: no room for a header')
    sec, nanosec, length = _STAMP[order].unpack_from(data, 4)
    end = 16 + length  # where frame_id ends (its length counts the terminating NUL)
    if length < 1 or end > len(data) or data[end - 1] != 0:
        raise ValueError('header.frame_id is not a terminated string')
    body = end + (-(end - 4) % 8)  # the next double, aligned from the end of the 4-byte header
    if body + body_bytes > len(data):
        raise ValueError(f'{len(data)} bytes: too short for the message')
    return order, sec + nanosec * 1e-9, body


def imu(data):
    """
    Return ``(stamp, x, y, z, w, orientation_cov0, rate_x, rate_cov0)`` of a sensor_msgs/Imu.

    ``stamp`` in s (``sec + nanosec * 1e-9``), the orientation quaternion, the first element of
    its covariance (-1: no orientation, REP-145), ``angular_velocity.x`` and the first element
    of its covariance.
    """
    order, stamp, body = _header(data, _IMU_BYTES)
    double = _DOUBLE[order]
    return (stamp, *_IMU_ORIENTATION[order].unpack_from(data, body),
            double.unpack_from(data, body + _IMU_RATE_AT)[0],
            double.unpack_from(data, body + _IMU_RATE_COV_AT)[0])


def point(data):
    """Return ``(stamp, z)`` of a geometry_msgs/PointStamped (stamp in s)."""
    order, stamp, body = _header(data, _POINT_BYTES)
    return stamp, _DOUBLE[order].unpack_from(data, body + 16)[0]
