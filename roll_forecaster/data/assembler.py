"""
The live side of the grid: collect asynchronous samples and hand out model windows tick by tick.

``WindowAssembler`` (used by the node through ``forecast.live``) keeps one bounded
``ChannelBuffer`` per channel and builds the window of each tick from the samples either side
of its grid times (``ticks``), refusing every window that would bridge a dropout (the gap rule,
``gaps.Cadence``) or a rejected sample, which is kept as NaN: no window whose span holds one is
ever built. It hands out exactly the windows the offline ``segments`` cut from the same samples.

Whatever the stamps (NaN, inf, 0, negative, 1e18, repeats, jumps of any size either way), the
work per ``push`` and per ``next_window`` call is bounded by the buffer sizes, never by the length
of a time jump: a refused window moves the grid straight past the dropout or rejected sample that
refused it (computed, not walked tick by tick). Most samples complete no window (about one in
sixteen does at 100 Hz IMU, 20 Hz gauges, 10 Hz grid), so ``next_window`` searches only once
every channel reached the next tick's time (``short``, kept on push: O(1) a sample, and a caller
may test it before calling).
"""

import math

import numpy as np

from roll_forecaster.data.gaps import Cadence, DEFAULT_MAX_GAP, GAP_FACTOR
from roll_forecaster.data.ticks import (bracket_indices, first_tick, last_tick, MAX_TICKS, place,
                                        tick_times)

BUFFER_MARGIN = 1.0  # s kept beyond the d*dt window, for the bracketing samples and late ticks
MAX_SAMPLE_RATE = 1000.0  # Hz: sizes the ring buffers; faster inputs keep a shorter history


class ChannelBuffer:
    """
    Buffer of (stamp, value, gap) samples of one channel, in stamp order.

    ``gap`` marks a sample whose spacing from the one before it is a dropout (``Cadence``).

    It holds at most ``capacity`` samples and drops those older than ``history`` seconds
    before the newest (keeping one beyond, so the oldest window edge stays bracketed). The
    samples sit contiguously in storage twice the capacity, moved to the front when the end is
    reached, so ``arrays`` hands out views and a push costs O(1) amortised.
    """

    def __init__(self, capacity, history):
        self.capacity = int(capacity)
        self.history = float(history)
        self._stamps = np.empty(2 * self.capacity)
        self._values = np.empty(2 * self.capacity)
        self._gaps = np.zeros(2 * self.capacity, bool)
        self._start = 0
        self._end = 0
        self.newest = None  # stamp of the newest sample (a float), None while empty

    def __len__(self):
        return self._end - self._start

    def clear(self):
        """Forget every sample."""
        self._start = self._end = 0
        self.newest = None

    @property
    def oldest(self):
        """Stamp of the oldest sample still held, or None."""
        return self._stamps[self._start] if self._end > self._start else None

    def push(self, stamp, value, gap=False):
        """Append a sample; return False (and keep nothing) unless it is newer than the newest."""
        newest = self.newest
        if newest is not None and stamp <= newest:
            return False
        start, end, stamps = self._start, self._end, self._stamps
        if end == len(stamps):
            count = end - start
            stamps[:count] = stamps[start:end]
            self._values[:count] = self._values[start:end]
            self._gaps[:count] = self._gaps[start:end]
            start, end = 0, count
        stamps[end] = stamp
        self._values[end] = value
        self._gaps[end] = gap
        end += 1
        if end - start > self.capacity:
            start += 1
        horizon = stamp - self.history
        while end - start > 2 and stamps[start + 1] <= horizon:
            start += 1
        self._start, self._end, self.newest = start, end, float(stamp)
        return True

    def pop(self):
        """Forget the newest sample."""
        if self._end > self._start:
            self._end -= 1
            self.newest = float(self._stamps[self._end - 1]) if self._end > self._start else None

    def invalidate_since(self, stamp):
        """Mark the held samples stamped at or after ``stamp`` as rejected (NaN)."""
        first = self._start + np.searchsorted(self._stamps[self._start:self._end], stamp)
        self._values[first:self._end] = np.nan

    def arrays(self):
        """Return (stamps, values) of the held samples, oldest first: views until the next push."""
        return self._stamps[self._start:self._end], self._values[self._start:self._end]

    def gaps(self):
        """Return the dropout flags of the held samples (a view, as ``arrays``)."""
        return self._gaps[self._start:self._end]


