"""
Calibrated forecast intervals of model files, and their coverage on series files.

This module owns the windows of series files that calibrate or check a model (``windows``,
pooled; ``runs_by_heading``, grouped), the calibration of a model file (``calibrate_file``: the
split-conformal rule ``conformal.fit`` on the model's residuals, written into its meta.json key
``intervals``; the scripted module is not touched), which runs a per-heading model takes
(``matching_runs``) and the coverage and mean width per level and step (``coverage_table``).
``intervals calibrate`` and ``evaluate studies --models-dir`` call it; the coverage report is
``evaluation.interval_report``.
"""

import pathlib

import numpy as np
from roll_forecaster import cli
from roll_forecaster.data import dataset
from roll_forecaster.forecast import conformal
from roll_forecaster.training import artifact, recipe

REPO = pathlib.Path(__file__).resolve().parents[2]


def roll_windows(x, meta):
    """Return the roll channel [n, d] of the windows x [n, d, C] of a model with ``meta``."""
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
    residuals = y - recipe.predict(module, x)
    rms = conformal.window_scale(roll_windows(x, meta), 'roll_rms', 0.0)
    return conformal.fit(residuals, rms, source, levels)


def calibrate_file(path, data, out=None):
    """
    Calibrate the model file at ``path`` on the series files ``data``; write it back.

    A per-heading model (meta ``heading_deg``) is calibrated on the runs of its heading only.
    """
    module, meta = artifact.load(path)
    data = matching_runs(meta, data)
    x, y = windows(meta, data)
    source = [relative(p) for p in data]
    meta['intervals'] = calibrate(module, meta, x, y, source)
    artifact.resave(module, meta, out or path)
    return meta['intervals']


def relative(path):
    """Name ``path`` relative to the repository where it lies inside it, else absolute."""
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
        runs.setdefault(recipe.series_label(series, pathlib.Path(path).stem), []).append(series)
    return runs


def coverage_table(module, meta, runs):
    """Per run: coverage and mean width per level and step, for the calibrated and both scales."""
    table = {}
    for label, series_list in runs.items():
        pieces = [dataset.sliding_windows(s.select(meta['channels']), s.select(['roll'])[:, 0],
                                          meta['d'], meta['p']) for s in series_list]
        x, y = np.concatenate([x for x, _ in pieces]), np.concatenate([y for _, y in pieces])
        forecast = recipe.predict(module, x)
        roll = roll_windows(x, meta)
        entry = {}
        for level in meta['intervals']['levels']:
            lower, upper = conformal.bounds(forecast, roll, meta['intervals'], float(level))
            covered, width = conformal.coverage(y, lower, upper)
            entry[level] = {'coverage': covered.tolist(), 'width_deg': np.degrees(width).tolist()}
        table[label] = {'windows': int(len(x)), 'runs': len(series_list), 'levels': entry}
    return table
