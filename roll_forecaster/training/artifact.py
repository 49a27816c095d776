"""
The model artifact: one TorchScript file with its metadata (``meta.json``) inside the archive.

The scripted module takes raw SI inputs ``[batch, d, channels]`` (float32) and returns roll
``[batch, p]`` in radians; normalisation lives inside it. Files are loaded with ``torch.jit.load``
only: a user-supplied file is never unpickled.

``save`` also writes the module's ONNX export (``model.onnx``) and probe windows with that
graph's outputs (``probes.json``) into the archive, so that a process without torch can run the
model in ONNX Runtime and check that it is the same graph (``model_file``, ``runtime``). By
default (``compact``) the export's large dense layers hold 8-bit weights
(``model_file.compact_graph``: the experts' 2304x100 layer, a quarter of the bytes a call reads)
when that graph stays within ``COMPACT_TOLERANCE_RAD`` of TorchScript on the probe windows;
``probes.json`` then holds its ONNX Runtime outputs, TorchScript's beside them
(``torchscript_outputs``) and their largest difference. Otherwise, or with ``compact=False``, it
holds the plain export and TorchScript's outputs.
"""

import io
import json
import warnings
import zipfile

import numpy as np
from roll_forecaster import __version__
from roll_forecaster.cli import UserError
from roll_forecaster.forecast import model_file
from roll_forecaster.forecast.model_file import (  # noqa: F401 (the artifact's public names)
    ArtifactError, check_meta, FORMAT, META_NAME, ONNX_NAME, parse_meta, PROBES_NAME)
from roll_forecaster.training.models import make_model, ScaledForecaster
import torch

PROBE_WINDOWS = 8  # windows stored with their graph's outputs (ONNX parity at load time)
# rad: the 8-bit graph is stored only if no probe forecast moves more than this from TorchScript
# (the shipped experts: at most 1.1e-4 rad, their RMSE on the shipped bags within 0.03 %)
COMPACT_TOLERANCE_RAD = 1e-3


def export_onnx(module, meta):
    """Return the ONNX graph (bytes) of a scripted or eager forecaster, batch axis dynamic."""
    probe = torch.zeros(1, meta['d'], len(meta['channels']))
    graph = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')  # the exporter's notes on LSTM batch sizes
        torch.onnx.export(module, (probe,), graph, dynamo=False, input_names=['window'],
                          output_names=['roll'],
                          dynamic_axes={'window': {0: 'batch'}, 'roll': {0: 'batch'}})
    return graph.getvalue()


def probe_windows(meta, count=PROBE_WINDOWS, seed=0):
    """Return ``count`` float32 windows [count, d, C] spread over the training range."""
    rng = np.random.default_rng(seed)
    norm = meta.get('normalisation', {})
    low = np.array([norm.get('input_min', {}).get(c, -0.5) for c in meta['channels']])
    span = np.array([norm.get('input_range', {}).get(c, 1.0) for c in meta['channels']])
    return (low + span * rng.random((count, meta['d'], len(meta['channels'])))).astype(
        np.float32)


def _extra_files(scripted, meta, compact=True):
    """
    Return the archive's extra files: metadata, ONNX graph, probes with that graph's outputs.

    A module ONNX cannot express gets no ``model.onnx`` (its users run it through torch).
    """
    extra = {META_NAME: json.dumps(meta, indent=1)}
    try:
        graph = export_onnx(scripted, meta)
    except Exception:  # an operator ONNX cannot express: the TorchScript module only
        return extra
    windows = probe_windows(meta)
    with torch.no_grad():
        outputs = scripted(torch.from_numpy(windows)).numpy()
    probes = {'windows': windows.tolist(), 'outputs': outputs.tolist(),
              'source': 'TorchScript outputs of this archive on windows in the training range'}
    if compact:
        graph, probes = _compacted(graph, windows, outputs, probes)
    return dict(extra, **{ONNX_NAME: graph, PROBES_NAME: json.dumps(probes)})


def _compacted(graph, windows, outputs, probes):
    """Return (graph, probes) with 8-bit dense layers if that stays within the tolerance."""
    small, layers = model_file.compact_graph(graph)
    if not layers:
        return graph, probes
    try:
        got = model_file.session(small).run(None, {'window': windows})[0]
    except Exception:  # an ONNX Runtime without MatMulNBits: the plain export
        return graph, probes
    error = float(np.max(np.abs(got.astype(np.float64) - outputs)))
    if not error <= COMPACT_TOLERANCE_RAD:
        return graph, probes
    return small, dict(
        probes, outputs=got.tolist(), torchscript_outputs=outputs.tolist(),
        torchscript_error_rad=error,
        graph=f'{layers} dense layer(s) with 8-bit weights (MatMulNBits)',
        source='ONNX Runtime outputs of this graph on windows in the training range '
               "(torchscript_outputs: the archive's TorchScript module on the same windows)")


