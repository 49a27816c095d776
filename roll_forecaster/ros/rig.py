"""
The ROS rig of the benchmarks: drive an installed node over loopback DDS and time it.

``SensorRig`` publishes IMU and gauge messages on a schedule from this process and times the
forecasts that come back; ``drive`` runs a node process against it and reads its start-up time
to ready (its log), CPU, RSS and whether libtorch is mapped (/proc); ``serve_null_node`` is the
framework floor (the node's inputs with no-op callbacks, run as ``python -m
roll_forecaster.ros.rig EXECUTOR``: no torch, like the node); ``bench_nodes`` is the ``node``
part of ``bench``: every variant, the baseline and the floors. ``roll_forecaster.bench`` is the
command line that writes docs/benchmarks.md from these.
"""

import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
from roll_forecaster import cli, threads
from roll_forecaster.data.ticks import first_tick
from roll_forecaster.evaluation.bench_report import percentiles_us, pool_runs
from roll_forecaster.forecast import model_file
from roll_forecaster.forecast.settings import SHIPPED_EXPERTS
from roll_forecaster.ros.executor import LeanExecutor
from roll_forecaster.ros.install import installed_environment
from roll_forecaster.ros.signals import SignalStop
from tqdm import tqdm

GAUGE_RATE = 20.0  # Hz, as in the simulated bags


def proc_cpu_seconds(pid):
    """User + system CPU seconds of process ``pid``."""
    fields = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def proc_rss_mb(pid):
    """Resident set size of process ``pid`` in MB."""
    for line in pathlib.Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f'no VmRSS for process {pid}')


def clean_environment(env):
    """
    ``env`` less every thread variable (BLAS, OpenMP, ``ROLL_FORECASTER_THREADS``).

    What a user's plain shell gives the entry points: the bench sets no thread count of its
    own, so what it measures is what the installed node does by itself (issue 30: the bench had
    ``OPENBLAS_NUM_THREADS=1`` from the Makefile and never saw the node's spinning BLAS workers).
    """
    return {k: v for k, v in env.items() if k not in (*threads.VARIABLES, threads.ENV)}


def installed_node(prefix):
    """Return (clean environment, node executable) of the colcon install at ``prefix``."""
    env, lib = installed_environment(prefix)
    env = clean_environment(env)
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        os.environ[name] = env[name]  # this process's rclpy joins the node's graph
    return env, lib / 'node'


def interrupt(*children):
    """SIGINT each running child process (None: none), then wait 20 s for each, else kill it."""
    children = [child for child in children if child is not None]
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGINT)
    for child in children:
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


