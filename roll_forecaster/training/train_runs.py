"""
``train`` as child processes, timed: the plumbing of the training benchmarks and the fleet figures.

This module owns starting ``python -m roll_forecaster.train`` (alone or under ``torchrun``) with
one thread per process, its wall time and peak RSS (the largest VmHWM over the process tree,
polled from /proc), the artifact metadata it writes, and the fleet measurement of
``bench train``: the simulated fleet (``simulate --preset fleet``, made once), windows/s for
1..N processes (and N independent runs, the machine's ceiling), the GPU rows, peak RSS against
the number of bags and the fleet-year extrapolation (docs/fleet.md).
``roll_forecaster.evaluation.bench_report`` turns the figures into docs/benchmarks.md.
"""

import json
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np
from roll_forecaster import cli
from roll_forecaster.training import artifact
import torch
from tqdm import tqdm

FLEET_YEAR_WINDOWS = 50 * 365.25 * 24 * 3600 * 10  # 50 ships, a year at 10 Hz: 1.58e10 windows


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


def start_train(train_args, out, log, processes=None, pythonpath=None):
    """
    Start ``train`` (under ``torchrun`` with ``processes``) writing ``out``; the Popen.

    With ``pythonpath`` (the folder holding the ``roll_forecaster`` package to run) it goes first
    on PYTHONPATH and the child runs in the folder of ``out``, so that ``-m`` cannot pick up a
    package from the working directory instead; paths in ``train_args`` must then be absolute.
    """
    if processes is None:
        command = [sys.executable, '-m', 'roll_forecaster.train']
    else:
        command = [str(pathlib.Path(sys.executable).with_name('torchrun')), '--standalone',
                   '--nproc-per-node', str(processes), '-m', 'roll_forecaster.train']
    env = dict(os.environ, OMP_NUM_THREADS='1')
    cwd = None
    if pythonpath is not None:
        env['PYTHONPATH'] = os.pathsep.join([str(pythonpath)] + [
            p for p in [os.environ.get('PYTHONPATH')] if p])
        cwd = pathlib.Path(out).parent
    return subprocess.Popen(command + list(train_args) + ['--out', str(out)],
                            stdout=log, stderr=subprocess.STDOUT, env=env, cwd=cwd)


def run_train(train_args, processes=None, timeout=3600, pythonpath=None):
    """
    Run ``train`` (under ``torchrun`` with ``processes``); return (meta, peak RSS MB, wall s).

    The wall time runs from before the start of the process to its exit (start-up included).
    The peak RSS is the largest VmHWM (high-water mark of a process's own address space) among
    the processes of the run, polled every 20 ms; ``ru_maxrss`` would include the bench's own
    RSS, which a child inherits as its high-water mark when it is forked. ``pythonpath``: as
    for ``start_train``.
    """
    with tempfile.TemporaryDirectory(prefix='bench_train_') as tmp:
        out = pathlib.Path(tmp) / 'model.pt'
        start = time.perf_counter()
        peaks = {}
        with open(pathlib.Path(tmp) / 'log', 'w+') as log:
            child = start_train(train_args, out, log, processes, pythonpath)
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
            rates.append(epoch_rate(artifact.load(pathlib.Path(tmp) / f'{k}.pt')[1]))
    return float(sum(rates)), rates


def epoch_rate(meta):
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
            'epoch_s': meta['training']['timing']['epoch_s'], 'windows_per_s': epoch_rate(meta),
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
                                  'batch_per_process': batch, 'windows_per_s': epoch_rate(meta),
                                  'wall_s': wall})
    else:
        result['gpu'] = 'none: no CUDA device is visible to this torch ' + torch.__version__
    for count in tqdm(bag_counts, desc='fleet peak RSS', file=sys.stderr):
        meta, rss, wall = run_train(['--bag', *bags[:count], '--max-epochs', '1',
                                     '--patience', '1'])
        result['memory_rss'].append({'bags': count, 'engine': 'stream', 'peak_rss_mb': rss,
                                     'windows': meta['training']['data_seen']['windows'],
                                     'wall_s': wall})
    result['fleet_year_windows'] = FLEET_YEAR_WINDOWS
    return result
