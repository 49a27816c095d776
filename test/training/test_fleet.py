"""Fleet training: streamed first pass, shards, shuffle buffer, torchrun DDP, fleet preset."""
import argparse
import json
import math
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio
from roll_forecaster.data.dataset import load_series, save_series
from roll_forecaster.data.segments import segments_from_bag
from roll_forecaster.evaluation.bench_report import fleet_section
from roll_forecaster.forecast.baselines import ARX
from roll_forecaster.forecast.experts import check_intervals
from roll_forecaster.sim import scenarios, sensors
from roll_forecaster.training import (artifact, distributed, engine, layout, recipe, sources,
                                      stream, tsqr)
from roll_forecaster.training.train_runs import FLEET_YEAR_WINDOWS
from synthetic import oscillator_series
import torch

torch.set_num_threads(1)
REPO = pathlib.Path(__file__).resolve().parents[2]
TINY = {'lstm_units': 8, 'filters': [4, 8], 'dense': [16, 8]}


def write_ship_bag(path, seed, n=1200, noise=2e-3):
    """Write a bag of the oscillator series: IMU near 100 Hz with roll noise, gauges 20 Hz."""
    series = oscillator_series(n, seed=seed)
    rng = np.random.default_rng(seed)
    imu_t = np.arange(0.0, series.time[-1], 0.01) + rng.uniform(0.0, 0.002)
    roll = np.interp(imu_t, series.time, series.values[:, 0])
    roll = roll + rng.normal(0.0, noise, len(imu_t))
    gauge_t = np.arange(0.0, series.time[-1], 0.05)
    gauges = {g: (gauge_t, np.interp(gauge_t, series.time, series.values[:, 1 + i]))
              for i, g in enumerate(('bow', 'port', 'starboard'))}
    bagio.write_bag(path, imu_t, roll, None, gauges, {'source': 'test', 'seed': seed})
    return path


def make_plan(paths, protocol, tmp_path, d=20, p=20, channels=CHANNELS):
    columns = layout.Layout(list(dict.fromkeys(['roll', *channels])), list(channels), d, p)
    found = [sources.Source(str(path), 'data', i) for i, path in enumerate(paths)]
    cache = tmp_path / f'cache_{len(list(tmp_path.iterdir()))}'
    cache.mkdir()
    return engine.prepare(distributed.Context(), found, columns, protocol, 0.1, str(cache))


def memory_series_weights(splits, groups):
    """Return the balance weights of windows in memory (the catalogue streams them): 1/var."""
    weights = np.ones(len(groups))
    variance = {}
    for g in np.unique(splits.fit.group):
        variance[g] = np.var(splits.scaler.roll(splits.fit.y[splits.fit.group == g]))
    for g, var in variance.items():
        weights[groups == g] = 1.0 / max(var, 1e-12)
    return weights / np.mean(weights[np.isin(groups, list(variance))])


def memory_select_arx(splits, fit_weights=None, validation_weights=None,
                      ridges=recipe.HIGHWAY_RIDGES):
    """
    Return the highway ARX of the whole design in memory: what the streaming QR must match.

    Fits the ARX (normalised units) whose ridge scores best on validation; returns it, a report.

    Each candidate is solved by ``lstsq`` on the (ridge-augmented) design in float64, never by
    normal equations: on a smooth, collinear series plain least squares has large coefficients
    that still forecast best, and a fixed ridge would bias them. The score is the early-stopping
    loss (weighted mean squared error of the normalised roll), so epoch 0 of a highway net is the
    best validated ARX. Ties go to the smaller ridge.
    """
    scaler = splits.scaler
    x_fit, y_fit, x_val, y_val = (
        np.asarray(transform(values), dtype=np.float64) for transform, values in (
            (scaler.inputs, splits.fit.x), (scaler.roll, splits.fit.y),
            (scaler.inputs, splits.validation.x), (scaler.roll, splits.validation.y)))
    val_weights = (np.ones(len(x_val)) if validation_weights is None
                   else np.asarray(validation_weights, dtype=np.float64))

    def candidates():
        for ridge in ridges:
            arx = ARX(ridge=ridge).fit(x_fit, y_fit, fit_weights)
            error = arx.predict(x_val) - y_val
            loss = float(np.mean(np.mean(error ** 2, axis=1) * val_weights))
            rmse = recipe.rmse_deg_per_step(error * scaler.roll_range, 0.0)
            yield ridge, arx, loss, float(np.mean(rmse))
    return recipe.choose_ridge(candidates())


