"""The online pieces and the adaptive live forecaster (ROS-free): RLS, mixture, intervals."""
import math
import sys

import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.forecast import adaptive, blas, feed, live, online
from roll_forecaster.forecast.settings import Settings
from roll_forecaster.training import artifact, engine, recipe
from synthetic import ar2, oscillator_series


def test_rls_without_forgetting_reaches_the_least_squares_solution():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 6))
    w = rng.normal(size=(7, 3))
    y = np.hstack([x, np.ones((400, 1))]) @ w + 0.01 * rng.normal(size=(400, 3))
    rls = online.RecursiveLeastSquares(6, 3, forgetting=1.0, ridge=1e-6)
    for xi, yi in zip(x, y):
        rls.update(xi, yi)
    design = np.hstack([x, np.ones((400, 1))])
    exact = np.linalg.lstsq(design, y, rcond=None)[0]
    assert np.allclose(rls.weights, exact, atol=1e-4)
    assert np.allclose(rls.covariance, rls.covariance.T)


class TextbookRls:
    """The RLS update as numpy writes it: P x, the gain, P's rank-1 update and forgetting."""

    def __init__(self, n, p, forgetting, ridge):
        self.weights, self.covariance = np.zeros((n + 1, p)), np.eye(n + 1) / ridge
        self.forgetting = forgetting

    def update(self, features, target):
        x = np.append(features, 1.0)
        px = self.covariance @ x
        denominator = self.forgetting + x @ px
        self.weights += np.outer(px / denominator, target - x @ self.weights)
        self.covariance = (self.covariance - np.outer(px, px) / denominator) / self.forgetting


@pytest.mark.parametrize('rescale', [online.RLS_RESCALE, 1.01])
def test_the_blas_update_is_the_textbook_rls(monkeypatch, rescale):
    """Upper triangle, scale folded out, rescaled every update or almost never: the same RLS."""
    monkeypatch.setattr(online, 'RLS_RESCALE', rescale)
    rng = np.random.default_rng(3)
    n, p = 40, 5
    rls, textbook = online.RecursiveLeastSquares(n, p, 0.99, 1e-3), TextbookRls(n, p, 0.99, 1e-3)
    weights = rng.normal(size=(n + 1, p))
    for _ in range(600):
        x = 0.1 * rng.normal(size=n)
        y = np.append(x, 1.0) @ weights + 0.01 * rng.normal(size=p)
        rls.update(x, y)
        textbook.update(x, y)
    assert rls.updates == 600 and rls.resets == 0
    assert np.allclose(rls.weights, textbook.weights, rtol=1e-9, atol=1e-12)
    assert np.allclose(rls.covariance, textbook.covariance, rtol=1e-8,
                       atol=1e-10 * np.abs(textbook.covariance).max())
    x = 0.1 * rng.normal(size=n)
    assert np.allclose(rls.predict(x), np.append(x, 1.0) @ textbook.weights, atol=1e-12)


def test_without_the_extension_file_the_routines_come_from_scipy_linalg(monkeypatch):
    from scipy.linalg import blas as scipy_blas
    monkeypatch.setattr(blas, '_load_by_path', lambda: None)
    monkeypatch.delitem(sys.modules, blas.MODULE, raising=False)
    blas.routines.cache_clear()
    try:
        assert blas.routines() == (scipy_blas.dsymv, scipy_blas.dsyr)
    finally:
        blas.routines.cache_clear()


def test_rls_resets_on_a_non_finite_sample():
    rls = online.RecursiveLeastSquares(2, 1)
    rls.update(np.array([1.0, 2.0]), np.array([1.0]))
    rls.update(np.array([np.nan, 2.0]), np.array([1.0]))
    assert rls.resets == 1 and rls.updates == 0 and np.all(rls.weights == 0)


def test_exponential_weights_follow_the_better_expert_and_start_on_the_first():
    mixture = online.ExponentialWeights(3, 2, discount=0.99, eta_scale=50.0, warmup=10)
    assert np.all(mixture.weights[0] == 1.0)
    rng = np.random.default_rng(1)
    for _ in range(300):
        truth = rng.normal(0, 0.1)
        predictions = truth + np.array([0.05, 0.01, 0.1]) * rng.normal(size=3)
        for step in range(2):
            mixture.score(step, predictions, truth)
    assert mixture.weights.argmax(axis=0).tolist() == [1, 1]
    assert np.allclose(mixture.weights.sum(axis=0), 1.0)
    rmse = mixture.trailing_rmse()
    assert rmse[1] < rmse[0] < rmse[2]


