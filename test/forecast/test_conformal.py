"""Split-conformal intervals: coverage where the error distribution is known."""
import numpy as np
import pytest
from roll_forecaster.forecast import conformal
from scipy import stats


def _case(rng, n, p, heteroscedastic):
    roll = rng.normal(0.0, 1.0, size=(n, 20)) * rng.uniform(0.02, 0.4, size=(n, 1))
    sigma = np.sqrt(np.mean(roll ** 2, axis=1)) if heteroscedastic else np.full(n, 0.1)
    residual = rng.normal(size=(n, p)) * sigma[:, None] * np.linspace(0.2, 1.0, p)[None, :]
    return roll, residual


@pytest.mark.parametrize('level', [0.5, 0.9, 0.95])
def test_gaussian_errors_get_nominal_coverage_and_the_known_quantile(level):
    rng = np.random.default_rng(0)
    roll, residual = _case(rng, 20000, 5, heteroscedastic=False)
    q = conformal.calibrate(residual, conformal.window_scale(roll, 'none', 0.0), [level])[level]
    expected = 0.1 * np.linspace(0.2, 1.0, 5) * stats.norm.ppf(0.5 + level / 2)
    np.testing.assert_allclose(q, expected, rtol=0.03)
    meta = conformal.to_meta({level: q}, 'none', 0.0, len(roll), 'synthetic')
    roll_new, residual_new = _case(rng, 20000, 5, heteroscedastic=False)
    forecast = rng.normal(size=residual_new.shape)
    lower, upper = conformal.bounds(forecast, roll_new, meta, level)
    covered, width = conformal.coverage(forecast + residual_new, lower, upper)
    assert np.all(np.abs(covered - level) < 0.015)
    np.testing.assert_allclose(width, 2 * np.asarray(q))


def test_normalised_scores_keep_coverage_in_calm_and_rough_windows():
    rng = np.random.default_rng(1)
    roll, residual = _case(rng, 20000, 3, heteroscedastic=True)
    roll_new, residual_new = _case(rng, 20000, 3, heteroscedastic=True)
    amplitude = np.sqrt(np.mean(roll_new ** 2, axis=1))
    calm, rough = amplitude < np.median(amplitude), amplitude >= np.median(amplitude)
    per_kind = {}
    for kind in ('none', 'roll_rms'):
        q = conformal.calibrate(residual, conformal.window_scale(roll, kind, 1e-3), [0.9])
        meta = conformal.to_meta(q, kind, 1e-3, len(roll), 'synthetic')
        lower, upper = conformal.bounds(np.zeros_like(residual_new), roll_new, meta, 0.9)
        per_kind[kind] = [conformal.coverage(residual_new[m], lower[m], upper[m])[0].mean()
                          for m in (calm, rough)]
    assert all(abs(c - 0.9) < 0.02 for c in per_kind['roll_rms'])
    calm_cov, rough_cov = per_kind['none']
    assert calm_cov > 0.95 and rough_cov < 0.85  # a fixed width over- and under-covers


def test_bad_levels_and_uncalibrated_levels_are_refused():
    with pytest.raises(ValueError, match='not in'):
        conformal.calibrate(np.zeros((10, 2)), np.ones(10), [1.2])
    with pytest.raises(ValueError, match='too few'):
        conformal.calibrate(np.zeros((5, 2)), np.ones(5), [0.95])
    meta = conformal.to_meta({0.9: [0.1, 0.2]}, 'none', 0.0, 100, 'x')
    with pytest.raises(KeyError, match='not calibrated'):
        conformal.bounds(np.zeros((1, 2)), np.zeros((1, 4)), meta, 0.5)