@pytest.mark.parametrize('balance,max_fit_windows', [(False, 0), (True, 200)])
def test_streamed_first_pass_matches_the_in_memory_protocol(tmp_path, balance,
                                                            max_fit_windows):
    paths = []
    for k in range(3):
        paths.append(tmp_path / f's{k}.npz')
        series = oscillator_series(500 + 150 * k, seed=k, amplitude=0.05 * (k + 1))
        series.values[:, 0] += np.random.default_rng(k).normal(0.0, 1e-3, len(series.time))
        save_series(paths[-1], series)
    protocol = recipe.Protocol(balance=balance, max_fit_windows=max_fit_windows)
    splits = recipe.make_splits([load_series(p) for p in paths], CHANNELS, 20, 20, protocol)
    plan = make_plan(paths, protocol, tmp_path)
    # The scaler (min/max) is exact; the windows are the in-memory ones, part by part.
    assert np.array_equal(plan.scaler.input_min, splits.scaler.input_min)
    assert np.array_equal(plan.scaler.input_range, splits.scaler.input_range)
    assert (plan.scaler.roll_min, plan.scaler.roll_range) == (splits.scaler.roll_min,
                                                              splits.scaler.roll_range)
    for part in ('fit', 'validation', 'test'):
        memory = getattr(splits, part)
        assert plan.counts[part] == len(memory.x)
        for segment in plan.segments:
            x, y = plan.layout.read(segment, part, 0, segment.windows[part][2])
            assert np.array_equal(x, memory.x[memory.group == segment.index])
            assert np.array_equal(y, memory.y[memory.group == segment.index])
    fit_weights = validation_weights = None
    if balance:
        fit_weights = memory_series_weights(splits, splits.fit.group)
        validation_weights = memory_series_weights(splits, splits.validation.group)
        streamed = np.array([s.fit_weight for s in plan.segments])[splits.fit.group]
        np.testing.assert_allclose(streamed, fit_weights, rtol=1e-12)
    # The ARX of the streaming QR: the same ridge and, to rounding, the same losses and forecasts.
    memory_arx, memory_report = memory_select_arx(splits, fit_weights, validation_weights)
    streamed_arx, streamed_report = tsqr.select_arx(plan)
    assert streamed_report['ridge'] == memory_report['ridge']
    for a, b in zip(memory_report['grid'], streamed_report['grid']):
        assert a['ridge'] == b['ridge']
        assert np.isclose(a['validation_loss'], b['validation_loss'], rtol=1e-6)
        assert np.isclose(a['validation_rmse_deg'], b['validation_rmse_deg'], rtol=1e-6)
    x = splits.scaler.inputs(splits.test.x)
    np.testing.assert_allclose(streamed_arx.predict(x), memory_arx.predict(x), atol=1e-7)
    plain = ARX().fit(splits.fit.x, splits.fit.y)  # train's raw-unit baseline ARX
    baseline = tsqr.baseline_arx(plan).predict(x) * plan.scaler.roll_range + \
        plan.scaler.roll_min
    # Solved in normalised units instead of raw ones: an ill-conditioned least squares (roll
    # noise 1e-3 rad) whose forecasts agree to 1e-5 rad and whose test RMSE agrees to 0.1 %.
    np.testing.assert_allclose(baseline, plain.predict(splits.test.x), atol=1e-5)
    rmse = [recipe.rmse_deg_per_step(f, splits.test.y).mean()
            for f in (baseline, plain.predict(splits.test.x))]
    assert np.isclose(rmse[0], rmse[1], rtol=1e-3)