class WindowAssembler:
    """
    Collect samples of several channels and hand out model windows tick by tick.

    The window of tick k is the grid times (k-d+1..k)*dt; tick k is ready once every channel
    has a sample at or after k*dt. Its window is built only if no two samples it interpolates
    between are a dropout apart (the gap rule, ``Cadence``: ``gap_factor`` nominal intervals of
    that channel, at least one grid step, at most ``max_gap`` s) and no sample in its span is
    NaN (a rejected sample). A stamp not newer than its channel's newest is dropped; one that
    goes back by more than min(``max_gap``, dt) (a looping bag, a clock reset) restarts every
    channel, and so does a channel's first sample if it is that far behind the others. One more
    than the look-back (``jump_after``: ``history``, at least ``max_gap``) ahead of every sample
    held (a clock jump forward, or every input silent that long) restarts the grid there too.
    ``restarts`` counts every restart (``last_restart_channel`` names the input that caused the
    last one, None for a ``restart()`` call), ``jumps_forward`` and ``last_jump_channel`` the
    forward ones. A stamp that is no usable time (NaN, inf, beyond ``MAX_TICKS`` grid steps) is
    dropped and counted in ``bad_stamps``, and no window interpolates across the place where
    that sample was (``reject``).

    ``assembly_attempts`` counts the windows tried: each ``next_window`` call tries at most one
    more than the dropouts and rejected samples its buffers hold, whatever the stamps.

    ``short``: exactly the channels without a sample at or after ``due`` (the next tick's time;
    -inf before the grid has a tick), so no window is ready while it is non-empty. A channel
    leaves it once a sample reaches ``due`` (stamps only grow between restarts); it is recomputed
    whenever the next tick moves, the buffers are cleared or the channels change.
    """

    def __init__(self, channels, d, dt, max_gap=None, margin=BUFFER_MARGIN,
                 max_rate=MAX_SAMPLE_RATE, gap_factor=GAP_FACTOR):
        self.channels = tuple(channels)
        self.d = int(d)
        self.dt = float(dt)
        self.gap_factor = float(gap_factor)
        self.margin = float(margin)
        ceiling = DEFAULT_MAX_GAP if max_gap is None else float(max_gap)
        # A tick waits for the slowest input's next sample (up to the ceiling later), so each
        # buffer holds the look-back, the ceiling and the margin.
        self.history = self.d * self.dt + ceiling + self.margin
        capacity = math.ceil(self.history * max_rate) + 2
        self.buffers = {c: ChannelBuffer(capacity, self.history) for c in self.channels}
        self.cadences = {c: Cadence(self.gap_factor, ceiling, self.dt) for c in self.channels}
        self.max_gap = ceiling
        self.next_tick = None
        self.out_of_order = 0
        self.restarts = 0
        self.last_restart_channel = None
        self.jumps_forward = 0
        self.last_jump_channel = None
        self.bad_stamps = 0
        self.skipped_ticks = 0
        self.assembly_attempts = 0
        self._max_stamp = MAX_TICKS * self.dt
        self._unplaced = set()  # channels whose last arrival was a sample without a usable stamp
        self._refresh_short()

    @property
    def max_gap(self):
        """Return the ceiling (s) of the gap rule (a backward step beyond min(it, dt) restarts)."""
        return self._max_gap

    @max_gap.setter
    def max_gap(self, seconds):
        self._max_gap = float(seconds)
        self._back = min(self._max_gap, self.dt)  # a step back beyond this restarts
        self._set_history()
        for cadence in self.cadences.values():
            cadence.ceiling = self._max_gap
            cadence.always_fine = min(cadence.ceiling, cadence.floor)

    def _set_history(self):
        """Hold the look-back, the ceiling and the margin (within each buffer's capacity)."""
        self.history = self.d * self.dt + self._max_gap + self.margin
        for buffer in self.buffers.values():
            buffer.history = self.history

    def push(self, channel, stamp, value):
        """
        Add one sample (NaN value: a rejected one); return False if it was dropped.

        Dropped: a stamp not newer than the channel's newest (``out_of_order``), or one that is no
        usable time (``bad_stamps``, see ``reject``).
        """
        buffer = self.buffers[channel]
        try:
            usable = abs(stamp) <= self._max_stamp  # False for NaN and inf too
        except TypeError:
            usable = False
        if not usable:
            self.bad_stamps += 1
            self.reject(channel)
            return False
        previous = newest = buffer.newest
        if newest is None:  # a channel's first sample: compare it with the other channels
            newest = max((b.newest for b in self.buffers.values() if len(b)), default=None)
        if newest is not None and stamp < newest - self._back:
            self.restart()
            self.last_restart_channel = channel
            previous = None
        elif (newest is not None and stamp - newest > self.history
              and stamp - newest > self._max_gap):  # the cheap test first: far ahead of one
            latest = max(b.newest for b in self.buffers.values() if len(b))
            if stamp > latest + self.jump_after:  # ahead of every sample held
                self.restart(same_sensors=True)
                self.jumps_forward += 1
                self.last_restart_channel = self.last_jump_channel = channel
                previous = None
        if previous is not None and stamp <= previous:  # (a restart emptied the buffer)
            self.out_of_order += 1
            return False
        buffer.push(stamp, value, self.cadences[channel].take(stamp))
        if self._unplaced and channel in self._unplaced:
            self._unplaced.discard(channel)
            if previous is not None:  # a rejected sample between the last two: block windows
                self._block_between(buffer, previous, stamp, value)
        if stamp >= self.due:  # this channel now reaches the next tick's time
            self.short.discard(channel)
        return True

    @property
    def jump_after(self):
        """Seconds ahead of every sample held that make a stamp a jump forward (a restart)."""
        return max(self.history, self.max_gap)

    def reject(self, channel):
        """
        Take a sample of ``channel`` whose stamp cannot be used (unknown time, or refused).

        Nothing enters the buffer, but no window will interpolate between the channel's newest
        sample and its next one: the rejected sample was somewhere in between.
        """
        self._unplaced.add(channel)

    def _block_between(self, buffer, previous, stamp, value):
        middle = previous + 0.5 * (stamp - previous)
        if previous < middle < stamp:  # a rejected sample there blocks each window over the gap
            gap = bool(buffer.gaps()[-1])
            buffer.pop()
            buffer.push(middle, math.nan)
            buffer.push(stamp, value, gap)
        else:  # neighbouring floats: nothing fits between, refuse the new sample instead
            buffer.invalidate_since(stamp)

    def restart(self, same_sensors=False):
        """
        Drop all samples and start the grid again (time jumped, or a new input source).

        ``same_sensors`` (a jump forward: the inputs went on after a silence) keeps what the
        gap rule knows of each sensor's cadence, as the offline rule does over a hole.
        """
        for buffer in self.buffers.values():
            buffer.clear()
        for cadence in self.cadences.values():
            if not same_sensors:
                cadence.reset()
        self.next_tick = None
        self._unplaced.clear()
        self.restarts += 1
        self.last_restart_channel = None
        self._refresh_short()

    def keep_only(self, channels, d):
        """
        Go on with these of the channels only, and look-back ``d`` (at most the one so far).

        The samples held stay, so the first window needs no new ones; the other channels'
        samples are dropped. No window may have been handed out yet.
        """
        if self.next_tick is not None or int(d) > self.d:
            raise ValueError('keep_only: before the first window, and with d at most the one held')
        self.channels = tuple(c for c in self.channels if c in channels)
        for channel in list(self.buffers):
            if channel not in self.channels:
                del self.buffers[channel], self.cadences[channel]
                self._unplaced.discard(channel)
        self.d = int(d)
        self._set_history()
        self._refresh_short()

    def fill(self, channel):
        """Return the seconds of history held for ``channel`` as a fraction of d*dt."""
        buffer = self.buffers[channel]
        if len(buffer) < 2:
            return 0.0
        return float((buffer.newest - buffer.oldest) / (self.d * self.dt))

    def _window_bounds(self):
        """Return (earliest, latest) tick whose window the buffers cover, or None."""
        if any(len(b) < 1 for b in self.buffers.values()):
            return None
        earliest = max(first_tick(b.oldest, self.dt) for b in self.buffers.values()) + self.d - 1
        latest = min(last_tick(b.newest, self.dt) for b in self.buffers.values())
        return earliest, latest

    def _refresh_short(self):
        """Recompute ``due`` and ``short`` for the next tick (see the class docstring)."""
        self.due = due = -math.inf if self.next_tick is None else self.next_tick * self.dt
        self.short = {c for c, b in self.buffers.items() if b.newest is None or b.newest < due}

    def next_window(self, out):
        """
        Write the window of the next ready tick into ``out`` [d, channels]; return k or None.

        Call it until it returns None to drain the ready ticks; at most one window per call so
        a caller can bound the time it spends. Ticks whose window spans a dropout are skipped.
        """
        while not self.short:  # else the common case: a set's truth value, O(1)
            bounds = self._window_bounds()
            if bounds is None:
                return None
            earliest, latest = bounds
            if self.next_tick is None:
                self.next_tick = earliest
            elif self.next_tick < earliest:
                self.skipped_ticks += earliest - self.next_tick
                self.next_tick = earliest
            if self.next_tick > latest:
                self._refresh_short()
                return None
            tick = self.next_tick
            times = tick_times(tick - self.d + 1, tick, self.dt)
            self.assembly_attempts += 1
            resume = self._assemble(times, out)
            if resume is None:
                self.next_tick = tick + 1
                self._refresh_short()
                return tick
            # Every tick before ``resume`` has the refusing dropout or sample in its window.
            self.next_tick = resume
            self.skipped_ticks += resume - tick
            self._refresh_short()
        return None

    def _assemble(self, times, out):
        """Fill ``out``; return None, or the first tick whose window avoids what refused this."""
        resume = None
        for column, channel in enumerate(self.channels):
            buffer = self.buffers[channel]
            stamps, values = buffer.arrays()
            gaps = buffer.gaps()
            if resume is None and self._place_clean(stamps, values, gaps, times, out[:, column]):
                continue
            first = np.searchsorted(stamps, times[0], side='right') - 1
            last = np.searchsorted(stamps, times[-1], side='left')
            span_stamps, span_values = stamps[first:last + 1], values[first:last + 1]
            left, right = bracket_indices(span_stamps, times)
            bridged = gaps[first + right] & (left != right)
            if bridged.any() or not np.isfinite(span_values).all():
                gap_ends = first + right[bridged]
                rejected = first + np.flatnonzero(~np.isfinite(span_values))
                start = self._resume_start(stamps, gap_ends, rejected)
                resume = start if resume is None else max(resume, start)
            elif resume is None:
                place(span_stamps, span_values, times, out[:, column])
        return None if resume is None else resume + self.d - 1

    def _place_clean(self, stamps, values, gaps, times, out):
        """
        Interpolate one channel if no gap or rejected sample is near; False: not tried.

        The common case in fewer array operations; it accepts only windows the full check
        below accepts (it tests the spacing before every sample that check tests), and places
        the same samples, so the window is the same.
        """
        right = stamps.searchsorted(times)  # the times lie within the held samples (the bounds)
        if gaps[right].any():
            return False
        first, last = right[0] - (stamps[right[0]] != times[0]), right[-1] + 1
        if not math.isfinite(values[first:last].sum()):
            return False
        out[:] = np.interp(times, stamps[first:last], values[first:last])
        return True

    def _resume_start(self, stamps, gap_ends, rejected):
        """
        Return the first grid index a window may start at to leave these faults behind.

        A dropout ending at sample r is behind a window starting at or after stamps[r]; a
        rejected sample m once the window starts at or after the next sample, stamps[m + 1]
        (after the newest: any grid time past it, tried again when more samples came).
        """
        start = -math.inf
        if len(gap_ends):
            start = first_tick(stamps[gap_ends.max()], self.dt)
        if len(rejected):
            m = rejected.max()
            after = (first_tick(stamps[m + 1], self.dt) if m + 1 < len(stamps)
                     else last_tick(stamps[m], self.dt) + 1)
            start = max(start, after)
        return start
