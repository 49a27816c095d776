"""
The installed node on streams that look like hardware, replayed live (issue "real sensors").

``simulate`` writes what a vessel's sensors give: an IMU at 10.8 Hz with 8 % stamp jitter and
noise, a 5 Hz bow gauge (slower than the 10 Hz grid) or no gauge at all, two 1 s dropouts. The
node runs with its defaults (the shipped experts, which need all three gauges, are left out) or
with ``expert_models:=[]`` (a ship nobody trained a model for). Whatever it has, it forecasts
every window without a dropout from its first forecast on, equals its offline mirror
(``evaluate live``'s scoring) to 1e-5 rad, publishes intervals, and says in ``/diagnostics``
which inputs it chose, which experts it left out and that it was warming up.
"""
import dataclasses
import re
import subprocess
import sys

from conftest import matched
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from roll_forecaster.data.segments import segments_from_bag
from roll_forecaster.evaluation import scoring
from roll_forecaster.forecast.experts import check_intervals
from roll_forecaster.forecast.settings import Settings, SHIPPED_EXPERTS
from roll_forecaster.training import artifact
from test_node import collect, reliable, replay, REPO, start_node, stop, TIMEOUT, wait_for

EXPERTS = [str(REPO / 'models' / name) for name in SHIPPED_EXPERTS]
DEFAULTS = Settings(rls_expert=True, rls_stacked=True, rls_long=True)
HARDWARE = ('--duration', '90', '--noise', 'sea', '--noise-gyro-dps', '0.05', '--imu-rate',
            '10.8', '--jitter', '0.08', '--dropout', '40:1', '--dropout', '65:1')


def simulate(out, name, seed, *options):
    subprocess.run([sys.executable, '-m', 'roll_forecaster.simulate', '--heading', '120',
                    '--seed', str(seed), *HARDWARE, *options, '--out', str(out), '--name', name,
                    '--quiet'], check=True, cwd=REPO, timeout=300)
    return out / name


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp('sensors')
    return {'bow_5hz': simulate(out, 'bow_5hz', 9120, '--channels', 'roll,wave_bow',
                                '--gauge-rates', 'bow=5'),
            'imu_only': simulate(out, 'imu_only', 9121, '--imu-only')}


@pytest.fixture
def probe():
    from conftest import spinning_node
    with spinning_node('sensors_probe') as node:
        yield node


def run_live(install, probe, bag, tmp_path, *parameters):
    """Start the node, replay ``bag`` into it with --clock, record; return (score, diagnostics)."""
    diagnostics = collect(probe, DiagnosticArray, '/diagnostics')
    node = start_node(install, '-p', 'use_sim_time:=true', '-p', 'diagnostics_period:=0.5',
                      *parameters, *reliable('/imu', '/wave_height/bow', '/wave_height/port',
                                             '/wave_height/starboard'))
    wait_for(lambda: probe.count_publishers('/roll_forecast/trajectory') > 0
             and matched(probe, '/diagnostics'), node)
    record = tmp_path / 'live'
    replay(install, bag, '--clock', '--rate', '3', '--record', record, '--linger', '2',
           '--record-topics', 'roll_forecast/trajectory', 'roll_forecast/interval')
    wait_for(lambda: len(diagnostics) > 0, node)
    log = stop(node)
    return record, [s for array in diagnostics for s in array.status
                    if s.name.endswith(': model')], log


def check_live(record, bag, experts, settings):
    score = scoring.score_live_adaptive(record, bag, experts, settings)
    assert score['fraction_forecast'] >= 0.99, score  # of the offline mirror's forecasts
    assert score['fraction_of_clean_windows_forecast'] >= 0.99, score
    assert score['forecasts_outside_clean_windows'] == 0  # never across a dropout
    assert score['max_abs_diff_rad'] <= 1e-5
    assert score['intervals_recorded']
    return score


