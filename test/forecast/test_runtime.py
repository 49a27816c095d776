"""The model file's ONNX graph runs without torch, reproduces its stored outputs, falls back."""
import json
import subprocess
import sys
import zipfile

from conftest import PARITY_RAD
import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.forecast import model_file, runtime
from roll_forecaster.forecast.experts import ExpertSet, load_experts
from roll_forecaster.training import artifact, models
import torch

META = {'arch': 'convlstmpnet', 'd': 20, 'p': 20, 'dt': 0.1, 'channels': list(CHANNELS)}


def _net(channels, d, p, seed):
    torch.manual_seed(seed)
    net = models.make_model('convlstmpnet', len(channels), d, p).eval()
    return models.ScaledForecaster(net, [0.0] * len(channels), [1.0] * len(channels), 0.0, 1.0)


@pytest.fixture(scope='module')
def model_path(tmp_path_factory):
    """Write a file as ``train`` does: its dense layer in 8 bits (test_compact.py)."""
    path = tmp_path_factory.mktemp('models') / 'convlstmpnet.pt'
    artifact.save(_net(CHANNELS, 20, 20, 0), META, path)
    return str(path)


@pytest.fixture(scope='module')
def plain_path(tmp_path_factory):
    """Write the same model with the plain export (float32): TorchScript's outputs."""
    path = tmp_path_factory.mktemp('models') / 'plain.pt'
    artifact.save(_net(CHANNELS, 20, 20, 0), META, path, compact=False)
    return str(path)


def _old_file(module, meta, path):
    """Write a model file as before files held their ONNX graph: meta.json only."""
    torch.jit.script(module.eval()).save(
        str(path), _extra_files={'meta.json': json.dumps(dict(
            meta, format=model_file.FORMAT, package_version='0.0.9'))})
    return str(path)


def test_the_file_holds_its_onnx_graph_and_torchscript_probe_outputs(model_path, plain_path):
    module, _ = artifact.load(plain_path)
    meta, graph, probes = model_file.read(plain_path)
    assert graph and np.shape(probes['windows']) == (8, 20, 4)
    with torch.no_grad():
        expected = module(torch.tensor(probes['windows'], dtype=torch.float32)).numpy()
    np.testing.assert_allclose(np.float32(probes['outputs']), expected, rtol=0, atol=PARITY_RAD)
    # The 8-bit graph stores its own outputs, TorchScript's beside them, on the same windows.
    _, small, compact = model_file.read(model_path)
    assert len(small) < len(graph) / 2 and compact['windows'] == probes['windows']
    np.testing.assert_allclose(np.float32(compact['torchscript_outputs']), expected, rtol=0,
                               atol=PARITY_RAD)
    error = np.max(np.abs(np.float32(compact['outputs']) - expected))
    assert 0 < error <= artifact.COMPACT_TOLERANCE_RAD
    assert compact['torchscript_error_rad'] == pytest.approx(error, abs=1e-12)


def test_onnx_runtime_reproduces_torchscript_on_real_scale_windows(model_path, plain_path):
    compact = runtime.load(model_path, 'onnxruntime')
    assert '8-bit' in compact.note and 'stored outputs of this graph' in compact.note
    model = runtime.load(plain_path, 'onnxruntime')
    assert model.runner.name == 'onnxruntime' and 'stored TorchScript outputs' in model.note
    assert model.warning is None
    module, _ = artifact.load(plain_path)
    window = np.random.default_rng(3).normal(0, 0.1, (1, 20, 4)).astype(np.float32)
    with torch.no_grad():
        expected = module(torch.from_numpy(window))[0].numpy()
    np.testing.assert_allclose(model.runner(window), expected, atol=runtime.PARITY_RAD)
    assert model.runner(window).shape == (20,)
    np.testing.assert_allclose(compact.runner(window), expected,
                               atol=artifact.COMPACT_TOLERANCE_RAD)


def test_auto_prefers_onnx_runtime_and_torchscript_can_be_forced(model_path):
    assert runtime.load(model_path).runner.name == 'onnxruntime'
    forced = runtime.load(model_path, 'torchscript')
    assert forced.runner.name == 'torchscript' and forced.warning is None
    with pytest.raises(ValueError, match='not one of'):
        runtime.load(model_path, 'tensorrt')


def test_a_file_whose_onnx_misses_its_probes_runs_through_torch(model_path, tmp_path):
    """The probes are the contract: an ONNX graph that does not reproduce them is not used."""
    bad = tmp_path / 'bad.pt'
    with zipfile.ZipFile(model_path) as source, zipfile.ZipFile(bad, 'w') as target:
        for info in source.infolist():
            data = source.read(info)
            if info.filename.endswith('/extra/probes.json'):
                probes = json.loads(data)
                probes['outputs'][0][0] += 1e-3
                data = json.dumps(probes)
            target.writestr(info, data)
    model = runtime.load(bad)
    assert model.runner.name == 'torchscript'
    assert 'differs from its stored outputs by 1.00e-03 rad' in model.warning
    with pytest.raises(RuntimeError, match='differs'):
        runtime.load(bad, 'onnxruntime')


