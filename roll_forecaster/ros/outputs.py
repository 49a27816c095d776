"""
The node's output messages, serialized once; a tick only writes its numbers into the bytes.

rclpy's ``publish`` of a message object first converts every field from Python to C: for the
20-point ``JointTrajectory`` that is most of a 120-160 µs publish here, where publishing the
serialized message (``Publisher.publish(bytes)``, rmw's ``publish_serialized_message``) takes
about 35 µs. A ``Template`` is the message's CDR (XCDR1, little endian), written here field by
field with ``struct`` (``CdrWriter``; importing rosbags' type store for it cost the node's
start-up about 250 ms), with a distinct marker in every float64 it will rewrite and in the
header stamp; the markers' offsets are found once, so a tick writes its values through a numpy
view of the bytes. test/ros/test_outputs.py checks the bytes against rosbags' serialization of the
same message filled field by field (the CDR the bag tools write and read), and rclpy's decoding
of them. (rclpy's own ``serialize_message`` is no reference: here it returns its size estimate,
1004 bytes for the 688 of a 20-point trajectory, the rest uninitialised.)
"""

import struct

import numpy as np

STAMP_MARKER = (0x5A17C0DE, 0x2B5E1A3F)  # (sec, nanosec) no real field of these messages holds


def markers(count):
    """Return ``count`` distinct doubles (tiny negative normals) that no forecast takes."""
    return [-(1.0 + k / 4096.0) * 2.0 ** -1000 for k in range(count)]


class CdrWriter:
    """
    A message's CDR written field by field: XCDR1, little endian, as rmw and rosbags write it.

    ``buffer`` starts with the encapsulation header (00 01 00 00); each primitive is aligned
    to its size from the start of the payload after it. A string is its uint32 length counting
    the NUL, its bytes and the NUL; a sequence its uint32 count, then its elements.
    """

    HEADER = b'\x00\x01\x00\x00'

    def __init__(self):
        self.buffer = bytearray(self.HEADER)

    def _put(self, fmt, value):
        size = struct.calcsize(fmt)
        self.buffer += bytes(-(len(self.buffer) - len(self.HEADER)) % size)
        self.buffer += struct.pack('<' + fmt, value)

    def int32(self, value):
        self._put('i', value)

    def uint32(self, value):
        self._put('I', value)

    def float64(self, value):
        self._put('d', value)

    def string(self, text):
        data = text.encode() + b'\0'
        self.uint32(len(data))
        self.buffer += data

    def float64s(self, values):
        """Write a ``float64[]``: its count, then the values."""
        self.uint32(len(values))
        for value in values:
            self.float64(value)


class Template:
    """
    One serialized message whose float64 values (and header stamp) are rewritten in place.

    ``data``, the message's CDR (encapsulation header first), holds ``markers(n)`` at the n
    values to rewrite (in the order ``values`` gives them) and, with ``stamped``,
    ``STAMP_MARKER`` in its header stamp. The values must lie an equal stride apart in the
    serialization (a contiguous array, or one per fixed-size sequence element), each marker
    exactly once.
    """

    def __init__(self, data, count, stamped=False):
        self.buffer = bytearray(data)
        order = '<' if self.buffer[1] == 1 else '>'  # CDR encapsulation: 0x0001 little endian
        offsets = [self._find(struct.pack(order + 'd', m)) for m in markers(count)]
        strides = set(np.diff(offsets).tolist()) or {8}
        if len(strides) != 1:
            raise ValueError('the values of the serialized template are not evenly spaced')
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
    cdr = CdrWriter()
    cdr.uint32(len(dims))  # layout.dim: MultiArrayDimension[]
    for label, size, stride in dims:
        cdr.string(label)
        cdr.uint32(size)
        cdr.uint32(stride)
    cdr.uint32(0)  # layout.data_offset
    cdr.float64s(markers(count))
    return Template(cdr.buffer, count)


def trajectory(joint, frame_id, dt_ns, p):
    """Return the template of a stamped one-joint ``JointTrajectory``: p points, dt apart."""
    cdr = CdrWriter()
    cdr.int32(STAMP_MARKER[0])  # header.stamp: builtin_interfaces/Time
    cdr.uint32(STAMP_MARKER[1])
    cdr.string(frame_id)
    cdr.uint32(1)  # joint_names: string[]
    cdr.string(joint)
    cdr.uint32(p)  # points: JointTrajectoryPoint[]
    for step, marker in zip(range(1, p + 1), markers(p)):
        cdr.float64s([marker])  # positions, then velocities, accelerations and effort empty
        for _ in range(3):
            cdr.float64s([])
        sec, nanosec = divmod(step * dt_ns, 10**9)
        cdr.int32(sec)  # time_from_start: builtin_interfaces/Duration
        cdr.uint32(nanosec)
    return Template(cdr.buffer, p, stamped=True)
