"""The learners' copies fitted when the sea eases (forecast.refit), alone and in the mixture."""
import dataclasses
import math

import numpy as np
import pytest
from roll_forecaster.forecast import adaptive, online, refit
from roll_forecaster.forecast.settings import check_setting, Settings
from synthetic import ar2
import threadpoolctl


def _regression(rng, count, n=12, p=4):
    x = rng.normal(size=(count, n))
    y = np.hstack([x, np.ones((count, 1))]) @ rng.normal(size=(n + 1, p))
    return x, y + 0.05 * rng.normal(size=(count, p)), rng.uniform(0.2, 5.0, size=count)


def test_one_batch_fit_is_the_updates_in_order():
    rng = np.random.default_rng(0)
    x, y, w = _regression(rng, 300)
    batch = online.RecursiveLeastSquares(12, 4, forgetting=0.995, ridge=1e-3)
    batch.update(x[0], y[0])  # what it held before is forgotten
    batch.fit(x, y, w)
    one_by_one = online.RecursiveLeastSquares(12, 4, forgetting=0.995, ridge=1e-3)
    for xi, yi, wi in zip(x, y, w):
        one_by_one.update(xi, yi, wi)
    assert batch.updates == one_by_one.updates == 300 and batch.resets == 0
    assert np.allclose(batch.weights, one_by_one.weights, rtol=1e-8, atol=1e-10)
    assert np.allclose(batch.covariance, one_by_one.covariance, rtol=1e-6,
                       atol=1e-9 * np.abs(one_by_one.covariance).max())
    # and it learns on from there as the one fitted sample by sample does
    batch.update(x[5], y[7], 2.0)
    one_by_one.update(x[5], y[7], 2.0)
    assert np.allclose(batch.weights, one_by_one.weights, rtol=1e-8, atol=1e-10)


def test_a_batch_fit_is_the_same_bits_whatever_threads_the_process_holds():
    """The node runs one BLAS thread, an offline tool its own: the fit must not tell them apart."""
    rng = np.random.default_rng(5)
    x, y, w = _regression(rng, 600, n=160, p=20)
    fitted = []
    for threads in (1, 2, None):
        rls = online.RecursiveLeastSquares(160, 20, forgetting=0.9999, ridge=1e-6)
        with threadpoolctl.threadpool_limits(limits=threads, user_api='blas'):
            rls.fit(x, y, w)
        fitted.append((rls.weights, rls.covariance))
    for weights, covariance in fitted[1:]:
        assert np.array_equal(weights, fitted[0][0])
        assert np.array_equal(covariance, fitted[0][1])


@pytest.mark.parametrize('bad', ['nan sample', 'inf weight'])
def test_a_batch_fit_of_non_finite_samples_leaves_the_prior(bad):
    rng = np.random.default_rng(1)
    x, y, w = _regression(rng, 50)
    if bad == 'nan sample':
        x[10, 3] = math.nan
    else:
        w[4] = math.inf
    rls = online.RecursiveLeastSquares(12, 4)
    rls.fit(x, y, w)
    assert rls.updates == 0 and rls.resets == 1 and not rls.weights.any()
    rls.fit(x[:0], y[:0], w[:0])  # nothing to fit: the prior
    assert rls.updates == 0 and np.isfinite(rls.predict(x[0])).all()


def _refit(samples=50, ticks=20, ratio=3.0, sizes=(3, 5), p=2):
    settings = Settings(rls_refit_ratio=ratio, rls_refit_samples=samples,
                        rls_refit_ticks=ticks, rls_forgetting=0.999)
    return refit.Refit(list(sizes), p, settings)


def test_the_copies_are_fitted_once_when_the_sea_eases_and_again_only_after_it_settles():
    part = _refit()
    rng = np.random.default_rng(2)
    rough = [part.watch(v) for v in rng.normal(0.0, 1.0, 2000)]
    assert not any(rough) and not part.armed  # a steady sea: never
    eased = [part.watch(v) for v in rng.normal(0.0, 0.3, 2000)]
    assert eased.count(True) == 1 and part.armed and part.fits == 1  # once, 11x calmer
    assert 10 < eased.index(True) < 60  # within the recent level's memory of ~20 truths
    assert not part.ready  # the long level still remembers the rough sea
    settled = [part.watch(v) for v in rng.normal(0.0, 0.3, 6000)]
    assert not any(settled) and part.ready  # caught up: it may fire at the next ease
    again = [part.watch(v) for v in rng.normal(0.0, 0.05, 2000)]
    assert again.count(True) == 1 and part.fits == 2
    assert part.watch(math.nan) is False and np.isfinite(part.long_level)  # ignored
    part.reset()
    assert not part.armed and part.ready and part.count == 0 and part.fits == 2


