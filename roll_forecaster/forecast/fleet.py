"""
Fleet training: stream many bags, train on one or many processes (PyTorch DDP), free of ROS.

The protocol is ``training``'s (chronological 8:2 split per series and a validation slice at the
end of the training part, min-max scaling fitted on the training parts, windows of look-back d
and horizon p, Adam, weighted MSE, early stopping that keeps epoch 0 unless a later epoch is
strictly better, the highway started at the ARX whose ridge validates best), with nothing held
in memory that grows with the data:

- **First pass.** Each source (a bag, put on the grid by the node's own code
  ``grid.segments_from_bag``, or a grid-array file) is read once, by one rank (and DataLoader
  worker); the grid series of its segments go to a cache directory (``.npy``, float64, about
  1 % of the bag's size), with per segment its chronological bounds, the min/max of its
  training part and the moments of its fit targets. The catalogue is gathered on every rank, so
  the scaler (min/max: exact in any order) and the balance weights are the same everywhere.
- **ARX statistics.** The highway's least squares are accumulated as a streaming QR (TSQR): per
  segment, the R factor of the weighted, normalised augmented design ``[X, 1, Y]`` (float64,
  chunk by chunk), folded together in the global segment order (segments are computed round
  robin over the ranks and gathered in rounds of one per rank), so the result is bit for bit the
  same for any number of processes. The fit slice's R gives every ridge candidate by ``lstsq``
  on ``[R11; sqrt(ridge n) I]`` (the in-memory design compressed to its R: the same solution,
  cutoff ``rcond`` taken at the in-memory row count), the validation slice's R gives its loss
  ``|R11 W - R12|^2 + |R22|^2`` without cancellation. No normal equations are formed.
- **Windows on the fly.** A rank's share of the fit windows is a contiguous range of the fleet's
  fit windows (equal to one window between ranks x workers), cut into blocks of at most
  ``BLOCK`` consecutive windows of one segment; each epoch visits its blocks in an order seeded
  by (seed, epoch, rank, worker) and passes their windows through a bounded shuffle buffer.
  Every rank takes the same number of steps per epoch (from the gathered window count; a share
  that runs out starts a fresh shuffled pass), so DDP never waits on a rank that has finished.
- **Distributed.** Under ``torchrun`` the processes form a process group (gloo on CPU, NCCL on
  CUDA), the model is wrapped in ``DistributedDataParallel`` (gradients averaged: the global
  batch is world size x batch size), validation losses are all-reduced so every rank takes the
  same early-stopping decision, and only rank 0 writes the artifact.
- **Intervals.** The artifact's split-conformal calibration (``validation_intervals``) is fitted
  on rank 0 from every rank's validation residuals, gathered in rank (= catalogue) order.
"""

from dataclasses import asdict, dataclass, field, replace
import datetime
import glob
import hashlib
import itertools
import json
import math
import os
import pathlib
import shutil
import tempfile
import time

import numpy as np
from roll_forecaster.cli import exit_without_teardown, UserError
from roll_forecaster.data import dataset as datasets
from roll_forecaster.data import grid
from roll_forecaster.forecast import training
from roll_forecaster.forecast.baselines import ARX
from roll_forecaster.forecast.models import Highway, make_model, ScaledForecaster
import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info, IterableDataset

BLOCK = 1024  # consecutive windows of one segment read together (a unit of the epoch order)
CHUNK = 4096  # windows per QR update and per evaluation batch
SHUFFLE_BUFFER = 16384  # windows held by the bounded shuffle buffer of each data stream
REFERENCE_BATCH = 50  # the paper's batch: learning rates are scaled relative to it
LR_SCALINGS = ('sqrt', 'linear', 'none')
DEVICES = ('auto', 'cpu', 'cuda')
DETAIL_LIMIT = 1000  # sources, labels and shards listed one by one in the metadata (then counts)
GLOB_CHARS = set('*?[')


# ---------------------------------------------------------------------------------------------
# Sources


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


# ---------------------------------------------------------------------------------------------
# Processes and devices


@dataclass
class Context:
    """This process's place in the run: rank, world size, device and the process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = 'cpu'
    backend: str = ''
    distributed: bool = False

    @property
    def comm_device(self):
        """Device of the tensors the collectives move (CUDA for NCCL)."""
        return self.device if self.backend == 'nccl' else 'cpu'

    def gather_objects(self, obj):
        """All-gather a picklable object: the list of every rank's, by rank."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size
        torch.distributed.all_gather_object(out, obj)
        return out

    def gather_to_root(self, obj):
        """Gather a picklable object on rank 0: every rank's, by rank, there; None elsewhere."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size if self.rank == 0 else None
        torch.distributed.gather_object(obj, out, dst=0)
        return out

    def broadcast_object(self, obj):
        """Return rank 0's ``obj`` on every rank."""
        if not self.distributed:
            return obj
        box = [obj]
        torch.distributed.broadcast_object_list(box, src=0)
        return box[0]

    def total(self, array):
        """All-reduce (sum) a float64 array; every rank gets rank 0's copy of the result."""
        array = np.asarray(array, dtype=np.float64)
        if not self.distributed:
            return array.copy()
        tensor = torch.as_tensor(array.copy()).to(self.comm_device)
        torch.distributed.all_reduce(tensor)
        torch.distributed.broadcast(tensor, src=0)
        return tensor.cpu().numpy()

    def gather_arrays(self, array):
        """All-gather one float64 array of the same shape from every rank: list by rank."""
        array = np.asarray(array, dtype=np.float64)
        if not self.distributed:
            return [array]
        tensor = torch.as_tensor(np.ascontiguousarray(array)).to(self.comm_device)
        out = [torch.empty_like(tensor) for _ in range(self.world_size)]
        torch.distributed.all_gather(out, tensor)
        return [t.cpu().numpy() for t in out]

    def barrier(self):
        """Wait for every rank."""
        if self.distributed:
            torch.distributed.barrier()


