"""
The paper's studies on our data, and the choice of the shipped all-headings model.

Table 4 (rolling-origin CV), Study I (Table 5, Figs 13-14), Study II (Table 6, Figs 15-16).

Every network is trained with several seeds (mean +- std reported) and stands beside ARX and
persistence fitted on the same splits and windows.
"""

from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
import itertools
from multiprocessing import get_context

import numpy as np
from roll_forecaster import CHANNELS
from roll_forecaster.data.dataset import sliding_windows
from roll_forecaster.forecast.baselines import ARX, persistence_forecast
from roll_forecaster.training import engine, recipe
from roll_forecaster.training.models import hyperparameters_of, make_config
import torch

HEADINGS = ('150', '120', '090')  # the paper's datasets #1, #2, #3
FEATURES = {'roll': ['roll'], 'waves': ['wave_bow', 'wave_port', 'wave_starboard'],
            'roll+waves': list(CHANNELS)}
STUDY2_ARCHS = ('cnn', 'lstm', 'convlstmpnet', 'convlstmpnet_highway')


@dataclass
class Settings:
    """What a studies run does; ``quick()`` shrinks it for tests."""

    seeds: tuple = (0, 1, 2)
    paper_protocol: recipe.Protocol = field(
        default_factory=lambda: recipe.Protocol(max_epochs=150, patience=10))
    benchmark_protocol: recipe.Protocol = field(
        default_factory=lambda: recipe.Protocol(max_epochs=30, patience=5,
                                                max_fit_windows=4000))
    cv_protocol: recipe.Protocol = field(
        default_factory=lambda: recipe.Protocol(max_epochs=60, patience=8))
    cv_headings: tuple = ('120',)  # dataset #2, the paper's main case (Fig. 16)
    cv_blocks: int = 5
    cv_first: int = 2
    cv_filters: tuple = (32, 64, 128)
    cv_units: tuple = (32, 64, 100, 128)
    horizons: tuple = (10, 20)

    @classmethod
    def quick(cls):
        """Seconds, not minutes: one seed, two epochs, a two-point CV grid, one round."""
        tiny = recipe.Protocol(max_epochs=2, patience=1)
        return cls(seeds=(0,), paper_protocol=tiny, benchmark_protocol=tiny, cv_protocol=tiny,
                   cv_blocks=3, cv_filters=(32,), cv_units=(32, 64))

    def as_dict(self):
        """JSON-ready settings."""
        return asdict(self)


def summarise(per_seed):
    """Mean and std over seeds of per-step RMSE curves (deg) and of their means."""
    curves = np.array(per_seed)
    means = curves.mean(axis=1)
    return {'per_step_mean': curves.mean(axis=0).tolist(),
            'per_step_std': curves.std(axis=0).tolist(),
            'mean': float(means.mean()), 'std': float(means.std()),
            'per_seed_mean': means.tolist()}


def baselines(splits):
    """ARX and persistence on the test windows of ``splits`` (persistence needs roll input)."""
    arx = ARX().fit(splits.fit.x, splits.fit.y)
    rows = {'arx': (summarise([recipe.rmse_deg_per_step(arx.predict(splits.test.x),
                                                        splits.test.y)]),
                    arx.predict(splits.test.x))}
    if splits.channels[0] == 'roll':
        forecast = persistence_forecast(splits.test.x, splits.p)
        rows['persistence'] = (summarise([recipe.rmse_deg_per_step(forecast, splits.test.y)]),
                               forecast)
    return rows


def _start_worker():
    torch.set_num_threads(1)


def _train_task(task):
    arch, splits, seed, protocol, hyperparameters = task
    return engine.train(arch, splits, seed, protocol, hyperparameters)


class Trainer:
    """
    Run training tasks here (jobs=1) or in worker processes with one thread each.

    A task is (arch, splits, seed, protocol, hyperparameters); every task is seeded on its own,
    so the results do not depend on the number of jobs.
    """

    def __init__(self, jobs=1, tick=None):
        self.jobs, self.tick, self.pool = jobs, tick, None

    def __enter__(self):
        if self.jobs > 1:
            self.pool = ProcessPoolExecutor(self.jobs, mp_context=get_context('spawn'),
                                            initializer=_start_worker)
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)

    def run(self, tasks):
        """Return (module, history) per task, in order."""
        results = []
        outputs = (map(_train_task, tasks) if self.pool is None
                   else self.pool.map(_train_task, tasks))
        for output in outputs:
            results.append(output)
            if self.tick:
                self.tick()
        return results


def scored(fits, splits):
    """Summary over seeds of test RMSE curves, and the first seed's test forecast."""
    forecasts = [recipe.predict(module, splits.test.x) for module, _ in fits]
    summary = summarise([recipe.rmse_deg_per_step(f, splits.test.y) for f in forecasts])
    summary['epochs_run'] = [history['epochs_run'] for _, history in fits]
    return summary, forecasts[0]


