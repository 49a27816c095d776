"""
Benchmarks of the forecast path and of training, beside the physical floor and the goals.

``bench`` writes ``docs/benchmarks.md`` and ``docs/benchmarks.json``; every figure carries the
command that made it. Parts: ``model`` (network latency, TorchScript vs eager, and the
multiply-add floor at this machine's measured GEMM throughput), ``node`` (end to end over DDS on
loopback: the node in its own process, the sensors and the forecast subscriber in this one),
``replay`` (timing fidelity at rate 1), ``train`` (windows per second of one ``train`` run, and
the fleet figures of the stream engine: windows/s for 1..cores processes under ``torchrun``, on
a GPU when there is one, peak RSS against the number of bags, the epoch of a fleet-year
extrapolated; docs/fleet.md) and, as a separate longer mode, ``soak`` (RSS growth of the node
over 10 minutes at 100 Hz).
"""

import argparse
import json
import os
import pathlib
import platform
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np
from roll_forecaster import __version__, CHANNELS, cli
from roll_forecaster.forecast import models, runtime
from roll_forecaster.ros import rig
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
FLEET_GOALS = {'rss_ratio_band': 0.10, 'process_efficiency': 0.8}
FLEET_YEAR_WINDOWS = 50 * 365.25 * 24 * 3600 * 10  # 50 ships, a year at 10 Hz: 1.58e10 windows
ARCHS = ('convlstmpnet', 'lstm', 'cnn')
PARTS = ('model', 'node', 'replay', 'train', 'soak')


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
    return rig.percentiles_us(samples)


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


def bench_experts(calls, idle_calls=50, idle_s=0.1):
    """
    One tick's model calls of the shipped models, back to back and after ``idle_s`` of sleep.

    The node forecasts 10 times a second, so each call finds its weights (about 0.95 MB per
    model, most of it the first dense layer) and code cold; the idle figure is that case.
    Runs: the all-heading model alone (the static node), the four shipped experts one session
    each (the adaptive node before the fused session) and in one session (``live.ExpertSet``).
    """
    from roll_forecaster.forecast import live
    from roll_forecaster.ros import install
    experts, channels, d = live.load_experts(
        [install.shipped_model(name) for name in live.SHIPPED_EXPERTS], 'auto')
    window = np.random.default_rng(0).normal(0, 0.1, (1, d, len(channels))).astype(np.float32)
    out = np.zeros((len(experts), experts[0].p))
    fused = live.ExpertSet(experts, window.shape)

    def separate(x):
        for i, expert in enumerate(experts):
            out[i] = expert(x)
    runs = {'one model (static node)': experts[0],
            f'{len(experts)} experts, one session each (before)': separate,
            f'{len(experts)} experts, one session ({fused.note})': lambda x: fused(x, out)}
    result = {}
    for label, function in runs.items():
        idle = np.empty(idle_calls, dtype=np.int64)
        for i in range(idle_calls):
            time.sleep(idle_s)
            start = time.perf_counter_ns()
            function(window)
            idle[i] = time.perf_counter_ns() - start
        result[label] = {'back_to_back': call_latency(function, window, calls),
                         f'after_{idle_s:g}s_idle': rig.percentiles_us(idle)}
    return {'idle_s': idle_s, 'runs': result}


def bench_train(data, epochs, arch='convlstmpnet'):
    """Wall time and windows per second of one `train` run on ``data``."""
    from roll_forecaster.data import dataset
    from roll_forecaster.forecast import training
    torch.set_num_threads(1)
    series = [dataset.load_series(path) for path in data]
    protocol = training.Protocol(max_epochs=epochs, patience=epochs)
    splits = training.make_splits(series, list(series[0].channels), 20, 20, protocol)
    start = time.perf_counter()
    _, history = training.train(arch, splits, seed=0, protocol=protocol)
    wall = time.perf_counter() - start
    windows = len(splits.fit.y) * history['epochs_run']
    return {'data': [str(p) for p in data], 'arch': arch,
            'epochs': history['epochs_run'], 'train_windows': int(len(splits.fit.y)),
            'wall_s': wall, 'windows_per_s': windows / wall}


