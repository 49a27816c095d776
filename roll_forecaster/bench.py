"""
Benchmarks of the forecast path and of training, beside the physical floor and the goals.

``bench`` writes ``docs/benchmarks.md`` and ``docs/benchmarks.json``; every figure carries the
command that made it. Parts: ``model`` (network latency, TorchScript vs eager, and the
multiply-add floor at this machine's measured GEMM throughput), ``node`` (end to end over DDS on
loopback: the node in its own process, the sensors and the forecast subscriber in this one),
``replay`` (timing fidelity at rate 1), ``train`` (windows per second of one ``train`` run) and,
as a separate longer mode, ``soak`` (RSS growth of the node over 10 minutes at 100 Hz).
"""

import argparse
import json
import os
import pathlib
import platform
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
from roll_forecaster import __version__, artifact, CHANNELS, cli, models, runtime
from roll_forecaster.executor import LeanExecutor
from roll_forecaster.grid import first_tick
import torch
from tqdm import tqdm

REPO = pathlib.Path(__file__).resolve().parents[1]
GOALS = {
    'model_p50_us': 150.0,
    'node_p99_ms_100hz': 2.0,
    'node_missed_ticks_1khz': 0,
    'node_cpu_percent_100hz': 5.0,
    'soak_rss_growth_mb': 5.0,
}
GAUGE_RATE = 20.0  # Hz, as in the simulated bags
ARCHS = ('convlstmpnet', 'lstm', 'cnn')
PARTS = ('model', 'node', 'replay', 'train', 'soak')


def percentiles_us(samples_ns):
    """Return p50 / p99 / max in microseconds."""
    samples = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {'p50': float(np.percentile(samples, 50)), 'p99': float(np.percentile(samples, 99)),
            'max': float(samples.max()), 'n': int(samples.size)}


def call_latency(function, x, calls, warmup=500):
    """Time ``calls`` single calls of ``function(x)`` after a warm-up, without autograd."""
    samples = np.empty(calls, dtype=np.int64)
    with torch.inference_mode():
        for _ in range(warmup):
            function(x)
        for i in range(calls):
            start = time.perf_counter_ns()
            function(x)
            samples[i] = time.perf_counter_ns() - start
    return percentiles_us(samples)


def count_macs(net, x):
    """Count the multiply-adds of one forward pass from the layer shapes (forward hooks)."""
    total = [0]

    def hook(module, inputs, output):
        if isinstance(module, torch.nn.Linear):
            total[0] += inputs[0].shape[0] * module.in_features * module.out_features
        elif isinstance(module, torch.nn.Conv1d):
            out_length = output.shape[-1]
            total[0] += (inputs[0].shape[0] * out_length * module.out_channels
                         * module.in_channels * module.kernel_size[0])
        elif isinstance(module, torch.nn.LSTM):
            batch, steps, _ = inputs[0].shape
            gates = 4 * module.hidden_size
            total[0] += batch * steps * gates * (module.input_size + module.hidden_size)

    handles = [m.register_forward_hook(hook) for m in net.modules()
               if isinstance(m, (torch.nn.Linear, torch.nn.Conv1d, torch.nn.LSTM))]
    with torch.inference_mode():
        net(x)
    for handle in handles:
        handle.remove()
    return total[0]


def gemm_gflops(size=512, repeats=20):
    """Measure one core's float32 GEMM throughput (best of ``repeats``) in GFLOP/s."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    best = float('inf')
    with torch.inference_mode():
        torch.mm(a, b)
        for _ in range(repeats):
            start = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - start)
    return 2 * size ** 3 / best / 1e9


def bench_model(calls):
    """Network latency at batch 1, d = p = 20, four channels, one thread; and the floor."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    x = torch.randn(1, 20, 4)
    result = {'gemm_gflops_1core': gemm_gflops(), 'archs': {}}
    for arch in tqdm(ARCHS, desc='model latency', file=sys.stderr):
        net = models.make_model(arch, 4, 20, 20).eval()
        scripted = torch.jit.script(net)
        macs = count_macs(net, x)
        floor_us = 2 * macs / (result['gemm_gflops_1core'] * 1e9) * 1e6
        entry = {'macs': macs, 'floor_us': floor_us,
                 'eager': call_latency(net, x, calls),
                 'torchscript': call_latency(scripted, x, calls)}
        onnx = runtime.OnnxRuntimeRunner(scripted, {'d': 20, 'channels': list(CHANNELS)})
        entry['onnxruntime'] = call_latency(onnx, x.numpy(), calls)
        entry['measured_over_floor'] = entry['onnxruntime']['p50'] / floor_us
        result['archs'][arch] = entry
    return result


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


