"""
SIGINT and SIGTERM end a spin in order, on the main thread.

They set a flag and wake the executor; the spin loop then returns and the caller shuts down.
Not KeyboardInterrupt at whatever line runs (an exception between entering and leaving an rclpy
handle leaves it in use, and the teardown waits for it), and not rclpy's own handlers, which
shut the context down from their own thread while the main thread may be inside rcl (the stock
executor then hung after SIGINT in the bench's rclpy floor node, and the node once died of
SIGSEGV). Create the ``SignalStop`` before ``rclpy.init(...,
signal_handler_options=SignalHandlerOptions.NO)``.
"""

import os
import signal
import threading

import rclpy


class SignalStop:
    """The flag the signals set, and the guard conditions that wake the spin at once."""

    def __init__(self):
        self.event = threading.Event()
        self._guards = []
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: self.event.set())
        # The Python-level handler only runs once the main thread is back from rcl's wait;
        # Python's C handler writes to this pipe the moment the signal lands, and a thread
        # relays it to guard conditions (which may be triggered from any thread).
        read_end, write_end = os.pipe()
        os.set_blocking(write_end, False)
        signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)

        def relay():
            while os.read(read_end, 64):
                self.event.set()
                for guard in self._guards:
                    guard.trigger()
        threading.Thread(target=relay, name='signal-wake', daemon=True).start()

    def wake_on(self, node):
        """Let a signal wake the executor that spins ``node``."""
        self._guards.append(node.create_guard_condition(lambda: None))

    def spin(self, executor, period):
        """Spin until a signal (or the context is shut down), waiting at most ``period`` s."""
        while not self.event.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=period)
