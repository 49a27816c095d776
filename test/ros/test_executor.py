"""LeanExecutor with real rclpy nodes: what a plain node needs runs, the rest is refused."""
import threading
import time

from conftest import spinning_node
import pytest
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from roll_forecaster.ros.executor import LeanExecutor
from std_msgs.msg import Float64

TIMEOUT = 20.0
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def wait_for(condition, timeout=TIMEOUT):
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, 'timed out'
        time.sleep(0.02)


@pytest.fixture
def lean():
    """Yield a node of its own context, spun by LeanExecutor in a thread, and spin errors."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('lean_under_test', context=context)
    executor = LeanExecutor(context=context)
    executor.add_node(node)
    errors = []

    def spin():
        try:
            executor.spin()
        except Exception as error:  # the test asserts on it
            errors.append(error)
    thread = threading.Thread(target=spin, daemon=True)
    yield node, executor, context, thread, errors
    executor.shutdown(timeout_sec=2)
    if thread.is_alive():
        thread.join(timeout=5)
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def test_subscriptions_timers_parameter_services_and_resubscribing_from_a_callback(lean):
    node, executor, _, thread, errors = lean
    received, with_info, ticks = [], [], []
    node.declare_parameter('topic', 'numbers')
    subscriptions = [node.create_subscription(Float64, 'numbers', received.append, RELIABLE)]
    node.create_subscription(Float64, 'numbers', lambda m, info: with_info.append(info),
                             RELIABLE)
    node.create_timer(0.05, lambda: ticks.append(time.monotonic()))

    def on_set(parameters):  # runs in a parameter service callback, i.e. on the executor
        for parameter in parameters:
            node.destroy_subscription(subscriptions.pop())
            subscriptions.append(node.create_subscription(
                Float64, parameter.value, received.append, RELIABLE))
        return SetParametersResult(successful=True)
    node.add_on_set_parameters_callback(on_set)
    thread.start()
    with spinning_node('lean_peer') as peer:
        numbers = peer.create_publisher(Float64, 'numbers', RELIABLE)
        others = peer.create_publisher(Float64, 'other_numbers', RELIABLE)
        wait_for(lambda: numbers.get_subscription_count() == 2)
        for value in range(20):
            numbers.publish(Float64(data=float(value)))
        wait_for(lambda: len(received) == 20 and len(with_info) == 20)
        assert [m.data for m in received] == [float(v) for v in range(20)]
        assert all(info['source_timestamp'] > 0 for info in with_info)
        wait_for(lambda: len(ticks) >= 5)
        assert all(b - a > 0.02 for a, b in zip(ticks, ticks[1:]))

        client = AsyncParameterClient(peer, 'lean_under_test')
        assert client.wait_for_services(timeout_sec=TIMEOUT)
        future = client.set_parameters([Parameter('topic', value='other_numbers')])
        wait_for(future.done)
        assert future.result().results[0].successful
        wait_for(lambda: others.get_subscription_count() == 1)
        others.publish(Float64(data=99.0))
        wait_for(lambda: received[-1].data == 99.0)
        future = client.get_parameters(['topic'])
        wait_for(future.done)
        assert future.result().values[0].string_value == 'other_numbers'
    assert not errors


def test_shutdown_from_another_thread_ends_spin(lean):
    node, executor, _, thread, errors = lean
    node.create_timer(0.01, lambda: None)
    thread.start()
    time.sleep(0.2)
    assert executor.shutdown(timeout_sec=2)
    thread.join(timeout=5)
    assert not thread.is_alive() and not errors


def test_context_shutdown_raises_external_shutdown(lean):
    _, _, context, thread, errors = lean
    thread.start()
    time.sleep(0.2)
    context.shutdown()
    thread.join(timeout=5)
    assert not thread.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], ExternalShutdownException)


@pytest.mark.parametrize('entity', ['coroutine callback', 'service client'])
def test_what_needs_an_event_loop_is_refused_with_the_reason(lean, entity):
    node, executor, _, _, _ = lean
    if entity == 'service client':
        from rcl_interfaces.srv import ListParameters
        node.create_client(ListParameters, 'somewhere')
    else:
        async def callback(message):
            pass
        node.create_subscription(Float64, 'numbers', callback, RELIABLE)
    with pytest.raises(ValueError, match=entity):
        executor.spin_once(timeout_sec=0.01)
