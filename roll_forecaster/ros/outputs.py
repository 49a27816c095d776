"""
The node's output messages, serialized once; a tick only writes its numbers into the bytes.

rclpy's ``publish`` of a message object first converts every field from Python to C: for the
20-point ``JointTrajectory`` that is most of a 120-160 µs publish here, where publishing the
serialized message (``Publisher.publish(bytes)``, rmw's ``publish_serialized_message``) takes
about 35 µs. A ``Template`` is the message serialized by rosbags (the CDR the bag tools write
and read), with a distinct marker in every float64 it will rewrite and in the header stamp;
the markers' offsets are found once, so a tick writes its values through a numpy view of the
bytes. test/test_outputs.py checks the bytes against rosbags' serialization of the same
message filled field by field, and rclpy's decoding of them. (rclpy's own
``serialize_message`` is no reference: here it returns its size estimate, 1004 bytes for the
688 of a 20-point trajectory, the rest uninitialised.)
"""

import struct

import numpy as np
from rosbags.typesys import get_typestore, Stores

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPES = TYPESTORE.types
STAMP_MARKER = (0x5A17C0DE, 0x2B5E1A3F)  # (sec, nanosec) no real field of these messages holds


def markers(count):
    """Return ``count`` distinct doubles (tiny negative normals) that no forecast takes."""
    return [-(1.0 + k / 4096.0) * 2.0 ** -1000 for k in range(count)]


class Template:
    """
    One serialized message whose float64 values (and header stamp) are rewritten in place.

    ``message`` holds ``markers(n)`` at the n values to rewrite (in the order ``values`` gives
    them) and, with ``stamped``, ``STAMP_MARKER`` in its header stamp. The values must lie an
    equal stride apart in the serialization (a contiguous array, or one per fixed-size
    sequence element), each marker exactly once.
    """

    def __init__(self, message, count, stamped=False):
        self.buffer = bytearray(TYPESTORE.serialize_cdr(message, message.__msgtype__))
        order = '<' if self.buffer[1] == 1 else '>'  # CDR encapsulation: 0x0001 little endian
        offsets = [self._find(struct.pack(order + 'd', m)) for m in markers(count)]
        strides = set(np.diff(offsets).tolist()) or {8}
        if len(strides) != 1:
            raise ValueError(f'the values of {type(message).__name__} are not evenly spaced')
        self.values = np.ndarray((count,), dtype=order + 'f8', buffer=self.buffer,
                                 offset=offsets[0] if offsets else 0, strides=(strides.pop(),))
        self.values[:] = 0.0
        self._stamp = None
        if stamped:
            self._stamp = struct.Struct(order + 'iI')
            self._stamp_offset = self._find(self._stamp.pack(*STAMP_MARKER))
            self.set_stamp(0, 0)

    def _find(self, pattern):
        offset = self.buffer.find(pattern)
        if offset < 0 or self.buffer.find(pattern, offset + 1) >= 0:
            raise ValueError('a marker is missing or not unique in the serialized template')
        return offset

    def set_stamp(self, sec, nanosec):
        """Write the header stamp."""
        self._stamp.pack_into(self.buffer, self._stamp_offset, sec, nanosec)

    def serialized(self):
        """Return the message's bytes as they stand, for ``Publisher.publish``."""
        return bytes(self.buffer)


def float64_array(dims, count):
    """Return the template of a ``Float64MultiArray``: ``count`` values, layout ``dims``."""
    dimension = TYPES['std_msgs/msg/MultiArrayDimension']
    layout = TYPES['std_msgs/msg/MultiArrayLayout'](
        dim=[dimension(label=label, size=size, stride=stride) for label, size, stride in dims],
        data_offset=0)
    message = TYPES['std_msgs/msg/Float64MultiArray'](layout=layout, data=np.array(markers(count)))
    return Template(message, count)


def trajectory(joint, frame_id, dt_ns, p):
    """Return the template of a stamped one-joint ``JointTrajectory``: p points, dt apart."""
    point, duration = TYPES['trajectory_msgs/msg/JointTrajectoryPoint'], TYPES[
        'builtin_interfaces/msg/Duration']
    empty = np.zeros(0)
    points = [point(positions=np.array([marker]), velocities=empty, accelerations=empty,
                    effort=empty, time_from_start=duration(*divmod(step * dt_ns, 10**9)))
              for step, marker in zip(range(1, p + 1), markers(p))]
    stamp = TYPES['builtin_interfaces/msg/Time'](*STAMP_MARKER)
    header = TYPES['std_msgs/msg/Header'](stamp=stamp, frame_id=frame_id)
    message = TYPES['trajectory_msgs/msg/JointTrajectory'](
        header=header, joint_names=[joint], points=points)
    return Template(message, p, stamped=True)
