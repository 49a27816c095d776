"""
The live forecaster takes whatever inputs a vessel has (ROS-free, driven as the node drives it).

Synthetic narrow-band roll and gauges at hardware-like rates: the forecaster chooses the inputs
that deliver in the first ``input_settle`` seconds of IMU stamps, leaves out the experts that
need others (saying why), runs the in-situ RLS experts alone without any model, stays silent
while they warm up, starts its intervals from the first matured errors, and uses the IMU's roll
rate when asked to.
"""
import dataclasses
import math

import numpy as np
import pytest
from roll_forecaster.cli import UserError
from roll_forecaster.forecast import feed, live
from roll_forecaster.forecast.settings import Settings, SHIPPED_EXPERTS

SETTINGS = Settings(rls_expert=True, rls_stacked=True, rls_long=True, rls_warmup=50,
                    interval_warmup=40)
REPO_MODELS = [f'models/{name}' for name in SHIPPED_EXPERTS]


def sea(duration=120.0, imu_rate=10.8, gauge_rate=5.0, seed=3, gauges=('bow',)):
    """Roll, roll rate and gauges of a narrow-band sea: {channel: (stamps, values)}."""
    rng = np.random.default_rng(seed)
    omegas, phases = rng.uniform(2.6, 3.4, 12), rng.uniform(0, 2 * math.pi, 12)

    def elevation(t, lag=0.0):
        return 0.02 * np.sin(omegas * (t[:, None] - lag) + phases).sum(axis=1)

    def roll(t):
        return 0.05 * np.sin(omegas * (t[:, None] - 0.4) + phases).sum(axis=1)
    imu = 1000.0 + np.cumsum(rng.uniform(0.92, 1.08, int(duration * imu_rate)) / imu_rate)
    samples = {'roll': (imu, roll(imu) + rng.normal(0, 1e-3, len(imu)))}
    rate = 0.05 * (omegas * np.cos(omegas * (imu[:, None] - 0.4) + phases)).sum(axis=1)
    samples['roll_rate'] = (imu, rate)
    for i, gauge in enumerate(gauges):
        t = 1000.0 + np.arange(0.0, duration, 1.0 / gauge_rate)
        samples[f'wave_{gauge}'] = (t, elevation(t, 0.1 * i))
    return samples


def run(models, samples, settings=SETTINGS):
    forecaster = live.LiveForecaster(models, dataclasses.replace(settings))
    made = {}
    feed.drive(forecaster, samples, lambda fc: made.setdefault(fc.tick, fc.interval()))
    return forecaster, made


def test_an_imu_and_one_gauge_leave_out_the_models_that_need_three():
    samples = sea()
    del samples['roll_rate']
    forecaster, made = run(REPO_MODELS, samples)
    assert forecaster.inputs_present == ('roll', 'wave_bow')
    assert forecaster.channels == ('roll', 'wave_bow')
    # no stacking without models; the copies of the two learners (forecast.refit)
    assert forecaster.names == ['rls', 'rls_long', 'rls_refit', 'rls_long_refit']
    assert set(forecaster.left_out) == {name[:-3] for name in SHIPPED_EXPERTS}
    assert all(why == 'needs wave_port, wave_starboard (no samples)'
               for why in forecaster.left_out.values())
    assert forecaster.warming_up > 0 and made  # silent while the RLS warmed up, then forecasts
    assert forecaster.stalled is None