def ensure_fleet(fleet_dir, ships, hours):
    """Simulate the benchmark fleet (``simulate --preset fleet``) unless it is there already."""
    fleet_dir = pathlib.Path(fleet_dir)
    stamp = fleet_dir / 'bench_fleet.json'
    wanted = {'ships': ships, 'hours': hours, 'jobs': os.cpu_count()}
    if stamp.is_file():
        made = json.loads(stamp.read_text())
        if {k: made.get(k) for k in ('ships', 'hours')} == {'ships': ships, 'hours': hours}:
            return made
    command = [sys.executable, '-m', 'roll_forecaster.simulate', '--preset', 'fleet',
               '--ships', str(ships), '--hours', f'{hours:g}', '--quiet', '--out', str(fleet_dir)]
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, env=os.environ.copy())
    if result.returncode:
        raise cli.UserError(f'fleet simulation failed: {result.stderr.strip()[-300:]}')
    made = dict(wanted, wall_s=time.perf_counter() - start,
                command='python -m roll_forecaster.simulate ' + shlex.join(command[3:]),
                bags=[str(fleet_dir / f'ship_{k:03d}') for k in range(ships)])
    stamp.write_text(json.dumps(made, indent=1))
    return made


def _tree_pids(pid):
    """Return ``pid`` and its descendants (from /proc/PID/task/*/children)."""
    pids, todo = [], [pid]
    while todo:
        current = todo.pop()
        pids.append(current)
        for task in pathlib.Path(f'/proc/{current}/task').glob('*'):
            try:
                todo += [int(c) for c in (task / 'children').read_text().split()]
            except OSError:
                pass
    return pids


def _vm_hwm_mb(pid):
    try:
        for line in pathlib.Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def start_train(train_args, out, log, processes=None):
    """Start ``train`` (under ``torchrun`` with ``processes``) writing ``out``; the Popen."""
    if processes is None:
        command = [sys.executable, '-m', 'roll_forecaster.train']
    else:
        command = [str(pathlib.Path(sys.executable).with_name('torchrun')), '--standalone',
                   '--nproc-per-node', str(processes), '-m', 'roll_forecaster.train']
    env = dict(os.environ, OMP_NUM_THREADS='1')
    return subprocess.Popen(command + list(train_args) + ['--out', str(out)],
                            stdout=log, stderr=subprocess.STDOUT, env=env)


def run_train(train_args, processes=None, timeout=3600):
    """
    Run ``train`` (under ``torchrun`` with ``processes``); return (meta, peak RSS MB, wall s).

    The peak RSS is the largest VmHWM (high-water mark of a process's own address space) among
    the processes of the run, polled every 20 ms; ``ru_maxrss`` would include the bench's own
    RSS, which a child inherits as its high-water mark when it is forked.
    """
    from roll_forecaster.forecast import artifact

    with tempfile.TemporaryDirectory(prefix='bench_train_') as tmp:
        out = pathlib.Path(tmp) / 'model.pt'
        start = time.perf_counter()
        peaks = {}
        with open(pathlib.Path(tmp) / 'log', 'w+') as log:
            child = start_train(train_args, out, log, processes)
            try:
                while child.poll() is None:
                    for pid in _tree_pids(child.pid):
                        peaks[pid] = max(peaks.get(pid, 0.0), _vm_hwm_mb(pid))
                    if time.perf_counter() - start > timeout:
                        raise cli.UserError(f'train ran over {timeout} s')
                    time.sleep(0.02)
            except BaseException:
                child.kill()
                child.wait()
                raise
            wall = time.perf_counter() - start
            if child.returncode:
                log.seek(0)
                raise cli.UserError(f'train failed ({shlex.join(list(train_args))}): '
                                    f'{log.read().strip()[-500:]}')
        _, meta = artifact.load(out)
    recorded = meta['training'].get('timing', {}).get('peak_rss_mb_by_rank', [])
    return meta, max([*peaks.values(), *recorded, 0.0]), wall


