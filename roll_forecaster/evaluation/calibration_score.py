"""
Whether the band and the probabilities keep their promise over many runs: ``evaluate calibration``.

Each bag is driven through the node's ``LiveForecaster`` (``scoring.run_live_forecaster``, the
samples as the node takes them) with its exceedance limits at ``factors`` (1 and 2) times the
run's own roll standard deviation (on the grid, the whole run), and scored on its second half
(the forecasts whose whole horizon has truth): the band's coverage per step, its mean over the
steps with its chance spread, its mean width over the narrowest constant band in hindsight
(``probability_score.band_sharpness``); the quiet-horizon probabilities of every run and limit
are pooled into one reliability table, with their Brier score over climatology's (per run and
limit, the frequency of a quiet horizon in the first half) and, per bin, the gap's chance
spread (a block bootstrap: consecutive forecasts share their horizons, so a bin of a few hundred
forecasts holds only a few dozen independent outcomes). Each variant (settings changed by
name, ``parse_variant``) is scored on the same bags beside the others, so that one command
prints a before and an after. ``GOALS`` are issue 33's.
"""

from concurrent.futures import ProcessPoolExecutor
import dataclasses
import math

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.evaluation import probability_score, scoring
from roll_forecaster.forecast.settings import check_setting

GOALS = {'step': 0.03, 'mean': 0.01, 'width': 1.10, 'bin': 0.05, 'brier': 0.4}
MIN_POOLED = 100  # forecasts in a pooled reliability bin before its gap counts
BLOCK_HORIZONS = 2  # the chance spread's blocks: this many horizons of consecutive forecasts


def parse_variant(text, settings):
    """
    Return (label, Settings) of ``LABEL:NAME=VALUE,NAME=VALUE`` applied to ``settings``.

    Each value takes the type of the setting's current value (int, float or bool).
    """
    label, _, changes = text.partition(':')
    if not label or not changes:
        raise UserError(f'variant {text!r}: expected LABEL:NAME=VALUE[,NAME=VALUE...]')
    values = {}
    for change in changes.split(','):
        name, _, value = change.partition('=')
        name = name.strip()
        if not hasattr(settings, name) or not value:
            raise UserError(f'variant {label}: {change!r} is not NAME=VALUE of a setting')
        kind = type(getattr(settings, name))
        try:
            values[name] = (value.strip().lower() in ('1', 'true', 'yes')
                            if kind is bool else kind(value))
        except ValueError:
            raise UserError(f'variant {label}: {name} takes {kind.__name__} values, not '
                            f'{value!r}') from None
        reason = check_setting(name, values[name])
        if reason:
            raise UserError(f'variant {label}: {reason}')
    return label.strip(), dataclasses.replace(settings, **values)


def score_run(bag, model_paths, settings, factors=(1.0, 2.0)):
    """Score one bag (module docstring): coverage, width, probabilities and their outcomes."""
    truth = scoring.roll_on_grid(bag, settings.dt or 0.1)
    std = float(np.std(list(truth.values())))
    if not std > 0:
        raise UserError(f'{bag}: the roll does not move: no limits at multiples of its std')
    limits = tuple(factor * std for factor in factors)
    forecaster, made = scoring.run_live_forecaster(
        bag, model_paths, dataclasses.replace(settings, roll_limits=limits))
    p, dt = forecaster.p, forecaster.dt
    truth = scoring.roll_on_grid(bag, dt, max_gap=forecaster.settings.max_input_staleness,
                                 gap_factor=forecaster.settings.gap_factor)
    ticks = sorted(made)
    half = ticks[0] + (ticks[-1] - ticks[0]) // 2

    def whole(k):
        return all(k + j in truth for j in range(1, p + 1))
    scored = [k for k in ticks if k > half and whole(k) and made[k][2] is not None
              and made[k][3] is not None]
    first = [k for k in sorted(truth) if k + p <= half and whole(k)]
    if not scored or not first:
        raise UserError(f'{bag}: too short to score a second half beside a first')
    actual = np.array([[truth[k + j] for j in range(1, p + 1)] for k in scored])
    forecasts = np.array([made[k][0] for k in scored])
    lower = np.array([made[k][2][0] for k in scored])
    upper = np.array([made[k][2][1] for k in scored])
    sharpness = probability_score.band_sharpness(lower, upper, actual, forecasts,
                                                 settings.interval_level)
    _, quiet = probability_score.outcomes(actual, limits)
    _, quiet_before = probability_score.outcomes(
        [[truth[k + j] for j in range(1, p + 1)] for k in first], limits)
    return {'bag': str(bag), 'forecasts': len(scored), 'horizon': p,
            'roll_std_deg': math.degrees(std),
            'limits_deg': [math.degrees(limit) for limit in limits],
            'coverage_per_step': sharpness['coverage_per_step'],
            'coverage_mean': float(np.mean(sharpness['coverage_per_step'])),
            'coverage_mean_spread': probability_score.mean_spread(
                ((actual >= lower) & (actual <= upper)).mean(axis=1), BLOCK_HORIZONS * p),
            'width_ratio': sharpness['width_ratio_to_narrowest_constant'],
            'rmse_deg': math.degrees(float(np.sqrt(np.mean((forecasts - actual) ** 2)))),
            'refits': (forecaster.mixture.refit.fits  # the learners' copies fitted (an ease)
                       if forecaster.mixture is not None and forecaster.mixture.refit else 0),
            'quiet_probability': np.array([made[k][3][:, -1] for k in scored]),  # [n, limits]
            'quiet': quiet, 'climatology': quiet_before.mean(axis=0)}