def save(module, meta, path, compact=True):
    """
    Script ``module`` and write it with ``meta`` (plus format and version) to ``path``.

    ``compact``: store the ONNX graph with 8-bit dense layers when it is within
    ``COMPACT_TOLERANCE_RAD`` of TorchScript (the module docstring).
    """
    meta = dict(meta, format=FORMAT, package_version=__version__)
    check_meta(meta)
    scripted = torch.jit.script(module.eval())
    scripted.save(str(path), _extra_files=_extra_files(scripted, meta, compact))
    load(path)  # a file that does not load back is never left behind silently
    return meta


def resave(scripted, meta, path, compact=True):
    """Write an already scripted ``module`` with new ``meta`` (an added calibration, say)."""
    check_meta(meta)
    scripted.save(str(path), _extra_files=_extra_files(scripted, meta, compact))
    load(path)
    return meta


def load(path):
    """Load ``(scripted_module, meta)``; ArtifactError with one clear reason if unusable."""
    path = str(path)
    try:
        with open(path, 'rb'):
            pass
        if not zipfile.is_zipfile(path):
            raise ArtifactError(f'{path}: not a TorchScript archive (not a zip file)')
        extra = {META_NAME: ''}
        module = torch.jit.load(path, map_location='cpu', _extra_files=extra)
    except ArtifactError:
        raise
    except OSError as error:
        raise ArtifactError(f'{path}: cannot read model file ({error.strerror})') from None
    except RuntimeError as error:
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else 'unknown error'
        raise ArtifactError(f'{path}: not a loadable TorchScript model ({first_line})') from None
    if not extra[META_NAME]:
        raise ArtifactError(
            f'{path}: TorchScript file has no {META_NAME} (not a roll_forecaster model)')
    meta = parse_meta(path, extra[META_NAME])
    module.eval()
    probe = torch.zeros(1, meta['d'], len(meta['channels']))
    try:
        with torch.no_grad():
            out = module(probe)
    except RuntimeError as error:
        raise ArtifactError(
            f"{path}: module does not accept [1, d={meta['d']}, channels={len(meta['channels'])}] "
            f'input as its metadata says ({str(error).strip().splitlines()[0]})') from None
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != (1, meta['p']):
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ArtifactError(
            f"{path}: module output {shape} is not [1, p={meta['p']}] as its metadata says")
    return module, meta


CHECKPOINT_KEYS = ('meta', 'state_dict')
# Per-heading d = p = 20 models shipped beside the all-heading default, by relative wave
# direction in degrees (180 head seas, 90 beam seas from port).
PER_HEADING_MODELS = {150.0: 'convlstmpnet_d20_p20_h150.pt', 120.0: 'convlstmpnet_d20_p20_h120.pt',
                      90.0: 'convlstmpnet_d20_p20_h090.pt'}


def model_for_heading(heading_deg):
    """
    Select the per-heading model file for a known relative wave direction (degrees).

    The nearest trained heading wins. The models were trained on waves from port (0-180 deg);
    waves from starboard swap the side gauges and the sign of roll, so they are refused. Set
    the node's ``model_path`` to the result (the file name under ``models/``).
    """
    heading = float(heading_deg)
    if not 0.0 <= heading <= 180.0:
        raise UserError(f'heading {heading_deg} deg is outside 0-180 (waves from port), '
                        'the range the per-heading models were trained for')
    return PER_HEADING_MODELS[min(PER_HEADING_MODELS, key=lambda h: abs(h - heading))]


def save_checkpoint(module, meta, path):
    """Save the eager ScaledForecaster weights with their metadata."""
    torch.save({'meta': meta, 'state_dict': module.state_dict()}, str(path))


def load_checkpoint(path):
    """Rebuild ``(ScaledForecaster, meta)`` from a checkpoint; UserError if it is not one."""
    try:
        checkpoint = torch.load(str(path), map_location='cpu', weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # torch raises many kinds for a foreign file
        raise UserError(f'{path}: not a roll_forecaster checkpoint ({error})') from None
    if not isinstance(checkpoint, dict) or any(k not in checkpoint for k in CHECKPOINT_KEYS):
        raise UserError(f'{path}: not a roll_forecaster checkpoint (needs {CHECKPOINT_KEYS})')
    meta = checkpoint['meta']
    try:
        channels, d, p = len(meta['channels']), meta['d'], meta['p']
        net = make_model(meta['arch'], channels, d, p, **meta['hyperparameters'])
    except (KeyError, TypeError, ValueError) as error:
        raise UserError(f'{path}: checkpoint metadata is unusable ({error})') from None
    module = ScaledForecaster(net, torch.zeros(channels), torch.ones(channels), 0.0, 1.0)
    try:
        module.load_state_dict(checkpoint['state_dict'])
    except RuntimeError as error:
        first_line = str(error).strip().splitlines()[0]
        raise UserError(f'{path}: weights do not fit the metadata ({first_line})') from None
    return module.eval(), meta
