"""
Where the windows sit in a grid array: the parts of a series, its windows, its rows.

A series of n grid steps is split as the protocol says (``part_bounds``: fit, validation, test,
chronological); a part's windows are described by (first origin, stride, count)
(``part_windows``, with ``max_fit_windows``' stride) and formed on demand from the rows
(``Layout``: which columns are the inputs and the target, d and p). The rows live in a ``.npy``
cache file (written by ``save_rows``, read by row range without loading the rest) or, for an
in-memory source, in the array itself. ``segment_record`` is the first pass's summary of one
series (window counts, min/max of its training part, the moments of its fit targets).
"""

import math
import os
import pathlib

import numpy as np
from roll_forecaster.cli import UserError

CHUNK = 4096  # windows per QR update, per first-pass statistic and per evaluation batch


def part_bounds(n, protocol):
    """Return (n_fit, n_train, n) of a series of n grid steps (training.make_splits' split)."""
    n_train = int(round(protocol.train_fraction * n))
    n_fit = n_train - int(round(protocol.validation_fraction * n_train))
    return n_fit, n_train, n


def part_windows(bounds, part, d, p, max_fit_windows=0):
    """
    Return (first origin, stride, count) of a part's windows (as ``training.make_splits``).

    Window j has origin o = first + stride j: inputs [o, o + d), targets [o + d, o + d + p).
    """
    n_fit, n_train, n = bounds
    start, stop = {'fit': (0, n_fit), 'validation': (n_fit, n_train), 'test': (n_train, n)}[part]
    low = max(0, start - d)
    if stop - max(start, d) < p:
        return low, 1, 0
    count = stop - low - d - p + 1
    stride = 1
    if part == 'fit' and 0 < max_fit_windows < count:
        stride = -(-count // max_fit_windows)
        count = -(-count // stride)
    return low, stride, count


def save_rows(path, values):
    """Write a float64 [n, columns] array as .npy (atomically)."""
    tmp = pathlib.Path(f'{path}.tmp')
    with open(tmp, 'wb') as stream:
        np.save(stream, np.ascontiguousarray(values, dtype=np.float64))
    os.replace(tmp, path)


def read_rows(store, start, stop):
    """
    Read rows [start, stop) of a segment's grid array.

    ``store`` is the array itself (an in-memory source) or the path of its 2-D .npy cache file,
    which is read without mapping or loading the rest.
    """
    if isinstance(store, np.ndarray):
        return store[max(0, int(start)):int(stop)]
    path = store
    with open(path, 'rb') as stream:
        version = np.lib.format.read_magic(stream)
        reader = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                  else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = reader(stream)
        if fortran or len(shape) != 2:
            raise UserError(f'{path}: not a C-ordered 2-D cache array')
        start, stop = max(0, int(start)), min(int(stop), shape[0])
        stream.seek(stream.tell() + start * shape[1] * dtype.itemsize)
        count = max(0, stop - start) * shape[1]
        return np.fromfile(stream, dtype=dtype, count=count).reshape(-1, shape[1])


def _moments(values):
    values = np.asarray(values, dtype=np.float64).ravel()
    if not len(values):
        return 0, 0.0, 0.0
    mean = float(np.mean(values))
    return len(values), mean, float(np.sum((values - mean) ** 2))


def _merge_moments(a, b):
    """Chan's parallel merge of (count, mean, M2)."""
    (na, ma, qa), (nb, mb, qb) = a, b
    if na == 0:
        return b
    if nb == 0:
        return a
    n = na + nb
    delta = mb - ma
    return n, ma + delta * nb / n, qa + qb + delta ** 2 * na * nb / n


class Layout:
    """Where the model's inputs and target sit in a cached grid array, and d, p."""

    def __init__(self, columns, channels, d, p):
        self.columns = tuple(columns)
        self.channels = tuple(channels)
        self.inputs = [self.columns.index(c) for c in channels]
        self.roll = self.columns.index('roll')
        self.d, self.p = int(d), int(p)

    def windows(self, rows, first_origin, stride, count):
        """Raw windows ``x [count, d, C]``, ``y [count, p]`` from rows starting at first_origin."""
        d, p = self.d, self.p
        inputs, roll = rows[:, self.inputs], rows[:, self.roll]
        span = (count - 1) * stride + 1
        x = np.lib.stride_tricks.sliding_window_view(inputs, d, axis=0)[:span:stride]
        y = np.lib.stride_tricks.sliding_window_view(roll, p)[d:d + span:stride]
        return np.ascontiguousarray(x.transpose(0, 2, 1)), np.ascontiguousarray(y)

    def read(self, segment, part, a, b):
        """Raw windows a..b-1 of a segment's part, read from its rows (cache or memory)."""
        first, stride, _ = segment.windows[part]
        origin = first + stride * a
        rows = read_rows(segment.cache, origin, first + stride * (b - 1) + self.d + self.p)
        return self.windows(rows, 0, stride, b - a)


def segment_record(values, layout, protocol):
    """Return the catalogue entry (without index, label, source, cache) of one grid series."""
    n = len(values)
    bounds = part_bounds(n, protocol)
    windows = {part: part_windows(bounds, part, layout.d, layout.p, protocol.max_fit_windows)
               for part in ('fit', 'validation', 'test')}
    n_train = bounds[1]
    train_inputs = values[:n_train][:, layout.inputs]
    train_roll = values[:n_train, layout.roll]
    if n_train:
        input_min, input_max = np.min(train_inputs, 0), np.max(train_inputs, 0)
        roll_min, roll_max = float(np.min(train_roll)), float(np.max(train_roll))
    else:
        input_min = np.full(len(layout.inputs), np.inf)
        input_max, roll_min, roll_max = -input_min, math.inf, -math.inf
    moments = (0, 0.0, 0.0)
    first, stride, count = windows['fit']
    for a in range(0, count, CHUNK):
        b = min(count, a + CHUNK)
        origin = first + stride * a
        rows = values[origin:first + stride * (b - 1) + layout.d + layout.p]
        _, y = layout.windows(rows, 0, stride, b - a)
        moments = _merge_moments(moments, _moments(y))
    return {'n': n, 'bounds': bounds, 'windows': windows, 'input_min': input_min.tolist(),
            'input_max': input_max.tolist(), 'roll_min': roll_min, 'roll_max': roll_max,
            'fit_target_moments': moments}