def origins(n_windows, count=4):
    """Pick ``count`` evenly spaced forecast origins in the test part (Fig. 16)."""
    return np.linspace(0, n_windows - 1, count + 2)[1:-1].round().astype(int).tolist()


def study_one(datasets, settings, protocol, trainer):
    """Study I: LSTM with roll / waves / roll+waves, p = 10 and 20, per heading."""
    cases = [(heading, p, feature, recipe.make_splits([series], channels, p, p, protocol))
             for heading, series in datasets.items()
             for p, (feature, channels) in itertools.product(settings.horizons, FEATURES.items())]
    n = len(settings.seeds)
    fits = trainer.run([('lstm', case[3], seed, protocol, None)
                        for case in cases for seed in settings.seeds])
    results, traces = {}, {}
    for k, (heading, p, feature, splits) in enumerate(cases):
        summary, forecast = scored(fits[k * n:(k + 1) * n], splits)
        row = {'lstm': summary}
        for name, (stats, _) in baselines(splits).items():
            row[name] = stats
        results.setdefault(heading, {}).setdefault(str(p), {})[feature] = row
        traces.setdefault(heading, {}).setdefault(str(p), {})[feature] = (forecast, splits.test.y)
    return results, traces


def study_two(datasets, settings, protocol, trainer, study1):
    """
    Study II: CNN, LSTM, ConvLSTMPNet (plain, highway), roll+waves, p = 20, per heading.

    The LSTM on roll+waves at p = 20 is the same run as in Study I (same splits, seeds and
    protocol, so the same result): ``study1`` = (results, traces) of study_one is reused.
    Also returns, per heading, the first seed's highway run (module, history, splits): the
    per-heading models that can be shipped.
    """
    cases = {heading: recipe.make_splits([series], list(CHANNELS), 20, 20, protocol)
             for heading, series in datasets.items()}
    n, archs = len(settings.seeds), [a for a in STUDY2_ARCHS if a != 'lstm']
    fits = trainer.run([(arch, splits, seed, protocol, None) for splits in cases.values()
                        for arch in archs for seed in settings.seeds])
    results, traces, per_heading = {}, {}, {}
    for k, (heading, splits) in enumerate(cases.items()):
        row, forecasts = {}, {}
        start = (k * len(archs) + archs.index('convlstmpnet_highway')) * n
        per_heading[heading] = (*fits[start], splits)
        for arch in STUDY2_ARCHS:
            if arch == 'lstm':
                row[arch] = study1[0][heading]['20']['roll+waves']['lstm']
                forecasts[arch] = study1[1][heading]['20']['roll+waves'][0]
                continue
            start = (k * len(archs) + archs.index(arch)) * n
            row[arch], forecasts[arch] = scored(fits[start:start + n], splits)
        for name, (stats, forecast) in baselines(splits).items():
            row[name], forecasts[name] = stats, forecast
        results[heading] = row
        traces[heading] = (forecasts, splits.test.y)
    return results, traces, per_heading


def cv_candidates(settings):
    """Return the CV grid of Table 4: filters per Conv1D layer, LSTM hidden units."""
    pairs = [(a, b) for a in settings.cv_filters for b in settings.cv_filters if a <= b]
    grid = {'convlstmpnet': [{'filters': list(f), 'lstm_units': u}
                             for f in pairs for u in settings.cv_units],
            'lstm': [{'units': u} for u in settings.cv_units],
            'cnn': [{'filters': list(f)} for f in pairs]}
    return grid


def cross_validate(datasets, settings, trainer):
    """
    Table 4: rolling-origin CV (Fig. 11) over the training parts, roll+waves, d = p = 20.

    Score: mean over rounds (and ``cv_headings``) of the test-block MSE (deg^2), one seed.
    """
    folds = []
    for series in (datasets[heading] for heading in settings.cv_headings):
        for truncated, fraction in recipe.rolling_origin_folds(
                [series], settings.cv_blocks, settings.cv_first):
            protocol = replace(settings.cv_protocol, train_fraction=fraction)
            folds.append((recipe.make_splits(truncated, list(CHANNELS), 20, 20, protocol),
                          protocol))
    candidates = [(arch, hyperparameters) for arch, grid in cv_candidates(settings).items()
                  for hyperparameters in grid]
    fits = trainer.run([(arch, splits, settings.seeds[0], protocol, hyperparameters)
                        for arch, hyperparameters in candidates for splits, protocol in folds])
    table = {}
    for k, (arch, hyperparameters) in enumerate(candidates):
        mse = [float(np.mean(np.degrees(recipe.predict(module, splits.test.x)
                                        - splits.test.y) ** 2))
               for (module, _), (splits, _) in zip(fits[k * len(folds):(k + 1) * len(folds)],
                                                   folds)]
        entry = table.setdefault(arch, {'candidates': [],
                                        'paper': hyperparameters_of(make_config(arch))})
        entry['candidates'].append({'hyperparameters': hyperparameters,
                                    'mse_deg2': float(np.mean(mse))})
    for entry in table.values():
        entry['best'] = min(entry['candidates'], key=lambda c: c['mse_deg2'])['hyperparameters']
    return table


