"""
Simulate sea-state-7 roll datasets (physics-based seakeeping simulator): bags and series.

This is a physics-based stand-in for the paper's STAR-CCM+ URANS CFD (linear potential flow from
capytaine + Cummins time-domain equations with viscous roll damping and nonlinear, wave-dependent
roll restoring), not CFD. Presets:

- ``--preset paper``: the paper's datasets #1-#3 (headings 150, 120, 90 deg; 80 s each, seeded,
  noise-free like the CFD): ``paper_150.npz`` ... and bags ``paper_150/`` ...
- ``--preset benchmark``: per heading a long noisy run (``bench_150.npz`` ...), a short-crested
  noisy run (``bench_short_150.npz`` ...) and fresh-seed runs (``bench_fresh_150.npz`` ...), plus
  their noise-free truth in ``truth/``. Bags only with ``--bags``.
- ``--preset intervals``: per heading three noisy calibration runs (``calib_150_0.npz`` ...) and
  three noisy check runs (``check_150_0.npz`` ...), 600 s each, with seeds of their own: the data
  on which forecast intervals are calibrated and their coverage checked (``intervals``).

Without a preset, one scenario from the options (``--name`` sets the file names).
"""

from dataclasses import replace
import json
import pathlib
import shutil
import sys
import time

import numpy as np

from roll_forecaster import __version__, CHANNELS
from roll_forecaster.cli import parser as make_parser, run_main, UserError
from roll_forecaster.ship import GAUGES, KCS_MODEL

GENERATOR = f'roll_forecaster.simulate {__version__}'
STAND_IN = ("physics-based stand-in for the paper's STAR-CCM+ URANS CFD: "
            'capytaine BEM (zero speed) + Cummins time-domain sway-heave-roll-pitch, '
            'Ikeda viscous roll damping, nonlinear wave-dependent roll restoring; not CFD')
GRID_DT = 0.1
PAPER_HEADINGS = (150.0, 120.0, 90.0)
PAPER_SEEDS = {150.0: 1, 120.0: 2, 90.0: 3}  # dataset #1, #2, #3
INTERVAL_RUNS = 3  # calibration and check runs per heading (intervals preset)
DEFAULTS = {'hs': 0.2215, 'tp': 2.16, 'speed': KCS_MODEL.speed, 'kg': 0.25, 'duration': 80.0,
            'seed': 1, 'components': 240, 'dt': 0.01, 'imu_rate': 100.0, 'gauge_rate': 20.0}
GAUGE_NAMES = ('bow', 'port', 'starboard')


def _heading_name(heading):
    return f'{int(round(heading)):03d}'


def gauge_series(model, field, t, roll_amplitude=np.deg2rad(10.0)):
    """
    Elevation at the three gauges [len(t), 3] (bow, port, starboard), moving with the ship.

    Incident wave + diffracted wave (zero-speed BEM at the wave frequency) + the waves radiated by
    the ship's motion (BEM radiation at the encounter frequency times the linear motion response,
    roll with the equivalent viscous damping at ``roll_amplitude``).
    """
    from roll_forecaster.waves import synthesize

    points = np.array([GAUGES[g] for g in GAUGE_NAMES])
    incident = np.exp(1j * field.spatial_phase(points[:, 0], points[:, 1])).T  # [N, 3]
    diffracted = model.diffraction_transfer(field.omega, field.mu)
    force = model.excitation_transfer(field.omega, field.mu)
    motion = model.linear_response(field.omega_e, force,
                                   roll_damping=model.roll_damping_equivalent(roll_amplitude))
    radiation = model.radiation_transfer(np.abs(field.omega_e))  # [N, 4, 3]
    neg = field.omega_e < 0
    radiation[neg] = np.conj(radiation[neg])
    radiated = np.einsum('nd,ndg->ng', motion, radiation)
    transfer = incident + diffracted + radiated
    coeff = field.complex_amplitudes()[:, None] * transfer
    return synthesize(t, field.omega_e, coeff)


