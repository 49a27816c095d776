"""
Batch-1 inference of a model file on the node's hot path, without torch.

A model file (``artifact.save``) holds, beside the TorchScript module, the module's ONNX graph
and probe windows with that graph's outputs on them (``model_file``): TorchScript's own for the
plain export, or, for a graph whose large dense layers hold 8-bit weights
(``model_file.compact_graph``, what ``save`` writes when it stays within
``artifact.COMPACT_TOLERANCE_RAD`` of TorchScript), its ONNX Runtime outputs beside
TorchScript's. ``load`` runs that graph in an ONNX Runtime session on one thread and accepts it
only if it reproduces the stored outputs within ``PARITY_RAD``: the same graph, checked at every
load, so the node and every offline reader run the same numbers, and no torch in the process
(torch alone is 2.9 s and 224 MB to import here; ONNX Runtime about 3 times faster than the
TorchScript interpreter at batch 1, docs/benchmarks.md).

The one way to torch is ``torch_fallback``, imported inside ``_through_torch`` only when a file
has no ONNX graph (written before the graph was stored, or a module ONNX cannot express), when
ONNX Runtime does not reproduce its probes, or with ``runtime='torchscript'``; the ``Model``'s
``warning`` is then the one line to log. That import is the one ``ignore_imports`` entry of the
``torch-free-node`` contract in setup.cfg (declared there rather than hidden behind importlib, so
the import graph and the other contracts still see the edge); test_runtime.py checks in a fresh
interpreter that importing this module, and the node, leaves torch out of ``sys.modules``.

``FusedOnnxRunner`` composes several graphs into one session with the ONNX protobuf classes
alone (``onnx_proto``): the ``onnx`` package's own import takes 2.5 s here (ml_dtypes), longer
than everything else the node loads.
"""

import dataclasses
import math

import numpy as np
from roll_forecaster.forecast import model_file

PARITY_RAD = 1e-5  # largest |ONNX Runtime - stored outputs| accepted on the probe windows
RUNTIMES = ('auto', 'onnxruntime', 'torchscript')


@dataclasses.dataclass
class Model:
    """A model file ready to run: ``runner(window [1, d, C]) -> [p]``, ``runner.batch``."""

    path: str
    meta: dict
    runner: object
    note: str  # what runs and how it was checked (the node's ready line, /diagnostics)
    warning: str = None  # one line to log when the file was run through torch, and why


class OnnxRuntimeRunner:
    """Run an ONNX graph (bytes; input ``window``, output ``roll``) on one thread."""

    name = 'onnxruntime'

    def __init__(self, graph):
        self.graph = graph  # kept for ``FusedOnnxRunner``
        self.session = session(graph)

    def __call__(self, window):
        """Forecast ``[p]`` rad from one window ``[1, d, C]`` (float32 numpy array)."""
        return self.session.run(None, {'window': window})[0][0]

    def batch(self, windows):
        """Forecast ``[n, p]`` rad from windows ``[n, d, C]``."""
        return self.session.run(None, {'window': np.asarray(windows, dtype=np.float32)})[0]


session = model_file.session  # one thread, warnings off (the reader and the writer share it)


def probe_error(runner, probes):
    """Largest |runner - stored TorchScript output| [rad] over the probe windows."""
    expected = np.asarray(probes['outputs'], dtype=np.float64)
    got = np.asarray(runner.batch(np.asarray(probes['windows'], dtype=np.float32)))
    if got.shape != expected.shape:
        raise ValueError(f"output {got.shape} is not the probes' {expected.shape}")
    return float(np.max(np.abs(got - expected)))


