"""
Holding back the samples that complete no window changes when they are pushed, not what comes out.

``LiveForecaster.hold`` / ``release`` (what the node and ``feed.drive`` do) against pushing every
sample at once, on streams that look like hardware: IMU and gauge rates above and below the
grid, jittered stamps, dropouts, a stamp going back, rejected values and a frozen gauge. The
forecasts, their bands, the counters and the restarts are the same; on a clean stream every
forecast comes out at the very sample it did before, and no more than ``HOLD_AT_MOST`` are held.
"""
import dataclasses
import math

from hypothesis import given, settings, strategies as st
import numpy as np
from roll_forecaster.forecast import feed, intake, live
from roll_forecaster.forecast.settings import Settings

STATIC = ['models/convlstmpnet_d20_p20.pt']
RLS = Settings(rls_expert=True, rls_stacked=True, rls_long=True, rls_warmup=30,
               interval_warmup=20, error_window=40)
GAUGES = ('wave_bow', 'wave_port', 'wave_starboard')


def stream(seed, imu_rate, gauge_rate, jitter, dropout, back, bad, frozen, duration=40.0):
    """Return samples as (stamp, order, channel, value), in arrival (stamp) order."""
    rng = np.random.default_rng(seed)
    events = []
    rates = [('roll', imu_rate)] + [(gauge, gauge_rate) for gauge in GAUGES]
    for order, (channel, rate) in enumerate(rates):
        count = int(duration * rate)
        stamps = 1000.0 + np.cumsum(1.0 / rate * (1.0 + rng.uniform(-jitter, jitter, count)))
        values = 0.1 * np.sin(0.6 * stamps + order) + rng.normal(0, 1e-3, count)
        keep = np.ones(count, bool)
        if dropout:
            start = rng.integers(count // 4, count // 2)
            keep[start:start + int(dropout * rate)] = False
        if bad and order == 0:
            values[rng.integers(0, count, 3)] = math.nan
        if frozen and order == 1:
            start = rng.integers(count // 2, 3 * count // 4)
            values[start:start + int(1.5 * rate)] = values[start]
        events += [(float(s), order, channel, float(v))
                   for s, v, k in zip(stamps, values, keep) if k]
    events.sort(key=lambda event: (event[0], event[1]))
    if back:  # a looping source: the last seconds come again from an earlier time
        tail = [e for e in events if e[0] > events[-1][0] - 3.0]
        events += [(s - 20.0, o, c, v) for s, o, c, v in tail]
    return events


def _push(forecaster, channel, stamp, value):
    if channel == 'roll':
        return forecaster.push_roll, (stamp, value)
    return forecaster.push_gauge, (channel, stamp, value)


def run(models, config, events, hold):
    """Drive the events; return (made {tick: (index, roll, band)}, counters, most held)."""
    forecaster = live.LiveForecaster(models, dataclasses.replace(config))
    made, most = {}, 0
    for index, event in enumerate(events + [None]):
        if event is not None:
            stamp, _, channel, value = event
            push, args = _push(forecaster, channel, stamp, value)
            if hold and forecaster.hold(channel, stamp, push, *args):
                most = max(most, len(forecaster.intake.held))
                continue
            forecaster.release(channel, push, *args)
        else:
            forecaster.release()
        for _ in range(feed.TICKS_PER_SAMPLE):
            if forecaster.forecast() is None:
                break
            band = forecaster.interval()
            made[forecaster.tick] = (index, list(forecaster.roll),
                                     None if band is None else np.asarray(band).tolist())
            forecaster.learn()
    counters = (dict(forecaster.intake.received), dict(forecaster.intake.rejected_total),
                forecaster.intake.assembler.restarts, forecaster.intake.assembler.out_of_order,
                forecaster.forecasts)
    return made, counters, most


def _same_output(first, second):
    assert first[0].keys() == second[0].keys()
    for tick, (_, roll, band) in first[0].items():
        assert second[0][tick][1:] == (roll, band)
    assert first[1] == second[1]


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**16), imu_rate=st.sampled_from([7.3, 10.8, 50.0, 100.0, 210.0]),
       gauge_rate=st.sampled_from([4.0, 9.5, 20.0, 33.0]), jitter=st.sampled_from([0.0, 0.2]),
       dropout=st.sampled_from([0.0, 0.7]), back=st.booleans(), bad=st.booleans(),
       frozen=st.booleans())
def test_held_samples_give_the_same_forecasts_bands_and_counters(
        seed, imu_rate, gauge_rate, jitter, dropout, back, bad, frozen):
    events = stream(seed, imu_rate, gauge_rate, jitter, dropout, back, bad, frozen)
    for models, config in ((STATIC, Settings()), ([], RLS)):
        at_once = run(models, config, events, hold=False)
        held = run(models, config, events, hold=True)
        _same_output(at_once, held)
        assert held[2] <= intake.HOLD_AT_MOST


def test_on_a_clean_stream_each_forecast_comes_with_the_same_sample_and_most_are_held():
    events = stream(1, 100.0, 20.0, 0.0, 0.0, False, False, False)
    at_once = run(STATIC, Settings(), events, hold=False)
    held = run(STATIC, Settings(), events, hold=True)
    _same_output(at_once, held)
    assert len(held[0]) > 300
    assert all(held[0][tick][0] == index for tick, (index, _, _) in at_once[0].items())
    forecaster = live.LiveForecaster(STATIC, Settings())
    holds = 0
    for stamp, _, channel, value in events:
        push, args = _push(forecaster, channel, stamp, value)
        if forecaster.hold(channel, stamp, push, *args):
            holds += 1
        else:
            forecaster.release(channel, push, *args)
            feed._publish_due(forecaster, None)
    assert holds > 0.85 * len(events)  # 15 of 16 wait for the one that completes a window
