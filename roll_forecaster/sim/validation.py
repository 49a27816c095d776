"""
Validation of the simulator, in the spirit of the paper's section 4.2: the quantities checked.

- Wave spectral moments m0, m1, m2 of the generated elevation vs theory (Table 3 form): the record
  at an earth-fixed point over one full repeat period of the component set (every component on its
  own FFT bin), and over the paper's 80 s.
- Wave and roll spectra, the roll spectrum against the linear transfer function.
- Roll decay in calm water at the service speed: natural period, equivalent damping per cycle.
- Time-step convergence of the roll (RK4, dt = 0.02 ... 0.0025 s).
- Roll ranges per heading against the paper's Fig. 7 (and their spread over seeds).

``validation_report`` puts them (with the generator speed) into the printed and saved report and
its figures.
"""

import time

import numpy as np

from roll_forecaster.sim import hydro, motion, waves
from roll_forecaster.sim.hydro import ROLL

PAPER_TABLE3 = {'m0': 0.003055, 'm1': 0.01149, 'm2': 0.049561}
PAPER_FIG7 = {150.0: (-10.0, 8.0), 120.0: (-20.0, 15.0), 90.0: (-30.0, 30.0)}
FIG7_PASS = (0.75, 1.25)  # the median 80 s roll range over seeds / the paper's, to pass


def moments_table(scenarios):
    """Rows of the Table-3-form comparison for the wave fields of ``scenarios``."""
    rows = []
    for s in scenarios:
        field = waves.make_field(s['hs'], s['tp'], s['heading_deg'], s['speed'],
                                 n_components=s['components'], seed=s['seed'],
                                 spreading_s=s.get('spreading_s'))
        wp = 2 * np.pi / s['tp']
        lo, hi = field.omega[0] - field.d_omega / 2, field.omega[-1] + field.d_omega / 2
        theory_band = [waves.spectral_moment(k, s['hs'], s['tp'], lo, hi) for k in range(3)]
        theory_full = [waves.spectral_moment(k, s['hs'], s['tp']) for k in range(3)]
        period = field.repeat_period
        n = int(np.ceil(period / 0.01))
        t_full = np.arange(n) * (period / n)
        m_full, _, _ = waves.periodogram_moments(t_full, field.elevation_fixed(t_full))
        t80 = np.arange(0.0, s['duration'], 0.01)
        m80, _, _ = waves.periodogram_moments(t80, field.elevation_fixed(t80), taper=True)
        rows.append({'name': s['name'], 'components': len(field.omega),
                     'record_s': period, 'record_over_tp': period / s['tp'],
                     'band': (lo / wp, hi / wp), 'generated': m_full, 'generated_80s': m80,
                     'theory_band': theory_band, 'theory_full': theory_full})
    return rows


def roll_decay(model, initial_deg=10.0, duration=40.0, dt=0.01, speed_label=''):
    """Calm-water roll decay: (t, roll_deg, natural period, [(amplitude_deg, zeta)])."""
    result = motion.simulate_motion(model, None, duration, options=motion.MotionOptions(dt=dt),
                                    initial_roll=np.deg2rad(initial_deg))
    roll = np.rad2deg(result.roll)
    t = result.t
    # zero up-crossings (interpolated) give the period; successive extremes give the decrement
    sign = np.sign(roll)
    cross = np.where((sign[:-1] < 0) & (sign[1:] >= 0))[0]
    tc = t[cross] - roll[cross] * (t[cross + 1] - t[cross]) / (roll[cross + 1] - roll[cross])
    period = float(np.mean(np.diff(tc))) if len(tc) > 2 else float('nan')
    peaks = [i for i in range(1, len(roll) - 1)
             if abs(roll[i]) >= abs(roll[i - 1]) and abs(roll[i]) > abs(roll[i + 1])
             and abs(roll[i]) > 0.05]
    amps = np.abs(roll[peaks])
    decay = []
    for a0, a1 in zip(amps[:-2], amps[2:]):
        delta = np.log(a0 / a1)  # one full cycle
        zeta = delta / np.sqrt(4 * np.pi ** 2 + delta ** 2)
        decay.append((float(np.sqrt(a0 * a1)), float(zeta)))
    return t, roll, period, decay


