"""
Benchmarks of the forecast path and of training, beside the physical floor and the goals.

``bench`` writes ``docs/benchmarks.md`` and ``docs/benchmarks.json``; every figure carries the
command that made it. Parts: ``model`` (network latency, TorchScript vs eager, and the
multiply-add floor at this machine's measured GEMM throughput; then the ``experts`` part),
``experts`` (one tick of the shipped models warm and after 100 ms idle, their stored graph beside
the plain float32 export), ``node`` (end to end over DDS on
loopback: the node in its own process, the sensors and the forecast subscriber in this one),
``replay`` (timing fidelity at rate 1), ``train`` (windows per second of one-process ``train``
runs, with ``--baseline-install`` before and after, and the fleet figures of the stream engine:
windows/s for 1..cores processes under ``torchrun``, on a GPU when there is one, peak RSS against
the number of bags, the epoch of a fleet-year extrapolated; docs/fleet.md) and, as a separate
longer mode, ``soak`` (RSS growth of the node over 10 minutes at 100 Hz).

This module is the command line only: the measurements live in ``evaluation.benchmarks`` (model,
experts, one-process training), ``training.train_runs`` (``train`` child processes, the fleet)
and ``ros.rig`` (the node, replay, the floors); the report in ``evaluation.bench_report``.
"""

import json
import os
import pathlib
import platform
import shlex
import sys
import time

from roll_forecaster import cli
from roll_forecaster.evaluation import bench_report, benchmarks
from roll_forecaster.forecast.settings import SHIPPED_EXPERTS
from roll_forecaster.ros import install, rig
from roll_forecaster.training import train_runs
import torch

REPO = pathlib.Path(__file__).resolve().parents[1]
PARTS = ('model', 'experts', 'node', 'replay', 'train', 'soak')


