"""
A run of ``evaluate studies``: read the datasets, run every study, write the shipped models.

This module owns the datasets' file names (``read_sets``), the order of the studies with their
progress bar (``run``: Table 4 CV, Studies I and II on the paper-sized and benchmark sets, the
models for all headings), and the artifacts of the chosen models (``ship``: d = p = 20 and
d = p = 10 for all headings; ``ship_per_heading``: Study II's per-heading highway models), each
with its scores and, where calibration runs exist, its forecast intervals
(``training.calibration.calibrate_file``). The studies themselves are ``evaluation.studies``; the
report of the results is ``evaluation.report`` and ``evaluation.study_figures``.
"""

import pathlib
import time

from roll_forecaster.data.dataset import load_series
from roll_forecaster.evaluation import studies
from roll_forecaster.training import artifact, calibration, recipe
from roll_forecaster.training.models import hyperparameters_of, make_config
from tqdm import tqdm

DEFAULT_MODELS = {20: 'convlstmpnet_d20_p20.pt', 10: 'convlstmpnet_d10_p10.pt'}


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
        meta = recipe.model_meta(chosen, hyperparameters_of(make_config(chosen)), splits,
                                 benchmark[labels[0]].dt, info)
        meta['validation_rmse_deg_per_step'] = recipe.rmse_deg_per_step(
            recipe.predict(module, splits.validation.x), splits.validation.y).tolist()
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

    ``artifact.model_for_heading`` selects among them; each is scored beside ARX and persistence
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
                             'artifact.model_for_heading(relative wave direction)'}
        arch = 'convlstmpnet_highway'
        meta = recipe.model_meta(arch, hyperparameters_of(make_config(arch)), splits,
                                 benchmark[heading].dt, info)
        meta['heading_deg'] = float(heading)
        meta['validation_rmse_deg_per_step'] = recipe.rmse_deg_per_step(
            recipe.predict(module, splits.validation.x), splits.validation.y).tolist()
        own = {kind: {heading: runs[heading]} for kind, runs in extra.items()}
        scores = studies.shipped_scores(module, splits, labels, own)
        for kind, by_heading in scores.items():
            meta[f'{kind}_rmse_deg_per_step_by_heading'] = {
                h: entry['model'] for h, entry in by_heading.items()}
        path = pathlib.Path(models_dir) / artifact.PER_HEADING_MODELS[float(heading)]
        artifact.save(module, meta, path)
        written[heading] = {'path': str(path), 'arch': arch, 'scores': scores}
    return written


def run(paper_dir, benchmark_dir, quick=False, jobs=1, command='', models_dir=None,
        intervals_dir=None):
    """
    Run all studies; return the results dict (JSON-ready), the figure inputs and the grid step.

    ``quick``: ``studies.Settings.quick()``; ``jobs``: worker processes; ``command``: the command
    line recorded in the results. With ``models_dir`` the chosen models are written there and,
    where ``intervals_dir`` holds calib_*.npz, calibrated on those runs.
    """
    settings = studies.Settings.quick() if quick else studies.Settings()
    sets, extra = read_sets(paper_dir, benchmark_dir)
    per_set = len(studies.HEADINGS) * len(settings.seeds) * (
        len(settings.horizons) * len(studies.FEATURES) + len(studies.STUDY2_ARCHS) - 1)
    total = len(sets) * per_set + studies.count_cv(sets['paper'], settings) + 5
    results = {'settings': settings.as_dict(), 'command': command, 'jobs': jobs,
               'datasets': {name: {h: dict(s.scenario, samples=len(s.time))
                                   for h, s in data.items()} for name, data in sets.items()}}
    figures = {}
    start = time.perf_counter()
    with tqdm(total=total, desc='studies', unit='run') as bar, studies.Trainer(
            jobs, lambda: bar.update(1)) as trainer:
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
    if models_dir:
        data_files = [str(pathlib.Path(benchmark_dir) / f'bench_{h}.npz')
                      for h in studies.HEADINGS]
        results['shipped'] = ship(sets['benchmark'], extra, chosen, shipped, models_dir,
                                  settings, data_files)
        results['shipped_per_heading'] = ship_per_heading(
            sets['benchmark'], extra, per_heading, models_dir, benchmark_dir,
            settings.seeds[0])
        runs = sorted(pathlib.Path(intervals_dir).glob('calib_*.npz')) if intervals_dir else []
        if runs:  # the shipped models carry their forecast intervals
            for path in sorted(pathlib.Path(models_dir).glob('*.pt')):
                calibration.calibrate_file(path, runs)
    results['wall_time_s'] = time.perf_counter() - start
    return results, figures, sets['benchmark']['150'].dt
