"""Test-wide environment: DDS on loopback only, a domain per run, logs in a temp folder."""
import contextlib
import os
import pathlib
import random
import subprocess
import sys
import tempfile
import threading

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))
os.environ['ROS_LOG_DIR'] = tempfile.mkdtemp(prefix='roll_forecaster_roslog_')

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory):
    """
    Colcon-build the package into a temporary install base, as a user would, once per run.

    Returns the environment ``source install/setup.bash`` gives, the ``lib/roll_forecaster``
    folder ``ros2 run`` resolves executables in, and the install base.
    """
    from roll_forecaster.ros.install import installed_environment
    base = tmp_path_factory.mktemp('colcon')
    colcon = pathlib.Path(sys.executable).parent / 'colcon'
    subprocess.run(
        [str(colcon), '--log-base', str(base / 'log'), 'build', '--base-paths', str(REPO),
         '--build-base', str(base / 'build'), '--install-base', str(base / 'install'),
         '--packages-select', 'roll_forecaster'],
        cwd=base, check=True, capture_output=True, env=os.environ.copy())
    env, lib = installed_environment(base / 'install')
    env['ROS_DOMAIN_ID'] = os.environ['ROS_DOMAIN_ID']
    return {'env': env, 'lib': lib, 'install': base / 'install'}


@contextlib.contextmanager
def spinning_node(name):
    """Yield an rclpy node of this test process, spun by an executor in a thread of its own."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    try:
        yield node
    finally:
        executor.shutdown(timeout_sec=2)
        node.destroy_node()
        rclpy.shutdown(context=context)
