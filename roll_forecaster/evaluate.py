"""
Evaluate: the paper's studies on our data (docs/results.md, JSON, PNG), or score a bag.

``evaluate studies`` regenerates Tables 4-6 and Figs 13-16 on the paper-sized and the benchmark
datasets and can write the shipped models; ``evaluate bag`` runs a model over every window of a
bag offline; ``evaluate live`` compares a node's recorded forecasts with that offline run.
"""

import json
import pathlib
import sys
import time

from matplotlib.figure import Figure
import numpy as np
from roll_forecaster import CHANNELS, cli, intervals
from roll_forecaster.data import grid
from roll_forecaster.data.dataset import load_series
from roll_forecaster.forecast import artifact, studies, training
from roll_forecaster.forecast.models import hyperparameters_of, make_config
from roll_forecaster.ros import install
import torch
from tqdm import tqdm

# The paper's numbers (CFD data, single runs), average RMSE in degrees.
PAPER_TABLE5 = {  # heading -> p -> feature -> RMSE
    '150': {'10': {'roll': 1.17956, 'waves': 1.53057, 'roll+waves': 0.69255},
            '20': {'roll': 1.55123, 'waves': 1.51943, 'roll+waves': 0.92316}},
    '120': {'10': {'roll': 3.47372, 'waves': 3.58599, 'roll+waves': 2.69369},
            '20': {'roll': 5.15763, 'waves': 4.15442, 'roll+waves': 3.43608}},
    '090': {'10': {'roll': 3.03476, 'waves': 4.95515, 'roll+waves': 1.20959},
            '20': {'roll': 4.45659, 'waves': 2.79653, 'roll+waves': 1.46759}},
}
PAPER_TABLE6 = {'150': {'cnn': 1.05856, 'lstm': 0.92316, 'convlstmpnet': 0.80294},
                '120': {'cnn': 3.4442, 'lstm': 3.43608, 'convlstmpnet': 3.22126}}
PAPER_TABLE4 = {'convlstmpnet': 'filters 32,64; hidden units 64', 'lstm': 'hidden units 100',
                'cnn': 'filters 64,64'}
DATASET_NAMES = {'150': '#1 (150°)', '120': '#2 (120°)', '090': '#3 (90°)'}
NAMES = {'cnn': 'CNN', 'lstm': 'LSTM', 'convlstmpnet': 'ConvLSTMPNet',
         'convlstmpnet_highway': 'ConvLSTMPNet+highway', 'arx': 'ARX',
         'persistence': 'persistence'}
DEFAULT_MODELS = {20: 'convlstmpnet_d20_p20.pt', 10: 'convlstmpnet_d10_p10.pt'}
TRACE_SECONDS = 60.0  # Fig. 14 shows at most this much of the test part
SOURCE_MODELS = pathlib.Path(__file__).resolve().parents[1] / 'models'


def read_sets(paper_dir, benchmark_dir):
    """Read the datasets by set and heading, and the benchmark's fresh/short-crested runs."""
    sets = {'paper': {}, 'benchmark': {}}
    for heading in studies.HEADINGS:
        sets['paper'][heading] = load_series(pathlib.Path(paper_dir) / f'paper_{heading}.npz')
        sets['benchmark'][heading] = load_series(
            pathlib.Path(benchmark_dir) / f'bench_{heading}.npz')
    extra = {}
    for kind in ('fresh', 'short'):
        paths = {h: pathlib.Path(benchmark_dir) / f'bench_{kind}_{h}.npz'
                 for h in studies.HEADINGS}
        if all(path.is_file() for path in paths.values()):
            extra[kind] = {h: load_series(path) for h, path in paths.items()}
    return sets, extra


def fmt(stats):
    """'mean ± std' of a summary (deg)."""
    if stats['std'] == 0 and len(stats['per_seed_mean']) == 1:
        return f"{stats['mean']:.4f}"
    return f"{stats['mean']:.4f} ± {stats['std']:.4f}"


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


