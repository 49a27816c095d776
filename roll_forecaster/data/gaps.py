"""
The gap rule: when the spacing between two samples of one channel is a dropout (ROS-free).

A grid time whose neighbouring samples are a dropout apart is not used: a dropout is never
bridged by a straight line. What a dropout is depends on the sensor: a spacing above
``gap_factor`` (default ``GAP_FACTOR``, 2.5) times the channel's nominal sample interval (the
running median of its last ``CADENCE_WINDOW`` spacings, estimated from the stream), never below
one grid step and never above the ceiling ``max_gap`` (default ``DEFAULT_MAX_GAP``, 0.5 s, a
quarter of the roll period). So a 10.8 Hz IMU whose stamps jitter is never cut by its jitter, a
5 Hz gauge on a 10 Hz grid is interpolated between its samples, and a lost run of samples is a
dropout. ``Cadence`` decides sample by sample for the live ``assembler``; ``gap_flags`` is the
same rule vectorised over a whole recording for the offline ``segments``, and flags the same
spacings.
"""

import numpy as np

DEFAULT_MAX_GAP = 0.5  # s: the ceiling of the gap rule, and the node's input staleness limit
GAP_FACTOR = 2.5  # a spacing above this many nominal sample intervals is a dropout
CADENCE_WINDOW = 32  # spacings in the running median that estimates a channel's sample interval


class Cadence:
    """
    The gap rule of one channel: tell whether the spacing before a new sample is a dropout.

    The nominal sample interval is the median of the last ``window`` spacings (before the new
    one, so a dropout is judged against the cadence before it); the spacing is a dropout if it
    exceeds ``min(ceiling, max(floor, factor * median))``, and ``ceiling`` while no spacing is
    known. A spacing not above ``min(ceiling, floor)`` is never one, and costs no median.
    """

    def __init__(self, factor, ceiling, floor, window=CADENCE_WINDOW):
        self.factor, self.ceiling, self.floor = float(factor), float(ceiling), float(floor)
        self.always_fine = min(self.ceiling, self.floor)
        self._spacings = np.empty(int(window))
        self._count = 0
        self.last = None

    def reset(self):
        """Forget the cadence (a new source)."""
        self._count = 0
        self.last = None

    def limit(self):
        """Return the longest spacing the next sample may have without being a dropout."""
        if self._count == 0:
            return self.ceiling
        held = self._spacings[:min(self._count, len(self._spacings))]
        return min(self.ceiling, max(self.floor, self.factor * float(np.median(held))))

    def take(self, stamp):
        """Record a sample newer than the last; return True if the spacing before it is a gap."""
        if self.last is None:
            self.last = stamp
            return False
        spacing = stamp - self.last
        gap = spacing > self.always_fine and spacing > self.limit()
        self._spacings[self._count % len(self._spacings)] = spacing
        self._count += 1
        self.last = stamp
        return gap


def gap_flags(stamps, factor, ceiling, floor, window=CADENCE_WINDOW):
    """
    Return, per sample of increasing ``stamps``, whether the spacing before it is a dropout.

    The same decisions as feeding the stamps one by one to ``Cadence`` (the same medians of the
    same spacings), vectorised where the running window is full.
    """
    stamps = np.asarray(stamps, float)
    flags = np.zeros(len(stamps), bool)
    if len(stamps) < 2:
        return flags
    spacings = np.diff(stamps)
    candidates = np.flatnonzero(spacings > min(ceiling, floor))
    early = candidates[candidates < window]
    late = candidates[candidates >= window]
    for j in early:
        if j == 0:
            flags[1] = spacings[0] > ceiling
            continue
        limit = min(ceiling, max(floor, factor * float(np.median(spacings[:j]))))
        flags[j + 1] = spacings[j] > limit
    if len(late):
        history = np.lib.stride_tricks.sliding_window_view(spacings, window)
        for chunk in range(0, len(late), 65536):  # bounded memory on long recordings
            part = late[chunk:chunk + 65536]
            medians = np.median(history[part - window], axis=1)
            limits = np.minimum(ceiling, np.maximum(floor, factor * medians))
            flags[part + 1] = spacings[part] > limits
    return flags
