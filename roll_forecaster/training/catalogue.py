"""
The catalogue of a training run: every segment of every source, the scaler, the balance.

``catalogue`` is the first pass: each rank reads its sources (round robin, ``sources``), the
records are gathered, and every rank builds the same ``Plan``: the segments in (source,
segment) order with their window counts, the min-max scaler fitted on the training parts (exact
in any order), the balance weights (``recipe.series_weights``' rule, from the moments of each
segment's fit targets) and, once ``tsqr.accumulate_arx`` has run, the ARX statistics.
``Plan.part_pieces`` cuts a part's windows into contiguous shares (ranks, workers).
"""

from dataclasses import dataclass, field
import hashlib
import time

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.data import gaps
from roll_forecaster.training import recipe
from roll_forecaster.training.layout import Layout
from roll_forecaster.training.sources import ordered_map, read_source

DETAIL_LIMIT = 1000  # sources, labels and shards listed one by one in the metadata (then counts)


@dataclass
class Segment:
    """One contiguous grid series of a source, as the catalogue knows it."""

    index: int
    label: str
    source: int
    cache: object  # the .npy cache file's path, or the rows themselves (in memory)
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


@dataclass
class Plan:
    """What the first pass found: segments, the scaler, the data summary, the ARX statistics."""

    layout: Layout
    protocol: recipe.Protocol
    dt: float
    segments: list
    sources: list
    scaler: recipe.Scaler = None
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
              gap_factor=gaps.GAP_FACTOR):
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
    return recipe.Scaler(low, np.where(spread > 0, spread, 1.0), roll_min,
                         roll_spread if roll_spread > 0 else 1.0)


def _balance(plan):
    """Set each segment's normalised window weights (recipe.series_weights, streamed)."""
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


def data_summary(plan, patterns):
    """Return the metadata's record of the data the run saw (sources capped, then counted)."""
    listed = plan.sources[:DETAIL_LIMIT]
    digest = hashlib.sha256('\n'.join(s['path'] for s in plan.sources).encode()).hexdigest()
    return {'arguments': [str(p) for p in patterns], 'sources': len(plan.sources),
            'segments': len(plan.segments), 'windows': dict(plan.counts), 'dt': plan.dt,
            'sources_sha256': digest, 'by_source': listed,
            'by_source_left_out': max(0, len(plan.sources) - DETAIL_LIMIT)}