def test_a_short_memory_never_fires_and_a_frozen_roll_costs_nothing():
    part = _refit(samples=100)
    assert not any(part.watch(v) for v in [1.0] * 50 + [0.01] * 50)  # 100 truths: too few
    part = _refit()
    assert not any(part.watch(0.0) for _ in range(1000)) and not part.armed  # no level at all


def test_each_copy_is_fitted_from_the_newest_samples_its_learner_took():
    part = _refit(samples=40, sizes=(3,))
    rng = np.random.default_rng(3)
    x, y, w = rng.normal(size=(130, 3)), rng.normal(size=(130, 2)), rng.uniform(1, 2, 130)
    for xi, yi, wi in zip(x, y, w):
        part.keep(0, xi, yi, wi)
    for v in [1.0] * 100:
        part.watch(v)
    assert not part.armed
    fired = [part.watch(0.1) for _ in range(40)]
    assert any(fired)
    newest = online.RecursiveLeastSquares(3, 2, forgetting=0.999, ridge=Settings.rls_ridge)
    for xi, yi, wi in zip(x[-40:], y[-40:], w[-40:]):  # the ring's last 40, oldest first
        newest.update(xi, yi, wi)
    assert part.copies[0].updates == 40
    assert np.allclose(part.copies[0].weights, newest.weights, rtol=1e-6, atol=1e-8)


def _drive(series, settings, p=5, d=6):
    """Drive a mixture of an oracle (the truth plus noise) and the ARX; return the mixture."""
    rng = np.random.default_rng(1)
    window_input = np.zeros((1, d, 1), dtype=np.float32)
    oracle, out = {}, []

    def expert_set(window, predictions):
        predictions[0] = oracle['forecast']
    names = ['oracle', 'rls'] + (['rls_refit'] if settings.rls_refit_ratio else [])
    mixture = adaptive.AdaptiveMixture(expert_set, 1, names, p, d, 1, 0, False, False, settings)
    for tick in range(d, len(series) - p):
        window_input[0, :, 0] = series[tick - d + 1:tick + 1]
        oracle['forecast'] = series[tick + 1:tick + p + 1] + rng.normal(0, 0.5, p)
        out.append(mixture.forecast(tick, window_input).copy())
        mixture.learn()
    return mixture, np.array(out)


SETTINGS = Settings(rls_expert=True, rls_warmup=20, rls_forgetting=0.9999)


def test_in_a_steady_sea_the_copy_is_silent_and_changes_no_forecast():
    series = ar2(5000, 0.3, np.random.default_rng(2))
    mixture, forecasts = _drive(series, SETTINGS)
    assert mixture.names[-1] == 'rls_refit' and mixture.refit.fits == 0
    assert mixture.refit_tick is None and not mixture.weighting.active[-1]
    assert (mixture.weights[-1] == 0.0).all() and mixture.learners[-1][1].updates == 0
    _, without = _drive(series, dataclasses.replace(SETTINGS, rls_refit_ratio=0.0))
    assert np.array_equal(forecasts, without)  # bit for bit: it moves nothing until it fires


def test_after_the_sea_eases_the_copy_fitted_to_it_joins_and_the_mixture_follows():
    rng = np.random.default_rng(3)
    series = np.concatenate([ar2(6000, 0.3, rng), 0.2 * ar2(3000, 0.6, rng)])
    mixture, forecasts = _drive(series, SETTINGS)
    assert mixture.refit.fits == 1
    assert 6000 < mixture.refit_tick < 6000 + 600  # within a minute of 10 Hz ticks
    (_, learner, _), (index, copy, _) = mixture.learners
    assert mixture.weighting.active[index] and copy.updates > 2000  # fitted, then every tick
    _, without = _drive(series, dataclasses.replace(SETTINGS, rls_refit_ratio=0.0))
    p, d = 5, 6
    truth = np.array([series[t + 1:t + p + 1] for t in range(d, len(series) - p)])
    after = slice(mixture.refit_tick + 200 - d, None)

    def rmse(made):
        return np.sqrt(((made[after] - truth[after]) ** 2).mean())
    assert rmse(forecasts) < 0.7 * rmse(without)  # the learner alone still fits the rough sea
    assert np.array_equal(forecasts[:mixture.refit_tick - d], without[:mixture.refit_tick - d])
    mixture.restart()
    assert not mixture.refit.armed and copy.updates == 0 and not mixture.weighting.active[index]


@pytest.mark.parametrize('name, value, ok', [
    ('rls_refit_ratio', 0.0, True), ('rls_refit_ratio', 3.0, True),
    ('rls_refit_ratio', 1.0, False), ('rls_refit_ratio', math.inf, False),
    ('rls_refit_samples', 0, False), ('rls_refit_samples', 20001, False),
    ('rls_refit_samples', 20000, True), ('rls_refit_ticks', 0, False)])
def test_the_copies_settings_are_checked(name, value, ok):
    assert (check_setting(name, value) is None) == ok