def test_an_older_file_without_onnx_still_loads_through_torch_with_one_warning(tmp_path):
    path = _old_file(_net(CHANNELS, 20, 20, 1), META, tmp_path / 'old.pt')
    assert model_file.read(path)[1] is None
    model = runtime.load(path)
    assert 'no ONNX graph in the file' in model.warning and 'through torch' in model.warning
    assert model.runner.name == 'onnxruntime' and 'in-memory export' in model.note
    module, _ = artifact.load(path)
    window = np.random.default_rng(4).normal(0, 0.1, (1, 20, 4)).astype(np.float32)
    with torch.no_grad():
        expected = module(torch.from_numpy(window))[0].numpy()
    np.testing.assert_allclose(model.runner(window), expected, atol=runtime.PARITY_RAD)


class NotExportable(torch.nn.Module):
    """A module ONNX cannot express (no ONNX operator for rfft)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.fft.rfft(x[:, :, 0], dim=1).abs()[:, :3].float()


FFT_META = {'arch': 'fft', 'd': 4, 'p': 3, 'dt': 0.1, 'channels': ['roll']}


def test_a_model_onnx_cannot_express_has_no_graph_and_runs_as_torchscript(tmp_path):
    path = tmp_path / 'fft.pt'
    artifact.save(NotExportable(), FFT_META, path)
    assert model_file.read(path)[1:] == (None, None)
    model = runtime.load(path)
    assert model.runner.name == 'torchscript' and 'ONNX export failed' in model.note
    assert 'no ONNX graph' in model.warning
    window = np.array([[[1.0], [0.0], [0.0], [0.0]]], dtype=np.float32)
    np.testing.assert_allclose(model.runner(window), [1.0, 1.0, 1.0], atol=1e-6)
    with pytest.raises(RuntimeError, match='unavailable'):
        runtime.load(path, 'onnxruntime')


def test_loading_a_model_file_and_the_node_module_import_no_torch(model_path):
    """
    A fresh interpreter: the node's modules, a file with ONNX loaded and run, no torch.

    An RLS update too, and still no scipy.linalg (its BLAS routines loaded alone, ``blas``):
    the same routines a later import of scipy.linalg.blas gives.
    """
    code = (
        'import sys\n'
        'import roll_forecaster.ros.node, roll_forecaster.ros.replay, roll_forecaster.ros.view\n'
        'from roll_forecaster.forecast import blas, online, runtime\n'
        f'model = runtime.load({model_path!r})\n'
        "rooms = sorted(m for m in sys.modules if m.split('.')[:2] in (\n"
        "    ['roll_forecaster', 'training'], ['roll_forecaster', 'evaluation']))\n"
        "assert not rooms, rooms  # the node's path loads the run time's room only\n"
        'import roll_forecaster.ros.rig\n'
        'import numpy as np\n'
        'model.runner(np.zeros((1, 20, 4), np.float32))\n'
        'assert model.warning is None, model.warning\n'
        'rls = online.RecursiveLeastSquares(3, 2)\n'
        'rls.update(np.ones(3), np.ones(2))\n'
        'assert rls.updates == 1 and np.isfinite(rls.weights).all()\n'
        "leaked = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx')\n"
        "                or m.startswith('scipy.linalg') and m != blas.MODULE)\n"
        'assert not leaked, leaked\n'
        'from scipy.linalg import blas as scipy_blas\n'
        'assert blas.routines() == (scipy_blas.dsymv, scipy_blas.dsyr)\n'
        'print("ok", model.note)\n')
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stdout.startswith('ok'), done.stderr[-2000:]


def test_one_session_runs_every_onnx_expert_as_its_own_session_does(tmp_path):
    """Experts of other look-backs and channel subsets, and one ONNX cannot take, in one set."""
    fft = tmp_path / 'fft.pt'
    artifact.save(NotExportable(), FFT_META, fft)

    def expert(name, channels, d, seed):
        path = tmp_path / f'{name}.pt'
        artifact.save(_net(channels, d, 3, seed), dict(
            META, d=d, p=3, channels=list(channels)), path)
        return str(path)
    paths = [expert('all', CHANNELS, 12, 0), str(fft),
             expert('short', ('roll', 'wave_port'), 8, 1), expert('other', CHANNELS, 12, 2)]
    experts, channels, d = load_experts(paths, 'auto')
    assert channels == CHANNELS and d == 12
    experts_set = ExpertSet(experts, (1, d, len(channels)))
    assert experts_set.fused_index == [0, 2, 3] and experts_set.alone == [1]
    assert '3 in one ONNX Runtime session' in experts_set.note
    rng = np.random.default_rng(5)
    out = np.zeros((4, 3))
    for _ in range(5):
        window = rng.normal(0, 0.3, (1, d, len(channels))).astype(np.float32)
        experts_set(window, out)
        for i, one in enumerate(experts):  # fused or alone: another call, float32 rounding
            np.testing.assert_allclose(out[i], one(window), rtol=0, atol=PARITY_RAD)
    assert isinstance(experts[0].runner, runtime.OnnxRuntimeRunner)
    assert experts[1].runner.name == 'torchscript' and experts[1].load_warning
