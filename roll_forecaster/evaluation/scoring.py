"""
Score a model on a bag, offline or from the forecasts a live node published (ROS-free).

Both scores use the same truth (the bag's roll on the model grid,
``roll_forecaster.data.segments``) and the same per-step RMSE, so a node that forecasts every
window exactly as the offline model does scores the offline RMSE. A forecast made at tick k is
scored against the roll at ticks k+1..k+p; forecasts whose horizon runs past the data are not
scored.

What a recording holds is read by ``roll_forecaster.evaluation.recording``; the scores are
rendered as ``evaluate bag`` and ``evaluate live`` print them by
``roll_forecaster.evaluation.score_report``.
"""

import sys

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio, segments
from roll_forecaster.evaluation import probability_score
from roll_forecaster.evaluation.recording import (publish_to_forecast_latency,
                                                  read_live_exceedance, read_live_intervals,
                                                  read_recording)
from roll_forecaster.forecast import runtime

BATCH = 1024


def _ticks(times, dt):
    return np.rint(np.asarray(times) / dt).astype(np.int64)


def offline_forecasts(model, meta, bag_path):
    """
    Run the model over every window of the bag: {tick: forecast [p] rad}.

    ``model`` is a runner of ``runtime.load`` (``batch(windows [n, d, C]) -> [n, p]``: the
    node's runtime, no torch) or a scripted module (``artifact.load``), run through torch.
    """
    if not hasattr(model, 'batch'):
        from roll_forecaster.training import torch_fallback
        model = torch_fallback.TorchScriptRunner(model)
    d, dt = meta['d'], float(meta['dt'])
    forecasts = {}
    for segment in segments.segments_from_bag(bag_path, dt, meta['channels']):
        if len(segment.time) < d:
            continue
        windows = np.lib.stride_tricks.sliding_window_view(segment.values, d, axis=0)
        windows = np.ascontiguousarray(windows.transpose(0, 2, 1), np.float32)
        out = np.concatenate([np.asarray(model.batch(windows[i:i + BATCH]))
                              for i in range(0, len(windows), BATCH)])
        for tick, forecast in zip(_ticks(segment.time[d - 1:], dt), out.astype(np.float64)):
            forecasts[int(tick)] = forecast
    return forecasts


def roll_on_grid(bag_path, dt, **gap_rule):
    """Return the bag's roll on the grid: {tick: roll rad} (``gap_rule``: max_gap, gap_factor)."""
    truth = {}
    for segment in segments.segments_from_bag(bag_path, dt, ['roll'], **gap_rule):
        truth.update(zip(_ticks(segment.time, dt).tolist(), segment.values[:, 0]))
    return truth


def per_step_rmse(forecasts, truth, p):
    """Return per-step RMSE (rad) and the count of the forecasts whose whole horizon has truth."""
    errors = [forecast - np.array([truth[tick + k] for k in range(1, p + 1)])
              for tick, forecast in sorted(forecasts.items())
              if all(tick + k in truth for k in range(1, p + 1))]
    if not errors:
        raise UserError('no forecast has its whole horizon inside the bag')
    return np.sqrt(np.mean(np.square(errors), axis=0)), len(errors)


def _summary(rmse_rad, count):
    rmse_deg = np.degrees(rmse_rad)
    return {'forecasts_scored': count, 'rmse_deg_per_step': [round(float(v), 6) for v in rmse_deg],
            'rmse_deg_mean': float(np.mean(rmse_deg))}


def _load(model_path):
    """``runtime.load`` the model as the node does (no torch unless the file needs it)."""
    model = runtime.load(model_path)
    if model.warning:  # a file without an ONNX graph, run through torch: say so, as the node
        print(model.warning, file=sys.stderr)
    return model


def score_bag_offline(model_path, bag_path):
    """Run the model over every window of a bag; return per-step RMSE in degrees and counts."""
    model = _load(model_path)
    meta = model.meta
    forecasts = offline_forecasts(model.runner, meta, bag_path)
    result = {'model': str(model_path), 'bag': str(bag_path), 'windows': len(forecasts)}
    result.update(_summary(*per_step_rmse(forecasts, roll_on_grid(bag_path, meta['dt']),
                                          meta['p'])))
    return result