def run_scenario(scenario, progress=None):
    """
    Simulate one scenario dict; returns a dict of the truth and the sensor streams.

    Keys: imu_t, roll, pitch, roll_rate (truth at the IMU rate), gauge_t, gauges (truth),
    sensor roll/pitch/gauges (noisy), grid (Series values), wall time, model.
    """
    from roll_forecaster import hydro, motion, sensors, waves

    s = scenario
    model = hydro.HullModel(kg=s['kg'], speed=s['speed'])
    field = waves.make_field(s['hs'], s['tp'], s['heading_deg'], s['speed'],
                             n_components=s['components'], seed=s['seed'],
                             spreading_s=s.get('spreading_s'))
    started = time.time()
    options = motion.MotionOptions(dt=s['dt'])
    result = motion.simulate_motion(model, field, s['duration'], options=options,
                                    progress=progress)
    imu_dt = 1.0 / s['imu_rate']
    imu_t = np.arange(int(round(s['duration'] / imu_dt)) + 1) * imu_dt

    def at_imu(values):
        return np.interp(imu_t, result.t, values)
    roll, pitch = at_imu(result.roll), at_imu(result.pitch)
    omega_body = np.stack([at_imu(c) for c in result.angular_velocity_body().T], axis=1)
    accel_body = np.stack([at_imu(c) for c in result.specific_force_body().T], axis=1)
    gauge_dt = 1.0 / s['gauge_rate']
    gauge_t = np.arange(int(round(s['duration'] / gauge_dt)) + 1) * gauge_dt
    z = gauge_series(model, field, gauge_t)
    gauges = {name: z[:, i] for i, name in enumerate(GAUGE_NAMES)}
    noise = sensors.NoiseModel(**s['noise_si'])
    roll_s, pitch_s = sensors.add_imu_noise(noise, s['seed'], imu_dt, roll, pitch)
    gauges_s = sensors.add_gauge_noise(noise, s['seed'], gauge_dt, gauges)
    wall = time.time() - started
    return {'model': model, 'field': field, 'motion': result, 'imu_t': imu_t, 'roll': roll,
            'pitch': pitch, 'angular_velocity': omega_body, 'linear_acceleration': accel_body,
            'gauge_t': gauge_t, 'gauges': gauges, 'roll_sensor': roll_s, 'pitch_sensor': pitch_s,
            'gauges_sensor': gauges_s, 'wall_seconds': wall}


def to_grid(run, duration, sensor=True):
    """Put the series on the model grid (dt 0.1 s): (time, values [N, 4] in CHANNELS order)."""
    t = np.arange(int(round(duration / GRID_DT)) + 1) * GRID_DT
    roll = run['roll_sensor'] if sensor else run['roll']
    gauges = run['gauges_sensor'] if sensor else run['gauges']
    columns = {'roll': np.interp(t, run['imu_t'], roll)}
    for name in GAUGE_NAMES:
        columns[f'wave_{name}'] = np.interp(t, run['gauge_t'], gauges[name])
    return t, np.stack([columns[c] for c in CHANNELS], axis=1)


def make_scenario(name, heading, seed, duration, noise, hs, tp, speed, kg, components, dt,
                  imu_rate, gauge_rate, spreading_s, dataset=None):
    """Build the scenario dict stored with every output (JSON-serialisable)."""
    from roll_forecaster import waves

    if components is None:
        components = waves.auto_components(duration, hs, tp)
    scenario = {
        'name': name, 'generator': GENERATOR, 'stand_in_for': STAND_IN,
        'ship': 'KCS model scale 1:31.599 (paper Table 1), parametric KCS-like hull',
        'lpp': KCS_MODEL.lpp, 'beam': KCS_MODEL.beam, 'draft': KCS_MODEL.draft,
        'displacement': KCS_MODEL.displacement, 'kxx_over_beam': KCS_MODEL.kxx_over_beam,
        'kg': kg, 'speed': speed, 'hs': hs, 'tp': tp,
        'spectrum': 'Pierson-Moskowitz (paper eq. 15)',
        'heading_deg': heading, 'heading_convention': '180 = head seas, 90 = waves from port',
        'seed': seed, 'components': int(components), 'duration': duration,
        'short_crested': spreading_s is not None, 'spreading_s': spreading_s,
        'dt': dt, 'imu_rate': imu_rate, 'gauge_rate': gauge_rate, 'grid_dt': GRID_DT,
        'noise': noise.describe(), 'noise_si': {k: float(v) for k, v in noise.__dict__.items()},
        'gauges': {g: list(GAUGES[g]) for g in GAUGE_NAMES}, 'channels': list(CHANNELS),
        'units': {'lpp, beam, draft, kg, hs, gauges': 'm', 'displacement': 'm^3', 'speed': 'm/s',
                  'tp, duration, dt, grid_dt': 's', 'imu_rate, gauge_rate': 'Hz',
                  'series': 'SI: roll rad, wave elevation m'},
        'stamp_origin': 1_700_000_000,
    }
    if dataset is not None:
        scenario['paper_dataset'] = dataset
    return scenario


