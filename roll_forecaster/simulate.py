r"""
Simulate sea-state-7 roll datasets (physics-based seakeeping simulator): bags and series.

This is a physics-based stand-in for the paper's STAR-CCM+ URANS CFD (linear potential flow from
capytaine + Cummins time-domain equations with viscous roll damping and nonlinear, wave-dependent
roll restoring), not CFD. Presets:

- ``--preset paper``: the paper's datasets #1-#3 (headings 150, 120, 90 deg; 80 s each, seeded,
  noise-free like the CFD): ``paper_150.npz`` ... and bags ``paper_150/`` ...
- ``--preset benchmark``: per heading a long noisy run (``bench_150.npz`` ...), a short-crested
  noisy run (``bench_short_150.npz`` ...) and fresh-seed runs (``bench_fresh_150.npz`` ...), plus
  their noise-free truth in ``truth/``. Bags only with ``--bags``.
- ``--preset intervals``: per heading three noisy calibration runs (``calib_150_0.npz`` ...) and
  three noisy check runs (``check_150_0.npz`` ...), 600 s each, with seeds of their own: the data
  on which forecast intervals are calibrated and their coverage checked (``intervals``).
- ``--preset fleet``: ``--ships N`` noisy runs of ``--hours H`` each (``ship_000/`` bags and
  ``ship_000.npz`` ...), loading (KG), heading, Hs, Tp and seed drawn per ship and recorded in
  each bag's scenario; simulated in parallel over ``--jobs`` processes (default: every core).

Without a preset, one scenario from the options (``--name`` sets the file names); its bag can
look like hardware: per-channel rates, sampling-instant jitter, dropouts, gyro noise, channels
left out (options, meaning and examples: ``roll_forecaster/sim/timing.py``). E.g. IMU 10.8 Hz
with 8 % jitter and noise, a 5 Hz bow gauge, two 1 s dropouts, 300 s::

    python -m roll_forecaster.simulate --heading 120 --duration 300 --noise sea \
        --noise-gyro-dps 0.05 --imu-rate 10.8 --jitter 0.08 --channels roll,wave_bow \
        --gauge-rates bow=5 --dropout 100:1 --dropout 200:1 --out out/sim --name hw_120
"""

from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
import json
import multiprocessing
import os
import pathlib
import shutil
import sys
import time

import numpy as np

from roll_forecaster import CHANNELS
from roll_forecaster.cli import parser as make_parser, run_main, UserError
from roll_forecaster.sim import scenarios, timing
from roll_forecaster.sim.ship import KCS_MODEL


def _check_out(out):
    out = pathlib.Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / '.simulate_write_test'
        probe.write_text('')
        probe.unlink()
    except OSError as error:
        raise UserError(f'{out}: output directory is not writable ({error.strerror})') from None
    return out


def _write_outputs(out, scenario, run, bag, truth_dir=None):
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


def _summary(scenario, run):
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
        _write_outputs(out, scenario, run, bags, truth_dir=(out / 'truth') if truth else None)
        if not quiet:
            print(_summary(scenario, run), flush=True)
        done.append((scenario, run))
    return done


def _produce_one(out, scenario, bags):
    """Simulate and write one scenario (a worker of ``produce_parallel``); return its summary."""
    try:
        run = scenarios.run_scenario(scenario)
    except FloatingPointError as error:
        raise UserError(f"{scenario['name']}: {error}") from None
    _write_outputs(out, scenario, run, bags)
    return _summary(scenario, run)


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
            summary = future.result()
            if bar is not None:
                bar.update(1)
                bar.write(summary)
            done.append((scenario, None))
    if bar is not None:
        bar.close()
    return done


