"""
Every documented channel combination runs live past many diagnostics periods (issue 30).

The node with ``roll_rate`` among its channels died at its first ``/diagnostics`` period (no
topic for the channel). Here the installed node runs each combination the README documents
(the four contract inputs, with and without the gyro, with the shipped experts and RLS-only,
roll alone, roll and one gauge) on a simulated bag whose IMU carries a noisy gyro, replayed with
``--clock`` for 40 s of bag time while ``/diagnostics`` reports every 0.5 s of it: the node
lives through them all, reports each input it uses (``roll_rate`` as the IMU's angular velocity
on the IMU topic) and exits 0 on SIGINT. One run also starts the node in a hostile shell
(``OPENBLAS_NUM_THREADS=8``, ``OMP_NUM_THREADS=8``): its ``/diagnostics`` says every BLAS pool it
loaded runs one thread (``roll_forecaster.threads``), as every other run's does in the suite's
own environment, which sets no thread variable.
"""
import subprocess
import sys

from diagnostic_msgs.msg import DiagnosticArray
import pytest
from test_node import collect, reliable, REPO, start_node, stop, TIMEOUT, wait_for

GAUGES = ('wave_bow', 'wave_port', 'wave_starboard')
TOPIC = {'roll': '/imu', 'roll_rate': '/imu', **{g: f"/wave_height/{g[len('wave_'):]}"
                                                 for g in GAUGES}}
NO_MODEL = ('-p', 'expert_models:=[]')
# (name, node parameters, the inputs it must report, the experts it must run)
COMBINATIONS = [
    ('experts, four inputs', (), ('roll', *GAUGES), 'convlstmpnet'),
    ('experts, four inputs and the gyro',
     ('-p', "channels:=['roll', 'roll_rate', 'wave_bow', 'wave_port', 'wave_starboard']"),
     ('roll', 'roll_rate', *GAUGES), 'convlstmpnet'),
    ('experts, roll, bow gauge and the gyro',
     ('-p', "channels:=['roll', 'roll_rate', 'wave_bow']"), ('roll', 'roll_rate', 'wave_bow'),
     'rls'),
    ('RLS only, roll and the gyro', (*NO_MODEL, '-p', "channels:=['roll', 'roll_rate']"),
     ('roll', 'roll_rate'), 'rls'),
    ('RLS only, roll', (*NO_MODEL, '-p', "channels:=['roll']"), ('roll',), 'rls'),
]
HOSTILE = {'OPENBLAS_NUM_THREADS': '8', 'OMP_NUM_THREADS': '8', 'MKL_NUM_THREADS': '8'}


@pytest.fixture(scope='module')
def gyro_bag(tmp_path_factory):
    """40 s at 120 deg, sea noise and a noisy gyro: the IMU carries angular_velocity.x."""
    out = tmp_path_factory.mktemp('gyro')
    subprocess.run([sys.executable, '-m', 'roll_forecaster.simulate', '--heading', '120',
                    '--seed', '9130', '--duration', '40', '--noise', 'sea', '--noise-gyro-dps',
                    '0.05', '--out', str(out), '--name', 'gyro', '--quiet'],
                   check=True, cwd=REPO, timeout=300)
    return out / 'gyro'


@pytest.fixture
def probe():
    from conftest import spinning_node
    with spinning_node('channels_probe') as node:
        yield node


@pytest.mark.parametrize('name, parameters, inputs, expert',
                         COMBINATIONS, ids=[c[0] for c in COMBINATIONS])
def test_each_channel_combination_lives_through_the_diagnostics_periods(
        colcon_install, gyro_bag, probe, name, parameters, inputs, expert):
    hostile = name == 'RLS only, roll and the gyro'
    install = dict(colcon_install, env=dict(colcon_install['env'], **HOSTILE)) if hostile \
        else colcon_install
    diagnostics = collect(probe, DiagnosticArray, '/diagnostics')
    topics = sorted({TOPIC[c] for c in inputs})
    node = start_node(install, '-p', 'use_sim_time:=true', '-p', 'diagnostics_period:=0.5',
                      *parameters, *reliable(*topics))
    wait_for(lambda: probe.count_publishers('/roll_forecast/trajectory') > 0, node)
    played = subprocess.run(
        [str(install['lib'] / 'replay'), str(gyro_bag), '--clock', '--rate', '4', '--topics',
         *topics, '--wait-for-subscribers', '30'],
        env=install['env'], capture_output=True, text=True, timeout=TIMEOUT)
    assert played.returncode == 0, played.stderr
    wait_for(lambda: len(diagnostics) >= 20, node)  # 80 periods in the bag's 40 s
    assert node.poll() is None, node.communicate()  # alive after every period
    log = stop(node)
    assert 'Traceback' not in log, log
    statuses = [s for array in diagnostics for s in array.status]
    reported = {s.name.split(': input ')[1] for s in statuses if ': input ' in s.name}
    assert reported == set(inputs), (reported, log)
    topic = {s.name.split(': input ')[1]: {kv.key: kv.value for kv in s.values}['topic']
             for s in statuses if ': input ' in s.name}
    assert topic.get('roll_rate', topic['roll']) == topic['roll']  # the gyro: the IMU's topic
    model = [{kv.key: kv.value for kv in s.values} for s in statuses if s.name.endswith(': model')]
    assert set(model[-1]['inputs_present'].split(',')) == set(inputs), model[-1]
    assert set(model[-1]['channels'].split(',')) == set(inputs)
    assert expert in model[-1]['experts'], model[-1]
    assert int(model[-1]['forecasts_published']) > 100, model[-1]
    pools = model[-1]['blas_threads']
    assert 'openblas' in pools, pools  # numpy's and, once the learners exist, scipy's
    assert all(entry.rsplit(' ', 1)[1] == '1' for entry in pools.split(', ')), pools