def score_live(recorded_bag, input_bag, model_path):
    """
    Score the live forecasts of a recording against the roll that followed in the input bag.

    Returns the live and the offline per-step RMSE (degrees; offline over all windows and over
    the live ticks only), the fraction of eligible ticks
    (windows the offline model forecasts) that got a live forecast, the largest live-offline
    difference (rad) and the median publish-to-forecast latency (ms).
    """
    model = _load(model_path)
    meta = model.meta
    dt, p = float(meta['dt']), meta['p']
    live, received, inputs = read_recording(recorded_bag, dt)
    offline = offline_forecasts(model.runner, meta, input_bag)
    truth = roll_on_grid(input_bag, dt)
    matched = sorted(set(live) & set(offline))
    latency = publish_to_forecast_latency(received, inputs, meta['channels'], dt)
    return {
        'model': str(model_path), 'bag': str(input_bag), 'recording': str(recorded_bag),
        'eligible_ticks': len(offline), 'live_forecasts': len(live),
        'fraction_forecast': len(matched) / len(offline) if offline else 0.0,
        'max_abs_diff_rad': max((float(np.max(np.abs(live[t] - offline[t]))) for t in matched),
                                default=float('nan')),
        'latency_ms_median': float(np.median(latency) * 1e3) if len(latency) else float('nan'),
        'live': _summary(*per_step_rmse(live, truth, p)),
        'offline': _summary(*per_step_rmse(offline, truth, p)),
        'offline_on_live_ticks': _summary(*per_step_rmse(
            {t: offline[t] for t in matched}, truth, p)),
    }


def grid_windows(bag_path, dt, channels, d, **gap_rule):
    """Return {tick: window [d, C]} of every window of the bag on the grid (float64)."""
    windows = {}
    for segment in segments.segments_from_bag(bag_path, dt, channels, **gap_rule):
        if len(segment.time) < d:
            continue
        view = np.lib.stride_tricks.sliding_window_view(segment.values, d, axis=0)
        for tick, window in zip(_ticks(segment.time[d - 1:], dt), view.transpose(0, 2, 1)):
            windows[int(tick)] = window
    return windows


def score_adaptive(bag_path, model_paths, settings=None):
    """
    Run the live forecaster over a bag as the node would; score its second half.

    The mixture, each expert alone (its forecasts inside the same run), an ARX fitted by least
    squares on the bag's first half and persistence are scored on the same forecasts: those made
    at ticks in the second half whose whole horizon has truth. Returns RMSE per step (deg) and
    the interval coverage per step.
    """
    forecaster, made = run_live_forecaster(bag_path, model_paths, settings)
    return _score_second_half(bag_path, forecaster, made)


def run_live_forecaster(bag_path, model_paths, settings=None):
    """
    Drive a ``LiveForecaster`` over a bag: (forecaster, {tick: (roll, experts, bounds, table)}).

    ``table`` is the ``exceedance`` output [limits, p + 1], or None before it is served.
    """
    from roll_forecaster.forecast import feed, live

    forecaster = live.LiveForecaster(model_paths, settings)
    made = {}

    def keep(fc):
        bounds = fc.interval()
        experts = fc.mixture.predictions.copy() if fc.mixture is not None else np.array([fc.roll])
        table = fc.exceedance()
        made[fc.tick] = (np.array(fc.roll), experts, bounds, None if table is None else
                         np.reshape(table, (len(fc.band.limits), fc.p + 1)))
    feed.drive(forecaster, bagio.read_bag(bag_path).channels, keep)
    if not made:
        raise UserError(f'{bag_path}: the forecaster made no forecast')
    return forecaster, made