def ship(benchmark, extra, chosen, shipped, models_dir, settings, data_files):
    """
    Write the chosen all-heading models, d = p = 20 and d = p = 10, to ``models_dir``.

    Each carries per-heading test RMSE per step (and on the unseen benchmark runs if present).
    """
    labels = list(benchmark)
    written = {}
    pathlib.Path(models_dir).mkdir(parents=True, exist_ok=True)
    for p, (module, history, splits) in sorted(shipped.items(), reverse=True):
        info = {'data': data_files, 'labels': labels, 'seed': settings.seeds[0],
                'epochs_run': history['epochs_run'], 'best_epoch': history['best_epoch'],
                'protocol': history['protocol'],
                'selection': 'lowest mean validation RMSE/ARX over headings (d = p = 20)'}
        meta = training.model_meta(chosen, hyperparameters_of(make_config(chosen)), splits,
                                   benchmark[labels[0]].dt, info)
        meta['validation_rmse_deg_per_step'] = training.rmse_deg_per_step(
            training.predict(module, splits.validation.x), splits.validation.y).tolist()
        scores = studies.shipped_scores(module, splits, labels, extra)
        for kind, by_heading in scores.items():
            meta[f'{kind}_rmse_deg_per_step_by_heading'] = {
                heading: entry['model'] for heading, entry in by_heading.items()}
        meta['baselines_rmse_deg_per_step'] = {
            kind: {heading: {k: v for k, v in entry.items() if k != 'model'}
                   for heading, entry in by_heading.items()}
            for kind, by_heading in scores.items()}
        path = pathlib.Path(models_dir) / DEFAULT_MODELS[p]
        artifact.save(module, meta, path)
        written[str(p)] = {'path': str(path), 'arch': chosen, 'scores': scores}
    return written


def ship_per_heading(benchmark, extra, per_heading, models_dir, benchmark_dir, seed):
    """
    Write the per-heading highway models of Study II (first seed), for a known wave direction.

    ``export.model_for_heading`` selects among them; each is scored beside ARX and persistence
    on its own heading's test part and unseen runs.
    """
    written = {}
    for heading, (module, history, splits) in per_heading.items():
        labels = [heading]
        info = {'data': [str(pathlib.Path(benchmark_dir) / f'bench_{heading}.npz')],
                'labels': labels, 'seed': seed,
                'epochs_run': history['epochs_run'], 'best_epoch': history['best_epoch'],
                'protocol': history['protocol'],
                'selection': 'per-heading model of Study II; select with '
                             'export.model_for_heading(relative wave direction)'}
        arch = 'convlstmpnet_highway'
        meta = training.model_meta(arch, hyperparameters_of(make_config(arch)), splits,
                                   benchmark[heading].dt, info)
        meta['heading_deg'] = float(heading)
        meta['validation_rmse_deg_per_step'] = training.rmse_deg_per_step(
            training.predict(module, splits.validation.x), splits.validation.y).tolist()
        own = {kind: {heading: runs[heading]} for kind, runs in extra.items()}
        scores = studies.shipped_scores(module, splits, labels, own)
        for kind, by_heading in scores.items():
            meta[f'{kind}_rmse_deg_per_step_by_heading'] = {
                h: entry['model'] for h, entry in by_heading.items()}
        path = pathlib.Path(models_dir) / artifact.PER_HEADING_MODELS[float(heading)]
        artifact.save(module, meta, path)
        written[heading] = {'path': str(path), 'arch': arch, 'scores': scores}
    return written


