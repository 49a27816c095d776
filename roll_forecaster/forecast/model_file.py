"""
The model file read without torch: its metadata, its ONNX graph and its probe windows.

A model artifact is one TorchScript archive (a zip file, ``artifact.save``). Beside the scripted
module it holds, as extra files, ``meta.json`` (the contract's model metadata), ``model.onnx``
(the same module exported to ONNX, its large dense layers in 8 bits unless written without)
and ``probes.json`` (windows and that graph's outputs on them, TorchScript's for the plain
export, with which ONNX Runtime proves at load time that it runs the same graph). This module reads
them with ``zipfile`` and ``json`` only, so the node and ``evaluate bag`` never import torch for
a file that has them. ``check_meta`` is the one rule of what a usable model says about itself.

The graph's own tools live here too, torch-free, for ``runtime`` (which runs it) and
``artifact`` (which writes it): ``onnx_proto`` (ONNX's protobuf classes without the ``onnx``
package, whose import takes 2.5 s here), ``session`` (the one-thread ONNX Runtime session every
reader uses) and ``compact_graph`` (the large dense layers' weights in 8 bits; docs/benchmarks.md
has its figures: the four experts' call about 20 % faster, warm and after 100 ms idle, each
expert's RMSE on the shipped bags within 0.03 %).
"""

import collections
import importlib.util
import json
import pathlib
import sys
import zipfile

import numpy as np
from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError

META_NAME = 'meta.json'
ONNX_NAME = 'model.onnx'
PROBES_NAME = 'probes.json'
FORMAT = 'roll_forecaster/1'
REQUIRED_KEYS = ('format', 'arch', 'd', 'p', 'dt', 'channels')
MAX_EXTRA_BYTES = 64 << 20  # a model file's ONNX graph is about 1 MB; refuse a zip bomb
COMPACT_MIN_WEIGHTS = 1 << 14  # a dense layer with this many weights or more is kept in 8 bits
COMPACT_BLOCK = 32  # inputs per 8-bit block, each with its own float scale


class ArtifactError(UserError):
    """The file is not a usable roll_forecaster model."""


def check_meta(meta):
    """Raise ArtifactError unless ``meta`` describes a model this package can run."""
    missing = [key for key in REQUIRED_KEYS if key not in meta]
    if missing:
        raise ArtifactError(f'model metadata lacks {missing}')
    if meta['format'] != FORMAT:
        raise ArtifactError(f"model format {meta['format']!r} is not {FORMAT!r}")
    for key in ('d', 'p'):
        if not isinstance(meta[key], int) or meta[key] < 1:
            raise ArtifactError(f'model metadata {key}={meta[key]!r} is not a positive integer')
    if not isinstance(meta['dt'], (int, float)) or not meta['dt'] > 0:
        raise ArtifactError(f"model metadata dt={meta['dt']!r} is not a positive number")
    channels = meta['channels']
    if (not isinstance(channels, list) or not channels or len(set(channels)) != len(channels)
            or any(c not in CHANNELS for c in channels)):
        raise ArtifactError(f'model channels {channels!r} are not a subset of {list(CHANNELS)}')
    if channels != [c for c in CHANNELS if c in channels]:
        raise ArtifactError(
            f'model channels {channels!r} are not in the order {list(CHANNELS)}')


def _extra(archive, name):
    """Return the bytes of extra file ``name`` of a TorchScript archive, None if absent."""
    for info in archive.infolist():
        parts = info.filename.split('/')
        if len(parts) == 3 and parts[1:] == ['extra', name]:
            if info.file_size > MAX_EXTRA_BYTES:
                raise ArtifactError(f'{name} in the model file is {info.file_size} bytes')
            return archive.read(info)
    return None


def read(path):
    """
    Return ``(meta, onnx_bytes, probes)`` of a model file; the last two None if it lacks them.

    ``probes`` is ``{'windows': [n, d, C], 'outputs': [n, p]}`` (lists of floats). ArtifactError
    with one clear reason if the file is not a roll_forecaster model.
    """
    path = str(path)
    try:
        with open(path, 'rb') as stream:
            if not zipfile.is_zipfile(stream):
                raise ArtifactError(f'{path}: not a TorchScript archive (not a zip file)')
            with zipfile.ZipFile(stream) as archive:
                raw_meta = _extra(archive, META_NAME)
                graph = _extra(archive, ONNX_NAME)
                raw_probes = _extra(archive, PROBES_NAME)
                scripted = any(name.split('/')[1:2] == ['code'] for name in archive.namelist())
    except OSError as error:
        raise ArtifactError(f'{path}: cannot read model file ({error.strerror})') from None
    except (zipfile.BadZipFile, EOFError) as error:
        raise ArtifactError(f'{path}: not a TorchScript archive ({error})') from None
    if not raw_meta and not scripted:
        raise ArtifactError(f'{path}: not a loadable TorchScript model (a zip without its code)')
    if not raw_meta:
        raise ArtifactError(
            f'{path}: TorchScript file has no {META_NAME} (not a roll_forecaster model)')
    meta = parse_meta(path, raw_meta)
    probes = None
    if graph is not None and raw_probes is not None:
        try:
            probes = json.loads(raw_probes)
            shapes_ok = (len(probes['windows']) == len(probes['outputs']) > 0
                         and len(probes['windows'][0]) == meta['d']
                         and len(probes['windows'][0][0]) == len(meta['channels'])
                         and len(probes['outputs'][0]) == meta['p'])
        except (ValueError, KeyError, TypeError, IndexError):
            shapes_ok = False
        if not shapes_ok:
            raise ArtifactError(f'{path}: {PROBES_NAME} does not match the model metadata')
    return meta, (graph if probes is not None else None), probes


