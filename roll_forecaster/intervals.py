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
"""

import json
import pathlib
import sys

import numpy as np
from roll_forecaster import cli
from roll_forecaster.data import dataset
from roll_forecaster.forecast import artifact, conformal, training

REPO = pathlib.Path(__file__).resolve().parents[1]
NORMALISE_ABOVE = conformal.NORMALISE_ABOVE
FLOOR_FRACTION = conformal.FLOOR_FRACTION
COVERAGE_GOAL = 0.03  # |empirical - nominal| per heading and step


def _roll_windows(x, meta):
    return x[:, :, meta['channels'].index('roll')]


def windows(meta, paths):
    """Return every (x [n, d, C], y [n, p]) window of the series files, pooled."""
    pieces = []
    for path in paths:
        series = dataset.load_series(path)
        pieces.append(dataset.sliding_windows(series.select(meta['channels']),
                                              series.select(['roll'])[:, 0], meta['d'],
                                              meta['p']))
    if not pieces:
        raise cli.UserError('no calibration data files given')
    return np.concatenate([x for x, _ in pieces]), np.concatenate([y for _, y in pieces])


def calibrate(module, meta, x, y, source, levels=conformal.DEFAULT_LEVELS):
    """Fit the interval metadata for ``module`` on calibration windows x [n, d, C], y [n, p]."""
    residuals = y - training.predict(module, x)
    rms = conformal.window_scale(_roll_windows(x, meta), 'roll_rms', 0.0)
    return conformal.fit(residuals, rms, source, levels)


def calibrate_file(path, data, out=None):
    """
    Calibrate the model file at ``path`` on the series files ``data``; write it back.

    A per-heading model (meta ``heading_deg``) is calibrated on the runs of its heading only.
    """
    module, meta = artifact.load(path)
    data = matching_runs(meta, data)
    x, y = windows(meta, data)
    source = [_relative(p) for p in data]
    meta['intervals'] = calibrate(module, meta, x, y, source)
    artifact.resave(module, meta, out or path)
    return meta['intervals']


def _relative(path):
    path = pathlib.Path(path).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def heading_of(path):
    """Heading (deg) in a series file's scenario, or None."""
    scenario = dataset.load_series(path).scenario
    return float(scenario['heading_deg']) if 'heading_deg' in scenario else None


def matching_runs(meta, paths):
    """Select the runs of a per-heading model's own heading (meta heading_deg), else all."""
    if meta.get('heading_deg') is None:
        return list(paths)
    return [p for p in paths if heading_of(p) == float(meta['heading_deg'])]


def runs_by_heading(paths):
    """Group series files by the heading in their scenario: {label: [Series, ...]}."""
    runs = {}
    for path in paths:
        series = dataset.load_series(path)
        runs.setdefault(training.series_label(series, pathlib.Path(path).stem), []).append(series)
    return runs


def coverage_table(module, meta, runs):
    """Per run: coverage and mean width per level and step, for the calibrated and both scales."""
    table = {}
    for label, series_list in runs.items():
        pieces = [dataset.sliding_windows(s.select(meta['channels']), s.select(['roll'])[:, 0],
                                          meta['d'], meta['p']) for s in series_list]
        x, y = np.concatenate([x for x, _ in pieces]), np.concatenate([y for _, y in pieces])
        forecast = training.predict(module, x)
        roll = _roll_windows(x, meta)
        entry = {}
        for level in meta['intervals']['levels']:
            lower, upper = conformal.bounds(forecast, roll, meta['intervals'], float(level))
            covered, width = conformal.coverage(y, lower, upper)
            entry[level] = {'coverage': covered.tolist(), 'width_deg': np.degrees(width).tolist()}
        table[label] = {'windows': int(len(x)), 'runs': len(series_list), 'levels': entry}
    return table


