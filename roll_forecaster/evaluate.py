"""
Evaluate: the paper's studies on our data (docs/results.md, JSON, PNG), or score a bag.

``evaluate studies`` regenerates Tables 4-6 and Figs 13-16 on the paper-sized and the benchmark
datasets and can write the shipped models; ``evaluate bag`` drives the node's forecaster over a
bag offline (or one model over every window, ``--model``) and scores its second half: RMSE, the
band's coverage and sharpness, the exceedance probabilities' Brier scores and reliability beside
climatology; ``evaluate live`` compares a node's recorded forecasts with that offline run;
``evaluate change`` scores a run whose sea changes beside a steady one; ``evaluate calibration``
pools the band's coverage and the probabilities' reliability over many bags, before and after.

This module is the command line only. The runs of the studies and the shipped models are
``evaluation.study_run``, their report (results.md, results.json) ``evaluation.report`` and their
figures ``evaluation.study_figures``; the scores of bags and recordings are ``evaluation.scoring``.
"""

import json
import pathlib
import sys

from roll_forecaster import CHANNELS, cli
from roll_forecaster.data import gaps
from roll_forecaster.evaluation import report, study_change, study_figures, study_run
from roll_forecaster.forecast.settings import Settings, SHIPPED_EXPERTS
from roll_forecaster.ros import install
import torch


def studies_command(args):
    """Run the studies and write results.md, results.json and the figures."""
    results, figures, dt = study_run.run(
        args.paper_dir, args.benchmark_dir, quick=args.quick, jobs=args.jobs,
        command=args.command_line, models_dir=args.models_dir, intervals_dir=args.intervals_dir)
    out = pathlib.Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    study_figures.write_figures(out, figures, results, dt)
    if args.before:
        study_change.attach(results, args.before, args.before_label)
    report.write(out, results, study_change.section(results))
    for line in report.closing_lines(results):
        print(line)


def report_command(args):
    """Write results.md again from results.json (no training)."""
    if args.before:  # keep the earlier run in results.json, then write results.md from it
        results = study_change.attach(json.loads(pathlib.Path(args.results).read_text()),
                                      args.before, args.before_label)
        pathlib.Path(args.results).write_text(json.dumps(results, indent=1))
    for line in report.closing_lines(report.rewrite(args.results, args.out,
                                                    study_change.section)):
        print(line)


def bag_command(args):
    """Score the live forecaster over a bag: the adaptive mixture, or one model (--model)."""
    from roll_forecaster.evaluation import score_report, scoring
    if args.model:
        for line in score_report.score_lines(scoring.score_bag_offline(args.model, args.bag)):
            print(line)
        return
    experts, settings = adaptive_setup(args)
    result = scoring.score_adaptive(args.bag, experts, settings)
    print(score_report.adaptive_table(result))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1) + '\n')


def change_command(args):
    """Score the forecaster through a sea change beside the steady run; print, --json."""
    from roll_forecaster.evaluation import change_score
    experts, settings = adaptive_setup(args)
    result = change_score.score_change(args.changed, args.steady, experts, settings)
    print('\n'.join(change_score.report(result)))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(dict(result, command=args.command_line),
                                                      indent=1))


def calibration_command(args):
    """Score the band and the probabilities on many bags, each variant beside the others."""
    from roll_forecaster.evaluation import calibration_score

    experts, settings = adaptive_setup(args)
    variants = [(args.label, settings)] + [
        calibration_score.parse_variant(text, settings) for text in args.compare]
    factors = tuple(float(v) for v in args.limits_std.split(','))
    results = calibration_score.score(args.bags, experts, variants, factors, args.jobs)
    print('\n'.join(calibration_score.report(results, settings.interval_level)))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(
            {'command': args.command_line, 'results': results}, indent=1))


def adaptive_setup(args):
    """Return (expert paths, Settings) of the node's adaptive forecaster from the options."""
    if args.no_experts:
        experts = []
    else:
        experts = args.experts or [install.shipped_model(name) for name in SHIPPED_EXPERTS]
    settings = Settings(
        rls_expert=not args.no_rls, rls_stacked=not args.no_rls, rls_long=not args.no_rls,
        interval_level=args.interval_level, channels=tuple(args.channels.split(',')),
        dt=args.dt, lookback=args.lookback, horizon=args.horizon, gap_factor=args.gap_factor,
        max_input_staleness=args.max_gap, error_window=args.error_window,
        probability_window=args.probability_window, band_restart_ratio=args.band_restart_ratio,
        probability_match=not args.no_probability_match,
        interval_warmup=args.interval_warmup, interval_tracking=args.interval_tracking,
        interval_margin=args.interval_margin, interval_tail_floor=args.interval_tail_floor,
        interval_scale_power=args.interval_scale_power,
        mixture_floor=args.mixture_floor, mixture_scale_discount=args.mixture_scale_discount,
        rls_restart_ratio=args.rls_restart_ratio, rls_level_ticks=args.rls_level_ticks,
        rls_refit_ratio=args.rls_refit_ratio,
        roll_limits=tuple(float(v) for v in args.roll_limits.split(',')))
    return experts, settings


