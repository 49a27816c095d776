"""
``evaluate change``: the forecaster through a sea that changes, beside the steady run.

A short turn (60 s, at 6 deg/s from 20 s) and the steady run of the new heading, the in-situ
RLS experts alone (no model: fast); the command prints the RMSE from 20 s after the change ends
beside the steady run's and a node's started when the change ended, the coverage and the
settling times, and writes them as JSON; a bag without a change ends with one line.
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
    # the same forecaster on the steady run from the change's end on, from the tick it
    # forecasts (the RLS experts warmed up again) to the end; its ratio on those ticks
    started = result['started_at_end']
    assert 0 < started['forecasts'] < result['steady']['forecasts'] and started['rmse_deg'] > 0
    assert result['started_at_end_ratio'] > 0 and result['started_at_end_ratio'] != 1.0
    assert 'a node started on the new sea when the change ended' in printed
    assert result['band_restarts'] >= 0 and 'band restarts' in printed
    assert result['experts'] == ['rls', 'rls_long', 'rls_refit', 'rls_long_refit']
    assert result['refits'] >= 0 and "the learners' copies" in printed
    assert result['refit_s'] is None or result['refits'] >= 1
    assert result['same_waves'] and result['steady']['roll_std_deg'] > 0  # a turn: same waves
    assert 'roll std on the span' in printed and 'another wave train' not in printed
    with pytest.raises(UserError, match='no sea change'):
        change_score.score_change(tmp_path / 'steady', tmp_path / 'steady', [],
                                  evaluate.Settings(rls_expert=True))


def test_a_ramp_of_tp_is_scored_beside_its_sea_from_the_start(tmp_path, capsys):
    """A ramp of Tp: the steady run of the new sea is another wave train, the report says so."""
    ramp = ('--heading', 120, '--change-at', 10, '--change-hs', 0.12, '--change-tp', 1.8,
            '--ramp', 10, '--duration', 120)  # scored from 40 s: the rougher sea's roll decays
    simulate_in_process(tmp_path, *COMMON, *ramp, '--name', 'ease')
    simulate_in_process(tmp_path, *COMMON, *ramp, '--change-from-start', '--name', 'from_start')
    simulate_in_process(tmp_path, *COMMON, '--heading', 120, '--hs', 0.12, '--tp', 1.8,
                        '--duration', 120, '--name', 'steady')
    simulate_in_process(tmp_path, *COMMON, '--heading', 120, '--hs', 0.12, '--tp', 1.8,
                        '--name', 'short')
    settings = evaluate.Settings(rls_expert=True)
    same = change_score.score_change(tmp_path / 'ease', tmp_path / 'from_start', [], settings)
    other = change_score.score_change(tmp_path / 'ease', tmp_path / 'steady', [], settings)
    assert same['same_waves'] and not other['same_waves']
    assert 'another wave train' in '\n'.join(change_score.report(other))
    # the same waves on the span: the roll matches the changed run's, the other run's does not
    changed_std = same['changed']['roll_std_deg']
    assert same['steady']['roll_std_deg'] == pytest.approx(changed_std, rel=0.05)
    with pytest.raises(UserError, match='no sea change'):  # the reference is not a change
        change_score.score_change(tmp_path / 'from_start', tmp_path / 'ease', [], settings)
    with pytest.raises(UserError, match="ends 60 s in, before the changed run's"):
        change_score.score_change(tmp_path / 'ease', tmp_path / 'short', [], settings)
    with pytest.raises(UserError, match="not a run of the changed run's sea"):
        change_score.score_change(tmp_path / 'ease', tmp_path / 'ease', [], settings)