def installed_node(prefix):
    """Return (environment, node executable) of the colcon install at ``prefix``."""
    from roll_forecaster.demo import installed_environment
    env, lib = installed_environment(prefix)
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        os.environ[name] = env[name]  # this process's rclpy joins the node's graph
    return env, lib / 'node'


class SensorRig:
    """
    Publish IMU and gauge messages on a schedule and time the forecasts that come back.

    Stamps are the wall-clock publish times, so every grid tick's completing message (the
    first sample at or after t_k of the channel that arrives last) is known exactly.
    """

    def __init__(self, imu_rate, duration, all_outputs=False):
        import rclpy
        from geometry_msgs.msg import PointStamped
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


def drive(command, env, imu_rate, duration, all_outputs=False):
    """Run ``command`` (a node process) against the sensor rig; return (rig, CPU/RSS figures)."""
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    rig = SensorRig(imu_rate, duration, all_outputs)
    try:
        rig.wait_for_node()
        rss_start = proc_rss_mb(process.pid)
        cpu_start, wall_start = proc_cpu_seconds(process.pid), time.monotonic()
        rig.run()
        cpu = (proc_cpu_seconds(process.pid) - cpu_start) / (time.monotonic() - wall_start)
        rss_end = proc_rss_mb(process.pid)
    finally:
        rig.close()
        process.send_signal(signal.SIGINT)
        try:
            _, errors = process.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            _, errors = process.communicate()
    return rig, {'imu_rate_hz': imu_rate, 'gauge_rate_hz': GAUGE_RATE, 'duration_s': duration,
                 'cpu_percent_of_one_core': 100 * cpu, 'rss_mb_start': rss_start,
                 'rss_mb_end': rss_end, 'exit_code': process.returncode,
                 'stderr_tail': errors[-500:]}


def bench_node(prefix, model_path, imu_rate, duration, node_args=(), all_outputs=False):
    """
    Run the installed node against the sensor rig; latency, missed ticks, CPU, RSS.

    The rig subscribes to the trajectory, and with ``all_outputs`` to the other two outputs too.
    """
    env, node_exe = installed_node(prefix)
    _, meta = artifact.load(model_path)
    rig, result = drive([str(node_exe), *node_args, '--ros-args', '-p',
                         f'model_path:={model_path}'], env, imu_rate, duration, all_outputs)
    latencies, eligible, missed = rig.latencies(meta['dt'], meta['d'])
    if not latencies:
        raise cli.UserError(f"no forecast arrived from the node: {result['stderr_tail']}")
    result.update(latency_ms={k: v / 1e3 if k != 'n' else v
                              for k, v in percentiles_us(latencies).items()},
                  eligible_ticks=eligible, missed_ticks=missed, node_args=list(node_args),
                  all_outputs_subscribed=all_outputs)
    return result


def serve_null_node(executor):
    """
    Spin the framework floor: the node's four inputs with no-op callbacks, until SIGINT.

    ``rclpy``: rclpy's SingleThreadedExecutor and message classes, what any rclpy node pays;
    ``lean``: LeanExecutor and raw messages decoded by rosbags, what this node pays before any
    work of its own.
    """
    import rclpy
    from geometry_msgs.msg import PointStamped
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from rosbags.typesys import get_typestore, Stores
    from sensor_msgs.msg import Imu
    from trajectory_msgs.msg import JointTrajectory
    rclpy.init()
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
    try:
        rclpy.spin(node, spinner)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        spinner.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def bench_floor(prefix, executor, imu_rate, duration):
    """CPU of the no-op node (``serve_null_node``) against the sensor rig."""
    env, _ = installed_node(prefix)
    _, result = drive([sys.executable, '-m', 'roll_forecaster.bench', '--serve-null-node',
                       executor], env, imu_rate, duration)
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