def run_studies(args):
    """Run all studies; return the results dict (JSON-ready) and the figure inputs."""
    settings = studies.Settings.quick() if args.quick else studies.Settings()
    sets, extra = read_sets(args.paper_dir, args.benchmark_dir)
    per_set = len(studies.HEADINGS) * len(settings.seeds) * (
        len(settings.horizons) * len(studies.FEATURES) + len(studies.STUDY2_ARCHS) - 1)
    total = len(sets) * per_set + studies.count_cv(sets['paper'], settings) + 5
    results = {'settings': settings.as_dict(), 'command': args.command_line, 'jobs': args.jobs,
               'datasets': {name: {h: dict(s.scenario, samples=len(s.time))
                                   for h, s in data.items()} for name, data in sets.items()}}
    figures = {}
    start = time.perf_counter()
    with tqdm(total=total, desc='studies', unit='run') as bar, studies.Trainer(
            args.jobs, lambda: bar.update(1)) as trainer:
        bar.set_postfix(stage='Table 4 CV')
        results['table4'] = studies.cross_validate(sets['paper'], settings, trainer)
        for name, data in sets.items():
            protocol = settings.paper_protocol if name == 'paper' else settings.benchmark_protocol
            bar.set_postfix(stage=f'Study I {name}')
            results.setdefault('study1', {})[name], traces1 = studies.study_one(
                data, settings, protocol, trainer)
            bar.set_postfix(stage=f'Study II {name}')
            results.setdefault('study2', {})[name], traces2, per_heading = studies.study_two(
                data, settings, protocol, trainer, (results['study1'][name], traces1))
            figures[name] = (traces1, traces2)
        bar.set_postfix(stage='all-heading models')
        table, chosen, shipped = studies.all_heading_models(
            sets['benchmark'], settings, settings.benchmark_protocol, trainer)
        results['all_headings'], results['all_headings_chosen'] = table, chosen
    if args.models_dir:
        data_files = [str(pathlib.Path(args.benchmark_dir) / f'bench_{h}.npz')
                      for h in studies.HEADINGS]
        results['shipped'] = ship(sets['benchmark'], extra, chosen, shipped, args.models_dir,
                                  settings, data_files)
        results['shipped_per_heading'] = ship_per_heading(
            sets['benchmark'], extra, per_heading, args.models_dir, args.benchmark_dir,
            settings.seeds[0])
        calibration = sorted(pathlib.Path(args.intervals_dir).glob('calib_*.npz'))
        if calibration:  # the shipped models carry their forecast intervals
            for path in sorted(pathlib.Path(args.models_dir).glob('*.pt')):
                intervals.calibrate_file(path, calibration)
    results['wall_time_s'] = time.perf_counter() - start
    return results, figures, sets['benchmark']['150'].dt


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


def describe(hyperparameters):
    """Hyperparameters as the paper writes them: 'filters 32,64; hidden units 64'."""
    parts = []
    if 'filters' in hyperparameters:
        parts.append('filters ' + ','.join(str(f) for f in hyperparameters['filters']))
    for key in ('lstm_units', 'units'):
        if key in hyperparameters:
            parts.append(f'hidden units {hyperparameters[key]}')
    return '; '.join(parts)


def stopping(settings):
    """Describe the early-stopping limits of the paper-sized and benchmark runs."""
    texts = []
    for name, key in (('paper-sized', 'paper_protocol'), ('benchmark', 'benchmark_protocol')):
        protocol = settings[key]
        text = (f"{name} data at most {protocol['max_epochs']} epochs, patience "
                f"{protocol['patience']}")
        if protocol['max_fit_windows']:
            text += (f", at most {protocol['max_fit_windows']} training windows per run "
                     '(every k-th origin)')
        texts.append(text)
    return '; '.join(texts)


def ratios(pairs):
    """'#1 (150°) 1.23, ...' for {heading: (numerator, denominator)}."""
    return ', '.join(f'{DATASET_NAMES[h]} {a / b:.2f}' for h, (a, b) in pairs.items())


def findings(results):
    """Statements read off the tables (computed, so they always match the numbers)."""
    lines = ['## What the numbers say', '']
    paper_archs = ('cnn', 'lstm', 'convlstmpnet')
    for name in results['study1']:
        study1, study2 = results['study1'][name], results['study2'][name]
        cases = [(h, p) for h in study1 for p in study1[h]]
        both_best = [(h, p) for h, p in cases
                     if min(study1[h][p], key=lambda f: study1[h][p][f]['lstm']['mean'])
                     == 'roll+waves']
        lines.append(f'- {name} data, Study I: LSTM with roll + waves is the best feature space '
                     f'in {len(both_best)} of {len(cases)} cases (paper: 6 of 6).')
        best_net = [h for h in study2 if min(paper_archs, key=lambda a: study2[h][a]['mean'])
                    == 'convlstmpnet']
        lines.append(f'- {name} data, Study II: ConvLSTMPNet is the best of CNN/LSTM/'
                     f'ConvLSTMPNet in {len(best_net)} of {len(study2)} headings (paper: 2 of 2).')
        best = {h: min(study2[h][a]['mean'] for a in paper_archs) for h in study2}
        lines.append(f"- {name} data: best paper network's RMSE / ARX's: "
                     + ratios({h: (best[h], study2[h]['arx']['mean']) for h in study2})
                     + ' (> 1: ARX is better).')
        lines.append(f'- {name} data: ConvLSTMPNet+highway RMSE / ARX: ' + ratios(
            {h: (study2[h]['convlstmpnet_highway']['mean'], study2[h]['arx']['mean'])
             for h in study2}) + '.')
    table = results['all_headings']
    plain, unbalanced = table.get('convlstmpnet'), table.get('convlstmpnet (unbalanced loss)')
    if plain and unbalanced:
        scores = {h: (np.mean(unbalanced['test_rmse_deg_per_step_by_heading'][h]),
                      np.mean(values))
                  for h, values in plain['test_rmse_deg_per_step_by_heading'].items()}
        lines.append('- One model for all headings: unbalanced / balanced loss RMSE per '
                     f'heading: {ratios(scores)}.')
    return lines + ['']


