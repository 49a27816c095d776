"""
``evaluate change``: the forecaster through a sea that changes, beside the steady run.

A short turn (60 s, at 6 deg/s from 20 s) and the steady run of the new heading, the in-situ
RLS experts alone (no model: fast); the command prints the RMSE from 20 s after the change ends
beside the steady run's, the coverage and the settling times, and writes them as JSON; a bag
without a change ends with one line.
"""

import json

import pytest
from roll_forecaster import evaluate
from roll_forecaster.cli import UserError
from roll_forecaster.evaluation import change_score
from simulated import simulate_in_process

COMMON = ('--duration', 60, '--noise', 'sea', '--seed', 11, '--quiet')


def test_evaluate_change_scores_the_span_after_the_change_and_the_settling(tmp_path, capsys):
    changed = simulate_in_process(tmp_path, *COMMON, '--heading', 90, '--change-at', 20,
                                  '--change-heading', 150, '--turn-rate', 6, '--name', 'turn')[0]
    simulate_in_process(tmp_path, *COMMON, '--heading', 150, '--name', 'steady')
    out = tmp_path / 'change.json'
    evaluate.main(['change', str(tmp_path / 'turn'), str(tmp_path / 'steady'), '--no-experts',
                   '--json', str(out)])
    printed = capsys.readouterr().out
    assert 'RMSE after the change' in printed and 'settling after the change ends' in printed
    result = json.loads(out.read_text())
    assert result['change'] == changed['change']
    assert result['score_from_s'] == pytest.approx(20 + 60 / 6 + change_score.AFTER)
    for run in ('changed', 'steady'):
        assert result[run]['forecasts'] > 50 and result[run]['rmse_deg'] > 0
        assert len(result[run]['coverage_per_step']) == 20
    assert result['ratio'] == pytest.approx(result['changed']['rmse_deg']
                                            / result['steady']['rmse_deg'])
    assert set(result['settling_s']) == {'mixture', 'weights', 'rls', 'band'}
    assert result['band_restarts'] >= 0 and 'band restarts' in printed
    assert result['experts'] == ['rls', 'rls_long', 'rls_stacked'][:len(result['experts'])]
    with pytest.raises(UserError, match='no sea change'):
        change_score.score_change(tmp_path / 'steady', tmp_path / 'steady', [],
                                  evaluate.Settings(rls_expert=True))
