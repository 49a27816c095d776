"""
Any stamps at all, per channel: the grid never hangs, never raises, never bridges a fault.

Stamps come from arbitrary float sequences (0, negative, 1e18, subnormal, NaN/inf, repeats, jumps
of any size either way, any interleaving of the channels). The work is counted, not timed:
``WindowAssembler.assembly_attempts`` counts the windows tried, and each ``next_window`` call
may try at most one more than the dropouts and rejected samples its buffers hold.
"""
import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from roll_forecaster.data import input_checks, segments as segmentation
from roll_forecaster.data.assembler import WindowAssembler
from roll_forecaster.data.gaps import DEFAULT_MAX_GAP
from roll_forecaster.data.segments import segments_from_channels
from roll_forecaster.data.ticks import bracket_indices, tick_times, usable_stamp

DT = 0.1
D = 5
CHANNELS = ('roll', 'wave_bow')
SPECIAL = (0.0, -0.0, -1.0, -1e9, 5e-324, -5e-324, 2.2250738585072014e-308, 1e18, -1e18,
           math.nan, math.inf, -math.inf, 1e5, 1.8e9, 1.7e9 + 0.05)
SHIFTS = (-1.8e9, -1e5, -50.0, -0.5, -0.05, 0.2, 1.0, 1.49, 1.51, 3.0, 1e5, 1.8e9)


def fault_count(assembler):
    """Dropouts (neighbours more than max_gap apart) and rejected samples in the buffers."""
    count = 0
    for buffer in assembler.buffers.values():
        stamps, values = buffer.arrays()
        count += int(np.sum(~np.isfinite(values)))
        count += int(np.sum(buffer.gaps()))
    return count


class Harness:
    """Feed samples as a node would; check every window and the work of every call."""

    def __init__(self):
        self.assembler = WindowAssembler(CHANNELS, D, DT)
        self.out = np.empty((D, len(CHANNELS)))
        self.windows = []
        self.calls = 0
        self.most_attempts = 0
        self._forget()

    def _forget(self):
        self.accepted = {c: [] for c in CHANNELS}  # samples since the last restart
        self.taints = {c: [] for c in CHANNELS}  # accepted stamp before a rejected-stamp sample
        self.last_tick = None

    def push(self, channel, stamp, value):
        restarts = self.assembler.restarts
        accepted = self.assembler.push(channel, stamp, value)
        if self.assembler.restarts != restarts:
            self._forget()  # nothing from before a restart may enter a window
        if accepted:
            self.accepted[channel].append((float(stamp), value))
        elif not usable_stamp(stamp, DT) and self.accepted[channel]:
            self.taints[channel].append(self.accepted[channel][-1][0])
        self.drain()
        return accepted

    def drain(self):
        while True:
            before = self.assembler.assembly_attempts
            bound = 1 + fault_count(self.assembler)
            tick = self.assembler.next_window(self.out)
            attempts = self.assembler.assembly_attempts - before
            self.calls += 1
            self.most_attempts = max(self.most_attempts, attempts)
            assert attempts <= bound, f'{attempts} attempts, bound {bound}'
            if tick is None:
                return
            self.check(tick, self.out)
            self.windows.append(tick)

    def check(self, tick, window):
        assert self.last_tick is None or tick > self.last_tick  # each tick once per epoch
        self.last_tick = tick
        times = tick_times(tick - D + 1, tick, DT)
        assert np.isfinite(window).all()
        for column, channel in enumerate(CHANNELS):
            samples = np.array(self.accepted[channel])
            stamps, values = samples[:, 0], samples[:, 1]
            assert np.all(np.diff(stamps) > 0)
            assert stamps[0] <= times[0] and times[-1] <= stamps[-1]
            left, right = bracket_indices(stamps, times)
            assert np.all(stamps[right] - stamps[left] <= DT)  # no dropout, no jump bridged
            assert np.isfinite(values[left[0]:right[-1] + 1]).all()  # no rejected sample
            span = stamps[left[0]], stamps[right[-1]]
            for before in self.taints[channel]:
                after = stamps[stamps > before]
                assert not (len(after) and span[0] <= before and after[0] <= span[1]), (
                    'a window spans a sample whose stamp was rejected')
            np.testing.assert_array_equal(window[:, column], np.interp(times, stamps, values))


@st.composite
def events(draw, max_size=150):
    """(channel, stamp, value) from per-channel clocks: steps, repeats, jumps, any float."""
    clock = dict.fromkeys(CHANNELS, 1000.0)
    out = []
    for _ in range(draw(st.integers(0, max_size))):
        kind = draw(st.integers(0, 19))
        channels = [draw(st.sampled_from(CHANNELS))]
        value = draw(st.one_of(st.floats(-1.0, 1.0), st.just(math.nan))) if kind % 7 else 0.5
        if kind < 12:  # the common case: a little later
            step = draw(st.floats(0.001, 0.08))
            stamp = {c: clock[c] + step for c in channels}
        elif kind < 14:  # a repeated stamp
            stamp = {c: clock[c] for c in channels}
        elif kind < 17:  # a jump either way, of one channel or of every clock
            if draw(st.booleans()):
                channels = list(CHANNELS)
            shift = draw(st.sampled_from(SHIFTS))
            stamp = {c: clock[c] + shift for c in channels}
        else:  # any float at all
            special = draw(st.one_of(st.sampled_from(SPECIAL),
                                     st.floats(allow_nan=True, allow_infinity=True)))
            stamp = {c: special for c in channels}
        for channel in channels:
            if usable_stamp(stamp[channel], DT):
                clock[channel] = stamp[channel]
            out.append((channel, stamp[channel], value))
    return out


