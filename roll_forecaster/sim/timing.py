r"""
Hardware-like sensor streams for ``simulate``: rates, stamp jitter, dropouts, gyro noise, channels.

Without any of these options ``simulate`` writes what it always wrote (bit for bit): every
channel at its nominal rate, sample k at exactly k / rate. With one of them, the single
scenario's dict gets a ``hardware`` entry (``from_args``; stored in the bag's metadata and in the
arrays, so a run says how it was made) and its bag is written from the streams made here
(``hardware_streams``):

- **rates**: the IMU at ``--imu-rate``, each gauge at ``--gauge-rate`` or at its own
  ``--gauge-rates bow=5,port=20`` override (Hz); any positive rate, below or above the model's
  10 Hz grid or the solver's step (IMU 10.8 Hz, a gauge 5 Hz, IMU 200 Hz).
- **jitter** (``--jitter F``, 0 <= F <= 0.5; ``--jitter-dist uniform|gauss``): sample k of a
  channel of interval T is taken at t_k = k T + e_k, with e_k independent, uniform on
  [-F T, +F T] (std F T / sqrt 3) or normal of std F T / 2 truncated at +-F T, drawn from a
  generator of the scenario seed and the channel. The jitter is in the *sampling instant*; the
  stamp is right: the header stamp is t_k and the value is the truth at t_k (plus the sensor
  noise). The IMU truth at t_k is interpolated from the solver's fine step by cubic Hermite
  (angles with their rates, rates with their accelerations); the gauge elevations are synthesised
  at t_k exactly. Stamps increase strictly per channel (|e_k| <= T / 2, and instants are kept at
  least 1 us apart) and stay in the record: an instant before 0 or after the end is reflected
  back into it.
- **dropouts** (``--dropout START:DURATION[:CHANNEL]``, repeatable, s; CHANNEL one of roll,
  wave_bow, wave_port, wave_starboard, default every channel): no sample of that channel with
  START <= t_k <= START + DURATION. The sensor noise runs on through a dropout (the slow bias
  keeps wandering), as in a sensor whose messages are lost.
- **gyro noise** (``--noise-gyro-dps``): white noise of that std (deg/s) on the three axes of
  the IMU's angular_velocity, its variance on the diagonal of angular_velocity_covariance. Left
  out, the angular velocity is the noise-free truth, and the scenario and summary say so. The
  roll/pitch noise is ``--noise`` / ``--noise-roll-deg`` / ``--noise-roll-bias-deg`` as always;
  the linear acceleration stays noise-free.
- **channels** (``--channels roll,wave_bow``; ``--imu-only`` for ``roll``): only these topics
  go into the bag; roll (the IMU) is mandatory.

The grid arrays (``.npz``, and ``truth/``) are not made from these streams: they are the nominal
streams (every channel, IMU at --imu-rate, gauges at --gauge-rate, no jitter, no dropout, the same
noise) put on the 0.1 s grid as before, i.e. the arrays of the same run without these options.

The issue's test runs (300 s at heading 120; IMU 10.8 Hz with 8 % jitter and noise, a 5 Hz bow
gauge, two 1 s dropouts; then the IMU alone)::

    python -m roll_forecaster.simulate --heading 120 --duration 300 --noise sea \
        --noise-gyro-dps 0.05 --imu-rate 10.8 --jitter 0.08 --channels roll,wave_bow \
        --gauge-rates bow=5 --dropout 100:1 --dropout 200:1 --out out/sim --name hw_120
    python -m roll_forecaster.simulate --heading 120 --duration 300 --noise sea \
        --noise-gyro-dps 0.05 --imu-rate 10.8 --jitter 0.08 --imu-only \
        --dropout 100:1 --dropout 200:1 --out out/sim --name hw_imu_120
"""

import numpy as np

from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError

GAUGE_OF = {'wave_bow': 'bow', 'wave_port': 'port', 'wave_starboard': 'starboard'}
DISTRIBUTIONS = ('uniform', 'gauss')
MAX_JITTER = 0.5  # fraction of the sample interval
MIN_SPACING = 1e-6  # s, the least distance of two instants of one channel
ALL = 'all'  # the channel of a dropout of every channel


