"""
The main job of ``make demo``: a recorded voyage replayed through the live node, then scored.

Starts the colcon-installed ``node`` (as ``ros2 run roll_forecaster node`` resolves it) with
``use_sim_time``, replays a shipped bag through it with ``--clock`` while recording the
forecasts, and prints the live per-step RMSE next to the offline RMSE of the same model on the
same bag, the fraction of grid ticks forecast and the median publish-to-forecast latency. Writes
a PNG of forecast vs actual roll and a JSON of the scores.
"""

import json
import math
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from roll_forecaster import cli
from roll_forecaster.cli import UserError
from roll_forecaster.evaluation import recording as recording_io
from roll_forecaster.evaluation import score_report, scoring
from roll_forecaster.forecast.settings import Settings, SHIPPED_EXPERTS
from roll_forecaster.ros import install
from roll_forecaster.training import artifact
import torch

REPO = pathlib.Path(__file__).resolve().parents[1]
STARTUP_TIMEOUT = 60.0  # s the replay waits for the node's subscriptions
DEFAULT_EXPERTS = SHIPPED_EXPERTS  # the node's default
RECORD_TOPICS = ('roll_forecast', 'roll_forecast/trajectory', 'roll_forecast/interval',
                 'roll_forecast/exceedance', 'roll_forecast/expert_weights')
# The demo's roll limits (rad): about 1.2x and 2.3x the roll's standard deviation on the shipped
# 150-degree bag (1.29 deg), so that calm and rough horizons both occur.
DEMO_LIMITS = (math.radians(1.5), math.radians(3.0))


def run_live(lib, env, model, bag, rate, recording, no_experts=False, limits=DEMO_LIMITS):
    """Run node and replay as processes; return once the recording is closed."""
    config = pathlib.Path(env['AMENT_PREFIX_PATH'].split(os.pathsep)[0]) / 'share' / \
        'roll_forecaster' / 'config' / 'roll_forecaster.yaml'
    model_args = ['-p', f'model_path:={model}'] if model else []  # none: the adaptive mixture
    if no_experts:
        model_args = ['-p', 'expert_models:=[]']  # the in-situ RLS experts alone
    node = subprocess.Popen(
        [str(lib / 'node'), '--ros-args', '--params-file', str(config),
         '-p', 'use_sim_time:=true', '-p', f"roll_limits:=[{','.join(map(repr, limits))}]",
         *model_args], env=env)
    try:
        replay = subprocess.Popen(
            [str(lib / 'replay'), str(bag), '--clock', '--rate', str(rate), '--record',
             str(recording), '--record-topics', *RECORD_TOPICS,
             '--wait-for-subscribers', str(STARTUP_TIMEOUT)], env=env)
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


def read_weights(recording):
    """Return (receive times s, weights [n, N, p]) of the recorded expert_weights topic."""
    from roll_forecaster.data import bagread
    from rosbags.typesys import get_typestore, Stores
    typestore = get_typestore(Stores.ROS2_JAZZY)
    times, weights = [], []
    with bagread.open_bag(recording) as reader:
        for connection, log_time, data in reader.messages():
            if connection.topic.endswith('roll_forecast/expert_weights'):
                msg = typestore.deserialize_cdr(data, connection.msgtype)
                experts, p = msg.layout.dim[0].size, msg.layout.dim[1].size
                times.append(log_time * 1e-9)
                weights.append(np.asarray(msg.data).reshape(experts, p))
    return np.array(times), np.array(weights)