def _check_out(out):
    out = pathlib.Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / '.simulate_write_test'
        probe.write_text('')
        probe.unlink()
    except OSError as error:
        raise UserError(f'{out}: output directory is not writable ({error.strerror})') from None
    return out


def _write_outputs(out, scenario, run, bag, truth_dir=None):
    from roll_forecaster import bagio, dataset

    name = scenario['name']
    t, values = to_grid(run, scenario['duration'], sensor=True)
    stored = dict(scenario)
    stored.pop('noise_si', None)
    dataset.save_series(out / f'{name}.npz', dataset.Series(
        time=t, values=values, channels=CHANNELS, dt=GRID_DT, scenario=stored))
    if truth_dir is not None:
        truth_dir.mkdir(parents=True, exist_ok=True)
        t, values = to_grid(run, scenario['duration'], sensor=False)
        clean = dict(stored, truth_of=f'{name}.npz', noise='none (truth)')
        dataset.save_series(truth_dir / f'{name}.npz', dataset.Series(
            time=t, values=values, channels=CHANNELS, dt=GRID_DT, scenario=clean))
    if bag:
        path = out / name
        if path.exists():
            if not (path / 'metadata.yaml').is_file():
                raise UserError(f'{path} exists and is not a bag; not overwriting')
            shutil.rmtree(path)
        gauges = {g: (run['gauge_t'], run['gauges_sensor'][g]) for g in GAUGE_NAMES}
        variance = scenario['noise_si']['roll_white'] ** 2 + \
            scenario['noise_si']['roll_markov'] ** 2
        bagio.write_bag(path, run['imu_t'], run['roll_sensor'], run['pitch_sensor'], gauges,
                        stored, angular_velocity=run['angular_velocity'],
                        linear_acceleration=run['linear_acceleration'],
                        orientation_variance=variance)


def _summary(scenario, run):
    roll = np.rad2deg(run['roll'])
    sim = scenario['duration'] + 30.0
    return (f"{scenario['name']}: heading {scenario['heading_deg']:g} deg, "
            f'roll [{roll.min():.1f}, {roll.max():.1f}] deg'
            f" (std {roll.std():.2f}), {run['wall_seconds']:.1f} s wall, "
            f'{sim / max(run["wall_seconds"], 1e-9):.0f} simulated s per wall s')


def _progress_bar(desc, enabled):
    if not enabled:
        return None, None
    from tqdm import tqdm
    bar = tqdm(total=100, desc=desc, unit='%', file=sys.stderr, leave=False, disable=None,
               bar_format='{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}')

    def update(fraction):
        bar.n = int(100 * fraction)
        bar.refresh()
    return bar, update


def produce(out, scenarios, bags, truth=False, quiet=False):
    """Simulate and write every scenario; returns [(scenario, run)]."""
    done = []
    for scenario in scenarios:
        bar, update = _progress_bar(scenario['name'], not quiet)
        try:
            run = run_scenario(scenario, progress=update)
        except FloatingPointError as error:
            raise UserError(f"{scenario['name']}: {error}") from None
        finally:
            if bar is not None:
                bar.close()
        _write_outputs(out, scenario, run, bags, truth_dir=(out / 'truth') if truth else None)
        if not quiet:
            print(_summary(scenario, run), flush=True)
        done.append((scenario, run))
    return done


def paper_scenarios(args):
    """Datasets #1-#3 of the paper: 80 s, seeded, noise-free."""
    from roll_forecaster.sensors import NO_NOISE

    out = []
    for number, heading in enumerate(PAPER_HEADINGS, start=1):
        out.append(make_scenario(
            f'paper_{_heading_name(heading)}', heading, PAPER_SEEDS[heading], 80.0, NO_NOISE,
            args.hs, args.tp, args.speed, args.kg, 240, args.dt, args.imu_rate, args.gauge_rate,
            None, dataset=f'#{number}'))
    return out


def benchmark_scenarios(args, noise):
    """Long noisy runs, short-crested noisy runs and fresh-seed runs per heading."""
    out = []
    duration = args.duration if args.duration_given else 1200.0
    for i, heading in enumerate(PAPER_HEADINGS):
        h = _heading_name(heading)
        common = (args.hs, args.tp, args.speed, args.kg, None, args.dt, args.imu_rate,
                  args.gauge_rate)
        out.append(make_scenario(f'bench_{h}', heading, 1000 + i, duration, noise, *common, None))
        out.append(make_scenario(f'bench_short_{h}', heading, 1100 + i, duration, noise, *common,
                                 args.spreading_s or 15.0))
        out.append(make_scenario(f'bench_fresh_{h}', heading, 1200 + i, duration / 2, noise,
                                 *common, None))
    return out


