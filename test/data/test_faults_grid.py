"""
Property tests of the grid core under faulty input: random stamps, gaps, jumps and NaNs.

Whatever arrives, every window the assembler hands out lies on the grid, interpolates only
between samples at most one grid step apart that it accepted since the last restart, holds no
rejected (NaN) sample in its span, and is finite; for in-order input it is the offline window.
"""
from hypothesis import given, settings, strategies as st
import numpy as np

from roll_forecaster.data.assembler import WindowAssembler
from roll_forecaster.data.gaps import DEFAULT_MAX_GAP, GAP_FACTOR, gap_flags
from roll_forecaster.data.segments import segments_from_channels
from roll_forecaster.data.ticks import bracket_indices, tick_times

DT = 0.1
D = 5
CHANNELS = ('roll', 'wave_bow')
JUMP = -0.2  # s: a step back this large is the clock jumping, on every channel at once


FAULTS = {  # what a fault does to the stream at one event: (step, value) -> (step, value)
    'gap': lambda rng, step, value: (rng.uniform(0.1, 0.6), value),  # longer than a grid step
    'duplicate': lambda rng, step, value: (0.0, value),
    'out_of_order': lambda rng, step, value: (-rng.uniform(0.001, 0.05), value),
    'jump': lambda rng, step, value: (rng.uniform(-30.0, JUMP), value),  # loop, sim-time reset
    'nan': lambda rng, step, value: (step, float('nan')),  # a rejected sample
}


