"""The fast runtime reproduces the TorchScript artifact, and falls back when it cannot."""
import numpy as np
import pytest
from roll_forecaster.forecast import artifact, runtime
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
