"""
The model, experts and one-process training figures of ``bench`` (docs/benchmarks.md).

This module owns the timing of model calls (``call_latency``, p50 / p99 / max by
``bench_report.percentiles_us``, which the ROS rig uses too), the multiply-add floor
(``count_macs`` at the measured one-core GEMM throughput, ``gemm_gflops``), the ``model`` part
(eager, TorchScript and ONNX Runtime at batch 1), the shipped experts warm and cold
(``bench_experts``) and the ``train`` part's before/after measurement (``bench_train``: the
one-process ``train`` of this checkout and of an earlier commit's colcon install, alternating,
each a child process run by ``train_runs``).
"""

import copy
import dataclasses
import pathlib
import shlex
import sys
import time

import numpy as np
from roll_forecaster import CHANNELS, cli
from roll_forecaster.data import dataset
from roll_forecaster.evaluation.bench_report import percentiles_us
from roll_forecaster.forecast import model_file, runtime
from roll_forecaster.forecast.experts import ExpertSet, load_experts
from roll_forecaster.training import artifact, models, recipe, train_runs
import torch
from tqdm import tqdm

ARCHS = ('convlstmpnet', 'lstm', 'cnn')
CHECKOUT = pathlib.Path(__file__).resolve().parents[2]  # the folder holding this roll_forecaster


def call_latency(function, x, calls, warmup=500):
    """Time ``calls`` single calls of ``function(x)`` after a warm-up, without autograd."""
    samples = np.empty(calls, dtype=np.int64)
    with torch.no_grad():  # not inference_mode: it fails on a scripted module once an ONNX
        # export ran in the process (test_bench under xdist: "Inference tensors cannot be saved")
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
    with torch.no_grad():
        net(x)
    for handle in handles:
        handle.remove()
    return total[0]


def gemm_gflops(size=512, repeats=20):
    """Measure one core's float32 GEMM throughput (best of ``repeats``) in GFLOP/s."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    best = float('inf')
    with torch.no_grad():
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
        onnx = runtime.OnnxRuntimeRunner(
            artifact.export_onnx(scripted, {'d': 20, 'channels': list(CHANNELS)}))
        entry['onnxruntime'] = call_latency(onnx, x.numpy(), calls)
        entry['measured_over_floor'] = entry['onnxruntime']['p50'] / floor_us
        result['archs'][arch] = entry
    return result


def _plain_experts(experts):
    """Return the experts on their plain ONNX export (float32), or None if they run it."""
    if not any('torchscript_outputs' in (model_file.read(e.path)[2] or {}) for e in experts):
        return None
    plain = []
    for expert in experts:
        module, meta = artifact.load(expert.path)
        twin = copy.copy(expert)
        twin.runner = runtime.OnnxRuntimeRunner(artifact.export_onnx(module, meta))
        plain.append(twin)
    return plain


def rmse_stored_over_plain(plain, experts, bags):
    """Return each expert's offline RMSE (``scoring``, deg) on ``bags`` through both graphs."""
    from roll_forecaster.evaluation import scoring
    rows = []
    for before, after in zip(plain, experts):
        for bag in bags:
            truth = scoring.roll_on_grid(bag, after.dt)
            plain_deg, stored_deg = (float(np.degrees(scoring.per_step_rmse(
                scoring.offline_forecasts(e.runner, e.meta, bag), truth, e.p)[0]).mean())
                for e in (before, after))
            rows.append({'model': after.name, 'bag': str(bag), 'plain_rmse_deg': plain_deg,
                         'stored_rmse_deg': stored_deg, 'change': stored_deg / plain_deg - 1})
    return rows