def clean_stream(start, seconds=3.0):
    """Both channels, valid and in order: 50 Hz roll, 20 Hz wave, from ``start``."""
    stream = [('roll', start + i * 0.02, math.sin(i * 0.02)) for i in range(int(seconds / 0.02))]
    stream += [('wave_bow', start + 0.003 + i * 0.05, 0.1) for i in range(int(seconds / 0.05))]
    return sorted(stream, key=lambda event: event[1])


@settings(max_examples=400, deadline=None)
@given(events())
def test_any_stamps_cost_bounded_work_never_bridge_a_fault_and_valid_data_resumes(stream):
    harness = Harness()
    for channel, stamp, value in stream:
        harness.push(channel, stamp, value)
    newest = [b.newest for b in harness.assembler.buffers.values() if b.newest is not None]
    start = max(newest, default=1000.0) + 10.0
    before = len(harness.windows)
    for channel, stamp, value in clean_stream(start):
        harness.push(channel, stamp, value)
    resumed = [tick for tick in harness.windows[before:] if tick * DT >= start]
    assert len(resumed) >= 10  # 3 s of valid data: windows again, after any faults


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(CHANNELS), st.floats(0.001, 0.08),
                          st.sampled_from((0.0,) * 20 + (0.2, 1.6, 1e5, 1.8e9)),
                          st.one_of(st.floats(-1.0, 1.0), st.just(math.nan))), max_size=300))
def test_in_order_stamps_with_jumps_give_the_offline_windows_without_a_grid_across_the_jump(
        stream):
    clock, samples = 1000.0, {c: ([], []) for c in CHANNELS}
    for channel, step, jump, value in stream:
        clock += step + jump  # one clock: a jump moves every channel
        samples[channel][0].append(clock)
        samples[channel][1].append(value)
    events = sorted((s, c, v) for c, (ts, vs) in samples.items() for s, v in zip(ts, vs))
    live = {}
    assembler = WindowAssembler(CHANNELS, D, DT)
    out = np.empty((D, len(CHANNELS)))
    for stamp, channel, value in events:
        assembler.push(channel, stamp, value)
        tick = assembler.next_window(out)
        while tick is not None:
            live[tick] = out.copy()
            tick = assembler.next_window(out)
    if any(not samples[c][0] for c in CHANNELS):
        return
    made, original = [], segmentation.tick_times
    segmentation.tick_times = lambda *args: made.append(original(*args)) or made[-1]
    try:  # count the grid times the offline side builds
        segments = segments_from_channels(samples, DT, CHANNELS)
    finally:
        segmentation.tick_times = original
    offline = {}
    for segment in segments:
        ticks = np.rint(segment.time / DT).astype(int)
        for end in range(D - 1, len(ticks)):
            offline[ticks[end]] = segment.values[end - D + 1:end + 1]
    # Each bridged spacing is at most the ceiling: a bounded number of grid times per sample.
    per_sample = math.ceil(DEFAULT_MAX_GAP / DT) + 1
    assert sum(map(len, made)) <= min(len(samples[c][0]) for c in CHANNELS) * per_sample + 1
    assert sorted(live) == sorted(offline)
    for tick, window in offline.items():
        np.testing.assert_array_equal(live[tick], window)


@pytest.mark.parametrize('jump', [1e5, 1.8e9])
def test_a_jump_of_every_clock_costs_a_bounded_number_of_assembly_attempts(jump):
    """The issue's repro: before, draining after J = 1e5 s took 20 s (one attempt per tick)."""
    assembler = WindowAssembler(CHANNELS, D, DT)
    out = np.empty((D, len(CHANNELS)))
    for stamp in (0.0, jump):
        for channel in CHANNELS:
            assembler.push(channel, stamp, 0.0)
    calls = 0
    while assembler.next_window(out) is not None:
        calls += 1
    assert calls == 0 and assembler.assembly_attempts <= 1
    assert (assembler.jumps_forward, assembler.last_jump_channel) == (1, 'roll')
    assert assembler.restarts == 1 and assembler.last_restart_channel == 'roll'
    ticks = []
    for i in range(1, 301):  # valid data after the jump: windows again, one attempt each
        for channel in CHANNELS:
            assembler.push(channel, jump + i * 0.01, 0.0)
        before = assembler.assembly_attempts
        tick = assembler.next_window(out)
        while tick is not None:
            ticks.append(tick)
            tick = assembler.next_window(out)
        assert assembler.assembly_attempts - before <= 1
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))) and len(ticks) >= 20
    stamps = [0.05 * i for i in range(5)] + [jump + 0.05 * i for i in range(8)]
    first, *rest = segments_from_channels({c: (stamps, [0.0] * 13) for c in CHANNELS},
                                          DT, CHANNELS)  # two segments, no grid between
    assert len(first.time) == 3 and len(rest) == 1 and len(rest[0].time) >= 3


