"""
Property tests of the grid core under faulty input: random stamps, gaps, jumps and NaNs.

Whatever arrives, every window the assembler hands out lies on the grid, interpolates only
between samples at most one grid step apart that it accepted since the last restart, holds no
rejected (NaN) sample in its span, and is finite; for in-order input it is the offline window.
"""
from hypothesis import given, settings, strategies as st
import numpy as np

from roll_forecaster import grid

DT = 0.1
D = 5
CHANNELS = ('roll', 'wave_bow')

step = st.one_of(
    st.floats(0.005, 0.06),                 # ordinary spacing
    st.floats(0.1, 0.6),                    # a gap longer than one grid step
    st.just(0.0),                           # a duplicate stamp
    st.floats(-0.05, -0.001),               # slightly out of order
    st.floats(-30.0, -0.2))                 # the clock jumps back (loop, sim-time reset)
value = st.one_of(st.floats(-1.0, 1.0), st.just(float('nan')))
events = st.lists(st.tuples(st.sampled_from(CHANNELS), step, value), min_size=1, max_size=400)


def feed(assembler, stream, start=1000.0):
    """Push the stream as a node would; return the windows and the accepted samples per epoch."""
    clock = dict.fromkeys(CHANNELS, start)
    accepted = {c: [] for c in CHANNELS}
    windows = []
    out = np.empty((D, len(CHANNELS)))
    for channel, delta, sample in stream:
        clock[channel] += delta
        restarts = assembler.restarts
        if assembler.push(channel, clock[channel], sample):
            if assembler.restarts != restarts:
                accepted = {c: [] for c in CHANNELS}
            accepted[channel].append((clock[channel], sample))
        tick = assembler.next_window(out)
        while tick is not None:
            windows.append((tick, out.copy(), {c: np.array(s) for c, s in accepted.items()}))
            tick = assembler.next_window(out)
    return windows


@settings(max_examples=300, deadline=None)
@given(events)
def test_every_window_is_on_the_grid_gap_free_finite_and_from_accepted_samples(stream):
    assembler = grid.WindowAssembler(CHANNELS, D, DT)
    previous = None
    for tick, window, accepted in feed(assembler, stream):
        assert previous is None or tick != previous
        previous = tick
        times = grid.tick_times(tick - D + 1, tick, DT)
        assert np.isfinite(window).all()
        for column, channel in enumerate(CHANNELS):
            stamps, values = accepted[channel][:, 0], accepted[channel][:, 1]
            assert np.all(np.diff(stamps) > 0)
            assert stamps[0] <= times[0] and times[-1] <= stamps[-1]
            left, right = grid.bracket_indices(stamps, times)
            assert np.all(stamps[right] - stamps[left] <= DT)
            assert np.isfinite(values[left[0]:right[-1] + 1]).all()
            np.testing.assert_array_equal(window[:, column], np.interp(times, stamps, values))


in_order_step = st.one_of(st.floats(0.005, 0.06), st.floats(0.1, 0.6))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(CHANNELS), in_order_step, value),
                min_size=1, max_size=400))
def test_in_order_input_gives_exactly_the_offline_windows(stream):
    live = {tick: window for tick, window, _ in feed(grid.WindowAssembler(CHANNELS, D, DT),
                                                     stream)}
    clock = dict.fromkeys(CHANNELS, 1000.0)
    samples = {c: ([], []) for c in CHANNELS}
    for channel, delta, sample in stream:
        clock[channel] += delta
        samples[channel][0].append(clock[channel])
        samples[channel][1].append(sample)
    offline = {}
    if all(samples[c][0] for c in CHANNELS):
        for segment in grid.segments_from_channels(samples, DT, CHANNELS):
            assert np.isfinite(segment.values).all()
            ticks = np.rint(segment.time / DT).astype(int)
            for end in range(D - 1, len(ticks)):
                offline[ticks[end]] = segment.values[end - D + 1:end + 1]
    assert sorted(live) == sorted(offline)
    for tick, window in offline.items():
        np.testing.assert_array_equal(live[tick], window)


def test_a_rejected_sample_between_grid_times_blocks_every_window_over_it():
    assembler = grid.WindowAssembler(CHANNELS, D, DT)
    stream = [(c, 0.01, np.nan if i == 100 and c == 'roll' else 0.5)
              for i in range(300) for c in CHANNELS]  # roll sample 100 at 1001.005 s is NaN
    windows = feed(assembler, stream, start=1000.0 - 0.005)
    ticks = [tick for tick, _, _ in windows]
    assert ticks and not [k for k in ticks if (k - D + 1) * DT <= 1001.005 <= k * DT]
    assert max(ticks) * DT > 1001.005 + D * DT  # it resumed by itself after the window passed


def test_a_burst_of_samples_much_faster_than_the_grid_keeps_the_buffer_bounded():
    assembler = grid.WindowAssembler(CHANNELS, D, DT)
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