def peak_rss_mb():
    """Return this process's peak resident set size (VmHWM of its own address space), MB."""
    try:
        for line in pathlib.Path('/proc/self/status').read_text().splitlines():
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def launched_by_torchrun():
    """Return True if this process was started by torchrun (its RANK/WORLD_SIZE are set)."""
    return all(key in os.environ for key in ('RANK', 'WORLD_SIZE', 'LOCAL_RANK'))


def resolve_device(device):
    """Return 'cpu' or 'cuda' for ``--device auto|cpu|cuda``; UserError if CUDA is absent."""
    if device not in DEVICES:
        raise UserError(f'--device {device!r} is not one of {DEVICES}')
    if device == 'auto':
        return 'cuda' if torch.cuda.is_available() else 'cpu'
    if device == 'cuda' and not torch.cuda.is_available():
        raise UserError('--device cuda: no CUDA device is available to this torch '
                        f'({torch.__version__})')
    return device


def start(device='auto', timeout_s=1800):
    """
    Join the run: the torchrun process group if launched by torchrun, else a one-process run.

    gloo on CPU, NCCL on CUDA (each process on GPU ``LOCAL_RANK``). Call ``stop`` at the end.
    """
    kind = resolve_device(device)
    if not launched_by_torchrun():
        return Context(device='cuda:0' if kind == 'cuda' else 'cpu')
    rank, world = int(os.environ['RANK']), int(os.environ['WORLD_SIZE'])
    local = int(os.environ['LOCAL_RANK'])
    if kind == 'cuda':
        if local >= torch.cuda.device_count():
            raise UserError(f'LOCAL_RANK {local} but only {torch.cuda.device_count()} GPU(s)')
        torch.cuda.set_device(local)
    backend = 'nccl' if kind == 'cuda' else 'gloo'
    torch.distributed.init_process_group(
        backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    return Context(rank=rank, world_size=world, local_rank=local, backend=backend,
                   device=f'cuda:{local}' if kind == 'cuda' else 'cpu', distributed=True)


def stop(context):
    """Leave the process group (if any)."""
    if context.distributed and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def leave(code):
    """
    End a torchrun worker process: flush its output, then exit without the interpreter's teardown.

    Call it after ``stop``, once everything the process writes is closed. Gloo's worker threads
    release the last collective's work (and the tensors in it) after ``wait()`` has returned, so
    a rank that goes straight on to exit can reach the interpreter's teardown first. The thread
    then takes the GIL, CPython ends it with ``pthread_exit``, the unwind meets a noexcept
    destructor and the process aborts ("terminate called without an active exception",
    SIGABRT). That was rank 1 in 2 of 40 two-process runs on a loaded 2-core machine, backtrace
    ``ProcessGroupGloo::runLoop -> ~AsyncAllgatherWork -> decref_pyobject -> take_gil ->
    PyThread_exit_thread`` beside ``Py_FinalizeEx`` (pytorch/pytorch#179291 describes it).
    ``os._exit`` never runs that teardown.
    """
    exit_without_teardown(code)


# ---------------------------------------------------------------------------------------------
# Parts, windows and the cache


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


def read_rows(path, start, stop):
    """Read rows [start, stop) of a 2-D .npy file without mapping or loading the rest."""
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


@dataclass
class Segment:
    """One contiguous grid series of a source, as the catalogue knows it."""

    index: int
    label: str
    source: int
    cache: str
    n: int
    bounds: tuple
    windows: dict  # part -> (first origin, stride, count)
    input_min: list
    input_max: list
    roll_min: float
    roll_max: float
    fit_target_moments: tuple  # (count, mean, M2) of the raw fit targets
    fit_weight: float = 1.0  # normalised balance weights of its windows (1 without balance)
    validation_weight: float = 1.0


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
        """Raw windows a..b-1 of a segment's part, read from its cache file."""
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


def _signature(path):
    path = pathlib.Path(path)
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]
    return [(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files]


@dataclass
class Source:
    """One input file: a bag (put on the grid) or a grid-array file."""

    path: str
    kind: str  # 'bag' or 'data'
    index: int = 0


def read_source(source, dt, layout, protocol, cache_dir, max_gap=None,
                gap_factor=grid.GAP_FACTOR):
    """
    First pass over one source: cache its segments' grid arrays, return their records.

    Returns a dict: ``segments`` (records), ``dt``, ``scenario`` (a short summary), ``error``
    (one line, or None). A cache entry of an unchanged file with the same grid settings is
    reused (``--cache DIR`` kept between runs).
    """
    try:
        key_text = json.dumps([str(pathlib.Path(source.path).resolve()), source.kind,
                               _signature(source.path), dt, layout.columns, max_gap,
                               'gap rule', gap_factor, grid.CADENCE_WINDOW,
                               protocol.train_fraction, protocol.validation_fraction,
                               protocol.max_fit_windows, layout.d, layout.p, layout.channels])
        key = hashlib.sha1(key_text.encode()).hexdigest()[:20]
        index_path = pathlib.Path(cache_dir) / f'{key}.json'
        if index_path.is_file():
            return json.loads(index_path.read_text())
        if source.kind == 'bag':
            series_list = grid.segments_from_bag(source.path, dt, layout.columns, max_gap,
                                                 gap_factor)
            labels = [f'{pathlib.Path(source.path).name}#{k}' for k in range(len(series_list))]
            series_dt = dt
        else:
            one = datasets.load_series(source.path)
            series_list = [one]
            labels = [training.series_label(one, pathlib.Path(source.path).stem)]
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


SCENARIO_KEYS = ('name', 'fleet_ship', 'heading_deg', 'kg', 'hs', 'tp', 'seed', 'speed',
                 'duration', 'noise', 'short_crested')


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


# ---------------------------------------------------------------------------------------------
# The catalogue (first pass)


@dataclass
class Plan:
    """What the first pass found: segments, the scaler, the data summary, the ARX statistics."""

    layout: Layout
    protocol: training.Protocol
    dt: float
    segments: list
    sources: list
    scaler: training.Scaler = None
    counts: dict = field(default_factory=dict)  # part -> windows
    arx: dict = field(default_factory=dict)  # accumulated R factors
    timing: dict = field(default_factory=dict)

    @property
    def labels(self):
        """Return the labels of the segments, in catalogue order, without repeats."""
        return list(dict.fromkeys(s.label for s in self.segments))

    def part_pieces(self, part, slots):
        """
        Cut the fleet's windows of a part into ``slots`` contiguous, equal (+-1) shares.

        Returns, per slot, a list of pieces (segment index, first window, stop window).
        """
        counts = [s.windows[part][2] for s in self.segments]
        total = sum(counts)
        edges = [total * k // slots for k in range(slots + 1)]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        out = []
        for k in range(slots):
            low, high, pieces = edges[k], edges[k + 1], []
            g = int(np.searchsorted(offsets, low, side='right') - 1)
            while low < high and g < len(counts):
                a = low - offsets[g]
                b = min(counts[g], high - offsets[g])
                if b > a:
                    pieces.append((g, int(a), int(b)))
                low = offsets[g] + b
                g += 1
            out.append(pieces)
        return out


def _fail_together(context, errors):
    """Raise the first error of any rank on every rank (collectives must not be left waiting)."""
    everyone = [e for errs in context.gather_objects(errors) for e in errs]
    if everyone:
        raise UserError(everyone[0])


def catalogue(context, sources, layout, protocol, dt, cache_dir, workers=0, max_gap=None,
              gap_factor=grid.GAP_FACTOR):
    """
    Run the first pass: every rank reads its sources (round robin), the records are gathered.

    Returns a Plan with the segments in (source, segment) order, the scaler fitted on the
    training parts and the balance weights; identical on every rank.
    """
    started = time.perf_counter()
    mine = [s for s in sources if s.index % context.world_size == context.rank]

    def one(source):
        return source.index, read_source(source, dt, layout, protocol, cache_dir, max_gap,
                                         gap_factor)

    results, errors = {}, []
    for index, result in ordered_map(one, mine, workers):
        if result['error']:
            errors.append(result['error'])
        results[index] = result
    _fail_together(context, errors)
    merged = {}
    for part in context.gather_objects(results):
        merged.update(part)
    steps = {round(r['dt'], 9) for r in merged.values() if r['segments']}
    if len(steps) > 1:
        raise UserError(f'data have different grid steps {sorted(steps)}')
    segments, summaries = [], []
    for index in range(len(sources)):
        result = merged[index]
        summaries.append({'path': sources[index].path, 'kind': sources[index].kind,
                          'segments': len(result['segments']), 'scenario': result['scenario']})
        for record in result['segments']:
            windows = {k: tuple(v) for k, v in record['windows'].items()}
            segments.append(Segment(
                index=len(segments), label=record['label'], source=index, cache=record['cache'],
                n=record['n'], bounds=tuple(record['bounds']), windows=windows,
                input_min=record['input_min'], input_max=record['input_max'],
                roll_min=record['roll_min'], roll_max=record['roll_max'],
                fit_target_moments=tuple(record['fit_target_moments'])))
    if not segments:
        raise UserError('no data to train on')
    grid_dt = float(next(iter(steps))) if steps else dt
    plan = Plan(layout=layout, protocol=protocol, dt=grid_dt, segments=segments,
                sources=summaries)
    plan.scaler = _scaler(segments)
    for part in ('fit', 'validation', 'test'):
        plan.counts[part] = int(sum(s.windows[part][2] for s in segments))
        for source in summaries:
            source.setdefault('windows', {})[part] = 0
        for s in segments:
            summaries[s.source]['windows'][part] += s.windows[part][2]
        if not plan.counts[part]:
            raise UserError(f'{part} part has no windows for d={layout.d}, p={layout.p}: '
                            'the series are too short')
    _balance(plan)
    plan.timing['catalogue_s'] = time.perf_counter() - started
    return plan


def _scaler(segments):
    low = np.min([s.input_min for s in segments], axis=0)
    high = np.max([s.input_max for s in segments], axis=0)
    spread = high - low
    roll_min = float(min(s.roll_min for s in segments))
    roll_spread = float(max(s.roll_max for s in segments)) - roll_min
    return training.Scaler(low, np.where(spread > 0, spread, 1.0), roll_min,
                           roll_spread if roll_spread > 0 else 1.0)


def _balance(plan):
    """Set each segment's normalised window weights (training.series_weights, streamed)."""
    if not plan.protocol.balance:
        return
    raw = {}
    for s in plan.segments:
        count, _, m2 = s.fit_target_moments
        if s.windows['fit'][2]:
            variance = (m2 / count) / plan.scaler.roll_range ** 2
            raw[s.index] = 1.0 / max(variance, 1e-12)
    for part, attribute in (('fit', 'fit_weight'), ('validation', 'validation_weight')):
        counted = [(s.windows[part][2], raw[s.index]) for s in plan.segments if s.index in raw]
        total = sum(n for n, _ in counted)
        mean = sum(n * w for n, w in counted) / total if total else 1.0
        for s in plan.segments:
            setattr(s, attribute, raw.get(s.index, 1.0) / mean)


# ---------------------------------------------------------------------------------------------
# ARX by streaming QR


def _r_update(r, block):
    """Return the R factor of ``[r; block]`` (TSQR step)."""
    return np.linalg.qr(np.vstack([r, block]), mode='r')


def _normalised_design(plan, x, y):
    scaler = plan.scaler
    design = scaler.inputs(x).reshape(len(x), -1)
    return np.hstack([design, np.ones((len(x), 1)), scaler.roll(y)])


def arx_accumulators(plan):
    """Names of the R factors the ARX needs: weighted fit/validation, unweighted if balanced."""
    names = ['fit', 'validation']
    if plan.protocol.balance:
        names += ['fit_unweighted', 'validation_unweighted']
    return names


def segment_r(plan, segment):
    """Per-segment R factors of the augmented normalised design (weights folded in)."""
    size = plan.layout.d * len(plan.layout.inputs) + 1 + plan.layout.p
    out = {}
    for name in arx_accumulators(plan):
        part = name.split('_')[0]
        weight = 1.0 if name.endswith('unweighted') else getattr(segment, f'{part}_weight')
        r = np.zeros((size, size))
        count = segment.windows[part][2]
        for a in range(0, count, CHUNK):
            x, y = plan.layout.read(segment, part, a, min(count, a + CHUNK))
            block = _normalised_design(plan, x, y)
            if weight != 1.0:
                block *= np.sqrt(weight)
            r = _r_update(r, block)
        out[name] = r
    return out


def accumulate_arx(context, plan, workers=0):
    """
    Fold the per-segment R factors in catalogue order (same bits for any world size).

    Segment g is computed by rank g mod world size; each round gathers one per rank.
    """
    started = time.perf_counter()
    names = arx_accumulators(plan)
    size = plan.layout.d * len(plan.layout.inputs) + 1 + plan.layout.p
    total = {name: np.zeros((size, size)) for name in names}
    world, rank = context.world_size, context.rank
    mine = [s for s in plan.segments if s.index % world == rank]
    stream = ordered_map(lambda s: segment_r(plan, s), mine, workers)
    for round_start in range(0, len(plan.segments), world):
        if round_start + rank < len(plan.segments):
            stats = next(stream)
            flat = np.concatenate([stats[name].ravel() for name in names])
        else:
            flat = np.zeros(len(names) * size * size)
        for j, other in enumerate(context.gather_arrays(flat)):
            if round_start + j >= len(plan.segments):
                continue
            for k, name in enumerate(names):
                r = other[k * size * size:(k + 1) * size * size].reshape(size, size)
                total[name] = _r_update(total[name], r)
    plan.arx = total
    plan.timing['arx_statistics_s'] = time.perf_counter() - started
    return total


def _solve(r, count, ridge, k):
    r11, r12 = r[:k, :k], r[:k, k:]
    rows = count
    if ridge > 0:
        penalty = np.sqrt(ridge * count) * np.eye(k)[:-1]
        r11 = np.vstack([r11, penalty])
        r12 = np.vstack([r12, np.zeros((k - 1, r12.shape[1]))])
        rows += k - 1
    rcond = np.finfo(np.float64).eps * max(rows, k)
    solution, *_ = np.linalg.lstsq(r11, r12, rcond=rcond)
    return solution


def _squared_errors(r, solution, k):
    """Per-column sum of squared errors of ``design @ solution`` against the targets."""
    inside = r[:k, :k] @ solution - r[:k, k:]
    return np.sum(inside ** 2, axis=0) + np.sum(r[k:, k:] ** 2, axis=0)


def _arx_of(solution, ridge=0.0):
    arx = ARX(ridge=ridge)
    arx.coef, arx.intercept = solution[:-1], solution[-1]
    return arx


def select_arx(plan, ridges=training.HIGHWAY_RIDGES):
    """
    Return (ARX in normalised units, report) as ``training.select_arx`` does, from the R factors.

    Each candidate is ``lstsq`` of the fit slice's R factor with the ridge rows below it; the
    validation loss (weighted, normalised) and RMSE (deg, unweighted) come from the validation
    slice's R factor. Ties go to the smaller ridge.
    """
    k = plan.layout.d * len(plan.layout.inputs) + 1
    n_fit, n_val, p = plan.counts['fit'], plan.counts['validation'], plan.layout.p
    unweighted = 'validation_unweighted' if plan.protocol.balance else 'validation'

    def candidates():
        for ridge in ridges:
            solution = _solve(plan.arx['fit'], n_fit, ridge, k)
            loss = float(np.sum(_squared_errors(plan.arx['validation'], solution, k))
                         / (n_val * p))
            per_step = _squared_errors(plan.arx[unweighted], solution, k) / n_val
            rmse = np.degrees(np.sqrt(per_step) * plan.scaler.roll_range)
            yield ridge, _arx_of(solution, ridge), loss, float(np.mean(rmse))
    return training.choose_ridge(
        candidates(), method='streaming QR (TSQR) of the normalised design, lstsq on its R factor')


def baseline_arx(plan):
    """Plain least-squares ARX of the unweighted fit windows (normalised units)."""
    name = 'fit_unweighted' if plan.protocol.balance else 'fit'
    k = plan.layout.d * len(plan.layout.inputs) + 1
    return _arx_of(_solve(plan.arx[name], plan.counts['fit'], 0.0, k))


def prepare(context, sources, layout, protocol, dt, cache_dir, workers=0, max_gap=None,
            gap_factor=grid.GAP_FACTOR):
    """First pass: the catalogue, the scaler, the balance weights and the ARX statistics."""
    plan = catalogue(context, sources, layout, protocol, dt, cache_dir, workers, max_gap,
                     gap_factor)
    accumulate_arx(context, plan, workers)
    return plan


# ---------------------------------------------------------------------------------------------
# Streams of windows


def split_pieces(pieces, low, high):
    """Return the part [low, high) (in windows, counted along ``pieces``) of a piece list."""
    out, offset = [], 0
    for g, a, b in pieces:
        start, stop = max(a, a + low - offset), min(b, a + high - offset)
        if start < stop:
            out.append((g, start, stop))
        offset += b - a
    return out


class ShuffleBuffer:
    """
    A bounded shuffle buffer over arrays of windows (tf.data style, a batch at a time).

    Incoming rows fill it; once full, each batch taken out is drawn uniformly without
    replacement from what it holds and replaced by as many incoming rows; at the end of the
    stream what is left comes out in random order. It never holds more than ``capacity`` rows.
    """

    def __init__(self, capacity, batch, rng):
        self.capacity, self.batch, self.rng = int(capacity), int(batch), rng
        self.store = None
        self.fill = 0

    def push(self, arrays):
        """Take a dict of row arrays (equal length); yield dicts of rows that leave."""
        n = len(next(iter(arrays.values())))
        if self.store is None:
            self.store = {k: np.empty((self.capacity,) + v.shape[1:], v.dtype)
                          for k, v in arrays.items()}
        position = 0
        while position < n:
            if self.fill < self.capacity:
                take = min(self.capacity - self.fill, n - position)
                for k, v in arrays.items():
                    self.store[k][self.fill:self.fill + take] = v[position:position + take]
                self.fill += take
            else:
                take = min(self.batch, n - position)
                chosen = self.rng.choice(self.capacity, take, replace=False)
                yield {k: v[chosen].copy() for k, v in self.store.items()}
                for k, v in arrays.items():
                    self.store[k][chosen] = v[position:position + take]
            position += take

    def drain(self):
        """Yield what is left, in random order, and empty the buffer."""
        if self.fill:
            order = self.rng.permutation(self.fill)
            yield {k: v[:self.fill][order] for k, v in self.store.items()}
        self.fill = 0


class FitWindows(IterableDataset):
    """
    Stream the fit windows of one rank as batches.

    Each batch holds ``x``, ``y`` (normalised float32), ``w`` (weights), and the segment, window
    and pass of each row (for the record of what each rank saw).

    Each rank holds a contiguous share of the fleet's fit windows (equal to one window), split
    among its workers in proportion to their quotas of the rank's ``steps`` batches; each epoch a
    worker visits its blocks in a seeded order through a ShuffleBuffer and yields exactly its
    quota (every window of its share once, then the first windows of a fresh shuffled pass to
    fill the last batches: fewer than one batch per rank).
    """

    def __init__(self, plan, rank, world_size, workers, batch_size, steps, seed,
                 buffer_size=SHUFFLE_BUFFER, block=BLOCK):
        super().__init__()
        self.plan, self.rank, self.world_size = plan, rank, world_size
        self.workers = max(1, int(workers))
        self.batch_size, self.steps, self.seed = int(batch_size), int(steps), int(seed)
        self.buffer_size, self.block = int(buffer_size), int(block)
        share = plan.part_pieces('fit', world_size)[rank]
        quotas = np.array([self.quota(w) for w in range(self.workers)], np.int64)
        total = sum(b - a for _, a, b in share)
        edges = total * np.concatenate([[0], np.cumsum(quotas)]) // max(1, self.steps)
        self.slots = [split_pieces(share, int(edges[w]), int(edges[w + 1]))
                      for w in range(self.workers)]
        self.epoch = 0

    def set_epoch(self, epoch):
        """Select the epoch (the order of blocks and the shuffle depend on it)."""
        self.epoch = int(epoch)

    def pieces(self, worker):
        """Return the (segment, first, stop) fit-window pieces of this rank's ``worker``."""
        return self.slots[worker]

    def quota(self, worker):
        """Return the number of batches ``worker`` yields per epoch."""
        return self.steps // self.workers + (worker < self.steps % self.workers)

    def _blocks(self, worker):
        out = []
        for g, a, b in self.pieces(worker):
            out += [(g, s, min(b, s + self.block)) for s in range(a, b, self.block)]
        return out

    def _rows(self, block, cycle):
        g, a, b = block
        segment = self.plan.segments[g]
        x, y = self.plan.layout.read(segment, 'fit', a, b)
        scaler = self.plan.scaler
        return {'x': scaler.inputs(x).astype(np.float32),
                'y': scaler.roll(y).astype(np.float32),
                'w': np.full(len(x), segment.fit_weight, np.float32),
                'segment': np.full(len(x), g, np.int64),
                'window': np.arange(a, b, dtype=np.int64),
                'cycle': np.full(len(x), cycle, np.int64)}

    def __iter__(self):
        """Yield this worker's batches of the current epoch."""
        info = get_worker_info()
        worker = info.id if info is not None else 0
        if info is not None and info.num_workers != self.workers:
            raise RuntimeError('FitWindows was built for a different number of workers')
        return self.batches(worker)

    def batches(self, worker):
        """Yield the batches of ``worker`` (of this rank) in the current epoch."""
        quota = self.quota(worker)
        blocks = self._blocks(worker)
        if quota and not blocks:
            raise UserError(f'rank {self.rank} worker {worker} has no fit windows: use fewer '
                            'processes or --workers for this little data')
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, worker])
        capacity = min(self.buffer_size, sum(b - a for _, a, b in blocks)) or 1
        pending, emitted, cycle = [], 0, 0
        while emitted < quota:
            buffer = ShuffleBuffer(capacity, self.batch_size, rng)
            shuffled = itertools.chain.from_iterable(
                buffer.push(self._rows(blocks[index], cycle))
                for index in rng.permutation(len(blocks)))
            for rows in itertools.chain(shuffled, buffer.drain()):
                pending.append(rows)
                for batch in self._batches(pending):
                    yield batch
                    emitted += 1
                    if emitted == quota:
                        return
            cycle += 1

    def _batches(self, pending):
        """Take the full batches off ``pending`` (a list of row dicts), leave the rest in it."""
        total = sum(len(p['x']) for p in pending)
        if total < self.batch_size:
            return
        joined = ({k: np.concatenate([p[k] for p in pending]) for k in pending[0]}
                  if len(pending) > 1 else pending[0])
        pending.clear()
        full = total // self.batch_size * self.batch_size
        if full < total:
            pending.append({k: v[full:] for k, v in joined.items()})
        for start in range(0, full, self.batch_size):
            yield {k: torch.from_numpy(v[start:start + self.batch_size])
                   for k, v in joined.items()}


