"""
The report of ``bench``: docs/benchmarks.json and docs/benchmarks.md, the goals beside the figures.

This module owns the goals (``GOALS``, ``FLEET_GOALS``) and the markdown: the model and experts
tables, the node runs with their variants, baseline and floors (``node_section``), soak, replay,
training before/after (``train_section``) and the fleet (``fleet_section``). It formats the
result dictionaries that ``evaluation.benchmarks``, ``training.train_runs`` and ``ros.rig`` return,
and their one summary of timings (``percentiles_us``); it measures nothing, and imports no torch
(the ROS rig's node runs use it).
"""

import json
import os
import pathlib

import numpy as np
from roll_forecaster import __version__

GOALS = {
    'model_p50_us': 150.0,
    'node_p99_ms_100hz': 2.0,
    'node_missed_ticks_1khz': 0,
    'node_cpu_percent_100hz': 5.0,
    'soak_rss_growth_mb': 5.0,
    # the lean node (no torch): ratios within one run of ``bench node``
    'default_rss_over_baseline_default': 0.35,
    'default_ready_s': 1.5,
    'default_cpu_over_lean_floor': 1.35,
    'one_model_cpu_over_lean_floor': 1.2,
    'user_cpu_over_naive_floor': 1.5,
    'default_p99_over_one_model_p99': 1.25,
}
FLEET_GOALS = {'rss_ratio_band': 0.10, 'process_efficiency': 0.8}


def percentiles_us(samples_ns):
    """Return p50 / p99 / max in microseconds."""
    samples = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {'p50': float(np.percentile(samples, 50)), 'p99': float(np.percentile(samples, 99)),
            'max': float(samples.max()), 'n': int(samples.size)}


def pool_runs(runs):
    """
    One result of several runs of the same node that took turns with others (``bench node``).

    Latencies pooled (p50 / p99 / max of them all), missed and eligible ticks summed, CPU the
    mean, RSS its lowest start and highest end, ready the slowest; each run's CPU and p99 kept
    (``rounds``). One run: its own result, without the latencies.
    """
    latencies = [v for run in runs for v in run.pop('latencies_ns', [])]
    pooled = dict(runs[0])
    if len(runs) == 1:
        return pooled
    cpu = [run['cpu_percent_of_one_core'] for run in runs]
    ready = [run['ready_s'] for run in runs if run.get('ready_s') is not None]
    pooled.update(cpu_percent_of_one_core=float(np.mean(cpu)),
                  rss_mb_start=min(run['rss_mb_start'] for run in runs),
                  rss_mb_end=max(run['rss_mb_end'] for run in runs),
                  ready_s=max(ready) if ready else None,
                  libtorch_mapped=any(run.get('libtorch_mapped') for run in runs),
                  rounds=[{'cpu_percent_of_one_core': run['cpu_percent_of_one_core'],
                           'p99_ms': run['latency_ms']['p99'] if 'latency_ms' in run else None}
                          for run in runs])
    if latencies:
        pooled.update(latency_ms={k: v / 1e3 if k != 'n' else v
                                  for k, v in percentiles_us(latencies).items()},
                      eligible_ticks=sum(run['eligible_ticks'] for run in runs),
                      missed_ticks=sum(run['missed_ticks'] for run in runs))
    return pooled