def _model(tmp_path, name, seed, p=5, d=10):
    series = oscillator_series(400, seed=seed)
    protocol = recipe.Protocol(max_epochs=1)
    splits = recipe.make_splits([series], CHANNELS, d, p, protocol)
    module, _ = engine.train('cnn', splits, seed, protocol)
    meta = recipe.model_meta('cnn', {}, splits, 0.1, {'data': ['synthetic']})
    artifact.save(module, meta, tmp_path / f'{name}.pt')
    return str(tmp_path / f'{name}.pt')


def _samples(seconds=40.0):
    t_imu = np.arange(0, seconds, 0.01)
    t_gauge = np.arange(0, seconds, 0.05)
    samples = {'roll': (t_imu, 0.1 * np.sin(2 * np.pi * t_imu / 7.0))}
    for i, channel in enumerate(CHANNELS[1:]):
        samples[channel] = (t_gauge, 0.05 * np.sin(2 * np.pi * t_gauge / 2.0 + i))
    return samples


def test_the_adaptive_forecaster_is_deterministic_and_bounded_per_tick(tmp_path):
    models = [_model(tmp_path, 'a', 0), _model(tmp_path, 'b', 1)]
    runs = []
    for _ in range(2):
        forecaster = live.LiveForecaster(models, Settings(rls_expert=True,
                                                          rls_stacked=True))
        assert forecaster.adaptive and forecaster.names == []  # until the inputs are chosen
        out = []
        feed.drive(forecaster, _samples(),
                   lambda fc: out.append((fc.tick, fc.roll, fc.interval())))
        assert forecaster.names == ['a', 'b', 'rls', 'rls_stacked', 'rls_refit',
                                    'rls_stacked_refit']  # and their copies (forecast.refit)
        runs.append(out)
    assert runs[0] == runs[1] and len(runs[0]) > 300
    assert forecaster.mixture.weighting.scored.min() > 300  # every step's forecasts met truth
    weights = forecaster.expert_weights()
    assert np.allclose(weights.sum(axis=0), 1.0) and weights.shape == (6, forecaster.p)
    # Both least-squares experts learnt from every matured window; the stacked one's regressors
    # are the window and the two models' p-step forecasts. The sea never eased: their copies
    # were never fitted, are held out and have no weight.
    (_, rls, _), (_, stacked, _), *copies = forecaster.mixture.learners
    assert rls.updates == stacked.updates > 200 and forecaster.mixture.weighting.active[:4].all()
    assert [c.updates for _, c, _ in copies] == [0, 0] and (weights[4:] == 0.0).all()
    assert stacked.n == forecaster.d * len(forecaster.channels) + 2 * forecaster.p + 1
    # The band is the errors' equal-tailed interval: ordered, and around the forecast once
    # its errors are unbiased; these toy models' are not, so only the order is checked.
    bounded = [bounds for _, _, bounds in runs[0] if bounds is not None]
    assert len(bounded) > 100
    assert all(all(lo <= hi for lo, hi in zip(*bounds)) for bounds in bounded)


