"""
The paper's training protocol (section 5.1-5.2), free of ROS.

Each series is split chronologically 8:2 into a training and a test part; the validation slice
for early stopping is the end of the training part, never the test part. Min-max scaling to
(0, 1) is fitted on the training parts only. Windows have look-back d and horizon p; a window
belongs to the part that holds all of its targets (its look-back may reach into the past before
the part, which a forecaster at sea also has). Adam, batch 50, MSE, deterministic by seed. On
long runs ``max_fit_windows`` bounds the cost: consecutive windows overlap by all but one
sample, so keeping every k-th origin loses little.
Several series (headings, bag segments) can be trained together; ``balance`` then weights each
series' windows by the inverse variance of its normalised roll, so a heading with small motions
counts as much in the loss as the beam-sea run with large ones.
A highway net starts at the ARX whose ridge validates best (``HIGHWAY_RIDGES``, plain least
squares included; ``choose_ridge``) and early stopping keeps epoch 0 unless a later epoch is
strictly better on validation. The artifact carries a split-conformal interval calibration on
the same validation slice (``validation_intervals``, the rule of ``conformal.fit``).

This module is the protocol's rules and the windows of series in memory (``make_splits``, for
scoring); the one training loop that applies them is ``engine.fit`` (``engine.train`` for
splits in memory).
"""

from dataclasses import dataclass, replace

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.data.dataset import sliding_windows
from roll_forecaster.forecast import conformal
import torch


@dataclass
class Protocol:
    """Split, optimiser and stopping settings of one training run."""

    train_fraction: float = 0.8
    validation_fraction: float = 0.2  # of the training part, taken from its end
    batch_size: int = 50
    learning_rate: float = 1e-3
    max_epochs: int = 200
    patience: int = 20
    balance: bool = False
    highway_lr_factor: float = 0.01
    max_fit_windows: int = 0  # per series; above it every k-th origin is kept (0: all)


@dataclass
class Part:
    """Windows of one part (fit, validation or test) of all series, raw SI units."""

    x: np.ndarray  # [n, d, C]
    y: np.ndarray  # [n, p] roll, rad
    group: np.ndarray  # [n] index of the series each window came from


@dataclass
class Scaler:
    """Min-max constants: inputs per channel, roll for the target."""

    input_min: np.ndarray
    input_range: np.ndarray
    roll_min: float
    roll_range: float

    def inputs(self, x):
        """Normalise raw input windows."""
        return (x - self.input_min) / self.input_range

    def roll(self, y):
        """Normalise raw roll."""
        return (y - self.roll_min) / self.roll_range

    def as_meta(self, channels):
        """JSON-ready constants."""
        return {'method': 'min-max to (0, 1), fitted on the training parts only',
                'input_min': dict(zip(channels, self.input_min.tolist())),
                'input_range': dict(zip(channels, self.input_range.tolist())),
                'roll_min': self.roll_min, 'roll_range': self.roll_range}


@dataclass
class Splits:
    """The fit, validation and test windows of a set of series and the scaler of their training."""

    fit: Part
    validation: Part
    test: Part
    scaler: Scaler
    channels: tuple
    d: int
    p: int
    series: tuple = ()  # the series they were made from (``engine.train`` trains on them)
    protocol: Protocol = None  # the split settings they were made with


def _range(values):
    """Max minus min, 1 where a channel is constant (so it normalises to 0, not NaN)."""
    spread = np.max(values, axis=0) - np.min(values, axis=0)
    return np.where(spread > 0, spread, 1.0)


def _windows(inputs, roll, start, stop, d, p):
    """Windows whose targets lie in [start, stop), look-back allowed before start."""
    low = max(0, start - d)
    if stop - max(start, d) < p:
        return np.zeros((0, d, inputs.shape[1])), np.zeros((0, p))
    return sliding_windows(inputs[low:stop], roll[low:stop], d, p)


def _part(pieces):
    """Concatenate (x, y, group) pieces into a Part."""
    return Part(np.concatenate([x for x, _, _ in pieces]),
                np.concatenate([y for _, y, _ in pieces]),
                np.concatenate([np.full(len(x), g) for x, _, g in pieces]).astype(int))


