"""The predictive distribution of whole-horizon errors: maturity, band, probabilities."""

import math

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
from roll_forecaster.forecast.predictive import HorizonErrors
import scipy.signal


def test_a_vector_matures_whole_p_ticks_later_and_a_missing_tick_leaves_it_out():
    errors = HorizonErrors(p=3, size=10, warmup=1)
    truth = {k: 0.1 * k for k in range(20)}
    for tick in range(12):
        if tick == 7:
            continue  # no window at tick 7: the vectors of ticks 4, 5 and 6 never mature
        errors.observe(tick, truth[tick])
        errors.issue(tick, np.full(3, 0.05))
    matured = errors.vectors()
    # Ticks 0..3 mature at 3..6, 4..6 need tick 7, 7 was not forecast, 8 matures at 11.
    assert len(matured) == 5 == errors.count
    expected = [[truth[k + j] - 0.05 for j in (1, 2, 3)] for k in (0, 1, 2, 3, 8)]
    assert np.allclose(sorted(matured.tolist()), sorted(expected))


def test_nothing_is_served_before_warmup_and_reset_forgets():
    errors = HorizonErrors(p=2, size=5, warmup=3)
    forecast = np.zeros(2)
    for tick in range(4):
        errors.observe(tick, 0.0)
        errors.issue(tick, forecast)
        assert errors.band(forecast, 0.9) is None and errors.exceedance(forecast, [1.0]) is None
    errors.observe(4, 0.0)
    assert errors.count == 3 and errors.ready
    errors.reset()
    assert errors.count == 0 and not errors.ready
    with pytest.raises(ValueError):
        HorizonErrors(p=2, size=5, warmup=6)


def _filled(vectors):
    p = vectors.shape[1]
    errors = HorizonErrors(p=p, size=len(vectors), warmup=len(vectors))
    for k, vector in enumerate(vectors):  # forecast 0 and truths = the vector, one per tick
        base = k * (p + 1)
        errors.issue(base, np.zeros(p))
        for j in range(1, p + 1):
            errors.observe(base + j, vector[j - 1])
    assert errors.count == len(vectors)
    return errors


def test_band_and_probabilities_are_calibrated_on_exchangeable_correlated_errors():
    rng = np.random.default_rng(3)
    p, n, trials = 5, 400, 3000
    chol = np.linalg.cholesky(0.6 ** np.abs(np.subtract.outer(np.arange(p), np.arange(p))))
    errors = _filled(rng.standard_normal((n, p)) @ chol.T * 0.02)
    limits = (0.02, 0.04)
    covered, probability, outcome = np.zeros(p), [], []
    for _ in range(trials):
        forecast = rng.normal(0.0, 0.02, p)
        truth = forecast + chol @ rng.standard_normal(p) * 0.02
        lower, upper = errors.band(forecast, 0.8)
        covered += (truth >= lower) & (truth <= upper)
        table = errors.exceedance(forecast, limits)
        probability.append(table[:, -1])
        outcome.append([np.all(np.abs(truth) <= limit) for limit in limits])
    assert np.all(np.abs(covered / trials - 0.8) < 0.03)
    probability, outcome = np.array(probability), np.array(outcome, dtype=float)
    for column in range(len(limits)):
        bins = np.minimum((probability[:, column] * 5).astype(int), 4)
        for b in range(5):
            held = bins == b
            if held.sum() >= 200:
                gap = probability[held, column].mean() - outcome[held, column].mean()
                assert abs(gap) < 0.05, (limits[column], b, gap)


def test_the_table_is_per_step_exceedance_then_the_quiet_horizon():
    vectors = np.array([[0.0, 0.0], [0.0, 2.0], [3.0, 0.0], [0.5, -0.5]])
    errors = _filled(vectors)
    table = errors.exceedance(np.zeros(2), [1.0, 2.5])
    n = len(vectors)
    # L = 1: step 1 exceeds in 1 of 4, step 2 in 1 of 4; quiet in 2 of 4.
    assert np.allclose(table * (n + 1) - 0.5, [[1, 1, 2], [1, 0, 3]])