def add_arguments(parser):
    """Add the hardware-like stream options (single scenario) to ``simulate``'s parser."""
    g = parser.add_argument_group(
        'hardware-like bag streams (single scenario; see roll_forecaster/sim/timing.py)')
    g.add_argument('--gauge-rates', default=None, metavar='GAUGE=HZ,...',
                   help='per-gauge rates overriding --gauge-rate, e.g. bow=5,port=20')
    g.add_argument('--jitter', type=float, default=None, metavar='F',
                   help='sampling-instant jitter, 0..0.5 of each channel interval T (stamp = '
                        'instant, value = truth at it; None: no jitter)')
    g.add_argument('--jitter-dist', choices=DISTRIBUTIONS, default='uniform',
                   help='jitter offsets uniform on +-F*T, or gauss: std F*T/2 cut at +-F*T')
    g.add_argument('--dropout', action='append', default=None,
                   metavar='START:DURATION[:CHANNEL]',
                   help='no samples in [START, START+DURATION] s, of every channel or of '
                        'roll, wave_bow, wave_port or wave_starboard; repeatable')
    g.add_argument('--noise-gyro-dps', type=float, default=None, metavar='DPS',
                   help='IMU angular velocity white noise std, deg/s (None: noise-free)')
    g.add_argument('--channels', default=None, metavar='roll,wave_bow,...',
                   help='only these channels go into the bag (roll always; None: all)')
    g.add_argument('--imu-only', action='store_true', help='only the IMU (= --channels roll)')


def _positive(text, what):
    try:
        value = float(text)
    except ValueError:
        raise UserError(f'{what}: {text!r} is not a number') from None
    if not (np.isfinite(value) and value > 0):
        raise UserError(f'{what} must be a positive number, got {text}')
    return value


def _gauge_rates(text):
    """``bow=5,port=20`` -> {'wave_bow': 5.0, 'wave_port': 20.0}."""
    rates = {}
    for item in filter(None, (text or '').split(',')):
        name, sep, value = item.partition('=')
        channel = name.strip() if name.strip() in GAUGE_OF else f'wave_{name.strip()}'
        if not sep or channel not in GAUGE_OF:
            raise UserError(f'--gauge-rates: {item!r} is not GAUGE=HZ with GAUGE one of '
                            f'{", ".join(GAUGE_OF.values())}')
        if channel in rates:
            raise UserError(f'--gauge-rates: {name.strip()} given twice')
        rates[channel] = _positive(value, f'--gauge-rates {name.strip()}')
    return rates


def _dropout(text):
    """``START:DURATION[:CHANNEL]`` -> {'start_s', 'duration_s', 'channel'}."""
    parts = text.split(':')
    channel = parts[2].strip() if len(parts) == 3 else ALL
    if len(parts) not in (2, 3) or channel not in (*CHANNELS, ALL):
        raise UserError(f'--dropout {text!r}: expected START:DURATION or START:DURATION:CHANNEL '
                        f'with CHANNEL one of {", ".join(CHANNELS)}')
    try:
        start = float(parts[0])
    except ValueError:
        start = float('nan')
    if not (np.isfinite(start) and start >= 0):
        raise UserError(f'--dropout {text!r}: START must be a number >= 0 (s)')
    return {'start_s': start, 'duration_s': _positive(parts[1], f'--dropout {text!r} DURATION'),
            'channel': channel}


def _channels(text, imu_only):
    if text is None:
        return ['roll'] if imu_only else list(CHANNELS)
    names = [c.strip() for c in text.split(',') if c.strip()]
    unknown = [c for c in names if c not in CHANNELS]
    if unknown or 'roll' not in names:
        raise UserError(f'--channels {text!r}: give roll and any of '
                        f'{", ".join(CHANNELS[1:])}, comma-separated')
    if imu_only and names != ['roll']:
        raise UserError('--imu-only and --channels disagree')
    return [c for c in CHANNELS if c in names]