def make_splits(series_list, channels, d, p, protocol=Protocol()):
    """Split every series chronologically, fit the scaler on the training parts, make windows."""
    if not series_list:
        raise UserError('no data to train on')
    arrays, bounds = [], []
    for series in series_list:
        inputs, roll = series.select(channels), series.select(['roll'])[:, 0]
        n_train = int(round(protocol.train_fraction * len(roll)))
        n_fit = n_train - int(round(protocol.validation_fraction * n_train))
        arrays.append((inputs, roll))
        bounds.append((n_fit, n_train, len(roll)))
    train_inputs = np.concatenate([a[0][:b[1]] for a, b in zip(arrays, bounds)])
    train_roll = np.concatenate([a[1][:b[1]] for a, b in zip(arrays, bounds)])
    scaler = Scaler(np.min(train_inputs, axis=0), _range(train_inputs),
                    float(np.min(train_roll)), float(_range(train_roll[:, None])[0]))
    parts = {'fit': [], 'validation': [], 'test': []}
    for g, ((inputs, roll), (n_fit, n_train, n)) in enumerate(zip(arrays, bounds)):
        for name, (start, stop) in zip(parts, [(0, n_fit), (n_fit, n_train), (n_train, n)]):
            x, y = _windows(inputs, roll, start, stop, d, p)
            if name == 'fit' and 0 < protocol.max_fit_windows < len(x):
                stride = -(-len(x) // protocol.max_fit_windows)
                x, y = x[::stride], y[::stride]
            parts[name].append((x, y, g))
    splits = Splits(**{name: _part(pieces) for name, pieces in parts.items()}, scaler=scaler,
                    channels=tuple(channels), d=d, p=p, series=tuple(series_list),
                    protocol=protocol)
    for name in parts:
        if not len(getattr(splits, name).x):
            raise UserError(
                f'{name} part has no windows for d={d}, p={p}: the series are too short')
    return splits


def _tensor(array):
    return torch.as_tensor(np.asarray(array, dtype=np.float32))


HIGHWAY_RIDGES = (0.0, 1e-8, 1e-6, 1e-4, 1e-2, 1.0)  # per-window ridge grid, 0 = plain LS


def choose_ridge(candidates, **extra):
    """
    Return (arx, report) of the candidate with the lowest finite validation loss.

    ``candidates`` yields (ridge, arx, validation loss, validation RMSE deg) in ridge order, so
    ties go to the first (the smaller ridge). ``extra`` goes into the report.
    """
    best, scores = None, {}
    for ridge, arx, loss, rmse in candidates:
        scores[ridge] = {'validation_loss': loss, 'validation_rmse_deg': rmse}
        if np.isfinite(loss) and (best is None or loss < scores[best[0]]['validation_loss']):
            best = (ridge, arx)
    if best is None:
        raise ValueError('no ridge gives a finite ARX validation loss')
    ridge, arx = best
    report = {'ridge': ridge, 'validation_loss': scores[ridge]['validation_loss'],
              'validation_rmse_deg': scores[ridge]['validation_rmse_deg'],
              'max_abs_coef': float(np.max(np.abs(arx.coef))),
              'grid': [dict(ridge=r, **score) for r, score in scores.items()], **extra}
    return arx, report


def predict(module, x, batch_size=4096):
    """Run a (scripted or eager) forecaster over raw windows ``[n, d, C]``: roll ``[n, p]``."""
    outputs = []
    with torch.no_grad():
        for start in range(0, len(x), batch_size):
            outputs.append(module(_tensor(x[start:start + batch_size])).double().numpy())
    return np.concatenate(outputs) if outputs else np.zeros((0, 0))


def rmse_deg_per_step(forecast, actual):
    """RMSE per horizon step in degrees (forecast and actual in rad, ``[n, p]``)."""
    return np.degrees(np.sqrt(np.mean((np.asarray(forecast) - np.asarray(actual)) ** 2, axis=0)))


def rolling_origin_folds(series_list, blocks=5, first=2):
    """
    Cut series for rolling-origin CV over the training parts (the paper's Fig. 11).

    The training part (first 80 %) of each series is cut into ``blocks`` blocks; round k trains
    on blocks 1..k and tests on block k+1, for k = first..blocks-1. Each round is returned as
    (series truncated to k+1 blocks, train_fraction k/(k+1)) for make_splits.
    """
    rounds = []
    for k in range(first, blocks):
        truncated = []
        for series in series_list:
            n_train = int(round(Protocol.train_fraction * len(series.time)))
            stop = int(round(n_train * (k + 1) / blocks))
            truncated.append(replace(series, time=series.time[:stop],
                                     values=series.values[:stop]))
        rounds.append((truncated, k / (k + 1)))
    return rounds


CALIBRATION_WINDOWS = 100_000  # above this, every k-th validation window calibrates


def calibration_stride(n_windows, cap=None):
    """
    Return k: the validation windows 0, k, 2k, ... (in catalogue order) calibrate the intervals.

    1 (all of them) up to ``cap`` windows; above it the residuals held for the calibration stay
    bounded (the stream engine's memory must not grow with the fleet). A fixed stride picks
    windows without looking at their values, so the split-conformal guarantee is kept.
    """
    cap = CALIBRATION_WINDOWS if cap is None else cap
    return max(1, -(-int(n_windows) // int(cap)))


def validation_intervals(residuals, rms, n_validation=None, levels=conformal.DEFAULT_LEVELS):
    """
    Return the ``meta['intervals']`` of the validation slice: residuals [n, p], roll RMS [n].

    ``conformal.fit`` with ``clip``: a slice too short for a level still gives a finite (the
    largest) score for it, and the entry says so (``small_calibration``,
    ``levels_at_largest_score``). ``rms`` is None for a model without a roll input.
    ``n_validation``: the slice's window count when the residuals are every k-th of them.
    """
    n = len(residuals)
    total = n if n_validation is None else int(n_validation)
    source = (f'train validation slice ({n} windows)' if total == n else
              f'train validation slice ({n} of {total} windows: one in '
              f'{calibration_stride(total)})')
    intervals = conformal.fit(residuals, rms, [source], levels, clip=True)
    intervals.update(calibrated_by='train', validation_windows=total,
                     calibration_stride=calibration_stride(total))
    return intervals


def roll_rms_of(x, channels):
    """Roll RMS [n] of raw windows x [n, d, C] (``conformal.window_scale``), None without roll."""
    if 'roll' not in channels:
        return None
    return conformal.window_scale(x[:, :, list(channels).index('roll')], 'roll_rms', 0.0)


def splits_intervals(splits, forecast):
    """
    Return the interval calibration of a model on ``splits.validation`` (forecasts [n, p]).

    The windows in calibration (every ``calibration_stride``-th) are those the stream engine
    takes: the validation windows of the series in order.
    """
    total = len(splits.validation.x)
    keep = slice(None, None, calibration_stride(total))
    residuals = splits.validation.y[keep] - np.asarray(forecast, dtype=np.float64)[keep]
    return validation_intervals(
        residuals, roll_rms_of(splits.validation.x[keep], splits.channels), total)


def series_label(series, fallback):
    """Name a series in reports: its heading from the scenario, else ``fallback``."""
    for key in ('heading_deg', 'heading'):
        if key in series.scenario:
            return f'{float(series.scenario[key]):g}'
    return str(fallback)


def test_rmse_by_group(module, splits, labels):
    """Per-step test RMSE (deg) of ``module`` for each series, keyed by ``labels``."""
    forecast = predict(module, splits.test.x)
    return {label: rmse_deg_per_step(forecast[splits.test.group == g],
                                     splits.test.y[splits.test.group == g]).tolist()
            for g, label in enumerate(labels)}


def model_meta(arch, hyperparameters, splits, dt, training_info):
    """Artifact metadata (the contract's 'Model artifact') apart from the scores."""
    return {'arch': arch, 'hyperparameters': hyperparameters, 'd': splits.d, 'p': splits.p,
            'dt': float(dt), 'channels': list(splits.channels),
            'normalisation': splits.scaler.as_meta(splits.channels), 'training': training_info}
