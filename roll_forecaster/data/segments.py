"""
The offline side of the grid: whole recorded channels cut into gap-free segments on the grid.

``train --bag``, ``evaluate bag`` and the scoring put a recording on the grid with
``segments_from_channels`` (or ``segments_from_bag``, which reads the bag first): the grid is cut
exactly where the live ``assembler`` refuses windows (a dropout by the gap rule,
``gaps.gap_flags``, or a rejected, NaN sample), so every window of a segment is the window the
node builds from the same samples. Grid times are built only where every channel has samples
(the covered tick ranges of each channel intersected first), so a jump of the stamps costs
nothing, whatever its size; samples whose stamp is no usable time are left out.
"""

import numpy as np

from roll_forecaster.cli import UserError
from roll_forecaster.data import bagio
from roll_forecaster.data.dataset import Series
from roll_forecaster.data.gaps import DEFAULT_MAX_GAP, GAP_FACTOR, gap_flags
from roll_forecaster.data.ticks import (bracket_indices, first_tick, last_tick, MAX_TICKS, place,
                                        tick_times)


def covered_ticks(stamps, dt, gaps):
    """
    Return [k_first, k_last] tick ranges at which ``stamps`` (increasing) bracket no dropout.

    The samples are split before each sample flagged in ``gaps`` (``gap_flags``); each run
    covers the grid times from its first to its last sample. Cost: the number of samples.
    """
    if len(stamps) == 0:
        return np.empty((0, 2), np.int64)
    cuts = np.flatnonzero(gaps[1:])
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts, [len(stamps) - 1]])
    ranges = np.array([(first_tick(stamps[a], dt), last_tick(stamps[b], dt))
                       for a, b in zip(starts, ends)], np.int64).reshape(-1, 2)
    return ranges[ranges[:, 0] <= ranges[:, 1]]


def intersect_ranges(a, b):
    """Return the tick ranges (inclusive pairs, sorted, disjoint) in both ``a`` and ``b``."""
    out = []
    i = j = 0
    while i < len(a) and j < len(b):
        low, high = max(a[i, 0], b[j, 0]), min(a[i, 1], b[j, 1])
        if low <= high:
            out.append((low, high))
        if a[i, 1] < b[j, 1]:
            i += 1
        else:
            j += 1
    return np.array(out, np.int64).reshape(-1, 2)


def merge_touching(ranges):
    """Join sorted disjoint tick ranges that touch (one ends at k, the next starts at k + 1)."""
    merged = []
    for low, high in ranges:
        if merged and low <= merged[-1][1] + 1:
            merged[-1][1] = max(merged[-1][1], high)
        else:
            merged.append([low, high])
    return merged


def _clean(stamps, values, dt):
    """Drop unusable stamps, then each sample not newer than those before it (as live does)."""
    stamps, values = np.asarray(stamps, float), np.asarray(values, float)
    usable = np.isfinite(stamps) & (np.abs(stamps) <= MAX_TICKS * dt)
    stamps, values = stamps[usable], values[usable]
    if np.any(np.diff(stamps) <= 0):
        keep = np.concatenate([[True], np.diff(np.maximum.accumulate(stamps)) > 0])
        stamps, values = stamps[keep], values[keep]
    return stamps, values


def segments_from_channels(samples, dt, channels, max_gap=None, scenario=None,
                           gap_factor=GAP_FACTOR):
    """
    Put whole recorded channels on the grid: a list of gap-free, finite Series.

    ``samples`` maps channel name to (stamps_s, values). Every channel is placed on the grid
    times both ends of which every channel covers; the grid is cut wherever a channel has a
    dropout (the gap rule: ``gap_factor`` nominal intervals, at least ``dt``, at most
    ``max_gap``, default ``DEFAULT_MAX_GAP``) or a NaN sample, exactly where the live
    ``WindowAssembler`` refuses windows. Segments shorter than two ticks are left out.
    Grid times are made only where every channel has samples (a jump from 10 s to 1.7e9 s
    costs nothing); samples whose stamp is no usable time (NaN, inf, beyond ``MAX_TICKS`` grid
    steps) are left out.
    """
    max_gap = DEFAULT_MAX_GAP if max_gap is None else max_gap
    channels = tuple(channels)
    missing = [c for c in channels if c not in samples or len(samples[c][0]) == 0]
    if missing:
        raise UserError(f'recording has no samples for channel(s) {missing}')
    arrays = {}
    for c in channels:
        stamps, values = _clean(*samples[c], dt)
        arrays[c] = stamps, values, gap_flags(stamps, gap_factor, max_gap, dt)
    ranges = None
    for stamps, _, gaps in arrays.values():
        covered = covered_ticks(stamps, dt, gaps)
        ranges = covered if ranges is None else intersect_ranges(ranges, covered)
    segments = []
    for k_first, k_last in merge_touching(ranges):
        for start, stop, times, grid in _segments_in(arrays, channels, k_first, k_last, dt):
            segments.append(Series(time=times[start:stop], values=grid[start:stop],
                                   channels=channels, dt=dt, scenario=dict(scenario or {})))
    return segments


def _segments_in(arrays, channels, k_first, k_last, dt):
    """Yield (start, stop, times, grid) of the segments between ticks k_first and k_last."""
    times = tick_times(k_first, k_last, dt)
    grid = np.empty((len(times), len(channels)))
    usable = np.ones(len(times), bool)
    cut_before = np.zeros(len(times), bool)  # a rejected sample strictly between t_{i-1} and t_i
    for column, channel in enumerate(channels):
        stamps, values, gaps = arrays[channel]
        place(stamps, values, times, grid[:, column])
        left, right = bracket_indices(stamps, times)
        usable &= ~(gaps[right] & (left != right))
        usable &= np.isfinite(values[left]) & np.isfinite(values[right])
        rejected = stamps[~np.isfinite(values)]
        after = np.searchsorted(times, rejected, side='left')
        between = (after > 0) & (after < len(times))
        between[between] &= times[after[between]] != rejected[between]
        cut_before[after[between]] = True
    ends = np.flatnonzero(~usable | cut_before)
    continues = np.concatenate([[False], usable[:-1] & ~cut_before[1:]])
    for start in np.flatnonzero(usable & ~continues):
        following = ends[np.searchsorted(ends, start, side='right'):]
        stop = following[0] if len(following) else len(times)
        if stop - start >= 2:
            yield start, stop, times, grid


def segments_from_bag(path, dt, channels, max_gap=None, gap_factor=GAP_FACTOR):
    """Read a rosbag2 bag (``bagio.read_bag``) and put it on the grid: list of Series."""
    recording = bagio.read_bag(path)
    return segments_from_channels(recording.channels, dt, channels, max_gap,
                                  scenario=recording.scenario, gap_factor=gap_factor)
