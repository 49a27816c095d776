"""The fast runtime reproduces the TorchScript artifact, and falls back when it cannot."""
import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.forecast import artifact, models, runtime
from roll_forecaster.forecast.experts import ExpertSet, load_experts
import torch

MODEL = 'models/convlstmpnet_d20_p20.pt'


@pytest.fixture(scope='module')
def shipped():
    return artifact.load(MODEL)


def test_onnx_runtime_matches_torchscript_on_real_scale_windows(shipped):
    module, meta = shipped
    runner, note = runtime.make_runner(module, meta, 'onnxruntime')
    assert runner.name == 'onnxruntime' and 'parity' in note
    window = np.random.default_rng(3).normal(0, 0.1, (1, 20, 4)).astype(np.float32)
    with torch.inference_mode():
        expected = module(torch.from_numpy(window))[0].numpy()
    np.testing.assert_allclose(runner(window), expected, atol=runtime.PARITY_RAD)
    assert runner(window).shape == (meta['p'],)


def test_auto_prefers_onnx_runtime_and_torchscript_can_be_forced(shipped):
    module, meta = shipped
    assert runtime.make_runner(module, meta)[0].name == 'onnxruntime'
    assert runtime.make_runner(module, meta, 'torchscript')[0].name == 'torchscript'
    with pytest.raises(ValueError, match='not one of'):
        runtime.make_runner(module, meta, 'tensorrt')


class NotExportable(torch.nn.Module):
    """A module ONNX cannot express (no ONNX operator for rfft)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.fft.rfft(x[:, :, 0], dim=1).abs()[:, :3].float()


def test_a_model_onnx_cannot_express_falls_back_to_torchscript(tmp_path):
    path = tmp_path / 'fft.pt'
    artifact.save(NotExportable(), {'arch': 'fft', 'd': 4, 'p': 3, 'dt': 0.1,
                                    'channels': ['roll']}, path)
    module, meta = artifact.load(path)
    runner, note = runtime.make_runner(module, meta)
    assert runner.name == 'torchscript' and 'ONNX export failed' in note
    window = np.array([[[1.0], [0.0], [0.0], [0.0]]], dtype=np.float32)
    np.testing.assert_allclose(runner(window), [1.0, 1.0, 1.0], atol=1e-6)
    with pytest.raises(RuntimeError, match='unavailable'):
        runtime.make_runner(module, meta, 'onnxruntime')


def _expert(tmp_path, name, channels, d, seed):
    torch.manual_seed(seed)
    net = models.make_model('convlstmpnet', len(channels), d, 3).eval()
    scaled = models.ScaledForecaster(net, [0.0] * len(channels), [1.0] * len(channels), 0.0, 1.0)
    path = tmp_path / f'{name}.pt'
    artifact.save(scaled, {'arch': 'convlstmpnet', 'd': d, 'p': 3, 'dt': 0.1,
                           'channels': list(channels)}, path)
    return str(path)


def test_one_session_runs_every_onnx_expert_as_its_own_session_does(tmp_path):
    """Experts of other look-backs and channel subsets, and one ONNX cannot take, in one set."""
    fft = tmp_path / 'fft.pt'
    artifact.save(NotExportable(), {'arch': 'fft', 'd': 4, 'p': 3, 'dt': 0.1,
                                    'channels': ['roll']}, fft)
    paths = [_expert(tmp_path, 'all', CHANNELS, 12, 0), str(fft),
             _expert(tmp_path, 'short', ('roll', 'wave_port'), 8, 1),
             _expert(tmp_path, 'other', CHANNELS, 12, 2)]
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
        for i, expert in enumerate(experts):
            assert np.array_equal(out[i], expert(window).astype(np.float64))
    assert isinstance(experts[0].runner, runtime.OnnxRuntimeRunner)
    assert experts[1].runner.name == 'torchscript'