def plot(path, module, meta, runs, level='0.9'):
    """Forecast, interval band and actual roll at four origins per heading (one run each)."""
    from matplotlib import pyplot
    figure, axes = pyplot.subplots(len(runs), 4, figsize=(12, 2.4 * len(runs)), squeeze=False,
                                   sharey='row')
    d, p, dt = meta['d'], meta['p'], meta['dt']
    for row, (label, series_list) in zip(axes, runs.items()):
        series = series_list[0]
        x, y = dataset.sliding_windows(series.select(meta['channels']),
                                       series.select(['roll'])[:, 0], d, p)
        origins = np.linspace(d, len(x) - d, 4).astype(int)
        forecast = training.predict(module, x[origins])
        lower, upper = conformal.bounds(forecast, _roll_windows(x[origins], meta),
                                        meta['intervals'], float(level))
        for i, (axis, origin) in enumerate(zip(row, origins)):
            past = np.arange(-d + 1, 1) * dt
            ahead = np.arange(1, p + 1) * dt
            axis.plot(past, np.degrees(_roll_windows(x[origin:origin + 1], meta)[0]), 'k', lw=1)
            axis.plot(ahead, np.degrees(y[origin]), 'k', lw=1, label='actual roll')
            axis.fill_between(ahead, np.degrees(lower[i]), np.degrees(upper[i]), alpha=0.3,
                              color='tab:blue', label=f'{float(level):.0%} interval')
            axis.plot(ahead, np.degrees(forecast[i]), 'tab:blue', lw=1.5, label='forecast')
            axis.axvline(0.0, color='grey', lw=0.5)
            axis.set_title(f'heading {label} deg, t0 = {series.time[origin + d - 1]:.1f} s',
                           fontsize=8)
        row[0].set_ylabel('roll [deg]')
    for axis in axes[-1]:
        axis.set_xlabel('time from t0 [s]')
    axes[0, 0].legend(fontsize=7, loc='lower left')
    figure.suptitle(f'{pathlib.Path(path).stem}: check runs (fresh seeds)', fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    pyplot.close(figure)


def markdown(model_path, meta, table):
    """Coverage table: worst per-step coverage error and mean width per heading and level."""
    intervals = meta['intervals']
    rho = intervals.get('spearman_abs_residual_vs_roll_rms')
    data = intervals['calibration_data']
    lines = [f'## Forecast intervals (`{pathlib.Path(model_path).name}`)', '',
             'Split conformal per horizon step, calibrated on '
             f"{', '.join(f'`{p}`' for p in ([data] if isinstance(data, str) else data))} "
             f"({intervals['n_calibration_windows']} windows). Score scale: "
             f"**{intervals['scale']}** (Spearman rho of |residual| vs window roll RMS on the "
             f"calibration windows = {'undefined' if rho is None else f'{rho:.2f}'}; "
             f'normalised above {NORMALISE_ABOVE}). Checked on {len(table)} headings of check '
             'runs with fresh seeds, never used for training or calibration; goal: every '
             f'heading and step within ±{100 * COVERAGE_GOAL:.0f} points of nominal.', '',
             '| heading | level | coverage min / mean / max over steps | worst error (points) '
             '| mean width step 1 / p (deg) | goal met |', '| --- | --- | --- | --- | --- | --- |']
    worst = 0.0
    for label, entry in table.items():
        for level, values in entry['levels'].items():
            covered = np.asarray(values['coverage'])
            error = float(np.max(np.abs(covered - float(level))))
            worst = max(worst, error)
            lines.append(
                f'| {label} | {float(level):.0%} | {covered.min():.3f} / {covered.mean():.3f} / '
                f"{covered.max():.3f} | {100 * error:.1f} | {values['width_deg'][0]:.3f} / "
                f"{values['width_deg'][-1]:.3f} | {'yes' if error <= COVERAGE_GOAL else 'no'} |")
    lines += ['', f'Worst per-step coverage error over headings, levels and steps: '
              f'{100 * worst:.1f} points.', '']
    return '\n'.join(lines), worst


def results_section(report_path):
    """Render the coverage table of ``intervals.json`` for docs/results.md ('' if none)."""
    report_path = pathlib.Path(report_path)
    if not report_path.is_file():
        return ''
    report = json.loads(report_path.read_text())
    lines = ['', '## Forecast intervals: coverage on fresh-seed check runs', '',
             'Split conformal per horizon step (`intervals`, details in `intervals.md`). '
             'Per heading: empirical coverage averaged over the steps, and in brackets the worst '
             f'per-step error in points (goal ±{100 * COVERAGE_GOAL:.0f}); the 90 % width at '
             'step 1 and step p.', '',
             '| model | scale | heading | 50 % | 90 % | 95 % | 90 % width step 1 / p (deg) |',
             '| --- | --- | --- | --- | --- | --- | --- |']
    for name, entry in report['models'].items():
        for label, heading in entry['coverage'].items():
            cells = []
            for level in ('0.5', '0.9', '0.95'):
                covered = np.asarray(heading['levels'][level]['coverage'])
                error = 100 * np.max(np.abs(covered - float(level)))
                cells.append(f'{covered.mean():.3f} ({error:.1f})')
            width = heading['levels']['0.9']['width_deg']
            lines.append(f"| `{name}` | {entry['intervals']['scale']} | {label} | "
                         f"{' | '.join(cells)} | {width[0]:.3f} / {width[-1]:.3f} |")
    worst = max(entry['worst_coverage_error'] for entry in report['models'].values())
    lines += ['', f'Worst per-step coverage error over all models: {100 * worst:.1f} points. '
              'A model for all headings is calibrated on all headings pooled, so its coverage is '
              'marginal over them, not per heading (the node cannot tell the heading); a '
              'per-heading model is calibrated on runs of its own heading.', '']
    return '\n'.join(lines)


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
            intervals = calibrate_file(path, args.data)
            print(f"{path}: scale {intervals['scale']}, "
                  f"{intervals['n_calibration_windows']} calibration windows, 90 % half-width "
                  f"step 1 / p: {intervals['levels']['0.9'][0]:.4g} / "
                  f"{intervals['levels']['0.9'][-1]:.4g}")
        return 0
    if not args.check:
        raise cli.UserError('no check series (run simulate --preset intervals)')
    out = pathlib.Path(args.out)
    (out / 'figures').mkdir(parents=True, exist_ok=True)
    report = {'check_data': [_relative(p) for p in args.check], 'models': {}}
    sections, worst = [], {}
    for path in args.models:
        module, meta = artifact.load(path)
        if 'intervals' not in meta:
            raise cli.UserError(f'{path}: not calibrated (run intervals calibrate first)')
        runs = runs_by_heading(matching_runs(meta, args.check))
        table = coverage_table(module, meta, runs)
        text, worst[path] = markdown(path, meta, table)
        figure = out / 'figures' / f'res_intervals_{pathlib.Path(path).stem}.png'
        plot(figure, module, meta, runs)
        sections.append(text + f'\nFigure: `figures/{figure.name}`.\n')
        report['models'][pathlib.Path(path).name] = {
            'intervals': meta['intervals'], 'coverage': table, 'worst_coverage_error': worst[path]}
    (out / 'intervals.json').write_text(json.dumps(report, indent=1))
    (out / 'intervals.md').write_text('# Calibrated forecast intervals\n\n' + '\n'.join(sections))
    print('\n'.join(sections))
    for path, error in worst.items():
        print(f'{pathlib.Path(path).name}: worst per-step coverage error {100 * error:.1f} points')
    return 0


if __name__ == '__main__':
    sys.exit(main())
