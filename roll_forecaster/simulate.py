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

Its sea can change partway (``roll_forecaster/sim/change.py``): the ship turns at a realistic
rate, the sea builds or eases (Hs and Tp ramp). E.g. 300 s in beam seas, then a turn to 150 deg
at 3 deg/s (model scale) starting at 150 s, noisy, IMU only at 10.8 Hz::

    python -m roll_forecaster.simulate --heading 90 --duration 300 --noise sea \
        --change-at 150 --change-heading 150 --imu-rate 10.8 --jitter 0.08 --imu-only \
        --out out/sim --name turn_090_150

This module is the command line only: what each preset runs is ``sim.scenarios``, running and
writing them ``sim.batch``, the validation report ``sim.validation_report``.
"""

import os
import pathlib
import sys

import numpy as np

from roll_forecaster.cli import parser as make_parser, run_main, UserError
from roll_forecaster.sim import batch, change, scenarios, timing
from roll_forecaster.sim.ship import KCS_MODEL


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
    p.add_argument('--spread-first-seed', type=int, default=100,
                   help='validation: the first of those seeds (fresh seeds: one nobody tuned to)')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    timing.add_arguments(p)
    change.add_arguments(p)
    return p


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
    args.change = change.from_args(args)
    if args.change is not None and (args.validate or args.figures or args.report):
        raise UserError('--change-at: the validation report is for a steady sea (run it '
                        'without the change)')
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


@run_main
def main(argv=None):
    """Entry point of ``simulate``."""
    args = parse_args(argv)
    done = batch.run_preset(args) if args.out is not None else []
    if args.validate or args.figures or args.report:
        from roll_forecaster.sim import validation_report
        validation_report.main_report(done, figures=args.figures, report=args.report, kg=args.kg,
                                      quiet=args.quiet, n_spread_seeds=max(0, args.spread_seeds),
                                      first_spread_seed=args.spread_first_seed)
    return 0


if __name__ == '__main__':
    sys.exit(main())
