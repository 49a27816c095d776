"""
The window stream of one rank: its share of the fit windows, shuffled, as batches.

A rank's share of the fit windows is a contiguous range of the fleet's (equal to one window
between ranks x workers, ``Plan.part_pieces``), cut into blocks of at most ``BLOCK`` consecutive
windows of one segment; each epoch visits its blocks in an order seeded by (seed, epoch, rank,
worker) and passes their windows through a bounded ``ShuffleBuffer``. Every rank yields the same
number of batches per epoch (a share that runs out starts a fresh shuffled pass), so DDP never
waits on a rank that has finished. ``iterate_part`` reads a rank's share of a part in chunks, in
order (validation, test, calibration).
"""

import itertools

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.training.layout import CHUNK
import torch
from torch.utils.data import get_worker_info, IterableDataset

BLOCK = 1024  # consecutive windows of one segment read together (a unit of the epoch order)
SHUFFLE_BUFFER = 16384  # windows held by the bounded shuffle buffer of each data stream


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
