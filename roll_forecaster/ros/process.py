"""
The node's process around its spin: fault dumps, memory, a bounded end.

``prepare`` comes first in ``main`` (every thread's stack on a fatal signal; the ONNX Runtime
sessions run on one thread by their own options, and torch is not loaded),
``release_startup_memory`` once the node is built, ``bound_shutdown`` before the teardown, and
``exit_now`` last: the process ends once ROS is released, without the interpreter's teardown.
"""

import ctypes
import ctypes.util
import faulthandler
import gc

import rclpy.logging
from roll_forecaster import cli

SHUTDOWN_DEADLINE = 10.0  # s from the end of the spin to the end of the process, at most


def prepare():
    """Dump every thread's stack on a fatal signal."""
    faulthandler.enable(all_threads=True)  # a fatal signal prints every thread's stack first


def bound_shutdown(deadline=SHUTDOWN_DEADLINE):
    """
    End the process (exit 1) should the shutdown take more than ``deadline`` s from here.

    Should rclpy's teardown block (two threads, one lock), faulthandler's own C thread prints
    every thread's stack and ends the process.
    """
    faulthandler.dump_traceback_later(deadline, exit=True)


def release_startup_memory():
    """
    Collect the start-up garbage, freeze what survives, give the freed heap back to the OS.

    Loading the experts builds their ONNX graphs, the fused graph and its checks in Python
    (tens of MB, freed once the sessions exist); glibc keeps freed heap mapped, so the node's
    RSS would carry it for the life of the process (22 MB of the default set here; glibc's
    ``malloc_trim`` returns it). The objects that live on (rclpy, numpy, ONNX Runtime, the
    forecaster: about 50,000) are moved out of the collector's generations (``gc.freeze``),
    so a full collection while forecasting walks only what was made since, not all of them
    inside a message callback (the collector's 26 runs took 49 ms in all over 20 s of the
    default node here, with one full collection).
    """
    gc.collect()
    gc.freeze()
    try:
        ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6').malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to give back this way
        pass


def exit_now(code):
    """
    End the process once the node is shut down and its logs are flushed, without teardown.

    Everything ROS is released in a few ms; the interpreter's own teardown (the finalizers of
    ONNX Runtime, and of torch when a file runs through it) took another 1.0-1.3 s here, which
    a supervisor that stops the node with SIGINT or SIGTERM should not wait for (issue 13: exit
    0 within 1 s in every state).
    """
    rclpy.logging.shutdown()
    cli.exit_without_teardown(code)
