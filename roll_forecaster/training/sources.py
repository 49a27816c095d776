"""
Where the training data come from, and the first pass's on-disk cache.

A source is a rosbag2 bag (put on the model grid by the node's own code,
``segments.segments_from_bag``), a grid-array file of the simulator (``--data``) or a grid
series already in memory (the studies, the benchmarks). ``expand_bags``/``expand_data`` turn
the command line's paths and globs into files; ``read_source`` reads one source once and returns
the records of its contiguous segments, with their grid arrays in a cache directory (``.npy``,
reused for an unchanged file) or, in memory, the arrays themselves. ``ordered_map`` runs the
reads over DataLoader workers in order; ``make_cache_dir``/``remove_cache_dir`` own the cache's
lifetime on every rank.
"""

from dataclasses import dataclass
import glob
import hashlib
import json
import os
import pathlib
import shutil
import tempfile

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.data import dataset as datasets
from roll_forecaster.data import gaps, segments
from roll_forecaster.training import recipe
from roll_forecaster.training.layout import save_rows, segment_record
from torch.utils.data import DataLoader, Dataset

GLOB_CHARS = set('*?[')
SCENARIO_KEYS = ('name', 'fleet_ship', 'heading_deg', 'kg', 'hs', 'tp', 'seed', 'speed',
                 'duration', 'noise', 'short_crested')


def _is_bag_dir(path):
    return (path / 'metadata.yaml').is_file() or any(path.glob('*.mcap'))


def _bags_under(path):
    """Return the bags under a directory (the directory itself if it is one), sorted."""
    if _is_bag_dir(path):
        return [path]
    found = []
    for root, dirs, files in os.walk(path):
        root = pathlib.Path(root)
        if root != path and ('metadata.yaml' in files or any(f.endswith('.mcap') for f in files)):
            found.append(root)
            dirs[:] = []
            continue
        dirs.sort()
    return sorted(found)


def expand_bags(patterns):
    """
    Return the bags named by ``patterns``: bags, directories holding bags, or globs of either.

    A rosbag2 directory or an ``.mcap`` file is a bag; any other directory is searched (all
    levels) for bags, in sorted order; a pattern with ``* ? [`` is a glob (``**`` included), of
    whose matches directories and ``.mcap`` files count. A path that does not exist is kept
    (reading it gives the one-line error). Duplicates go.
    """
    out, seen = [], set()
    for pattern in map(str, patterns):
        path = pathlib.Path(pattern)
        if GLOB_CHARS & set(pattern) and not path.exists():
            candidates = []
            for match in map(pathlib.Path, sorted(glob.glob(pattern, recursive=True))):
                if match.is_dir():
                    candidates += _bags_under(match)
                elif match.suffix == '.mcap' and not _is_bag_dir(match.parent):
                    candidates.append(match)
            if not candidates:
                raise UserError(f'--bag {pattern!r} matches no bag')
        elif path.is_dir():
            candidates = _bags_under(path)
            if not candidates:
                raise UserError(f'{path}: no bag (rosbag2 directory or .mcap) in this directory')
        else:
            candidates = [path]
        for candidate in candidates:
            key = str(candidate.resolve())
            if key not in seen:
                seen.add(key)
                out.append(candidate)
    return out


def expand_data(patterns):
    """Return the grid-array files named by ``patterns`` (paths or globs), duplicates removed."""
    out, seen = [], set()
    for pattern in map(str, patterns):
        if GLOB_CHARS & set(pattern) and not pathlib.Path(pattern).exists():
            matches = sorted(glob.glob(pattern, recursive=True))
            if not matches:
                raise UserError(f'--data {pattern!r} matches nothing')
        else:
            matches = [pattern]
        for match in matches:
            key = str(pathlib.Path(match).resolve())
            if key not in seen:
                seen.add(key)
                out.append(pathlib.Path(match))
    return out


def _signature(path):
    path = pathlib.Path(path)
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
    return [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files]


@dataclass
class Source:
    """One source: a bag (put on the grid), a grid-array file, or a series held in memory."""

    path: str  # the file; for a series in memory, the fallback of its label
    kind: str  # 'bag', 'data' or 'series'
    index: int = 0
    series: object = None  # the data.dataset.Series of kind 'series'


def series_sources(series_list):
    """Return in-memory Sources of ``series_list`` (the studies' and benchmarks' grid series)."""
    return [Source(str(k), 'series', k, series) for k, series in enumerate(series_list)]


