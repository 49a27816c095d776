"""
Batch-1 inference of a model artifact on the node's hot path.

The model file stays the TorchScript artifact of the contract. At start-up it is also exported,
in memory, to ONNX and run by ONNX Runtime on one thread: the same graph and weights, about three
times faster than the TorchScript interpreter at batch 1 (the LSTM's twenty steps dominate; see
docs/benchmarks.md). The ONNX session is used only if it reproduces the TorchScript output on
probe windows within ``PARITY_RAD``; otherwise, or with ``runtime='torchscript'``, the
TorchScript module runs.
"""

import io
import warnings

import numpy as np
import torch

PARITY_RAD = 1e-5  # largest |ONNX Runtime - TorchScript| accepted on the probe windows
RUNTIMES = ('auto', 'onnxruntime', 'torchscript')


class TorchScriptRunner:
    """Run the scripted module without autograd."""

    name = 'torchscript'

    def __init__(self, module):
        self.module = module

    def __call__(self, window):
        """Forecast ``[p]`` rad from one window ``[1, d, C]`` (float32 numpy array)."""
        with torch.no_grad():  # not inference_mode: safe after an ONNX export of the module
            return self.module(torch.from_numpy(window))[0].numpy()


class OnnxRuntimeRunner:
    """Run the module's ONNX export in an ONNX Runtime session on one thread."""

    name = 'onnxruntime'

    def __init__(self, module, meta):
        import onnxruntime
        probe = torch.zeros(1, meta['d'], len(meta['channels']))
        graph = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # the exporter's notes on LSTM batch sizes
            torch.onnx.export(module, (probe,), graph, dynamo=False, input_names=['window'],
                              output_names=['roll'],
                              dynamic_axes={'window': {0: 'batch'}, 'roll': {0: 'batch'}})
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        self.session = onnxruntime.InferenceSession(
            graph.getvalue(), options, providers=['CPUExecutionProvider'])

    def __call__(self, window):
        """Forecast ``[p]`` rad from one window ``[1, d, C]`` (float32 numpy array)."""
        return self.session.run(None, {'window': window})[0][0]


def parity_error(runner, module, meta, seed=0):
    """Largest |runner - TorchScript| [rad] over random windows spanning the training range."""
    rng = np.random.default_rng(seed)
    norm = meta.get('normalisation', {})
    low = np.array([norm.get('input_min', {}).get(c, -0.5) for c in meta['channels']])
    span = np.array([norm.get('input_range', {}).get(c, 1.0) for c in meta['channels']])
    reference = TorchScriptRunner(module)
    error = 0.0
    for _ in range(8):
        window = (low + span * rng.random((1, meta['d'], len(meta['channels'])))).astype(
            np.float32)
        error = max(error, float(np.max(np.abs(runner(window) - reference(window)))))
    return error


def make_runner(module, meta, runtime='auto'):
    """
    Return ``(runner, note)``: the fastest runtime that reproduces the TorchScript output.

    ``auto`` tries ONNX Runtime and falls back to TorchScript (the note says why);
    ``onnxruntime`` raises RuntimeError instead of falling back.
    """
    if runtime not in RUNTIMES:
        raise ValueError(f'runtime {runtime!r} is not one of {RUNTIMES}')
    if runtime == 'torchscript':
        return TorchScriptRunner(module), 'TorchScript (as requested)'
    try:
        runner = OnnxRuntimeRunner(module, meta)
        error = parity_error(runner, module, meta)
    except Exception as exc:  # an operator ONNX cannot express, or no onnxruntime
        if runtime == 'onnxruntime':
            raise RuntimeError(f'ONNX Runtime unavailable for this model: {exc}') from None
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return TorchScriptRunner(module), f'TorchScript (ONNX export failed: {first})'
    if error > PARITY_RAD:
        if runtime == 'onnxruntime':
            raise RuntimeError(f'ONNX Runtime differs from TorchScript by {error:.2e} rad')
        return TorchScriptRunner(module), f'TorchScript (ONNX Runtime off by {error:.1e} rad)'
    return runner, f'ONNX Runtime (parity with TorchScript {error:.1e} rad)'