def test_the_probabilities_read_the_newest_recent_vectors_the_band_all_kept():
    """A long window for the band, the recent sea for the probabilities (issue 33)."""
    p, size, recent = 2, 8, 3
    errors = HorizonErrors(p=p, size=size, warmup=1, recent=recent)
    # Vectors of 5 (rough, old), then 0 (calm, newest); 11 of them: the ring wraps.
    vectors = np.array([[5.0, 5.0]] * 8 + [[0.0, 0.0]] * 3)
    for k, vector in enumerate(vectors):
        base = k * (p + 1)
        errors.issue(base, np.zeros(p))
        for j in range(1, p + 1):
            errors.observe(base + j, vector[j - 1])
    assert errors.count == 11 and sorted(errors.newest()) == [0, 1, 2]  # slots 8 % 8 .. 10 % 8
    table = errors.exceedance(np.zeros(p), [1.0])
    assert np.allclose(table * (recent + 1) - 0.5, [[0, 0, 3]])  # only the calm three
    lower, upper = errors.band(np.zeros(p), 0.5)
    assert upper.max() == 5.0  # the band still reads every kept vector (5 of 8 are rough)
    wide = HorizonErrors(p=p, size=size, warmup=1)  # recent: the whole window by default
    assert wide.recent == size and len(wide.newest()) == 0
    with pytest.raises(ValueError):
        HorizonErrors(p=2, size=5, warmup=1, recent=0)


def test_with_match_the_probabilities_read_the_vectors_of_forecasts_alike_in_shape():
    """Errors of a crest and of a zero crossing: each forecast is spread by its own (issue 33)."""
    p, size, recent = 2, 12, 3
    crest, crossing = np.array([0.5, 0.4]), np.array([0.1, -0.3])
    matched = HorizonErrors(p=p, size=size, warmup=1, recent=recent, match=True)
    newest = HorizonErrors(p=p, size=size, warmup=1, recent=recent)
    # Alternate: after a crest the roll fell 2 below the forecast, after a crossing it was met.
    for k in range(10):
        forecast, error = (crest, -2.0) if k % 2 == 0 else (crossing, 0.0)
        base = k * (p + 1)
        for errors in (matched, newest):
            errors.issue(base, forecast)
            for j in range(1, p + 1):
                errors.observe(base + j, forecast[j - 1] + error)
    limits = [1.0]
    # A crest twice the size, the same shape: its three alike vectors all fell 2 below.
    quiet = matched.exceedance(2.0 * crest, limits)[0, -1] * (recent + 1) - 0.5
    assert quiet == 0  # |1.0 - 2| and |0.8 - 2| exceed 1 in all three: no trajectory quiet
    assert sorted(matched.alike(2.0 * crest) % 2) == [0, 0, 0]  # columns of the even vectors
    assert sorted(matched.alike(crossing) % 2) == [1, 1, 1]
    assert sorted(matched.alike(-crossing) % 2) == [0, 0, 0]  # the sign is a phase: -1 is far
    # The newest three mix both (two crossings, one crest): one trajectory of three not quiet.
    mixed = newest.exceedance(2.0 * crest, limits)[0, -1] * (recent + 1) - 0.5
    assert mixed == 2
    # A forecast without a direction, or a window no longer than recent: the newest.
    assert sorted(matched.alike(np.zeros(p))) == sorted(matched.newest())
    short = HorizonErrors(p=p, size=size, warmup=1, recent=size, match=True)
    assert short.alike(crest).size == 0 and (short.shapes.shape == (p, size))


def test_the_window_starts_again_from_the_recent_errors_when_their_scale_departs():
    """A turn (issue 33): 4x calmer errors restart the band from the newest; a steady sea not."""
    rng = np.random.default_rng(5)
    p, size, recent = 2, 400, 50
    steady = HorizonErrors(p=p, size=size, warmup=10, recent=recent, restart_ratio=4.0)
    turned = HorizonErrors(p=p, size=size, warmup=10, recent=recent, restart_ratio=4.0)
    never = HorizonErrors(p=p, size=size, warmup=10, recent=recent)
    for tick in range(600):
        for errors, scale in ((steady, 1.0), (turned, 1.0 if tick < 400 else 0.2),
                              (never, 1.0 if tick < 400 else 0.2)):
            errors.observe(tick, scale * rng.standard_normal())
            errors.issue(tick, np.zeros(p))
    assert steady.restarts == 0 and never.restarts == 0 and turned.restarts >= 1
    # The restarted window holds the calm sea's errors only: a band about 5x narrower.
    calm = np.ptp(turned.band(np.zeros(p), 0.9), axis=0)
    old = np.ptp(never.band(np.zeros(p), 0.9), axis=0)
    assert (calm < 0.5 * old).all(), (calm, old)
    assert turned.count <= 600 - 400 and np.abs(turned.vectors()).max() < 1.5
    with pytest.raises(ValueError):
        HorizonErrors(p=2, size=5, warmup=1, restart_ratio=0.5)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(-5, 200), st.floats(-1e6, 1e6), st.booleans()),
                max_size=300), st.sampled_from([0.0, 0.5, 2.0]), st.booleans())