def pooled(runs):
    """
    Return the pooled reliability rows, the Brier ratio and each bin's chance spread.

    ``spread`` [BINS] is ``probability_score.gap_spread`` of the runs' quiet horizons, each run
    and limit a series cut into blocks of ``BLOCK_HORIZONS`` horizons: how far each bin's gap
    would move by chance over forecasts this many and this correlated.
    """
    probability = np.concatenate([r['quiet_probability'].ravel() for r in runs])
    outcome = np.concatenate([r['quiet'].ravel() for r in runs])
    climate = np.concatenate([np.broadcast_to(r['climatology'], r['quiet'].shape).ravel()
                              for r in runs])
    brier = probability_score.brier(probability, outcome)
    climate_brier = probability_score.brier(climate, outcome)
    series = [(r['quiet_probability'][:, i], r['quiet'][:, i])
              for r in runs for i in range(r['quiet'].shape[1])]
    block = BLOCK_HORIZONS * max(r['horizon'] for r in runs)
    return {'reliability': probability_score.reliability(probability, outcome),
            'spread': probability_score.gap_spread(series, block).tolist(),
            'block_forecasts': block,
            'brier': brier, 'brier_climatology': climate_brier,
            'brier_ratio': brier / climate_brier if climate_brier > 0 else float('nan')}


def _score_one(job):
    import torch
    torch.set_num_threads(1)
    return score_run(*job)


def score(bags, model_paths, variants, factors=(1.0, 2.0), jobs=1):
    """
    Score every (label, Settings) of ``variants`` on every bag; return {label: result}.

    Each result holds the per-run scores (without the arrays) and the pooled table.
    """
    work = [(bag, model_paths, settings, factors) for _, settings in variants for bag in bags]
    if jobs > 1:
        with ProcessPoolExecutor(jobs) as pool:
            done = list(pool.map(_score_one, work))
    else:
        done = [score_run(*job) for job in work]
    results = {}
    for i, (label, _) in enumerate(variants):
        runs = done[i * len(bags):(i + 1) * len(bags)]
        results[label] = {
            'runs': [{key: value for key, value in run.items()
                      if key not in ('quiet_probability', 'quiet', 'climatology')}
                     for run in runs],
            'pooled': pooled(runs)}
    return results


def _meets(run):
    steps = np.abs(np.array(run['coverage_per_step']) - 0.9)
    return (steps.max() <= GOALS['step'] + 1e-12
            and abs(run['coverage_mean'] - 0.9) <= GOALS['mean'] + 1e-12
            and run['width_ratio'] <= GOALS['width'])


def report(results, level=0.9):
    """Return the markdown lines: per run and variant, then each variant's pooled table."""
    labels = list(results)
    bags = [run['bag'] for run in results[labels[0]]['runs']]
    lines = [f'band at {level:g}, second half of each run: lowest-highest step coverage, mean '
             'over steps (its chance spread: a block bootstrap of the forecasts), mean width / '
             'the narrowest constant band in hindsight (* all three '
             f"goals met: every step within {GOALS['step']:g}, the mean within "
             f"{GOALS['mean']:g}, the width at most {GOALS['width']:g}x); the mixture's RMSE "
             "over the same forecasts; how often the learners' copies were fitted (the sea "
             'eased, or a deep lull: forecast.refit)', '',
             '| run | ' + ' | '.join(labels) + ' |', '|---' * (len(labels) + 1) + '|']
    for i, bag in enumerate(bags):
        cells = []
        for label in labels:
            run = results[label]['runs'][i]
            steps = run['coverage_per_step']
            cells.append(f"{min(steps):.3f}-{max(steps):.3f}, {run['coverage_mean']:.3f} "
                         f"(±{run['coverage_mean_spread']:.3f}), "
                         f"{run['width_ratio']:.3f}{' *' if _meets(run) else ''}; "
                         f"RMSE {run['rmse_deg']:.4f} deg"
                         + (f"; copies fitted {run['refits']}x" if run['refits'] else ''))
        lines.append(f'| {bag} | ' + ' | '.join(cells) + ' |')
    lines.append('| runs meeting all three | ' + ' | '.join(
        f"{sum(map(_meets, results[label]['runs']))} of {len(bags)}" for label in labels) + ' |')
    for label in labels:
        table = results[label]['pooled']
        spread = table['spread']
        counted = [(abs(mean - freq), spread[round(low * len(spread))])
                   for low, _, count, mean, freq in table['reliability'] if count >= MIN_POOLED]
        gap, chance = max(counted, default=(float('nan'), float('nan')))
        lines += ['', f'{label}: P(quiet horizon) pooled over the runs and limits '
                  f"(Brier {table['brier']:.4f}, climatology {table['brier_climatology']:.4f}, "
                  f"ratio {table['brier_ratio']:.3f}; largest gap of a bin of >= {MIN_POOLED} "
                  f'forecasts {gap:.3f}, its chance spread {chance:.3f}: the standard deviation '
                  'of the gap over a block bootstrap of the forecasts, blocks of '
                  f"{table['block_forecasts']} consecutive forecasts)", '',
                  '| bin | forecasts | mean probability | frequency | gap | chance spread |',
                  '|---|---|---|---|---|---|']
        lines += [f'| {low:.1f}-{high:.1f} | {count} | {mean:.3f} | {freq:.3f} | '
                  f'{mean - freq:+.3f} | {spread[round(low * len(spread))]:.3f} |'
                  for low, high, count, mean, freq in table['reliability']]
    return lines