def test_a_dropout_within_the_look_back_is_crossed_in_one_attempt():
    assembler = WindowAssembler(CHANNELS, D, DT)
    out = np.empty((D, len(CHANNELS)))
    silence = assembler.jump_after - 0.05  # every input silent, but not a restart yet
    stamps = list(np.arange(0.0, 2.0, 0.01)) + list(2.0 + silence + np.arange(0.0, 2.0, 0.01))
    attempts, skipped = [], None
    for stamp in stamps:
        for channel in CHANNELS:
            assembler.push(channel, stamp, 1.0)
        before = assembler.assembly_attempts
        if skipped is None and stamp > 2.0:
            skipped = assembler.skipped_ticks
        while assembler.next_window(out) is not None:
            pass
        attempts.append(assembler.assembly_attempts - before)
    assert max(attempts) <= 2 and assembler.restarts == 0
    assert assembler.skipped_ticks - skipped >= round(silence / DT)


def test_a_sample_with_an_unusable_stamp_blocks_the_windows_over_its_place():
    harness = Harness()
    for i in range(400):
        stamp = 1000.0 + i * 0.01
        for channel in CHANNELS:
            harness.push(channel, math.nan if (i, channel) == (200, 'roll') else stamp, 0.3)
    assert harness.assembler.bad_stamps == 1
    assert not [k for k in harness.windows if k - D + 1 <= 10020 <= k]  # 1002.0 s, its place
    assert max(harness.windows) * DT > 1002.0 + D * DT  # and it resumed
    harness.assembler.reject('wave_bow')  # the node's way: a stamp its policy refused
    for i in range(400, 600):
        for channel in CHANNELS:
            harness.push(channel, 1000.0 + i * 0.01, 0.3)
    assert not [k for k in harness.windows if k - D + 1 <= 10039 and k >= 10040]


@pytest.mark.parametrize('stamp, now, reason', [
    (math.nan, None, 'non-finite stamp'),
    (math.inf, 100.0, 'non-finite stamp'),
    (-math.inf, None, 'non-finite stamp'),
    (0.0, None, 'not positive'),
    (-0.0, None, 'not positive'),
    (-3.0, 100.0, 'not positive'),
    ('x', None, 'not a number'),
    (1e18, 1.7e9, 'ahead of the clock'),
    (1.7e9 + 1.5, 1.7e9, 'ahead of the clock'),
    (1.7e9 + 0.9, 1.7e9, None),
    (1e18, None, None),  # no clock: the grid itself refuses stamps it cannot resolve
    (5e-324, None, None),
    (1.7e9 + 5.0, 0.0, None),  # sim time before the first /clock: no clock check
    (1.7e9 - 3600.0, 1.7e9, None),  # late stamps are the grid's business (out of order, gaps)
])
def test_stamp_policy(stamp, now, reason):
    got = input_checks.stamp_fault(stamp, now)
    assert got is None if reason is None else reason in got
    assert input_checks.stamp_fault(1.7e9 + 1.5, 1.7e9, max_future=2.0) is None


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_the_grid_takes_any_float_as_a_stamp_without_raising(stamp):
    assembler = WindowAssembler(CHANNELS, D, DT)
    out = np.empty((D, len(CHANNELS)))
    assembler.push('roll', 1000.0, 0.0)
    accepted = assembler.push('wave_bow', stamp, 0.0)
    assert accepted == (usable_stamp(stamp, DT))
    assert assembler.next_window(out) is None
    assert assembler.assembly_attempts <= 1
    samples = {'roll': ([stamp, 1000.0], [0.0, 0.0]), 'wave_bow': ([1000.0, stamp], [0.0, 0.0])}
    for segment in segments_from_channels(samples, DT, CHANNELS):
        assert np.isfinite(segment.values).all() and len(segment.time) <= 2


def test_a_wide_pair_of_samples_around_no_grid_time_does_not_cut_the_offline_grid():
    """max_gap below dt: neighbours 0.098 s apart between two grid times cut nothing."""
    stamps = np.concatenate([[0.0, 0.02, 0.04, 0.06, 0.08, 0.1, 0.101, 0.199],
                             0.2 + np.arange(0.0, 1.0, 0.02)])
    samples = {c: (stamps, np.sin(stamps)) for c in CHANNELS}
    (segment,) = segments_from_channels(samples, DT, CHANNELS, max_gap=0.05)
    np.testing.assert_allclose(segment.time, np.arange(12) * DT)
    assembler = WindowAssembler(CHANNELS, D, DT, max_gap=0.05)
    out, live = np.empty((D, len(CHANNELS))), []
    for stamp in stamps:
        for channel in CHANNELS:
            assembler.push(channel, stamp, math.sin(stamp))
        tick = assembler.next_window(out)
        while tick is not None:
            live.append(tick)
            tick = assembler.next_window(out)
    assert live == list(range(D - 1, 12))