def node_section(results):
    """Markdown of the node runs: this node, its variants, the baseline and the floors."""
    first = results['node_100hz']
    turns = len(first.get('rounds', ())) or 1
    lines = [f"## Node end to end (gauges {first['gauge_rate_hz']:g} Hz, "
             f"{first['duration_s']:g} s per run)", '',
             'The installed node in its own process; the sensors and a raw (undecoded) '
             'subscriber of `roll_forecast/trajectory` on LeanExecutor in this one (the node '
             'builds only the outputs someone subscribes to; one run subscribes to all three). '
             'Latency: '
             'from the publication of the sample that completes a window to the arrival of '
             "that window's trajectory. CPU: the node process's user + system time over the "
             'run, in % of one core. Ready: from the start of the process to the line it logs '
             'once built (the experts loaded and checked; one model: `model ...`, adaptive: '
             '`waiting for inputs ...`). torch: libtorch in the memory maps of the process.'
             + (f' The lean floor, one model and the default at 100 Hz ran {turns} times each, '
                'taking turns; their rows pool the runs (latencies of all, missed ticks summed, '
                'CPU the mean, RSS the extremes, ready the slowest).' if turns > 1 else ''), '',
             '| run | IMU Hz | publish → forecast p50 / p99 / max ms | missed ticks | CPU % | '
             'CPU / lean floor | RSS start → end MB | ready s | torch |',
             '|---|---|---|---|---|---|---|---|---|']
    floor_cpu = results.get('floor', {}).get('lean', {}).get('cpu_percent_of_one_core')

    def common(n):
        ratio = f"{n['cpu_percent_of_one_core'] / floor_cpu:.2f}x" if floor_cpu else '–'
        ready = '–' if n.get('ready_s') is None else f"{n['ready_s']:.2f}"
        torch = {True: 'yes', False: 'no'}.get(n.get('libtorch_mapped'), '–')
        return (f"{n['cpu_percent_of_one_core']:.1f} | {ratio} | {n['rss_mb_start']:.1f} → "
                f"{n['rss_mb_end']:.1f} | {ready} | {torch} |")
    runs = [('this node (LeanExecutor), one model (model_path)', 'node_100hz'),
            ('this node (LeanExecutor), one model (model_path)', 'node_1000hz'),
            ('this node, default: adaptive mixture (4 models, 3 RLS)', 'node_100hz_adaptive'),
            ('this node, default: adaptive mixture (4 models, 3 RLS)', 'node_1000hz_adaptive'),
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
                     + common(n))
    floor_names = {'rclpy': 'floor: no-op rclpy node, SingleThreadedExecutor, rclpy messages',
                   'lean': 'floor: no-op node, LeanExecutor, raw messages decoded by rosbags'}
    for executor, f in results.get('floor', {}).items():
        lines.append(f"| {floor_names[executor]} | {f['imu_rate_hz']:g} | – | – | " + common(f))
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
    return lines + lean_goals(results)


USER_RUN_NAMES = {'floor_rclpy': 'naive rclpy floor: SingleThreadedExecutor, rclpy messages, '
                  'no-op callbacks, the same four topics',
                  'default': 'node, defaults (4 models, 3 RLS)',
                  'rls_only': 'node, RLS only (`expert_models:=[]`)'}


def user_section(results):
    """Markdown of ``rig.bench_user``: the installed node in a plain shell beside the floor."""
    user = results.get('user')
    if not user:
        return []
    this, before = user['this'], user.get('baseline') or {}
    first = next(iter(this.values()))
    floor = this.get('floor_rclpy', {}).get('cpu_percent_of_one_core')
    lines = ['## The node as a user starts it', '',
             'The installed entry points in a clean environment (no BLAS or OpenMP thread '
             'variable set by the bench: what a plain shell gives), while the installed '
             f"`replay {pathlib.Path(first['bag']).name} --rate 1` plays it (IMU 100 Hz, three "
             f"gauges 20 Hz); CPU of the process over {first['seconds']:g} s after "
             f"{user.get('warmup_s', 3):g} s of warm-up, in % of one core, beside the naive "
             "floor of the same run; threads: the process's count; busiest: its thread that "
             'used the most CPU.', '',
             '| run | CPU % | CPU / naive floor | threads | busiest thread, CPU % |',
             '|---|---|---|---|---|']
    for label, runs in (('this install', this), (user.get('baseline_label', 'before'), before)):
        for run, r in runs.items():
            ratio = f"{r['cpu_percent_of_one_core'] / floor:.2f}x" if floor else '–'
            name, percent = (r['busiest_threads'] or [['–', 0.0]])[0]
            lines.append(f"| {label}: {USER_RUN_NAMES[run]} | {r['cpu_percent_of_one_core']:.1f} "
                         f"| {ratio} | {r['threads']} | {name.split()[0]} {percent:.1f} |")
    goal = GOALS['user_cpu_over_naive_floor']
    met = [r['cpu_percent_of_one_core'] / floor <= goal for run, r in this.items()
           if run != 'floor_rclpy'] if floor else []
    lines += ['', f'Goal: the installed default and RLS-only nodes ≤ {goal}x the naive floor '
              f"(issue 30): {'met' if met and all(met) else 'not met'}.", '']
    return lines