def _read_series(source, layout, protocol):
    """First pass over an in-memory series: its record holds the array itself, no cache file."""
    values = np.ascontiguousarray(source.series.select(layout.columns), dtype=np.float64)
    record = dict(segment_record(values, layout, protocol),
                  label=recipe.series_label(source.series, source.path), cache=values)
    scenario = source.series.scenario
    return {'segments': [record], 'dt': float(source.series.dt),
            'scenario': {k: scenario[k] for k in SCENARIO_KEYS if k in scenario}, 'error': None}


def read_source(source, dt, layout, protocol, cache_dir, max_gap=None,
                gap_factor=gaps.GAP_FACTOR):
    """
    First pass over one source: cache its segments' grid arrays, return their records.

    Returns a dict: ``segments`` (records), ``dt``, ``scenario`` (a short summary), ``error``
    (one line, or None). A cache entry of an unchanged file with the same grid settings is
    reused (``--cache DIR`` kept between runs). A series in memory is not cached.
    """
    if source.kind == 'series':
        return _read_series(source, layout, protocol)
    try:
        key_text = json.dumps([str(pathlib.Path(source.path).resolve()), source.kind,
                               _signature(source.path), dt, layout.columns, max_gap,
                               'gap rule', gap_factor, gaps.CADENCE_WINDOW,
                               protocol.train_fraction, protocol.validation_fraction,
                               protocol.max_fit_windows, layout.d, layout.p, layout.channels])
        key = hashlib.sha1(key_text.encode()).hexdigest()[:20]
        index_path = pathlib.Path(cache_dir) / f'{key}.json'
        if index_path.is_file():
            return json.loads(index_path.read_text())
        if source.kind == 'bag':
            series_list = segments.segments_from_bag(source.path, dt, layout.columns, max_gap,
                                                     gap_factor)
            labels = [f'{pathlib.Path(source.path).name}#{k}' for k in range(len(series_list))]
            series_dt = dt
        else:
            one = datasets.load_series(source.path)
            series_list = [one]
            labels = [recipe.series_label(one, pathlib.Path(source.path).stem)]
            series_dt = one.dt
        records = []
        for k, (series, label) in enumerate(zip(series_list, labels)):
            values = series.select(layout.columns)
            cache = pathlib.Path(cache_dir) / f'{key}_{k}.npy'
            save_rows(cache, values)
            records.append(dict(segment_record(values, layout, protocol), label=label,
                                cache=str(cache)))
        scenario = series_list[0].scenario if series_list else {}
        summary = {k: scenario[k] for k in SCENARIO_KEYS if k in scenario}
        result = {'segments': records, 'dt': float(series_dt), 'scenario': summary,
                  'error': None}
        tmp = index_path.with_suffix('.json.tmp')
        tmp.write_text(json.dumps(result))
        os.replace(tmp, index_path)
        return result
    except UserError as error:
        return {'segments': [], 'dt': None, 'scenario': {}, 'error': str(error)}
    except (FileNotFoundError, PermissionError, IsADirectoryError) as error:
        return {'segments': [], 'dt': None, 'scenario': {},
                'error': f'{error.strerror}: {error.filename}'}


class _Items(Dataset):
    """A map-style dataset calling ``function`` on each item (DataLoader workers run it)."""

    def __init__(self, function, items):
        self.function, self.items = function, items

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.function(self.items[i])


def _identity(item):
    return item


def ordered_map(function, items, workers):
    """Yield ``function(item)`` for each item in order, over ``workers`` DataLoader workers."""
    if not items:
        return iter(())
    if workers <= 0:
        return map(function, items)
    return iter(DataLoader(_Items(function, items), batch_size=None, num_workers=workers,
                           collate_fn=_identity))


def make_cache_dir(context, cache=None):
    """Return (cache directory, whether to remove it at the end), the same on every rank."""
    if cache:
        path = pathlib.Path(cache)
        if context.rank == 0:
            path.mkdir(parents=True, exist_ok=True)
        context.barrier()
        return str(path), False
    made = tempfile.mkdtemp(prefix='roll_forecaster_train_') if context.rank == 0 else None
    return context.broadcast_object(made), True


def remove_cache_dir(context, path, temporary, failed=False):
    """
    Remove a temporary cache (rank 0, after every rank is done with it).

    After a failure there is no barrier (the other ranks may be waiting in another collective):
    rank 0 removes it at once.
    """
    if not temporary:
        return
    if not failed:
        context.barrier()
    if context.rank == 0:
        shutil.rmtree(path, ignore_errors=True)