def test_an_offline_drive_runs_at_one_blas_thread_as_the_node_does(tmp_path):
    """Whatever the tool's process holds: the same forecasts, and its threads back after."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads():
        return {pool['num_threads'] for pool in threadpool_info() if pool['user_api'] == 'blas'}

    blas.routines()  # scipy's BLAS loaded, so that the process's limits below hold it too
    models = [_model(tmp_path, 'a', 0), _model(tmp_path, 'b', 1)]
    runs = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api='blas'):
            forecaster = live.LiveForecaster(models, Settings(rls_expert=True, rls_long=True))
            held, during, out = blas_threads(), set(), []  # 2 or what a 1-core machine gives

            def keep(fc):
                during.update(blas_threads())
                out.append((fc.tick, fc.roll, fc.interval()))
            feed.drive(forecaster, _samples(20.0), keep)
            assert during == {1} and len(out) > 100
            assert blas_threads() == held  # the process's own limit again
        runs.append(out)
    assert runs[0] == runs[1]


def test_learning_after_the_forecast_gives_the_numbers_learning_inside_it_does(tmp_path):
    """The node calls learn() after publishing; forecast() learns first when nobody did."""
    models = [_model(tmp_path, 'a', 0), _model(tmp_path, 'b', 1)]
    settings = Settings(rls_expert=True, rls_stacked=True)
    eager = live.LiveForecaster(models, settings)
    made = []
    feed.drive(eager, _samples(20.0), lambda fc: made.append((fc.tick, fc.roll, fc.interval())))
    lazy = live.LiveForecaster(models, Settings(rls_expert=True, rls_stacked=True))
    events = sorted((float(t), order, channel, float(v))
                    for order, channel in enumerate(lazy.channels)
                    for t, v in zip(*_samples(20.0)[channel]))
    lazy_made = []
    for stamp, _, channel, value in events:
        if channel == 'roll':
            lazy.push_roll(stamp, value)
        else:
            lazy.push_gauge(channel, stamp, value)
        if lazy.forecast() is not None:  # and never learn(): the next forecast does it first
            lazy_made.append((lazy.tick, lazy.roll, lazy.interval()))
    assert made == lazy_made and len(made) > 100
    lazy.learn()
    assert lazy.mixture.rls.updates == eager.mixture.rls.updates > 50
    assert np.array_equal(lazy.mixture.weights, eager.mixture.weights)


def test_a_restart_of_the_grid_restarts_the_learning(tmp_path):
    models = [_model(tmp_path, 'a', 0), _model(tmp_path, 'b', 1)]
    forecaster = live.LiveForecaster(models, Settings(rls_expert=True, rls_stacked=True))
    feed.drive(forecaster, _samples(20.0))
    before = forecaster.mixture.rls.updates
    assert before > 100 and forecaster.mixture.level_count > 100  # the sample weights' means
    forecaster.push_roll(1.0, 0.0)  # back in time by far more than a grid step
    assert forecaster.intake.assembler.restarts == 1
    feed.drive(forecaster, {c: (s[s > 1.0], v[s > 1.0]) for c, (s, v) in _samples(4.0).items()})
    # 3 s of new data: at most 30 ticks, less d - 1 + p before the first truth has matured
    assert 0 < forecaster.mixture.rls.updates <= 30 - 9 - 5 < before
    assert forecaster.mixture.learners[1][1].updates == forecaster.mixture.rls.updates
    assert forecaster.mixture.level_count <= 30  # the weights' means started again with them
    weighting = forecaster.mixture.weighting
    assert weighting.scored.max() <= 30 - 9 and not math.isnan(weighting.range)


def test_experts_of_another_step_count_are_refused(tmp_path):
    with pytest.raises(UserError, match='every expert forecasts the same steps'):
        live.LiveForecaster([_model(tmp_path, 'a', 0), _model(tmp_path, 'c', 0, p=4)])


def test_a_held_out_expert_joins_level_with_the_best():
    mixture = online.ExponentialWeights(3, 1, discount=1.0, warmup=1, held_out=(2,))
    for truth in np.linspace(-0.1, 0.1, 50):
        mixture.score(0, np.array([truth + 0.01, truth + 0.02, truth + 5.0]), truth)
    assert mixture.weights[2, 0] == 0.0 and mixture.loss[2, 0] == 0.0  # out, nothing counted
    mixture.join(2)
    assert mixture.loss[2, 0] == mixture.loss[0, 0] and mixture.active.all()


def test_the_timings_kept_between_two_takes_are_bounded(tmp_path, monkeypatch):
    monkeypatch.setattr(live, 'TIMINGS_KEPT', 7)  # the forecast durations
    monkeypatch.setattr(adaptive, 'TIMINGS_KEPT', 7)  # the mixture's learn durations
    forecaster = live.LiveForecaster([_model(tmp_path, 'a', 0), _model(tmp_path, 'b', 1)],
                                     Settings(rls_expert=True))
    feed.drive(forecaster, _samples(10.0))  # about 80 forecasts, nobody taking the timings
    assert forecaster.forecasts > 50
    assert len(forecaster.take_latencies()) == 7 and forecaster.take_latencies() == []
    assert len(forecaster.take_learn_latencies()) == 7


def _ticks_until_the_new_best_leads(**options):
    """Expert 0 best for 2000 ticks, then expert 1: ticks until expert 1 has weight > 0.9."""
    mixture = online.ExponentialWeights(2, 1, discount=0.999, warmup=1, scale_free=True,
                                        **options)
    rng = np.random.default_rng(0)
    for tick in range(4000):
        truth = rng.normal()
        small, large = rng.normal(0, 0.1), rng.normal(0, 1.0)
        good, bad = (small, large) if tick < 2000 else (large, small)
        mixture.score(0, np.array([truth + good, truth + bad]), truth)
        if tick >= 2000 and mixture.weights[1, 0] > 0.9:
            return tick - 2000
    return None


def test_under_the_floor_a_held_out_or_non_finite_expert_still_has_no_weight():
    """The floor holds the leads of the experts that compete; one held out is not among them."""
    mixture = online.ExponentialWeights(4, 2, warmup=1, scale_free=True, held_out=(2,),
                                        floor=1e-3, scale_discount=0.98)
    rng = np.random.default_rng(3)
    for tick in range(60):
        truth = rng.normal()
        broken = math.nan if tick == 30 else truth + 3.0  # expert 3 goes non-finite at 30
        mixture.score_steps(None, np.array([[truth] * 2, [truth + 1.0] * 2, [5.0] * 2,
                                            [broken] * 2]), truth)
    assert mixture.weights[1] == pytest.approx(1e-3 * mixture.weights[0])  # floored, in
    assert (mixture.weights[2:] == 0.0).all()  # warming up, and out since its NaN
    assert mixture.combine(np.array([[1.0] * 2, [1.0] * 2, [7.0] * 2, [math.nan] * 2])) == (
        pytest.approx([1.0, 1.0]))
    mixture.join(2)
    assert mixture.active[2] and mixture.weights[2, 0] == 0.0  # level, until it is scored


def test_the_floor_lets_the_expert_best_for_a_new_sea_take_over_within_ticks():
    """Count the ticks: with the floor and the recent scale, a new best leads at once."""
    fast = _ticks_until_the_new_best_leads(floor=1e-3, scale_discount=0.98)
    slow = _ticks_until_the_new_best_leads()  # no floor, the scale as discounted as the losses
    assert fast is not None and fast <= 10
    assert slow is None or slow > 20 * fast
    with pytest.raises(ValueError, match='floor'):
        online.ExponentialWeights(2, 1, floor=1.0)


def _restarts_over(series, p=5, d=6, oracle_noise=0.3):
    """
    Drive an AdaptiveMixture of an oracle (the truth plus noise) and an RLS expert.

    Return (restarts, the RLS expert's updates at the end, its weight at the end).
    """
    rng = np.random.default_rng(1)
    window_input = np.zeros((1, d, 1), dtype=np.float32)
    oracle = {}

    def expert_set(window, out):
        out[0] = oracle['forecast']
    settings = Settings(rls_expert=True, rls_warmup=20, rls_forgetting=0.9999)
    mixture = adaptive.AdaptiveMixture(expert_set, 1, ['oracle', 'rls'], p, d, 1, 0, False,
                                       False, settings)
    for tick in range(d, len(series) - p):
        window_input[0, :, 0] = series[tick - d + 1:tick + 1]
        oracle['forecast'] = series[tick + 1:tick + p + 1] + rng.normal(0, oracle_noise, p)
        mixture.forecast(tick, window_input)
        mixture.learn()
    return mixture.restarts, mixture.rls.updates, mixture.weights[1].mean()


def test_an_rls_expert_that_learnt_a_sea_gone_starts_again_once_and_rejoins():
    rng = np.random.default_rng(2)
    steady = ar2(6000, 0.3, rng)
    restarts, updates, weight = _restarts_over(steady)
    assert restarts == 0 and updates > 5000 and weight > 0.5  # better than the oracle, kept
    changed = np.concatenate([steady[:3000], ar2(3000, math.pi - 0.3, rng)])
    restarts, updates, weight = _restarts_over(changed)
    assert restarts == 1  # once: what it learnt after the restart is the new sea
    assert 2000 < updates < 3000 and weight > 0.5  # it rejoined and leads again
    never = Settings(rls_restart_ratio=0.0)
    assert never.rls_restart_ratio == 0.0


def test_weighted_rls_without_forgetting_reaches_the_weighted_least_squares_solution():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(400, 5))
    y = np.hstack([x, np.ones((400, 1))]) @ rng.normal(size=(6, 2)) + rng.normal(size=(400, 2))
    weights = rng.uniform(0.1, 10.0, size=400)
    rls = online.RecursiveLeastSquares(5, 2, forgetting=1.0, ridge=1e-6)
    for xi, yi, wi in zip(x, y, weights):
        rls.update(xi, yi, wi)
    root = np.sqrt(weights)[:, None]
    exact = np.linalg.lstsq(np.hstack([x, np.ones((400, 1))]) * root, y * root, rcond=None)[0]
    assert np.allclose(rls.weights, exact, atol=1e-4)
    unweighted = np.linalg.lstsq(np.hstack([x, np.ones((400, 1))]), y, rcond=None)[0]
    assert not np.allclose(rls.weights, unweighted, atol=1e-2)  # the weights counted


def test_the_learners_weigh_a_calmer_sea_up_and_a_steady_one_alike():
    mixture = adaptive.AdaptiveMixture.__new__(adaptive.AdaptiveMixture)
    mixture.level_gains, mixture.level_count = (1e-4, 1.0 / 100), 0
    mixture.slow_level = mixture.fast_level = 0.0
    rng = np.random.default_rng(4)
    steady = [mixture._sample_weight(v) for v in 0.2 * rng.normal(size=3000)]
    assert 0.7 < np.mean(steady[500:]) < 1.3
    eased = [mixture._sample_weight(v) for v in 0.05 * rng.normal(size=1000)]
    assert np.mean(eased[500:]) > 8  # 16x calmer in mean square: weighted up, bounded
    assert max(steady + eased) <= adaptive.LEVEL_WEIGHT_LIMIT
    assert mixture._sample_weight(float('nan')) == 1.0
    assert np.isfinite([mixture.slow_level, mixture.fast_level]).all()
    flat = [mixture._sample_weight(0.0) for _ in range(2000)]  # a frozen roll: bounded
    assert max(flat) <= adaptive.LEVEL_WEIGHT_LIMIT