def count_cv(datasets, settings):
    """Count the trainings cross_validate runs (for the progress bar)."""
    rounds = settings.cv_blocks - settings.cv_first
    return (sum(len(c) for c in cv_candidates(settings).values()) * rounds
            * len(settings.cv_headings))


def validation_ratio(module, splits, arx):
    """Per-series validation RMSE of ``module`` over that of ARX (mean over steps)."""
    forecast, baseline = recipe.predict(module, splits.validation.x), arx.predict(
        splits.validation.x)
    ratios = []
    for g in np.unique(splits.validation.group):
        rows = splits.validation.group == g
        ratios.append(recipe.rmse_deg_per_step(forecast[rows], splits.validation.y[rows]).mean()
                      / recipe.rmse_deg_per_step(baseline[rows],
                                                 splits.validation.y[rows]).mean())
    return ratios


def all_heading_models(datasets, settings, protocol, trainer):
    """
    Train one ConvLSTMPNet for every heading and choose the shipped architecture.

    Candidates at d = p = 20: plain and highway with the heading-balanced loss, and plain with
    the plain loss to show the problem; the choice is made on the validation slices (RMSE over
    ARX's, averaged over headings). Both balanced candidates are also trained at d = p = 10.
    Returns the comparison table, the chosen arch, and {p: (module, history, splits)} of it.
    """
    labels = list(datasets)
    balanced = replace(protocol, balance=True)
    splits = {p: recipe.make_splits(list(datasets.values()), list(CHANNELS), p, p, balanced)
              for p in (20, 10)}
    candidates = [('convlstmpnet', False, 20), ('convlstmpnet', True, 20),
                  ('convlstmpnet_highway', True, 20), ('convlstmpnet', True, 10),
                  ('convlstmpnet_highway', True, 10)]
    fits = trainer.run([(arch, splits[p], settings.seeds[0],
                         balanced if balance else protocol, None)
                        for arch, balance, p in candidates])
    arx = ARX().fit(splits[20].fit.x, splits[20].fit.y)
    table = {}
    for (arch, balance, p), (module, history) in zip(candidates, fits):
        if p != 20:
            continue
        table[f"{arch}{'' if balance else ' (unbalanced loss)'}"] = {
            'arch': arch, 'balance': balance, 'epochs_run': history['epochs_run'],
            'test_rmse_deg_per_step_by_heading':
            recipe.test_rmse_by_group(module, splits[20], labels),
            'validation_rmse_over_arx_by_heading':
            dict(zip(labels, validation_ratio(module, splits[20], arx)))}
    forecast = arx.predict(splits[20].test.x)
    group = splits[20].test.group
    table['arx'] = {'test_rmse_deg_per_step_by_heading': {
        label: recipe.rmse_deg_per_step(forecast[group == g],
                                        splits[20].test.y[group == g]).tolist()
        for g, label in enumerate(labels)}}
    chosen = min((arch for arch, balance, p in candidates if balance and p == 20),
                 key=lambda arch: np.mean(list(
                     table[arch]['validation_rmse_over_arx_by_heading'].values())))
    shipped = {p: (*fit, splits[p]) for (arch, balance, p), fit in zip(candidates, fits)
               if arch == chosen and balance}
    return table, chosen, shipped


def shipped_scores(module, splits, labels, extra):
    """
    Per-heading per-step RMSE (deg) of a shipped model, ARX and persistence.

    On the benchmark test parts ('test') and on every window of each unseen run in ``extra``
    ({kind: {heading: Series}}); ARX is fitted on the same pooled training windows as the model.
    """
    arx = ARX().fit(splits.fit.x, splits.fit.y)
    forecasters = {'model': lambda x: recipe.predict(module, x), 'arx': arx.predict,
                   'persistence': lambda x: persistence_forecast(x, splits.p)}
    cases = {'test': {label: (splits.test.x[splits.test.group == g],
                              splits.test.y[splits.test.group == g])
                      for g, label in enumerate(labels)}}
    for kind, runs in extra.items():
        cases[kind] = {heading: sliding_windows(series.select(splits.channels),
                                                series.select(['roll'])[:, 0], splits.d,
                                                splits.p)
                       for heading, series in runs.items()}
    return {kind: {heading: {name: recipe.rmse_deg_per_step(forecast(x), y).tolist()
                             for name, forecast in forecasters.items()}
                   for heading, (x, y) in by_heading.items()}
            for kind, by_heading in cases.items()}