def plot(path, recording, bag, score, dt, p, title, names=None, limits=DEMO_LIMITS):
    """Write the PNG: roll, live forecasts 1 and p steps ahead, the p-step band; weights; RMSE."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot

    live, received, _ = recording_io.read_recording(recording, dt)
    intervals = recording_io.read_live_intervals(recording, live, received)
    truth = scoring.roll_on_grid(bag, dt)
    ticks = np.array(sorted(truth))
    tables = recording_io.read_live_exceedance(recording, live, received) or {}
    times, weights = read_weights(recording) if names else (np.array([]), None)
    panels = ['forecast'] + (['quiet'] if tables else []) + (
        ['weights'] if weights is not None and len(weights) else []) + ['rmse']
    heights = {'forecast': 3, 'quiet': 2, 'weights': 2, 'rmse': 2}
    figure, axes = pyplot.subplots(len(panels), 1, figsize=(11, 3.2 * len(panels)),
                                   height_ratios=[heights[name] for name in panels])
    axes = dict(zip(panels, axes))
    top, bottom = axes['forecast'], axes['rmse']
    origin = ticks[0] * dt
    made = np.array(sorted(live))
    if intervals:
        band = np.array([intervals[t] for t in made if t in intervals])
        at = np.array([t for t in made if t in intervals])
        top.fill_between((at + p) * dt - origin, np.degrees(band[:, 0, -1]),
                         np.degrees(band[:, 1, -1]), color='tab:red', alpha=0.15, lw=0,
                         label=f'live 90 % interval {p * dt:g} s ahead')
    top.plot(ticks * dt - origin, np.degrees([truth[t] for t in ticks]), 'k', lw=1.2,
             label='actual roll')
    for step, style in ((1, 'tab:blue'), (p, 'tab:red')):
        top.plot((made + step) * dt - origin, np.degrees([live[t][step - 1] for t in made]),
                 color=style, lw=0.9, label=f'live forecast {step * dt:g} s ahead')
    top.set_xlim(0, (ticks[-1] - ticks[0]) * dt)
    top.set(xlabel='bag time [s]', ylabel='roll [deg]')
    top.set_title(textwrap.fill(title, 110), fontsize=10)  # the mixture names its members
    top.legend(loc='upper right', fontsize=8)
    if tables:
        quiet = axes['quiet']
        at = np.array(sorted(tables))
        limit = math.degrees(limits[0])
        probability = np.array([tables[t][0, -1] for t in at])
        whole = np.array([all(t + j in truth for j in range(1, p + 1)) for t in at])
        outcome = np.array([all(abs(truth[t + j]) <= limits[0] for j in range(1, p + 1))
                            if w else np.nan for t, w in zip(at, whole)], dtype=float)
        quiet.plot(at * dt - origin, probability, color='tab:green', lw=1.0,
                   label=f'live P(|roll| <= {limit:.1f} deg for the next {p * dt:g} s)')
        quiet.fill_between(at * dt - origin, 0, outcome, step='post', color='0.6', alpha=0.3,
                           lw=0, label='it did stay within (hindsight)')
        quiet.set(xlabel='forecast time [s]', ylabel='probability', ylim=(-0.02, 1.02),
                  xlim=top.get_xlim())
        quiet.legend(loc='upper right', fontsize=8)
    if 'weights' in axes:
        middle = axes['weights']
        span = max(times[-1] - times[0], 1e-9)
        elapsed = (times - times[0]) * (ticks[-1] - ticks[0]) * dt / span
        for i, name in enumerate(names):
            middle.plot(elapsed, weights[:, i, :].mean(axis=1), lw=1.0, label=name)
        middle.set(xlabel='bag time [s] (receive time, rescaled)',
                   ylabel='weight (mean over steps)',
                   ylim=(-0.02, 1.02), xlim=top.get_xlim())
        middle.legend(loc='center right', fontsize=8)
    steps = np.arange(1, p + 1) * dt
    for name, rmse in score['rmse_deg_per_step'].items():
        if name.startswith('live') or name in ('mixture', 'ARX (least squares on the first half)',
                                               'persistence') or not names:
            bottom.plot(steps, rmse, 'o-' if name.startswith('live') else 'x--', label=name)
    bottom.set(xlabel='lead time [s]', ylabel='RMSE [deg] (second half)', yscale='log')
    bottom.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    pyplot.close(figure)


def report(score):
    """Print the live and offline table and the live figures."""
    print(score_report.adaptive_table(score))
    print(f"ticks forecast: {score['fraction_forecast']:.2%} "
          f"({score['live_forecasts']} of {score['eligible_ticks']} eligible grid ticks)")
    print(f"median publish-to-forecast latency: {score['latency_ms_median']:.2f} ms")
    print(f"largest live - offline difference: {score['max_abs_diff_rad']:.2e} rad")


@cli.run_main
def main(argv=None):
    """Replay a shipped bag through the installed node and score it live vs offline."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    parser.add_argument('--bag', default=str(REPO / 'bags' / 'paper_150'), help='bag to replay')
    parser.add_argument('--model', help='one model the node runs alone (model_path); default: '
                        "the node's adaptive mixture of the shipped models")
    parser.add_argument('--no-experts', action='store_true',
                        help='the node with expert_models:=[] (the in-situ RLS experts alone)')
    parser.add_argument('--rate', type=float, default=1.0, help='replay speed (1: real time)')
    parser.add_argument('--install', default=str(REPO / 'install'),
                        help='colcon install base holding roll_forecaster')
    parser.add_argument('--out', default=str(REPO / 'out' / 'demo'), help='output folder')
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # scoring shares the machine with the node it just measured
    if args.rate <= 0:
        raise UserError('--rate must be > 0: the demo measures real-time latency')
    if args.model:
        models, settings = [args.model], Settings(rls_expert=False)
    else:
        models = [] if args.no_experts else [
            str(REPO / 'models' / name) for name in DEFAULT_EXPERTS]
        settings = Settings(rls_expert=True, rls_stacked=True, rls_long=True)
    settings.roll_limits = DEMO_LIMITS
    if not (pathlib.Path(args.bag) / 'metadata.yaml').is_file():
        raise UserError(f'{args.bag}: no such bag (metadata.yaml missing)')
    env, lib = install.installed_environment(args.install)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recording = out / 'live'
    shutil.rmtree(recording, ignore_errors=True)
    print(f'node: {lib / "node"} with {args.model or "the adaptive mixture"}\nreplay: '
          f'{args.bag} at rate {args.rate:g} with --clock, recording to {recording}', flush=True)
    started = time.monotonic()
    node_exit = run_live(lib, env, args.model, args.bag, args.rate, recording, args.no_experts)
    if node_exit != 0:
        raise UserError(f'the node exited with {node_exit} on SIGINT')
    score = scoring.score_live_adaptive(recording, args.bag, models, settings)
    score['node_exit_code'] = node_exit
    report(score)
    (out / 'score.json').write_text(json.dumps(score, indent=1))
    names = None if args.model else list(score['final_weights_mean_over_steps'])
    title = f'{pathlib.Path(args.bag).name}: live, '
    if args.model:
        meta = artifact.load(models[0])[1]
        title += f"{meta['arch']} d={meta['d']} p={meta['p']}"
    else:
        title += f"adaptive mixture of {', '.join(names)}"
    plot(out / 'forecast_vs_actual.png', recording, args.bag, score, score['dt'], score['p'],
         title, names)
    print(f"wrote {out / 'forecast_vs_actual.png'} and {out / 'score.json'} "
          f'(live part {time.monotonic() - started:.0f} s)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
