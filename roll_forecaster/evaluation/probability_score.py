"""
How good the published probabilities and band are: Brier scores, reliability, sharpness.

``evaluate bag`` and ``evaluate live`` score the forecaster's ``exceedance`` output (per roll limit
L, P(|roll| > L) at each step and P(|roll| <= L at every step of the horizon)) and its band on the
second half of a bag, beside climatology: the frequency of the same event in the first half, a
constant forecast that knows the sea state. The reliability table bins the forecasts by
probability decile and compares each bin's mean probability with the frequency of the event in
it; ``MIN_BIN`` forecasts make a bin worth reading. The band's sharpness is its mean width over
that of the narrowest constant band (per step, the shortest interval of the second half's own
errors that holds ``level`` of them): a band that knew the errors in hindsight but not when
they come.
"""

import math

import numpy as np

MIN_BIN = 50  # forecasts in a reliability bin before its gap counts
BINS = 10


def outcomes(actual, limits):
    """Return (exceeds [n, L, p], quiet [n, L]) of the roll trajectories ``actual`` [n, p]."""
    magnitude = np.abs(np.asarray(actual, dtype=np.float64))
    exceeds = magnitude[:, None, :] > np.asarray(limits, dtype=np.float64)[None, :, None]
    return exceeds, ~exceeds.any(axis=2)


def brier(probability, outcome):
    """Mean squared difference of probabilities and 0/1 outcomes."""
    return float(np.mean((np.asarray(probability) - np.asarray(outcome, dtype=np.float64)) ** 2))


def reliability(probability, outcome, bins=BINS):
    """Rows (low, high, count, mean probability, frequency) of the probability deciles held."""
    probability = np.asarray(probability, dtype=np.float64)
    outcome = np.asarray(outcome, dtype=np.float64)
    index = np.minimum((probability * bins).astype(int), bins - 1)
    rows = []
    for b in range(bins):
        held = index == b
        if held.any():
            rows.append((b / bins, (b + 1) / bins, int(held.sum()),
                         float(probability[held].mean()), float(outcome[held].mean())))
    return rows


def gap_spread(series, block, draws=400, seed=0, bins=BINS):
    """
    Return [bins]: a block bootstrap's standard deviation of each bin's frequency - mean P.

    ``series`` holds (probability [n], outcome [n]) pairs, each a run's forecasts at one limit in
    time order. Consecutive forecasts share most of their horizon, so their outcomes are not
    independent draws: each series is cut into blocks of ``block`` forecasts (longer than the
    horizon), and ``draws`` resamples of all the blocks, with replacement, give how far a bin's
    gap moves by chance alone (NaN where a bin is empty in every draw). Seeded: the same
    forecasts give the same spread.
    """
    blocks = []
    for probability, outcome in series:
        probability = np.asarray(probability, dtype=np.float64)
        outcome = np.asarray(outcome, dtype=np.float64)
        index = np.minimum((probability * bins).astype(int), bins - 1)
        for start in range(0, len(probability), block):
            part = slice(start, start + block)
            blocks.append((np.bincount(index[part], minlength=bins),
                           np.bincount(index[part], probability[part], minlength=bins),
                           np.bincount(index[part], outcome[part], minlength=bins)))
    if not blocks:
        return np.full(bins, np.nan)
    counts, probabilities, hits = (np.array(part) for part in zip(*blocks))  # [blocks, bins]
    return _ratio_spread(hits - probabilities, counts, draws, seed)


def mean_spread(values, block, draws=400, seed=0):
    """
    Return a block bootstrap's standard deviation of the mean of ``values`` [n] (time order).

    As ``gap_spread``: blocks of ``block`` consecutive values, resampled ``draws`` times with
    replacement (seeded); for a band's coverage, how far its mean over a run moves by chance.
    """
    values = np.asarray(values, dtype=np.float64)
    starts = np.arange(0, len(values), block)
    if len(starts) < 2:
        return float('nan')
    sums = np.add.reduceat(values, starts)[:, None]
    sizes = np.diff(np.append(starts, len(values))).astype(np.float64)[:, None]
    return float(_ratio_spread(sums, sizes, draws, seed)[0])


def _ratio_spread(numerators, denominators, draws, seed):
    """
    Return per column the standard deviation of sum(numerators) / sum(denominators) over blocks.

    ``numerators`` and ``denominators`` are [blocks, k]; ``draws`` resamples of the blocks with
    replacement (seeded); NaN where fewer than two draws hold a denominator.
    """
    picks = np.random.default_rng(seed).integers(0, len(numerators), (draws, len(numerators)))
    held = denominators[picks].sum(axis=1)  # [draws, k]
    with np.errstate(invalid='ignore', divide='ignore'):
        ratios = numerators[picks].sum(axis=1) / held
    ratios[held == 0] = np.nan
    spread = np.full(ratios.shape[1], np.nan)
    filled = np.isfinite(ratios).sum(axis=0) > 1
    spread[filled] = np.nanstd(ratios[:, filled], axis=0)
    return spread