def run_independent(train_args, count):
    """Run ``count`` one-process ``train`` runs at once; return their summed windows/s."""
    with tempfile.TemporaryDirectory(prefix='bench_train_') as tmp:
        children = []
        for k in range(count):
            log = open(pathlib.Path(tmp) / f'log{k}', 'w')
            children.append((start_train(train_args, pathlib.Path(tmp) / f'{k}.pt', log), log))
        rates = []
        for k, (child, log) in enumerate(children):
            child.wait()
            log.close()
            if child.returncode:
                raise cli.UserError(f'independent train run {k} failed: '
                                    f'{(pathlib.Path(tmp) / f"log{k}").read_text()[-500:]}')
            from roll_forecaster.forecast import artifact
            rates.append(_epoch_rate(artifact.load(pathlib.Path(tmp) / f'{k}.pt')[1]))
    return float(sum(rates)), rates


def _epoch_rate(meta):
    """Median over epochs of the windows per second of the stream engine (steps + validation)."""
    run, timing = meta['training']['distributed'], meta['training']['timing']
    return float(np.median([run['windows_per_epoch'] / s for s in timing['epoch_s']]))


def bench_fleet(fleet_dir, bag_counts, hours, epochs, batches, max_processes):
    """Measure the stream engine on a simulated fleet: throughput, GPU, peak RSS, fleet-year."""
    made = ensure_fleet(fleet_dir, max(bag_counts), hours)
    bags = made['bags']
    small = bags[:min(bag_counts)]
    cache = pathlib.Path(fleet_dir) / 'train_cache'
    common = ['--max-epochs', str(epochs), '--patience', str(epochs), '--cache', str(cache)]
    result = {'fleet': {k: made[k] for k in ('ships', 'hours', 'wall_s', 'command', 'jobs')},
              'throughput_bags': len(small), 'epochs': epochs, 'throughput': [],
              'memory_rss': []}
    runs = [(batch, n) for batch in batches for n in range(1, max_processes + 1)]
    for batch, n in tqdm(runs, desc='fleet throughput', file=sys.stderr):
        meta, rss, wall = run_train(['--bag', *small, '--batch-size', str(batch), *common], n)
        run = meta['training']['distributed']
        result['throughput'].append({
            'processes': n, 'device': run['device'], 'batch_per_process': batch,
            'global_batch': run['global_batch'], 'learning_rate': run['learning_rate'],
            'windows_per_epoch': run['windows_per_epoch'],
            'epoch_s': meta['training']['timing']['epoch_s'], 'windows_per_s': _epoch_rate(meta),
            'fit_windows': meta['training']['data_seen']['windows']['fit'], 'wall_s': wall,
            'peak_rss_mb_largest_process': rss})
        if n > 1:  # right after: n trainings at once without gradient exchange (the ceiling)
            total, rates = run_independent(['--bag', *small, '--batch-size', str(batch),
                                            *common], n)
            result.setdefault('independent', []).append(
                {'processes': n, 'batch_per_process': batch, 'windows_per_s': total,
                 'each': rates})
    if torch.cuda.is_available():
        result['gpu'] = []
        for batch in sorted(set(batches) | {4096}):
            meta, rss, wall = run_train(['--bag', *small, '--device', 'cuda', '--batch-size',
                                         str(batch), *common], 1)
            run = meta['training']['distributed']
            result['gpu'].append({'processes': 1, 'device': run['device_name'],
                                  'batch_per_process': batch, 'windows_per_s': _epoch_rate(meta),
                                  'wall_s': wall})
    else:
        result['gpu'] = 'none: no CUDA device is visible to this torch ' + torch.__version__
    npz = [f'{bag}.npz' for bag in small]
    result['memory_engine'] = bench_train(npz, epochs, arch='convlstmpnet_highway')
    for count in tqdm(bag_counts, desc='fleet peak RSS', file=sys.stderr):
        for engine in ('stream', 'memory'):
            meta, rss, wall = run_train(['--bag', *bags[:count], '--engine', engine,
                                         '--max-epochs', '1', '--patience', '1'])
            windows = (meta['training']['data_seen']['windows'] if engine == 'stream'
                       else None)
            result['memory_rss'].append({'bags': count, 'engine': engine, 'peak_rss_mb': rss,
                                         'windows': windows, 'wall_s': wall})
    result['fleet_year_windows'] = FLEET_YEAR_WINDOWS
    return result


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
    runs = [('this node (LeanExecutor), one model (model_path)', 'node_100hz'),
            ('this node (LeanExecutor), one model (model_path)', 'node_1000hz'),
            ('this node, default: adaptive mixture (4 models, 2 RLS)', 'node_100hz_adaptive'),
            ('this node, default: adaptive mixture (4 models, 2 RLS)', 'node_1000hz_adaptive'),
            ('this node, all three outputs subscribed', 'node_100hz_all_outputs'),
            ("this node with `--executor rclpy` (rclpy's SingleThreadedExecutor)",
             'node_100hz_rclpy_executor'),
            (f"before: {results.get('node_100hz_baseline', {}).get('label')}, one model",
             'node_100hz_baseline'),
            (f"before: {results.get('node_100hz_baseline', {}).get('label')}, its default "
             '(no model_path)', 'node_100hz_baseline_adaptive')]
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
    adaptive = results.get('node_100hz_adaptive')
    adaptive_note = (f"; the default adaptive node {adaptive['latency_ms']['p99']:.2f} ms and "
                     f"{adaptive['cpu_percent_of_one_core']:.1f} %" if adaptive else '')
    lines += ['', f"Goals: p99 ≤ {GOALS['node_p99_ms_100hz']} ms at 100 Hz (measured "
              f"{first['latency_ms']['p99']:.2f} with one model{adaptive_note}); CPU ≤ "
              f"{GOALS['node_cpu_percent_100hz']} % at 100 Hz (measured "
              f"{first['cpu_percent_of_one_core']:.1f}){soak_note}; no "
              f"missed tick at 1 kHz (missed {at_1khz.get('missed_ticks', '–')}).", '']
    return lines


