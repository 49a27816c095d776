"""The grid core: the live window assembler gives exactly the offline windows of the same data."""
from hypothesis import given, settings, strategies as st
import numpy as np

from roll_forecaster.data import bagio
from roll_forecaster.data.assembler import BUFFER_MARGIN, WindowAssembler
from roll_forecaster.data.gaps import DEFAULT_MAX_GAP
from roll_forecaster.data.segments import segments_from_bag, segments_from_channels
from roll_forecaster.data.ticks import first_tick, last_tick
import test_faults_grid as faults

DT = 0.1
D = 20
CHANNELS = ('roll', 'wave_bow')


def recording(seed, duration=12.0, drop=None):
    """IMU-like roll at ~100 Hz and a gauge at ~20 Hz, jittered stamps, starting off-grid."""
    rng = np.random.default_rng(seed)
    samples = {}
    for channel, rate in (('roll', 100.0), ('wave_bow', 20.0)):
        stamps = 1000.013 + np.arange(0, duration, 1 / rate) + rng.uniform(0, 0.3 / rate)
        values = np.sin(2 * np.pi * stamps / 7.3) + 0.1 * rng.standard_normal(len(stamps))
        if drop is not None and channel == 'wave_bow':
            keep = (stamps < drop[0]) | (stamps > drop[1])
            stamps, values = stamps[keep], values[keep]
        samples[channel] = (stamps, values)
    return samples


def live_windows(samples, assembler):
    """Feed samples in stamp order as a node receives them; collect {tick: window}."""
    events = sorted((t, c, v) for c, (ts, vs) in samples.items() for t, v in zip(ts, vs))
    out = np.empty((assembler.d, len(assembler.channels)))
    windows = {}
    for stamp, channel, value in events:
        assembler.push(channel, stamp, value)
        tick = assembler.next_window(out)
        while tick is not None:
            windows[tick] = out.copy()
            tick = assembler.next_window(out)
    return windows


def offline_windows(samples, max_gap=DEFAULT_MAX_GAP, d=D):
    windows = {}
    for segment in segments_from_channels(samples, DT, CHANNELS, max_gap):
        ticks = np.rint(segment.time / DT).astype(int)
        for end in range(d - 1, len(ticks)):
            windows[ticks[end]] = segment.values[end - d + 1:end + 1]
    return windows


@given(st.floats(-1e4, 1e9, allow_nan=False))
def test_ticks_bracket_any_time(t):
    assert first_tick(t, DT) * DT >= t > (first_tick(t, DT) - 1) * DT
    assert last_tick(t, DT) * DT <= t < (last_tick(t, DT) + 1) * DT


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**16))
def test_live_windows_equal_offline_windows(seed):
    samples = recording(seed)
    live = live_windows(samples, WindowAssembler(CHANNELS, D, DT))
    offline = offline_windows(samples)
    assert sorted(live) == sorted(offline)
    for tick, window in offline.items():
        np.testing.assert_array_equal(live[tick], window)


def test_window_interpolates_between_neighbouring_samples():
    stamps = np.array([0.0, 0.25, 0.5, 1.0, 3.0])
    samples = {c: (stamps, 2 * stamps + 1) for c in CHANNELS}
    (segment,) = segments_from_channels(samples, DT, CHANNELS, max_gap=2.5, gap_factor=20)
    np.testing.assert_allclose(segment.time, np.arange(31) * DT)
    np.testing.assert_allclose(segment.values[:, 0], 2 * segment.time + 1)


def test_dropout_splits_the_grid_and_live_skips_the_same_ticks():
    samples = recording(3, drop=(1004.0, 1005.0))
    segments = segments_from_channels(samples, DT, CHANNELS)
    assert len(segments) == 2
    assert segments[0].time[-1] < 1004.0 and segments[1].time[0] > 1005.0
    assembler = WindowAssembler(CHANNELS, D, DT)
    live = live_windows(samples, assembler)
    assert sorted(live) == sorted(offline_windows(samples))
    assert assembler.skipped_ticks > 0