def bench_train(data, epochs):
    """Wall time and windows per second of one `train` run on ``data``."""
    from roll_forecaster import dataset, training
    torch.set_num_threads(1)
    series = [dataset.load_series(path) for path in data]
    protocol = training.Protocol(max_epochs=epochs, patience=epochs)
    splits = training.make_splits(series, list(series[0].channels), 20, 20, protocol)
    start = time.perf_counter()
    _, history = training.train('convlstmpnet', splits, seed=0, protocol=protocol)
    wall = time.perf_counter() - start
    windows = len(splits.fit.y) * history['epochs_run']
    return {'data': [str(p) for p in data], 'arch': 'convlstmpnet',
            'epochs': history['epochs_run'], 'train_windows': int(len(splits.fit.y)),
            'wall_s': wall, 'windows_per_s': windows / wall}


def node_section(results):
    """Markdown of the node runs: this node, its variants, the baseline and the floors."""
    first = results['node_100hz']
    lines = [f"## Node end to end (gauges {first['gauge_rate_hz']:g} Hz, "
             f"{first['duration_s']:g} s per run)", '',
             'The installed node in its own process; the sensors and a raw (undecoded) '
             'subscriber of `roll_forecast/trajectory` on LeanExecutor in this one (the node '
             'builds only the outputs someone subscribes to; one run subscribes to all three). '
             'Latency: '
             'from the publication of the sample that completes a window to the arrival of '
             "that window's trajectory. CPU: the node process's user + system time over the "
             'run, in % of one core.', '',
             '| run | IMU Hz | publish → forecast p50 / p99 / max ms | missed ticks | CPU % | '
             'RSS start → end MB |', '|---|---|---|---|---|---|']
    runs = [('this node (LeanExecutor)', 'node_100hz'),
            ('this node (LeanExecutor)', 'node_1000hz'),
            ('this node, all three outputs subscribed', 'node_100hz_all_outputs'),
            ("this node with `--executor rclpy` (rclpy's SingleThreadedExecutor)",
             'node_100hz_rclpy_executor'),
            (f"before: {results.get('node_100hz_baseline', {}).get('label')}",
             'node_100hz_baseline')]
    for name, key in runs:
        if key not in results:
            continue
        n, lat = results[key], results[key]['latency_ms']
        lines.append(f"| {name} | {n['imu_rate_hz']:g} | {lat['p50']:.2f} / {lat['p99']:.2f} / "
                     f"{lat['max']:.2f} | {n['missed_ticks']} of {n['eligible_ticks']} | "
                     f"{n['cpu_percent_of_one_core']:.1f} | {n['rss_mb_start']:.1f} → "
                     f"{n['rss_mb_end']:.1f} |")
    floor_names = {'rclpy': 'floor: no-op rclpy node, SingleThreadedExecutor, rclpy messages',
                   'lean': 'floor: no-op node, LeanExecutor, raw messages decoded by rosbags'}
    for executor, f in results.get('floor', {}).items():
        lines.append(f"| {floor_names[executor]} | {f['imu_rate_hz']:g} | – | – | "
                     f"{f['cpu_percent_of_one_core']:.1f} | {f['rss_mb_start']:.1f} → "
                     f"{f['rss_mb_end']:.1f} |")
    if 'node_100hz_baseline' in results:
        lines += ['', 'The baseline is the colcon install of an earlier commit, run by the same '
                  'command: `git worktree add /tmp/base COMMIT`, `colcon build --packages-select '
                  'roll_forecaster` in it, then `--baseline-install /tmp/base/install`.']
    at_1khz = results.get('node_1000hz', {})
    soak = results.get('soak')
    soak_note = (f"; over the 10-minute soak {soak['latency_ms']['p99']:.2f} ms and "
                 f"{soak['cpu_percent_of_one_core']:.2f} %" if soak else '')
    lines += ['', f"Goals: p99 ≤ {GOALS['node_p99_ms_100hz']} ms at 100 Hz (measured "
              f"{first['latency_ms']['p99']:.2f}); CPU ≤ {GOALS['node_cpu_percent_100hz']} % "
              f"at 100 Hz (measured {first['cpu_percent_of_one_core']:.1f}){soak_note}; no "
              f"missed tick at 1 kHz (missed {at_1khz.get('missed_ticks', '–')}).", '']
    return lines