def lean_goals(results):
    """Return the lean node's goals (ratios within this run), each beside its figure."""
    one, default = results.get('node_100hz'), results.get('node_100hz_adaptive')
    floor = results.get('floor', {}).get('lean')
    before = results.get('node_100hz_baseline_adaptive')
    if not (one and default and floor):
        return []
    cpu = floor['cpu_percent_of_one_core']
    mapped = {True: 'yes', False: 'no'}
    items = [('libtorch mapped: default / one model',
              f"{mapped.get(default.get('libtorch_mapped'), '–')} / "
              f"{mapped.get(one.get('libtorch_mapped'), '–')}", 'no / no'),
             ('default ready s', f"{default['ready_s']:.2f}" if default.get('ready_s') else '–',
              f"≤ {GOALS['default_ready_s']}"),
             ('default CPU / lean floor', f"{default['cpu_percent_of_one_core'] / cpu:.2f}",
              f"≤ {GOALS['default_cpu_over_lean_floor']}"),
             ('one model CPU / lean floor', f"{one['cpu_percent_of_one_core'] / cpu:.2f}",
              f"≤ {GOALS['one_model_cpu_over_lean_floor']}"),
             ('default p99 / one model p99',
              f"{default['latency_ms']['p99'] / one['latency_ms']['p99']:.2f}",
              f"≤ {GOALS['default_p99_over_one_model_p99']}")]
    if 'rounds' in default and 'rounds' in one and 'rounds' in floor:
        rows = list(zip(floor['rounds'], one['rounds'], default['rounds']))
        items += [(f'per run ({len(rows)}): default CPU / lean floor',
                   ', '.join(f"{d['cpu_percent_of_one_core'] / f['cpu_percent_of_one_core']:.2f}"
                             for f, _, d in rows), ''),
                  (f'per run ({len(rows)}): one model CPU / lean floor',
                   ', '.join(f"{o['cpu_percent_of_one_core'] / f['cpu_percent_of_one_core']:.2f}"
                             for f, o, _ in rows), ''),
                  (f'per run ({len(rows)}): default p99 / one model p99',
                   ', '.join(f"{d['p99_ms'] / o['p99_ms']:.2f}" for _, o, d in rows), '')]
    if before:
        items.insert(2, ('default RSS / baseline default RSS',
                         f"{default['rss_mb_end'] / before['rss_mb_end']:.2f} "
                         f"({default['rss_mb_end']:.0f} / {before['rss_mb_end']:.0f} MB)",
                         f"≤ {GOALS['default_rss_over_baseline_default']}"))
    title = ('The lean node (this run, IMU 100 Hz' + (', the pooled runs and each run'
                                                      if 'rounds' in default else '') + '):')
    return ([title, '', '| | measured | goal |',
             '|---|---|---|'] + [f'| {name} | {value} | {goal} |' for name, value, goal in items]
            + [''])