def interval_scenarios(args, noise):
    """Calibration and coverage-check runs per heading, seeds apart from every other preset."""
    out = []
    duration = args.duration if args.duration_given else 600.0
    common = (args.hs, args.tp, args.speed, args.kg, None, args.dt, args.imu_rate,
              args.gauge_rate, None)
    for k, heading in enumerate(PAPER_HEADINGS):
        h = _heading_name(heading)
        for i in range(INTERVAL_RUNS):
            out.append(make_scenario(f'calib_{h}_{i}', heading, 2000 + 10 * k + i, duration,
                                     noise, *common))
            out.append(make_scenario(f'check_{h}_{i}', heading, 2100 + 10 * k + i, duration,
                                     noise, *common))
    return out


def build_parser():
    """Build the command-line interface."""
    p = make_parser(__doc__.strip().splitlines()[0])
    p.add_argument('--out', type=pathlib.Path, help='output directory (created)')
    p.add_argument('--preset', choices=('paper', 'benchmark', 'intervals'),
                   help='a predefined dataset set')
    p.add_argument('--heading', type=float, default=90.0,
                   help='wave heading, deg (180 head seas, 90 from port; 0..360)')
    p.add_argument('--duration', type=float, default=None,
                   help='record length, s (default 80; benchmark 1200)')
    p.add_argument('--seed', type=int, default=DEFAULTS['seed'],
                   help='random phases (and noise) seed')
    p.add_argument('--hs', type=float, default=DEFAULTS['hs'], help='significant wave height, m')
    p.add_argument('--tp', type=float, default=DEFAULTS['tp'], help='peak period, s')
    p.add_argument('--components', type=int, default=None,
                   help='wave components (default 240, or enough not to repeat within the run)')
    p.add_argument('--speed', type=float, default=DEFAULTS['speed'], help='ship speed, m/s')
    p.add_argument('--kg', type=float, default=DEFAULTS['kg'],
                   help='centre of gravity above keel, m')
    p.add_argument('--dt', type=float, default=DEFAULTS['dt'], help='solver time step, s')
    p.add_argument('--imu-rate', type=float, default=DEFAULTS['imu_rate'], help='IMU rate, Hz')
    p.add_argument('--gauge-rate', type=float, default=DEFAULTS['gauge_rate'],
                   help='gauge rate, Hz')
    p.add_argument('--noise', choices=('none', 'sea'), default=None,
                   help='sensor noise model (default: none; benchmark: sea)')
    p.add_argument('--noise-roll-deg', type=float, default=None,
                   help='IMU roll white noise std, deg')
    p.add_argument('--noise-roll-bias-deg', type=float, default=None,
                   help='IMU roll Gauss-Markov error std, deg')
    p.add_argument('--noise-gauge-m', type=float, default=None, help='gauge white noise std, m')
    p.add_argument('--noise-gauge-bias-m', type=float, default=None,
                   help='gauge Gauss-Markov error std, m')
    p.add_argument('--short-crested', action='store_true', help='cos-2s directional spreading')
    p.add_argument('--spreading-s', type=float, default=None,
                   help='cos-2s exponent s (default 15)')
    p.add_argument('--name', default=None, help='file name stem of a single scenario')
    p.add_argument('--bags', action='store_true', help='also write bags (benchmark preset)')
    p.add_argument('--no-bags', action='store_true', help='do not write bags')
    p.add_argument('--figures', type=pathlib.Path, default=None,
                   help='write the validation figures (sim_*.png) to this directory')
    p.add_argument('--validate', action='store_true',
                   help='print the validation report (moments, roll decay, dt convergence)')
    p.add_argument('--report', type=pathlib.Path, default=None,
                   help='write the validation report (markdown) to this file')
    p.add_argument('--spread-seeds', type=int, default=10,
                   help='validation: further seeds per heading for the roll-range spread')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    return p


def _noise_from_args(args, default):
    from roll_forecaster import sensors

    base = {'none': sensors.NO_NOISE, 'sea': sensors.SEA_SENSORS, None: default}[args.noise]
    changes = {}
    if args.noise_roll_deg is not None:
        changes['roll_white'] = float(np.deg2rad(args.noise_roll_deg))
    if args.noise_roll_bias_deg is not None:
        changes['roll_markov'] = float(np.deg2rad(args.noise_roll_bias_deg))
    if args.noise_gauge_m is not None:
        changes['gauge_white'] = args.noise_gauge_m
    if args.noise_gauge_bias_m is not None:
        changes['gauge_markov'] = args.noise_gauge_bias_m
    for key, value in changes.items():
        if value < 0:
            raise UserError(f'noise {key} must be >= 0, got {value}')
    return replace(base, **changes)