def test_any_tick_sequence_costs_one_bounded_step_and_stays_finite(events, scale_power, match):
    """Ticks that jump, repeat or go back: each call does O(p) work, counts stay bounded."""
    errors = HorizonErrors(p=4, size=16, warmup=2, recent=5, restart_ratio=2.0, tracking=0.05,
                           floor=0.1, scale_power=scale_power, match=match)
    for tick, value, issue in events:
        before = errors.count
        errors.observe(tick, value)
        if issue:
            errors.issue(tick, np.full(4, value))
        assert errors.count - before in (0, 1)
    assert errors.count <= len(events)
    assert np.isfinite(errors.vectors()).all()
    assert math.isfinite(errors.scale_now) and errors.scale_now > 0
    if errors.ready:
        lower, upper = errors.band(np.zeros(4), 0.9)
        assert (lower <= upper).all()
        for forecast in (np.zeros(4), np.full(4, value), np.array([1.0, -1.0, 0.5, 1e300])):
            table = errors.exceedance(forecast, [1.0])
            assert ((table > 0) & (table < 1)).all() and table.shape == (1, 5)


def test_scores_of_the_probabilities_and_the_band():
    from roll_forecaster.evaluation import probability_score as ps
    assert ps.brier([0.0, 1.0], [0, 1]) == 0.0 and ps.brier([0.5], [1]) == 0.25
    rows = ps.reliability([0.05, 0.07, 0.95], [0, 1, 1])
    assert np.allclose(rows, [(0.0, 0.1, 2, 0.06, 0.5), (0.9, 1.0, 1, 0.95, 1.0)])
    assert ps.shortest_interval([0.0, 0.1, 0.2, 5.0], 0.75) == pytest.approx(0.2)
    actual = np.array([[0.0, 0.5], [0.2, 0.0], [0.0, 0.0]])
    exceeds, quiet = ps.outcomes(actual, [0.1, 1.0])
    assert quiet.tolist() == [[False, True], [False, True], [True, True]]
    assert exceeds[0, 0].tolist() == [False, True]
    # A perfect forecaster of the quiet horizon scores 0, climatology its variance.
    table = np.zeros((3, 2, 3))
    table[:, :, -1] = quiet
    table[:, :, :-1] = exceeds
    scores = ps.score_probabilities(table, actual, [0.1, 1.0], actual)
    assert scores[0]['brier_quiet'] == 0.0
    assert scores[0]['brier_quiet_climatology'] == pytest.approx(2 / 9)
    assert np.isnan(scores[1]['brier_ratio'])  # always quiet: climatology is perfect too
    band = ps.band_sharpness(actual - 0.3, actual + 0.3, actual, actual, 0.9)
    assert band['coverage_per_step'] == [1.0, 1.0] and band['narrowest_constant_width_deg'] == 0
    assert band['width_ratio_to_narrowest_constant'] == math.inf


def _coverage_under_drifting_volatility(tracking, ticks=6000, p=3, seed=5, margin=0.0):
    """Band coverage per step when the error scale wanders (volatility clusters, a growing sea)."""
    rng = np.random.default_rng(seed)
    log_scale = np.zeros(ticks)
    for k in range(1, ticks):  # AR(1) log-volatility plus a slow build-up: not exchangeable
        log_scale[k] = 0.995 * log_scale[k - 1] + 0.1 * rng.standard_normal()
    truth = np.exp(log_scale + np.linspace(0.0, 1.5, ticks)) * rng.standard_normal(ticks)
    errors = HorizonErrors(p=p, size=200, warmup=100, tracking=tracking, level=0.9,
                           margin=margin)
    forecast, bands = np.zeros(p), {}
    for tick in range(ticks):
        errors.observe(tick, truth[tick])
        errors.issue(tick, forecast)
        band = errors.band(forecast, 0.9)
        if band is not None:
            bands[tick] = band
    hits = [[band[0][j] <= truth[tick + 1 + j] <= band[1][j] for j in range(p)]
            for tick, band in bands.items() if tick + p < ticks]
    return np.mean(hits, axis=0), errors


def test_tracked_tails_keep_the_level_where_the_windows_errors_drift():
    """Adaptive conformal (issue 33): the plain window under-covers a building sea; tracked not."""
    plain, _ = _coverage_under_drifting_volatility(0.0)
    tracked, errors = _coverage_under_drifting_volatility(0.01)
    assert plain.mean() < 0.89  # the 200 newest errors lag a sea that builds
    assert np.all(np.abs(tracked - 0.9) <= 0.01), tracked
    assert np.abs(tracked - 0.9).max() < np.abs(plain - 0.9).max()
    assert np.all((errors.tails >= 0) & (errors.tails <= 0.5))