def score_probabilities(table, actual, limits, first_half):
    """
    Score ``table`` [n, L, p + 1] (the ``exceedance`` output) against ``actual`` [n, p].

    ``first_half`` [m, p] holds the trajectories of the first half, climatology's data.
    Returns one dict per limit: the quiet horizon's Brier score, climatology's, their ratio,
    the reliability rows and the largest gap of a bin holding ``MIN_BIN`` forecasts; the
    per-step exceedance's mean Brier score beside climatology's.
    """
    table = np.asarray(table, dtype=np.float64)
    exceeds, quiet = outcomes(actual, limits)
    exceeds_before, quiet_before = outcomes(first_half, limits)
    scores = []
    for i, limit in enumerate(limits):
        probability = table[:, i, -1]
        climate = float(quiet_before[:, i].mean())
        rows = reliability(probability, quiet[:, i])
        gaps = [abs(mean - frequency) for _, _, count, mean, frequency in rows
                if count >= MIN_BIN]
        step_climate = exceeds_before[:, i].mean(axis=0)
        step_brier = np.mean((table[:, i, :-1] - exceeds[:, i]) ** 2, axis=0)
        step_brier_climate = np.mean((step_climate - exceeds[:, i]) ** 2, axis=0)
        quiet_brier = brier(probability, quiet[:, i])
        climate_brier = brier(np.full(len(probability), climate), quiet[:, i])
        scores.append({
            'limit_rad': float(limit), 'limit_deg': math.degrees(limit),
            'quiet_frequency': float(quiet[:, i].mean()), 'climatology': climate,
            'brier_quiet': quiet_brier, 'brier_quiet_climatology': climate_brier,
            'brier_ratio': quiet_brier / climate_brier if climate_brier > 0 else float('nan'),
            'reliability': rows,
            'largest_bin_gap': max(gaps) if gaps else float('nan'),
            'brier_exceedance_mean_over_steps': float(step_brier.mean()),
            'brier_exceedance_climatology_mean_over_steps': float(step_brier_climate.mean())})
    return scores


def shortest_interval(errors, level):
    """Width of the shortest interval holding ``level`` of ``errors`` [n] (hindsight)."""
    ordered = np.sort(np.asarray(errors, dtype=np.float64))
    held = math.ceil(level * len(ordered))
    return float((ordered[held - 1:] - ordered[:len(ordered) - held + 1]).min())


def band_sharpness(lower, upper, actual, forecast, level):
    """Coverage per step, mean width and its ratio to the narrowest constant band's."""
    lower, upper, actual = (np.asarray(a, dtype=np.float64) for a in (lower, upper, actual))
    errors = actual - np.asarray(forecast, dtype=np.float64)
    narrowest = np.array([shortest_interval(errors[:, step], level)
                          for step in range(errors.shape[1])])
    width = (upper - lower).mean(axis=0)
    # Errors that are all equal (a perfect forecast) need no width: any band is infinitely wider.
    ratio = width.mean() / narrowest.mean() if narrowest.mean() > 0 else math.inf
    return {'coverage_per_step': ((actual >= lower) & (actual <= upper)).mean(axis=0).tolist(),
            'mean_width_deg': math.degrees(float(width.mean())),
            'narrowest_constant_width_deg': math.degrees(float(narrowest.mean())),
            'width_ratio_to_narrowest_constant': float(ratio)}


def probability_lines(scores):
    """Markdown lines: per limit the Brier scores beside climatology and the reliability."""
    lines = ['| limit (deg) | quiet freq. | climatology | Brier quiet | Brier climatology | ratio '
             '| largest bin gap | Brier exceedance (mean of steps) | climatology |',
             '|---|---|---|---|---|---|---|---|---|']
    for s in scores:
        lines.append(
            f"| {s['limit_deg']:.2f} | {s['quiet_frequency']:.3f} | {s['climatology']:.3f} | "
            f"{s['brier_quiet']:.4f} | {s['brier_quiet_climatology']:.4f} | "
            f"{s['brier_ratio']:.3f} | {s['largest_bin_gap']:.3f} | "
            f"{s['brier_exceedance_mean_over_steps']:.4f} | "
            f"{s['brier_exceedance_climatology_mean_over_steps']:.4f} |")
    for s in scores:
        lines += ['', f"reliability of P(quiet horizon) at {s['limit_deg']:.2f} deg "
                  f'(bins of >= {MIN_BIN} forecasts count):',
                  '| bin | forecasts | mean probability | frequency | gap |',
                  '|---|---|---|---|---|']
        lines += [f'| {low:.1f}-{high:.1f} | {count} | {mean:.3f} | {frequency:.3f} | '
                  f'{mean - frequency:+.3f} |' for low, high, count, mean, frequency
                  in s['reliability']]
    return lines