def _validate_args(args):
    if not (0.0 <= args.heading <= 360.0) or not np.isfinite(args.heading):
        raise UserError(f'--heading {args.heading:g} is outside 0..360 deg')
    for key in ('hs', 'tp', 'dt', 'imu_rate', 'gauge_rate'):
        value = getattr(args, key)
        if not (np.isfinite(value) and value > 0):
            raise UserError(f'--{key.replace("_", "-")} must be a positive number, got {value:g}')
    if args.speed < 0 or not np.isfinite(args.speed):
        raise UserError(f'--speed must be >= 0, got {args.speed:g}')
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
        raise UserError(f'--duration must be positive, got {args.duration:g}')
    if args.components is not None and args.components < 2:
        raise UserError(f'--components must be at least 2, got {args.components}')
    if args.spreading_s is not None and not args.spreading_s > 0:
        raise UserError(f'--spreading-s must be positive, got {args.spreading_s:g}')
    if not 0.05 <= args.kg <= KCS_MODEL.draft + 0.15:
        raise UserError(
            f'--kg {args.kg:g} m is outside the range the hull model supports (0.05..0.49)')
    if args.dt > 0.05 or abs(round((1.0 / args.imu_rate) / args.dt)
                             * args.dt - 1.0 / args.imu_rate) > 1e-9:
        if args.dt > 0.05:
            raise UserError(
                f'--dt {args.dt:g} s is too large for RK4 on this model (at most 0.05)')
    if args.out is None and (args.preset or not (args.validate or args.figures or args.report)):
        raise UserError('--out DIR is required')


@run_main
def main(argv=None):
    """Entry point of ``simulate``."""
    args = build_parser().parse_args(argv)
    _validate_args(args)
    args.duration_given = args.duration is not None
    from roll_forecaster import sensors

    done = []
    started = time.time()
    if args.out is not None:
        out = _check_out(args.out)
        if args.preset == 'paper':
            scenarios = paper_scenarios(args)
            done = produce(out, scenarios, bags=not args.no_bags, quiet=args.quiet)
        elif args.preset == 'benchmark':
            noise = _noise_from_args(args, sensors.SEA_SENSORS)
            scenarios = benchmark_scenarios(args, noise)
            done = produce(out, scenarios, bags=args.bags and not args.no_bags, truth=True,
                           quiet=args.quiet)
        elif args.preset == 'intervals':
            scenarios = interval_scenarios(args, _noise_from_args(args, sensors.SEA_SENSORS))
            done = produce(out, scenarios, bags=args.bags and not args.no_bags, quiet=args.quiet)
        else:
            noise = _noise_from_args(args, sensors.NO_NOISE)
            duration = args.duration if args.duration_given else DEFAULTS['duration']
            spreading = (args.spreading_s or 15.0) if args.short_crested else None
            name = args.name or f'sim_{_heading_name(args.heading)}_s{args.seed}'
            if any(c in name for c in '/\\') or name.startswith('.'):
                raise UserError(f'--name {name!r} must be a plain file name stem')
            scenario = make_scenario(name, args.heading, args.seed, duration, noise, args.hs,
                                     args.tp, args.speed, args.kg, args.components, args.dt,
                                     args.imu_rate, args.gauge_rate, spreading)
            done = produce(out, [scenario], bags=not args.no_bags, truth=not noise.is_zero,
                           quiet=args.quiet)
        if not args.quiet:
            total_sim = sum(s['duration'] + 30.0 for s, _ in done)
            print(f'simulate: {len(done)} run(s) in {time.time() - started:.1f} s wall '
                  f'({total_sim / max(time.time() - started, 1e-9):.0f} simulated s per wall s, '
                  f'30 s warm-up per run included) -> {out}')
        index = [{k: v for k, v in s.items() if k != 'noise_si'} for s, _ in done]
        (out / 'scenarios.json').write_text(json.dumps(index, indent=1) + '\n')
    if args.validate or args.figures or args.report:
        from roll_forecaster import validation
        validation.main_report(done, figures=args.figures, report=args.report, kg=args.kg,
                               quiet=args.quiet, n_spread_seeds=max(0, args.spread_seeds))
    return 0


if __name__ == '__main__':
    sys.exit(main())