def _tracked_coverage(truth, margin, p=2, floor=0.0, seen=None, scale_power=0.0, covered=None):
    """Return the tracked band's coverage per step on the roll ``truth`` (forecast 0)."""
    errors = HorizonErrors(p=p, size=200, warmup=100, tracking=0.01, level=0.9, margin=margin,
                           floor=floor, scale_power=scale_power)
    hits, pending = np.zeros(p), {}
    for tick, value in enumerate(truth):
        errors.observe(tick, value)
        band = pending.pop(tick - p, None)
        if band is not None:
            held = (band[0] <= truth[tick - p + 1:tick + 1]) & (truth[tick - p + 1:tick + 1]
                                                                <= band[1])
            hits += held
            if covered is not None:  # each served forecast's issue tick and steps held
                covered.append((tick - p, held.mean()))
        errors.issue(tick, np.zeros(p))
        band = errors.band(np.zeros(p), 0.9)
        if band is not None:
            pending[tick] = band
            if seen is not None:  # each band's mean width and the lowest tail so far
                seen.append(((band[1] - band[0]).mean(), errors.tails.min()))
    served = len(truth) - p - (errors.warmup + p)
    return hits / served, errors


def test_each_steps_tails_move_when_its_truth_comes_once():
    """Step j's tails move j ticks after the issue (not p), once per forecast and step."""
    errors = HorizonErrors(p=3, size=10, warmup=1, tracking=0.01, level=0.9)
    for tick in range(5):  # errors of 0; the band serves from tick 3 on (one vector matured)
        errors.observe(tick, 0.0)
        errors.issue(tick, np.zeros(3))
    start, target = errors.tails.copy(), errors.target
    errors.observe(5, 1.0)  # above the band: step 1 of tick 4's, step 2 of tick 3's forecast
    expected = start.copy()
    expected[:, :2] += 0.01 * target
    expected[1, :2] -= 0.01
    np.testing.assert_allclose(errors.tails, expected)  # step 3's (tick 2's) had no band
    errors.observe(5, 1.0)  # the same tick served again: its truth counts once
    np.testing.assert_allclose(errors.tails, expected)
    errors.issue(5, np.zeros(3))
    errors.observe(6, 0.0)  # held by each band due (ticks 5, 4, 3): each tail rises
    np.testing.assert_allclose(errors.tails, expected + 0.01 * target)


def test_the_margin_aims_the_tails_above_the_level():
    """interval_margin (issue 33): the tails aim at level + margin, from the start and restarts."""
    errors = HorizonErrors(p=2, size=50, warmup=10, tracking=0.02, level=0.9, margin=0.01)
    assert errors.target == pytest.approx(0.045) and np.allclose(errors.tails, 0.045)
    errors.set_level(0.8)
    assert np.allclose(errors.tails, 0.095)
    assert HorizonErrors(p=2, size=5, warmup=1, level=0.99, margin=0.02).target == 0.0
    with pytest.raises(ValueError):
        HorizonErrors(p=2, size=5, warmup=1, margin=-0.01)
    # exchangeable errors: over 20,000 forecasts the long-run bound puts each tail's misses
    # within 0.0026 of its target, so the band covers 0.91 with the margin and 0.90 without
    truth = np.random.default_rng(3).standard_normal(20000)
    plain, _ = _tracked_coverage(truth, 0.0)
    aimed, _ = _tracked_coverage(truth, 0.01)
    assert np.all(np.abs(plain - 0.90) <= 0.006), plain
    assert np.all(np.abs(aimed - 0.91) <= 0.006), aimed


def _bursty_roll(n=20000, seed=8, bursts=False):
    """Return a narrow-band roll (10-tick period) with 40 bursts of 5x the sea, 5-15 s each."""
    rng = np.random.default_rng(seed)
    resonance = 2.0 * 0.97 * np.cos(2.0 * np.pi / 10.0)
    roll = scipy.signal.lfilter([1.0], [1.0, -resonance, 0.97 ** 2], rng.standard_normal(n))
    scale = np.ones(n)
    for start in rng.choice(n - 100, 40, replace=False):
        scale[start:start + rng.integers(50, 150)] = 5.0
    roll = scale * roll / roll.std()
    return (roll, scale > 1.0) if bursts else roll


def test_the_margin_makes_up_for_misses_beyond_the_kept_errors():
    """A roll whose errors come in runs: a tail held at 0 loses misses; the margin restores."""
    truth = _bursty_roll()
    plain, _ = _tracked_coverage(truth, 0.0, p=5)
    aimed, _ = _tracked_coverage(truth, 0.01, p=5)
    assert plain.mean() < 0.896  # a run of misses drives a tail past its clip at 0
    assert aimed.mean() > plain.mean() + 0.005
    assert abs(aimed.mean() - 0.9) < abs(plain.mean() - 0.9)