def from_args(args):
    """
    Make the scenario's ``hardware`` entry from ``simulate``'s options (None: none given).

    A bad value, or one of these options with a preset, raises UserError (one line). The entry
    is JSON-serialisable and complete: the rate of every channel written, the channels, the
    jitter, the dropouts, the gyro noise, and what the stamps and the grid arrays mean.
    """
    given = (args.gauge_rates, args.jitter, args.dropout, args.noise_gyro_dps, args.channels)
    if all(value is None for value in given) and not args.imu_only:
        return None
    if getattr(args, 'preset', None):
        raise UserError('--gauge-rates, --jitter, --dropout, --noise-gyro-dps, --channels and '
                        '--imu-only apply to a single scenario, not to --preset')
    rates = {'roll': float(args.imu_rate), **{c: float(args.gauge_rate) for c in GAUGE_OF}}
    rates.update(_gauge_rates(args.gauge_rates))
    jitter = 0.0 if args.jitter is None else float(args.jitter)
    if not (np.isfinite(jitter) and 0.0 <= jitter <= MAX_JITTER):
        raise UserError(f'--jitter must be in 0..{MAX_JITTER:g} (a fraction of the sample '
                        f'interval), got {jitter:g}')
    gyro = 0.0 if args.noise_gyro_dps is None else float(args.noise_gyro_dps)
    if not (np.isfinite(gyro) and gyro >= 0):
        raise UserError(f'--noise-gyro-dps must be >= 0, got {gyro:g}')
    channels = _channels(args.channels, args.imu_only)
    return {
        'rates_hz': {channel: rates[channel] for channel in channels},
        'channels': channels,
        'jitter_fraction': jitter,
        'jitter_distribution': args.jitter_dist,
        'dropouts': [_dropout(text) for text in args.dropout or ()],
        'gyro_white_dps': gyro,
        'angular_velocity': (f'truth + white noise, std {gyro:g} deg/s' if gyro > 0 else
                             'noise-free truth (no --noise-gyro-dps given)'),
        'linear_acceleration': 'noise-free truth',
        'stamps': 'header stamp = sampling instant k/rate + jitter; value = truth at the stamp '
                  '+ sensor noise; no samples in a dropout',
        'grid_arrays': 'the .npz hold the nominal streams (every channel, --imu-rate, '
                       '--gauge-rate, no jitter or dropout) on the grid, as without these options',
    }


def describe(hardware):
    """Describe a scenario's hardware-like streams in one line, for the run's summary."""
    rates = ', '.join(f'{c} {hardware["rates_hz"][c]:g} Hz' for c in hardware['channels'])
    jitter = hardware['jitter_fraction']
    gyro = hardware['gyro_white_dps']
    return (f'bag: {rates}; jitter {100 * jitter:g} % of T'
            f'{" (" + hardware["jitter_distribution"] + ")" if jitter else ""}; '
            f'{len(hardware["dropouts"])} dropout(s); angular velocity '
            f'{f"gyro noise {gyro:g} deg/s" if gyro else "noise-free (no --noise-gyro-dps)"}')


def keep_apart(t, spacing=MIN_SPACING):
    """Move instants ``t`` (increasing) forward where needed, so each follows by >= spacing."""
    if len(t) < 2 or np.all(np.diff(t) >= spacing):
        return t
    shift = np.arange(len(t)) * spacing
    return np.maximum.accumulate(t - shift) + shift


def instants(rate, end, jitter=0.0, distribution='uniform', rng=None):
    """
    Draw the sampling instants of one channel over [0, end] s: k / rate + e_k, k = 0, 1, ...

    ``e_k`` as the module says (``jitter`` a fraction of 1 / rate; 0: exactly k / rate), drawn
    from ``rng``; the instants increase strictly and stay within [0, end].
    """
    interval = 1.0 / rate
    t = np.arange(int(np.floor(end * rate + 1e-9)) + 1) * interval
    if jitter <= 0:
        return t
    bound = jitter * interval
    if distribution == 'gauss':
        from scipy.stats import truncnorm
        offset = truncnorm.rvs(-2.0, 2.0, scale=bound / 2.0, size=len(t), random_state=rng)
    else:
        offset = rng.uniform(-bound, bound, len(t))
    t = t + offset
    t = np.where(t < 0.0, -t, t)
    t = np.where(t > end, 2.0 * end - t, t)
    return keep_apart(t)