def test_the_shards_of_ranks_and_workers_cover_every_fit_window_once(tmp_path):
    paths = []
    for k, n in enumerate((400, 900, 650)):
        paths.append(tmp_path / f's{k}.npz')
        save_series(paths[-1], oscillator_series(n, seed=k))
    plan = make_plan(paths, recipe.Protocol(), tmp_path, d=10, p=10)
    world, workers, batch = 2, 2, 32
    steps = engine.steps_per_epoch(plan, world, batch)
    seen = {}
    for rank in range(world):
        windows = stream.FitWindows(plan, rank, world, workers, batch, steps, seed=5,
                                    buffer_size=300, block=100)
        windows.set_epoch(1)
        batches = [b for w in range(workers) for b in windows.batches(w)]
        assert len(batches) == steps and all(len(b['x']) == batch for b in batches)
        for b in batches:
            for g, j, cycle, x in zip(b['segment'].tolist(), b['window'].tolist(),
                                      b['cycle'].tolist(), b['x']):
                if cycle == 0:
                    assert (g, j) not in seen, 'a window seen twice in one pass'
                    seen[g, j] = rank
        one = batches[0]
        raw, _ = plan.layout.read(plan.segments[int(one['segment'][0])], 'fit',
                                  int(one['window'][0]), int(one['window'][0]) + 1)
        assert torch.equal(one['x'][0], torch.as_tensor(plan.scaler.inputs(raw)[0],
                                                        dtype=torch.float32))
    everything = {(s.index, j) for s in plan.segments for j in range(s.windows['fit'][2])}
    assert set(seen) == everything
    shares = [sum(1 for r in seen.values() if r == rank) for rank in range(world)]
    assert abs(shares[0] - shares[1]) <= 1
    # Another epoch visits the windows in another order; the same epoch in the same one.
    again = stream.FitWindows(plan, 0, world, workers, batch, steps, seed=5, buffer_size=300,
                              block=100)
    again.set_epoch(1)
    order = [b['window'] for b in again.batches(0)]
    again.set_epoch(2)
    other = [b['window'] for b in again.batches(0)]
    again.set_epoch(1)
    assert all(torch.equal(a, b['window']) for a, b in zip(order, again.batches(0)))
    assert not all(torch.equal(a, b) for a, b in zip(order, other))


def test_the_shuffle_buffer_is_bounded_and_passes_every_row_once():
    rng = np.random.default_rng(0)
    buffer = stream.ShuffleBuffer(64, 10, rng)
    out = []
    for start in range(0, 500, 37):
        rows = {'i': np.arange(start, min(500, start + 37))}
        out += [r['i'] for r in buffer.push(rows)]
        assert buffer.fill <= 64
    out += [r['i'] for r in buffer.drain()]
    order = np.concatenate(out)
    assert sorted(order.tolist()) == list(range(500))
    assert not np.array_equal(order, np.arange(500))
    position = np.empty(500, int)
    position[order] = np.arange(500)
    assert np.all(position >= np.arange(500) - 64)  # a row never leaves before it could enter


def test_same_seed_gives_the_same_model_and_workers_do_not_change_it(tmp_path):
    paths = [write_ship_bag(tmp_path / f'ship_{k}', seed=k, n=700) for k in range(2)]
    columns = layout.Layout(list(CHANNELS), list(CHANNELS), 10, 10)
    found = [sources.Source(str(p), 'bag', i) for i, p in enumerate(paths)]
    protocol = recipe.Protocol(max_epochs=2, patience=2)
    context = distributed.Context()
    (tmp_path / 'cache').mkdir()
    plan = engine.prepare(context, found, columns, protocol, 0.1, str(tmp_path / 'cache'))
    states = []
    for workers in (0, 0, 1):
        options = engine.Options(batch_size=25, workers=workers)
        module, info = engine.fit(context, plan, 'convlstmpnet', TINY, 3, protocol, options)
        states.append(module.state_dict())
        assert info['distributed']['world_size'] == 1
    for other in states[1:]:
        assert all(torch.equal(states[0][k], other[k]) for k in states[0])


