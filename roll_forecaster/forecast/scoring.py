"""
Score a model on a bag, offline or from the forecasts a live node published (ROS-free).

Both scores use the same truth (the bag's roll on the model grid,
``roll_forecaster.data.segments``) and the same per-step RMSE, so a node that forecasts every
window exactly as the offline model does scores the offline RMSE. A forecast made at tick k is
scored against the roll at ticks k+1..k+p; forecasts whose horizon runs past the data are not
scored.

``score_lines``, ``adaptive_table`` and ``live_summary`` render the scores as ``evaluate bag``
and ``evaluate live`` print them.
"""

import numpy as np

from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio, bagread, segments
from roll_forecaster.forecast import artifact
from rosbags.typesys import get_typestore, Stores
import torch

BATCH = 1024


def _ticks(times, dt):
    return np.rint(np.asarray(times) / dt).astype(np.int64)


def _channel_of(topic):
    """Return the input channel a recorded topic carries (namespaced too), or None."""
    if topic.endswith(bagio.IMU_TOPIC):
        return 'roll'
    for gauge, gauge_topic in bagio.GAUGE_TOPICS.items():
        if topic.endswith(gauge_topic):
            return f'wave_{gauge}'
    return None


def offline_forecasts(module, meta, bag_path):
    """Run the model over every window of the bag: {tick: forecast [p] rad}."""
    d, dt = meta['d'], float(meta['dt'])
    forecasts = {}
    for segment in segments.segments_from_bag(bag_path, dt, meta['channels']):
        if len(segment.time) < d:
            continue
        windows = np.lib.stride_tricks.sliding_window_view(segment.values, d, axis=0)
        windows = torch.from_numpy(np.ascontiguousarray(windows.transpose(0, 2, 1), np.float32))
        with torch.inference_mode():
            out = torch.cat([module(windows[i:i + BATCH]) for i in range(0, len(windows), BATCH)])
        for tick, forecast in zip(_ticks(segment.time[d - 1:], dt), out.double().numpy()):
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


def score_bag_offline(model_path, bag_path):
    """Run the model over every window of a bag; return per-step RMSE in degrees and counts."""
    module, meta = artifact.load(model_path)
    forecasts = offline_forecasts(module, meta, bag_path)
    result = {'model': str(model_path), 'bag': str(bag_path), 'windows': len(forecasts)}
    result.update(_summary(*per_step_rmse(forecasts, roll_on_grid(bag_path, meta['dt']),
                                          meta['p'])))
    return result


