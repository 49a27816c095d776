"""
The installed node in its default, adaptive mode, replayed live: it equals the offline mirror.

The node runs the shipped experts and the two in-situ RLS experts (no model_path); ``evaluate
live``'s scoring drives the same ``LiveForecaster`` over the bag and must find every live
forecast, interval and expert weight the offline run makes, number for number.
"""
import json
import subprocess

from conftest import matched
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from roll_forecaster.evaluation import scoring
from roll_forecaster.forecast.settings import Settings, SHIPPED_EXPERTS
from std_msgs.msg import Float64MultiArray
from test_node import collect, make_bag, reliable, replay, REPO, start_node, stop, TIMEOUT
from test_node import wait_for

EXPERTS = [str(REPO / 'models' / name) for name in SHIPPED_EXPERTS]
# The node's defaults: both in-situ least-squares experts (rls_expert, rls_stacked).
NODE_DEFAULTS = Settings(rls_expert=True, rls_stacked=True, rls_long=True)
INPUTS = ('/imu', '/wave_height/bow', '/wave_height/port', '/wave_height/starboard')


@pytest.fixture(scope='module')
def voyage(tmp_path_factory):
    return make_bag(tmp_path_factory.mktemp('adaptive') / 'voyage', 40.0)


@pytest.fixture
def probe():
    from conftest import spinning_node
    with spinning_node('adaptive_probe') as node:
        yield node


def test_the_adaptive_node_equals_its_offline_mirror(colcon_install, voyage, probe, tmp_path):
    weights = collect(probe, Float64MultiArray, '/roll_forecast/expert_weights')
    diagnostics = collect(probe, DiagnosticArray, '/diagnostics')
    node = start_node(colcon_install, '-p', 'use_sim_time:=true', '-p',
                      'diagnostics_period:=0.5', *reliable(*INPUTS))
    wait_for(lambda: probe.count_publishers('/roll_forecast/expert_weights') > 0
             and matched(probe, '/roll_forecast/expert_weights', '/diagnostics'), node)
    record = tmp_path / 'live'
    replay(colcon_install, voyage, '--clock', '--rate', '2', '--record', record, '--linger',
           '2', '--record-topics', 'roll_forecast/trajectory', 'roll_forecast/interval',
           'roll_forecast/exceedance')
    forecaster, made = scoring.run_live_forecaster(voyage, EXPERTS, NODE_DEFAULTS)
    wait_for(lambda: len(weights) >= len(made) - 5, node)
    stop(node)

    score = scoring.score_live_adaptive(record, voyage, EXPERTS, NODE_DEFAULTS)
    assert score['fraction_forecast'] >= 0.99
    assert score['max_abs_diff_rad'] <= 1e-5
    assert score['intervals_recorded']
    # The probabilities, once the predictive distribution serves: one table per forecast from
    # then on, equal to the offline run's.
    tabled = [k for k in made if made[k][3] is not None]
    assert len(tabled) > 100 and len(tabled) - 5 <= score['exceedance_recorded'] <= len(tabled)
    assert score['exceedance_max_abs_diff'] <= 1e-9
    assert len(score['exceedance']) == len(NODE_DEFAULTS.roll_limits)
    rmse = score['rmse_deg_per_step']
    np.testing.assert_allclose(rmse['live (recorded from the node)'], rmse['mixture'], atol=1e-4)
    assert 'ARX (least squares on the first half)' in rmse and 'expert rls' in rmse
    assert 'expert rls_stacked' in rmse
    # The weights topic: one [N, p] array per forecast, rows summing to one; the last equals
    # the offline mixture's final weights.
    last = np.array(weights[-1].data).reshape(len(forecaster.names), forecaster.p)
    assert [d.label for d in weights[-1].layout.dim] == ['expert', 'horizon']
    np.testing.assert_allclose(last.sum(axis=0), 1.0, atol=1e-9)
    np.testing.assert_allclose(last, forecaster.expert_weights(), atol=1e-6)
    model = [s for array in diagnostics for s in array.status if s.name.endswith(': model')][-1]
    values = {kv.key: kv.value for kv in model.values}
    assert values['experts'].split(',') == forecaster.names
    assert len(values['expert_trailing_rmse_deg'].split(',')) == len(forecaster.names)
    assert 'one ONNX Runtime session' in values['runtime']
    learning = [float({kv.key: kv.value for kv in s.values}['learning_latency_max_ms'])
                for array in diagnostics for s in array.status if s.name.endswith(': model')]
    assert max(learning) > 0.0  # the learning after each publication ran, and was timed


def test_evaluate_bag_prints_the_mixture_beside_every_baseline(colcon_install, voyage, tmp_path):
    result = subprocess.run(
        [str(colcon_install['lib'] / 'evaluate'), 'bag', str(voyage), '--json',
         str(tmp_path / 's.json')], env=colcon_install['env'], capture_output=True, text=True,
        timeout=TIMEOUT * 3)
    assert result.returncode == 0, result.stderr
    for row in ('| mixture |', '| expert rls |', '| expert rls_stacked |',
                '| expert convlstmpnet_d20_p20_h090 |',
                '| ARX (least squares on the first half) |', '| persistence |',
                'interval coverage at level 0.9 per step'):
        assert row in result.stdout, result.stdout
    saved = json.loads((tmp_path / 's.json').read_text())
    assert len(saved['coverage_per_step']) == 20
