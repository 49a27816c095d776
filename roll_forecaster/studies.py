"""
The paper's studies on our data, and the choice of the shipped all-headings model.

Table 4 (rolling-origin CV), Study I (Table 5, Figs 13-14), Study II (Table 6, Figs 15-16).

Every network is trained with several seeds (mean +- std reported) and stands beside ARX and
persistence fitted on the same splits and windows.
"""

from dataclasses import asdict, dataclass, field, replace
import itertools
import time

import numpy as np
from roll_forecaster import CHANNELS, training
from roll_forecaster.baselines import ARX, persistence_forecast
from roll_forecaster.dataset import sliding_windows
from roll_forecaster.models import hyperparameters_of, make_config

HEADINGS = ('150', '120', '090')  # the paper's datasets #1, #2, #3
FEATURES = {'roll': ['roll'], 'waves': ['wave_bow', 'wave_port', 'wave_starboard'],
            'roll+waves': list(CHANNELS)}
STUDY2_ARCHS = ('cnn', 'lstm', 'convlstmpnet', 'convlstmpnet_highway')


@dataclass
class Settings:
    """What a studies run does; ``quick()`` shrinks it for tests."""

    seeds: tuple = (0, 1, 2)
    paper_protocol: training.Protocol = field(
        default_factory=lambda: training.Protocol(max_epochs=150, patience=15))
    benchmark_protocol: training.Protocol = field(
        default_factory=lambda: training.Protocol(max_epochs=30, patience=5))
    cv_protocol: training.Protocol = field(
        default_factory=lambda: training.Protocol(max_epochs=100, patience=10))
    cv_blocks: int = 5
    cv_first: int = 2
    cv_filters: tuple = (32, 64, 128)
    cv_units: tuple = (32, 64, 100, 128)
    horizons: tuple = (10, 20)

    @classmethod
    def quick(cls):
        """Seconds, not minutes: one seed, two epochs, a two-point CV grid, one round."""
        tiny = training.Protocol(max_epochs=2, patience=1)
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
    rows = {'arx': (summarise([training.rmse_deg_per_step(arx.predict(splits.test.x),
                                                          splits.test.y)]),
                    arx.predict(splits.test.x))}
    if splits.channels[0] == 'roll':
        forecast = persistence_forecast(splits.test.x, splits.p)
        rows['persistence'] = (summarise([training.rmse_deg_per_step(forecast, splits.test.y)]),
                               forecast)
    return rows


def trained(arch, splits, settings_seeds, protocol, hyperparameters=None, tick=None):
    """Train ``arch`` once per seed; return summary, seed-0 test forecast, seed-0 module."""
    curves, first = [], None
    for seed in settings_seeds:
        module, _ = training.train(arch, splits, seed, protocol, hyperparameters)
        forecast = training.predict(module, splits.test.x)
        curves.append(training.rmse_deg_per_step(forecast, splits.test.y))
        if first is None:
            first = (forecast, module)
        if tick:
            tick()
    return summarise(curves), first[0], first[1]


def origins(n_windows, count=4):
    """Pick ``count`` evenly spaced forecast origins in the test part (Fig. 16)."""
    return np.linspace(0, n_windows - 1, count + 2)[1:-1].round().astype(int).tolist()


def study_one(datasets, settings, protocol, tick=None):
    """Study I: LSTM with roll / waves / roll+waves, p = 10 and 20, per heading."""
    results, traces = {}, {}
    for heading, series in datasets.items():
        for p, (feature, channels) in itertools.product(settings.horizons, FEATURES.items()):
            splits = training.make_splits([series], channels, p, p, protocol)
            summary, forecast, _ = trained('lstm', splits, settings.seeds, protocol, tick=tick)
            row = {'lstm': summary}
            for name, (stats, _) in baselines(splits).items():
                row[name] = stats
            results.setdefault(heading, {}).setdefault(str(p), {})[feature] = row
            traces.setdefault(heading, {}).setdefault(str(p), {})[feature] = (
                forecast, splits.test.y)
    return results, traces


def study_two(datasets, settings, protocol, tick=None):
    """Study II: CNN, LSTM, ConvLSTMPNet (plain, highway), roll+waves, p = 20, per heading."""
    results, traces = {}, {}
    for heading, series in datasets.items():
        splits = training.make_splits([series], list(CHANNELS), 20, 20, protocol)
        row, forecasts = {}, {}
        for arch in STUDY2_ARCHS:
            row[arch], forecasts[arch], _ = trained(arch, splits, settings.seeds, protocol,
                                                    tick=tick)
        for name, (stats, forecast) in baselines(splits).items():
            row[name], forecasts[name] = stats, forecast
        results[heading] = row
        traces[heading] = (forecasts, splits.test.y)
    return results, traces