def load(path, runtime='auto'):
    """
    Load a model file into the fastest runtime that reproduces its TorchScript outputs.

    ``auto``: ONNX Runtime on the file's graph, checked on its probes; else through torch
    (``warning`` says why). ``onnxruntime``: RuntimeError instead of a fallback;
    ``torchscript``: the TorchScript module. ArtifactError (a UserError) if the file is unusable.
    """
    if runtime not in RUNTIMES:
        raise ValueError(f'runtime {runtime!r} is not one of {RUNTIMES}')
    path = str(path)
    meta, graph, probes = model_file.read(path)
    if runtime == 'torchscript':
        return _through_torch(path, runtime)
    if graph is None:
        return _through_torch(path, runtime, f'{path}: no ONNX graph in the file (written '
                              'before model files held one): loaded through torch')
    try:
        runner = OnnxRuntimeRunner(graph)
        error = probe_error(runner, probes)
    except Exception as exc:  # an ONNX graph this ONNX Runtime cannot run
        failure = f'ONNX Runtime cannot run its ONNX graph ({_first_line(exc)})'
    else:
        if error <= PARITY_RAD:
            return Model(path, meta, runner, f'ONNX Runtime ({_stored(probes, error)})')
        failure = f'ONNX Runtime differs from its stored outputs by {error:.2e} rad'
    if runtime == 'onnxruntime':
        raise RuntimeError(failure)
    return _through_torch(path, 'torchscript', f'{path}: {failure}: run through torch')


def _through_torch(path, runtime, warning=None):
    """
    Load ``path`` with torch: TorchScript, or ONNX Runtime on an in-memory export that matches.

    The only import of torch on the node's path (see the module docstring).
    """
    from roll_forecaster.training import torch_fallback
    module, meta = torch_fallback.load(path)
    torchscript = torch_fallback.TorchScriptRunner(module)
    if runtime == 'torchscript':
        return Model(path, meta, torchscript,
                     'TorchScript' if warning else 'TorchScript (as requested)', warning)
    try:
        runner = OnnxRuntimeRunner(torch_fallback.export_onnx(module, meta))
        error = probe_error(runner, torch_fallback.probes(torchscript, meta))
    except Exception as exc:  # an operator ONNX cannot express, or no onnxruntime
        if runtime == 'onnxruntime':
            raise RuntimeError(f'ONNX Runtime unavailable for this model: {exc}') from None
        return Model(path, meta, torchscript,
                     f'TorchScript (ONNX export failed: {_first_line(exc)})', warning)
    if error > PARITY_RAD:
        if runtime == 'onnxruntime':
            raise RuntimeError(f'ONNX Runtime differs from TorchScript by {error:.2e} rad')
        return Model(path, meta, torchscript,
                     f'TorchScript (ONNX Runtime off by {error:.1e} rad)', warning)
    return Model(path, meta, runner,
                 f'ONNX Runtime (in-memory export, parity with TorchScript {error:.1e} rad)',
                 warning)


def _stored(probes, error):
    """Say what the stored outputs are that ONNX Runtime reproduced within ``error`` rad."""
    if 'torchscript_outputs' not in probes:  # the plain export: TorchScript's own outputs
        return f'the stored TorchScript outputs within {error:.1e} rad'
    return (f"{probes.get('graph', 'a compacted graph')}: the stored outputs of this graph "
            f"within {error:.1e} rad, {probes.get('torchscript_error_rad', math.nan):.1e} rad "
            'from TorchScript')


def _first_line(exc):
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


onnx_proto = model_file.onnx_proto  # ONNX's protobuf classes without importing ``onnx``


def _prefixed(model, prefix):
    """Rename every tensor and node of ``model``'s graph (in place) to start with ``prefix``."""
    graph = model.graph
    for node in graph.node:
        if any(a.HasField('g') or a.graphs for a in node.attribute):
            raise ValueError(f'node {node.name} holds a subgraph (not composed here)')
        node.name = prefix + node.name
        for names in (node.input, node.output):
            names[:] = [prefix + n if n else n for n in names]
    for items in (graph.initializer, graph.input, graph.output, graph.value_info):
        for item in items:
            item.name = prefix + item.name
    return graph


