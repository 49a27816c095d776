"""
Samples in: the checks of each sample and its way onto the grid (ROS-free).

``SampleIntake`` is the part of ``roll_forecaster.forecast.live.LiveForecaster`` that takes
samples: ``push_imu`` / ``push_roll`` / ``push_gauge`` check the stamp against ``clock``
(``roll_forecaster.data.input_checks``), then the value (a physically impossible roll, rate or
elevation, a frozen gauge), count what was received and rejected per input (``/diagnostics``),
and put the sample on the grid (``roll_forecaster.data.assembler.WindowAssembler``), a rejected
one as NaN so no window holds it. It owns the grid, the frozen-gauge detectors, the counters and
the samples held back (``hold``); it tells whoever wired it (``on_accepted``) of each sample the
grid accepted, and knows nothing of experts, mixtures or bands.
"""

import math

from roll_forecaster.data import input_checks
from roll_forecaster.data.assembler import WindowAssembler

HOLD_AT_MOST = 16  # samples held back at most: one grid step's worth at 100 Hz IMU, 20 Hz gauges


class SampleIntake:
    """
    The sample checks, counters and grid of ``LiveForecaster``.

    ``inputs`` are every input it may use (until ``keep_only`` narrows the grid to those
    chosen), ``d`` the look-back of the windows, ``settings`` the forecaster's ``Settings``
    (its input checks; the setters change them at run time). ``on_accepted(channel, stamp)``,
    if given, is called for each sample the grid accepted.
    """

    def __init__(self, inputs, d, dt, settings, on_accepted=None):
        self.settings = settings
        self.on_accepted = on_accepted
        self.assembler = WindowAssembler(inputs, d, dt, max_gap=settings.max_input_staleness,
                                         gap_factor=settings.gap_factor)
        self.frozen = {c: input_checks.FrozenDetector(settings.gauge_frozen_after)
                       for c in inputs if c.startswith('wave_')}
        self.frozen_since = dict.fromkeys(self.frozen)
        self.received = dict.fromkeys(inputs, 0)
        self.rejected = dict.fromkeys(inputs, 0)
        self.rejected_total = dict.fromkeys(inputs, 0)
        self.rejected_reason = dict.fromkeys(inputs, '')
        self.ignored = dict.fromkeys(inputs, 0)  # samples of inputs left out after the choice
        self.clock = None  # callable giving the receiving clock (s), for the stamp check
        self.now = None  # the clock reading of the sample being pushed, if taken when it arrived
        self.held, self.held_reached = [], set()  # samples held back (``hold``)

    def keep_only(self, channels, d):
        """Narrow the grid to ``channels`` and windows of ``d`` ticks (the inputs chosen)."""
        self.assembler.keep_only(channels, d)
        for channel in list(self.frozen):
            if channel not in channels:
                del self.frozen[channel]

    def delivered(self):
        """Return the inputs whose grid buffer holds two samples or more (in input order)."""
        return [c for c, buffer in self.assembler.buffers.items() if len(buffer) >= 2]

    def set_max_input_staleness(self, seconds):
        """Set the ceiling of the gap rule: the longest spacing ever interpolated over."""
        self.settings.max_input_staleness = seconds
        self.assembler.max_gap = seconds

    def set_gauge_frozen_after(self, seconds):
        """Set the seconds of one repeated gauge value that make the gauge frozen."""
        self.settings.gauge_frozen_after = seconds
        for detector in self.frozen.values():
            detector.frozen_after = seconds

    def restart(self):
        """Forget every sample (a new input source never shares a window with the old one)."""
        self.held.clear()
        self.held_reached.clear()
        self.assembler.restart()
        self._reset_detectors()

    def hold(self, channel, stamp, push, *args):
        """
        Hold back a sample that completes no window; return False if it must be pushed now.

        ``push(*args)`` (``push_imu``, ``push_roll`` or ``push_gauge`` and their arguments) is
        called by ``release``, in arrival order. A sample can complete the next window only if
        it reaches the next tick's time and every other input already has (or a held sample
        of it does); the other 15 of 16 at 100 Hz IMU and 20 Hz gauges wait for the one that
        does, and go in with it, one after the other, while the code and data are in cache:
        in the node a sample pushed alone after 10 ms of sleep costs several times one pushed
        right after another. The pushes and their order are the same as pushing each at once,
        and no window is built before the samples before it are in, so the forecasts are the
        same; ``hold`` reads the clock for the stamp check when the sample arrives. At most
        ``HOLD_AT_MOST`` are held.
        """
        assembler = self.assembler
        reaches = stamp >= assembler.due
        if len(self.held) >= HOLD_AT_MOST or reaches and all(
                c == channel or c in self.held_reached for c in assembler.short):
            return False
        self.held.append((channel, push, args, self.clock() if self.clock is not None else None))
        if reaches:
            self.held_reached.add(channel)
        return True

    def release(self, channel=None, push=None, *args):
        """
        Push the held samples in their order, then ``push(*args)`` if given (one not held).

        Return (channel, rejection reason or None, whether the grid restarted) of each.
        """
        if push is not None:
            self.held.append((channel, push, args, None))  # its clock: read as it is pushed
        held, self.held = self.held, []
        self.held_reached.clear()
        assembler, pushed = self.assembler, []
        for channel, push, args, now in held:
            restarts = assembler.restarts
            self.now = now
            try:
                reason = push(*args)
            finally:
                self.now = None
            pushed.append((channel, reason, assembler.restarts != restarts))
        return pushed

    def _reset_detectors(self):
        for detector in self.frozen.values():
            detector.reset()

    def push_imu(self, stamp, x, y, z, w, rate=None):
        """
        Take one IMU orientation (quaternion), and its roll rate if it gives one (rad/s).

        Return the rejection reason or None.
        """
        roll, reason = input_checks.imu_roll(x, y, z, w, self.settings.max_roll)
        if reason:
            self._count_rejection('roll', reason)
        return self._add_imu(stamp, roll, rate) or reason

    def push_roll(self, stamp, roll, rate=None):
        """Take one roll angle (rad), as an IMU orientation gives it; return the reason or None."""
        reason = input_checks.roll_fault(roll, self.settings.max_roll)
        if reason:
            self._count_rejection('roll', reason)
            roll = math.nan
        return self._add_imu(stamp, roll, rate) or reason

    def _add_imu(self, stamp, roll, rate):
        reason = self._refuse_stamp('roll', stamp)
        if reason:
            if 'roll_rate' in self.received and rate is not None:
                self._refuse_stamp('roll_rate', stamp)
            return reason
        self._add('roll', stamp, roll)
        if rate is not None and 'roll_rate' in self.received:
            rate_reason = input_checks.roll_rate_fault(rate, self.settings.max_roll_rate)
            if rate_reason:
                self._count_rejection('roll_rate', rate_reason)
                rate = math.nan
            self._add('roll_rate', stamp, rate)
        return None

    def push_gauge(self, channel, stamp, elevation):
        """Take one wave elevation of ``channel`` (``wave_<gauge>``); return the reason or None."""
        stamp_reason = self._refuse_stamp(channel, stamp)
        if stamp_reason:
            return stamp_reason  # before the frozen check: an untrusted stamp says nothing
        reason = input_checks.gauge_fault(elevation, self.settings.max_wave_elevation)
        detector = self.frozen.get(channel)
        since = None if reason or detector is None else detector.update(stamp, elevation)
        if since is not None:
            if self.frozen_since[channel] is None:
                self.assembler.buffers[channel].invalidate_since(since)
            reason = f'frozen at {elevation:.6g} m since {since:.3f} s'
        self.frozen_since[channel] = since
        if reason:
            self._count_rejection(channel, reason)
            elevation = math.nan
        self._add(channel, stamp, elevation)
        return reason

    def count_undecodable(self, channel, reason):
        """Count a message that could not be decoded (nothing enters the grid)."""
        self._count_rejection(channel, reason)

    def _count_rejection(self, channel, reason):
        self.rejected[channel] += 1
        self.rejected_total[channel] += 1
        self.rejected_reason[channel] = reason

    def _refuse_stamp(self, channel, stamp):
        """Return why the stamp is refused (counted; the grid blocks its place), or None."""
        now = self.now  # the clock when a held sample arrived (``hold``)
        if now is None and self.clock is not None:
            now = self.clock()
        reason = input_checks.stamp_fault(stamp, now, self.settings.max_future_stamp)
        if reason:
            self.received[channel] += 1
            self._count_rejection(channel, reason)
            if channel in self.assembler.buffers:
                self.assembler.reject(channel)  # no window spans where that sample was
        return reason

    def _add(self, channel, stamp, value):
        """Put a sample with an accepted stamp on the grid (unless its input was left out)."""
        self.received[channel] += 1
        if channel not in self.assembler.buffers:
            self.ignored[channel] += 1
            return
        restarts = self.assembler.restarts
        accepted = self.assembler.push(channel, stamp, value)
        if self.assembler.restarts != restarts:
            self._reset_detectors()
        if accepted and self.on_accepted is not None:
            self.on_accepted(channel, stamp)

    def take_period_counts(self, channel):
        """Return (received, rejected) samples of ``channel`` since the last call; reset them."""
        counts = self.received[channel], self.rejected[channel]
        self.received[channel] = self.rejected[channel] = 0
        return counts