@st.composite
def streams(draw, kinds=tuple(FAULTS), length=400):
    """Jittered samples of both channels (~30 ms apart each) with a few faults put in."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    stream = [[rng.choice(CHANNELS), rng.uniform(0.005, 0.06), rng.uniform(-1.0, 1.0)]
              for _ in range(length)]
    for index, kind in draw(st.lists(st.tuples(st.integers(0, length - 1),
                                               st.sampled_from(kinds)), max_size=12)):
        stream[index][1:] = FAULTS[kind](rng, *stream[index][1:])
    return [tuple(event) for event in stream]


def stamped(stream, start=1000.0):
    """Turn (channel, step, value) into (channel, stamp, value, jumped); a jump hits all clocks."""
    clock = dict.fromkeys(CHANNELS, start)
    events = []
    for channel, delta, sample in stream:
        for jumped in (CHANNELS if delta < JUMP else [channel]):
            clock[jumped] += delta
        events.append((channel, clock[channel], sample, delta < JUMP))
    return events


def feed(assembler, events):
    """Push stamped events as a node would: (tick, window, samples it came from, restarts)."""
    accepted = {c: [] for c in CHANNELS}
    windows = []
    out = np.empty((D, len(CHANNELS)))
    for channel, stamp, sample, jumped in events:
        restarts = assembler.restarts
        if jumped:  # no window may hold samples from before the jump
            accepted = {c: [] for c in CHANNELS}
        if assembler.push(channel, stamp, sample):
            if assembler.restarts != restarts:
                accepted = {c: [] for c in CHANNELS}
            accepted[channel].append((stamp, sample))
        tick = assembler.next_window(out)
        while tick is not None:
            windows.append((tick, out.copy(), {c: np.array(s) for c, s in accepted.items()},
                            assembler.restarts))
            tick = assembler.next_window(out)
    return windows


@settings(max_examples=300, deadline=None)
@given(streams())
def test_every_window_is_on_the_grid_gap_free_finite_and_from_accepted_samples(stream):
    assembler = WindowAssembler(CHANNELS, D, DT)
    previous = (None, None)
    for tick, window, accepted, restarts in feed(assembler, stamped(stream)):
        assert restarts != previous[1] or tick > previous[0]  # each tick once per epoch
        previous = (tick, restarts)
        times = tick_times(tick - D + 1, tick, DT)
        assert np.isfinite(window).all()
        for column, channel in enumerate(CHANNELS):
            stamps, values = accepted[channel][:, 0], accepted[channel][:, 1]
            assert np.all(np.diff(stamps) > 0)
            assert stamps[0] <= times[0] and times[-1] <= stamps[-1]
            left, right = bracket_indices(stamps, times)
            assert np.all(stamps[right] - stamps[left] <= DEFAULT_MAX_GAP)
            gaps = gap_flags(stamps, GAP_FACTOR, DEFAULT_MAX_GAP, DT)
            assert not np.any(gaps[right] & (left != right))  # no dropout by the gap rule
            assert np.isfinite(values[left[0]:right[-1] + 1]).all()
            np.testing.assert_array_equal(window[:, column], np.interp(times, stamps, values))


@settings(max_examples=200, deadline=None)
@given(streams(kinds=('gap', 'nan')))
def test_in_order_input_gives_exactly_the_offline_windows(stream):
    events = sorted(stamped(stream), key=lambda event: event[1])  # as a node receives them
    live = {tick: window
            for tick, window, _, _ in feed(WindowAssembler(CHANNELS, D, DT), events)}
    samples = {c: ([s for other, s, _, _ in events if other == c],
                   [v for other, _, v, _ in events if other == c]) for c in CHANNELS}
    offline = {}
    for segment in segments_from_channels(samples, DT, CHANNELS):
        assert np.isfinite(segment.values).all()
        ticks = np.rint(segment.time / DT).astype(int)
        for end in range(D - 1, len(ticks)):
            offline[ticks[end]] = segment.values[end - D + 1:end + 1]
    assert sorted(live) == sorted(offline)
    for tick, window in offline.items():
        np.testing.assert_array_equal(live[tick], window)


def test_a_rejected_sample_between_grid_times_blocks_every_window_over_it():
    assembler = WindowAssembler(CHANNELS, D, DT)
    stream = [(c, 0.01, np.nan if i == 100 and c == 'roll' else 0.5)
              for i in range(300) for c in CHANNELS]  # roll sample 100 at 1001.005 s is NaN
    windows = feed(assembler, stamped(stream, start=1000.0 - 0.005))
    ticks = [tick for tick, _, _, _ in windows]
    assert ticks and not [k for k in ticks if (k - D + 1) * DT <= 1001.005 <= k * DT]
    assert max(ticks) * DT > 1001.005 + D * DT  # it resumed by itself after the window passed


def test_a_burst_of_samples_much_faster_than_the_grid_keeps_the_buffer_bounded():
    assembler = WindowAssembler(CHANNELS, D, DT)
    out = np.empty((D, len(CHANNELS)))
    ticks = []
    for i in range(10_000):  # 10 s at 1 kHz on one channel, 20 Hz on the other
        assembler.push('roll', 1000.0 + i * 0.001, 0.1)
        if i % 50 == 0:
            assembler.push('wave_bow', 1000.0 + i * 0.001, 0.2)
        tick = assembler.next_window(out)
        while tick is not None:
            ticks.append(tick)
            tick = assembler.next_window(out)
    assert len(assembler.buffers['roll']) <= assembler.buffers['roll'].capacity
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))) and len(ticks) >= 90


class FullCheckOnly(WindowAssembler):
    """The assembler without its common-case shortcut: every window through the full check."""

    def _place_clean(self, stamps, values, gaps, times, out):
        return False


@settings(max_examples=300, deadline=None)
@given(streams())
def test_the_common_case_shortcut_hands_out_the_windows_the_full_check_does(stream):
    events = stamped(stream)
    fast, full = WindowAssembler(CHANNELS, D, DT), FullCheckOnly(CHANNELS, D, DT)
    fast_windows, full_windows = feed(fast, events), feed(full, events)
    assert [(t, r) for t, _, _, r in fast_windows] == [(t, r) for t, _, _, r in full_windows]
    for (_, window, _, _), (_, expected, _, _) in zip(fast_windows, full_windows):
        np.testing.assert_array_equal(window, expected)
    assert (fast.skipped_ticks, fast.assembly_attempts) == (full.skipped_ticks,
                                                            full.assembly_attempts)
