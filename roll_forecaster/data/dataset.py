"""
Series on the model grid: the plain array file that `simulate` writes and `train` reads.

File format (``.npz``): ``time`` [N] seconds on a uniform grid of ``dt``; ``series`` [N, C]
float64 in SI units (roll in rad, wave elevations in m) with columns named by ``channels``;
``dt``; ``scenario``, a JSON string describing what made the data.
"""

from dataclasses import dataclass, field
import json

import numpy as np

from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError


@dataclass
class Series:
    """Uniformly sampled multichannel series (SI units)."""

    time: np.ndarray
    values: np.ndarray
    channels: tuple = CHANNELS
    dt: float = 0.1
    scenario: dict = field(default_factory=dict)

    def select(self, channels):
        """Return the columns for ``channels`` (in the order given)."""
        missing = [c for c in channels if c not in self.channels]
        if missing:
            raise UserError(f'series has no channel(s) {missing}; it has {list(self.channels)}')
        return self.values[:, [self.channels.index(c) for c in channels]]


def save_series(path, series):
    """Write a Series to ``path`` (.npz)."""
    np.savez_compressed(
        path, time=series.time, series=series.values, channels=np.array(series.channels),
        dt=np.float64(series.dt), scenario=json.dumps(series.scenario))


def load_series(path):
    """Read a Series written by save_series; a clear UserError on a bad file."""
    try:
        with np.load(path, allow_pickle=False) as data:
            series = Series(
                time=data['time'], values=data['series'],
                channels=tuple(str(c) for c in data['channels']), dt=float(data['dt']),
                scenario=json.loads(str(data['scenario'])))
    except FileNotFoundError:
        raise
    except (OSError, KeyError, ValueError) as error:
        raise UserError(f'{path}: not a roll_forecaster series file ({error})') from None
    if series.values.ndim != 2 or series.values.shape != (len(series.time), len(series.channels)):
        raise UserError(f'{path}: series shape {series.values.shape} does not match time/channels')
    return series


def sliding_windows(inputs, target, d, p):
    """
    Supervised pairs of the paper's Fig. 10: X [n, d, C] from inputs, Y [n, p] from target.

    Window i uses inputs[i:i+d] and predicts target[i+d:i+d+p].
    """
    n = len(target) - d - p + 1
    if n <= 0:
        raise UserError(f'series of {len(target)} samples is too short for d={d}, p={p}')
    x = np.lib.stride_tricks.sliding_window_view(inputs, d, axis=0)[:n].transpose(0, 2, 1)
    y = np.lib.stride_tricks.sliding_window_view(target, p)[d:d + n]
    return np.ascontiguousarray(x), np.ascontiguousarray(y)