class FusedOnnxRunner:
    """
    Several models' ONNX graphs as one graph in one ONNX Runtime session, on one window.

    The adaptive forecaster runs every expert at every tick: one ``run`` instead of one per
    model saves the per-call overhead (about 60 of 380 µs for the four shipped experts here).
    ``parts`` are (OnnxRuntimeRunner, rows, columns): each model's input is the rows (a slice
    of the look-back) and columns (channel indices) of the shared window [1, d, C], cut inside
    the graph (rows None: the whole window). The outputs equal the models' own sessions'
    (test_runtime.py); ONNX Runtime checks the composed graph when it builds the session.
    ``window_shape`` (the node's [1, d, C]) fixes the input's shape, so ONNX Runtime folds what
    the graphs compute from the batch size (the LSTMs' zero initial states: 20 of 104 nodes
    for the four shipped experts) and plans the session for that shape.
    """

    name = 'onnxruntime (one session)'

    def __init__(self, parts, window_shape=None):
        pb = onnx_proto()
        models = [pb.ModelProto.FromString(runner.graph) for runner, _, _ in parts]
        opsets = {}  # domain -> version: one version per domain (8-bit graphs add com.microsoft)
        for model in models:
            for opset in model.opset_import:
                if opsets.setdefault(opset.domain, opset.version) != opset.version:
                    raise ValueError(f'the graphs use {opset.domain or "ai.onnx"} opsets '
                                     f'{opsets[opset.domain]} and {opset.version}')
        nodes, initializers, outputs = [], [], []

        def ints(name, values):
            return pb.TensorProto(name=name, data_type=pb.TensorProto.INT64, dims=[len(values)],
                                  int64_data=[int(v) for v in values])
        for i, ((_, rows, columns), model) in enumerate(zip(parts, models)):
            graph = _prefixed(model, f'e{i}_')
            source = graph.input[0].name  # now a tensor the cut below computes
            if rows is None:
                nodes.append(pb.NodeProto(op_type='Identity', input=['window'], output=[source],
                                          name=f'e{i}_window'))
            else:
                initializers += [ints(f'e{i}_cut_start', [rows.start]),
                                 ints(f'e{i}_cut_stop', [rows.stop]),
                                 ints(f'e{i}_cut_axis', [1]), ints(f'e{i}_columns', columns)]
                axis = pb.AttributeProto(name='axis', type=pb.AttributeProto.INT, i=2)
                nodes += [pb.NodeProto(op_type='Slice', name=f'e{i}_cut', output=[f'e{i}_rows'],
                                       input=['window', f'e{i}_cut_start', f'e{i}_cut_stop',
                                              f'e{i}_cut_axis']),
                          pb.NodeProto(op_type='Gather', name=f'e{i}_gather', output=[source],
                                       input=[f'e{i}_rows', f'e{i}_columns'], attribute=[axis])]
            nodes += graph.node
            initializers += graph.initializer
            outputs += graph.output
        window = pb.ValueInfoProto(name='window')
        window.type.tensor_type.elem_type = pb.TensorProto.FLOAT
        for size in window_shape or ('batch', None, None):
            dim = window.type.tensor_type.shape.dim.add()
            if isinstance(size, str):
                dim.dim_param = size
            elif size is not None:
                dim.dim_value = int(size)
        fused = pb.ModelProto(ir_version=max(m.ir_version for m in models), opset_import=[
                                  pb.OperatorSetIdProto(domain=k, version=v)
                                  for k, v in opsets.items()],
                              producer_name='roll_forecaster', graph=pb.GraphProto(
                                  name='experts', node=nodes, initializer=initializers,
                                  input=[window], output=outputs))
        self.session = session(fused.SerializeToString())

    def __call__(self, window):
        """Return each model's forecast [p] rad of one window [1, d, C] (a list)."""
        return [out[0] for out in self.session.run(None, {'window': window})]
