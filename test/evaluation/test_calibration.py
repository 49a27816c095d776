"""
``evaluate calibration``: the band's coverage and width per run, P(quiet) pooled over the runs.

Two short runs, the in-situ RLS experts alone (no model: fast), the settings given beside a
``--compare`` variant; the pooled table holds every run's forecasts at both limits; a variant
that names no setting, or a value the setting refuses, ends with one line. The pooled gaps'
chance spread: independent outcomes give the binomial standard error, outcomes that come in runs
(a horizon's worth of forecasts sharing one) a wider one, and the same forecasts the same spread.
"""

import json

import numpy as np
import pytest
from roll_forecaster import evaluate
from roll_forecaster.cli import UserError
from roll_forecaster.evaluation import calibration_score
from roll_forecaster.forecast.settings import Settings
from simulated import simulate_in_process

COMMON = ('--duration', 80, '--noise', 'sea', '--quiet')


def test_evaluate_calibration_scores_each_run_and_pools_the_probabilities(tmp_path, capsys):
    for heading, seed in ((90, 21), (150, 22)):
        simulate_in_process(tmp_path, *COMMON, '--heading', heading, '--seed', seed,
                            '--name', f'h{heading}')
    bags = [str(tmp_path / 'h90'), str(tmp_path / 'h150')]
    out = tmp_path / 'calibration.json'
    evaluate.main(['calibration', *bags, '--no-experts', '--label', 'after', '--compare',
                   'before:error_window=200,interval_tracking=0.0025', '--error-window', '400',
                   '--interval-warmup', '50', '--json', str(out)])
    printed = capsys.readouterr().out
    assert '| run | after | before |' in printed and 'runs meeting all three' in printed
    assert 'after: P(quiet horizon) pooled' in printed and 'before: P(quiet horizon)' in printed
    assert '| gap | chance spread |' in printed and 'its chance spread' in printed
    results = json.loads(out.read_text())['results']
    assert set(results) == {'after', 'before'}
    for label, result in results.items():
        runs = result['runs']
        assert [r['bag'] for r in runs] == bags
        for run in runs:
            assert len(run['coverage_per_step']) == 20 and run['width_ratio'] > 0
            assert run['coverage_mean'] == pytest.approx(np.mean(run['coverage_per_step']))
            assert 0 < run['coverage_mean_spread'] < 0.2
            assert run['limits_deg'] == pytest.approx([run['roll_std_deg'],
                                                       2 * run['roll_std_deg']])
        # Every scored forecast of every run, at both limits, sits in one pooled bin.
        rows = result['pooled']['reliability']
        assert sum(row[2] for row in rows) == 2 * sum(r['forecasts'] for r in runs)
        assert 0 < result['pooled']['brier_ratio'] < 1
        # Each bin held has a chance spread; blocks are two horizons of forecasts.
        spread = result['pooled']['spread']
        assert len(spread) == 10 and result['pooled']['block_forecasts'] == 40
        assert all(spread[round(row[0] * 10)] >= 0 for row in rows if row[2] > 40)
    # The variant changed what it named: the bands differ, the forecasts' count does not.
    assert [r['forecasts'] for r in results['after']['runs']] == [
        r['forecasts'] for r in results['before']['runs']]
    assert [r['width_ratio'] for r in results['after']['runs']] != [
        r['width_ratio'] for r in results['before']['runs']]


def test_a_variant_is_label_and_settings_by_name_and_a_bad_one_is_one_line():
    label, settings = calibration_score.parse_variant(
        'before: error_window=200, interval_tracking=0.0025, rls_long=false', Settings())
    assert label == 'before'
    assert (settings.error_window, settings.interval_tracking, settings.rls_long) == (
        200, 0.0025, False)
    assert settings.probability_window == Settings().probability_window
    _, settings = calibration_score.parse_variant('before:probability_match=0', Settings())
    assert settings.probability_match is False and Settings().probability_match is True
    for text, message in (('before', 'expected LABEL'), ('x:no_such=1', 'not NAME=VALUE'),
                          ('x:error_window=many', 'takes int values'),
                          ('x:interval_tracking=2', 'must be in')):
        with pytest.raises(UserError, match=message):
            calibration_score.parse_variant(text, Settings())


def test_the_offline_tools_take_the_nodes_probability_match(monkeypatch):
    from roll_forecaster import evaluate
    taken = []
    monkeypatch.setattr(evaluate, 'calibration_command',
                        lambda args: taken.append(evaluate.adaptive_setup(args)[1]))
    evaluate.main(['calibration', 'bag', '--no-experts'])
    evaluate.main(['calibration', 'bag', '--no-experts', '--no-probability-match'])
    assert [settings.probability_match for settings in taken] == [True, False]


def _calibrated_series(rng, runs, length, repeat):
    """Series of probabilities and outcomes drawn from them, each outcome held ``repeat`` times."""
    series = []
    for _ in range(runs):
        probability = np.repeat(rng.uniform(0.3, 0.4, length // repeat), repeat)
        outcome = np.repeat(rng.uniform(size=length // repeat), repeat) < probability
        series.append((probability, outcome))
    return series


def test_the_chance_spreads_grow_with_outcomes_that_come_in_runs():
    from roll_forecaster.evaluation import probability_score
    rng = np.random.default_rng(5)
    independent = _calibrated_series(rng, 4, 2000, 1)
    spread = probability_score.gap_spread(independent, block=40)
    binomial = np.sqrt(0.35 * 0.65 / 8000)
    assert spread[3] == pytest.approx(binomial, rel=0.25)
    assert np.isnan(spread[[0, 1, 2, 4, 9]]).all()  # no forecast there in any draw
    in_runs = _calibrated_series(rng, 4, 2000, 20)  # 20 forecasts share each outcome
    wide = probability_score.gap_spread(in_runs, block=40)[3]
    assert wide == pytest.approx(binomial * np.sqrt(20), rel=0.3)
    assert probability_score.gap_spread(in_runs, block=40)[3] == wide  # seeded
    # A run's mean coverage: held 90 % of the time independently, or in runs of 20 forecasts.
    hits = rng.uniform(size=4000) < 0.9
    assert probability_score.mean_spread(hits, 40) == pytest.approx(
        np.sqrt(0.09 / 4000), rel=0.25)
    assert probability_score.mean_spread(np.repeat(hits[:200], 20), 40) == pytest.approx(
        np.sqrt(0.09 / 200), rel=0.3)