def test_no_model_runs_the_rls_experts_alone_with_the_dt_lookback_and_horizon_given():
    samples = {'roll': sea()['roll']}
    settings = dataclasses.replace(SETTINGS, dt=0.2, lookback=10, horizon=10)
    forecaster, made = run([], samples, settings)
    assert (forecaster.dt, forecaster.d, forecaster.p) == (0.2, 10, 10)
    assert forecaster.meta['arch'] == 'rls' and forecaster.names == [
        'rls', 'rls_long', 'rls_refit', 'rls_long_refit']
    first = min(made)
    # Nothing before the RLS experts have learnt from rls_warmup matured windows.
    assert forecaster.warming_up >= SETTINGS.rls_warmup
    assert first > forecaster.warming_up
    # The band starts once interval_warmup whole-horizon errors have matured (the vector of the
    # first forecast matures p ticks later), then comes with every forecast.
    bounded = [tick for tick in sorted(made) if made[tick] is not None]
    assert bounded and bounded == sorted(made)[len(made) - len(bounded):]
    assert bounded[0] == first + SETTINGS.interval_warmup - 1 + forecaster.p
    kept = forecaster.band.errors.count
    assert 200 < kept < SETTINGS.error_window
    assert forecaster.interval_source() == (
        f'the last {kept} whole-horizon errors, level=0.9, probabilities from the 200 of '
        'forecasts most alike, '
        "tails tracked (gain 0.01, aiming at 0.904), scaled by the roll's level to the power 0.5")


def test_without_a_model_or_an_rls_expert_there_is_nothing_to_forecast_with():
    with pytest.raises(UserError, match='nothing to forecast with'):
        live.LiveForecaster([], Settings())


def test_the_roll_rate_is_used_when_listed_and_present():
    samples = sea(gauges=())
    settings = dataclasses.replace(SETTINGS, channels=('roll', 'roll_rate'))
    with_rate, made = run([], samples, settings)
    assert with_rate.channels == ('roll', 'roll_rate') and made
    del samples['roll_rate']  # an IMU that gives no angular velocity (REP-145: covariance -1)
    without, made = run([], samples, settings)
    assert without.channels == ('roll',) and made


def test_a_gauge_that_starts_after_the_choice_is_ignored_and_counted():
    samples = sea(gauges=('bow',))
    stamps, values = samples['wave_bow']
    late = stamps > 1010.0  # 10 s after the IMU: after the 2 s input_settle
    samples['wave_bow'] = (stamps[late], values[late])
    forecaster, made = run([], samples)
    assert forecaster.channels == ('roll', 'roll_rate')[:1] and made
    assert forecaster.intake.ignored['wave_bow'] == late.sum()


def test_a_static_model_waits_for_its_inputs_and_never_leaves_itself_out():
    samples = sea(gauges=())
    forecaster, made = run(REPO_MODELS[0], samples, Settings())
    assert forecaster.chosen and not made and forecaster.forecasts == 0
    assert forecaster.channels == ('roll', 'wave_bow', 'wave_port', 'wave_starboard')


def test_a_warmup_longer_than_the_error_window_is_refused_at_construction():
    # Refused before any sample: the adaptive forecaster makes its distribution only when the
    # inputs are chosen, inside a message callback, where a raise would end the node.
    settings = dataclasses.replace(SETTINGS, interval_warmup=300, error_window=200)
    with pytest.raises(UserError, match='interval_warmup 300 exceeds error_window 200'):
        live.LiveForecaster([], settings)


@pytest.mark.parametrize('name, value, message', [
    ('band_restart_ratio', 0.5, 'band_restart_ratio 0.5 must be 0 \\(never\\) or above 1'),
    ('probability_window', 0, 'probability_window 0 must be at least 1'),
    ('error_window', 0, 'error_window 0 must be at least 1'),
    ('rls_level_ticks', -1, 'rls_level_ticks -1 must be 0 \\(off\\) or a number of ticks'),
    ('interval_margin', 0.2, 'interval_margin 0.2 must be in \\[0, 0.05\\]'),
    ('interval_tail_floor', 1.0, 'interval_tail_floor 1.0 must be in \\[0, 1\\)'),
    ('interval_scale_power', 2.5, 'interval_scale_power 2.5 must be in \\[0, 2\\]')])
def test_the_bands_windows_and_restart_ratio_are_checked_at_construction(name, value, message):
    settings = dataclasses.replace(SETTINGS, **{name: value})
    with pytest.raises(UserError, match=message):
        live.LiveForecaster([], settings)
