"""
The gap rule on streams that look like hardware: any rate, jittered stamps, real dropouts.

Two channels at random rates from 1 to 200 Hz (above and below the 10 Hz grid), each sample's
stamp jittered by up to 20 % of its interval, and dropouts put in: holes longer than what the
rule calls a dropout for that sensor (``gap_factor`` nominal intervals, at least a grid step,
at most the ceiling ``max_gap``). Then no window interpolates across a dropout, every window
whose span holds none is served, the live assembler hands out exactly the offline windows, and
``gap_flags`` (offline) flags the spacings ``Cadence`` (live) flags, sample by sample.
"""
from hypothesis import given, settings, strategies as st
import numpy as np
from roll_forecaster.data.assembler import WindowAssembler
from roll_forecaster.data.gaps import Cadence, DEFAULT_MAX_GAP, GAP_FACTOR, gap_flags
from roll_forecaster.data.segments import segments_from_channels
from roll_forecaster.data.ticks import first_tick, last_tick, tick_times
import test_grid

DT = 0.1
D = 5
CHANNELS = ('roll', 'wave_bow')
DURATION = 20.0  # s
START = 1000.0  # s: the first nominal sample time


@st.composite
def sensors(draw):
    """Per channel: (stamps, values, dropout holes [(before, after)]); and the ceiling (s)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    rates = [draw(st.floats(1.0, 200.0)) for _ in CHANNELS]
    jitter = draw(st.floats(0.0, 0.2))
    # A sensor slower than the default ceiling needs a ceiling above its interval (a parameter).
    ceiling = max(DEFAULT_MAX_GAP, 2.0 / min(rates))
    streams = {}
    for rate in rates:
        interval = 1.0 / rate
        nominal = START + np.arange(int(DURATION * rate) + 1) * interval
        stamps = nominal + rng.uniform(-jitter, jitter, len(nominal)) * interval
        # The longest spacing the rule may still bridge for this sensor: a hole must be longer.
        bridged = min(ceiling, max(DT, GAP_FACTOR * interval * (1 + 2 * jitter)))
        keep = np.ones(len(stamps), bool)
        for _ in range(draw(st.integers(0, 3))):
            begin = rng.uniform(START + 2.0, START + DURATION - 3.0)
            length = rng.uniform(bridged * 1.05, bridged * 1.05 + 1.5)
            keep &= (stamps < begin) | (stamps > begin + length)
        stamps = stamps[keep]
        spacing = np.diff(stamps)
        cut = np.flatnonzero(spacing > bridged)
        holes = [(stamps[i], stamps[i + 1]) for i in cut]
        streams[len(streams)] = (stamps, np.sin(stamps) + rng.normal(0, 0.01, len(stamps)),
                                 holes)
    return {c: streams[i] for i, c in enumerate(CHANNELS)}, ceiling


def live_windows(samples, ceiling):
    """Push every sample in stamp order as the node does; return {tick: window}."""
    return test_grid.live_windows({c: samples[c][:2] for c in CHANNELS},
                                  WindowAssembler(CHANNELS, D, DT, max_gap=ceiling))


def clean_ticks(samples):
    """Every tick whose window lies within every channel's samples and spans no dropout."""
    first = max(first_tick(samples[c][0][0], DT) for c in CHANNELS) + D - 1
    last = min(last_tick(samples[c][0][-1], DT) for c in CHANNELS)
    ticks = set()
    for tick in range(first, last + 1):
        times = tick_times(tick - D + 1, tick, DT)
        if not any(np.any((times > a) & (times < b)) for c in CHANNELS
                   for a, b in samples[c][2]):
            ticks.add(tick)
    return ticks


@settings(max_examples=200, deadline=None)
@given(sensors())
def test_no_window_spans_a_dropout_and_every_window_without_one_is_served(case):
    samples, ceiling = case
    live = live_windows(samples, ceiling)
    assert set(live) == clean_ticks(samples)


@settings(max_examples=30, deadline=None)
@given(sensors())
def test_live_windows_are_the_offline_windows_on_hardware_like_streams(case):
    samples, ceiling = case
    live = live_windows(samples, ceiling)
    offline = test_grid.offline_windows({c: samples[c][:2] for c in CHANNELS}, ceiling, D)
    assert sorted(live) == sorted(offline)
    for tick, window in offline.items():
        np.testing.assert_allclose(live[tick], window, rtol=0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(sensors())
def test_offline_gap_flags_are_the_live_cadence_decisions(case):
    samples, ceiling = case
    for channel in CHANNELS:
        stamps = samples[channel][0]
        cadence = Cadence(GAP_FACTOR, ceiling, DT)
        live = [cadence.take(float(s)) for s in stamps]
        offline = gap_flags(stamps, GAP_FACTOR, ceiling, DT)
        assert live == offline.tolist()
        assert sum(live) == len(samples[channel][2])  # each dropout once, no jitter flagged


def test_a_jittered_imu_at_10_8_hz_is_one_segment_and_a_5_hz_gauge_is_interpolated():
    """The measured case of the issue: jitter 0.092-0.107 s never cuts; a slow gauge is used."""
    rng = np.random.default_rng(7)
    imu = START + np.cumsum(rng.uniform(0.092, 0.107, 3000))
    gauge = START + np.arange(0.0, 280.0, 0.2) + rng.uniform(-0.01, 0.01, 1400)
    samples = {'roll': (imu, np.sin(imu)), 'wave_bow': (gauge, np.cos(gauge))}
    (segment,) = segments_from_channels(samples, DT, CHANNELS)
    assert segment.time[0] - max(imu[0], gauge[0]) < DT
    assert min(imu[-1], gauge[-1]) - segment.time[-1] < DT
    # Linear interpolation between samples at most 0.22 s apart of a 1 rad/s cosine: h^2 / 8.
    np.testing.assert_allclose(segment.values[:, 1], np.cos(segment.time), atol=0.22 ** 2 / 8)
    # With the old rule (one grid step) both would be cut into hundreds of pieces.
    flags = gap_flags(imu, 1.0, DT, DT)
    assert flags.sum() > 300