def fleet_section(results):
    """Markdown of the stream engine's figures (``train`` part)."""
    f = results['fleet_train']
    fleet = f['fleet']
    lines = ['## Fleet training (stream engine, `torchrun`)', '',
             f"Data: `{fleet['command']}` ({fleet['ships']} ships x {fleet['hours']:g} h, "
             'KG, heading, Hs, Tp and seed varied per ship), simulated in '
             f"{fleet['wall_s']:.0f} s wall over {fleet['jobs']} processes. Throughput on the "
             f"first {f['throughput_bags']} bags, convlstmpnet_highway d = p = 20, "
             f"{f['epochs']} epochs per run, one thread per process; windows/s = windows per "
             'epoch / epoch time (steps and the validation pass), median over the epochs. '
             'Fleet-year epoch: 50 ships x 1 year at 10 Hz = '
             f"{f['fleet_year_windows']:.3g} windows at that rate.", '',
             '| processes | device | batch per process (global) | lr | windows/s | '
             'x one process, same batch | per-process efficiency | fleet-year epoch |',
             '|---|---|---|---|---|---|---|---|']
    single = {r['batch_per_process']: r['windows_per_s'] for r in f['throughput']
              if r['processes'] == 1}
    ceilings = {(r['processes'], r['batch_per_process']): r for r in f.get('independent', [])}
    for r in f['throughput']:
        speedup = r['windows_per_s'] / single[r['batch_per_process']]
        days = f['fleet_year_windows'] / r['windows_per_s'] / 86400
        how = 'torchrun, DDP' if r['processes'] > 1 else 'torchrun'
        lines.append(f"| {r['processes']} ({how}) | {r['device']} | {r['batch_per_process']} "
                     f"({r['global_batch']}) | {r['learning_rate']:.3g} | "
                     f"{r['windows_per_s']:.0f} | {speedup:.2f} | "
                     f"{speedup / r['processes']:.2f} | {days:.0f} days |")
        ceiling = ceilings.get((r['processes'], r['batch_per_process']))
        if ceiling:
            speedup = ceiling['windows_per_s'] / single[r['batch_per_process']]
            lines.append(f"| {r['processes']} independent runs at once, right after (no "
                         f"gradient exchange: the machine's ceiling) | cpu | "
                         f"{r['batch_per_process']} | | {ceiling['windows_per_s']:.0f} | "
                         f"{speedup:.2f} | {speedup / r['processes']:.2f} | |")
    for r in f['gpu'] if isinstance(f['gpu'], list) else []:
        days = f['fleet_year_windows'] / r['windows_per_s'] / 86400
        lines.append(f"| 1 | {r['device']} | {r['batch_per_process']} | | "
                     f"{r['windows_per_s']:.0f} | | | {days:.1f} days |")
    m = f['memory_engine']
    lines += ['', f"GPU: {f['gpu'] if isinstance(f['gpu'], str) else 'rows above'}. The memory "
              f"engine (one process, all windows in memory, batch 50) on the same ships' grid "
              f"arrays: {m['windows_per_s']:.0f} windows/s ({m['epochs']} epochs over "
              f"{m['train_windows']} windows in {m['wall_s']:.1f} s). Goal: N processes >= "
              f"{FLEET_GOALS['process_efficiency']} N x one process, up to the "
              f'{os.cpu_count()} cores here.', '',
              '| bags | engine | fit / validation / test windows | peak RSS MB | wall s |',
              '|---|---|---|---|---|']
    for r in f['memory_rss']:
        w = r['windows']
        windows = f"{w['fit']} / {w['validation']} / {w['test']}" if w else 'same'
        lines.append(f"| {r['bags']} | {r['engine']} | {windows} | {r['peak_rss_mb']:.0f} | "
                     f"{r['wall_s']:.0f} |")
    stream = {r['bags']: r['peak_rss_mb'] for r in f['memory_rss'] if r['engine'] == 'stream'}
    if len(stream) > 1:
        low, high = min(stream), max(stream)
        change = stream[high] / stream[low] - 1
        lines += ['', f'Peak RSS of `train --bag` (one process, one epoch; VmHWM, the high-water '
                  f'mark of its own address space) from {low} to {high} bags: '
                  f"{100 * change:+.1f} % (goal within ±{100 * FLEET_GOALS['rss_ratio_band']:.0f}"
                  ' %).', '']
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
    if 'experts' in results:
        experts = results['experts']
        idle = f"after_{experts['idle_s']:g}s_idle"
        first_run = next(iter(experts['runs'].values()))
        calls, cold_calls = first_run['back_to_back']['n'], first_run[idle]['n']
        lines += ['## One tick of the shipped models, warm and cold', '',
                  f'Batch 1, one thread, ONNX Runtime: back to back ({calls} calls after 500 '
                  f"warm-up calls), and each call after {experts['idle_s']:g} s of sleep, as the "
                  f'node calls them at 10 forecasts per second ({cold_calls} calls).', '',
                  '| models | back to back p50 / p99 µs | after idle p50 / p99 µs |',
                  '|---|---|---|']
        for label, run in experts['runs'].items():
            warm, cold = run['back_to_back'], run[idle]
            lines.append(f"| {label} | {warm['p50']:.0f} / {warm['p99']:.0f} | "
                         f"{cold['p50']:.0f} / {cold['p99']:.0f} |")
        lines.append('')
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
    if 'fleet_train' in results:
        lines += fleet_section(results)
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
    parser.add_argument('--fleet-dir', default=str(REPO / 'datasets' / 'bench_fleet'),
                        help='train: the simulated fleet (made once by simulate --preset fleet)')
    parser.add_argument('--fleet-bags', type=int, nargs='+', default=[10, 100],
                        help='train: bag counts for peak RSS (the smallest: throughput)')
    parser.add_argument('--fleet-hours', type=float, default=0.05, help='train: hours per bag')
    parser.add_argument('--fleet-epochs', type=int, default=3,
                        help='train: epochs per throughput run')
    parser.add_argument('--fleet-batches', type=int, nargs='+', default=[50, 500],
                        help='train: batch sizes per process for the throughput runs')
    parser.add_argument('--max-processes', type=int, default=os.cpu_count(),
                        help='train: throughput for 1..this many processes (torchrun)')
    parser.add_argument('--no-fleet', action='store_true',
                        help='train: only the one-process run on --data')
    parser.add_argument('--baseline-install', metavar='PREFIX',
                        help='also run the node of this colcon install (an earlier commit) at '
                        '100 Hz, for before/after figures in the same run')
    parser.add_argument('--baseline-label', default='baseline',
                        help='what the baseline install is, for the report')
    parser.add_argument('--out', default=str(REPO / 'docs'))
    parser.add_argument('--serve-null-node', choices=('rclpy', 'lean'), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve_null_node:
        return rig.serve_null_node(args.serve_null_node)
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
        results['experts'] = bench_experts(
            args.calls, idle_calls=min(50, max(10, args.calls // 20)))
    if 'node' in args.parts:
        node_runs = {key: value for key, value in results.items() if key.startswith('node_')}
        for key in node_runs:
            del results[key]  # a baseline of an earlier run must not stand beside this one
        for rate in (100.0, 1000.0):
            results[f'node_{rate:g}hz'] = rig.bench_node(
                args.install, args.model, rate, args.node_seconds)
        for rate in (100.0, 1000.0):
            results[f'node_{rate:g}hz_adaptive'] = rig.bench_node(
                args.install, None, rate, args.node_seconds)
        results['node_100hz_all_outputs'] = rig.bench_node(
            args.install, args.model, 100.0, args.node_seconds, all_outputs=True)
        results['node_100hz_rclpy_executor'] = rig.bench_node(
            args.install, args.model, 100.0, args.node_seconds, ('--executor', 'rclpy'))
        if args.baseline_install:
            results['node_100hz_baseline'] = dict(
                rig.bench_node(args.baseline_install, args.model, 100.0, args.node_seconds),
                label=args.baseline_label)
            results['node_100hz_baseline_adaptive'] = dict(
                rig.bench_node(args.baseline_install, None, 100.0, args.node_seconds),
                label=args.baseline_label)
        results['floor'] = {executor: rig.bench_floor(
            args.install, executor, 100.0, args.node_seconds)
                            for executor in ('rclpy', 'lean')}
    if 'soak' in args.parts:
        results['soak'] = rig.bench_node(args.install, args.model, 100.0, 60 * args.soak_minutes)
    if 'replay' in args.parts:
        results['replay'] = rig.bench_replay(args.install, args.bag, 20.0)
    if 'train' in args.parts:
        results['train'] = bench_train(args.data, args.epochs)
        if not args.no_fleet:
            if min(args.fleet_bags) < 1 or args.fleet_epochs < 1 or args.max_processes < 1:
                raise cli.UserError('need --fleet-bags, --fleet-epochs, --max-processes >= 1')
            results['fleet_train'] = bench_fleet(
                args.fleet_dir, sorted(set(args.fleet_bags)), args.fleet_hours,
                args.fleet_epochs, args.fleet_batches, args.max_processes)
        summary = REPO / 'docs' / 'results.json'
        if summary.is_file():
            results['full_reproduction_wall_s'] = json.loads(summary.read_text()).get(
                'wall_time_s')
    report = write_report(results, args.out)
    print(report.read_text())


if __name__ == '__main__':
    sys.exit(main())