def build_parser():
    """Build the command-line interface."""
    p = make_parser(__doc__.strip().splitlines()[0])
    p.add_argument('--out', type=pathlib.Path, help='output directory (created)')
    p.add_argument('--preset', choices=('paper', 'benchmark', 'intervals', 'fleet'),
                   help='a predefined dataset set')
    p.add_argument('--ships', type=int, default=10, help='fleet preset: number of ships (bags)')
    p.add_argument('--hours', type=float, default=1.0, help='fleet preset: hours per ship')
    p.add_argument('--jobs', type=int, default=os.cpu_count() or 1,
                   help='fleet preset: parallel simulation processes')
    p.add_argument('--heading', type=float, default=90.0,
                   help='wave heading, deg (180 head seas, 90 from port; 0..360)')
    p.add_argument('--duration', type=float, default=None,
                   help='record length, s (default 80; benchmark 1200)')
    p.add_argument('--seed', type=int, default=scenarios.DEFAULTS['seed'],
                   help='random phases (and noise) seed')
    p.add_argument('--hs', type=float, default=scenarios.DEFAULTS['hs'],
                   help='significant wave height, m')
    p.add_argument('--tp', type=float, default=scenarios.DEFAULTS['tp'], help='peak period, s')
    p.add_argument('--components', type=int, default=None,
                   help='wave components (default 240, or enough not to repeat within the run)')
    p.add_argument('--speed', type=float, default=scenarios.DEFAULTS['speed'],
                   help='ship speed, m/s')
    p.add_argument('--kg', type=float, default=scenarios.DEFAULTS['kg'],
                   help='centre of gravity above keel, m')
    p.add_argument('--dt', type=float, default=scenarios.DEFAULTS['dt'],
                   help='solver time step, s')
    p.add_argument('--imu-rate', type=float, default=scenarios.DEFAULTS['imu_rate'],
                   help='IMU rate, Hz')
    p.add_argument('--gauge-rate', type=float, default=scenarios.DEFAULTS['gauge_rate'],
                   help='gauge rate, Hz')
    p.add_argument('--noise', choices=('none', 'sea'), default=None,
                   help='sensor noise model (default: none; benchmark: sea)')
    p.add_argument('--noise-roll-deg', type=float, default=None,
                   help='IMU roll white noise std, deg')
    p.add_argument('--noise-roll-bias-deg', type=float, default=None,
                   help='IMU roll Gauss-Markov error std, deg')
    p.add_argument('--noise-gauge-m', type=float, default=None, help='gauge white noise std, m')
    p.add_argument('--noise-gauge-bias-m', type=float, default=None,
                   help='gauge Gauss-Markov error std, m')
    p.add_argument('--short-crested', action='store_true', help='cos-2s directional spreading')
    p.add_argument('--spreading-s', type=float, default=None,
                   help='cos-2s exponent s (default 15)')
    p.add_argument('--name', default=None, help='file name stem of a single scenario')
    p.add_argument('--bags', action='store_true', help='also write bags (benchmark preset)')
    p.add_argument('--no-bags', action='store_true', help='do not write bags')
    p.add_argument('--figures', type=pathlib.Path, default=None,
                   help='write the validation figures (sim_*.png) to this directory')
    p.add_argument('--validate', action='store_true',
                   help='print the validation report (moments, roll decay, dt convergence)')
    p.add_argument('--report', type=pathlib.Path, default=None,
                   help='write the validation report (markdown) to this file')
    p.add_argument('--spread-seeds', type=int, default=10,
                   help='validation: further seeds per heading for the roll-range spread')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    timing.add_arguments(p)
    return p


def _noise_from_args(args, default):
    from roll_forecaster.sim import sensors

    base = {'none': sensors.NO_NOISE, 'sea': sensors.SEA_SENSORS, None: default}[args.noise]
    given = {'roll_white': args.noise_roll_deg, 'roll_markov': args.noise_roll_bias_deg,
             'gauge_white': args.noise_gauge_m, 'gauge_markov': args.noise_gauge_bias_m}
    changes = {key: float(np.deg2rad(value)) if key.startswith('roll') else value
               for key, value in given.items() if value is not None}
    for key, value in changes.items():
        if value < 0:
            raise UserError(f'noise {key} must be >= 0, got {value}')
    return replace(base, **changes)


