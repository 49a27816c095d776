"""
The model artifact: one TorchScript file with its metadata (``meta.json``) inside the archive.

The scripted module takes raw SI inputs ``[batch, d, channels]`` (float32) and returns roll
``[batch, p]`` in radians; normalisation lives inside it. Files are loaded with ``torch.jit.load``
only: a user-supplied file is never unpickled.
"""

import json
import zipfile

from roll_forecaster import __version__, CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.forecast.models import make_model, ScaledForecaster
import torch

META_NAME = 'meta.json'
FORMAT = 'roll_forecaster/1'
REQUIRED_KEYS = ('format', 'arch', 'd', 'p', 'dt', 'channels')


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


def save(module, meta, path):
    """Script ``module`` and write it with ``meta`` (plus format and version) to ``path``."""
    meta = dict(meta, format=FORMAT, package_version=__version__)
    check_meta(meta)
    scripted = torch.jit.script(module.eval())
    scripted.save(str(path), _extra_files={META_NAME: json.dumps(meta, indent=1)})
    load(path)  # a file that does not load back is never left behind silently
    return meta


def resave(scripted, meta, path):
    """Write an already scripted ``module`` with new ``meta`` (e.g. an added calibration)."""
    check_meta(meta)
    scripted.save(str(path), _extra_files={META_NAME: json.dumps(meta, indent=1)})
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
    try:
        meta = json.loads(extra[META_NAME])
    except ValueError as error:
        raise ArtifactError(f'{path}: {META_NAME} is not valid JSON ({error})') from None
    if not isinstance(meta, dict):
        raise ArtifactError(f'{path}: {META_NAME} is not a JSON object')
    try:
        check_meta(meta)
    except ArtifactError as error:
        raise ArtifactError(f'{path}: {error}') from None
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
