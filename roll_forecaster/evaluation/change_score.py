"""
The node through a sea that changes: ``evaluate change CHANGED STEADY``.

``CHANGED`` is a bag of ``simulate --change-at`` (its scenario says when the change starts and
ends), ``STEADY`` a bag of the sea after the change from the start with the same waves: for a
turn the steady run of the same seed at the new heading, for a ramp of Hs and Tp the changed
run's options with ``--change-from-start`` (a steady run of the new Tp draws other components,
another wave train: the report says so). Both are driven through the node's ``LiveForecaster`` with
their samples (``feed.drive``, what the node does), and scored on the same span: from ``after``
seconds (20) after the change ends to the end of the run. A third run, the steady one from the
change's end on (``started_at_end``), is what the same forecaster reaches on that span with only
the new sea's samples since the change ended: how much of the gap the samples allow. Beside the
RMSE, their ratio and the band's coverage per step, the settling times, in seconds after the
change ends (on ``WINDOW`` (20 s) windows moved by 1 s; None: not within the run):

- ``mixture``: the windowed RMSE stays within ``RATIO`` (1.15) x the steady run's;
- ``weights``: the mixture's mean weights stay within a total variation of ``WEIGHTS_TV`` (0.2)
  of their mean over the last ``FINAL`` (30) s of the run;
- ``rls``: each in-situ RLS expert's windowed RMSE stays within ``RATIO`` x its own on the steady
  run (the slowest of them);
- ``band``: the band's windowed mean width stays within ``WIDTH`` (15 %) of the steady run's.
"""

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio
from roll_forecaster.evaluation import scoring
from roll_forecaster.forecast import feed, live
from roll_forecaster.forecast.inputs import REFIT_SUFFIX

AFTER = 20.0  # s after the change ends: where the score starts
WINDOW = 20.0  # s: the windows of the settling times
RATIO = 1.15  # the windowed RMSE, changed / steady, that counts as settled
WEIGHTS_TV = 0.2  # the total variation from the final weights that counts as settled
WIDTH = 0.15  # the band's relative width difference that counts as settled
FINAL = 30.0  # s at the end of the run whose mean weights are the final ones


def drive(bag_path, model_paths, settings, bag=None):
    """
    Drive a ``LiveForecaster`` over a bag; return (forecaster, record, truth, first tick).

    ``bag`` is the bag at ``bag_path`` already read (``bagio.read_bag``), or its samples from
    some time on (``_from``), or None; the truths and the first tick are the whole bag's.
    """
    forecaster = live.LiveForecaster(model_paths, settings)
    record = {}

    def keep(fc):
        bounds = fc.interval()
        weights = fc.expert_weights()
        members = fc.mixture.predictions.copy() if fc.mixture is not None else None
        record[fc.tick] = (np.array(fc.roll), None if bounds is None else np.array(bounds),
                           None if weights is None else weights.mean(axis=1), members)
    bag = bagio.read_bag(bag_path) if bag is None else bag
    feed.drive(forecaster, bag.channels, keep)
    if not record:
        raise UserError(f'{bag_path}: the forecaster made no forecast')
    truth = scoring.roll_on_grid(bag_path, forecaster.dt)
    return forecaster, record, truth, min(truth)


def _from(bag, start):
    """Return ``bag`` with the samples from ``start`` s after its first roll on (a copy)."""
    begin = bag.channels['roll'][0][0] + start
    channels = {name: (stamps[stamps >= begin], values[stamps >= begin])
                for name, (stamps, values) in bag.channels.items()}
    return bagio.BagSeries(channels=channels, scenario=bag.scenario, path=bag.path)


def _span(record, truth, first, dt, p, start, end):
    """Return the ticks in [start, end) s of the run whose whole horizon has truth."""
    return [k for k in sorted(record) if start <= (k - first) * dt < end
            and all(k + j in truth for j in range(1, p + 1))]


def _actual(truth, ticks, p):
    return np.array([[truth[k + j] for j in range(1, p + 1)] for k in ticks])


def _rmse_deg(forecasts, actual):
    return float(np.degrees(np.sqrt(np.mean((forecasts - actual) ** 2))))


def _mean_width(record, ticks):
    """Return the mean band width [rad] of the forecasts of ``ticks`` with a band, or None."""
    widths = [record[k][1][1] - record[k][1][0] for k in ticks if record[k][1] is not None]
    return float(np.mean(widths)) if widths else None