def test_bags_directories_and_globs_expand_to_bags(tmp_path):
    fleet_dir = tmp_path / 'fleet'
    for k in range(3):
        write_ship_bag(fleet_dir / f'ship_{k}', seed=k, n=200)
    write_ship_bag(fleet_dir / 'deeper' / 'ship_9', seed=9, n=200)
    (fleet_dir / 'notes.txt').write_text('not a bag')
    names = [p.name for p in sources.expand_bags([fleet_dir])]
    assert names == ['ship_9', 'ship_0', 'ship_1', 'ship_2']
    matched = sources.expand_bags([str(fleet_dir / 'ship_[12]')])
    assert [p.name for p in matched] == ['ship_1', 'ship_2']
    assert len(sources.expand_bags([str(fleet_dir / '**'), fleet_dir / 'ship_0'])) == 4
    assert sources.expand_bags([fleet_dir / 'ship_1'])[0].name == 'ship_1'
    with pytest.raises(UserError, match='matches no bag'):
        sources.expand_bags([str(tmp_path / 'nothing*')])


def test_learning_rate_scaling_keeps_the_paper_rate_at_batch_50():
    for scaling in engine.LR_SCALINGS:
        assert engine.scaled_learning_rate(1e-3, 50, scaling) == 1e-3
    assert np.isclose(engine.scaled_learning_rate(1e-3, 200, 'sqrt'), 2e-3)
    assert np.isclose(engine.scaled_learning_rate(1e-3, 200, 'linear'), 4e-3)


def free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def run_train(args, processes=None):
    env = dict(os.environ, OMP_NUM_THREADS='1')
    if processes is None:
        command = [sys.executable, '-m', 'roll_forecaster.train']
    else:
        torchrun = os.path.join(os.path.dirname(sys.executable), 'torchrun')
        command = [torchrun, '--nnodes', '1', '--nproc-per-node', str(processes),
                   '--rdzv-backend', 'c10d', '--rdzv-endpoint', f'localhost:{free_port()}',
                   '-m', 'roll_forecaster.train']
    return subprocess.run(command + [str(a) for a in args], capture_output=True, text=True,
                          timeout=120, env=env)


def held_out_rmse(module, bag, d, p):
    errors = []
    for series in segments_from_bag(bag, 0.1, list(CHANNELS)):
        inputs, roll = series.select(list(CHANNELS)), series.select(['roll'])[:, 0]
        x = np.lib.stride_tricks.sliding_window_view(inputs, d, axis=0)[:len(roll) - d - p + 1]
        y = np.lib.stride_tricks.sliding_window_view(roll, p)[d:]
        forecast = recipe.predict(module, np.ascontiguousarray(x.transpose(0, 2, 1)))
        errors.append((forecast - y) ** 2)
    return float(np.degrees(np.sqrt(np.mean(np.concatenate(errors)))))


