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
import sys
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


def bench_train(data, epochs):
    """Wall time and windows per second of one `train` run on ``data``."""
    from roll_forecaster.data import dataset
    from roll_forecaster.forecast import training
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
    runs = [('this node (LeanExecutor), one model (model_path)', 'node_100hz'),
            ('this node (LeanExecutor), one model (model_path)', 'node_1000hz'),
            ('this node, default: adaptive mixture of 4 models + RLS', 'node_100hz_adaptive'),
            ('this node, default: adaptive mixture of 4 models + RLS', 'node_1000hz_adaptive'),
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
        results['floor'] = {executor: rig.bench_floor(
            args.install, executor, 100.0, args.node_seconds)
                            for executor in ('rclpy', 'lean')}
    if 'soak' in args.parts:
        results['soak'] = rig.bench_node(args.install, args.model, 100.0, 60 * args.soak_minutes)
    if 'replay' in args.parts:
        results['replay'] = rig.bench_replay(args.install, args.bag, 20.0)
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