def test_out_of_order_samples_are_dropped_and_a_time_jump_back_restarts():
    assembler = WindowAssembler(CHANNELS, D, DT)
    assert assembler.push('roll', 10.0, 1.0)
    assert not assembler.push('roll', 9.99, 1.0)
    assert not assembler.push('roll', 10.0, 1.0)
    assert assembler.out_of_order == 2
    assembler.push('roll', 1.0, 1.0)  # far back: a looping bag or a reset clock
    assert assembler.restarts == 1
    assert len(assembler.buffers['roll']) == 1


def test_buffers_stay_bounded_by_the_window_history():
    assembler = WindowAssembler(CHANNELS, D, DT)
    for i in range(20000):
        assembler.push('roll', i * 0.001, 0.0)
    buffer = assembler.buffers['roll']
    assert len(buffer) <= buffer.capacity
    assert buffer.newest - buffer.oldest <= assembler.history + 0.001
    assert assembler.history == D * DT + DEFAULT_MAX_GAP + BUFFER_MARGIN


def test_segments_from_bag_put_a_recorded_bag_on_the_grid(tmp_path):
    t = np.arange(0, 5.0, 0.01)
    t_gauge = np.arange(0, 5.0, 0.05)
    bagio.write_bag(tmp_path / 'bag', t, 0.1 * np.sin(t), None,
                    {'bow': (t_gauge, 0.05 * np.cos(t_gauge))}, {'name': 'grid-test'})
    (segment,) = segments_from_bag(tmp_path / 'bag', DT, CHANNELS)
    assert segment.channels == CHANNELS and segment.scenario['name'] == 'grid-test'
    ticks = segment.time / DT
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)
    assert len(segment.time) == 50  # 0.0 .. 4.9 s: the gauges end at 4.95 s
    np.testing.assert_allclose(segment.values[:, 0],
                               0.1 * np.sin(segment.time - bagio.STAMP_ORIGIN), atol=1e-4)


class SearchEveryCall(WindowAssembler):
    """The assembler with the channels short of the next tick recomputed at every call."""

    def next_window(self, out):
        self._refresh_short()
        return super().next_window(out)


class CountedSearch(WindowAssembler):
    """The assembler, counting its searches for a ready window."""

    searches = 0

    def _window_bounds(self):
        self.searches += 1
        return super()._window_bounds()


@settings(max_examples=300, deadline=None)
@given(faults.streams())
def test_the_set_kept_on_push_is_the_one_recomputed_and_gives_the_same_windows(stream):
    # Stamps of any kind, gaps, repeats, jumps both ways, NaNs: keeping the channels short of
    # the next tick on push (O(1) a sample) hands out exactly what recomputing it does.
    events = faults.stamped(stream)
    kept = WindowAssembler(faults.CHANNELS, faults.D, faults.DT)
    recomputed = SearchEveryCall(faults.CHANNELS, faults.D, faults.DT)
    kept_windows, expected = faults.feed(kept, events), faults.feed(recomputed, events)
    assert [(t, r) for t, _, _, r in kept_windows] == [(t, r) for t, _, _, r in expected]
    for (_, window, _, _), (_, want, _, _) in zip(kept_windows, expected):
        np.testing.assert_array_equal(window, want)
    assert (kept.skipped_ticks, kept.assembly_attempts, kept.restarts) == (
        recomputed.skipped_ticks, recomputed.assembly_attempts, recomputed.restarts)


def test_only_a_sample_that_can_complete_the_next_window_starts_a_search():
    samples = recording(5, drop=(1004.0, 1005.0))
    assembler = CountedSearch(CHANNELS, D, DT)
    live = live_windows(samples, assembler)
    assert sorted(live) == sorted(offline_windows(samples))
    pushes = sum(len(stamps) for stamps, _ in samples.values())
    polls = pushes + len(live)  # live_windows calls next_window after each push and window
    # 100 Hz and 20 Hz on a 10 Hz grid, a dropout of the gauge: a search only once the last
    # channel reached the next tick's time (one per window handed out, a few at the start and
    # at the dropout), out of some 1,400 calls.
    assert assembler.searches <= len(live) + 5 and polls > 10 * len(live)