def iterate_part(plan, part, rank, world_size, chunk=CHUNK):
    """Yield (segment, raw x, raw y) chunks of this rank's contiguous share of a part."""
    for g, a, b in plan.part_pieces(part, world_size)[rank]:
        segment = plan.segments[g]
        for s in range(a, b, chunk):
            x, y = plan.layout.read(segment, part, s, min(b, s + chunk))
            yield segment, x, y


# ---------------------------------------------------------------------------------------------
# Training


@dataclass
class Options:
    """How to run the training: batch per process, workers, learning-rate scaling, buffer."""

    batch_size: int = REFERENCE_BATCH
    workers: int = 0
    lr_scaling: str = 'sqrt'
    shuffle_buffer: int = SHUFFLE_BUFFER


def scaled_learning_rate(base, global_batch, scaling):
    """
    Learning rate for a global batch (world size x batch size) from the rate at batch 50.

    ``sqrt`` (default): base x sqrt(global / 50), the square-root rule for Adam (its update
    noise scales as 1/sqrt(batch)); ``linear``: base x global / 50 (Goyal et al., for SGD);
    ``none``: base. At batch 50 on one process all three give the paper's rate.
    """
    ratio = global_batch / REFERENCE_BATCH
    if scaling == 'sqrt':
        return base * math.sqrt(ratio)
    if scaling == 'linear':
        return base * ratio
    if scaling == 'none':
        return base
    raise UserError(f'--lr-scaling {scaling!r} is not one of {LR_SCALINGS}')