def markdown(results):
    """docs/results.md from the results dict."""
    lines = ["# Results: the paper's studies on our simulated data", '',
             'Generated by `evaluate studies` from the runs it made; do not edit by hand.', '',
             f"Command: `{results['command']}`  ", f"Wall time: {results['wall_time_s']:.0f} s "
             f"({results['wall_time_s'] / 60:.1f} min) on this machine.", '',
             "**The data differ from the paper's.** The paper trained on STAR-CCM+ URANS CFD of "
             "a scaled KCS in sea state 7 (80 s per heading). Ours come from this package's "
             'physics-based simulator (`simulate`, see its validation): the paper-sized sets '
             'are 80 s, noise-free, like the CFD; the benchmark sets are longer runs with '
             "sensor noise, where conclusions are decided. The paper's numbers are shown "
             'beside ours for orientation only, not as a like-for-like comparison.', '',
             'Protocol: chronological 8:2 train/test split per run; validation slice for early '
             'stopping = last 20 % of the training part; min-max scaling to (0, 1) fitted on the '
             'training part; d = p; Adam (lr 1e-3), batch 50, MSE. Networks: mean ± std over '
             f"seeds {', '.join(str(s) for s in results['settings']['seeds'])}. ARX (least "
             'squares on the same window) and persistence (last roll held) are fitted/evaluated '
             'on the same splits and windows. RMSE in degrees, averaged over the horizon unless '
             'per step. Early stopping: ' + stopping(results['settings']) + '.', '']
    lines += ['## Table 4: rolling-origin cross-validation (paper-sized data, roll + waves, '
              'd = p = 20)', '',
              f"Training part cut into {results['settings']['cv_blocks']} blocks; round k trains "
              'on blocks 1..k and tests on block k+1 (paper Fig. 11); score = mean test MSE '
              '(deg²) over the rounds on dataset(s) '
              + ', '.join(DATASET_NAMES[h] for h in results['settings']['cv_headings'])
              + f", seed {results['settings']['seeds'][0]}; "
              f"{results['settings']['cv_protocol']['max_epochs']} epochs at most.", '',
              "| model | paper's choice | our CV optimum | MSE (deg²) of optimum | MSE of "
              "paper's choice |", '| --- | --- | --- | --- | --- |']
    for arch, row in results['table4'].items():
        paper = next((c['mse_deg2'] for c in row['candidates']
                      if all(row['paper'].get(k) == v for k, v in c['hyperparameters'].items())),
                     None)
        best = min(c['mse_deg2'] for c in row['candidates'])
        lines.append(f"| {NAMES[arch]} | {PAPER_TABLE4[arch]} | {describe(row['best'])} | "
                     f'{best:.4f} | '
                     f"{'not in grid' if paper is None else f'{paper:.4f}'} |")
    lines += ['', "The studies below use the paper's architectures (its Table 4), "
              "so that they test the paper's claims.", '']
    for name in results['study1']:
        lines += [f'## Table 5 ({name} data): LSTM by feature space, average RMSE (deg)', '',
                  '| dataset | p | LSTM roll | LSTM waves | LSTM roll + waves | ARX roll | '
                  'ARX waves | ARX roll + waves | persistence | paper LSTM: roll / waves / both |',
                  '| --- ' * 10 + '|']
        for heading, by_p in results['study1'][name].items():
            for p, row in by_p.items():
                paper = PAPER_TABLE5[heading][p]
                lines.append(
                    f"| {DATASET_NAMES[heading]} | {p} | {fmt(row['roll']['lstm'])} | "
                    f"{fmt(row['waves']['lstm'])} | {fmt(row['roll+waves']['lstm'])} | "
                    f"{fmt(row['roll']['arx'])} | {fmt(row['waves']['arx'])} | "
                    f"{fmt(row['roll+waves']['arx'])} | {fmt(row['roll']['persistence'])} | "
                    f"{paper['roll']} / {paper['waves']} / {paper['roll+waves']} |")
        lines += ['', f'Figures: `figures/res_fig13_{name}_p10.png`, '
                  f'`figures/res_fig13_{name}_p20.png`, `figures/res_fig14_{name}.png`.', '']
    for name in results['study2']:
        columns = [NAMES[k] for k in results['study2'][name]['150']]
        lines += [f'## Table 6 ({name} data): models, roll + waves, p = 20, average RMSE (deg)',
                  '', '| dataset | ' + ' | '.join(columns) + ' | paper: CNN / LSTM / '
                  'ConvLSTMPNet |', '| --- ' * (len(results['study2'][name]['150']) + 2) + '|']
        for heading, row in results['study2'][name].items():
            paper = PAPER_TABLE6.get(heading)
            paper_text = (f"{paper['cnn']} / {paper['lstm']} / {paper['convlstmpnet']}"
                          if paper else 'not reported')
            lines.append(f'| {DATASET_NAMES[heading]} | '
                         + ' | '.join(fmt(v) for v in row.values()) + f' | {paper_text} |')
        lines += ['', f'Figures: `figures/res_fig15_{name}.png`, '
                  f'`figures/res_fig16_{name}.png`.', '']
    lines += ['## One model for all headings (benchmark data, d = p = 20, roll + waves)', '',
              'Nothing tells a single model the heading, and one scaler lets the large 90° '
              'motions dominate an unweighted loss. Fix used: a heading-balanced loss (each '
              "run's windows weighted by 1/variance of its normalised roll, so every heading "
              'counts equally). Candidates trained once (seed '
              f"{results['settings']['seeds'][0]}) on all three headings; the shipped "
              'architecture is the balanced one with the lowest mean validation RMSE/ARX over '
              f"headings: **{results['all_headings_chosen']}**.", '',
              '| model | ' + ' | '.join(DATASET_NAMES[h] for h in studies.HEADINGS)
              + ' | validation RMSE / ARX per heading |', '| --- ' * 5 + '|']
    for name, entry in results['all_headings'].items():
        scores = entry['test_rmse_deg_per_step_by_heading']
        ratio = entry.get('validation_rmse_over_arx_by_heading')
        ratio_text = ', '.join(f'{v:.2f}' for v in ratio.values()) if ratio else '1 (reference)'
        lines.append(f'| {name} | ' + ' | '.join(f'{np.mean(scores[h]):.4f}'
                                                 for h in studies.HEADINGS)
                     + f' | {ratio_text} |')
    per_heading = results['study2']['benchmark']
    for arch in ('convlstmpnet', 'convlstmpnet_highway'):
        lines.append(f'| per-heading {NAMES[arch]} (Study II, mean over seeds) | '
                     + ' | '.join(fmt(per_heading[h][arch]) for h in studies.HEADINGS) + ' | |')
    lines += ['', 'Test RMSE (deg, 20-step mean) on the benchmark test parts. Figure: '
              '`figures/res_headings.png`.', '']
    if 'shipped' in results:
        lines += ['## Shipped models (`models/`)', '',
                  'One model for all headings each, seed '
                  f"{results['settings']['seeds'][0]}, heading-balanced loss. Mean RMSE (deg) "
                  'over the horizon; ARX fitted on the same pooled training windows. "test": '
                  'the benchmark test parts; "fresh": unseen runs with fresh seeds; "short": '
                  'short-crested runs (never trained on).', '',
                  '| model | data | heading | model | ARX | persistence |', '| --- ' * 6 + '|']
        entries = list(results['shipped'].values()) + list(
            results.get('shipped_per_heading', {}).values())
        for entry in entries:
            for kind, by_heading in entry['scores'].items():
                for heading, row in by_heading.items():
                    lines.append(f"| `{pathlib.Path(entry['path']).name}` ({entry['arch']}) | "
                                 f'{kind} | {DATASET_NAMES.get(heading, heading)} | '
                                 + ' | '.join(f'{np.mean(row[k]):.4f}'
                                              for k in ('model', 'arx', 'persistence')) + ' |')
        lines.append('')
        if 'shipped_per_heading' in results:
            lines += ['Default: `convlstmpnet_d20_p20.pt` (any heading, nothing to set). Where '
                      'the relative wave direction is known (wave radar, hindcast), the '
                      'per-heading models `convlstmpnet_d20_p20_h{150,120,090}.pt` are better '
                      '(table above); `roll_forecaster.export.model_for_heading(heading_deg)` '
                      'picks the nearest trained heading for waves from port (0-180°); pass it '
                      "as the node's `model_path`.", '']
    lines += findings(results)
    lines += ['## Closing note: per heading, benchmark set, p = 20, 20-step mean RMSE (deg)', '',
              '| heading | ' + ' | '.join(NAMES[k] for k in per_heading['150']) + ' |',
              '| --- ' * (len(per_heading['150']) + 1) + '|']
    for heading, row in per_heading.items():
        lines.append(f'| {DATASET_NAMES[heading]} | ' + ' | '.join(fmt(v) for v in row.values())
                     + ' |')
    lines += ['', f"Full reproduction: `{results['command']}` took "
              f"{results['wall_time_s']:.0f} s ({results['wall_time_s'] / 60:.1f} min).", '']
    return '\n'.join(lines)