class SensorRig:
    """
    Publish IMU and gauge messages on a schedule and time the forecasts that come back.

    Stamps are the wall-clock publish times, so every grid tick's completing message (the
    first sample at or after t_k of the channel that arrives last) is known exactly.
    """

    def __init__(self, imu_rate, duration, all_outputs=False):
        from geometry_msgs.msg import PointStamped
        import rclpy
        from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
        from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Imu
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory
        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('roll_forecaster_bench', context=self.context,
                                      start_parameter_services=False)
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        self.imu_pub = self.node.create_publisher(
            Imu, 'imu', qos_profile_sensor_data, event_callbacks=quiet)
        self.gauge_pubs = {g: self.node.create_publisher(
            PointStamped, f'wave_height/{g}', qos_profile_sensor_data, event_callbacks=quiet)
            for g in ('bow', 'port', 'starboard')}
        self.arrivals = []
        self.trajectory_type = JointTrajectory
        self.node.create_subscription(
            JointTrajectory, 'roll_forecast/trajectory', self._on_forecast,
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), raw=True,
            event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        if all_outputs:  # the node skips an output nobody subscribes to
            for topic in ('roll_forecast', 'roll_forecast/interval'):
                self.node.create_subscription(
                    Float64MultiArray, topic, lambda data: None,
                    QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE), raw=True)
        self.imu_msg, self.gauge_msg = Imu(), PointStamped()
        self.imu_msg.header.frame_id = self.gauge_msg.header.frame_id = 'base_link'
        self.imu_rate, self.duration = imu_rate, duration
        self.published = {c: [] for c in ('roll', 'wave_bow', 'wave_port', 'wave_starboard')}
        self.executor = LeanExecutor(context=self.context)  # the node's, so as not to add lag
        self.executor.add_node(self.node)
        self.spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self.spinner.start()

    def _on_forecast(self, serialized):
        """Note the arrival time; decoding waits until the run is over (raw subscription)."""
        self.arrivals.append((time.perf_counter_ns(), serialized))

    def wait_for_node(self, timeout=60.0):
        """Wait until the node subscribes to every input and publishes the trajectory."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if (self.imu_pub.get_subscription_count() and self.node.count_publishers(
                    'roll_forecast/trajectory') and all(
                    p.get_subscription_count() for p in self.gauge_pubs.values())):
                time.sleep(0.5)
                return
            time.sleep(0.1)
        raise RuntimeError('the node did not appear on the ROS graph')

    def _stamp(self, header, now_ns):
        header.stamp.sec, header.stamp.nanosec = divmod(now_ns, 10**9)

    def run(self):
        """Publish for ``duration`` s: IMU at ``imu_rate`` Hz (a roll sine), gauges at 20 Hz."""
        events = sorted([(i / self.imu_rate, 'roll')
                         for i in range(int(self.duration * self.imu_rate))]
                        + [(j / GAUGE_RATE, g) for j in range(int(self.duration * GAUGE_RATE))
                           for g in ('bow', 'port', 'starboard')])
        start = time.perf_counter()
        for offset, channel in tqdm(events, desc=f'node @ IMU {self.imu_rate:g} Hz',
                                    file=sys.stderr, mininterval=1.0):
            delay = start + offset - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            wall_ns = time.time_ns()
            phase = 2 * np.pi * wall_ns * 1e-9 / 2.17
            if channel == 'roll':
                self._stamp(self.imu_msg.header, wall_ns)
                half = 0.1 * np.sin(phase)
                self.imu_msg.orientation.x, self.imu_msg.orientation.w = np.sin(half), np.cos(half)
                sent = time.perf_counter_ns()
                self.imu_pub.publish(self.imu_msg)
                self.published['roll'].append((wall_ns, sent))
            else:
                self._stamp(self.gauge_msg.header, wall_ns)
                self.gauge_msg.point.z = 0.1 * np.cos(phase)
                sent = time.perf_counter_ns()
                self.gauge_pubs[channel].publish(self.gauge_msg)
                self.published[f'wave_{channel}'].append((wall_ns, sent))
        time.sleep(1.0)

    def latencies(self, dt, d):
        """Return publish-to-forecast latencies [ns] and the eligible ticks that got none."""
        stamps = {c: np.array([s for s, _ in v]) for c, v in self.published.items()}
        sent = {c: np.array([t for _, t in v]) for c, v in self.published.items()}
        dt_ns = round(dt * 1e9)
        latencies, forecast_ticks = [], set()
        from rclpy.serialization import deserialize_message
        for arrival, serialized in self.arrivals:
            stamp = deserialize_message(serialized, self.trajectory_type).header.stamp
            t0_ns = stamp.sec * 10**9 + stamp.nanosec
            tick = round(t0_ns / dt_ns)
            forecast_ticks.add(tick)
            completing = max(sent[c][np.searchsorted(stamps[c], tick * dt_ns)] for c in stamps)
            latencies.append(arrival - completing)
        first = max(first_tick(s[0] * 1e-9, dt) for s in stamps.values()) + d  # bracketed start
        last = min(int(s[-1] // dt_ns) for s in stamps.values())
        eligible = set(range(first, last + 1))
        return latencies, len(eligible), len(eligible - forecast_ticks)

    def close(self):
        """Stop spinning and shut this process's ROS context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


# The line a node logs once it is built (experts loaded and checked, subscribed, publishing):
# the static node's "model ..." line, the adaptive node's "waiting for inputs ...", the floor's
# "floor ready".
READY_LINE = re.compile(r'\]: (model |waiting for inputs |floor ready)')


def holds_torch(pid):
    """Whether process ``pid`` has libtorch mapped (/proc/PID/maps)."""
    return 'libtorch' in pathlib.Path(f'/proc/{pid}/maps').read_text()


