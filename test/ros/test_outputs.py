"""The pre-serialized output messages: the CDR of the same message built field by field."""
import os
import pathlib
import subprocess
import sys

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from roll_forecaster.ros import outputs
from rosbags.typesys import get_typestore, Stores  # the reference; outputs.py writes its own
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

P = 20
DT_NS = 100_000_000
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
REPO = pathlib.Path(__file__).resolve().parents[2]

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPES = TYPESTORE.types


def cdr(message):
    return bytes(TYPESTORE.serialize_cdr(message, message.__msgtype__))


def trajectory_message(values, sec, nanosec, joint='roll', frame_id='base_link', dt_ns=DT_NS):
    """Build the trajectory field by field, as the node did before it kept templates."""
    empty = np.zeros(0)
    points = [TYPES['trajectory_msgs/msg/JointTrajectoryPoint'](
        positions=np.array([value]), velocities=empty, accelerations=empty, effort=empty,
        time_from_start=TYPES['builtin_interfaces/msg/Duration'](*divmod(step * dt_ns, 10**9)))
        for step, value in enumerate(values, start=1)]
    header = TYPES['std_msgs/msg/Header'](
        stamp=TYPES['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id=frame_id)
    return TYPES['trajectory_msgs/msg/JointTrajectory'](
        header=header, joint_names=[joint], points=points)


def float64_array_message(dims, values):
    """Build the Float64MultiArray field by field."""
    layout = TYPES['std_msgs/msg/MultiArrayLayout'](dim=[
        TYPES['std_msgs/msg/MultiArrayDimension'](label=a, size=b, stride=c) for a, b, c in dims],
        data_offset=0)
    return TYPES['std_msgs/msg/Float64MultiArray'](layout=layout, data=np.array(values, float))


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


@pytest.mark.parametrize('p', [1, 10, 20])
@pytest.mark.parametrize('joint', ['r', 'roll', 'roll_angle'])
@pytest.mark.parametrize('frame_id', ['', 'base_link'])
@pytest.mark.parametrize('dt_ns', [DT_NS, 3_333_333])
def test_trajectory_template_of_any_name_and_length_serializes_as_rosbags_does(
        p, joint, frame_id, dt_ns):
    """Names whose lengths shift the alignment of what follows them, and 1 to 20 points."""
    values = np.random.default_rng(p).normal(0.0, 0.1, p).tolist()
    template = outputs.trajectory(joint, frame_id, dt_ns, p)
    template.set_stamp(1_700_000_000, 123_456_789)
    template.values[:] = values
    assert template.serialized() == cdr(
        trajectory_message(values, 1_700_000_000, 123_456_789, joint, frame_id, dt_ns))
    back = deserialize_message(template.serialized(), JointTrajectory)
    assert back.joint_names == [joint] and back.header.frame_id == frame_id
    assert [point.positions[0] for point in back.points] == values
    assert [(q.time_from_start.sec, q.time_from_start.nanosec) for q in back.points] == [
        divmod(step * dt_ns, 10**9) for step in range(1, p + 1)]


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 6).flatmap(lambda n: st.tuples(
    st.just(n), st.lists(finite, min_size=n * P, max_size=n * P))))
def test_float64_array_template_serializes_as_rclpy_does(case):
    experts, values = case
    dims = [('expert', experts, experts * P), ('horizon', P, P)]
    template = outputs.float64_array(dims, experts * P)
    template.values[:] = np.asarray(values)
    assert template.serialized() == cdr(float64_array_message(dims, values))
    back = deserialize_message(template.serialized(), Float64MultiArray)
    assert list(back.data) == values
    assert [(d.label, d.size, d.stride) for d in back.layout.dim] == dims


@pytest.mark.parametrize('dims, count', [
    ([], 3),
    ([('horizon', 1, 1)], 1),
    ([('horizon', 10, 10)], 10),
    ([('horizon', 20, 20)], 20),
    ([('bound', 2, 40), ('horizon', 20, 20)], 40),
    ([('limit', 3, 63), ('horizon', 21, 21)], 63),
    ([('limit', 0, 0), ('horizon', 11, 11)], 0),
    ([('', 2, 6), ('x', 3, 3)], 6),
    ([('abc', 1, 2), ('abcd', 2, 2), ('abcde', 1, 1)], 2),
])
def test_float64_array_template_of_any_layout_serializes_as_rosbags_does(dims, count):
    values = np.random.default_rng(count).normal(0.0, 1.0, count).tolist()
    template = outputs.float64_array(dims, count)
    template.values[:] = values
    assert template.serialized() == cdr(float64_array_message(dims, values))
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
    with pytest.raises(ValueError, match='marker'):
        outputs.Template(cdr(float64_array_message([], np.zeros(2))), 2)


def test_the_outputs_and_the_node_module_import_no_rosbags():
    """A fresh interpreter: the templates built, the node's module imported, no rosbags."""
    code = (
        'import sys\n'
        'import roll_forecaster.ros.node\n'
        'from roll_forecaster.ros import outputs\n'
        "outputs.trajectory('roll', 'base_link', 10**8, 20)\n"
        "outputs.float64_array([('horizon', 20, 20)], 20)\n"
        "leaked = sorted(m for m in sys.modules if m.startswith('rosbags'))\n"
        'assert not leaked, leaked\n'
        'print("ok")\n')
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=120, cwd=REPO, env=os.environ.copy())
    assert done.returncode == 0 and done.stdout.startswith('ok'), done.stderr[-2000:]
