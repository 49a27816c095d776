"""
The figures of ``evaluate studies``: docs/figures/res_*.png, drawn with matplotlib.

This module owns Figs 13-16 of the paper on our data (per-step RMSE curves, consecutive
forecasts against the actual roll, forecasts at four test origins) and the per-heading bar chart
of the models for all headings (``write_figures``). It draws the results dict and the traces
that ``evaluation.study_run`` returns; the names it gives datasets and models are
``evaluation.report``'s.
"""

import pathlib

from matplotlib.figure import Figure
import numpy as np
from roll_forecaster.evaluation import studies
from roll_forecaster.evaluation.report import DATASET_NAMES, NAMES

TRACE_SECONDS = 60.0  # Fig. 14 shows at most this much of the test part


def plot_curves(path, panels, title):
    """Per-step RMSE curves, one panel per dataset: panels = {heading: {label: summary}}."""
    figure = Figure(figsize=(5 * len(panels), 3.8))
    axes = figure.subplots(1, len(panels), squeeze=False)
    for axis, (heading, curves) in zip(axes[0], panels.items()):
        for label, stats in curves.items():
            mean, std = np.array(stats['per_step_mean']), np.array(stats['per_step_std'])
            steps = np.arange(1, len(mean) + 1)
            line, = axis.plot(steps, mean, marker='.', label=label,
                              linestyle='--' if label in ('ARX', 'persistence') else '-')
            axis.fill_between(steps, mean - std, mean + std, alpha=0.2, color=line.get_color())
        axis.set_title(f'dataset {DATASET_NAMES[heading]}')
        axis.set_xlabel('prediction step')
        axis.set_ylabel('RMSE [deg]')
        axis.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=90)


def plot_traces(path, panels, title, dt):
    """Forecast vs actual over the test part: consecutive p-step forecasts (Fig. 14 style)."""
    figure = Figure(figsize=(10, 2.6 * len(panels)))
    axes = figure.subplots(len(panels), 1, squeeze=False)
    for axis, (heading, (forecasts, actual)) in zip(axes[:, 0], panels.items()):
        p = actual.shape[1]
        starts = np.arange(0, min(len(actual), int(round(TRACE_SECONDS / dt))), p)
        time_axis = (np.arange(len(starts) * p)) * dt
        axis.plot(time_axis, np.degrees(actual[starts].ravel()), 'k', label='actual')
        for label, forecast in forecasts.items():
            axis.plot(time_axis, np.degrees(forecast[starts].ravel()), '--', label=label)
        axis.set_title(f'dataset {DATASET_NAMES[heading]}')
        axis.set_ylabel('roll [deg]')
    axes[-1, 0].set_xlabel('time in test part [s]')
    axes[0, 0].legend(fontsize=7, ncol=5)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=90)


def plot_origins(path, forecasts, actual, dt, title):
    """Fig. 16: 20-step forecasts of each model at four origins in the test part."""
    figure = Figure(figsize=(16, 3.5))
    axes = figure.subplots(1, 4, sharey=True)
    for axis, origin in zip(axes, studies.origins(len(actual))):
        steps = np.arange(1, actual.shape[1] + 1) * dt
        axis.plot(steps, np.degrees(actual[origin]), 'k', label='actual')
        for label, forecast in forecasts.items():
            axis.plot(steps, np.degrees(forecast[origin]), '--', label=label)
        axis.set_title(f'origin: test window {origin}')
        axis.set_xlabel('time ahead [s]')
    axes[0].set_ylabel('roll [deg]')
    axes[-1].legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=90)


def plot_headings(path, table, per_heading):
    """Per-heading 20-step mean RMSE: all-heading models against per-heading ones and ARX."""
    labels = list(studies.HEADINGS)
    rows = {name: [np.mean(entry['test_rmse_deg_per_step_by_heading'][h]) for h in labels]
            for name, entry in table.items()}
    rows.update({f'per-heading {NAMES[arch]} (Study II)': [per_heading[h][arch]['mean']
                                                           for h in labels]
                 for arch in ('convlstmpnet', 'convlstmpnet_highway')})
    figure = Figure(figsize=(9, 4))
    axis = figure.subplots()
    width = 0.8 / len(rows)
    for k, (name, values) in enumerate(rows.items()):
        axis.bar(np.arange(len(labels)) + k * width, values, width, label=name)
    axis.set_xticks(np.arange(len(labels)) + 0.4 - width / 2)
    axis.set_xticklabels([DATASET_NAMES[h] for h in labels])
    axis.set_ylabel('20-step mean RMSE [deg]')
    axis.set_yscale('log')
    axis.legend(fontsize=7)
    axis.set_title('One model for all headings (benchmark test parts)')
    figure.tight_layout()
    figure.savefig(path, dpi=90)


def write_figures(out_dir, figures, results, dt):
    """Write the PNG figures of the studies (res_*.png)."""
    folder = pathlib.Path(out_dir) / 'figures'
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (traces1, traces2) in figures.items():
        study1 = results['study1'][name]
        for p in ('10', '20'):
            panels = {h: {**{f'LSTM {f}': study1[h][p][f]['lstm'] for f in studies.FEATURES},
                          'ARX': study1[h][p]['roll+waves']['arx'],
                          'persistence': study1[h][p]['roll']['persistence']}
                      for h in study1 if p in study1[h]}
            if panels:
                path = folder / f'res_fig13_{name}_p{p}.png'
                plot_curves(path, panels, f'Fig. 13 on our {name} data: LSTM per feature '
                            f'space, p = {p} (mean ± std over seeds)')
                written.append(path)
        trace_panels = {h: ({f'LSTM {f}': traces1[h]['20'][f][0] for f in studies.FEATURES},
                            traces1[h]['20']['roll+waves'][1])
                        for h in traces1 if '20' in traces1[h]}
        if trace_panels:
            path = folder / f'res_fig14_{name}.png'
            plot_traces(path, trace_panels, f'Fig. 14 on our {name} data: consecutive 20-step '
                        'forecasts (seed 0) vs actual roll, start of the test part', dt)
            written.append(path)
        study2 = results['study2'][name]
        panels = {h: {NAMES[k]: v for k, v in study2[h].items()} for h in study2}
        path = folder / f'res_fig15_{name}.png'
        plot_curves(path, panels, f'Fig. 15 on our {name} data: per-step RMSE, roll + waves, '
                    'p = 20 (mean ± std over seeds)')
        written.append(path)
        forecasts, actual = traces2['120']
        path = folder / f'res_fig16_{name}.png'
        plot_origins(path, {NAMES[k]: v for k, v in forecasts.items() if k != 'persistence'},
                     actual, dt, f'Fig. 16 on our {name} data, dataset #2 (120°): '
                     '20-step forecasts at four origins (seed 0)')
        written.append(path)
    path = folder / 'res_headings.png'
    plot_headings(path, results['all_headings'], results['study2']['benchmark'])
    written.append(path)
    return written
