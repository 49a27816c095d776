"""
Train one configuration (model, channels, d, p, data, seed) and write its TorchScript artifact.

Data come from the simulator's grid arrays (``--data``) or from rosbag2 bags of a real ship
(``--bag``), placed on the model grid by the node's own grid code; each contiguous bag segment
is split chronologically like a simulated run.
"""

import json
import pathlib
import sys

import numpy as np
from roll_forecaster import CHANNELS, cli
from roll_forecaster.data.dataset import load_series
from roll_forecaster.data.grid import segments_from_bag
from roll_forecaster.forecast import training
from roll_forecaster.forecast.artifact import save
from roll_forecaster.forecast.artifact import save_checkpoint
from roll_forecaster.forecast.baselines import ARX, persistence_forecast
from roll_forecaster.forecast.models import ARCHS, hyperparameters_of, make_config
import torch
from tqdm import tqdm


def parse_channels(text):
    """Comma-separated channel names in CHANNELS order."""
    channels = [c.strip() for c in text.split(',') if c.strip()]
    unknown = [c for c in channels if c not in CHANNELS]
    if unknown or not channels:
        raise cli.UserError(f'channels {unknown or text!r} not among {list(CHANNELS)}')
    return [c for c in CHANNELS if c in channels]


def read_data(data_paths, bag_paths, dt, channels):
    """Series and their labels from grid arrays or bags; all on one grid step."""
    series, labels = [], []
    for path in data_paths:
        one = load_series(path)
        series.append(one)
        labels.append(training.series_label(one, pathlib.Path(path).stem))
    for path in bag_paths:
        segments = segments_from_bag(path, dt, list(dict.fromkeys(['roll'] + channels)))
        for k, one in enumerate(segments):
            series.append(one)
            labels.append(f'{pathlib.Path(path).name}#{k}')
    steps = {round(one.dt, 9) for one in series}
    if len(steps) > 1:
        raise cli.UserError(f'data have different grid steps {sorted(steps)}')
    if dt is not None and series and abs(series[0].dt - dt) > 1e-9:
        raise cli.UserError(f'data are on dt={series[0].dt}, not --dt {dt}')
    return series, labels


def baseline_rmse(splits, labels):
    """Per-heading test RMSE (deg) of ARX and persistence on the same windows."""
    arx = ARX().fit(splits.fit.x, splits.fit.y)
    rows = {}
    for name, forecast in (('arx', arx.predict(splits.test.x)),
                           ('persistence', persistence_forecast(splits.test.x, splits.p))):
        if name == 'persistence' and splits.channels[0] != 'roll':
            continue
        rows[name] = {label: training.rmse_deg_per_step(
            forecast[splits.test.group == g], splits.test.y[splits.test.group == g]).tolist()
            for g, label in enumerate(labels)}
    return rows


