"""
The report of ``evaluate studies``: docs/results.md and results.json from the results dict.

This module owns the paper's published numbers (``PAPER_TABLE4``-``PAPER_TABLE6``), the names
the tables and figures give the datasets and models (``DATASET_NAMES``, ``NAMES``), the markdown
of Tables 4-6, the all-headings and shipped-model tables, the findings read off them and the
closing note (``markdown``, ``closing_lines``), and the writing of results.json / results.md
with the interval-coverage section (``evaluation.interval_report.results_section``). It formats
the dictionaries that ``evaluation.study_run`` returns; it trains and measures nothing. The
figures are ``evaluation.study_figures``.
"""

import json
import pathlib

import numpy as np
from roll_forecaster.evaluation import interval_report, studies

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


def fmt(stats):
    """'mean ± std' of a summary (deg)."""
    if stats['std'] == 0 and len(stats['per_seed_mean']) == 1:
        return f"{stats['mean']:.4f}"
    return f"{stats['mean']:.4f} ± {stats['std']:.4f}"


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
                      '(table above); '
                      '`roll_forecaster.training.artifact.model_for_heading(heading_deg)` '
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


def write_markdown(path, results, intervals_json, extra=()):
    """Write results.md: ``markdown``, the ``extra`` lines, intervals_json's coverage section."""
    text = markdown(results) + ('\n'.join(extra) + '\n' if extra else '')
    pathlib.Path(path).write_text(text + interval_report.results_section(intervals_json))


def write(out_dir, results, extra=()):
    """Write results.json and results.md (with intervals.json's section) to ``out_dir``."""
    out = pathlib.Path(out_dir)
    (out / 'results.json').write_text(json.dumps(results, indent=1))
    write_markdown(out / 'results.md', results, out / 'intervals.json', extra)


def rewrite(results_json, out, sections=lambda results: ()):
    """
    Write results.md to ``out`` again from results.json (no training); return the results.

    ``sections(results)`` gives the extra lines (the before/after section, ``study_change``).
    """
    results = json.loads(pathlib.Path(results_json).read_text())
    write_markdown(out, results, pathlib.Path(results_json).with_name('intervals.json'),
                   sections(results))
    return results