def steps_per_epoch(plan, world_size, batch_size):
    """Return the steps every rank takes per epoch: its largest share of fit windows / batch."""
    largest = max(sum(b - a for _, a, b in pieces)
                  for pieces in plan.part_pieces('fit', world_size))
    return max(1, -(-largest // batch_size))


def _validation_loss(context, plan, net):
    """All-reduced weighted validation loss (normalised units), as training.train's."""
    device = context.device
    total = 0.0
    net.eval()
    with torch.no_grad():
        for segment, x, y in iterate_part(plan, 'validation', context.rank, context.world_size):
            x = torch.as_tensor(plan.scaler.inputs(x), dtype=torch.float32, device=device)
            y = torch.as_tensor(plan.scaler.roll(y), dtype=torch.float32, device=device)
            error = ((net(x) - y) ** 2).mean(dim=1).double()
            total += float(error.sum()) * segment.validation_weight
    return float(context.total([total])[0] / plan.counts['validation'])


def _init_highway(net, arx):
    with torch.no_grad():
        net.linear.weight.copy_(torch.as_tensor(arx.coef.T, dtype=torch.float32))
        net.linear.bias.copy_(torch.as_tensor(arx.intercept, dtype=torch.float32))
        last = net.net.head[-1]
        last.weight.zero_()
        last.bias.zero_()


class Coverage:
    """Per segment, the lowest and highest fit window and the count a rank saw in a pass."""

    def __init__(self, n_segments):
        self.low = np.full(n_segments, np.iinfo(np.int64).max, np.int64)
        self.high = np.full(n_segments, -1, np.int64)
        self.count = np.zeros(n_segments, np.int64)

    def add(self, segment, window):
        """Record a batch's rows (numpy int arrays)."""
        np.minimum.at(self.low, segment, window)
        np.maximum.at(self.high, segment, window)
        np.add.at(self.count, segment, 1)

    def shards(self, plan):
        """Return [{'segment', 'fit_windows': [low, high], 'count'}] of the segments seen."""
        return [{'segment': plan.segments[g].label, 'segment_index': int(g),
                 'fit_windows': [int(self.low[g]), int(self.high[g])],
                 'count': int(self.count[g])} for g in np.flatnonzero(self.count)]


def fit(context, plan, arch, hyperparameters, seed, protocol, options, progress=None):
    """
    Train ``arch`` on the plan's streams; return (ScaledForecaster on the CPU, history).

    Every rank runs this; the early-stopping decision comes from the all-reduced validation loss,
    so all ranks stop together with the same best weights.
    """
    torch.manual_seed(seed)
    layout = plan.layout
    net = make_model(arch, len(layout.inputs), layout.d, layout.p, **(hyperparameters or {}))
    highway_arx = None
    if isinstance(net, Highway):
        arx, highway_arx = select_arx(plan)
        _init_highway(net, arx)
    device = torch.device(context.device)
    net.to(device)
    model = net
    if context.distributed:
        model = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == 'cuda' else None,
            gradient_as_bucket_view=True, static_graph=True)
    global_batch = options.batch_size * context.world_size
    protocol = replace(protocol, batch_size=options.batch_size,
                       learning_rate=scaled_learning_rate(protocol.learning_rate, global_batch,
                                                          options.lr_scaling))
    optimiser = torch.optim.Adam(training._parameter_groups(net, protocol),
                                 lr=protocol.learning_rate)
    steps = steps_per_epoch(plan, context.world_size, options.batch_size)
    stream = FitWindows(plan, context.rank, context.world_size, options.workers,
                        options.batch_size, steps, seed, options.shuffle_buffer)
    loader = DataLoader(stream, batch_size=None, num_workers=options.workers,
                        pin_memory=device.type == 'cuda')
    coverage = Coverage(len(plan.segments))
    started = time.perf_counter()
    best_loss = _validation_loss(context, plan, net)
    best_state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    best_epoch, history, step_seconds, epoch_seconds = 0, [best_loss], 0.0, []
    for epoch in range(1, protocol.max_epochs + 1):
        net.train()
        stream.set_epoch(epoch)
        step_started = time.perf_counter()
        taken = 0
        for batch in loader:
            if epoch == 1:
                first = batch['cycle'].numpy() == 0
                coverage.add(batch['segment'].numpy()[first], batch['window'].numpy()[first])
            x = batch['x'].to(device, non_blocking=True)
            y = batch['y'].to(device, non_blocking=True)
            w = batch['w'].to(device, non_blocking=True)
            loss = torch.mean(((model(x) - y) ** 2).mean(dim=1) * w)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            taken += 1
        if taken != steps:
            raise RuntimeError(f'rank {context.rank} took {taken} steps, not {steps}')
        step_seconds += time.perf_counter() - step_started
        val_loss = _validation_loss(context, plan, net)
        epoch_seconds.append(time.perf_counter() - step_started)
        history.append(val_loss)
        if val_loss < best_loss:
            best_loss, best_epoch = val_loss, epoch
            best_state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        if progress is not None:
            progress(epoch, val_loss)
        if epoch - best_epoch >= protocol.patience:
            break
    loop_seconds = time.perf_counter() - started
    epochs_run = len(history) - 1
    net.load_state_dict(best_state)
    net.to('cpu')
    scaler = plan.scaler
    module = ScaledForecaster(net.eval(), scaler.input_min, scaler.input_range,
                              scaler.roll_min, scaler.roll_range).eval()
    windows_per_epoch = steps * options.batch_size * context.world_size
    seen = context.gather_objects(coverage.shards(plan))
    info = {'epochs_run': epochs_run, 'best_epoch': best_epoch, 'validation_loss': history,
            'protocol': asdict(protocol)}
    if highway_arx is not None:
        info['highway_arx'] = highway_arx
    info['distributed'] = {
        'engine': 'stream', 'world_size': context.world_size,
        'backend': context.backend or 'none (one process)', 'device': str(device),
        'device_name': (torch.cuda.get_device_name(device) if device.type == 'cuda'
                        else 'cpu'),
        'batch_size_per_process': options.batch_size, 'global_batch': global_batch,
        'lr_scaling': options.lr_scaling, 'learning_rate': protocol.learning_rate,
        'workers_per_process': options.workers, 'shuffle_buffer': options.shuffle_buffer,
        'block': BLOCK, 'steps_per_epoch': steps, 'windows_per_epoch': windows_per_epoch,
        'shards_epoch_1': [_capped(s) for s in seen],
        'fit_windows_seen_epoch_1': [int(sum(e['count'] for e in s)) for s in seen]}
    info['timing'] = dict(plan.timing, train_loop_s=loop_seconds, train_steps_s=step_seconds,
                          epoch_s=epoch_seconds, windows_trained=windows_per_epoch * epochs_run,
                          windows_per_s=windows_per_epoch * epochs_run / loop_seconds,
                          step_windows_per_s=windows_per_epoch * epochs_run / step_seconds)
    return module, info


def _capped(entries):
    if len(entries) <= DETAIL_LIMIT:
        return entries
    return entries[:DETAIL_LIMIT] + [{'more_segments': len(entries) - DETAIL_LIMIT}]


# ---------------------------------------------------------------------------------------------
# Evaluation


def evaluate(context, plan, module, arx):
    """
    Score the model, the plain ARX and persistence on the validation and test parts.

    Returns (validation RMSE per step of the model, deg; {label: {name: per-step RMSE, deg}};
    pooled test RMSE per step {name: ...}), all-reduced over the ranks.
    """
    started = time.perf_counter()
    layout, scaler = plan.layout, plan.scaler
    device = torch.device(context.device)
    module = module.to(device)
    names = ['model', 'arx'] + (['persistence'] if layout.channels[0] == 'roll' else [])
    p = layout.p
    validation = np.zeros(p + 1)
    for _, x, y in iterate_part(plan, 'validation', context.rank, context.world_size):
        forecast = _forecast(module, x, device)
        validation[:p] += np.sum((forecast - y) ** 2, axis=0)
        validation[p] += len(x)
    sums = np.zeros((len(plan.segments), len(names), p))
    counts = np.zeros(len(plan.segments))
    for segment, x, y in iterate_part(plan, 'test', context.rank, context.world_size):
        forecasts = [_forecast(module, x, device),
                     arx.predict(scaler.inputs(x)) * scaler.roll_range + scaler.roll_min]
        if 'persistence' in names:
            forecasts.append(np.repeat(x[:, -1, 0][:, None], p, axis=1))
        for k, forecast in enumerate(forecasts):
            sums[segment.index, k] += np.sum((forecast - y) ** 2, axis=0)
        counts[segment.index] += len(x)
    validation = context.total(validation)
    reduced = context.total(np.concatenate([sums.ravel(), counts]))
    sums = reduced[:sums.size].reshape(sums.shape)
    counts = reduced[sums.size:]
    module.to('cpu')
    by_label = {}
    for segment in plan.segments:
        entry = by_label.setdefault(segment.label, [np.zeros((len(names), p)), 0.0])
        entry[0] += sums[segment.index]
        entry[1] += counts[segment.index]

    def rmse(total, count):
        return np.degrees(np.sqrt(total / max(count, 1))).tolist()
    labels = {label: {name: rmse(total[k], count) for k, name in enumerate(names)}
              for label, (total, count) in by_label.items() if count}
    pooled = {name: rmse(sums[:, k].sum(axis=0), counts.sum()) for k, name in enumerate(names)}
    plan.timing['evaluation_s'] = time.perf_counter() - started
    return rmse(validation[:p], validation[p]), labels, pooled


def validation_intervals(context, plan, module):
    """
    Return the interval calibration on the validation slice (``training.validation_intervals``).

    Each rank forecasts its contiguous share of the validation windows (``iterate_part``) and
    keeps those of global index 0, k, 2k, ... (``training.calibration_stride``: all of them up
    to ``training.CALIBRATION_WINDOWS``, so what is held stays bounded); their residuals [n, p]
    and roll RMS [n] go to rank 0 in rank order, which is the catalogue order of a one-process
    run, and rank 0 applies the one-process rule to them, so the result does not depend on which
    rank scored which window. Returns the meta entry on rank 0, None elsewhere.
    """
    layout = plan.layout
    total = plan.counts['validation']
    stride = training.calibration_stride(total)
    device = torch.device(context.device)
    module = module.to(device)
    position = total * context.rank // context.world_size  # part_pieces' share edges
    residuals, rms = [np.zeros((0, layout.p))], [np.zeros(0)]
    for _, x, y in iterate_part(plan, 'validation', context.rank, context.world_size):
        keep = (position + np.arange(len(x))) % stride == 0
        position += len(x)
        if stride > 1:
            x, y = x[keep], y[keep]
        if not len(x):
            continue
        residuals.append(y - _forecast(module, x, device))
        rms.append(training.roll_rms_of(x, layout.channels))
    module.to('cpu')
    with_roll = 'roll' in layout.channels
    mine = (np.concatenate(residuals), np.concatenate(rms) if with_roll else None)
    del residuals, rms
    gathered = context.gather_to_root(mine)
    del mine
    if gathered is None:
        return None

    def joined(k):
        parts = [entry[k] for entry in gathered]
        return parts[0] if len(parts) == 1 else np.concatenate(parts)
    return training.validation_intervals(joined(0), joined(1) if with_roll else None, total)


def _forecast(module, x, device):
    with torch.no_grad():
        tensor = torch.as_tensor(x, dtype=torch.float32).to(device)
        return module(tensor).double().cpu().numpy()


def data_summary(plan, patterns):
    """Return the metadata's record of the data the run saw (sources capped, then counted)."""
    listed = plan.sources[:DETAIL_LIMIT]
    digest = hashlib.sha256('\n'.join(s['path'] for s in plan.sources).encode()).hexdigest()
    return {'arguments': [str(p) for p in patterns], 'sources': len(plan.sources),
            'segments': len(plan.segments), 'windows': dict(plan.counts), 'dt': plan.dt,
            'sources_sha256': digest, 'by_source': listed,
            'by_source_left_out': max(0, len(plan.sources) - DETAIL_LIMIT)}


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
