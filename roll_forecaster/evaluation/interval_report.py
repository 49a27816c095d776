"""
Interval coverage reports: docs/intervals.md, intervals.json, figures, results.md's section.

This module owns the coverage goal (``COVERAGE_GOAL``), the check of calibrated model files on
check runs with fresh seeds (``check``: per heading, level and step, written as intervals.json,
intervals.md and one figure per model), its markdown (``markdown``) and figure (``plot``), and
the section of results.md read back from intervals.json (``results_section``). The calibration
and the coverage numbers are ``training.calibration``'s.
"""

import json
import pathlib

import numpy as np
from roll_forecaster import cli
from roll_forecaster.data import dataset
from roll_forecaster.forecast import conformal
from roll_forecaster.forecast.conformal import NORMALISE_ABOVE
from roll_forecaster.training import artifact, calibration, recipe
from roll_forecaster.training.calibration import roll_windows

COVERAGE_GOAL = 0.03  # |empirical - nominal| per heading and step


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
        forecast = recipe.predict(module, x[origins])
        lower, upper = conformal.bounds(forecast, roll_windows(x[origins], meta),
                                        meta['intervals'], float(level))
        for i, (axis, origin) in enumerate(zip(row, origins)):
            past = np.arange(-d + 1, 1) * dt
            ahead = np.arange(1, p + 1) * dt
            axis.plot(past, np.degrees(roll_windows(x[origin:origin + 1], meta)[0]), 'k', lw=1)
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


def check(models, check_runs, out):
    """
    Check the calibrated model files on the check series; write intervals.json, .md, figures.

    Returns (the markdown section of each model, {model path: worst per-step coverage error}).
    A model without ``intervals`` in its meta is refused (UserError).
    """
    out = pathlib.Path(out)
    (out / 'figures').mkdir(parents=True, exist_ok=True)
    report = {'check_data': [calibration.relative(p) for p in check_runs], 'models': {}}
    sections, worst = [], {}
    for path in models:
        module, meta = artifact.load(path)
        if 'intervals' not in meta:
            raise cli.UserError(f'{path}: not calibrated (run intervals calibrate first)')
        runs = calibration.runs_by_heading(calibration.matching_runs(meta, check_runs))
        table = calibration.coverage_table(module, meta, runs)
        text, worst[path] = markdown(path, meta, table)
        figure = out / 'figures' / f'res_intervals_{pathlib.Path(path).stem}.png'
        plot(figure, module, meta, runs)
        sections.append(text + f'\nFigure: `figures/{figure.name}`.\n')
        report['models'][pathlib.Path(path).name] = {
            'intervals': meta['intervals'], 'coverage': table, 'worst_coverage_error': worst[path]}
    (out / 'intervals.json').write_text(json.dumps(report, indent=1))
    (out / 'intervals.md').write_text('# Calibrated forecast intervals\n\n' + '\n'.join(sections))
    return sections, worst