def read_recording(recorded_bag, dt):
    """
    Read what ``replay --record`` wrote, also when the recording process was killed.

    Returns ({tick: live forecast [p]}, {tick: receive time ns}, {channel: (stamps_s,
    publish times ns)}) from the ``roll_forecast/trajectory`` and input topics.
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    forecasts, received, inputs = {}, {}, {}
    with bagread.open_bag(recorded_bag) as reader:
        try:
            for connection, log_time, data in reader.messages():
                topic, msgtype = connection.topic, connection.msgtype
                if topic.endswith('roll_forecast/trajectory'):
                    msg = typestore.deserialize_cdr(data, msgtype)
                    tick = int(round((msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
                                     / dt))
                    forecasts[tick] = np.array([point.positions[0] for point in msg.points])
                    received[tick] = log_time
                    continue
                channel = _channel_of(topic)
                if channel is not None:
                    msg = typestore.deserialize_cdr(data, msgtype)
                    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                    inputs.setdefault(channel, ([], []))
                    inputs[channel][0].append(stamp)
                    inputs[channel][1].append(log_time)
        except Exception as error:
            reason = (str(error).strip().splitlines()[0] if str(error).strip()
                      else type(error).__name__)
            raise UserError(f'{recorded_bag}: cannot read recording ({reason})') from None
    if not forecasts:
        raise UserError(f'{recorded_bag}: holds no roll_forecast/trajectory messages')
    inputs = {c: (np.array(s), np.array(t)) for c, (s, t) in inputs.items()}
    return forecasts, received, inputs


def publish_to_forecast_latency(received, inputs, channels, dt):
    """
    Return seconds from the publish of the input that completed each tick to its forecast.

    Tick k is complete once every channel has a sample stamped at or after k*dt.
    """
    if any(c not in inputs for c in channels):
        return np.array([])
    latencies = []
    for tick, receive_ns in received.items():
        completed = []
        for channel in channels:
            stamps, published = inputs[channel]
            index = np.searchsorted(stamps, tick * dt, side='left')
            if index == len(stamps):
                break
            completed.append(published[index])
        else:
            latencies.append((receive_ns - max(completed)) * 1e-9)
    return np.array(latencies)


def score_live(recorded_bag, input_bag, model_path):
    """
    Score the live forecasts of a recording against the roll that followed in the input bag.

    Returns the live and the offline per-step RMSE (degrees; offline over all windows and over
    the live ticks only), the fraction of eligible ticks
    (windows the offline model forecasts) that got a live forecast, the largest live-offline
    difference (rad) and the median publish-to-forecast latency (ms).
    """
    module, meta = artifact.load(model_path)
    dt, p = float(meta['dt']), meta['p']
    live, received, inputs = read_recording(recorded_bag, dt)
    offline = offline_forecasts(module, meta, input_bag)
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
    """Drive a ``LiveForecaster`` over a bag: (forecaster, {tick: (roll, experts, bounds)})."""
    from roll_forecaster.data import bagio
    from roll_forecaster.forecast import feed, live

    forecaster = live.LiveForecaster(model_paths, settings)
    made = {}

    def keep(fc):
        bounds = fc.interval()
        experts = fc.predictions.copy() if fc.adaptive else np.array([fc.roll])
        made[fc.tick] = (np.array(fc.roll), experts, bounds)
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
    bounded = np.array([source[k][2] is not None for k in scored])
    if bounded.any():  # without a calibration, intervals start once enough errors matured
        lower = np.array([source[k][2][0] for k in np.array(scored)[bounded]])
        upper = np.array([source[k][2][1] for k in np.array(scored)[bounded]])
        result['interval_level'] = forecaster.settings.interval_level
        result['intervals_scored'] = int(bounded.sum())
        result['coverage_per_step'] = (((actual[bounded] >= lower) & (actual[bounded] <= upper))
                                       .mean(axis=0).tolist())
    if forecaster.adaptive:
        result['final_weights_mean_over_steps'] = dict(zip(
            expert_names, forecaster.mixture.weights.mean(axis=1).round(4).tolist()))
    return result


def read_live_intervals(recorded_bag, forecasts, received):
    """
    Pair the recorded ``roll_forecast/interval`` messages with the trajectories, in order.

    The node publishes a tick's interval just before its trajectory, on reliable topics; an
    interval message carries no stamp. Intervals are published from some forecast on (from the
    first, with a calibration; without one, once enough errors matured) for every forecast
    after it, so the last k intervals belong to the last k trajectories. Returns {tick: (lower
    [p], upper [p])}, or None when there are more intervals than trajectories.
    """
    typestore = get_typestore(Stores.ROS2_JAZZY)
    bounds = []
    with bagread.open_bag(recorded_bag) as reader:
        for connection, _, data in reader.messages():
            if connection.topic.endswith('roll_forecast/interval'):
                values = np.array(typestore.deserialize_cdr(data, connection.msgtype).data)
                bounds.append((values[:len(values) // 2], values[len(values) // 2:]))
    ticks = sorted(forecasts, key=lambda tick: received[tick])
    if not bounds or len(bounds) > len(ticks):
        return None
    return dict(zip(ticks[len(ticks) - len(bounds):], bounds))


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
    live_made = {k: (v, None, intervals.get(k) if intervals else None) for k, v in live.items()}
    matched = sorted(set(live) & set(made))
    result = _score_second_half(input_bag, forecaster, made, live_made)
    latency = publish_to_forecast_latency(received, inputs, forecaster.channels, forecaster.dt)
    result.update(
        recording=str(recorded_bag), eligible_ticks=len(made), live_forecasts=len(live),
        fraction_forecast=len(matched) / len(made),
        max_abs_diff_rad=max((float(np.max(np.abs(live[k] - made[k][0]))) for k in matched),
                             default=float('nan')),
        intervals_recorded=intervals is not None,
        latency_ms_median=float(np.median(latency) * 1e3) if len(latency) else float('nan'))
    return result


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
                  + f' (min {min(coverage):.3f}, max {max(coverage):.3f})']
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
            f"{result['intervals_recorded']}")