def bench_experts(model_paths, calls, idle_calls=50, idle_s=0.1, rounds=5, bags=()):
    """
    One tick's model calls of the models at ``model_paths``, back to back and after ``idle_s``.

    The node forecasts 10 times a second, so each call finds its weights (about 0.95 MB per
    model in float32, most of it the first dense layer) and code cold; the idle figure is that
    case. Runs (the shipped experts, ``settings.SHIPPED_EXPERTS``, the first the all-heading
    model): the first model alone (the static node), the experts one session each (the
    adaptive node before the fused session) and in one session (``ExpertSet``); for files
    whose graph holds 8-bit dense layers (``model_file.compact_graph``) also the first model and
    the one session on the plain export (float32), as before, and each expert's RMSE on
    ``bags`` through both graphs. The runs take turns, ``rounds`` times, so load on the machine
    meanwhile falls on each alike.
    """
    experts, channels, d = load_experts(model_paths, 'auto')
    window = np.random.default_rng(0).normal(0, 0.1, (1, d, len(channels))).astype(np.float32)
    out = np.zeros((len(experts), experts[0].p))
    fused = ExpertSet(experts, window.shape)

    def separate(x):
        for i, expert in enumerate(experts):
            out[i] = expert(x)
    runs = {'one model (static node)': experts[0],
            f'{len(experts)} experts, one session each (before)': separate,
            f'{len(experts)} experts, one session ({fused.note})': lambda x: fused(x, out)}
    plain = _plain_experts(experts)
    if plain:
        plain_set = ExpertSet(plain, window.shape)
        runs = {'one model, float32 dense layers (the plain export, before)': plain[0],
                'one model (static node)': experts[0],
                f'{len(experts)} experts, one session each (before)': separate,
                f'{len(experts)} experts, one session, float32 dense layers (the plain '
                'export, before)': lambda x: plain_set(x, out),
                f'{len(experts)} experts, one session ({fused.note})': lambda x: fused(x, out)}
    warm = {label: [] for label in runs}
    idle = {label: [] for label in runs}
    for turn in range(rounds):
        for label, function in runs.items():
            for _ in range(100 if turn else 500):  # warm-up
                function(window)
            for _ in range(-(-calls // rounds)):
                start = time.perf_counter_ns()
                function(window)
                warm[label].append(time.perf_counter_ns() - start)
            for _ in range(-(-idle_calls // rounds)):
                time.sleep(idle_s)
                start = time.perf_counter_ns()
                function(window)
                idle[label].append(time.perf_counter_ns() - start)
    result = {label: {'back_to_back': percentiles_us(warm[label]),
                      f'after_{idle_s:g}s_idle': percentiles_us(idle[label])} for label in runs}
    summary = {'idle_s': idle_s, 'rounds': rounds, 'runs': result}
    if plain and bags:
        summary['rmse'] = rmse_stored_over_plain(plain, experts, bags)
    return summary


def site_packages(prefix):
    """Return the folder with the ``roll_forecaster`` package of the colcon install ``prefix``."""
    version = f'python{sys.version_info.major}.{sys.version_info.minor}'
    site = pathlib.Path(prefix).resolve() / 'roll_forecaster' / 'lib' / version / 'site-packages'
    if not (site / 'roll_forecaster' / 'train.py').is_file():
        raise cli.UserError(f'{site}: no roll_forecaster package for this {version} there '
                            '(colcon build the baseline first)')
    return site


def fit_windows(meta, data, counted):
    """
    Return (fit windows, where the count comes from) of a ``train`` run on ``data``.

    The stream engine records them (``recipe.data_seen.windows.fit``); the memory engine's
    metadata has only the protocol, so they are the splits' windows under that protocol,
    counted once per protocol into ``counted``.
    """
    seen = meta['training'].get('data_seen')
    if seen:
        return int(seen['windows']['fit']), 'metadata'
    names = {f.name for f in dataclasses.fields(recipe.Protocol)}
    recorded = meta['training']['protocol']
    key = (tuple(meta['channels']), meta['d'], meta['p'], repr(sorted(recorded.items())))
    if key not in counted:
        protocol = recipe.Protocol(**{k: v for k, v in recorded.items() if k in names})
        splits = recipe.make_splits([dataset.load_series(p) for p in data],
                                    list(meta['channels']), meta['d'], meta['p'], protocol)
        counted[key] = int(len(splits.fit.y))
    return counted[key], 'splits'


def _summary(runs):
    """Median wall time and windows/s of a side's runs, beside the runs themselves."""
    return {'epochs': runs[0]['epochs'], 'train_windows': runs[0]['fit_windows'],
            'wall_s': float(np.median([r['wall_s'] for r in runs])),
            'windows_per_s': float(np.median([r['windows_per_s'] for r in runs])), 'runs': runs}


def bench_train(data, epochs, repeats=3, baseline_install=None, baseline_label='baseline',
                arch='convlstmpnet'):
    """
    Wall time and windows per second of one-process ``train`` runs on ``data``, before/after.

    Each run is ``python -m roll_forecaster.train --data ... --max-epochs E --patience E --arch
    ARCH`` in a child process with one thread, timed from start to exit, so start-up counts on
    both sides; windows/s = fit windows x epochs run / wall. With ``baseline_install`` (the
    colcon install of an earlier commit) its package runs too, alternating with this checkout's
    (baseline, current, ...), ``repeats`` each; the figures are the medians, and ``ratio`` is
    current / baseline.
    """
    data = [str(pathlib.Path(p).resolve()) for p in data]
    train_args = ['--data', *data, '--max-epochs', str(epochs), '--patience', str(epochs),
                  '--arch', arch]
    sides = {'current': CHECKOUT}
    if baseline_install:
        sides = {'baseline': site_packages(baseline_install), 'current': CHECKOUT}
    runs, counted = {side: [] for side in sides}, {}
    order = [side for _ in range(repeats) for side in sides]
    for side in tqdm(order, desc='train runs', file=sys.stderr):
        meta, _, wall = train_runs.run_train(train_args, pythonpath=sides[side])
        windows, source = fit_windows(meta, data, counted)
        epochs_run = int(meta['training']['epochs_run'])
        runs[side].append({'wall_s': wall, 'epochs': epochs_run, 'fit_windows': windows,
                           'fit_windows_from': source,
                           'windows_per_s': windows * epochs_run / wall})
    result = dict(_summary(runs['current']), data=data, arch=arch, repeats=repeats,
                  package=str(sides['current']),
                  command='python -m roll_forecaster.train ' + shlex.join(train_args))
    if baseline_install:
        before = dict(_summary(runs['baseline']), install=str(baseline_install),
                      label=baseline_label, package=str(sides['baseline']))
        result['baseline'] = before
        result['ratio'] = {'windows_per_s': result['windows_per_s'] / before['windows_per_s'],
                           'wall_s': result['wall_s'] / before['wall_s']}
    return result
