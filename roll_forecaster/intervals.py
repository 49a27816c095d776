"""
Calibrated forecast intervals for a model file: calibrate, then check coverage on fresh runs.

``calibrate`` runs the model over held-out calibration runs (``simulate --preset intervals``:
noisy runs with seeds of their own, never trained on) and writes split-conformal per-step
quantiles into the file's ``meta.json`` (key ``intervals``); the scripted module is not touched.
The score is normalised by the window's roll RMS when the residuals clearly grow with it
(Spearman rank correlation above ``NORMALISE_ABOVE`` on the calibration windows), else plain:
``conformal.fit``, the rule ``train`` also applies to its validation slice when it writes a
model, so a file from ``train`` is already calibrated and ``calibrate`` replaces that.
``check`` measures per heading and per step the empirical coverage and mean width on check runs
with further fresh seeds, and writes ``docs/intervals.md``, ``docs/intervals.json`` and a figure.
The calibration set is a separate recording rather than the validation slice of the training
runs because a narrow-banded roll needs long records for stable tail quantiles: 20 % of 80 % of
a 20-minute run is about three minutes per heading.

This module is the command line only: the calibration is ``training.calibration``, the check
and its report ``evaluation.interval_report``.
"""

import pathlib
import sys

from roll_forecaster import cli
from roll_forecaster.evaluation import interval_report
from roll_forecaster.training import calibration

REPO = calibration.REPO


@cli.run_main
def main(argv=None):
    """Calibrate model files, or check their interval coverage on fresh runs."""
    parser = cli.parser(__doc__.strip().splitlines()[0], prog='intervals')
    commands = parser.add_subparsers(dest='command', required=True)
    calibrate_parser = commands.add_parser('calibrate', help='write meta intervals into models')
    calibrate_parser.add_argument('models', nargs='+')
    calibrate_parser.add_argument('--data', nargs='+', default=[
        str(p) for p in sorted((REPO / 'datasets' / 'intervals').glob('calib_*.npz'))],
        help='calibration series (default: datasets/intervals/calib_*.npz)')
    check_parser = commands.add_parser('check', help='coverage on fresh-seed runs')
    check_parser.add_argument('--models', nargs='+', default=[
        str(p) for p in sorted((REPO / 'models').glob('*.pt'))])
    check_parser.add_argument('--check', nargs='+', default=[
        str(p) for p in sorted((REPO / 'datasets' / 'intervals').glob('check_*.npz'))],
        help='check series (default: datasets/intervals/check_*.npz)')
    check_parser.add_argument('--out', default=str(REPO / 'docs'))
    args = parser.parse_args(argv)
    if args.command == 'calibrate':
        for path in args.models:
            intervals = calibration.calibrate_file(path, args.data)
            print(f"{path}: scale {intervals['scale']}, "
                  f"{intervals['n_calibration_windows']} calibration windows, 90 % half-width "
                  f"step 1 / p: {intervals['levels']['0.9'][0]:.4g} / "
                  f"{intervals['levels']['0.9'][-1]:.4g}")
        return 0
    if not args.check:
        raise cli.UserError('no check series (run simulate --preset intervals)')
    sections, worst = interval_report.check(args.models, args.check, args.out)
    print('\n'.join(sections))
    for path, error in worst.items():
        print(f'{pathlib.Path(path).name}: worst per-step coverage error {100 * error:.1f} points')
    return 0


if __name__ == '__main__':
    sys.exit(main())
