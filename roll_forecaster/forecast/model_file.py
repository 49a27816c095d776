"""
The model file read without torch: its metadata, its ONNX graph and its probe windows.

A model artifact is one TorchScript archive (a zip file, ``artifact.save``). Beside the scripted
module it holds, as extra files, ``meta.json`` (the contract's model metadata), ``model.onnx``
(the same module exported to ONNX) and ``probes.json`` (windows and the TorchScript outputs on
them, with which ONNX Runtime proves at load time that it runs the same model). This module reads
them with ``zipfile`` and ``json`` only, so the node and ``evaluate bag`` never import torch for
a file that has them. ``check_meta`` is the one rule of what a usable model says about itself.
"""

import json
import zipfile

from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError

META_NAME = 'meta.json'
ONNX_NAME = 'model.onnx'
PROBES_NAME = 'probes.json'
FORMAT = 'roll_forecaster/1'
REQUIRED_KEYS = ('format', 'arch', 'd', 'p', 'dt', 'channels')
MAX_EXTRA_BYTES = 64 << 20  # a model file's ONNX graph is about 1 MB; refuse a zip bomb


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
