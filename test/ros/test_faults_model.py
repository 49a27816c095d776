"""
Unusable model files: the installed node exits at start-up with one line and exit code 2.

Each file is a real one of its kind (random bytes, a cut archive, a zip that is no TorchScript,
TorchScript without or with lying metadata); a model whose output is not finite is run and its
forecasts are withheld.
"""
import json
import subprocess
import zipfile

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.forecast import conformal
from roll_forecaster.training import artifact
import test_faults_node
from test_faults_node import collect, D, DT, P, start_node, stop, wait_for
from test_node import make_bag, replay, WindowLinear
import torch
from trajectory_msgs.msg import JointTrajectory

TIMEOUT = 60
rig = test_faults_node.rig  # the fault-injecting, answer-collecting node fixture
reap = test_faults_node.reap  # kills a node a failed test left running
META = {'arch': 'window-linear', 'd': D, 'p': P, 'dt': DT, 'channels': list(CHANNELS)}


class NotFinite(torch.nn.Module):
    """A model of the right shapes whose every forecast is NaN."""

    def forward(self, x):
        return torch.full([x.shape[0], 10], float('nan'))


def scripted_with_meta(path, meta, module=None):
    """Write TorchScript with ``meta`` as meta.json, bypassing the artifact's own checks."""
    scripted = torch.jit.script((module or WindowLinear(len(CHANNELS))).eval())
    extra = {} if meta is None else {artifact.META_NAME: json.dumps(meta)}
    scripted.save(str(path), _extra_files=extra)
    return path


def random_bytes(path):
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    return path


def cut_archive(path):
    whole = scripted_with_meta(path.with_suffix('.whole'), dict(META, format=artifact.FORMAT))
    path.write_bytes(whole.read_bytes()[:2000])
    return path


def zip_of_text(path):
    with zipfile.ZipFile(path, 'w') as archive:
        archive.writestr('model/data.pkl', 'not a pickle')
    return path


def roll_less(path):
    return artifact.save(WindowLinear(1), dict(META, channels=['wave_bow']), path) and path


MODELS = {
    'random bytes': (random_bytes, 'not a TorchScript archive'),
    'cut archive': (cut_archive, 'not a TorchScript archive'),
    'zip, not TorchScript': (zip_of_text, 'not a loadable TorchScript model'),
    'no metadata': (lambda p: scripted_with_meta(p, None), 'has no meta.json'),
    'metadata not JSON': (lambda p: _raw_meta(p, b'{d: 20'), 'not valid JSON'),
    'd inconsistent': (lambda p: scripted_with_meta(
        p, dict(META, d=12, format=artifact.FORMAT)), 'does not accept [1, d=12'),
    'p inconsistent': (lambda p: scripted_with_meta(
        p, dict(META, p=5, format=artifact.FORMAT)), 'is not [1, p=5]'),
    'wrong format': (lambda p: scripted_with_meta(p, dict(META, format='other/1')),
                     "is not 'roll_forecaster/1'"),
    'no roll channel': (roll_less, 'lack roll'),
    'intervals of the wrong length': (lambda p: scripted_with_meta(p, dict(
        META, format=artifact.FORMAT, intervals=conformal.to_meta(
            {0.9: [0.1] * (P - 1)}, 'none', 0.0, 100, 'test'))), 'not a calibration of 10 steps'),
}


def _raw_meta(path, data):
    torch.jit.script(WindowLinear(len(CHANNELS))).save(
        str(path), _extra_files={artifact.META_NAME: data})
    return path


def run_node(install, *ros_args):
    return subprocess.run([str(install['lib'] / 'node'), '--ros-args', *ros_args],
                          env=install['env'], capture_output=True, text=True, timeout=TIMEOUT)


def assert_one_line_exit(result, reason):
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and reason in lines[0] and lines[0].startswith('node: error: ')
    assert 'Traceback' not in result.stdout + result.stderr


@pytest.mark.parametrize('kind', sorted(MODELS))
def test_an_unusable_model_file_ends_the_node_with_one_line(colcon_install, tmp_path, kind):
    make, reason = MODELS[kind]
    path = make(tmp_path / 'model.pt')
    assert_one_line_exit(run_node(colcon_install, '-p', f'model_path:={path}'), reason)


@pytest.mark.parametrize('ros_args, reason', [
    (['-p', 'model_path:=/no/such/model.pt'], 'not a file'),
    (['-p', 'gauge_names:=[port, starboard]'], "needs gauge(s) ['bow']"),
    (['-p', 'gauge_names:=[bow, bow]'], 'must be distinct'),
    (['-p', 'interval_level:=0.8'], 'calibrated for levels'),
])
def test_a_model_the_inputs_or_parameters_cannot_serve_ends_the_node_with_one_line(
        colcon_install, tmp_path, ros_args, reason):
    intervals = conformal.to_meta({0.9: [0.1] * P}, 'none', 0.0, 100, 'test')
    path = artifact.save(WindowLinear(len(CHANNELS)), dict(META, intervals=intervals),
                         tmp_path / 'model.pt') and tmp_path / 'model.pt'
    result = run_node(colcon_install, '-p', f'model_path:={path}', *ros_args)
    assert_one_line_exit(result, reason)


def test_non_finite_forecasts_are_withheld_and_reported(colcon_install, tmp_path, rig):
    path = artifact.save(NotFinite(), META, tmp_path / 'nan.pt') and tmp_path / 'nan.pt'
    bag = make_bag(tmp_path / 'bag', 4.0)
    trajectories, subscription = collect(rig, JointTrajectory, '/roll_forecast/trajectory')
    diagnostics, diag_subscription = collect(rig, DiagnosticArray, '/diagnostics')
    node = start_node(colcon_install, path, '-p', 'diagnostics_period:=0.2')
    wait_for(lambda: rig.count_publishers('/roll_forecast/trajectory') > 0, node)
    replay(colcon_install, bag, '--rate', '4')

    def model_status():
        return next(s for s in diagnostics[-1].status if s.name.endswith('model'))
    wait_for(lambda: diagnostics and model_status().level == DiagnosticStatus.ERROR, node)
    stop(node)
    rig.destroy_subscription(subscription)
    rig.destroy_subscription(diag_subscription)
    assert not trajectories and 'non-finite forecasts withheld' in model_status().message
