"""
Write the TorchScript artifact the node runs, from a training checkpoint or an existing artifact.

A checkpoint (``train --checkpoint``) holds the eager weights and the metadata; it is read with
``torch.load(weights_only=True)``, so it cannot execute code. Re-export loads an artifact with
``torch.jit.load`` only, checks it and writes it again (metadata refreshed, e.g. package version).
"""

import sys

from roll_forecaster import cli
from roll_forecaster.training import artifact
from roll_forecaster.training.artifact import load_checkpoint
import torch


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
