"""
Before and after: two runs of ``evaluate studies`` side by side, and the paper's claims on each.

When the data change (a simulator change, issue 32), the studies run again and the question is
not only how each number moved but whether the paper's qualitative claims still hold. This
module reads two results dicts (results.json of each run) and writes one markdown section:
Table 5 (LSTM by feature space) and Table 6 (the three networks, the highway variant, ARX) as
"before → after" with the seed spread (mean ± std over the seeds), and the claims, each counted
on both runs (``claims``): roll + waves the best feature space for the LSTM, roll alone better
than waves alone, ConvLSTMPNet the best of CNN / LSTM / ConvLSTMPNet and ahead of each beyond
one seed standard deviation, the best network against ARX. It formats; it trains nothing.
"""

from roll_forecaster.evaluation.report import DATASET_NAMES, fmt, NAMES, PAPER_TABLE5, PAPER_TABLE6

PAPER_ARCHS = ('cnn', 'lstm', 'convlstmpnet')
FEATURES = ('roll', 'waves', 'roll+waves')


def _best(row, keys, score):
    return min(keys, key=lambda k: score(row[k]))


def claims(results, name):
    """
    Count the paper's claims on one data set (``name``: 'paper' or 'benchmark') of a run.

    Returns [(claim, count, cases, paper's count or None, failing)]: how many (heading, p)
    cases or headings bear the claim out, and the names of those that do not.
    """
    study1, study2 = results['study1'][name], results['study2'][name]
    cases = [(h, p) for h in study1 for p in study1[h]]
    lstm = {(h, p): {f: study1[h][p][f]['lstm'] for f in FEATURES} for h, p in cases}
    paper5 = {(h, p): PAPER_TABLE5[h][p] for h, p in cases}
    headings = list(study2)
    paper6 = [h for h in headings if h in PAPER_TABLE6]
    paper_conv_best = sum(min(PAPER_ARCHS, key=lambda a: PAPER_TABLE6[h][a]) == 'convlstmpnet'
                          for h in paper6)

    def clear_win(h, other):
        conv, rival = study2[h]['convlstmpnet'], study2[h][other]
        return conv['mean'] + conv['std'] < rival['mean'] - rival['std']

    by_case = [
        ('LSTM: roll + waves is the best feature space', cases, lambda c: _best(
            lstm[c], FEATURES, lambda s: s['mean']) == 'roll+waves', len(cases)),
        ('LSTM: roll alone beats waves alone', cases,
         lambda c: lstm[c]['roll']['mean'] < lstm[c]['waves']['mean'],
         sum(paper5[c]['roll'] < paper5[c]['waves'] for c in cases)),
        ('ConvLSTMPNet is the best of CNN / LSTM / ConvLSTMPNet', headings,
         lambda h: _best(study2[h], PAPER_ARCHS, lambda s: s['mean']) == 'convlstmpnet',
         f'{paper_conv_best} of {len(paper6)}'),
        ('ConvLSTMPNet beats the LSTM by more than one seed std each', headings,
         lambda h: clear_win(h, 'lstm'), None),
        ('ConvLSTMPNet beats the CNN by more than one seed std each', headings,
         lambda h: clear_win(h, 'cnn'), None),
        ('the best of the paper networks beats ARX (same windows)', headings,
         lambda h: min(study2[h][a]['mean'] for a in PAPER_ARCHS) < study2[h]['arx']['mean'],
         None),
    ]
    out = []
    for claim, over, holds, paper in by_case:
        failing = [_case_name(c) for c in over if not holds(c)]
        out.append((claim, len(over) - len(failing), len(over), paper, failing))
    return out


def _case_name(case):
    if isinstance(case, tuple):
        return f'{DATASET_NAMES[case[0]]} p = {case[1]}'
    return DATASET_NAMES[case]


def _arrow(before, after):
    return f'{fmt(before)} → {fmt(after)}'


def markdown(before, after, before_label):
    """Return the before/after section (markdown lines) of two results dicts."""
    lines = [f'## Before and after: {before_label}', '',
             f"Before: `{before['command']}` on the data of that time; after: this run "
             f"(`{after['command']}`). Mean ± std over seeds "
             f"{', '.join(str(s) for s in after['settings']['seeds'])} (the seed spread), "
             'average RMSE over the horizon in degrees. The data changed between the runs, so '
             'a number that moves says as much about the sea as about the model: read the '
             'ratios to ARX and the claims below, which compare models on the same data.', '']
    for name in after['study1']:
        if name not in before.get('study1', {}):
            continue
        lines += [f'### Table 5 ({name} data), LSTM by feature space: before → after', '',
                  '| dataset | p | LSTM roll | LSTM waves | LSTM roll + waves | '
                  'ARX roll + waves |', '| --- ' * 6 + '|']
        for heading, by_p in after['study1'][name].items():
            for p, row in by_p.items():
                old = before['study1'][name][heading][p]
                lines.append(f'| {DATASET_NAMES[heading]} | {p} | '
                             + ' | '.join(_arrow(old[f]['lstm'], row[f]['lstm'])
                                          for f in FEATURES)
                             + ' | ' + _arrow(old['roll+waves']['arx'], row['roll+waves']['arx'])
                             + ' |')
        keys = [k for k in after['study2'][name]['150'] if k != 'persistence']
        lines += ['', f'### Table 6 ({name} data), roll + waves, p = 20: before → after', '',
                  '| dataset | ' + ' | '.join(NAMES[k] for k in keys) + ' |',
                  '| --- ' * (len(keys) + 1) + '|']
        for heading, row in after['study2'][name].items():
            old = before['study2'][name][heading]
            lines.append(f'| {DATASET_NAMES[heading]} | '
                         + ' | '.join(_arrow(old[k], row[k]) for k in keys) + ' |')
        lines += ['', f"### The paper's claims ({name} data): cases that bear them out", '',
                  '| claim | before | after | paper |', '| --- | --- | --- | --- |']
        now_claims = claims(after, name)
        for (claim, was, cases, paper, _), (_, now, _, _, _) in zip(claims(before, name),
                                                                    now_claims):
            paper_text = '-' if paper is None else (
                paper if isinstance(paper, str) else f'{paper} of {cases}')
            lines.append(f'| {claim} | {was} of {cases} | {now} of {cases} | {paper_text} |')
        failing = [(claim, where) for claim, _, _, _, where in now_claims if where]
        lines += ['', f'Where they do not hold ({name} data, after): '
                  + ('; '.join(f"{claim.split(': ')[-1]}: not at {', '.join(where)}"
                               for claim, where in failing) if failing else 'nowhere') + '.', '']
    return lines


def attach(results, before_json, label):
    """Keep the results of an earlier run (results.json at ``before_json``) in ``results``."""
    import json
    import pathlib
    before = json.loads(pathlib.Path(before_json).read_text())
    before.pop('before', None)
    results['before'] = {'label': label, 'file': str(before_json), 'results': before}
    return results


def section(results):
    """Return the before/after lines of results that keep an earlier run (``attach``), or []."""
    if 'before' not in results:
        return []
    return markdown(results['before']['results'], results, results['before']['label'])
