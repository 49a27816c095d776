"""
What a ``train`` run writes and says: the artifact's metadata and the report it prints.

``artifact_meta`` gathers the engine's results (the plan, the history, the scores beside the
plain ARX and persistence, the interval calibration) into the contract's model metadata;
``lines`` is the short report ``train`` prints (test RMSE for the first ``LIMIT`` series).
"""

import numpy as np
from roll_forecaster.training import recipe
from roll_forecaster.training.catalogue import data_summary, DETAIL_LIMIT

LIMIT = 20  # series listed one by one in the printed report


def artifact_meta(arch, hyperparameters, plan, history, arguments, seed, scores, intervals):
    """
    Return the artifact metadata of a run (rank 0): ``scores`` as ``engine.evaluate`` gives them.

    Per-segment tables hold at most ``DETAIL_LIMIT`` series (the pooled table holds every one).
    """
    validation, by_label, pooled = scores
    labels = plan.labels[:DETAIL_LIMIT]
    info = {'data': list(arguments), 'labels': labels, 'seed': seed, **history,
            'data_seen': data_summary(plan, arguments)}
    layout = plan.layout
    splits = recipe.Splits(fit=None, validation=None, test=None, scaler=plan.scaler,
                           channels=layout.channels, d=layout.d, p=layout.p)
    meta = recipe.model_meta(arch, hyperparameters, splits, plan.dt, info)
    meta['validation_rmse_deg_per_step'] = validation
    meta['test_rmse_deg_per_step_by_heading'] = {k: by_label[k]['model'] for k in labels
                                                 if k in by_label}
    meta['baseline_test_rmse_deg_per_step_by_heading'] = {
        name: {k: by_label[k][name] for k in labels if k in by_label}
        for name in pooled if name != 'model'}
    meta['test_rmse_deg_per_step'] = pooled
    meta['intervals'] = intervals
    return meta


def lines(out, meta, history, labels, limit=LIMIT):
    """Return the report of a run: the artifact, the validation RMSE, the ARX ridge, test RMSE."""
    arch, validation = meta['arch'], meta['validation_rmse_deg_per_step']
    labels = labels[:DETAIL_LIMIT]
    out_lines = [f"wrote {out}: {arch} d={meta['d']} p={meta['p']} dt={meta['dt']} "
                 f"channels={','.join(meta['channels'])}; validation RMSE "
                 f'{np.mean(validation):.4f} deg (mean over steps)']
    if 'highway_arx' in history:
        chosen = history['highway_arx']
        out_lines.append(
            f"highway ARX ridge chosen on validation: {chosen['ridge']:g} (validation RMSE "
            f"{chosen['validation_rmse_deg']:.4f} deg); best epoch {history['best_epoch']} "
            f"of {history['epochs_run']}")
    calibration = meta.get('intervals')
    if calibration is not None:
        half = calibration['levels'].get('0.9')
        small = (' (few windows: a rough calibration)' if calibration.get('small_calibration')
                 else '')
        out_lines.append(
            f"intervals: split conformal on {calibration['calibration_data'][0]}{small}, "
            f"scale {calibration['scale']}"
            + (f', 90 % half-width step 1 / p: {half[0]:.4g} / {half[-1]:.4g}' if half else ''))
    by_heading = meta['test_rmse_deg_per_step_by_heading']
    shown = labels[:limit]
    for label in shown:
        if label not in by_heading:
            continue
        row = [f'{arch} {np.mean(by_heading[label]):.4f}']
        for name, scores in meta['baseline_test_rmse_deg_per_step_by_heading'].items():
            row.append(f'{name} {np.mean(scores[label]):.4f}')
        out_lines.append(f"test RMSE deg, {label}: {', '.join(row)}")
    if len(shown) < len(labels):
        out_lines.append(f'... {len(labels) - len(shown)} more series in the artifact metadata')
    row = [f"{arch if name == 'model' else name} {np.mean(scores):.4f}"
           for name, scores in meta['test_rmse_deg_per_step'].items()]
    out_lines.append(f"test RMSE deg, all {len(labels)} series: {', '.join(row)}")
    timing, run = history['timing'], history['distributed']
    out_lines.append(
        f"engine: {run['world_size']} process(es) on {run['device']}, batch "
        f"{run['batch_size_per_process']} x {run['world_size']}, lr {run['learning_rate']:.3g}; "
        f"{timing['windows_per_s']:.0f} windows/s over {history['epochs_run']} epoch(s); "
        f"first pass {timing['catalogue_s'] + timing['arx_statistics_s']:.1f} s, "
        f"total {timing['total_s']:.1f} s")
    return out_lines