@cli.run_main
def main(argv=None):
    """Command line: see ``train --help``."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    source = parser.add_argument_group('data (one or both)')
    source.add_argument('--data', nargs='+', default=[], help='grid-array .npz files (simulate)')
    source.add_argument('--bag', nargs='+', default=[], help='rosbag2 bags to train on')
    parser.add_argument('--arch', choices=sorted(ARCHS), default='convlstmpnet_highway',
                        help='network; the default adds a linear highway that starts at the '
                        "validated ARX (convlstmpnet: the paper's own net)")
    parser.add_argument('--hyperparameters', default='{}',
                        help='JSON overrides of the paper\'s sizes, e.g. \'{"lstm_units": 32}\'')
    parser.add_argument('--channels', default=','.join(CHANNELS), help='input channel subset')
    parser.add_argument('-d', '--lookback', type=int, default=20, help='look-back steps d')
    parser.add_argument('-p', '--horizon', type=int, default=20, help='forecast steps p')
    parser.add_argument('--dt', type=float, help='grid step [s] (bags; default 0.1)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--max-epochs', type=int, default=training.Protocol.max_epochs)
    parser.add_argument('--patience', type=int, default=training.Protocol.patience)
    parser.add_argument('--max-fit-windows', type=int, default=0,
                        help='per series, keep every k-th training window above this (0: all)')
    parser.add_argument('--balance', action='store_true',
                        help='weight each series by 1/var(roll) (one model for all headings)')
    parser.add_argument('--quick', action='store_true', help='3 epochs (tests)')
    parser.add_argument('--out', required=True, help='TorchScript model file to write')
    parser.add_argument('--checkpoint', help='also save the eager weights here (for export)')
    args = parser.parse_args(argv)
    if not args.data and not args.bag:
        parser.error('give --data and/or --bag')
    if args.lookback < 1 or args.horizon < 1:
        raise cli.UserError('d and p must be positive')
    torch.set_num_threads(1)
    try:
        config = make_config(args.arch, **json.loads(args.hyperparameters))
    except (ValueError, TypeError) as error:
        raise cli.UserError(f'bad --hyperparameters: {error}') from None
    hyperparameters = hyperparameters_of(config)
    channels = parse_channels(args.channels)
    dt = args.dt if args.dt is not None else (0.1 if args.bag and not args.data else None)
    series, labels = read_data(args.data, args.bag, dt, channels)
    protocol = training.Protocol(max_epochs=3 if args.quick else args.max_epochs,
                                 patience=args.patience, balance=args.balance,
                                 max_fit_windows=args.max_fit_windows)
    splits = training.make_splits(series, channels, args.lookback, args.horizon, protocol)
    with tqdm(total=protocol.max_epochs, desc=f'train {args.arch}', unit='epoch') as bar:
        def progress(epoch, loss):
            bar.update(1)
            bar.set_postfix(val_loss=f'{loss:.3g}')
        try:
            module, history = training.train(args.arch, splits, args.seed, protocol,
                                             hyperparameters, progress=progress)
        except ValueError as error:
            raise cli.UserError(str(error)) from None
    validation = training.rmse_deg_per_step(training.predict(module, splits.validation.x),
                                            splits.validation.y)
    by_heading = training.test_rmse_by_group(module, splits, labels)
    info = {'data': [str(p) for p in args.data + args.bag], 'labels': labels,
            'seed': args.seed, 'epochs_run': history['epochs_run'],
            'best_epoch': history['best_epoch'], 'protocol': history['protocol']}
    if 'highway_arx' in history:
        info['highway_arx'] = history['highway_arx']
    meta = training.model_meta(args.arch, hyperparameters, splits, series[0].dt, info)
    meta['validation_rmse_deg_per_step'] = validation.tolist()
    meta['test_rmse_deg_per_step_by_heading'] = by_heading
    meta['baseline_test_rmse_deg_per_step_by_heading'] = baseline_rmse(splits, labels)
    save(module, meta, args.out)
    if args.checkpoint:
        save_checkpoint(module, meta, args.checkpoint)
    print(f'wrote {args.out}: {args.arch} d={args.lookback} p={args.horizon} '
          f"dt={meta['dt']} channels={','.join(channels)}; validation RMSE "
          f'{validation.mean():.4f} deg (mean over steps)')
    if 'highway_arx' in history:
        chosen = history['highway_arx']
        print(f"highway ARX ridge chosen on validation: {chosen['ridge']:g} (validation RMSE "
              f"{chosen['validation_rmse_deg']:.4f} deg); best epoch {history['best_epoch']} "
              f"of {history['epochs_run']}")
    for label in labels:
        row = [f'{args.arch} {np.mean(by_heading[label]):.4f}']
        for name, scores in meta['baseline_test_rmse_deg_per_step_by_heading'].items():
            row.append(f'{name} {np.mean(scores[label]):.4f}')
        print(f"test RMSE deg, {label}: {', '.join(row)}")


if __name__ == '__main__':
    sys.exit(main())