def test_default_node_on_an_imu_and_a_5_hz_gauge(colcon_install, runs, probe, tmp_path):
    record, model, log = run_live(colcon_install, probe, runs['bow_5hz'], tmp_path)
    score = check_live(record, runs['bow_5hz'], EXPERTS, dataclasses.replace(DEFAULTS))
    assert score['channels'] == ['roll', 'wave_bow']
    assert 'expert convlstmpnet_d20_p20 left out: needs wave_port, wave_starboard' in log
    values = {kv.key: kv.value for kv in model[-1].values}
    assert values['inputs_present'] == 'roll,wave_bow'
    assert values['experts'] == 'rls,rls_long,rls_refit,rls_long_refit'  # and their copies
    assert values['rls_refits'] == '0'  # a steady sea: never fitted
    assert values['experts_left_out'].count('needs wave_port, wave_starboard') == 4
    assert any(s.message.startswith('warming up: RLS ') for s in model)


def test_no_model_on_an_imu_only_ship(colcon_install, runs, probe, tmp_path):
    record, model, log = run_live(colcon_install, probe, runs['imu_only'], tmp_path,
                                  '-p', 'expert_models:=[]')
    score = check_live(record, runs['imu_only'], [], dataclasses.replace(DEFAULTS))
    assert score['channels'] == ['roll']
    rmse = score['rmse_deg_per_step']
    assert 'expert rls' in rmse and 'expert rls_long' in rmse
    coverage = np.array(score['coverage_per_step'])
    assert np.all(np.abs(coverage - 0.9) <= 0.1), coverage  # a short run: a loose check
    values = {kv.key: kv.value for kv in model[-1].values}
    assert values['arch'] == 'rls' and values['inputs_present'] == 'roll'
    assert re.match(r'the last \d+ whole-horizon errors, level=0.9, probabilities from the '
                    r'200 of forecasts most alike, tails tracked',
                    values['intervals']), values['intervals']


@pytest.mark.parametrize('value, message', [
    ("expert_models:=''", "expecting type 'STRING_ARRAY'"),
    ('expert_models:=[1,2]', "expecting type 'STRING_ARRAY'"),
    ('channels:=[wave_bow]', 'roll among them'),
    ('channels:=[]', 'roll among them'),
    ('lookback:=0', 'lookback 0 must be at least 1'),
])
def test_a_bad_list_or_value_is_one_line_and_exit_2(colcon_install, value, message):
    result = subprocess.run([str(colcon_install['lib'] / 'node'), '--ros-args', '-p', value],
                            env=colcon_install['env'], capture_output=True, text=True,
                            timeout=TIMEOUT)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr and 'Traceback' not in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


@pytest.fixture(scope='module')
def imu_model(runs, tmp_path_factory):
    """``train --bag`` on the IMU-only record: (the artifact, what train printed)."""
    out = tmp_path_factory.mktemp('imu_model') / 'imu.pt'
    result = subprocess.run(
        [sys.executable, '-m', 'roll_forecaster.train', '--bag', str(runs['imu_only']),
         '--channels', 'roll', '--arch', 'convlstmpnet', '--quick', '--out', str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return out, result.stdout


def test_train_on_an_imu_only_record_cuts_one_segment_per_real_dropout(runs, imu_model):
    """Two 1 s dropouts in a jittered 10.8 Hz IMU: three segments, not one per jitter."""
    (first, second, third) = segments_from_bag(runs['imu_only'], 0.1, ['roll'])
    assert 39.0 < first.time[-1] - first.time[0] < 40.0  # 0..40 s, then 41..65 s, 66..90 s
    assert 'all 3 series' in imu_model[1], imu_model[1]
    meta = artifact.load(imu_model[0])[1]
    assert check_intervals(meta['intervals'], meta['p']) is None  # every artifact has them


def test_the_node_publishes_the_intervals_of_a_model_train_wrote(
        colcon_install, runs, imu_model, probe, tmp_path):
    record, model, _ = run_live(colcon_install, probe, runs['imu_only'], tmp_path,
                                '-p', f'model_path:={imu_model[0]}')
    check_live(record, runs['imu_only'], [str(imu_model[0])], Settings())
    # The model's calibration gives the band until the forecasts' own errors do (12 s in).
    intervals = [{kv.key: kv.value for kv in m.values}['intervals'] for m in model]
    assert 'on train validation slice (' in intervals[0], intervals[0]
    assert re.match(r'the last \d+ whole-horizon errors, level=0.9', intervals[-1]), intervals[-1]
