"""
The main job of ``make demo``: a recorded voyage replayed through the live node, then scored.

Starts the colcon-installed ``node`` (as ``ros2 run roll_forecaster node`` resolves it) with
``use_sim_time``, replays a shipped bag through it with ``--clock`` while recording the
forecasts, and prints the live per-step RMSE next to the offline RMSE of the same model on the
same bag, the fraction of grid ticks forecast and the median publish-to-forecast latency. Writes
a PNG of forecast vs actual roll and a JSON of the scores.
"""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import numpy as np

from roll_forecaster import cli
from roll_forecaster.cli import UserError
from roll_forecaster.forecast import artifact, scoring
from roll_forecaster.ros import install
import torch

REPO = pathlib.Path(__file__).resolve().parents[1]
STARTUP_TIMEOUT = 60.0  # s the replay waits for the node's subscriptions


def run_live(lib, env, model, bag, rate, recording):
    """Run node and replay as processes; return once the recording is closed."""
    config = pathlib.Path(env['AMENT_PREFIX_PATH'].split(os.pathsep)[0]) / 'share' / \
        'roll_forecaster' / 'config' / 'roll_forecaster.yaml'
    node = subprocess.Popen(
        [str(lib / 'node'), '--ros-args', '--params-file', str(config),
         '-p', 'use_sim_time:=true', '-p', f'model_path:={model}'], env=env)
    try:
        replay = subprocess.Popen(
            [str(lib / 'replay'), str(bag), '--clock', '--rate', str(rate), '--record',
             str(recording), '--wait-for-subscribers', str(STARTUP_TIMEOUT)], env=env)
        while replay.poll() is None:
            if node.poll() is not None:
                replay.send_signal(signal.SIGINT)
                replay.wait()
                raise UserError(f'the node exited with {node.returncode} during the replay')
            time.sleep(0.2)
        if replay.returncode != 0:
            raise UserError(f'replay exited with {replay.returncode}')
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
            node.wait(timeout=30)
    return node.returncode


def plot(path, recording, bag, model, score):
    """Write the PNG: actual roll with the live forecasts 1 step and p steps ahead; RMSE."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot

    meta = artifact.load(model)[1]
    dt, p = float(meta['dt']), meta['p']
    live = scoring.read_recording(recording, dt)[0]
    truth = scoring.roll_on_grid(bag, dt)
    ticks = np.array(sorted(truth))
    figure, (top, bottom) = pyplot.subplots(2, 1, figsize=(11, 7), height_ratios=(3, 2))
    origin = ticks[0] * dt
    top.plot(ticks * dt - origin, np.degrees([truth[t] for t in ticks]), 'k', lw=1.2,
             label='actual roll')
    for step, style in ((1, 'tab:blue'), (p, 'tab:red')):
        made = np.array(sorted(live))
        top.plot((made + step) * dt - origin, np.degrees([live[t][step - 1] for t in made]),
                 color=style, lw=0.9, label=f'live forecast {step * dt:g} s ahead')
    top.set_xlim(0, (ticks[-1] - ticks[0]) * dt)
    top.set(xlabel='bag time [s]', ylabel='roll [deg]',
            title=f"{pathlib.Path(bag).name}: {meta['arch']} d={meta['d']} p={p} live")
    top.legend(loc='upper right')
    steps = np.arange(1, p + 1) * dt
    bottom.plot(steps, score['live']['rmse_deg_per_step'], 'o-', label='live (node)')
    bottom.plot(steps, score['offline']['rmse_deg_per_step'], 'x--', label='offline')
    bottom.set(xlabel='lead time [s]', ylabel='RMSE [deg]')
    bottom.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    pyplot.close(figure)


def report(score, dt):
    """Print the live vs offline table and the live figures."""
    print(f"\n{'step':>4} {'lead [s]':>8} {'live RMSE [deg]':>16} {'offline RMSE [deg]':>19}")
    for step, (live, offline) in enumerate(zip(score['live']['rmse_deg_per_step'],
                                               score['offline']['rmse_deg_per_step']), start=1):
        print(f'{step:>4} {step * dt:>8.1f} {live:>16.4f} {offline:>19.4f}')
    print(f"{'mean':>4} {'':>8} {score['live']['rmse_deg_mean']:>16.4f} "
          f"{score['offline']['rmse_deg_mean']:>19.4f}")
    print(f"ticks forecast: {score['fraction_forecast']:.2%} "
          f"({score['live_forecasts']} of {score['eligible_ticks']} eligible grid ticks)")
    print(f"median publish-to-forecast latency: {score['latency_ms_median']:.2f} ms")
    print(f"largest live - offline difference: {score['max_abs_diff_rad']:.2e} rad")


@cli.run_main
def main(argv=None):
    """Replay a shipped bag through the installed node and score it live vs offline."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    parser.add_argument('--bag', default=str(REPO / 'bags' / 'paper_150'), help='bag to replay')
    parser.add_argument('--model', default=str(REPO / 'models' / 'convlstmpnet_d20_p20.pt'),
                        help='model the node runs')
    parser.add_argument('--rate', type=float, default=1.0, help='replay speed (1: real time)')
    parser.add_argument('--install', default=str(REPO / 'install'),
                        help='colcon install base holding roll_forecaster')
    parser.add_argument('--out', default=str(REPO / 'out' / 'demo'), help='output folder')
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # scoring shares the machine with the node it just measured
    if args.rate <= 0:
        raise UserError('--rate must be > 0: the demo measures real-time latency')
    meta = artifact.load(args.model)[1]
    if not (pathlib.Path(args.bag) / 'metadata.yaml').is_file():
        raise UserError(f'{args.bag}: no such bag (metadata.yaml missing)')
    env, lib = install.installed_environment(args.install)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recording = out / 'live'
    shutil.rmtree(recording, ignore_errors=True)
    print(f'node: {lib / "node"} with {args.model}\nreplay: {args.bag} at rate {args.rate:g} '
          f'with --clock, recording to {recording}', flush=True)
    started = time.monotonic()
    node_exit = run_live(lib, env, args.model, args.bag, args.rate, recording)
    if node_exit != 0:
        raise UserError(f'the node exited with {node_exit} on SIGINT')
    score = scoring.score_live(recording, args.bag, args.model)
    score['node_exit_code'] = node_exit
    report(score, float(meta['dt']))
    (out / 'score.json').write_text(json.dumps(score, indent=1))
    plot(out / 'forecast_vs_actual.png', recording, args.bag, args.model, score)
    print(f"wrote {out / 'forecast_vs_actual.png'} and {out / 'score.json'} "
          f'(live part {time.monotonic() - started:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
