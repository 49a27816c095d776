"""
Write the TorchScript artifact the node runs, from a training checkpoint or an existing artifact.

A checkpoint (``train --checkpoint``) holds the eager weights and the metadata; it is read with
``torch.load(weights_only=True)``, so it cannot execute code. Re-export loads an artifact with
``torch.jit.load`` only, checks it and writes it again (metadata refreshed, e.g. package version).
"""

import sys

from roll_forecaster import artifact, cli
from roll_forecaster.models import make_model, ScaledForecaster
import torch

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
        raise cli.UserError(f'heading {heading_deg} deg is outside 0-180 (waves from port), '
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
        raise cli.UserError(f'{path}: not a roll_forecaster checkpoint ({error})') from None
    if not isinstance(checkpoint, dict) or any(k not in checkpoint for k in CHECKPOINT_KEYS):
        raise cli.UserError(f'{path}: not a roll_forecaster checkpoint (needs {CHECKPOINT_KEYS})')
    meta = checkpoint['meta']
    try:
        channels, d, p = len(meta['channels']), meta['d'], meta['p']
        net = make_model(meta['arch'], channels, d, p, **meta['hyperparameters'])
    except (KeyError, TypeError, ValueError) as error:
        raise cli.UserError(f'{path}: checkpoint metadata is unusable ({error})') from None
    module = ScaledForecaster(net, torch.zeros(channels), torch.ones(channels), 0.0, 1.0)
    try:
        module.load_state_dict(checkpoint['state_dict'])
    except RuntimeError as error:
        first_line = str(error).strip().splitlines()[0]
        raise cli.UserError(f'{path}: weights do not fit the metadata ({first_line})') from None
    return module.eval(), meta


def export_checkpoint(checkpoint_path, out_path):
    """Checkpoint -> TorchScript artifact; return the metadata written."""
    module, meta = load_checkpoint(checkpoint_path)
    return artifact.save(module, meta, out_path)


def reexport(model_path, out_path):
    """Artifact -> artifact, checked on the way; return the metadata written."""
    module, meta = artifact.load(model_path)
    meta = {key: value for key, value in meta.items() if key not in ('format', 'package_version')}
    return artifact.save(module, meta, out_path)


@cli.run_main
def main(argv=None):
    """Command line: ``export CHECKPOINT --out M.pt`` or ``export --model OLD.pt --out NEW.pt``."""
    parser = cli.parser('Write a roll_forecaster TorchScript model file (the node loads it).')
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument('checkpoint', nargs='?', help='checkpoint written by train --checkpoint')
    source.add_argument('--model', help='existing model file to check and re-export')
    parser.add_argument('--out', required=True, help='TorchScript model file to write')
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.model:
        meta = reexport(args.model, args.out)
    else:
        meta = export_checkpoint(args.checkpoint, args.out)
    print(f"wrote {args.out}: {meta['arch']} d={meta['d']} p={meta['p']} dt={meta['dt']} "
          f"channels={','.join(meta['channels'])}")


if __name__ == '__main__':
    sys.exit(main())