def test_the_floor_keeps_a_burst_from_driving_the_band_to_the_kept_errors_extremes():
    """interval_tail_floor (issue 33): no tail below floor x target; a narrower band for it."""
    truth = _bursty_roll()
    free, floored = [], []
    _tracked_coverage(truth, 0.0075, p=5, seen=free)
    covered, errors = _tracked_coverage(truth, 0.0075, p=5, floor=0.1, seen=floored)
    assert errors.floor == 0.1 and errors.target == pytest.approx(0.04625)
    assert min(t for _, t in free) == 0.0  # a burst drove a tail to the kept errors' extreme
    assert min(t for _, t in floored) >= 0.1 * errors.target - 1e-12
    assert np.mean([w for w, _ in floored]) < 0.98 * np.mean([w for w, _ in free])
    assert abs(covered.mean() - 0.9) < 0.01, covered
    with pytest.raises(ValueError, match='floor 1.0 must be in'):
        HorizonErrors(p=2, size=5, warmup=1, floor=1.0)


def test_errors_scaled_by_the_rolls_level_widen_the_band_in_the_bursts_and_narrow_it_between():
    """interval_scale_power (issue 33): the band follows the roll's level, at its coverage."""
    truth, burst = _bursty_roll(bursts=True)
    raw, scaled, raw_held, scaled_held = [], [], [], []
    plain, _ = _tracked_coverage(truth, 0.005, p=5, floor=0.1, seen=raw, covered=raw_held)
    covered, errors = _tracked_coverage(truth, 0.005, p=5, floor=0.1, seen=scaled,
                                        scale_power=0.5, covered=scaled_held)
    assert errors.scale_power == 0.5 and errors.mean_level > 0
    # a forecast issued in a burst (all 5 steps ahead inside it): covered more often when scaled
    inside = [i for i, (tick, _) in enumerate(scaled_held) if burst[tick + 1:tick + 6].all()]
    assert len(inside) > 2000
    assert (np.mean([scaled_held[i][1] for i in inside])
            > np.mean([raw_held[i][1] for i in inside]) + 0.02)
    # between the bursts (no step of its horizon or of the 5 before it in one): as often
    # covered and narrower; narrower on the whole (0.85x here), at the same mean coverage
    between = [i for i, (tick, _) in enumerate(scaled_held) if not burst[tick - 5:tick + 6].any()]
    assert abs(np.mean([scaled_held[i][1] for i in between])
               - np.mean([raw_held[i][1] for i in between])) < 0.005
    widths = np.array([w for w, _ in scaled]) / np.array([w for w, _ in raw])
    assert np.median(widths[between]) < 0.95
    assert np.mean([w for w, _ in scaled]) < 0.9 * np.mean([w for w, _ in raw])
    assert abs(covered.mean() - 0.9) < 0.01 and abs(plain.mean() - 0.9) < 0.01, (covered, plain)
    # a roll of exactly zero divides by the floor, not by zero; a power above 2 is refused
    calm, _ = _tracked_coverage(np.zeros(400), 0.005, scale_power=0.5)
    assert np.all(np.isfinite(calm))
    with pytest.raises(ValueError, match='scale_power 2.5 must be in'):
        HorizonErrors(p=2, size=5, warmup=1, scale_power=2.5)


def test_tracking_off_is_the_plain_band_and_a_new_level_starts_the_tails_again():
    rng = np.random.default_rng(1)
    truth = rng.standard_normal(400)
    plain = HorizonErrors(p=2, size=50, warmup=10)
    tracked = HorizonErrors(p=2, size=50, warmup=10, tracking=0.02, level=0.9)
    for tick, value in enumerate(truth):
        for errors in (plain, tracked):
            errors.observe(tick, value)
            errors.issue(tick, np.zeros(2))
    # another level than the tracked one: the window's plain conformal band
    for lower, upper in zip(plain.band(np.zeros(2), 0.8), tracked.band(np.zeros(2), 0.8)):
        np.testing.assert_allclose(lower, upper)
    assert not np.allclose(tracked.tails, 0.05)  # it moved off the start
    tracked.set_level(0.8)
    assert np.allclose(tracked.tails, 0.1)
    tracked.reset()
    assert np.allclose(tracked.tails, 0.1) and not tracked.banded.any()
    with pytest.raises(ValueError):
        HorizonErrors(p=2, size=5, warmup=1, tracking=1.5)
