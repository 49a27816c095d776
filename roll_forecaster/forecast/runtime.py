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
        probe = torch.zeros(1, meta['d'], len(meta['channels']))
        graph = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')  # the exporter's notes on LSTM batch sizes
            torch.onnx.export(module, (probe,), graph, dynamo=False, input_names=['window'],
                              output_names=['roll'],
                              dynamic_axes={'window': {0: 'batch'}, 'roll': {0: 'batch'}})
        self.graph = graph.getvalue()  # kept for ``FusedOnnxRunner``
        self.session = _session(self.graph)

    def __call__(self, window):
        """Forecast ``[p]`` rad from one window ``[1, d, C]`` (float32 numpy array)."""
        return self.session.run(None, {'window': window})[0][0]


def _session(graph_bytes):
    import onnxruntime
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    return onnxruntime.InferenceSession(graph_bytes, options, providers=['CPUExecutionProvider'])


class FusedOnnxRunner:
    """
    Several models' ONNX exports as one graph in one ONNX Runtime session, on one window.

    The adaptive forecaster runs every expert at every tick: one ``run`` instead of one per
    model saves the per-call overhead (about 60 of 380 µs for the four shipped experts here).
    ``parts`` are (OnnxRuntimeRunner, rows, columns): each model's input is the rows (a slice
    of the look-back) and columns (channel indices) of the shared window [1, d, C], cut inside
    the graph (rows None: the whole window). The outputs equal the models' own sessions'
    (test_runtime.py).
    """

    name = 'onnxruntime (one session)'

    def __init__(self, parts):
        import onnx
        from onnx import compose, helper, numpy_helper, TensorProto
        nodes, initializers, outputs = [], [], []
        for i, (runner, rows, columns) in enumerate(parts):
            model = compose.add_prefix(onnx.load_from_string(runner.graph), prefix=f'e{i}_')
            source = model.graph.input[0].name  # now a tensor the cut below computes
            if rows is None:
                nodes.append(helper.make_node('Identity', ['window'], [source]))
            else:
                initializers += [
                    numpy_helper.from_array(np.array([rows.start]), f'e{i}_cut_start'),
                    numpy_helper.from_array(np.array([rows.stop]), f'e{i}_cut_stop'),
                    numpy_helper.from_array(np.array([1]), f'e{i}_cut_axis'),
                    numpy_helper.from_array(np.array(columns, dtype=np.int64), f'e{i}_columns')]
                nodes += [helper.make_node('Slice', ['window', f'e{i}_cut_start', f'e{i}_cut_stop',
                                                     f'e{i}_cut_axis'], [f'e{i}_rows']),
                          helper.make_node('Gather', [f'e{i}_rows', f'e{i}_columns'], [source],
                                           axis=2)]
            nodes += list(model.graph.node)
            initializers += list(model.graph.initializer)
            outputs += list(model.graph.output)
        window = helper.make_tensor_value_info('window', TensorProto.FLOAT, ['batch', None, None])
        first = onnx.load_from_string(parts[0][0].graph)
        graph = helper.make_graph(nodes, 'experts', [window], outputs, initializers)
        fused = helper.make_model(graph, opset_imports=first.opset_import,
                                  ir_version=first.ir_version)
        onnx.checker.check_model(fused)
        self.session = _session(fused.SerializeToString())

    def __call__(self, window):
        """Return each model's forecast [p] rad of one window [1, d, C] (a list)."""
        return [out[0] for out in self.session.run(None, {'window': window})]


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