def test_torchrun_two_processes_train_on_disjoint_shards_as_well_as_one(tmp_path):
    bags = [write_ship_bag(tmp_path / 'fleet' / f'ship_{k}', seed=20 + k) for k in range(3)]
    held_out = write_ship_bag(tmp_path / 'held_out', seed=99)
    common = ['--bag', tmp_path / 'fleet', '-d', 10, '-p', 10, '--hyperparameters',
              json.dumps(TINY), '--quick', '--seed', 1]
    one = run_train([*common, '--out', tmp_path / 'one.pt'])
    assert one.returncode == 0, one.stderr[-3000:]
    two = run_train([*common, '--out', tmp_path / 'two.pt'], processes=2)
    assert two.returncode == 0, two.stderr[-3000:]
    assert 'engine: 2 process(es) on cpu' in two.stdout
    one_module, one_meta = artifact.load(tmp_path / 'one.pt')
    two_module, two_meta = artifact.load(tmp_path / 'two.pt')
    run = two_meta['training']['distributed']
    assert run['world_size'] == 2 and run['backend'] == 'gloo' and run['device'] == 'cpu'
    assert run['global_batch'] == 2 * run['batch_size_per_process'] == 100
    assert one_meta['training']['distributed']['world_size'] == 1
    seen = two_meta['training']['data_seen']
    assert seen['sources'] == 3 and [s['path'] for s in seen['by_source']] == list(map(str, bags))
    # Both ranks saw disjoint contiguous shards that together are every fit window once.
    covered = {}
    for rank, shards in enumerate(run['shards_epoch_1']):
        for shard in shards:
            low, high = shard['fit_windows']
            assert shard['count'] == high - low + 1
            for other_rank, (a, b) in covered.get(shard['segment'], []):
                assert high < a or low > b, (rank, other_rank, shard)
            covered.setdefault(shard['segment'], []).append((rank, (low, high)))
    assert sum(run['fit_windows_seen_epoch_1']) == seen['windows']['fit']
    assert all(len(s) for s in run['shards_epoch_1'])
    # The first pass is the same for any number of processes: scaler and ARX statistics.
    assert two_meta['normalisation'] == one_meta['normalisation']
    assert two_meta['training']['highway_arx'] == one_meta['training']['highway_arx']
    # Held-out data: two processes forecast as well as one (and far better than persistence).
    rmse_one = held_out_rmse(one_module, held_out, 10, 10)
    rmse_two = held_out_rmse(two_module, held_out, 10, 10)
    assert rmse_two <= 1.05 * rmse_one + 1e-3, (rmse_one, rmse_two)
    persistence = np.mean(two_meta['baseline_test_rmse_deg_per_step_by_heading']['persistence']
                          ['ship_0#0'])
    assert rmse_two < 0.5 * persistence
    # Both artifacts carry the interval calibration on the whole validation slice: under
    # torchrun rank 0 fits it on every rank's residuals, the quantiles of |y - forecast| there.
    series = [s for bag in bags for s in segments_from_bag(bag, 0.1, list(CHANNELS))]
    splits = recipe.make_splits(series, CHANNELS, 10, 10, recipe.Protocol(
        **two_meta['training']['protocol']))
    n = len(splits.validation.x)
    assert n == seen['windows']['validation']
    for module, meta in ((one_module, one_meta), (two_module, two_meta)):
        calibration = meta['intervals']
        assert check_intervals(calibration, 10) is None
        assert calibration['n_calibration_windows'] == n
        assert calibration['scale'] == 'none'
        forecast = recipe.predict(module, splits.validation.x)
        scores = np.sort(np.abs(splits.validation.y - forecast), axis=0)
        for level, q in calibration['levels'].items():
            np.testing.assert_allclose(q, scores[math.ceil((n + 1) * float(level)) - 1],
                                       rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize('argv,code,crash', [
    (['--bag', 'b', '--out', 'x.pt', '--batch-size', '0'], 2, False),  # a one-line error
    (['--help'], 0, False),  # argparse's own exit
    (['--bag', 'b', '--out', 'x.pt'], 1, True),  # an unexpected exception: a traceback
])
def test_a_torchrun_worker_ends_without_the_interpreter_teardown(tmp_path, argv, code, crash):
    # Gloo's threads can abort the teardown (distributed.leave): a worker must exit before it, with
    # the tool's own status and its output flushed, on every path out of main().
    script = ('import atexit, sys\n'
              'atexit.register(lambda: print("TEARDOWN", file=sys.stderr))\n'
              'from roll_forecaster import train\n'
              'def crash(argv):\n'
              '    raise RuntimeError("boom")\n'
              f'train.run = crash if {crash} else train.run\n'
              f'train.main({argv!r})\n'
              'print("RETURNED", file=sys.stderr)\n')
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get('PYTHONPATH')]))
    env = dict(os.environ, RANK='0', WORLD_SIZE='1', LOCAL_RANK='0', PYTHONPATH=path)
    result = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                            timeout=120, env=env, cwd=tmp_path)
    assert result.returncode == code, result.stderr[-2000:]
    assert 'TEARDOWN' not in result.stderr and 'RETURNED' not in result.stderr
    if code == 0:
        assert 'usage' in result.stdout
    elif crash:
        assert 'RuntimeError: boom' in result.stderr and 'Traceback' in result.stderr
    else:
        assert result.stderr.strip().count('\n') == 0 and 'error: --batch-size' in result.stderr
    del env['RANK']  # outside torchrun, main() returns (or raises) and the teardown runs
    plain = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                           timeout=120, env=env, cwd=tmp_path)
    assert 'TEARDOWN' in plain.stderr, plain.stderr[-2000:]