def _settled(times, ok):
    """Return the first time from which every later window is ``ok``, or None."""
    for i in range(len(times)):
        if all(ok[i:]):
            return float(times[i])
    return None


def score_change(changed_bag, steady_bag, model_paths, settings):
    """Score the forecaster on the changed and the steady bag; return the result dict."""
    changed, steady = bagio.read_bag(changed_bag), bagio.read_bag(steady_bag)
    change = changed.scenario.get('change')
    if change is None or change.get('from_start'):
        raise UserError(f'{changed_bag}: no sea change in its scenario (simulate --change-at '
                        'without --change-from-start)')
    reference = steady.scenario.get('change')
    if reference is not None and not (reference.get('from_start')
                                      and reference['to'] == change['to']):
        raise UserError(f"{steady_bag}: not a run of the changed run's sea after the change "
                        '(a steady run, or simulate --change-from-start with the same options)')
    ends = [bag.channels['roll'][0][-1] - bag.channels['roll'][0][0] for bag in (changed, steady)]
    if ends[1] < ends[0] - 1.0:  # s: the steady run must cover the changed run's span
        raise UserError(f'{steady_bag}: its roll ends {ends[1]:.0f} s in, before the changed '
                        f"run's ({ends[0]:.0f} s): simulate it as long")
    end = change['at_s'] + change['duration_s']
    runs = {}
    for name, path, bag in (('changed', changed_bag, changed), ('steady', steady_bag, steady),
                            ('started_at_end', steady_bag, _from(steady, end))):
        runs[name] = drive(path, model_paths, settings, bag)
    fc, record, truth, first = runs['changed']
    p, dt = fc.p, fc.dt
    last = max((k - first) * dt for k in record)
    start = end + AFTER
    mixture = fc.mixture
    fitted = None if mixture is None else mixture.refit_tick
    result = {'change': change, 'score_from_s': start, 'experts': list(fc.names),
              'restarts': mixture.restarts if mixture is not None else 0,
              'refits': mixture.refit.fits if mixture is not None and mixture.refit else 0,
              # s after the change ends (negative: before it ends) of the copies' last fit
              'refit_s': None if fitted is None else (fitted - first) * dt - end,
              'band_restarts': fc.band.errors.restarts}
    spans = {}
    for name, (_, rec, tru, fir) in runs.items():
        ticks = _span(rec, tru, fir, dt, p, start, last + dt)
        if not ticks:
            raise UserError(f'{name} run: no forecast from {start:g} s on')
        spans[name] = ticks
        actual = _actual(tru, ticks, p)
        forecasts = np.array([rec[k][0] for k in ticks])
        bands = [rec[k][1] for k in ticks]
        covered = np.array([(b[0] <= y) & (y <= b[1]) for b, y in zip(bands, actual)
                            if b is not None], dtype=float)
        width = _mean_width(rec, ticks)
        result[name] = {
            'rmse_deg': _rmse_deg(forecasts, actual),
            'roll_std_deg': float(np.degrees(actual[:, 0].std())),
            'coverage_per_step': covered.mean(axis=0).round(4).tolist() if len(covered) else [],
            'band_width_deg': None if width is None else float(np.degrees(width)),
            'forecasts': len(ticks)}
    result['ratio'] = result['changed']['rmse_deg'] / result['steady']['rmse_deg']
    # a node that knew nothing of the sea before the change ended: what the new sea's own
    # samples since then give the same forecaster (the steady run from the change's end), over
    # the ticks it forecast (an RLS-only node publishes once a learner has warmed up)
    _, steady_record, steady_truth, _ = runs['steady']
    common = spans['started_at_end']
    steady_rmse = _rmse_deg(np.array([steady_record[k][0] for k in common]),
                            _actual(steady_truth, common, p))
    result['started_at_end_ratio'] = result['started_at_end']['rmse_deg'] / steady_rmse
    # the same waves on the span: a turn's steady run at the new heading, or a run of the sea
    # after the change from the start; a steady run of a new Tp draws other components
    result['same_waves'] = bool(reference is not None
                                or change['to']['tp'] == change['from']['tp'])
    result['settling_s'] = _settling(runs, end, last, p, dt)
    return result