def _score_second_half(bag_path, forecaster, made, live_made=None):
    """Score ``made`` (and ``live_made``, a recording's) on the second half of the bag."""
    from roll_forecaster.forecast import baselines

    p, dt, d = forecaster.p, forecaster.dt, forecaster.d
    rule = {'max_gap': forecaster.settings.max_input_staleness,
            'gap_factor': forecaster.settings.gap_factor}
    truth = roll_on_grid(bag_path, dt, **rule)
    windows = grid_windows(bag_path, dt, forecaster.channels, d, **rule)
    # A recording that ends early (a killed recorder) is scored on the span it covers.
    ticks = sorted(k for k in made if live_made is None or k <= max(live_made, default=-1))
    if not ticks:
        raise UserError(f'{bag_path}: the recording holds no forecast of this bag')
    half = ticks[0] + (ticks[-1] - ticks[0]) // 2
    scored = [k for k in ticks if k > half and k in windows
              and (live_made is None or k in live_made)
              and all(k + j in truth for j in range(1, p + 1))]
    fit = [k for k in sorted(windows) if k + p <= half and all(
        k + j in truth for j in range(1, p + 1))]
    if not scored or len(fit) < 2 * d * len(forecaster.channels):
        raise UserError(f'{bag_path}: too short to fit ARX on one half and score the other')
    actual = np.array([[truth[k + j] for j in range(1, p + 1)] for k in scored])
    arx = baselines.ARX().fit(np.stack([windows[k] for k in fit]),
                              np.array([[truth[k + j] for j in range(1, p + 1)] for k in fit]))
    test_windows = np.stack([windows[k] for k in scored])
    forecasts = {}
    if live_made is not None:
        forecasts['live (recorded from the node)'] = np.stack([live_made[k][0] for k in scored])
    forecasts['mixture'] = np.stack([made[k][0] for k in scored])
    expert_names = forecaster.names if forecaster.adaptive else [forecaster.experts[0].name]
    for i, name in enumerate(expert_names):
        forecasts[f'expert {name}'] = np.stack([made[k][1][i] for k in scored])
    forecasts['ARX (least squares on the first half)'] = arx.predict(test_windows)
    forecasts['persistence'] = baselines.persistence_forecast(
        test_windows, p, forecaster.roll_column)

    def rmse(forecast):
        return np.degrees(np.sqrt(np.mean((forecast - actual) ** 2, axis=0)))
    # Every window of the grid without a dropout from the first forecast on (the warm-up and
    # the input choice before it) is one the forecaster should have served.
    clean = [k for k in windows if k >= ticks[0]]
    served = source_ticks = set(made if live_made is None else live_made)
    result = {'bag': str(bag_path), 'forecasts_scored': len(scored), 'p': p, 'dt': dt,
              'channels': list(forecaster.channels),
              'clean_windows_from_first_forecast': len(clean),
              'fraction_of_clean_windows_forecast': (
                  len(served & set(clean)) / len(clean) if clean else 0.0),
              'forecasts_outside_clean_windows': len(source_ticks - set(windows)),
              'rmse_deg_per_step': {name: rmse(f).tolist() for name, f in forecasts.items()}}
    source = live_made if live_made is not None else made
    first_forecast = next(iter(forecasts))  # the scored forecasts: live ones, or the mixture
    bounded = np.array([source[k][2] is not None for k in scored])
    if bounded.any():  # without a calibration, intervals start once enough errors matured
        lower = np.array([source[k][2][0] for k in np.array(scored)[bounded]])
        upper = np.array([source[k][2][1] for k in np.array(scored)[bounded]])
        result['interval_level'] = forecaster.settings.interval_level
        result['intervals_scored'] = int(bounded.sum())
        sharpness = probability_score.band_sharpness(
            lower, upper, actual[bounded], forecasts[first_forecast][bounded],
            forecaster.settings.interval_level)
        result.update(sharpness)
    tabled = np.array([len(source[k]) > 3 and source[k][3] is not None for k in scored])
    if tabled.any():  # the probabilities come once the predictive distribution serves
        first_half = np.array([[truth[k + j] for j in range(1, p + 1)] for k in fit])
        result['roll_limits_rad'] = list(forecaster.band.limits)
        result['probabilities_scored'] = int(tabled.sum())
        result['exceedance'] = probability_score.score_probabilities(
            np.stack([source[k][3] for k in np.array(scored)[tabled]]), actual[tabled],
            forecaster.band.limits, first_half)
    if forecaster.adaptive:
        result['final_weights_mean_over_steps'] = dict(zip(
            expert_names, forecaster.expert_weights().mean(axis=1).round(4).tolist()))
    return result


def score_live_adaptive(recorded_bag, input_bag, model_paths, settings=None):
    """
    Score a node's recorded adaptive forecasts: parity with the offline run, second half.

    The offline run is the same ``LiveForecaster`` driven over the input bag; the live
    forecasts must equal it tick by tick. RMSE and coverage are those of the recorded
    forecasts and intervals, beside the offline mixture, each expert, the in-situ ARX and
    persistence on the same ticks.
    """
    forecaster, made = run_live_forecaster(input_bag, model_paths, settings)
    live, received, inputs = read_recording(recorded_bag, forecaster.dt)
    intervals = read_live_intervals(recorded_bag, live, received)
    tables = read_live_exceedance(recorded_bag, live, received) or {}
    live_made = {k: (v, None, intervals.get(k) if intervals else None, tables.get(k))
                 for k, v in live.items()}
    both = [k for k in tables if k in made and made[k][3] is not None]
    matched = sorted(set(live) & set(made))
    result = _score_second_half(input_bag, forecaster, made, live_made)
    latency = publish_to_forecast_latency(received, inputs, forecaster.channels, forecaster.dt)
    result.update(
        recording=str(recorded_bag), eligible_ticks=len(made), live_forecasts=len(live),
        fraction_forecast=len(matched) / len(made),
        max_abs_diff_rad=max((float(np.max(np.abs(live[k] - made[k][0]))) for k in matched),
                             default=float('nan')),
        intervals_recorded=intervals is not None,
        exceedance_recorded=len(tables),
        exceedance_max_abs_diff=max(
            (float(np.max(np.abs(tables[k] - made[k][3]))) for k in both), default=float('nan')),
        latency_ms_median=float(np.median(latency) * 1e3) if len(latency) else float('nan'))
    return result