def live_command(args):
    """Compare a node's recorded forecasts with the offline run over the same inputs."""
    from roll_forecaster.evaluation import score_report, scoring
    if args.model:
        score = scoring.score_live(args.recorded, args.inputs, args.model)
        for line in score_report.score_lines(score):
            print(line)
        return
    experts, settings = adaptive_setup(args)
    result = scoring.score_live_adaptive(args.recorded, args.inputs, experts, settings)
    print(score_report.adaptive_table(result))
    print(score_report.live_summary(result))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1) + '\n')


@cli.run_main
def main(argv=None):
    """Command line: ``evaluate studies|report|bag|live|change|calibration`` (see --help)."""
    parser = cli.parser(__doc__.strip().splitlines()[0])
    commands = parser.add_subparsers(dest='command', required=True)
    run = commands.add_parser('studies', help='Tables 4-6, Figs 13-16, docs/results.md',
                              formatter_class=parser.formatter_class)
    run.add_argument('--paper-dir', default='datasets/paper', help='paper_{150,120,090}.npz')
    run.add_argument('--benchmark-dir', default='datasets/benchmark',
                     help='bench_{150,120,090}.npz (+ bench_fresh_*, bench_short_*)')
    run.add_argument('--out-dir', default='docs', help='results.md, results.json, figures/')
    run.add_argument('--models-dir', help='also write the shipped models here (models)')
    run.add_argument('--intervals-dir', default='datasets/intervals',
                     help='calib_*.npz (simulate --preset intervals) to calibrate shipped models')
    run.add_argument('--quick', action='store_true', help='one seed, two epochs (tests)')
    run.add_argument('--jobs', type=int, default=1,
                     help='worker processes (one thread each); results do not depend on it')
    again = commands.add_parser('report', help='write results.md again from results.json',
                                formatter_class=parser.formatter_class)
    again.add_argument('--results', default='docs/results.json')
    again.add_argument('--out', default='docs/results.md')
    for sub in (run, again):
        sub.add_argument('--before', metavar='JSON',
                         help="an earlier run's results.json: results.md gets a before/after "
                         "section with the paper's claims counted on both (kept in results.json)")
        sub.add_argument('--before-label', default='an earlier run',
                         help='what the earlier run was, for the section title')
    bag = commands.add_parser(
        'bag', help="run the live forecaster over a bag (the node's adaptive mixture by "
        'default) and score its second half beside each expert, ARX fitted on the first half '
        'and persistence; --model: one model over every window',
        formatter_class=parser.formatter_class)
    bag.add_argument('bag', help='rosbag2 bag with the model inputs')
    bag.add_argument('--model', help='score this one model (static) instead of the mixture')
    live = commands.add_parser('live', help='score recorded live forecasts of the node')
    live.add_argument('recorded', help='bag recorded from the node (roll_forecast topics)')
    live.add_argument('inputs', help='the input bag replayed into the node')
    live.add_argument('--model', help='the node ran this one model (model_path); default: '
                      'the adaptive mixture, as the node by default')
    change = commands.add_parser(
        'change', help='the forecaster through a sea that changes (simulate --change-at): '
        'RMSE from 20 s after the change ends beside a run of the new sea from the start, the '
        "band's coverage and the settling times", formatter_class=parser.formatter_class)
    change.add_argument('changed', help='bag of simulate --change-at')
    change.add_argument('steady', help='bag of the sea after the change from the start, the '
                        'same waves: simulate with the same options and --change-from-start')
    calibration = commands.add_parser(
        'calibration', help="the band's coverage and width and the pooled reliability of "
        "P(quiet horizon) over many bags (limits at multiples of each run's roll std), each "
        '--compare variant beside the settings given', formatter_class=parser.formatter_class)
    calibration.add_argument('bags', nargs='+', help='rosbag2 bags with the inputs')
    calibration.add_argument('--limits-std', default='1,2', help='the roll limits, in '
                             "multiples of each run's roll standard deviation")
    calibration.add_argument('--label', default='given', help='the name of the settings given')
    calibration.add_argument('--compare', action='append', default=[],
                             metavar='LABEL:NAME=VALUE,...', help='also these settings (the '
                             'given ones with NAME changed to VALUE), side by side')
    calibration.add_argument('--jobs', type=int, default=1,
                             help='worker processes (one thread each)')
    for sub in (bag, live, change, calibration):
        sub.add_argument('--experts', nargs='+', help='expert model files (default: the '
                         'shipped all-heading and per-heading models, as the node)')
        sub.add_argument('--no-rls', action='store_true', help='without the RLS experts')
        sub.add_argument('--no-experts', action='store_true',
                         help='no model: the in-situ RLS experts alone (expert_models:=[])')
        sub.add_argument('--channels', default=','.join(CHANNELS),
                         help="inputs the vessel may have (the node's channels; roll_rate too)")
        sub.add_argument('--dt', type=float, default=0.1, help='grid step without a model [s]')
        sub.add_argument('--lookback', type=int, default=20, help='RLS look-back without a model')
        sub.add_argument('--horizon', type=int, default=20, help='forecast steps without a model')
        sub.add_argument('--gap-factor', type=float, default=gaps.GAP_FACTOR,
                         help='a spacing above this many nominal intervals is a dropout')
        sub.add_argument('--max-gap', type=float, default=gaps.DEFAULT_MAX_GAP,
                         help="the gap rule's ceiling [s] (the node's max_input_staleness)")
        sub.add_argument('--interval-level', type=float, default=0.9)
        sub.add_argument('--roll-limits', default=','.join(
            f'{v!r}' for v in Settings.roll_limits), help="the node's roll_limits: limits [rad] "
            'of the exceedance probabilities, comma-separated (default: 5 and 10 deg)')
        sub.add_argument('--error-window', type=int, default=Settings.error_window,
                         help='whole-horizon errors of the band')
        sub.add_argument('--probability-window', type=int, default=Settings.probability_window,
                         help='how many of them the exceedance probabilities come from')
        sub.add_argument('--no-probability-match', action='store_true',
                         help="the node's probability_match false: the probabilities from the "
                         'newest errors, not from those of the forecasts most alike')
        sub.add_argument('--interval-warmup', type=int, default=Settings.interval_warmup,
                         help='matured whole-horizon errors before it serves')
        sub.add_argument('--interval-tracking', type=float, default=Settings.interval_tracking,
                         help="the node's interval_tracking: gain of the band's tracked tails")
        sub.add_argument('--interval-margin', type=float, default=Settings.interval_margin,
                         help="the node's interval_margin: the tracked tails aim at the level "
                         'plus this')
        sub.add_argument('--interval-tail-floor', type=float,
                         default=Settings.interval_tail_floor,
                         help="the node's interval_tail_floor: no tracked tail goes below this "
                         'fraction of its target')
        sub.add_argument('--interval-scale-power', type=float,
                         default=Settings.interval_scale_power,
                         help="the node's interval_scale_power: the errors are scaled by the "
                         "roll's level plus its mean to this power (0: raw errors)")
        sub.add_argument('--band-restart-ratio', type=float, default=Settings.band_restart_ratio,
                         help="the node's band_restart_ratio (0: never)")
        sub.add_argument('--mixture-floor', type=float, default=Settings.mixture_floor,
                         help="the node's mixture_floor (0: no floor)")
        sub.add_argument('--mixture-scale-discount', type=float,
                         default=Settings.mixture_scale_discount,
                         help="the node's mixture_scale_discount")
        sub.add_argument('--rls-restart-ratio', type=float, default=Settings.rls_restart_ratio,
                         help="the node's rls_restart_ratio (0: never)")
        sub.add_argument('--rls-level-ticks', type=int, default=Settings.rls_level_ticks,
                         help="the node's rls_level_ticks (0: the learners weigh samples alike)")
        sub.add_argument('--rls-refit-ratio', type=float, default=Settings.rls_refit_ratio,
                         help="the node's rls_refit_ratio (0: no copies of the learners)")
        sub.add_argument('--json', help='also write the scores here')
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.command_line = 'evaluate ' + ' '.join(sys.argv[1:] if argv is None else argv)
    {'studies': studies_command, 'report': report_command, 'bag': bag_command,
     'live': live_command, 'change': change_command,
     'calibration': calibration_command}[args.command](args)


if __name__ == '__main__':
    sys.exit(main())
