"""
The highway's least squares, streamed: an ARX from R factors of a TSQR, never normal equations.

Per segment, the R factor of the weighted, normalised augmented design ``[X, 1, Y]`` (float64,
chunk by chunk) is computed by one rank and the factors are folded in the global segment order
(gathered in rounds of one per rank), so the result is bit for bit the same for any number of
processes. The fit slice's R gives every ridge candidate by ``lstsq`` on
``[R11; sqrt(ridge n) I]`` (the in-memory design compressed to its R: the same solution, cutoff
``rcond`` taken at the in-memory row count); the validation slice's R gives its loss
``|R11 W - R12|^2 + |R22|^2`` without cancellation. ``select_arx`` applies the protocol's
ridge choice (``recipe.choose_ridge``), ``baseline_arx`` is the plain least squares that every
score stands beside.
"""

import time

import numpy as np
from roll_forecaster.forecast.baselines import ARX
from roll_forecaster.training import recipe
from roll_forecaster.training.layout import CHUNK
from roll_forecaster.training.sources import ordered_map


def _r_update(r, block):
    """Return the R factor of ``[r; block]`` (TSQR step)."""
    return np.linalg.qr(np.vstack([r, block]), mode='r')


def _normalised_design(plan, x, y):
    scaler = plan.scaler
    design = scaler.inputs(x).reshape(len(x), -1)
    return np.hstack([design, np.ones((len(x), 1)), scaler.roll(y)])


def arx_accumulators(plan):
    """Names of the R factors the ARX needs: weighted fit/validation, unweighted if balanced."""
    names = ['fit', 'validation']
    if plan.protocol.balance:
        names += ['fit_unweighted', 'validation_unweighted']
    return names


def segment_r(plan, segment):
    """Per-segment R factors of the augmented normalised design (weights folded in)."""
    size = plan.layout.d * len(plan.layout.inputs) + 1 + plan.layout.p
    out = {}
    for name in arx_accumulators(plan):
        part = name.split('_')[0]
        weight = 1.0 if name.endswith('unweighted') else getattr(segment, f'{part}_weight')
        r = np.zeros((size, size))
        count = segment.windows[part][2]
        for a in range(0, count, CHUNK):
            x, y = plan.layout.read(segment, part, a, min(count, a + CHUNK))
            block = _normalised_design(plan, x, y)
            if weight != 1.0:
                block *= np.sqrt(weight)
            r = _r_update(r, block)
        out[name] = r
    return out


def accumulate_arx(context, plan, workers=0):
    """
    Fold the per-segment R factors in catalogue order (same bits for any world size).

    Segment g is computed by rank g mod world size; each round gathers one per rank.
    """
    started = time.perf_counter()
    names = arx_accumulators(plan)
    size = plan.layout.d * len(plan.layout.inputs) + 1 + plan.layout.p
    total = {name: np.zeros((size, size)) for name in names}
    world, rank = context.world_size, context.rank
    mine = [s for s in plan.segments if s.index % world == rank]
    stream = ordered_map(lambda s: segment_r(plan, s), mine, workers)
    for round_start in range(0, len(plan.segments), world):
        if round_start + rank < len(plan.segments):
            stats = next(stream)
            flat = np.concatenate([stats[name].ravel() for name in names])
        else:
            flat = np.zeros(len(names) * size * size)
        for j, other in enumerate(context.gather_arrays(flat)):
            if round_start + j >= len(plan.segments):
                continue
            for k, name in enumerate(names):
                r = other[k * size * size:(k + 1) * size * size].reshape(size, size)
                total[name] = _r_update(total[name], r)
    plan.arx = total
    plan.timing['arx_statistics_s'] = time.perf_counter() - started
    return total


def _solve(r, count, ridge, k):
    r11, r12 = r[:k, :k], r[:k, k:]
    rows = count
    if ridge > 0:
        penalty = np.sqrt(ridge * count) * np.eye(k)[:-1]
        r11 = np.vstack([r11, penalty])
        r12 = np.vstack([r12, np.zeros((k - 1, r12.shape[1]))])
        rows += k - 1
    rcond = np.finfo(np.float64).eps * max(rows, k)
    solution, *_ = np.linalg.lstsq(r11, r12, rcond=rcond)
    return solution


def _squared_errors(r, solution, k):
    """Per-column sum of squared errors of ``design @ solution`` against the targets."""
    inside = r[:k, :k] @ solution - r[:k, k:]
    return np.sum(inside ** 2, axis=0) + np.sum(r[k:, k:] ** 2, axis=0)


def _arx_of(solution, ridge=0.0):
    arx = ARX(ridge=ridge)
    arx.coef, arx.intercept = solution[:-1], solution[-1]
    return arx


def select_arx(plan, ridges=recipe.HIGHWAY_RIDGES):
    """
    Return (ARX in normalised units, report) as ``recipe.select_arx`` does, from the R factors.

    Each candidate is ``lstsq`` of the fit slice's R factor with the ridge rows below it; the
    validation loss (weighted, normalised) and RMSE (deg, unweighted) come from the validation
    slice's R factor. Ties go to the smaller ridge.
    """
    k = plan.layout.d * len(plan.layout.inputs) + 1
    n_fit, n_val, p = plan.counts['fit'], plan.counts['validation'], plan.layout.p
    unweighted = 'validation_unweighted' if plan.protocol.balance else 'validation'

    def candidates():
        for ridge in ridges:
            solution = _solve(plan.arx['fit'], n_fit, ridge, k)
            loss = float(np.sum(_squared_errors(plan.arx['validation'], solution, k))
                         / (n_val * p))
            per_step = _squared_errors(plan.arx[unweighted], solution, k) / n_val
            rmse = np.degrees(np.sqrt(per_step) * plan.scaler.roll_range)
            yield ridge, _arx_of(solution, ridge), loss, float(np.mean(rmse))
    return recipe.choose_ridge(
        candidates(), method='streaming QR (TSQR) of the normalised design, lstsq on its R factor')


def baseline_arx(plan):
    """Plain least-squares ARX of the unweighted fit windows (normalised units)."""
    name = 'fit_unweighted' if plan.protocol.balance else 'fit'
    k = plan.layout.d * len(plan.layout.inputs) + 1
    return _arx_of(_solve(plan.arx[name], plan.counts['fit'], 0.0, k))
