"""
Train one configuration (model, channels, d, p, data, seed) and write its TorchScript artifact.

Data come from the simulator's grid arrays (``--data``) or from rosbag2 bags of a real ship
(``--bag``: bags, directories of bags, globs), placed on the model grid by the node's own grid
code; each contiguous bag segment is split chronologically like a simulated run.

One engine (``training.engine``) trains everything: it forms windows on the fly from a first
pass's cache, so memory stays flat in the data size, and runs PyTorch DDP when started by
``torchrun --nproc-per-node N -m roll_forecaster.train ...`` (docs/fleet.md). The artifact is
always the CPU TorchScript file the node loads, written by rank 0.

Every artifact carries a split-conformal interval calibration (meta ``intervals``, the format and
scale rule of ``intervals calibrate``) on the chronological validation slice that early stopping
uses (all its windows, or every k-th above ``recipe.CALIBRATION_WINDOWS``); under torchrun rank 0
gathers the ranks' residuals first, so it is the one-process rule on the same windows. A slice
too short for a level is still calibrated and marked (``small_calibration``). ``intervals
calibrate`` on separate runs replaces it.
"""

import json
import os
import pathlib
import sys
import time
import traceback

from roll_forecaster import CHANNELS, cli
from roll_forecaster.data import gaps
from roll_forecaster.data.dataset import load_series
from roll_forecaster.training import (distributed, engine, layout, recipe, sources, stream,
                                      train_summary, tsqr)
from roll_forecaster.training.artifact import save
from roll_forecaster.training.artifact import save_checkpoint
from roll_forecaster.training.models import ARCHS, hyperparameters_of, make_config
import torch
from tqdm import tqdm


def parse_channels(text):
    """Comma-separated channel names in CHANNELS order."""
    channels = [c.strip() for c in text.split(',') if c.strip()]
    unknown = [c for c in channels if c not in CHANNELS]
    if unknown or not channels:
        raise cli.UserError(f'channels {unknown or text!r} not among {list(CHANNELS)}')
    return [c for c in CHANNELS if c in channels]


def build_parser():
    """Build the command-line interface."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    source = parser.add_argument_group('data (one or both)')
    source.add_argument('--data', nargs='+', default=[],
                        help='grid-array .npz files (simulate), or globs of them')
    source.add_argument('--bag', nargs='+', default=[],
                        help='rosbag2 bags to train on: bags, directories holding bags (all '
                        "levels), globs ('fleet/ship_*', 'fleet/**')")
    parser.add_argument('--arch', choices=sorted(ARCHS), default='convlstmpnet_highway',
                        help='network; the default adds a linear highway that starts at the '
                        "validated ARX (convlstmpnet: the paper's own net)")
    parser.add_argument('--hyperparameters', default='{}',
                        help='JSON overrides of the paper\'s sizes, e.g. \'{"lstm_units": 32}\'')
    parser.add_argument('--channels', default=','.join(CHANNELS), help='input channel subset')
    parser.add_argument('-d', '--lookback', type=int, default=20, help='look-back steps d')
    parser.add_argument('-p', '--horizon', type=int, default=20, help='forecast steps p')
    parser.add_argument('--dt', type=float, help='grid step [s] (bags; default 0.1)')
    parser.add_argument('--gap-factor', type=float, default=gaps.GAP_FACTOR,
                        help="bags: a spacing above this many of a sensor's nominal sample "
                        'intervals is a dropout (the node parameter gap_factor)')
    parser.add_argument('--max-gap', type=float, default=gaps.DEFAULT_MAX_GAP,
                        help="bags: the gap rule's ceiling [s] (the node parameter "
                        'max_input_staleness)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--max-epochs', type=int, default=recipe.Protocol.max_epochs)
    parser.add_argument('--patience', type=int, default=recipe.Protocol.patience)
    parser.add_argument('--max-fit-windows', type=int, default=0,
                        help='per series, keep every k-th training window above this (0: all)')
    parser.add_argument('--balance', action='store_true',
                        help='weight each series by 1/var(roll) (one model for all headings)')
    parser.add_argument('--quick', action='store_true', help='3 epochs (tests)')
    parser.add_argument('--out', required=True, help='TorchScript model file to write')
    parser.add_argument('--checkpoint', help='also save the eager weights here (for export)')
    fleet_group = parser.add_argument_group('streaming and distributed training (docs/fleet.md)')
    fleet_group.add_argument('--device', choices=distributed.DEVICES, default='auto',
                             help='auto: CUDA if available, else CPU')
    fleet_group.add_argument('--batch-size', type=int, default=recipe.Protocol.batch_size,
                             help='windows per step per process (global batch: x world size)')
    fleet_group.add_argument('--lr-scaling', choices=engine.LR_SCALINGS, default='sqrt',
                             help='learning rate 1e-3 x sqrt (or x, or 1) of global batch / 50')
    fleet_group.add_argument('--workers', type=int, default=0,
                             help='DataLoader worker processes per process (0: in process)')
    fleet_group.add_argument('--shuffle-buffer', type=int, default=stream.SHUFFLE_BUFFER,
                             help='windows in the bounded shuffle buffer of each stream')
    fleet_group.add_argument('--cache', help="keep the first pass's grid cache here (reused "
                             'for unchanged bags; default: a temporary folder, removed)')
    fleet_group.add_argument('--threads', type=int, default=1,
                             help='torch threads per process')
    return parser


def main(argv=None):
    """
    Command line: see ``train --help``.

    A torchrun worker ends here, through ``distributed.leave``, whatever happened: the exit
    status is the tool's (0, 2 for a one-line error, 1 after a traceback, argparse's own).
    """
    if not distributed.launched_by_torchrun():
        return run(argv)
    code = 1
    try:
        code = run(argv)
    except SystemExit as error:  # argparse: --help, a bad option
        code = error.code if isinstance(error.code, int) else int(error.code is not None)
    except BaseException:  # printed; the worker ends with status 1
        traceback.print_exc()
    finally:
        distributed.leave(code)


@cli.run_main
def run(argv=None):
    """Parse the command line and train (one process, or this rank of a torchrun run)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.data and not args.bag:
        parser.error('give --data and/or --bag')
    if args.lookback < 1 or args.horizon < 1:
        raise cli.UserError('d and p must be positive')
    if args.batch_size < 1 or args.workers < 0 or args.threads < 1 or args.shuffle_buffer < 1:
        raise cli.UserError('--batch-size, --threads and --shuffle-buffer must be positive, '
                            '--workers >= 0')
    for path in filter(None, (args.out, args.checkpoint)):
        folder = pathlib.Path(path).resolve().parent
        try:  # before any training: an unwritable --out must not cost a run
            folder.mkdir(parents=True, exist_ok=True)
            if not os.access(folder, os.W_OK):
                raise OSError(f'{folder} is not writable')
        except OSError as error:
            raise cli.UserError(f'cannot write {path}: {error}') from None
    torch.set_num_threads(args.threads)
    try:
        config = make_config(args.arch, **json.loads(args.hyperparameters))
    except (ValueError, TypeError) as error:
        raise cli.UserError(f'bad --hyperparameters: {error}') from None
    hyperparameters = hyperparameters_of(config)
    channels = parse_channels(args.channels)
    context = distributed.start(args.device)
    try:
        return _train(context, args, channels, hyperparameters)
    except cli.UserError:
        if context.rank == 0:
            raise
        return 2  # rank 0 prints the one line
    finally:
        distributed.stop(context)


