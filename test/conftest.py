"""
Test-wide environment: DDS on loopback only, a ROS domain per test, logs in a temp folder.

Isolation of the end-to-end tests (issue 15):

- ``ros_domain`` (autouse) gives every test a ``ROS_DOMAIN_ID`` of its own, for the rclpy
  contexts it creates in this process and, through ``colcon_install['env']``, for the node and
  replay processes it starts. Nothing an earlier test started (or a parallel run of the suite on
  this machine) shares its graph: the domains are taken in turn from a random offset per run,
  each is held under an advisory lock in the temp folder while its test runs, so two runs of the
  suite on one machine never use one domain at the same time, and a domain in which a process of
  the package runs that this run did not start (an orphan of a killed run, say) is skipped.
- A ROS fixture must live and die with its test: ``spinning_node`` refuses to start outside a
  test's domain (a module- or session-scoped probe would outlive it) and must be shut down when
  its test ends.
- ``no_package_process_left`` (autouse) fails the test, loudly, when a process of this package
  that the run started (a colcon-installed tool, or ``python -m roll_forecaster...``) is still
  running after it, and kills it; ``no_package_process_left_at_exit`` does the same at the end of
  the run.
"""
import contextlib
import fcntl
import os
import pathlib
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
# Live = offline: the largest |difference| [rad] accepted between two code paths' forecasts of
# one window (the node's one-window call and a batch, one session or fused, ONNX Runtime or
# TorchScript). Their float32 results may differ in the last bits with the CPU's kernels
# (issue 30: 1.1e-8 rad on an AMD EPYC where another CPU gave 0); a real mismatch (another
# window, another model, a missed sample) is orders of magnitude larger.
PARITY_RAD = 1e-5
# Domains whose DDS ports stay out of Linux's ephemeral port range (32768-60999): 0-101 and
# 215-232. 0 is every ROS user's default and 101 is in the demo's range (ros/install.py): left out.
DOMAINS = [*range(1, 101), *range(215, 233)]
_RUN = random.SystemRandom()
_next_domain = _RUN.randrange(len(DOMAINS))  # a random offset per run, then one domain per test
# Every process this run starts inherits RUN_MARK, so the leak guard finds it even when it was
# reparented; the value tells this run from parallel ones.
RUN_MARK = 'ROLL_FORECASTER_TEST_RUN'
os.environ[RUN_MARK] = f'{os.getpid()}-{_RUN.getrandbits(32):08x}'
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# Outside a test (collection, session set-up) ROS stays off the default domain 0 too.
os.environ['ROS_DOMAIN_ID'] = str(DOMAINS[_next_domain])
os.environ['ROS_LOG_DIR'] = tempfile.mkdtemp(prefix='roll_forecaster_roslog_')

LOCKS = pathlib.Path(tempfile.gettempdir())  # one lock file per domain, shared by parallel runs

_test_domain = None  # the domain of the running test, None between tests
_contexts = []  # rclpy contexts spinning_node started in the running test


def _claim_domain(timeout=60.0):
    """Take the next domain nothing else on this machine uses; return (domain, lock fd)."""
    global _next_domain
    end = time.monotonic() + timeout
    while True:
        busy = _foreign_domains()
        for _ in range(len(DOMAINS)):
            domain = DOMAINS[_next_domain]
            _next_domain = (_next_domain + 1) % len(DOMAINS)
            if str(domain) in busy:
                continue
            path = LOCKS / f'roll_forecaster_ros_domain_{domain}.lock'
            try:
                fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o666)
            except OSError:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            return domain, fd
        if time.monotonic() > end:
            raise RuntimeError(f'every ROS domain of {DOMAINS} is in use on this machine')
        time.sleep(0.5)


@pytest.fixture(autouse=True)
def ros_domain(monkeypatch):
    """Give this test a ROS_DOMAIN_ID of its own; check its in-process ROS nodes are shut down."""
    global _test_domain
    domain, lock = _claim_domain()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))  # rclpy reads it when a context starts
    _test_domain = domain
    try:
        yield domain
        alive = [c for c in _contexts if c.ok()]
        for context in alive:
            context.try_shutdown()
        assert not alive, f'{len(alive)} rclpy context(s) of spinning_node outlived the test'
    finally:
        _contexts.clear()
        _test_domain = None
        os.close(lock)


def shared_folder(tmp_path_factory, name, make):
    """
    Return a folder that ``make(folder)`` filled once for the whole run, every worker included.

    Without pytest-xdist it is made in this run's temp folder. Under xdist every worker is a
    session of its own: the first to ask makes it in the run's shared temp root, under a file
    lock, and the others wait for it and use it (``done`` marks a folder made whole).
    """
    import filelock
    worker = os.environ.get('PYTEST_XDIST_WORKER')
    root = tmp_path_factory.getbasetemp()
    if worker is not None:
        root = root.parent  # the run's root, above every worker's own temp folder
    folder = root / name
    with filelock.FileLock(str(root / f'{name}.lock')):
        if not (folder / 'done').exists():
            folder.mkdir(exist_ok=True)
            make(folder)
            (folder / 'done').touch()
    return folder


def _colcon(base):
    colcon = pathlib.Path(sys.executable).parent / 'colcon'
    subprocess.run(
        [str(colcon), '--log-base', str(base / 'log'), 'build', '--base-paths', str(REPO),
         '--build-base', str(base / 'build'), '--install-base', str(base / 'install'),
         '--packages-select', 'roll_forecaster'],
        cwd=base, check=True, capture_output=True, env=os.environ.copy())