def experts_rmse_lines(rows):
    """Markdown: each expert's RMSE through its stored (8-bit dense) and its plain graph."""
    if not rows:
        return []
    worst = max(abs(r['change']) for r in rows)
    lines = ["The stored graphs' large dense layers hold 8-bit weights "
             '(`model_file.compact_graph`, what `train` writes; the plain export keeps them in '
             "float32). Each expert's offline RMSE (`scoring`, mean over the steps) through "
             'both, on the same windows:', '',
             '| model | bag | float32 RMSE deg | stored RMSE deg | change |',
             '|---|---|---|---|---|']
    for r in rows:
        lines.append(f"| {r['model']} | {r['bag'].rsplit('/', 1)[-1]} | "
                     f"{r['plain_rmse_deg']:.5f} | {r['stored_rmse_deg']:.5f} | "
                     f"{100 * r['change']:+.3f} % |")
    return lines + ['', f'Largest change {100 * worst:.3f} % (accepted below 1 %).', '']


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
    lines += ['', f"GPU: {f['gpu'] if isinstance(f['gpu'], str) else 'rows above'}. Goal: N "
              f"processes >= {FLEET_GOALS['process_efficiency']} N x one process, up to the "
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


def train_section(results):
    """Markdown of the one-process ``train`` runs: this checkout, the baseline and the ratio."""
    t = results['train']
    lines = ['## Training', '',
             f"One `train` run of {t['arch']} on {', '.join(t['data'])}: {t['epochs']} "
             f"epochs over {t['train_windows']} windows in {t['wall_s']:.1f} s = "
             f"{t['windows_per_s']:.0f} windows/s (one thread).", '']
    if 'runs' in t:
        lines[-2] += (f" Median of {len(t['runs'])} runs of `{t['command']}`, each its own "
                      'process (OMP_NUM_THREADS=1) timed from start to exit, start-up '
                      'included; windows/s = fit windows x epochs run / wall.')
    if 'baseline' in t:
        before, ratio = t['baseline'], t['ratio']
        lines += ['| train | epochs x fit windows | wall s | windows/s |', '|---|---|---|---|']
        for name, side in ((f"before: {before['label']} (`{before['install']}`)", before),
                           ('this checkout', t)):
            lines.append(f"| {name} | {side['epochs']} x {side['train_windows']} | "
                         f"{side['wall_s']:.2f} | {side['windows_per_s']:.0f} |")
        lines += [f"| this checkout / before | | {ratio['wall_s']:.2f} | "
                  f"{ratio['windows_per_s']:.2f} |", '',
                  f"The two alternate (before, this, before, ...), {t['repeats']} runs each, "
                  "in the same run of `bench`: the baseline's package first on PYTHONPATH, "
                  'the same Python.', '']
    if results.get('full_reproduction_wall_s'):
        lines += ['Full reproduction (`evaluate studies`): '
                  f"{results['full_reproduction_wall_s'] / 60:.1f} min, from "
                  'docs/results.json.', '']
    return lines


def write_report(results, out_dir):
    """Write benchmarks.json and the markdown table with the goals beside the figures."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / 'benchmarks.json').write_text(json.dumps(results, indent=1))
    lines = ['# Benchmarks', '',
             f"Machine: {results['machine']}. Package {__version__}. Regenerate with "
             f"`{results['command']}`.", '']
    if 'load_average_start' in results:
        start, end = (', '.join(f'{v:.2f}' for v in results[key])
                      for key in ('load_average_start', 'load_average_end'))
        lines += [f"This run began {results['started']}; load average (1, 5, 15 min) "
                  f'{start} at its start and {end} at its end, on {os.cpu_count()} cores: '
                  'other work shared the machine; compare figures within one run.', '']
    if results.get('earlier_runs'):
        lines += ['This run measured ' + (', '.join(results.get('parts') or ['every part']))
                  + '; the other sections were kept from earlier runs (newest first): '
                  + '; '.join(f"{', '.join(run.get('parts') or ['its parts'])}: "
                              f"`{run['command']}` ({run['started']})"
                              for run in results['earlier_runs']) + '.', '']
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
                  '500 warm-up calls. The node runs ONNX Runtime on the ONNX graph stored in the '
                  'model file, checked at start-up against the outputs stored with it '
                  '(`roll_forecaster/forecast/runtime.py`), without torch; TorchScript, '
                  'through torch, is the fallback of a file without the graph.', '']
    if 'experts' in results:
        experts = results['experts']
        idle = f"after_{experts['idle_s']:g}s_idle"
        first_run = next(iter(experts['runs'].values()))
        calls, cold_calls = first_run['back_to_back']['n'], first_run[idle]['n']
        turns = (f", the runs taking turns {experts['rounds']} times" if 'rounds' in experts
                 else '')
        lines += ['## One tick of the shipped models, warm and cold', '',
                  f'Batch 1, one thread, ONNX Runtime: back to back ({calls} calls after '
                  f"warm-up calls), and each call after {experts['idle_s']:g} s of sleep, as the "
                  f'node calls them at 10 forecasts per second ({cold_calls} calls){turns}.', '',
                  '| models | back to back p50 / p99 µs | after idle p50 / p99 µs |',
                  '|---|---|---|']
        for label, run in experts['runs'].items():
            warm, cold = run['back_to_back'], run[idle]
            lines.append(f"| {label} | {warm['p50']:.0f} / {warm['p99']:.0f} | "
                         f"{cold['p50']:.0f} / {cold['p99']:.0f} |")
        lines.append('')
        lines += experts_rmse_lines(experts.get('rmse'))
    if 'node_100hz' in results:
        lines += node_section(results)
        lines += user_section(results)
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
        lines += train_section(results)
    if 'fleet_train' in results:
        lines += fleet_section(results)
    (out_dir / 'benchmarks.md').write_text('\n'.join(lines))
    return out_dir / 'benchmarks.md'