def parse_meta(path, raw):
    """Parse and check the ``meta.json`` text of the model file ``path``."""
    try:
        meta = json.loads(raw)
    except ValueError as error:
        raise ArtifactError(f'{path}: {META_NAME} is not valid JSON ({error})') from None
    if not isinstance(meta, dict):
        raise ArtifactError(f'{path}: {META_NAME} is not a JSON object')
    try:
        check_meta(meta)
    except ArtifactError as error:
        raise ArtifactError(f'{path}: {error}') from None
    return meta


def onnx_proto():
    """
    Return ``onnx.onnx_ml_pb2`` (the protobuf classes of ONNX) without importing ``onnx``.

    The module is loaded from the installed onnx package under its own name, so a later
    ``import onnx`` in the same process uses this very module.
    """
    name = 'onnx.onnx_ml_pb2'
    if name not in sys.modules:
        package = importlib.util.find_spec('onnx')  # finds, does not import, the package
        source = pathlib.Path(package.submodule_search_locations[0]) / 'onnx_ml_pb2.py'
        spec = importlib.util.spec_from_file_location(name, source)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def session(graph_bytes):
    """Open an ONNX Runtime CPU session of ``graph_bytes`` on one thread, warnings off."""
    import onnxruntime
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    return onnxruntime.InferenceSession(graph_bytes, options, providers=['CPUExecutionProvider'])


def _dense_weight(node, initializers, uses, min_weights):
    """Return the float weight [N, K] of a Gemm that is ``x @ W.T + b`` (nn.Linear), or None."""
    if node.op_type != 'Gemm' or node.domain or len(node.input) not in (2, 3):
        return None
    weight = initializers.get(node.input[1])
    attributes = {a.name: a for a in node.attribute}
    if (weight is None or uses[weight.name] != 1 or weight.data_type != 1  # FLOAT
            or len(weight.dims) != 2 or weight.dims[0] * weight.dims[1] < min_weights
            or attributes.get('transA') and attributes['transA'].i
            or 'transB' not in attributes or attributes['transB'].i != 1
            or any(k in attributes and attributes[k].f != 1.0 for k in ('alpha', 'beta'))):
        return None
    if len(node.input) == 3:
        bias = initializers.get(node.input[2])
        if bias is None or list(bias.dims) != [weight.dims[0]]:
            return None
    raw = (np.frombuffer(weight.raw_data, '<f4') if weight.raw_data
           else np.array(weight.float_data, np.float32))
    return raw.reshape(tuple(weight.dims))


def compact_graph(graph_bytes, min_weights=COMPACT_MIN_WEIGHTS, block=COMPACT_BLOCK):
    """
    Return ``(graph bytes, layers changed)``: the large dense layers' weights in 8 bits.

    Each Gemm that is an exported ``nn.Linear`` with at least ``min_weights`` weights becomes
    ONNX Runtime's ``MatMulNBits``: symmetric 8-bit weights per ``block`` inputs, a float scale
    each (a quarter of the bytes the call reads), and each window's activations quantised per
    block the same way (``accuracy_level`` 4: integer products, the same forecast in any batch).
    """
    pb = onnx_proto()
    model = pb.ModelProto.FromString(graph_bytes)
    graph = model.graph
    initializers = {i.name: i for i in graph.initializer}
    uses = collections.Counter(name for node in graph.node for name in node.input)
    nodes, dropped, added = [], set(), []
    for node in graph.node:
        weight = _dense_weight(node, initializers, uses, min_weights)
        if weight is None:
            nodes.append(node)
            continue
        n, k = weight.shape
        blocks = -(-k // block)
        padded = np.zeros((n, blocks * block), np.float32)
        padded[:, :k] = weight
        padded = padded.reshape(n, blocks, block)
        scales = np.abs(padded).max(axis=2) / np.float32(127)
        scales[scales == 0] = 1
        levels = np.clip(np.rint(padded / scales[..., None]), -127, 127) + 128  # zero point 128
        name = node.input[1]
        added += [pb.TensorProto(name=f'{name}_q8', data_type=pb.TensorProto.UINT8,
                                 dims=[n, blocks, block],
                                 raw_data=levels.astype(np.uint8).tobytes()),
                  pb.TensorProto(name=f'{name}_scales', data_type=pb.TensorProto.FLOAT,
                                 dims=[n * blocks], raw_data=scales.astype('<f4').tobytes())]
        dropped.add(name)
        inputs = [node.input[0], f'{name}_q8', f'{name}_scales']
        if len(node.input) == 3:
            inputs += ['', '', node.input[2]]  # no zero points, no group index; the bias

        def integer(key, value):
            return pb.AttributeProto(name=key, type=pb.AttributeProto.INT, i=int(value))
        nodes.append(pb.NodeProto(
            op_type='MatMulNBits', domain='com.microsoft', name=f'{node.name}_q8',
            input=inputs, output=list(node.output), attribute=[
                integer('K', k), integer('N', n), integer('bits', 8),
                integer('block_size', block), integer('accuracy_level', 4)]))
    if not dropped:
        return graph_bytes, 0
    del graph.node[:]
    graph.node.extend(nodes)
    kept = [i for i in graph.initializer if i.name not in dropped]
    del graph.initializer[:]
    graph.initializer.extend(kept + added)
    if not any(o.domain == 'com.microsoft' for o in model.opset_import):
        model.opset_import.add(domain='com.microsoft', version=1)
    return model.SerializeToString(), len(dropped)
