"""The pre-serialized output messages: the CDR of the same message built field by field."""
from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from roll_forecaster.ros import outputs
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

P = 20
DT_NS = 100_000_000
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


TYPES = outputs.TYPESTORE.types


def cdr(message):
    return bytes(outputs.TYPESTORE.serialize_cdr(message, message.__msgtype__))


def trajectory_message(values, sec, nanosec):
    """Build the trajectory field by field, as the node did before it kept templates."""
    empty = np.zeros(0)
    points = [TYPES['trajectory_msgs/msg/JointTrajectoryPoint'](
        positions=np.array([value]), velocities=empty, accelerations=empty, effort=empty,
        time_from_start=TYPES['builtin_interfaces/msg/Duration'](*divmod(step * DT_NS, 10**9)))
        for step, value in enumerate(values, start=1)]
    header = TYPES['std_msgs/msg/Header'](
        stamp=TYPES['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id='base_link')
    return TYPES['trajectory_msgs/msg/JointTrajectory'](
        header=header, joint_names=['roll'], points=points)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=P, max_size=P), st.integers(0, 2**31 - 1),
       st.integers(0, 10**9 - 1))
def test_trajectory_template_serializes_as_the_message_does(values, sec, nanosec):
    template = outputs.trajectory('roll', 'base_link', DT_NS, P)
    template.set_stamp(sec, nanosec)
    template.values[:] = values
    assert template.serialized() == cdr(trajectory_message(values, sec, nanosec))
    back = deserialize_message(template.serialized(), JointTrajectory)  # what rclpy reads
    assert [point.positions[0] for point in back.points] == values
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (sec, nanosec)
    assert back.joint_names == ['roll'] and back.header.frame_id == 'base_link'
    assert [(q.time_from_start.sec, q.time_from_start.nanosec) for q in back.points] == [
        divmod(step * DT_NS, 10**9) for step in range(1, P + 1)]


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 6).flatmap(lambda n: st.tuples(
    st.just(n), st.lists(finite, min_size=n * P, max_size=n * P))))
def test_float64_array_template_serializes_as_rclpy_does(case):
    experts, values = case
    dims = [('expert', experts, experts * P), ('horizon', P, P)]
    template = outputs.float64_array(dims, experts * P)
    template.values[:] = np.asarray(values)
    layout = TYPES['std_msgs/msg/MultiArrayLayout'](dim=[
        TYPES['std_msgs/msg/MultiArrayDimension'](label=a, size=b, stride=c) for a, b, c in dims],
        data_offset=0)
    message = TYPES['std_msgs/msg/Float64MultiArray'](layout=layout, data=np.array(values))
    assert template.serialized() == cdr(message)
    back = deserialize_message(template.serialized(), Float64MultiArray)
    assert list(back.data) == values
    assert [(d.label, d.size, d.stride) for d in back.layout.dim] == dims


def test_a_template_is_rewritten_in_place_tick_after_tick():
    template = outputs.trajectory('roll', 'base_link', DT_NS, P)
    for tick in (7, 8):
        values = np.linspace(-0.1, 0.1, P) * tick
        template.set_stamp(*divmod(tick * DT_NS, 10**9))
        template.values[:] = values
        back = deserialize_message(template.serialized(), JointTrajectory)
        assert [point.positions[0] for point in back.points] == values.tolist()
        assert back.header.stamp.sec * 10**9 + back.header.stamp.nanosec == tick * DT_NS
        assert back.points[-1].time_from_start.sec == 2


def test_a_template_refuses_values_it_cannot_find():
    layout = TYPES['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0)
    message = TYPES['std_msgs/msg/Float64MultiArray'](layout=layout, data=np.zeros(2))
    with pytest.raises(ValueError, match='marker'):
        outputs.Template(message, 2)
