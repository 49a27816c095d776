"""
How ``evaluate bag`` and ``evaluate live`` print the scores of ``evaluation.scoring``.

The forecasters' RMSE table, the band's coverage and sharpness, the probabilities' Brier
scores and reliability (``probability_score.probability_lines``), one line per RMSE, the live
run's summary.
"""

import numpy as np
from roll_forecaster.evaluation import probability_score


def adaptive_table(result):
    """Markdown rows: each forecaster's mean and per-step RMSE (deg), then the coverage."""
    rows = ['| forecaster | mean RMSE (deg) | step 1 | step 10 | step p |',
            '|---|---|---|---|---|']
    for name, steps in result['rmse_deg_per_step'].items():
        rows.append(f'| {name} | {np.mean(steps):.4f} | {steps[0]:.4f} | '
                    f'{steps[min(9, len(steps) - 1)]:.4f} | {steps[-1]:.4f} |')
    lines = [f"{result['bag']}: {result['forecasts_scored']} forecasts of the second half; "
             f"channels {result['channels']}; "
             f"{100 * result['fraction_of_clean_windows_forecast']:.1f} % of the "
             f"{result['clean_windows_from_first_forecast']} windows without a dropout from the "
             'first forecast on were forecast', '', *rows]
    if 'coverage_per_step' in result:
        coverage = result['coverage_per_step']
        lines += ['', f"interval coverage at level {result['interval_level']:g} per step: "
                  + ' '.join(f'{c:.3f}' for c in coverage)
                  + f' (min {min(coverage):.3f}, max {max(coverage):.3f}); mean width '
                  f"{result['mean_width_deg']:.3f} deg = "
                  f"{result['width_ratio_to_narrowest_constant']:.3f}x the narrowest constant "
                  f"band that covers {result['interval_level']:g} of the same forecasts' "
                  f"errors in hindsight ({result['narrowest_constant_width_deg']:.3f} deg)"]
    if 'exceedance' in result:
        lines += ['', f"probabilities ({result['probabilities_scored']} forecasts; "
                  'climatology: the frequency in the first half):', '',
                  *probability_score.probability_lines(result['exceedance'])]
    if 'final_weights_mean_over_steps' in result:
        lines += ['', 'final weights (mean over steps): ' + ', '.join(
            f'{k} {v:.3f}' for k, v in result['final_weights_mean_over_steps'].items())]
    return '\n'.join(lines)


def score_lines(result, prefix=''):
    """Return a line for every per-step RMSE (deg) found in a scoring dict, nested keys first."""
    lines = []
    if 'rmse_deg_per_step' in result:
        steps = ' '.join(f'{v:.4f}' for v in result['rmse_deg_per_step'])
        mean = np.mean(result['rmse_deg_per_step'])
        lines.append(f'{prefix}RMSE deg per step: {steps} (mean {mean:.4f})')
    for key, value in result.items():
        if isinstance(value, dict):
            lines += score_lines(value, f'{prefix}{key}: ')
    return lines


def live_summary(result):
    """One line of ``score_live_adaptive``: forecasts made, live - offline, latency, intervals."""
    return (f"live forecasts {result['live_forecasts']} of {result['eligible_ticks']} eligible "
            f"ticks ({100 * result['fraction_forecast']:.1f} %); largest |live - offline| "
            f"{result['max_abs_diff_rad']:.3g} rad; median publish-to-forecast latency "
            f"{result['latency_ms_median']:.2f} ms; intervals recorded: "
            f"{result['intervals_recorded']}; exceedance tables recorded: "
            f"{result['exceedance_recorded']} (largest |live - offline| "
            f"{result['exceedance_max_abs_diff']:.3g})")