def closing_lines(results):
    """Return the closing note as printed lines."""
    rows = []
    for heading, row in results['study2']['benchmark'].items():
        rows.append(f'benchmark {DATASET_NAMES[heading]} 20-step mean RMSE deg: '
                    + ', '.join(f'{NAMES[k]} {fmt(v)}' for k, v in row.items()))
    rows.append(f"wall time {results['wall_time_s']:.0f} s")
    return rows


def studies_command(args):
    """Run the studies and write results.md, results.json and the figures."""
    results, figures, dt = run_studies(args)
    out = pathlib.Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_figures(out, figures, results, dt)
    (out / 'results.json').write_text(json.dumps(results, indent=1))
    (out / 'results.md').write_text(
        markdown(results) + intervals.results_section(out / 'intervals.json'))
    for line in closing_lines(results):
        print(line)


def report_command(args):
    """Write results.md again from results.json (no training)."""
    results = json.loads(pathlib.Path(args.results).read_text())
    pathlib.Path(args.out).write_text(markdown(results) + intervals.results_section(
        pathlib.Path(args.results).with_name('intervals.json')))
    for line in closing_lines(results):
        print(line)


def print_scores(result, prefix=''):
    """Print every per-step RMSE (deg) found in a scoring dict."""
    if 'rmse_deg_per_step' in result:
        steps = ' '.join(f'{v:.4f}' for v in result['rmse_deg_per_step'])
        mean = np.mean(result['rmse_deg_per_step'])
        print(f'{prefix}RMSE deg per step: {steps} (mean {mean:.4f})')
    for key, value in result.items():
        if isinstance(value, dict):
            print_scores(value, f'{prefix}{key}: ')


