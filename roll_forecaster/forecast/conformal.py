"""
Split-conformal forecast intervals per horizon step.

Scores are absolute residuals on a calibration set the model never trained on, optionally divided
by a scale that tracks how hard the window is (normalised conformal). The per-step quantile with
the finite-sample correction ceil((n + 1) * level) / n gives marginal coverage >= level for
exchangeable data. The node and ``evaluate`` share these functions, so the published bounds are
the offline ones.

``fit`` is the whole calibration rule that ``intervals calibrate`` (separate calibration runs)
and ``train`` (its own validation slice) both apply: the score is normalised by the window's roll
RMS when the residuals clearly grow with it (Spearman rank correlation above ``NORMALISE_ABOVE``),
else plain.
"""
import math

import numpy as np

SCALES = ('none', 'roll_rms')
DEFAULT_LEVELS = (0.5, 0.9, 0.95)
NORMALISE_ABOVE = 0.3  # Spearman rho of |residual| vs window roll RMS that calls for scaling
FLOOR_FRACTION = 0.1  # scale floor = this fraction of the median window roll RMS
SMALL_CALIBRATION = 20  # fewer calibration windows than this: the calibration is marked small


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


def rank_of(n, level):
    """Rank (1-based) of the finite-sample conformal quantile: ceil((n + 1) level), may be > n."""
    return math.ceil((n + 1) * level)


def calibrate(residuals, scale, levels=DEFAULT_LEVELS, clip=False):
    """
    Fit the per-step quantiles of |residual| / scale.

    ``residuals`` is [n, p] (actual - forecast), ``scale`` [n]. Returns {level: [p] quantiles}.
    A level whose rank ceil((n + 1) level) exceeds n has no finite conformal quantile: it raises
    ValueError, or with ``clip`` takes the largest score, the most conservative finite value
    (``too_few_for`` names such levels).
    """
    ordered = np.abs(np.asarray(residuals, dtype=np.float64))  # a copy, then in place
    ordered /= np.asarray(scale, dtype=np.float64)[:, None]
    ordered.sort(axis=0)
    n = ordered.shape[0]
    quantiles = {}
    for level in levels:
        if not 0.0 < level < 1.0:
            raise ValueError(f'coverage level {level} is not in (0, 1)')
        rank = rank_of(n, level)
        if rank > n and not (clip and n):
            raise ValueError(f'{n} calibration windows are too few for level {level}')
        quantiles[float(level)] = ordered[min(rank, n) - 1].tolist()
    return quantiles


def too_few_for(n, levels=DEFAULT_LEVELS):
    """Return the levels that n calibration windows cannot estimate (rank above n)."""
    return [float(level) for level in levels if rank_of(n, level) > n]


def choose_scale(residuals, rms):
    """
    Apply the scale rule: return (kind, floor, Spearman rho) for residuals [n, p], roll RMS [n].

    ``roll_rms`` when rho(mean |residual| of a window, its roll RMS) > ``NORMALISE_ABOVE``, with
    the floor ``FLOOR_FRACTION`` x the median roll RMS; else ``none``. rho is None where it is
    undefined (``rms`` None for a model without a roll input, fewer than two windows, a constant
    input): no evidence for scaling, so ``none``.
    """
    if rms is None:
        return 'none', 0.0, None
    from scipy import stats  # here, not at the top: the node imports this module
    rms = np.asarray(rms, dtype=np.float64)
    mean_abs = np.abs(np.asarray(residuals, dtype=np.float64)).mean(axis=1)
    rho = None
    if len(rms) > 1 and np.ptp(rms) > 0 and np.ptp(mean_abs) > 0:
        rho = float(stats.spearmanr(mean_abs, rms).statistic)
    kind = 'roll_rms' if rho is not None and rho > NORMALISE_ABOVE else 'none'
    floor = FLOOR_FRACTION * float(np.median(rms)) if kind == 'roll_rms' else 0.0
    return kind, floor, rho


def scale_from_rms(rms, kind, floor):
    """``window_scale`` from the windows' roll RMS [n] (``window_scale(roll, 'roll_rms', 0)``)."""
    if kind == 'none':
        return np.ones(len(rms))
    if kind == 'roll_rms':
        return floor + np.asarray(rms, dtype=np.float64)
    raise ValueError(f'unknown interval scale {kind!r}; choose from {SCALES}')


def fit(residuals, rms, source, levels=DEFAULT_LEVELS, clip=False):
    """
    Return the ``meta['intervals']`` of residuals [n, p] (actual - forecast), roll RMS [n].

    The scale comes from ``choose_scale``, the quantiles from ``calibrate`` (``clip``: a level
    that n windows cannot estimate takes the largest score and is listed under
    ``levels_at_largest_score``). The entry records ``spearman_abs_residual_vs_roll_rms`` and,
    with ``clip``, ``small_calibration`` (n below ``SMALL_CALIBRATION``).
    """
    residuals = np.asarray(residuals, dtype=np.float64)
    n = len(residuals)
    kind, floor, rho = choose_scale(residuals, rms)
    scale = np.ones(n) if rms is None else scale_from_rms(rms, kind, floor)
    quantiles = calibrate(residuals, scale, levels, clip=clip)
    intervals = to_meta(quantiles, kind, floor, n, source)
    intervals['spearman_abs_residual_vs_roll_rms'] = rho
    if clip:
        intervals['small_calibration'] = n < SMALL_CALIBRATION
        intervals['levels_at_largest_score'] = [f'{level:g}' for level in too_few_for(n, levels)]
    return intervals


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