@pytest.fixture(scope='session')
def _colcon_build(tmp_path_factory):
    from roll_forecaster.ros.install import installed_environment
    base = shared_folder(tmp_path_factory, 'colcon', _colcon)
    env, lib = installed_environment(base / 'install')
    return env, lib, base / 'install'


@pytest.fixture
def colcon_install(_colcon_build, ros_domain):
    """
    Colcon-build the package into a temporary install base, as a user would, once per run.

    Returns the environment ``source install/setup.bash`` gives, with this test's
    ``ROS_DOMAIN_ID``, the ``lib/roll_forecaster`` folder ``ros2 run`` resolves executables in,
    and the install base.
    """
    env, lib, install = _colcon_build
    return {'env': dict(env, ROS_DOMAIN_ID=str(ros_domain)), 'lib': lib, 'install': install}


@contextlib.contextmanager
def spinning_node(name):
    """Yield an rclpy node of this test process, spun by an executor in a thread of its own."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    if _test_domain is None or os.environ.get('ROS_DOMAIN_ID') != str(_test_domain):
        raise RuntimeError(f'spinning_node({name!r}) outside a test: a ROS fixture must be '
                           "function-scoped, in its test's ROS_DOMAIN_ID")
    context = rclpy.Context()
    rclpy.init(context=context)
    _contexts.append(context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield node
    finally:
        # The spin thread ends before the node goes: a node released by the thread that last
        # used it is destroyed there, holding the GIL while Fast DDS waits on its discovery
        # listener (one run hung in rmw_destroy_node in that thread, 2026-12-23).
        executor.shutdown(timeout_sec=2)
        spinner.join(timeout=5)
        node.destroy_node()
        rclpy.shutdown(context=context)


def matched(node, *topics):
    """
    Tell whether every subscription of ``node`` on ``topics`` has matched a publisher (in DDS).

    The graph (``count_publishers``) can list the node's publisher before this side's reader has
    matched its writer; a test that starts the data then could miss the first outputs.
    """
    return all(s.get_publisher_count() > 0 for s in node.subscriptions if s.topic_name in topics)


def _ancestors(pid):
    """Yield the parent, grandparent, ... of ``pid`` (ends silently where /proc does)."""
    while pid > 1:
        try:
            stat = pathlib.Path(f'/proc/{pid}/stat').read_text()
        except OSError:
            return
        pid = int(stat.rsplit(')', 1)[1].split()[1])
        yield pid


def _is_package_tool(argv):
    """Tell whether ``argv`` runs a colcon-installed tool or ``python -m roll_forecaster...``."""
    for i, arg in enumerate(argv[:4]):  # the interpreter, its options, a script or -m MODULE
        path = pathlib.PurePath(arg)
        if path.parent.name == 'roll_forecaster' and path.parent.parent.name == 'lib':
            return True
        if arg.startswith('-m'):
            module = arg[2:] or (argv[i + 1] if i + 1 < len(argv) else '')
            return module.split('.')[0] == 'roll_forecaster'
    return False


def _package_tools():
    """Yield (pid, command line, environment or None if unreadable) of running package tools."""
    me = os.getpid()
    for entry in pathlib.Path('/proc').iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            argv = (entry / 'cmdline').read_bytes().decode(errors='replace').split('\0')[:-1]
            if not argv or not _is_package_tool(argv):
                continue  # (a zombie has an empty command line: it is gone from DDS)
            try:
                environ = dict(item.partition('=')[::2] for item in (
                    entry / 'environ').read_bytes().decode(errors='replace').split('\0') if item)
            except OSError:
                environ = None  # another user's
        except OSError:
            continue  # it ended meanwhile
        yield int(entry.name), argv, environ


def _ours(pid, environ):
    return (environ or {}).get(RUN_MARK) == os.environ[RUN_MARK] or os.getpid() in _ancestors(pid)


def package_processes():
    """Return {pid: command line} of the running processes of this package this run started."""
    return {pid: ' '.join(argv) for pid, argv, environ in _package_tools()
            if _ours(pid, environ)}


def _foreign_domains():
    """
    Return the domains of the package's processes this run did not start.

    Another session's node, or an orphan of a run that was killed before it could stop its
    processes (they live on after their parent), would be in a test's graph: its domain is skipped.
    """
    return {environ.get('ROS_DOMAIN_ID', '0') for pid, _, environ in _package_tools()
            if environ is not None and not _ours(pid, environ)}


def _kill_and_report(when):
    leaked = package_processes()
    if not leaked:
        return
    for pid in leaked:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    end = time.monotonic() + 10
    while package_processes().keys() & leaked.keys() and time.monotonic() < end:
        time.sleep(0.05)
    pytest.fail(f'{when} left {len(leaked)} process(es) of roll_forecaster running (now '
                'killed): ' + '; '.join(f'pid {pid}: {cmd}' for pid, cmd in leaked.items()),
                pytrace=False)


@pytest.fixture(autouse=True)
def no_package_process_left(ros_domain, request):
    """Fail the test if a node, replay or other tool it started is still running after it."""
    yield
    _kill_and_report(request.node.nodeid)


@pytest.fixture(scope='session', autouse=True)
def no_package_process_left_at_exit():
    """Fail the run if a process of the package it started still runs at its end."""
    yield
    _kill_and_report('the test session')