def bag_command(args):
    """Score the live forecaster over a bag: the adaptive mixture, or one model (--model)."""
    from roll_forecaster.forecast import scoring
    if args.model:
        print_scores(scoring.score_bag_offline(args.model, args.bag))
        return
    experts, settings = adaptive_setup(args)
    result = scoring.score_adaptive(args.bag, experts, settings)
    print(scoring.adaptive_table(result))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1) + '\n')


def adaptive_setup(args):
    """Return (expert paths, live.Settings) of the node's adaptive forecaster from the options."""
    from roll_forecaster.forecast import live
    if args.no_experts:
        experts = []
    else:
        experts = args.experts or [install.shipped_model(name) for name in live.SHIPPED_EXPERTS]
    settings = live.Settings(
        rls_expert=not args.no_rls, rls_stacked=not args.no_rls, rls_long=not args.no_rls,
        interval_level=args.interval_level, channels=tuple(args.channels.split(',')),
        dt=args.dt, lookback=args.lookback, horizon=args.horizon, gap_factor=args.gap_factor,
        max_input_staleness=args.max_gap)
    return experts, settings


def live_command(args):
    """Compare a node's recorded forecasts with the offline run over the same inputs."""
    from roll_forecaster.forecast import scoring
    if args.model:
        print_scores(scoring.score_live(args.recorded, args.inputs, args.model))
        return
    experts, settings = adaptive_setup(args)
    result = scoring.score_live_adaptive(args.recorded, args.inputs, experts, settings)
    print(scoring.adaptive_table(result))
    print(f"live forecasts {result['live_forecasts']} of {result['eligible_ticks']} eligible "
          f"ticks ({100 * result['fraction_forecast']:.1f} %); largest |live - offline| "
          f"{result['max_abs_diff_rad']:.3g} rad; median publish-to-forecast latency "
          f"{result['latency_ms_median']:.2f} ms; intervals recorded: "
          f"{result['intervals_recorded']}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1) + '\n')


@cli.run_main
def main(argv=None):
    """Command line: ``evaluate studies|bag|live`` (see --help of each)."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    commands = parser.add_subparsers(dest='command', required=True)
    run = commands.add_parser('studies', help='Tables 4-6, Figs 13-16, docs/results.md',
                              formatter_class=parser.formatter_class)
    run.add_argument('--paper-dir', default='datasets/paper', help='paper_{150,120,090}.npz')
    run.add_argument('--benchmark-dir', default='datasets/benchmark',
                     help='bench_{150,120,090}.npz (+ bench_fresh_*, bench_short_*)')
    run.add_argument('--out-dir', default='docs', help='results.md, results.json, figures/')
    run.add_argument('--models-dir', help='also write the shipped models here (models)')
    run.add_argument('--intervals-dir', default='datasets/intervals',
                     help='calib_*.npz (simulate --preset intervals) to calibrate shipped models')
    run.add_argument('--quick', action='store_true', help='one seed, two epochs (tests)')
    run.add_argument('--jobs', type=int, default=1,
                     help='worker processes (one thread each); results do not depend on it')
    report = commands.add_parser('report', help='write results.md again from results.json',
                                 formatter_class=parser.formatter_class)
    report.add_argument('--results', default='docs/results.json')
    report.add_argument('--out', default='docs/results.md')
    bag = commands.add_parser(
        'bag', help="run the live forecaster over a bag (the node's adaptive mixture by "
        'default) and score its second half beside each expert, ARX fitted on the first half '
        'and persistence; --model: one model over every window',
        formatter_class=parser.formatter_class)
    bag.add_argument('bag', help='rosbag2 bag with the model inputs')
    bag.add_argument('--model', help='score this one model (static) instead of the mixture')
    live = commands.add_parser('live', help='score recorded live forecasts of the node')
    live.add_argument('recorded', help='bag recorded from the node (roll_forecast topics)')
    live.add_argument('inputs', help='the input bag replayed into the node')
    live.add_argument('--model', help='the node ran this one model (model_path); default: '
                      'the adaptive mixture, as the node by default')
    for sub in (bag, live):
        sub.add_argument('--experts', nargs='+', help='expert model files (default: the '
                         'shipped all-heading and per-heading models, as the node)')
        sub.add_argument('--no-rls', action='store_true', help='without the RLS experts')
        sub.add_argument('--no-experts', action='store_true',
                         help='no model: the in-situ RLS experts alone (expert_models:=[])')
        sub.add_argument('--channels', default=','.join(CHANNELS),
                         help="inputs the vessel may have (the node's channels; roll_rate too)")
        sub.add_argument('--dt', type=float, default=0.1, help='grid step without a model [s]')
        sub.add_argument('--lookback', type=int, default=20, help='RLS look-back without a model')
        sub.add_argument('--horizon', type=int, default=20, help='forecast steps without a model')
        sub.add_argument('--gap-factor', type=float, default=grid.GAP_FACTOR,
                         help='a spacing above this many nominal intervals is a dropout')
        sub.add_argument('--max-gap', type=float, default=grid.DEFAULT_MAX_GAP,
                         help="the gap rule's ceiling [s] (the node's max_input_staleness)")
        sub.add_argument('--interval-level', type=float, default=0.9)
        sub.add_argument('--json', help='also write the scores here')
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.command_line = 'evaluate ' + ' '.join(sys.argv[1:] if argv is None else argv)
    {'studies': studies_command, 'report': report_command, 'bag': bag_command,
     'live': live_command}[args.command](args)


if __name__ == '__main__':
    sys.exit(main())
