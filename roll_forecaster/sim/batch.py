"""
Run a batch of scenarios for ``simulate`` and write what each leaves behind.

``run_preset`` makes the scenarios of a preset (or the one of the options), simulates them in
this process (``produce``, with a progress bar) or over processes (``produce_parallel``, the fleet)
and writes, per scenario, its series on the model grid (``NAME.npz``), optionally its noise-free
truth (``truth/NAME.npz``) and its bag (``NAME/``), then the index of every scenario written
(``scenarios.json``). It prints one summary line per run and a total.
"""

from concurrent.futures import ProcessPoolExecutor
import json
import multiprocessing
import pathlib
import shutil
import sys
import tempfile
import time

import numpy as np

from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.sim import scenarios, timing


def check_out(out):
    """
    Create the output directory and check it is writable (else UserError); return its path.

    The probe is a file of a name of its own, so runs started at once into one directory do not
    remove each other's.
    """
    out = pathlib.Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out, prefix='.simulate_write_test'):
            pass
    except OSError as error:
        raise UserError(f'{out}: output directory is not writable ({error.strerror})') from None
    return out


def write_outputs(out, scenario, run, bag, truth_dir=None):
    """Write one run: its series (``NAME.npz``), truth into ``truth_dir``, bag if ``bag``."""
    from roll_forecaster.data import bagio, dataset

    name = scenario['name']
    t, values = scenarios.to_grid(run, scenario['duration'], sensor=True)
    stored = {key: value for key, value in scenario.items() if key != 'noise_si'}
    dataset.save_series(out / f'{name}.npz', dataset.Series(
        time=t, values=values, channels=CHANNELS, dt=scenarios.GRID_DT, scenario=stored))
    if truth_dir is not None:
        truth_dir.mkdir(parents=True, exist_ok=True)
        t, values = scenarios.to_grid(run, scenario['duration'], sensor=False)
        clean = dict(stored, truth_of=f'{name}.npz', noise='none (truth)')
        dataset.save_series(truth_dir / f'{name}.npz', dataset.Series(
            time=t, values=values, channels=CHANNELS, dt=scenarios.GRID_DT, scenario=clean))
    if bag:
        path = out / name
        if path.exists():
            if not (path / 'metadata.yaml').is_file():
                raise UserError(f'{path} exists and is not a bag; not overwriting')
            shutil.rmtree(path)
        imu_t, roll, pitch, gauges, options = scenarios.bag_streams(scenario, run)
        bagio.write_bag(path, imu_t, roll, pitch, gauges, stored, **options)


def summary(scenario, run):
    """One line on a run: heading, roll range and std, wall time, simulation speed."""
    roll = np.rad2deg(run['roll'])
    sim = scenario['duration'] + 30.0
    return (f"{scenario['name']}: heading {scenario['heading_deg']:g} deg, "
            f'roll [{roll.min():.1f}, {roll.max():.1f}] deg'
            f" (std {roll.std():.2f}), {run['wall_seconds']:.1f} s wall, "
            f'{sim / max(run["wall_seconds"], 1e-9):.0f} simulated s per wall s' +
            (f"; {timing.describe(scenario['hardware'])}" if 'hardware' in scenario else ''))


def _progress_bar(desc, enabled):
    if not enabled:
        return None, None
    from tqdm import tqdm
    bar = tqdm(total=100, desc=desc, unit='%', file=sys.stderr, leave=False, disable=None,
               bar_format='{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}')

    def update(fraction):
        bar.n = int(100 * fraction)
        bar.refresh()
    return bar, update


def produce(out, runs, bags, truth=False, quiet=False):
    """Simulate and write every scenario; returns [(scenario, run)]."""
    done = []
    for scenario in runs:
        bar, update = _progress_bar(scenario['name'], not quiet)
        try:
            run = scenarios.run_scenario(scenario, progress=update)
        except FloatingPointError as error:
            raise UserError(f"{scenario['name']}: {error}") from None
        finally:
            if bar is not None:
                bar.close()
        write_outputs(out, scenario, run, bags, truth_dir=(out / 'truth') if truth else None)
        if not quiet:
            print(summary(scenario, run), flush=True)
        done.append((scenario, run))
    return done


def _produce_one(out, scenario, bags):
    """Simulate and write one scenario (a worker of ``produce_parallel``); return its summary."""
    try:
        run = scenarios.run_scenario(scenario)
    except FloatingPointError as error:
        raise UserError(f"{scenario['name']}: {error}") from None
    write_outputs(out, scenario, run, bags)
    return summary(scenario, run)


def produce_parallel(out, runs, bags, jobs, quiet=False):
    """Simulate the scenarios over ``jobs`` processes; returns [(scenario, None)] in order."""
    jobs = max(1, min(jobs, len(runs)))
    done = []
    bar = None
    if not quiet:
        from tqdm import tqdm
        bar = tqdm(total=len(runs), desc=f'fleet ({jobs} processes)', unit='ship',
                   file=sys.stderr, leave=False, disable=None)
    context = multiprocessing.get_context('fork')
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        futures = [pool.submit(_produce_one, out, scenario, bags) for scenario in runs]
        for scenario, future in zip(runs, futures):
            line = future.result()
            if bar is not None:
                bar.update(1)
                bar.write(line)
            done.append((scenario, None))
    if bar is not None:
        bar.close()
    return done


def run_preset(args):
    """
    Simulate ``args.preset`` (or the scenario of the options) into ``args.out``.

    ``args`` from ``simulate.parse_args``. Prints the total unless ``args.quiet``, writes
    ``scenarios.json``; returns [(scenario, run or None)].
    """
    from roll_forecaster.sim import sensors

    started = time.time()
    out = check_out(args.out)
    if args.preset == 'paper':
        runs = scenarios.paper_scenarios(args)
        done = produce(out, runs, bags=not args.no_bags, quiet=args.quiet)
    elif args.preset == 'benchmark':
        noise = scenarios.noise_from_args(args, sensors.SEA_SENSORS)
        runs = scenarios.benchmark_scenarios(args, noise)
        done = produce(out, runs, bags=args.bags and not args.no_bags, truth=True,
                       quiet=args.quiet)
    elif args.preset == 'intervals':
        runs = scenarios.interval_scenarios(
            args, scenarios.noise_from_args(args, sensors.SEA_SENSORS))
        done = produce(out, runs, bags=args.bags and not args.no_bags, quiet=args.quiet)
    elif args.preset == 'fleet':
        runs = scenarios.fleet_scenarios(
            args, scenarios.noise_from_args(args, sensors.SEA_SENSORS))
        done = produce_parallel(out, runs, bags=not args.no_bags, jobs=args.jobs,
                                quiet=args.quiet)
    else:
        scenario = scenarios.single_scenario(args)
        noisy = not sensors.NoiseModel(**scenario['noise_si']).is_zero
        done = produce(out, [scenario], bags=not args.no_bags, truth=noisy, quiet=args.quiet)
    if not args.quiet:
        total_sim = sum(s['duration'] + 30.0 for s, _ in done)
        print(f'simulate: {len(done)} run(s) in {time.time() - started:.1f} s wall '
              f'({total_sim / max(time.time() - started, 1e-9):.0f} simulated s per wall s, '
              f'30 s warm-up per run included) -> {out}')
    index = [{k: v for k, v in s.items() if k != 'noise_si'} for s, _ in done]
    (out / 'scenarios.json').write_text(json.dumps(index, indent=1) + '\n')
    return done