def dt_convergence(model, scenario, dts=(0.02, 0.01, 0.005, 0.0025), duration=40.0):
    """RMS roll difference to the finest step, relative to the roll std: [(dt, rel, wall)]."""
    field = waves.make_field(scenario['hs'], scenario['tp'], scenario['heading_deg'],
                             scenario['speed'], n_components=scenario['components'],
                             seed=scenario['seed'])
    runs = {}
    for dt in dts:
        started = time.time()
        options = motion.MotionOptions(dt=dt)
        result = motion.simulate_motion(model, field, duration, options=options)
        t = np.arange(0.0, duration + 1e-9, 0.02)
        runs[dt] = (np.interp(t, result.t, result.roll), time.time() - started)
    reference = runs[min(dts)][0]
    scale = np.std(reference)
    return [(dt, float(np.sqrt(np.mean((runs[dt][0] - reference) ** 2)) / scale), runs[dt][1])
            for dt in dts if dt != min(dts)]


def linear_roll_spectrum(model, hs, tp, heading_deg, speed, omega_e_grid,
                         amplitude=np.deg2rad(10.0)):
    """
    Roll spectrum of the linear transfer function on ``omega_e_grid`` (rad^2 s/rad).

    S_roll(omega_e) = |H(omega_e)|^2 S(omega) |d omega / d omega_e| for long-crested seas,
    accumulated from a dense wave-frequency grid (any heading, also non-monotonic omega_e).
    """
    w = np.linspace(0.3, 20.0, 40001)
    dw = w[1] - w[0]
    mu = np.full_like(w, np.deg2rad(heading_deg))
    omega_e = w - w ** 2 / hydro.GRAVITY * speed * np.cos(mu)
    force = model.excitation_transfer(w, mu)
    rao = model.linear_response(omega_e, force,
                                roll_damping=model.roll_damping_equivalent(amplitude))[:, ROLL]
    var = np.abs(rao) ** 2 * waves.pm_spectrum(w, hs, tp) * dw
    edges = np.concatenate([[0.0], 0.5 * (omega_e_grid[1:] + omega_e_grid[:-1]), [np.inf]])
    idx = np.clip(np.searchsorted(edges, np.abs(omega_e)) - 1, 0, len(omega_e_grid) - 1)
    spec = np.bincount(idx, weights=var, minlength=len(omega_e_grid))
    return spec / np.gradient(omega_e_grid)


def welch(x, dt, seg_seconds=40.0):
    """One-sided Welch spectrum (Hann, 50 % overlap): (omega rad/s, S in units^2 s/rad)."""
    from scipy.signal import welch as scipy_welch
    nper = min(len(x), int(seg_seconds / dt))
    f, p = scipy_welch(x - np.mean(x), fs=1.0 / dt, nperseg=nper)
    return 2 * np.pi * f, p / (2 * np.pi)


def roll_ranges(done):
    """[(name, heading, min_deg, max_deg, std_deg)] of the produced runs."""
    out = []
    for s, run in done:
        roll = np.rad2deg(run['roll'])
        out.append((s['name'], s['heading_deg'], float(roll.min()), float(roll.max()),
                    float(roll.std())))
    return out


def seed_spread(model, scenario, seeds, duration=80.0):
    """Roll range over independent seeds (the scenario's sea and heading): [(seed, min, max)]."""
    out = []
    for seed in seeds:
        field = waves.make_field(scenario['hs'], scenario['tp'], scenario['heading_deg'],
                                 scenario['speed'], n_components=scenario['components'], seed=seed)
        roll = np.rad2deg(motion.simulate_motion(model, field, duration).roll)
        out.append((seed, float(roll.min()), float(roll.max())))
    return out


def fig7_ratio(heading, lo_deg, hi_deg):
    """Roll range (max - min) over the paper's Fig. 7 range at this heading (None off them)."""
    paper = PAPER_FIG7.get(float(heading))
    if paper is None:
        return None
    return (hi_deg - lo_deg) / (paper[1] - paper[0])


def fig7_check(heading, spread):
    """
    Fig. 7 comparison of a seed spread ([(seed, min, max)], ``seed_spread``) at one heading.

    Returns a dict: ratios (range / paper range per seed), min, median, max and ``passed`` (the
    median within FIG7_PASS); None off the paper's headings or without seeds.
    """
    ratios = [fig7_ratio(heading, lo, hi) for _, lo, hi in spread]
    if not ratios or ratios[0] is None:
        return None
    r = np.array(ratios)
    med = float(np.median(r))
    return {'ratios': r, 'min': float(r.min()), 'median': med, 'max': float(r.max()),
            'passed': bool(FIG7_PASS[0] <= med <= FIG7_PASS[1])}
