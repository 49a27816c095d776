"""
A single-threaded executor that keeps its wait set between wakes.

rclpy's SingleThreadedExecutor rebuilds its wait set in Python and wraps every callback in a
Task at each wake. With an IMU at 100 Hz and three 20 Hz gauges that machinery costs a few %
of a core here: a no-op node with the same four inputs used 6.3 % under it, and 2.9 % under
this loop with raw messages decoded by rosbags (docs/benchmarks.md). ``LeanExecutor`` lays the
node's entities out once, again only when they change, and calls each callback directly, in the
stock executor's order (timers, subscriptions, guard conditions, services, waitables).
Everything a plain node has runs: subscriptions, timers, services (the parameter services),
guard conditions and waitables (QoS event handlers). What needs a running event loop does not:
coroutine callbacks and service clients are refused when the node is laid out.
"""

import inspect

from rclpy.exceptions import InvalidHandle
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription
from rclpy.utilities import timeout_sec_to_nsec
from rclpy.waitable import NumberOfEntities


class Layout:
    """One node set's entities and the rcl wait set sized for them."""

    def __init__(self, nodes, guards, context):
        self.subscriptions = [s for n in nodes for s in n.subscriptions]
        self.timers = [t for n in nodes for t in n.timers]
        self.services = [s for n in nodes for s in n.services]
        self.node_guards = [g for n in nodes for g in n.guards]
        self.waitables = [w for n in nodes for w in n.waitables]
        if any(True for n in nodes for _ in n.clients):
            raise ValueError('LeanExecutor runs no service clients; use an rclpy executor')
        callbacks = [e.callback for e in
                     (*self.subscriptions, *self.timers, *self.services, *self.node_guards)]
        if any(inspect.iscoroutinefunction(c) for c in callbacks):
            raise ValueError('LeanExecutor runs no coroutine callbacks; use an rclpy executor')
        # What runs each ready entity, by its rcl pointer: a wake looks up the few ready ones
        # instead of testing every entity of the node against the ready lists.
        self.work = [{t.handle.pointer: (t, _run_timer) for t in self.timers}, {
            s.handle.pointer: (s, _run_subscription if s._callback_type
                               is Subscription.CallbackType.MessageOnly else _run_with_info)
            for s in self.subscriptions},
            {g.handle.pointer: (g, _run_guard) for g in self.node_guards},
            {s.handle.pointer: (s, _run_service) for s in self.services}]
        self.guards = self.node_guards + guards
        self.handles = [e.handle for e in
                        (*self.subscriptions, *self.guards, *self.timers, *self.services)]
        self.handles += self.waitables  # a waitable enters its own handles
        count = NumberOfEntities(len(self.subscriptions), len(self.guards), len(self.timers), 0,
                                 len(self.services))
        for waitable in self.waitables:
            count += waitable.get_num_entities()
        self.wait_set = _rclpy.WaitSet(
            count.num_subscriptions, count.num_guard_conditions, count.num_timers,
            count.num_clients, count.num_services, count.num_events, context.handle)

    def wait(self, timeout_nsec):
        """
        Block until an entity is ready; return the ready (timers, subs, guards, services).

        Every handle is held in use meanwhile, as rclpy's executors do, so another thread that
        destroys an entity (or the executor's guard conditions at shutdown) only marks it; an
        already destroyed one raises InvalidHandle.
        """
        entered = []
        try:
            for handle in self.handles:
                handle.__enter__()
                entered.append(handle)
            wait_set = self.wait_set
            wait_set.clear_entities()
            for subscription in self.subscriptions:
                wait_set.add_subscription(subscription.handle)
            for guard in self.guards:
                wait_set.add_guard_condition(guard.handle)
            for timer in self.timers:
                wait_set.add_timer(timer.handle)
            for service in self.services:
                wait_set.add_service(service.handle)
            for waitable in self.waitables:
                waitable.add_to_wait_set(wait_set)
            wait_set.wait(timeout_nsec)
            ready = [wait_set.get_ready_entities(kind)
                     for kind in ('timer', 'subscription', 'guard_condition', 'service')]
            return [*ready, [w for w in self.waitables if w.is_ready(wait_set)]]
        finally:
            for handle in reversed(entered):
                handle.__exit__(None, None, None)

    def ready_work(self, timers, subscriptions, guards, services, waitables):
        """Return (entity, runner) pairs in the stock executor's order."""
        work = [entry for ready, entries in zip((timers, subscriptions, guards, services),
                                                self.work)
                for entry in map(entries.get, ready) if entry is not None]
        return work + [(w, _run_waitable) for w in waitables]


class LeanExecutor(Executor):
    """Run the callbacks of its nodes on the calling thread, one wake at a time."""

    def __init__(self, *, context=None):
        super().__init__(context=context)
        self._layout = None

    def _current_layout(self):
        # rebuilt after a wake by self._guard: rclpy triggers it on every node added and every
        # entity created or destroyed
        if self._layout is None:
            self._layout = Layout(self.get_nodes(), [self._guard, self._sigint_gc], self._context)
        return self._layout

    def spin_once(self, timeout_sec=None):
        """Wait for work up to ``timeout_sec`` (forever if None) and run all that is ready."""
        if self._is_shutdown:
            return
        try:
            with self._context.handle:  # rclpy's signal handler may shut it down meanwhile
                layout = self._current_layout()
                ready = layout.wait(timeout_sec_to_nsec(timeout_sec))
            if self._is_shutdown:
                return
            if not self._context.ok():
                raise ExternalShutdownException()
            if self._guard.handle.pointer in ready[2]:
                self._layout = None  # entities may have changed: lay out before the next wait
            work = layout.ready_work(*ready)
        except InvalidHandle:
            if not self._context.ok():
                raise ExternalShutdownException() from None
            self._layout = None  # an entity was destroyed meanwhile: lay out again
            return
        for entity, run in work:
            try:
                run(entity)
            except InvalidHandle:
                pass  # an earlier callback of this wake destroyed it; laid out again next wake

    def shutdown(self, timeout_sec=None):
        """Free the wait set while the context still lives, then shut down as rclpy does."""
        self._layout = None
        return super().shutdown(timeout_sec)

    def spin_once_until_future_complete(self, future, timeout_sec=None):
        """Run one wake, as ``spin_once`` (the future's callback wakes this executor)."""
        self.spin_once(timeout_sec)


def _run_timer(timer):
    if timer.handle.is_timer_ready():  # rcl reports a cancelled timer ready
        timer.handle.call_timer()
        timer.callback()


def _run_subscription(subscription):
    taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
    if taken is not None:
        subscription.callback(taken[0])


def _run_with_info(subscription):
    taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
    if taken is not None:
        subscription.callback(*taken)


def _run_guard(guard):
    if guard.callback is not None:
        guard.callback()


def _run_service(service):
    request, header = service.handle.service_take_request(service.srv_type.Request)
    if header is not None:
        service.send_response(service.callback(request, service.srv_type.Response()), header)


def _run_waitable(waitable):
    coroutine = waitable.execute(waitable.take_data())
    try:
        coroutine.send(None)
    except StopIteration:
        return
    coroutine.close()
    raise RuntimeError('a waitable awaited a future; LeanExecutor runs synchronous work only')
