"""
Split-conformal forecast intervals per horizon step.

Scores are absolute residuals on a calibration set the model never trained on, optionally divided
by a scale that tracks how hard the window is (normalised conformal). The per-step quantile with
the finite-sample correction ceil((n + 1) * level) / n gives marginal coverage >= level for
exchangeable data. The node and ``evaluate`` share these functions, so the published bounds are
the offline ones.
"""
import math

import numpy as np

SCALES = ('none', 'roll_rms')
DEFAULT_LEVELS = (0.5, 0.9, 0.95)


def window_scale(roll_windows, kind, floor):
    """
    Return the per-window scale sigma(x) for the normalised scores.

    ``roll_windows`` is [n, d] roll in rad; ``roll_rms`` is floor + the RMS roll over the window
    (larger motions -> larger errors), ``none`` is 1.
    """
    roll_windows = np.asarray(roll_windows, dtype=np.float64)
    if kind == 'none':
        return np.ones(roll_windows.shape[0])
    if kind == 'roll_rms':
        return floor + np.sqrt(np.mean(roll_windows ** 2, axis=1))
    raise ValueError(f'unknown interval scale {kind!r}; choose from {SCALES}')


def calibrate(residuals, scale, levels=DEFAULT_LEVELS):
    """
    Fit the per-step quantiles of |residual| / scale.

    ``residuals`` is [n, p] (actual - forecast), ``scale`` [n]. Returns {level: [p] quantiles}.
    """
    residuals = np.asarray(residuals, dtype=np.float64)
    scores = np.abs(residuals) / np.asarray(scale, dtype=np.float64)[:, None]
    n = scores.shape[0]
    quantiles = {}
    for level in levels:
        if not 0.0 < level < 1.0:
            raise ValueError(f'coverage level {level} is not in (0, 1)')
        rank = math.ceil((n + 1) * level)
        if rank > n:
            raise ValueError(f'{n} calibration windows are too few for level {level}')
        quantiles[float(level)] = np.sort(scores, axis=0)[rank - 1].tolist()
    return quantiles


def to_meta(quantiles, kind, floor, n_windows, source):
    """Describe a calibration for the model's meta.json."""
    return {'method': 'split_conformal', 'scale': kind, 'scale_floor_rad': floor,
            'levels': {f'{level:g}': q for level, q in quantiles.items()},
            'n_calibration_windows': int(n_windows), 'calibration_data': source}


def bounds(forecast, roll_windows, intervals_meta, level):
    """
    Return (lower, upper), each [n, p] in rad, for forecasts [n, p] and their roll windows [n, d].

    Raises KeyError naming the available levels when ``level`` was not calibrated.
    """
    key = f'{level:g}'
    if key not in intervals_meta['levels']:
        raise KeyError(f"level {level} not calibrated; have {sorted(intervals_meta['levels'])}")
    q = np.asarray(intervals_meta['levels'][key])
    sigma = window_scale(roll_windows, intervals_meta['scale'], intervals_meta['scale_floor_rad'])
    half = sigma[:, None] * q[None, :]
    forecast = np.asarray(forecast, dtype=np.float64)
    return forecast - half, forecast + half


def coverage(actual, lower, upper):
    """Return per-step empirical coverage [p] and mean width [p]."""
    inside = (actual >= lower) & (actual <= upper)
    return inside.mean(axis=0), (upper - lower).mean(axis=0)