def _train(context, args, channels, hyperparameters):
    """Train on this rank through the one engine; rank 0 writes the artifact and reports."""
    started = time.perf_counter()
    data = sources.expand_data(args.data) if args.data else []
    bags = sources.expand_bags(args.bag) if args.bag else []
    found = [sources.Source(str(p), 'data', i) for i, p in enumerate(data)]
    found += [sources.Source(str(p), 'bag', len(found) + i) for i, p in enumerate(bags)]
    dt = args.dt
    if dt is None:
        dt = load_series(data[0]).dt if data else 0.1
    columns = layout.Layout(list(dict.fromkeys(['roll'] + channels)), channels, args.lookback,
                            args.horizon)
    protocol = recipe.Protocol(max_epochs=3 if args.quick else args.max_epochs,
                               patience=args.patience, balance=args.balance,
                               max_fit_windows=args.max_fit_windows)
    options = engine.Options(batch_size=args.batch_size, workers=args.workers,
                             lr_scaling=args.lr_scaling, shuffle_buffer=args.shuffle_buffer)
    cache, temporary = sources.make_cache_dir(context, args.cache)
    failed = True
    try:
        plan = engine.prepare(context, found, columns, protocol, dt, cache, args.workers,
                              args.max_gap, args.gap_factor)
        if args.dt is not None and abs(plan.dt - args.dt) > 1e-9:
            raise cli.UserError(f'data are on dt={plan.dt}, not --dt {args.dt}')
        rank0 = context.rank == 0
        with tqdm(total=protocol.max_epochs, desc=f'train {args.arch}', unit='epoch',
                  disable=not rank0 or None) as bar:
            def progress(epoch, loss):
                bar.update(1)
                bar.set_postfix(val_loss=f'{loss:.3g}')
            try:
                module, history = engine.fit(context, plan, args.arch, hyperparameters,
                                             args.seed, protocol, options, progress=progress)
            except ValueError as error:
                raise cli.UserError(str(error)) from None
        validation, by_label, pooled = engine.evaluate(context, plan, module,
                                                       tsqr.baseline_arx(plan))
        intervals = engine.validation_intervals(context, plan, module)  # None off rank 0
        failed = False
    finally:
        sources.remove_cache_dir(context, cache, temporary, failed)
    peaks = context.gather_objects(distributed.peak_rss_mb())
    if context.rank != 0:
        return 0
    history['timing'].update(peak_rss_mb_by_rank=peaks, evaluation_s=plan.timing['evaluation_s'],
                             total_s=time.perf_counter() - started)
    arguments = [str(p) for p in args.data + args.bag]
    meta = train_summary.artifact_meta(args.arch, hyperparameters, plan, history, arguments,
                                       args.seed, (validation, by_label, pooled), intervals)
    save(module, meta, args.out)
    if args.checkpoint:
        save_checkpoint(module, meta, args.checkpoint)
    print('\n'.join(train_summary.lines(args.out, meta, history, plan.labels)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