def test_a_cuda_request_without_cuda_is_one_line(tmp_path):
    if torch.cuda.is_available():
        pytest.skip('this machine has CUDA')
    bag = write_ship_bag(tmp_path / 'ship', seed=1, n=300)
    result = run_train(['--bag', bag, '--device', 'cuda', '--out', tmp_path / 'x.pt'])
    assert result.returncode == 2
    assert result.stderr.strip().count('\n') == 0 and 'no CUDA device' in result.stderr


def test_the_fleet_preset_varies_and_labels_every_ship():
    args = argparse.Namespace(ships=6, hours=0.5, seed=1, speed=scenarios.DEFAULTS['speed'],
                              dt=0.01, imu_rate=100.0, gauge_rate=20.0)
    fleet_runs = scenarios.fleet_scenarios(args, sensors.SEA_SENSORS)
    assert [s['name'] for s in fleet_runs] == [f'ship_{k:03d}' for k in range(6)]
    for key, (low, high) in scenarios.FLEET_RANGES.items():
        values = [s[key] for s in fleet_runs]
        assert all(low <= v <= high for v in values) and len(set(values)) == 6
    assert len({s['seed'] for s in fleet_runs}) == 6
    assert all(s['duration'] == 1800.0 and s['fleet_ship'] == s['name'] for s in fleet_runs)
    bigger = scenarios.fleet_scenarios(argparse.Namespace(**dict(vars(args), ships=8)),
                                       sensors.SEA_SENSORS)
    for small, large in zip(fleet_runs, bigger):  # ship k is the same ship in a larger fleet
        assert {k: v for k, v in small.items() if k != 'fleet_size'} == \
            {k: v for k, v in large.items() if k != 'fleet_size'}


def test_simulate_fleet_writes_labelled_bags_in_parallel(tmp_path):
    result = subprocess.run(
        [sys.executable, '-m', 'roll_forecaster.simulate', '--preset', 'fleet', '--ships', '2',
         '--hours', '0.002', '--jobs', '2', '--quiet', '--out', str(tmp_path)],
        capture_output=True, text=True, timeout=120, env=os.environ.copy())
    assert result.returncode == 0, result.stderr
    for k in range(2):
        recording = bagio.read_bag(tmp_path / f'ship_{k:03d}')
        assert recording.scenario['fleet_ship'] == f'ship_{k:03d}'
        assert {'kg', 'heading_deg', 'hs', 'tp', 'seed'} <= set(recording.scenario)
    index = json.loads((tmp_path / 'scenarios.json').read_text())
    assert [s['fleet_index'] for s in index] == [0, 1]


def test_the_benchmark_report_has_the_fleet_section():
    row = {'processes': 1, 'device': 'cpu', 'batch_per_process': 50, 'global_batch': 50,
           'learning_rate': 1e-3, 'windows_per_s': 5000.0}
    results = {'fleet_train': {
        'fleet': {'command': 'simulate --preset fleet', 'ships': 100, 'hours': 0.05,
                  'wall_s': 334.0, 'jobs': 2},
        'throughput_bags': 10, 'epochs': 3, 'fleet_year_windows': FLEET_YEAR_WINDOWS,
        'throughput': [row, dict(row, processes=2, global_batch=100, windows_per_s=8000.0)],
        'independent': [{'processes': 2, 'batch_per_process': 50, 'windows_per_s': 9000.0}],
        'gpu': 'none: no CUDA device',
        'memory_rss': [{'bags': 10, 'engine': 'stream', 'peak_rss_mb': 370.0, 'wall_s': 10,
                        'windows': {'fit': 1, 'validation': 1, 'test': 1}},
                       {'bags': 100, 'engine': 'stream', 'peak_rss_mb': 373.7, 'wall_s': 80,
                        'windows': {'fit': 10, 'validation': 10, 'test': 10}}]}}
    text = '\n'.join(fleet_section(results))
    assert '| 2 (torchrun, DDP) | cpu | 50 (100) |' in text and '| 1.60 | 0.80 |' in text
    assert "the machine's ceiling" in text and '37 days' in text
    assert 'from 10 to 100 bags: +1.0 %' in text and 'none: no CUDA device' in text