def cv_candidates(settings):
    """Return the CV grid of Table 4: filters per Conv1D layer, LSTM hidden units."""
    pairs = [(a, b) for a in settings.cv_filters for b in settings.cv_filters if a <= b]
    grid = {'convlstmpnet': [{'filters': list(f), 'lstm_units': u}
                             for f in pairs for u in settings.cv_units],
            'lstm': [{'units': u} for u in settings.cv_units],
            'cnn': [{'filters': list(f)} for f in pairs]}
    return grid


def cross_validate(datasets, settings, tick=None):
    """
    Table 4: rolling-origin CV (Fig. 11) over the training parts, roll+waves, d = p = 20.

    Score: mean over rounds and headings of the test-block MSE (deg^2), one seed.
    """
    grid, table = cv_candidates(settings), {}
    folds = {heading: training.rolling_origin_folds([series], settings.cv_blocks,
                                                    settings.cv_first)
             for heading, series in datasets.items()}
    for arch, candidates in grid.items():
        scores = []
        for hyperparameters in candidates:
            mse = []
            for rounds in folds.values():
                for truncated, fraction in rounds:
                    protocol = replace(settings.cv_protocol, train_fraction=fraction)
                    splits = training.make_splits(truncated, list(CHANNELS), 20, 20, protocol)
                    module, _ = training.train(arch, splits, settings.seeds[0], protocol,
                                               hyperparameters)
                    forecast = training.predict(module, splits.test.x)
                    mse.append(float(np.mean(np.degrees(forecast - splits.test.y) ** 2)))
                    if tick:
                        tick()
            scores.append({'hyperparameters': hyperparameters, 'mse_deg2': float(np.mean(mse))})
        best = min(scores, key=lambda s: s['mse_deg2'])
        table[arch] = {'candidates': scores, 'best': best['hyperparameters'],
                       'paper': hyperparameters_of(make_config(arch))}
    return table


def count_cv(datasets, settings):
    """Count the trainings cross_validate runs (for the progress bar)."""
    rounds = settings.cv_blocks - settings.cv_first
    return sum(len(c) for c in cv_candidates(settings).values()) * rounds * len(datasets)


def validation_ratio(module, splits, arx):
    """Per-series validation RMSE of ``module`` over that of ARX (mean over steps)."""
    forecast, baseline = training.predict(module, splits.validation.x), arx.predict(
        splits.validation.x)
    ratios = []
    for g in np.unique(splits.validation.group):
        rows = splits.validation.group == g
        ratios.append(training.rmse_deg_per_step(forecast[rows], splits.validation.y[rows]).mean()
                      / training.rmse_deg_per_step(baseline[rows],
                                                   splits.validation.y[rows]).mean())
    return ratios


def all_heading_models(datasets, settings, protocol, tick=None):
    """
    Train one ConvLSTMPNet for every heading and choose the shipped architecture.

    Candidates: plain and highway with the heading-balanced loss, and plain unbalanced to show
    the problem; the choice is made on the validation slices.

    Returns the comparison table and the chosen (arch, d=p=20 module, splits, labels).
    """
    labels = list(datasets)
    splits = training.make_splits(list(datasets.values()), list(CHANNELS), 20, 20,
                                  replace(protocol, balance=True))
    arx = ARX().fit(splits.fit.x, splits.fit.y)
    candidates = [('convlstmpnet', False), ('convlstmpnet', True),
                  ('convlstmpnet_highway', True)]
    table, modules = {}, {}
    for arch, balance in candidates:
        run_protocol = replace(protocol, balance=balance)
        module, history = training.train(arch, splits, settings.seeds[0], run_protocol)
        name = f"{arch}{'' if balance else ' (unbalanced loss)'}"
        table[name] = {'test_rmse_deg_per_step_by_heading':
                       training.test_rmse_by_group(module, splits, labels),
                       'validation_rmse_over_arx_by_heading':
                       dict(zip(labels, validation_ratio(module, splits, arx))),
                       'epochs_run': history['epochs_run'], 'balance': balance}
        modules[name] = (arch, module)
        if tick:
            tick()
    forecast = arx.predict(splits.test.x)
    table['arx'] = {'test_rmse_deg_per_step_by_heading': {
        label: training.rmse_deg_per_step(forecast[splits.test.group == g],
                                          splits.test.y[splits.test.group == g]).tolist()
        for g, label in enumerate(labels)}}
    balanced = [name for name, arch_balance in zip(table, candidates) if arch_balance[1]]
    chosen = min(balanced, key=lambda n: np.mean(
        list(table[n]['validation_rmse_over_arx_by_heading'].values())))
    return table, chosen, modules[chosen], splits, labels


def score_on_windows(module, series_list, d, p, channels):
    """Per-step RMSE (deg) of ``module`` over every window of each series (unseen runs)."""
    scores = []
    for series in series_list:
        x, y = sliding_windows(series.select(channels), series.select(['roll'])[:, 0], d, p)
        scores.append(training.rmse_deg_per_step(training.predict(module, x), y).tolist())
    return scores


def elapsed(start):
    """Seconds since ``start`` (time.perf_counter)."""
    return time.perf_counter() - start