def _settling(runs, end, last, p, dt):
    """Return the settling times [s after the change ends] of the mixture, weights, RLS, band."""
    fc, record, truth, first = runs['changed']
    _, s_record, s_truth, s_first = runs['steady']
    starts = np.arange(end, last - WINDOW + dt, 1.0)
    names = list(fc.names)
    learners = [i for i, name in enumerate(names)  # the learners; their copies are new
                if name.startswith('rls') and not name.endswith(REFIT_SUFFIX)]
    final_ticks = [k for k in record if (k - first) * dt >= last - FINAL]
    final = np.mean([record[k][2] for k in final_ticks if record[k][2] is not None], axis=0)
    mixture_ok, weights_ok, rls_ok, band_ok = [], [], [], []
    for start in starts:
        ticks = _span(record, truth, first, dt, p, start, start + WINDOW)
        steady = _span(s_record, s_truth, s_first, dt, p, start, start + WINDOW)
        actual, s_actual = _actual(truth, ticks, p), _actual(s_truth, steady, p)
        mixture = _rmse_deg(np.array([record[k][0] for k in ticks]), actual)
        s_mixture = _rmse_deg(np.array([s_record[k][0] for k in steady]), s_actual)
        mixture_ok.append(mixture <= RATIO * s_mixture)
        weights = np.mean([record[k][2] for k in ticks], axis=0)
        weights_ok.append(0.5 * np.abs(weights - final).sum() <= WEIGHTS_TV)
        rls_ok.append(all(
            _rmse_deg(np.array([record[k][3][i] for k in ticks]), actual)
            <= RATIO * _rmse_deg(np.array([s_record[k][3][i] for k in steady]), s_actual)
            for i in learners))
        width = _mean_width(record, ticks)
        s_width = _mean_width(s_record, steady)
        band_ok.append(width is not None and s_width is not None
                       and abs(width / s_width - 1.0) <= WIDTH)
    times = starts - end

    def at(ok):
        return _settled(times, ok)
    return {'mixture': at(mixture_ok), 'weights': at(weights_ok),
            'rls': at(rls_ok) if learners else None, 'band': at(band_ok)}


def report(result):
    """Return the printed lines of a ``score_change`` result."""
    c, s, changed = result['change'], result['settling_s'], result['changed']
    low, high = (min(changed['coverage_per_step']), max(changed['coverage_per_step']))
    steady = result['steady']

    def seconds(value):
        return 'not within the run' if value is None else f'{value:.0f} s'
    other = '' if result['same_waves'] else (
        ' (another wave train: Tp ramps, so the steady run of the new sea draws other '
        'components; simulate --change-from-start makes the one with the same waves)')
    return [
        f"change: heading {c['from']['heading_deg']:g} -> {c['to']['heading_deg']:g} deg, "
        f"Hs {c['from']['hs']:g} -> {c['to']['hs']:g} m, Tp {c['from']['tp']:g} -> "
        f"{c['to']['tp']:g} s, from {c['at_s']:g} s for {c['duration_s']:g} s; scored from "
        f"{result['score_from_s']:g} s to the end",
        f"RMSE after the change {changed['rmse_deg']:.3f} deg, the steady run on the same span "
        f"{steady['rmse_deg']:.3f} deg: ratio {result['ratio']:.3f} (goal <= {RATIO})",
        f'coverage per step after the change {low:.3f}-{high:.3f} (steady '
        f"{min(steady['coverage_per_step']):.3f}-{max(steady['coverage_per_step']):.3f}); "
        f"band width {changed['band_width_deg']:.3f} deg (steady {steady['band_width_deg']:.3f})",
        f"settling after the change ends: mixture {seconds(s['mixture'])}, weights "
        f"{seconds(s['weights'])}, RLS experts {seconds(s['rls'])}, band {seconds(s['band'])}; "
        f"RLS restarts {result['restarts']}, band restarts {result['band_restarts']}; "
        + ("the learners' copies not fitted" if result['refit_s'] is None else
           f"the learners' copies fitted {result['refits']}x, last "
           f"{result['refit_s']:.0f} s after the change ends"),
        'a node started on the new sea when the change ended (the steady run from then): RMSE '
        f"{result['started_at_end']['rmse_deg']:.3f} deg, {result['started_at_end_ratio']:.3f}x "
        'the steady run',
        f"roll std on the span: changed {changed['roll_std_deg']:.3f} deg, steady "
        f"{steady['roll_std_deg']:.3f} deg{other}"]