def drive(command, env, imu_rate, duration, all_outputs=False):
    """
    Run ``command`` (a node process) against the sensor rig; return (rig, figures).

    Figures: CPU and RSS over the run, libtorch mapped or not, and ``ready_s``: from the start
    of the process to its ``READY_LINE`` on stderr (None if it logs none, e.g. the floors).
    """
    started = time.monotonic()
    process = subprocess.Popen(command, env=dict(env, RCUTILS_LOGGING_BUFFERED_STREAM='0'),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []  # (seconds since the start, line) of everything the node writes to stderr
    reader = threading.Thread(target=lambda: lines.extend(
        (time.monotonic() - started, line) for line in process.stderr), daemon=True)
    reader.start()
    rig = SensorRig(imu_rate, duration, all_outputs)
    try:
        rig.wait_for_node()
        rss_start, torch_mapped = proc_rss_mb(process.pid), holds_torch(process.pid)
        cpu_start, wall_start = proc_cpu_seconds(process.pid), time.monotonic()
        rig.run()
        cpu = (proc_cpu_seconds(process.pid) - cpu_start) / (time.monotonic() - wall_start)
        rss_end = proc_rss_mb(process.pid)
    finally:
        rig.close()
        interrupt(process)
        reader.join(timeout=5)
    ready = [t for t, line in lines if READY_LINE.search(line)]
    return rig, {'imu_rate_hz': imu_rate, 'gauge_rate_hz': GAUGE_RATE, 'duration_s': duration,
                 'cpu_percent_of_one_core': 100 * cpu, 'rss_mb_start': rss_start,
                 'rss_mb_end': rss_end, 'libtorch_mapped': torch_mapped,
                 'ready_s': ready[0] if ready else None, 'exit_code': process.returncode,
                 'stderr_tail': ''.join(line for _, line in lines)[-500:]}


def bench_node(prefix, model_path, imu_rate, duration, node_args=(), all_outputs=False,
               keep_latencies=False):
    """
    Run the installed node against the sensor rig; latency, missed ticks, CPU, RSS.

    The rig subscribes to the trajectory, and with ``all_outputs`` to the other two outputs too.
    ``keep_latencies``: the result keeps every latency [ns] too (``latencies_ns``, to pool).
    """
    env, node_exe = installed_node(prefix)
    model_args = ['-p', f'model_path:={model_path}'] if model_path else []  # None: the mixture
    meta = model_file.read(model_path or shipped_model(SHIPPED_EXPERTS[0], prefix))[0]
    rig, result = drive([str(node_exe), *node_args, '--ros-args', *model_args], env, imu_rate,
                        duration, all_outputs)
    latencies, eligible, missed = rig.latencies(meta['dt'], meta['d'])
    if not latencies:
        raise cli.UserError(f"no forecast arrived from the node: {result['stderr_tail']}")
    result.update(latency_ms={k: v / 1e3 if k != 'n' else v
                              for k, v in percentiles_us(latencies).items()},
                  eligible_ticks=eligible, missed_ticks=missed, node_args=list(node_args),
                  all_outputs_subscribed=all_outputs)
    if keep_latencies:
        result['latencies_ns'] = [int(v) for v in latencies]
    return result


def shipped_model(name, prefix):
    """Path of a shipped model file in the install at ``prefix``."""
    return pathlib.Path(prefix) / 'roll_forecaster' / 'share' / 'roll_forecaster' / 'models' / name


def bench_nodes(prefix, model_path, duration, baseline_install=None, baseline_label='baseline',
                rounds=1, bag=None, user_seconds=15.0):
    """
    Run the ``node`` part: this node's variants, the baseline install's node and the floors.

    This node with one model and adaptive at 100 Hz and 1 kHz, with all outputs subscribed and
    with ``--executor rclpy``; the node of ``baseline_install`` (an earlier commit) at 100 Hz
    with one model and with its default; the rclpy and lean floors. The three runs the lean
    node's ratios compare (the lean floor, one model and the default at 100 Hz) take turns
    ``rounds`` times and are pooled (``bench_report.pool_runs``): a 30 s run has about 280
    ticks, so its p99 is its third-longest latency. With ``bag``, also ``bench_user`` of this
    install and of the baseline's (key ``user``). Keys as in benchmarks.json.
    """
    paired = {'floor_lean': [], 'node_100hz': [], 'node_100hz_adaptive': []}
    for _ in range(rounds):
        paired['floor_lean'].append(bench_floor(prefix, 'lean', 100.0, duration))
        paired['node_100hz'].append(bench_node(prefix, model_path, 100.0, duration,
                                               keep_latencies=True))
        paired['node_100hz_adaptive'].append(bench_node(prefix, None, 100.0, duration,
                                                        keep_latencies=True))
    results = {key: pool_runs(runs) for key, runs in paired.items()}
    results['node_1000hz'] = bench_node(prefix, model_path, 1000.0, duration)
    results['node_1000hz_adaptive'] = bench_node(prefix, None, 1000.0, duration)
    results['node_100hz_all_outputs'] = bench_node(prefix, model_path, 100.0, duration,
                                                   all_outputs=True)
    results['node_100hz_rclpy_executor'] = bench_node(prefix, model_path, 100.0, duration,
                                                      ('--executor', 'rclpy'))
    if baseline_install:
        results['node_100hz_baseline'] = dict(
            bench_node(baseline_install, model_path, 100.0, duration), label=baseline_label)
        results['node_100hz_baseline_adaptive'] = dict(
            bench_node(baseline_install, None, 100.0, duration), label=baseline_label)
    results['floor'] = {'rclpy': bench_floor(prefix, 'rclpy', 100.0, duration),
                        'lean': results.pop('floor_lean')}
    if bag:
        results['user'] = {'this': bench_user(prefix, bag, user_seconds), 'warmup_s': 3.0}
        if baseline_install:
            results['user'].update(baseline=bench_user(baseline_install, bag, user_seconds,
                                                       runs=('default', 'rls_only')),
                                   baseline_label=baseline_label)
    return results


def proc_threads(pid):
    """Return the number of threads of process ``pid`` now."""
    for line in pathlib.Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('Threads:'):
            return int(line.split()[1])
    raise RuntimeError(f'no Threads for process {pid}')


def thread_cpu_seconds(pid):
    """Return {thread name and id: user + system CPU seconds} of every thread of ``pid``."""
    found = {}
    for task in pathlib.Path(f'/proc/{pid}/task').iterdir():
        try:
            stat = (task / 'stat').read_text()
        except OSError:  # the thread ended meanwhile
            continue
        name = stat[stat.index('(') + 1:stat.rindex(')')]
        fields = stat.rsplit(')', 1)[1].split()
        found[f'{name} {task.name}'] = ((int(fields[11]) + int(fields[12]))
                                        / os.sysconf('SC_CLK_TCK'))
    return found


# The runs of ``bench_user``: what a user starts, in a plain shell, beside the naive floor.
USER_RUNS = {'floor_rclpy': None, 'default': (), 'rls_only': ('-p', 'expert_models:=[]')}


def bench_user(prefix, bag, seconds, runs=tuple(USER_RUNS), warmup=3.0):
    """
    Measure the installed entry points as a user starts them: ``node`` while ``replay`` plays.

    Each run starts one process in the clean environment (``clean_environment``), waits until
    it is built (its ready line; the floor: its subscriptions), starts the installed ``replay
    BAG --rate 1`` beside it, skips ``warmup`` s and measures the process's CPU (user + system,
    % of one core), its thread count and its busiest threads over ``seconds`` s. Runs: the
    naive rclpy floor (``serve_null_node('rclpy')``: SingleThreadedExecutor, rclpy messages,
    no-op callbacks on the same four topics), the default node and the RLS-only node
    (``expert_models:=[]``); ``runs`` names those to make. Returns {run: figures}.
    """
    env, node_exe = installed_node(prefix)
    results = {}
    for run in runs:
        node_args = USER_RUNS[run]
        command = ([sys.executable, '-m', 'roll_forecaster.ros.rig', 'rclpy'] if node_args is None
                   else [str(node_exe), '--ros-args', *node_args])
        results[run] = _user_run(command, env, node_exe.parent / 'replay', bag, seconds, warmup)
    return results


def _user_run(command, env, replay_exe, bag, seconds, warmup):
    """One run of ``bench_user``: ``command`` beside ``replay BAG --rate 1``; its figures."""
    started = time.monotonic()
    process = subprocess.Popen(command, env=dict(env, RCUTILS_LOGGING_BUFFERED_STREAM='0'),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(
        (time.monotonic() - started, line) for line in process.stderr), daemon=True)
    reader.start()
    replay = None
    try:
        end = time.monotonic() + 60.0
        while not any(READY_LINE.search(line) for _, line in lines):
            if process.poll() is not None or time.monotonic() > end:
                tail = ''.join(line for _, line in lines)[-500:]
                raise cli.UserError(f'{command[0]} did not get ready: {tail}')
            time.sleep(0.05)
        replay = subprocess.Popen([str(replay_exe), str(bag), '--rate', '1',
                                   '--wait-for-subscribers', '30'], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(warmup)  # start-up of the replay, discovery, the first windows
        cpu_start, wall_start = proc_cpu_seconds(process.pid), time.monotonic()
        per_thread_start = thread_cpu_seconds(process.pid)
        time.sleep(seconds)
        wall = time.monotonic() - wall_start
        cpu = (proc_cpu_seconds(process.pid) - cpu_start) / wall
        per_thread = thread_cpu_seconds(process.pid)
        count = proc_threads(process.pid)
        if replay.poll() is not None:
            raise cli.UserError(f'replay ended before the {seconds:g} s were measured: '
                                f'{bag} is too short')
    finally:
        interrupt(replay, process)
        reader.join(timeout=5)
    busiest = sorted(((100 * (v - per_thread_start.get(k, 0.0)) / wall, k)
                      for k, v in per_thread.items()), reverse=True)[:4]
    return {'command': [pathlib.Path(command[0]).name, *command[1:]], 'bag': str(bag),
            'seconds': seconds, 'cpu_percent_of_one_core': 100 * cpu, 'threads': count,
            'busiest_threads': [[name, round(percent, 2)] for percent, name in busiest],
            'exit_code': process.returncode}


def serve_null_node(executor):
    """
    Spin the framework floor: the node's four inputs with no-op callbacks, until SIGINT.

    ``rclpy``: rclpy's SingleThreadedExecutor and message classes, what any rclpy node pays;
    ``lean``: LeanExecutor and raw messages decoded by rosbags, what this node pays before any
    work of its own.
    """
    from geometry_msgs.msg import PointStamped
    import rclpy
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.signals import SignalHandlerOptions
    from rosbags.typesys import get_typestore, Stores
    from sensor_msgs.msg import Imu
    from trajectory_msgs.msg import JointTrajectory
    stop = SignalStop()  # as the node stops: the stock spin hung after SIGINT here (bench test)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('roll_forecaster_floor')
    raw = executor == 'lean'
    decode = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr
    events = SubscriptionEventCallbacks(use_default_callbacks=False)
    for message_type, topic in [(Imu, 'imu')] + [
            (PointStamped, f'wave_height/{g}') for g in ('bow', 'port', 'starboard')]:
        type_name = f"{message_type.__module__.split('.')[0]}/msg/{message_type.__name__}"
        callback = (lambda data, t=type_name: decode(data, t)) if raw else (lambda m: None)
        node.create_subscription(message_type, topic, callback, qos_profile_sensor_data,
                                 raw=raw, event_callbacks=events)
    node.create_publisher(JointTrajectory, 'roll_forecast/trajectory', 10)
    spinner = LeanExecutor() if raw else SingleThreadedExecutor()
    stop.wake_on(node)
    spinner.add_node(node)
    node.get_logger().info('floor ready')  # READY_LINE: subscribed
    try:
        stop.spin(spinner, 0.5)
    except ExternalShutdownException:
        pass
    finally:
        spinner.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def bench_floor(prefix, executor, imu_rate, duration):
    """CPU of the no-op node (``serve_null_node``) against the sensor rig."""
    env, _ = installed_node(prefix)
    _, result = drive([sys.executable, '-m', 'roll_forecaster.ros.rig', executor], env,
                      imu_rate, duration)
    return dict(result, executor=executor)


def bench_replay(prefix, bag, seconds):
    """Replay ``bag`` at rate 1 with --record; compare its recorded send times to schedule."""
    from rosbags.rosbag2 import Reader
    env, node_exe = installed_node(prefix)
    with tempfile.TemporaryDirectory() as tmp:
        recording = pathlib.Path(tmp) / 'rec'
        command = [str(node_exe.parent / 'replay'), str(bag), '--rate', '1', '--record',
                   str(recording), '--record-topics', 'roll_forecast', '--linger', '0.2']
        with Reader(bag) as reader:
            duration = (reader.end_time - reader.start_time) * 1e-9
        command += ['--start-offset', str(max(duration - seconds, 0.0))]
        subprocess.run(command, env=env, check=True, capture_output=True, timeout=seconds + 120)
        bag_times, sent = {}, {}
        with Reader(bag) as reader:
            for connection, timestamp, _ in reader.messages():
                bag_times.setdefault(connection.topic, []).append(timestamp)
        with Reader(recording) as reader:
            for connection, timestamp, _ in reader.messages():
                sent.setdefault(connection.topic, []).append(timestamp)
    scheduled, actual = [], []
    for topic, times in sent.items():
        played = np.array(bag_times[topic][-len(times):])
        scheduled.append(played)
        actual.append(np.array(times))
    scheduled, actual = np.concatenate(scheduled), np.concatenate(actual)
    order = np.argsort(scheduled, kind='stable')
    scheduled, actual = scheduled[order], actual[order]
    error = (actual - actual[0]) - (scheduled - scheduled[0])
    error = error - np.median(error)
    stats = percentiles_us(np.abs(error))
    return {'bag': str(bag), 'seconds': seconds, 'messages': int(len(error)),
            'abs_error_ms': {k: v / 1e3 if k != 'n' else v for k, v in stats.items()}}


if __name__ == '__main__':  # the floor's own process (``bench_floor``): no torch, like the node
    sys.exit(serve_null_node(sys.argv[1]))