def write_report(results, out_dir):
    """Write benchmarks.json and the markdown table with the goals beside the figures."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / 'benchmarks.json').write_text(json.dumps(results, indent=1))
    lines = ['# Benchmarks', '',
             f"Machine: {results['machine']}. Package {__version__}. Regenerate with "
             f"`{results['command']}`.", '']
    if 'model' in results:
        model = results['model']
        lines += ['## Model only (batch 1, one thread, d = p = 20, 4 channels)', '',
                  f"GEMM throughput of one core: {model['gemm_gflops_1core']:.1f} GFLOP/s "
                  '(512x512 float32 torch.mm, best of 20).', '',
                  '| model | MACs | floor µs | eager p50 / p99 / max µs | TorchScript p50 / p99 / '
                  'max µs | ONNX Runtime p50 / p99 / max µs | ONNX Runtime p50 / floor | goal |',
                  '|---|---|---|---|---|---|---|---|']
        for arch, e in model['archs'].items():
            eager, script, onnx = e['eager'], e['torchscript'], e['onnxruntime']
            goal = f"p50 ≤ {GOALS['model_p50_us']:.0f} µs, TorchScript ≤ eager" \
                if arch == 'convlstmpnet' else ''
            lines.append(
                f"| {arch} | {e['macs']:,} | {e['floor_us']:.1f} | {eager['p50']:.0f} / "
                f"{eager['p99']:.0f} / {eager['max']:.0f} | {script['p50']:.0f} / "
                f"{script['p99']:.0f} / {script['max']:.0f} | {onnx['p50']:.0f} / "
                f"{onnx['p99']:.0f} / {onnx['max']:.0f} | {e['measured_over_floor']:.1f}× "
                f'| {goal} |')
        lines += ['', f"{model['archs']['convlstmpnet']['torchscript']['n']} calls each after "
                  '500 warm-up calls. The node runs ONNX Runtime (the in-memory ONNX export of '
                  'the TorchScript artifact, parity-checked at start-up; `roll_forecaster/'
                  'runtime.py`); TorchScript is its fallback.', '']
    if 'node_100hz' in results:
        lines += node_section(results)
    if 'soak' in results:
        s = results['soak']
        lines += [f"## Soak, IMU 100 Hz for {s['duration_s'] / 60:g} min", '',
                  f"RSS {s['rss_mb_start']:.1f} → {s['rss_mb_end']:.1f} MB "
                  f"(growth {s['rss_mb_end'] - s['rss_mb_start']:.2f} MB, goal < "
                  f"{GOALS['soak_rss_growth_mb']} MB); missed ticks {s['missed_ticks']} of "
                  f"{s['eligible_ticks']}; publish → forecast p50 / p99 / max "
                  f"{s['latency_ms']['p50']:.2f} / {s['latency_ms']['p99']:.2f} / "
                  f"{s['latency_ms']['max']:.2f} ms; node CPU "
                  f"{s['cpu_percent_of_one_core']:.2f} % of one core.", '']
    if 'replay' in results:
        r = results['replay']
        e = r['abs_error_ms']
        lines += ['## Replay timing fidelity (rate 1)', '',
                  f"{r['messages']} messages over the last {r['seconds']:g} s of `{r['bag']}`: "
                  f"|actual − scheduled| send time p50 {e['p50']:.3f} ms, p99 {e['p99']:.3f} ms, "
                  f"max {e['max']:.3f} ms.", '']
    if 'train' in results:
        t = results['train']
        lines += ['## Training', '',
                  f"One `train` run of {t['arch']} on {', '.join(t['data'])}: {t['epochs']} "
                  f"epochs over {t['train_windows']} windows in {t['wall_s']:.1f} s = "
                  f"{t['windows_per_s']:.0f} windows/s (one thread).", '']
        if results.get('full_reproduction_wall_s'):
            lines += ['Full reproduction (`evaluate studies`): '
                      f"{results['full_reproduction_wall_s'] / 60:.1f} min, from "
                      'docs/results.json.', '']
    (out_dir / 'benchmarks.md').write_text('\n'.join(lines))
    return out_dir / 'benchmarks.md'


@cli.run_main
def main(argv=None):
    """Run the benchmarks and write docs/benchmarks.md and .json."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    parser.add_argument('parts', nargs='*', metavar='PART',
                        help=f"what to measure, of {', '.join(PARTS)} (default: all but soak, "
                        'the separate 10-minute mode)')
    parser.add_argument('--calls', type=int, default=10000, help='model calls per variant')
    parser.add_argument('--node-seconds', type=float, default=30.0,
                        help='publishing time per node rate')
    parser.add_argument('--soak-minutes', type=float, default=10.0)
    parser.add_argument('--install', default=str(REPO / 'install'),
                        help='colcon install base holding the node')
    parser.add_argument('--model', default=str(REPO / 'models' / 'convlstmpnet_d20_p20.pt'))
    parser.add_argument('--bag', default=str(REPO / 'bags' / 'paper_090'))
    parser.add_argument('--data', nargs='+',
                        default=[str(REPO / 'datasets' / 'paper' / 'paper_090.npz')])
    parser.add_argument('--epochs', type=int, default=5)
    parser.add_argument('--baseline-install', metavar='PREFIX',
                        help='also run the node of this colcon install (an earlier commit) at '
                        '100 Hz, for before/after figures in the same run')
    parser.add_argument('--baseline-label', default='baseline',
                        help='what the baseline install is, for the report')
    parser.add_argument('--out', default=str(REPO / 'docs'))
    parser.add_argument('--serve-null-node', choices=('rclpy', 'lean'), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve_null_node:
        return serve_null_node(args.serve_null_node)
    args.parts = args.parts or [part for part in PARTS if part != 'soak']
    unknown = sorted(set(args.parts) - set(PARTS))
    if unknown:
        raise cli.UserError(f"unknown part(s) {unknown}; choose from {', '.join(PARTS)}")
    if args.calls < 100 or args.node_seconds < 5:
        raise cli.UserError('need --calls >= 100 and --node-seconds >= 5')
    previous = pathlib.Path(args.out) / 'benchmarks.json'
    results = json.loads(previous.read_text()) if previous.is_file() else {}
    results.update(machine=f'{platform.machine()}, {os.cpu_count()} cores, '
                   f'torch {torch.__version__}, Python {platform.python_version()}',
                   command='python -m roll_forecaster.bench ' + shlex.join(
                       argv if argv is not None else sys.argv[1:]))
    if 'model' in args.parts:
        results['model'] = bench_model(args.calls)
    if 'node' in args.parts:
        node_runs = {key: value for key, value in results.items() if key.startswith('node_')}
        for key in node_runs:
            del results[key]  # a baseline of an earlier run must not stand beside this one
        for rate in (100.0, 1000.0):
            results[f'node_{rate:g}hz'] = bench_node(args.install, args.model, rate,
                                                     args.node_seconds)
        results['node_100hz_all_outputs'] = bench_node(
            args.install, args.model, 100.0, args.node_seconds, all_outputs=True)
        results['node_100hz_rclpy_executor'] = bench_node(
            args.install, args.model, 100.0, args.node_seconds, ('--executor', 'rclpy'))
        if args.baseline_install:
            results['node_100hz_baseline'] = dict(
                bench_node(args.baseline_install, args.model, 100.0, args.node_seconds),
                label=args.baseline_label)
        results['floor'] = {executor: bench_floor(args.install, executor, 100.0,
                                                  args.node_seconds)
                            for executor in ('rclpy', 'lean')}
    if 'soak' in args.parts:
        results['soak'] = bench_node(args.install, args.model, 100.0, 60 * args.soak_minutes)
    if 'replay' in args.parts:
        results['replay'] = bench_replay(args.install, args.bag, 20.0)
    if 'train' in args.parts:
        results['train'] = bench_train(args.data, args.epochs)
        summary = REPO / 'docs' / 'results.json'
        if summary.is_file():
            results['full_reproduction_wall_s'] = json.loads(summary.read_text()).get(
                'wall_time_s')
    report = write_report(results, args.out)
    print(report.read_text())


if __name__ == '__main__':
    sys.exit(main())