def _validate_args(args):
    if not (0.0 <= args.heading <= 360.0) or not np.isfinite(args.heading):
        raise UserError(f'--heading {args.heading:g} is outside 0..360 deg')
    for key in ('hs', 'tp', 'dt', 'imu_rate', 'gauge_rate'):
        value = getattr(args, key)
        if not (np.isfinite(value) and value > 0):
            raise UserError(f'--{key.replace("_", "-")} must be a positive number, got {value:g}')
    if args.speed < 0 or not np.isfinite(args.speed):
        raise UserError(f'--speed must be >= 0, got {args.speed:g}')
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
        raise UserError(f'--duration must be positive, got {args.duration:g}')
    if args.components is not None and args.components < 2:
        raise UserError(f'--components must be at least 2, got {args.components}')
    if args.spreading_s is not None and not args.spreading_s > 0:
        raise UserError(f'--spreading-s must be positive, got {args.spreading_s:g}')
    if not 0.05 <= args.kg <= KCS_MODEL.draft + 0.15:
        raise UserError(
            f'--kg {args.kg:g} m is outside the range the hull model supports (0.05..0.49)')
    if args.dt > 0.05:
        raise UserError(f'--dt {args.dt:g} s is too large for RK4 on this model (at most 0.05)')
    args.hardware = timing.from_args(args)
    if args.preset == 'fleet' and not (args.ships >= 1 and args.jobs >= 1 and
                                       np.isfinite(args.hours) and args.hours > 0):
        raise UserError('--preset fleet needs --ships >= 1, --hours > 0 and --jobs >= 1')
    if args.preset == 'fleet' and (args.validate or args.figures or args.report):
        raise UserError('--preset fleet has no validation report (use a single scenario)')
    if args.out is None and (args.preset or not (args.validate or args.figures or args.report)):
        raise UserError('--out DIR is required')


def parse_args(argv=None):
    """Parse and check the command line (a bad value raises UserError, one line)."""
    args = build_parser().parse_args(argv)
    _validate_args(args)
    args.duration_given = args.duration is not None
    return args


def single_scenario(args):
    """Make the scenario of the options without a preset (``args`` from ``parse_args``)."""
    from roll_forecaster.sim import sensors
    noise = _noise_from_args(args, sensors.NO_NOISE)
    duration = args.duration if args.duration_given else scenarios.DEFAULTS['duration']
    spreading = (args.spreading_s or 15.0) if args.short_crested else None
    name = args.name or f'sim_{scenarios.heading_name(args.heading)}_s{args.seed}'
    if any(c in name for c in '/\\') or name.startswith('.'):
        raise UserError(f'--name {name!r} must be a plain file name stem')
    return scenarios.make_scenario(
        name, args.heading, args.seed, duration, noise, args.hs, args.tp, args.speed, args.kg,
        args.components, args.dt, args.imu_rate, args.gauge_rate, spreading,
        hardware=args.hardware)


@run_main
def main(argv=None):
    """Entry point of ``simulate``."""
    args = parse_args(argv)
    from roll_forecaster.sim import sensors

    done = []
    started = time.time()
    if args.out is not None:
        out = _check_out(args.out)
        if args.preset == 'paper':
            runs = scenarios.paper_scenarios(args)
            done = produce(out, runs, bags=not args.no_bags, quiet=args.quiet)
        elif args.preset == 'benchmark':
            noise = _noise_from_args(args, sensors.SEA_SENSORS)
            runs = scenarios.benchmark_scenarios(args, noise)
            done = produce(out, runs, bags=args.bags and not args.no_bags, truth=True,
                           quiet=args.quiet)
        elif args.preset == 'intervals':
            runs = scenarios.interval_scenarios(args, _noise_from_args(args, sensors.SEA_SENSORS))
            done = produce(out, runs, bags=args.bags and not args.no_bags, quiet=args.quiet)
        elif args.preset == 'fleet':
            runs = scenarios.fleet_scenarios(args, _noise_from_args(args, sensors.SEA_SENSORS))
            done = produce_parallel(out, runs, bags=not args.no_bags, jobs=args.jobs,
                                    quiet=args.quiet)
        else:
            scenario = single_scenario(args)
            noisy = not sensors.NoiseModel(**scenario['noise_si']).is_zero
            done = produce(out, [scenario], bags=not args.no_bags, truth=noisy, quiet=args.quiet)
        if not args.quiet:
            total_sim = sum(s['duration'] + 30.0 for s, _ in done)
            print(f'simulate: {len(done)} run(s) in {time.time() - started:.1f} s wall '
                  f'({total_sim / max(time.time() - started, 1e-9):.0f} simulated s per wall s, '
                  f'30 s warm-up per run included) -> {out}')
        index = [{k: v for k, v in s.items() if k != 'noise_si'} for s, _ in done]
        (out / 'scenarios.json').write_text(json.dumps(index, indent=1) + '\n')
    if args.validate or args.figures or args.report:
        from roll_forecaster.sim import validation
        validation.main_report(done, figures=args.figures, report=args.report, kg=args.kg,
                               quiet=args.quiet, n_spread_seeds=max(0, args.spread_seeds))
    return 0


if __name__ == '__main__':
    sys.exit(main())
