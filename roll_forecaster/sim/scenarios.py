"""
The simulator's scenarios: what each preset runs, and the runner that simulates one scenario.

A scenario is a JSON-serialisable dict (stored in every bag and array ``simulate`` writes);
``run_scenario`` turns it into the truth and sensor streams, ``bag_streams`` picks what its bag
gets; ``single_scenario`` and ``noise_from_args`` make the scenario of the options without a
preset. ``batch`` runs and writes them for ``simulate`` (the command line), ``validation`` checks
them. A scenario with a ``hardware`` entry (``timing.from_args``) also gets hardware-like bag
streams (per-channel rates, stamp jitter, dropouts, gyro noise, channels left out: ``timing``);
without one, everything is as it always was.
"""

from dataclasses import replace
import time

import numpy as np

from roll_forecaster import __version__, CHANNELS, GAUGES
from roll_forecaster.cli import UserError
from roll_forecaster.sim.ship import KCS_MODEL

GENERATOR = f'roll_forecaster.simulate {__version__}'
STAND_IN = ("physics-based stand-in for the paper's STAR-CCM+ URANS CFD: "
            'capytaine BEM (zero speed) + Cummins time-domain sway-heave-roll-pitch, '
            'Ikeda viscous roll damping, nonlinear wave-dependent roll restoring; not CFD')
GRID_DT = 0.1
PAPER_HEADINGS = (150.0, 120.0, 90.0)
PAPER_SEEDS = {150.0: 1, 120.0: 2, 90.0: 3}  # dataset #1, #2, #3
INTERVAL_RUNS = 3  # calibration and check runs per heading (intervals preset)
DEFAULTS = {'hs': 0.2215, 'tp': 2.16, 'speed': KCS_MODEL.speed, 'kg': 0.217, 'duration': 80.0,
            'seed': 1, 'components': 240, 'dt': 0.01, 'imu_rate': 100.0, 'gauge_rate': 20.0}
GAUGE_NAMES = ('bow', 'port', 'starboard')


def heading_name(heading):
    return f'{int(round(heading)):03d}'