@cli.run_main
def main(argv=None):
    """Run the benchmarks and write docs/benchmarks.md and .json."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    parser.add_argument('parts', nargs='*', metavar='PART',
                        help=f"what to measure, of {', '.join(PARTS)} (default: all but soak, "
                        'the separate 10-minute mode, and experts, which model includes)')
    parser.add_argument('--calls', type=int, default=10000, help='model calls per variant')
    parser.add_argument('--node-seconds', type=float, default=30.0,
                        help='publishing time per node rate')
    parser.add_argument('--node-rounds', type=int, default=1,
                        help='node: times the lean floor, one model and the default take turns '
                        '(pooled)')
    parser.add_argument('--user-seconds', type=float, default=15.0,
                        help='node: CPU measured over this many seconds of `replay --bag` at rate '
                        '1, the installed node in a clean environment beside the naive floor')
    parser.add_argument('--soak-minutes', type=float, default=10.0)
    parser.add_argument('--install', default=str(REPO / 'install'),
                        help='colcon install base holding the node')
    parser.add_argument('--model', default=str(REPO / 'models' / 'convlstmpnet_d20_p20.pt'))
    parser.add_argument('--bag', default=str(REPO / 'bags' / 'paper_090'),
                        help='replay and node: the bag played')
    parser.add_argument('--data', nargs='+',
                        default=[str(REPO / 'datasets' / 'paper' / 'paper_090.npz')])
    parser.add_argument('--epochs', type=int, default=5)
    parser.add_argument('--fleet-dir', default=str(REPO / 'datasets' / 'bench_fleet'),
                        help='train: the simulated fleet (made once by simulate --preset fleet)')
    parser.add_argument('--fleet-bags', type=int, nargs='+', default=[10, 100],
                        help='train: bag counts for peak RSS (the smallest: throughput)')
    parser.add_argument('--fleet-hours', type=float, default=0.05, help='train: hours per bag')
    parser.add_argument('--fleet-epochs', type=int, default=3,
                        help='train: epochs per throughput run')
    parser.add_argument('--fleet-batches', type=int, nargs='+', default=[50, 500],
                        help='train: batch sizes per process for the throughput runs')
    parser.add_argument('--max-processes', type=int, default=os.cpu_count(),
                        help='train: throughput for 1..this many processes (torchrun)')
    parser.add_argument('--no-fleet', action='store_true',
                        help='train: only the one-process run on --data')
    parser.add_argument('--train-repeats', type=int, default=3,
                        help='train: one-process runs per side (median), alternating with the '
                        'baseline when there is one')
    parser.add_argument('--baseline-install', metavar='PREFIX',
                        help='also run the node of this colcon install (an earlier commit) at '
                        '100 Hz, and its train (train part), for before/after figures in the '
                        'same run')
    parser.add_argument('--baseline-label', default='baseline',
                        help='what the baseline install is, for the report')
    parser.add_argument('--out', default=str(REPO / 'docs'))
    args = parser.parse_args(argv)
    args.parts = args.parts or [part for part in PARTS if part not in ('soak', 'experts')]
    unknown = sorted(set(args.parts) - set(PARTS))
    if unknown:
        raise cli.UserError(f"unknown part(s) {unknown}; choose from {', '.join(PARTS)}")
    if (args.calls < 100 or args.node_seconds < 5 or args.train_repeats < 1
            or args.node_rounds < 1):
        raise cli.UserError('need --calls >= 100, --node-seconds >= 5, --train-repeats >= 1 '
                            'and --node-rounds >= 1')
    if args.baseline_install and 'train' in args.parts:
        benchmarks.site_packages(args.baseline_install)  # a wrong prefix must not cost a run
    previous = pathlib.Path(args.out) / 'benchmarks.json'
    results = json.loads(previous.read_text()) if previous.is_file() else {}
    if 'command' in results:  # the sections this run does not measure stay: say whose they are
        results['earlier_runs'] = ([{k: results.get(k) for k in ('command', 'started', 'parts')}]
                                   + results.get('earlier_runs', []))[:4]
    results.update(parts=list(args.parts),
                   machine=f'{platform.machine()}, {os.cpu_count()} cores, '
                   f'torch {torch.__version__}, Python {platform.python_version()}',
                   command='python -m roll_forecaster.bench ' + shlex.join(
                       argv if argv is not None else sys.argv[1:]),
                   started=time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
                   load_average_start=list(os.getloadavg()))
    if 'model' in args.parts:
        results['model'] = benchmarks.bench_model(args.calls)
    if 'model' in args.parts or 'experts' in args.parts:
        results['experts'] = benchmarks.bench_experts(
            [install.shipped_model(name) for name in SHIPPED_EXPERTS], args.calls,
            idle_calls=min(50, max(10, args.calls // 20)),
            bags=[bag for bag in sorted((REPO / 'bags').glob('paper_*')) if bag.is_dir()]
            if 'experts' in args.parts else ())
    if 'node' in args.parts:
        for key in [key for key in results if key.startswith('node_')]:
            del results[key]  # a baseline of an earlier run must not stand beside this one
        results.update(rig.bench_nodes(args.install, args.model, args.node_seconds,
                                       args.baseline_install, args.baseline_label,
                                       args.node_rounds, args.bag, args.user_seconds))
    if 'soak' in args.parts:
        results['soak'] = rig.bench_node(args.install, args.model, 100.0, 60 * args.soak_minutes)
    if 'replay' in args.parts:
        results['replay'] = rig.bench_replay(args.install, args.bag, 20.0)
    if 'train' in args.parts:
        results['train'] = benchmarks.bench_train(
            args.data, args.epochs, args.train_repeats, args.baseline_install,
            args.baseline_label)
        if not args.no_fleet:
            if min(args.fleet_bags) < 1 or args.fleet_epochs < 1 or args.max_processes < 1:
                raise cli.UserError('need --fleet-bags, --fleet-epochs, --max-processes >= 1')
            results['fleet_train'] = train_runs.bench_fleet(
                args.fleet_dir, sorted(set(args.fleet_bags)), args.fleet_hours,
                args.fleet_epochs, args.fleet_batches, args.max_processes)
        summary = REPO / 'docs' / 'results.json'
        if summary.is_file():
            results['full_reproduction_wall_s'] = json.loads(summary.read_text()).get(
                'wall_time_s')
    results['load_average_end'] = list(os.getloadavg())  # other work on the machine meanwhile
    report = bench_report.write_report(results, args.out)
    print(report.read_text())


if __name__ == '__main__':
    sys.exit(main())