def motion_at(motion, t):
    """
    Interpolate the solver's state at any instants ``t`` (a MotionResult) from its fine step.

    Cubic Hermite: positions q with their velocities v, velocities with the accelerations a
    (so roll, pitch and the angular velocity are third-order accurate in the step); a linear.
    """
    from scipy.interpolate import CubicHermiteSpline

    from roll_forecaster.sim.motion import MotionResult

    t = np.asarray(t, dtype=np.float64)
    q = CubicHermiteSpline(motion.t, motion.q, motion.v, axis=0)(t)
    v = CubicHermiteSpline(motion.t, motion.v, motion.a, axis=0)(t)
    a = np.stack([np.interp(t, motion.t, column) for column in motion.a.T], axis=1)
    return MotionResult(t=t, q=q, v=v, a=a)


def _kept(t, channel, dropouts):
    """Tell which instants of ``channel`` lie outside every dropout that concerns it (mask)."""
    keep = np.ones(len(t), dtype=bool)
    for d in dropouts:
        if d['channel'] in (ALL, channel):
            keep &= ~((t >= d['start_s']) & (t <= d['start_s'] + d['duration_s']))
    return keep


def hardware_streams(scenario, motion, gauge_truth, noise):
    """
    Make the bag's streams of a scenario with a ``hardware`` entry.

    ``motion`` is the solver's MotionResult (fine step from t = 0), ``gauge_truth(name, t)``
    the elevation of gauge ``name`` at instants t, ``noise`` the sensors.NoiseModel. Returns
    ``{'imu': {t, roll, pitch, angular_velocity, linear_acceleration (truth), roll_sensor,
    pitch_sensor, angular_velocity_sensor}, 'gauges': {name: {t, z, z_sensor}}}``, with the
    kept channels only and no sample in a dropout. The noise follows each channel's nominal
    samples (roll/pitch: the generators of ``sensors.add_imu_noise``; gauges: ``gauge_noise``),
    so with rates as nominal and no jitter the bag's samples are those of the nominal streams.
    """
    from roll_forecaster.sim import sensors

    hw, seed = scenario['hardware'], scenario['seed']
    end = float(motion.t[-1])
    times = {}
    for index, channel in enumerate(CHANNELS):
        if channel in hw['channels']:
            rng = np.random.default_rng([seed, 3, 1 + index])
            times[channel] = instants(hw['rates_hz'][channel], end, hw['jitter_fraction'],
                                      hw['jitter_distribution'], rng)
    t = times['roll']
    state = motion_at(motion, t)
    roll, pitch = state.roll, state.pitch
    omega = state.angular_velocity_body()
    roll_s, pitch_s = sensors.add_imu_noise(noise, seed, 1.0 / hw['rates_hz']['roll'], roll,
                                            pitch)
    omega_s = omega + sensors.gyro_noise(seed, np.deg2rad(hw['gyro_white_dps']), len(t))
    imu = {'t': t, 'roll': roll, 'pitch': pitch, 'angular_velocity': omega,
           'linear_acceleration': state.specific_force_body(), 'roll_sensor': roll_s,
           'pitch_sensor': pitch_s, 'angular_velocity_sensor': omega_s}
    keep = _kept(t, 'roll', hw['dropouts'])
    imu = {key: value[keep] for key, value in imu.items()}
    gauges = {}
    numbers = {name: i for i, name in enumerate(sorted(GAUGE_OF.values()))}
    for channel, name in GAUGE_OF.items():
        if channel not in times:
            continue
        t = times[channel]
        z = gauge_truth(name, t)
        z_s = z + sensors.gauge_noise(noise, seed, numbers[name], 1.0 / hw['rates_hz'][channel],
                                      len(t))
        keep = _kept(t, channel, hw['dropouts'])
        gauges[name] = {'t': t[keep], 'z': z[keep], 'z_sensor': z_s[keep]}
    return {'imu': imu, 'gauges': gauges}