def gauge_series(model, field, t, roll_amplitude=np.deg2rad(10.0)):
    """
    Elevation at the three gauges [len(t), 3] (bow, port, starboard), moving with the ship.

    Incident wave + diffracted wave (zero-speed BEM at the wave frequency) + the waves radiated by
    the ship's motion (BEM radiation at the encounter frequency times the linear motion response,
    roll with the equivalent viscous damping at ``roll_amplitude``). A sea that changes
    (``change.ChangingSea``): its knots' elevations, interpolated as the motion's inputs are.
    """
    from roll_forecaster.sim.change import ChangingSea
    from roll_forecaster.sim.waves import synthesize

    if isinstance(field, ChangingSea):
        return field.combine(np.asarray(t, dtype=float),
                             lambda knot, times: gauge_series(model, knot, times, roll_amplitude))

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

    Keys: imu_t, roll, pitch, angular_velocity, linear_acceleration (truth at the nominal IMU
    rate), gauge_t, gauges (truth at the nominal gauge rate), roll_sensor, pitch_sensor,
    gauges_sensor (noisy), motion (the solver's MotionResult), model, field, wall_seconds; with a
    ``hardware`` entry also ``streams`` (``timing.hardware_streams``: what the bag gets).
    """
    from roll_forecaster.sim import change, hydro, motion, sensors, timing, waves

    s = scenario
    model = hydro.HullModel(kg=s['kg'], speed=s['speed'])

    def field_of(hs, tp, heading, band, components):
        return waves.make_field(hs, tp, heading, s['speed'], n_components=components,
                                seed=s['seed'], band=band, spreading_s=s.get('spreading_s'))
    field = change.make_sea(field_of, s)  # one WaveField, or a ChangingSea (``change``)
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
    run = {'model': model, 'field': field, 'motion': result, 'imu_t': imu_t, 'roll': roll,
           'pitch': pitch, 'angular_velocity': omega_body, 'linear_acceleration': accel_body,
           'gauge_t': gauge_t, 'gauges': gauges, 'roll_sensor': roll_s, 'pitch_sensor': pitch_s,
           'gauges_sensor': gauges_s}
    if 'hardware' in s:
        def gauge_truth(name, t):
            return gauge_series(model, field, t)[:, GAUGE_NAMES.index(name)]
        run['streams'] = timing.hardware_streams(s, result, gauge_truth, noise)
    run['wall_seconds'] = time.time() - started
    return run


def bag_streams(scenario, run):
    """
    Give what ``bagio.write_bag`` gets for a run: (imu_t, roll, pitch, gauges, keywords).

    The nominal sensor streams (every channel), or for a scenario with a ``hardware`` entry the
    hardware-like ones (``run['streams']``: the channels kept, at their instants, without the
    samples in a dropout, with the gyro noise and its variance).
    """
    noise = scenario['noise_si']
    options = {'orientation_variance': noise['roll_white'] ** 2 + noise['roll_markov'] ** 2}
    if 'streams' not in run:
        gauges = {g: (run['gauge_t'], run['gauges_sensor'][g]) for g in GAUGE_NAMES}
        options.update(angular_velocity=run['angular_velocity'],
                       linear_acceleration=run['linear_acceleration'])
        return run['imu_t'], run['roll_sensor'], run['pitch_sensor'], gauges, options
    imu = run['streams']['imu']
    gauges = {g: (gauge['t'], gauge['z_sensor']) for g, gauge in run['streams']['gauges'].items()}
    gyro = float(np.deg2rad(scenario['hardware']['gyro_white_dps']))
    options.update(angular_velocity=imu['angular_velocity_sensor'],
                   linear_acceleration=imu['linear_acceleration'],
                   angular_velocity_variance=gyro ** 2)
    return imu['t'], imu['roll_sensor'], imu['pitch_sensor'], gauges, options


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
                  imu_rate, gauge_rate, spreading_s, dataset=None, hardware=None, change=None):
    """
    Build the scenario dict stored with every output (JSON-serialisable).

    ``hardware`` (``timing.from_args``; None: nominal streams) becomes the ``hardware`` entry,
    ``change`` (``change.from_args``; None: a steady sea) the ``change`` entry.
    """
    from roll_forecaster.sim import waves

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
    if hardware is not None:
        scenario['hardware'] = hardware
    if change is not None:
        scenario['change'] = change
        if change.get('from_start'):  # labelled with the sea in force (the components: "from")
            scenario.update(heading_deg=change['to']['heading_deg'], hs=change['to']['hs'],
                            tp=change['to']['tp'])
    return scenario


def noise_from_args(args, default):
    """Sensor noise of the options (``--noise``, ``--noise-*``; ``default`` when not given)."""
    from roll_forecaster.sim import sensors

    base = {'none': sensors.NO_NOISE, 'sea': sensors.SEA_SENSORS, None: default}[args.noise]
    given = {'roll_white': args.noise_roll_deg, 'roll_markov': args.noise_roll_bias_deg,
             'gauge_white': args.noise_gauge_m, 'gauge_markov': args.noise_gauge_bias_m}
    changes = {key: float(np.deg2rad(value)) if key.startswith('roll') else value
               for key, value in given.items() if value is not None}
    for key, value in changes.items():
        if value < 0:
            raise UserError(f'noise {key} must be >= 0, got {value}')
    return replace(base, **changes)


def single_scenario(args):
    """Make the scenario of the options without a preset (``args``: ``simulate.parse_args``)."""
    from roll_forecaster.sim import sensors
    noise = noise_from_args(args, sensors.NO_NOISE)
    duration = args.duration if args.duration_given else DEFAULTS['duration']
    spreading = (args.spreading_s or 15.0) if args.short_crested else None
    name = args.name or f'sim_{heading_name(args.heading)}_s{args.seed}'
    if any(c in name for c in '/\\') or name.startswith('.'):
        raise UserError(f'--name {name!r} must be a plain file name stem')
    return make_scenario(
        name, args.heading, args.seed, duration, noise, args.hs, args.tp, args.speed, args.kg,
        args.components, args.dt, args.imu_rate, args.gauge_rate, spreading,
        hardware=args.hardware, change=args.change)


def paper_scenarios(args):
    """Datasets #1-#3 of the paper: 80 s, seeded, noise-free."""
    from roll_forecaster.sim.sensors import NO_NOISE

    out = []
    for number, heading in enumerate(PAPER_HEADINGS, start=1):
        out.append(make_scenario(
            f'paper_{heading_name(heading)}', heading, PAPER_SEEDS[heading], 80.0, NO_NOISE,
            args.hs, args.tp, args.speed, args.kg, 240, args.dt, args.imu_rate, args.gauge_rate,
            None, dataset=f'#{number}'))
    return out


def benchmark_scenarios(args, noise):
    """Long noisy runs, short-crested noisy runs and fresh-seed runs per heading."""
    out = []
    duration = args.duration if args.duration_given else 1200.0
    for i, heading in enumerate(PAPER_HEADINGS):
        h = heading_name(heading)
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
        h = heading_name(heading)
        for i in range(INTERVAL_RUNS):
            out.append(make_scenario(f'calib_{h}_{i}', heading, 2000 + 10 * k + i, duration,
                                     noise, *common))
            out.append(make_scenario(f'check_{h}_{i}', heading, 2100 + 10 * k + i, duration,
                                     noise, *common))
    return out


FLEET_RANGES = {'kg': (0.21, 0.29), 'heading_deg': (60.0, 180.0), 'hs': (0.13, 0.28),
                'tp': (1.8, 2.5)}  # model scale: Hs 4-9 m, Tp 10-14 s at full scale (1:31.6)
FLEET_SEED = 3000  # seeds of the fleet preset: 3000 + ship, apart from every other preset


def fleet_scenarios(args, noise):
    """
    One noisy run per ship: loading (KG), heading, sea state (Hs, Tp) and seed vary by ship.

    The draws are uniform over ``FLEET_RANGES`` from a generator seeded by ``args.seed`` (so a
    fleet is reproducible and ship k is the same ship in a fleet of any size); every scenario
    records its ship (``fleet_ship``, ``fleet_index``) beside kg, heading_deg, hs, tp and seed.
    """
    out = []
    duration = args.hours * 3600.0
    for ship in range(args.ships):
        rng = np.random.default_rng([args.seed, ship])
        draw = {key: float(rng.uniform(*bounds)) for key, bounds in FLEET_RANGES.items()}
        name = f'ship_{ship:03d}'
        scenario = make_scenario(
            name, round(draw['heading_deg'], 1), FLEET_SEED + ship, duration, noise,
            round(draw['hs'], 4), round(draw['tp'], 3), args.speed, round(draw['kg'], 3), None,
            args.dt, args.imu_rate, args.gauge_rate, None)
        scenario.update(fleet_ship=name, fleet_index=ship, fleet_size=args.ships,
                        fleet_seed=args.seed)
        out.append(scenario)
    return out
