"""
Validation of the simulator, in the spirit of the paper's section 4.2, printed and saved.

- Wave spectral moments m0, m1, m2 of the generated elevation vs theory (Table 3 form): the record
  at an earth-fixed point over one full repeat period of the component set (every component on its
  own FFT bin), and over the paper's 80 s.
- Wave and roll spectra (figures), the roll spectrum against the linear transfer function.
- Roll decay in calm water at the service speed: natural period, equivalent damping per cycle.
- Time-step convergence of the roll (RK4, dt = 0.02 ... 0.0025 s).
- Roll ranges per heading against the paper's Fig. 7 (and their spread over seeds).
- Generator speed (simulated seconds per wall second).
"""

import pathlib
import time

import numpy as np

from roll_forecaster.sim import hydro, motion, waves
from roll_forecaster.sim import scenarios as presets
from roll_forecaster.sim.hydro import ROLL

PAPER_TABLE3 = {'m0': 0.003055, 'm1': 0.01149, 'm2': 0.049561}
PAPER_FIG7 = {150.0: (-10.0, 8.0), 120.0: (-20.0, 15.0), 90.0: (-30.0, 30.0)}
FIGURE_PREFIX = 'sim_'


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
    """Roll range over independent seeds: [(seed, min_deg, max_deg)]."""
    out = []
    for seed in seeds:
        field = waves.make_field(scenario['hs'], scenario['tp'], scenario['heading_deg'],
                                 scenario['speed'], n_components=scenario['components'], seed=seed)
        roll = np.rad2deg(motion.simulate_motion(model, field, duration).roll)
        out.append((seed, float(roll.min()), float(roll.max())))
    return out


def _fmt_e(gen, theory):
    return f'{gen:.6g} | {100 * (gen / theory - 1):+.3f} %'


def build_report(done, kg, n_spread_seeds=10, quiet=False):
    """Compute every validation quantity; returns (markdown text, data for the figures)."""

    def say(msg):
        if not quiet:
            print(f'validation: {msg}', flush=True)

    done = [(s, run) for s, run in done if s['name'].startswith('paper_')]
    if not done:
        say('running the paper preset (no paper datasets were produced in this call)')

        class _Args:
            pass
        args = _Args()
        for key, value in presets.DEFAULTS.items():
            setattr(args, key, value)
        args.kg = kg
        done = [(s, presets.run_scenario(s)) for s in presets.paper_scenarios(args)]
    scenarios = [s for s, _ in done]
    model = hydro.HullModel(kg=kg, speed=scenarios[0]['speed'])
    lines = ['# Simulator validation (generated by `simulate --validate`)', '']
    lines.append(f'Generator: {presets.GENERATOR}; {presets.STAND_IN}.')
    lines.append('')
    # ---- spectral moments
    say('spectral moments')
    rows = moments_table(scenarios)
    lines += ['## Wave spectral moments (Table 3 form)', '',
              'Generated: periodogram of the elevation at an earth-fixed point over one full '
              'repeat period of the component set (each component on its own FFT bin). '
              'Theory: eq. (16) over the same frequency band; the paper\'s "theoretical" '
              'values of Table 3 (m0 0.003055, m1 0.01149, m2 0.049561) are those of this '
              'band within 0.2 %.', '',
              '| run | comp. | record / Tp | m0 [m^2] | E % | m1 [m^2 rad/s] | E % | '
              'm2 [m^2 rad^2/s^2] | E % |',
              '|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        cells = ' | '.join(_fmt_e(g, th) for g, th in zip(r['generated'], r['theory_band']))
        lines.append(f"| {r['name']} | {r['components']} | {r['record_over_tp']:.1f} | {cells} |")
    r0 = rows[0]
    lines += ['', f"Band {r0['band'][0]:.3f}..{r0['band'][1]:.3f} omega_p. Theory over the band: "
              + ', '.join(f'm{k} {v:.6g}' for k, v in enumerate(r0['theory_band']))
              + '; over the whole spectrum: '
              + ', '.join(f'm{k} {v:.6g}' for k, v in enumerate(r0['theory_full']))
              + '; paper Table 3: ' + ', '.join(f'{k} {v}' for k, v in PAPER_TABLE3.items()) + '.',
              '', 'The same moments from only the first 80 s of each record (Hann-tapered '
              "periodogram; the components are not orthogonal over the window; the paper's "
              'CFD record was 80 s = 37 Tp):', '']
    for r in rows:
        errs = ', '.join(f'm{k} {100 * (g / th - 1):+.1f} %'
                         for k, (g, th) in enumerate(zip(r['generated_80s'], r['theory_band'])))
        lines.append(f"- {r['name']}: {errs}")
    # ---- hull and roll characteristics
    ik = model.roll_damping_components()
    crit = model.critical_roll_damping()
    lines += ['', '## Hull, stability and damping', '',
              f"- Hull: parametric KCS-like, nabla {model.hydrostatics['volume']:.4f} m^3, "
              f"Cb {model.hydrostatics['cb']:.4f}, Cw {model.hydrostatics['cw']:.3f}, "
              f"LCB {model.hydrostatics['lcb_from_aft']:.3f} m from AP, KB "
              f"{model.hydrostatics['kb']:.4f} m, BM {model.hydrostatics['bm']:.4f} m.",
              f'- KG {model.kg:.3f} m -> GM {model.gm:.4f} m; linear roll period '
              f'{model.linear_roll_period():.3f} s (x sqrt(31.599) = '
              f'{model.linear_roll_period() * np.sqrt(31.599):.1f} s full scale).',
              f'- Roll damping at the natural frequency (N m s/rad; critical {crit:.0f}): wave '
              f'(BEM) {ik.wave_bem:.1f} ({ik.wave_bem / crit:.4f}), lift {ik.lift:.1f} '
              f'({ik.lift / crit:.4f}), friction {ik.friction:.2f} ({ik.friction / crit:.4f}), '
              f'eddy quadratic {ik.eddy_quadratic:.2f} N m s^2 (equivalent at 10 deg '
              f'{ik.eddy_equivalent_10deg:.2f}, {ik.eddy_equivalent_10deg / crit:.4f}).']
    gz_angles = np.array([5, 10, 20, 30, 40, 50, 60])
    gz = model.strips.calm_gz(np.deg2rad(gz_angles))
    gz_text = ', '.join(f'{a} deg {g:.4f}' for a, g in zip(gz_angles, gz))
    lines.append(f'- GZ [m] at {gz_text}.')
    kernel_a = model.added_mass_from_kernel(0.01)
    sel = (model.omega > 1.0) & (model.omega < 9.0)
    err44 = np.max(np.abs(kernel_a[sel, ROLL, ROLL] - model.added_mass[sel, ROLL, ROLL])
                   / np.abs(model.added_mass[sel, ROLL, ROLL]))
    err22 = np.max(np.abs(kernel_a[sel, 0, 0] - model.added_mass[sel, 0, 0])
                   / np.abs(model.added_mass[sel, 0, 0]))
    lines.append(f'- Memory kernel check (Ogilvie: A(w) = A_inf - 1/w int K sin): largest error '
                 f'vs the BEM added mass over 1-9 rad/s: A44 {100 * err44:.1f} %, '
                 f'A22 {100 * err22:.1f} %.')
    # ---- roll decay
    say('roll decay')
    decays = {}
    lines += ['', '## Roll decay (calm water, service speed)', '']
    for a0 in (10.0, 20.0):
        t, roll, period, decay = roll_decay(model, a0)
        decays[a0] = (t, roll)
        zs = ', '.join(f'{a:.1f} deg: {z:.4f}' for a, z in decay[:6])
        lines.append(f'- from {a0:.0f} deg: natural period {period:.3f} s; equivalent damping '
                     f'ratio per cycle (mean amplitude: zeta) {zs}')
    # ---- dt convergence
    say('time-step convergence')
    paper90 = next(s for s in scenarios if s['heading_deg'] == 90.0)
    conv = dt_convergence(model, paper90)
    lines += ['', '## Time-step convergence (RK4, heading 90 deg, 40 s, roll)', '',
              '| dt [s] | RMS difference to dt = 0.0025 s / roll std | wall [s] |',
              '|---|---|---|']
    lines += [f'| {dt:g} | {rel:.2e} | {wall:.1f} |' for dt, rel, wall in conv]
    # ---- roll ranges
    say('roll ranges and their spread over seeds')
    lines += ['', "## Roll per heading vs the paper's Fig. 7", '',
              '| dataset | heading | roll min [deg] | roll max [deg] | roll std [deg] | '
              'paper Fig. 7 | seeds: median range | seeds: widest range |',
              '|---|---|---|---|---|---|---|---|']
    spreads = {}
    for name, heading, lo, hi, std in roll_ranges(done):
        scenario = next(s for s in scenarios if s['name'] == name)
        spread = seed_spread(model, scenario, range(100, 100 + n_spread_seeds),
                             duration=scenario['duration']) if n_spread_seeds else []
        spreads[name] = spread
        paper = PAPER_FIG7.get(float(heading))
        paper_txt = f'[{paper[0]:g}, {paper[1]:g}]' if paper else '-'
        if spread:
            widths = [hi_ - lo_ for _, lo_, hi_ in spread]
            med = spread[int(np.argsort(widths)[len(widths) // 2])]
            wide = spread[int(np.argmax(widths))]
            seed_txt = f'[{med[1]:.1f}, {med[2]:.1f}] | [{wide[1]:.1f}, {wide[2]:.1f}]'
        else:
            seed_txt = '- | -'
        lines.append(f'| {name} | {heading:g} | {lo:.1f} | {hi:.1f} | {std:.2f} | {paper_txt} | '
                     f'{seed_txt} |')
    lines += ['', f'Seeds: {n_spread_seeds} further independent seeds per heading, same length.']
    # ---- speed
    total_sim = sum(s['duration'] + 30.0 for s, _ in done)
    total_wall = sum(run['wall_seconds'] for _, run in done)
    lines += ['', '## Generator speed', '',
              f'- {len(done)} runs, {total_sim:.0f} simulated s (30 s warm-up each included) in '
              f'{total_wall:.1f} s wall (simulation, gauges and sensors; bag writing not '
              f'included): {total_sim / total_wall:.0f} simulated s per wall s on this machine.']
    data = {'done': done, 'model': model, 'rows': rows, 'decays': decays, 'conv': conv,
            'spreads': spreads}
    return '\n'.join(lines) + '\n', data


def write_figures(data, directory):
    """Write the validation figures sim_*.png into ``directory``; returns the paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    directory = pathlib.Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    done, model = data['done'], data['model']

    # time series like the paper's Fig. 7
    fig, axes = plt.subplots(len(done), 1, figsize=(10, 2.6 * len(done)), sharex=True)
    for ax, (s, run) in zip(np.atleast_1d(axes), done):
        first = ax is np.atleast_1d(axes)[0]
        ax.plot(run['imu_t'], np.rad2deg(run['roll']), 'k', lw=0.8,
                label='roll [deg]' if first else None)
        ax2 = ax.twinx()
        colours = ('tab:blue', 'tab:orange', 'tab:green')
        for g, colour in zip(('bow', 'port', 'starboard'), colours):
            ax2.plot(run['gauge_t'], run['gauges'][g], color=colour, lw=0.5, alpha=0.8,
                     label=f'wave {g} [m]' if first else None)
        ax.set_ylabel('roll [deg]')
        ax2.set_ylabel('elevation [m]')
        ax.set_title(f"{s['name']}: heading {s['heading_deg']:g} deg", fontsize=9)
    np.atleast_1d(axes)[-1].set_xlabel('t [s] (model scale)')
    fig.legend(loc='upper right', fontsize=7, ncol=4)
    fig.tight_layout()
    paths.append(directory / f'{FIGURE_PREFIX}datasets.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # wave spectrum (paper Fig. 8)
    s0 = done[0][0]
    field = waves.make_field(s0['hs'], s0['tp'], s0['heading_deg'], s0['speed'],
                             n_components=s0['components'], seed=s0['seed'])
    period = field.repeat_period
    n = int(np.ceil(period / 0.01))
    t_full = np.arange(n) * (period / n)
    _, om, spec = waves.periodogram_moments(t_full, field.elevation_fixed(t_full))
    w = np.linspace(0.5, 12, 600)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(om, spec, color='tab:blue', lw=0.8, label=f'generated ({len(field.omega)} components)')
    ax.plot(w, waves.pm_spectrum(w, s0['hs'], s0['tp']), 'k--', label='PM, eq. (15)')
    ax.set_xlim(0, 12)
    ax.set_xlabel('omega [rad/s]')
    ax.set_ylabel('S [m^2 s/rad]')
    ax.set_title(f"Wave spectrum, Hs {s0['hs']} m, Tp {s0['tp']} s", fontsize=9)
    ax.legend()
    fig.tight_layout()
    paths.append(directory / f'{FIGURE_PREFIX}wave_spectrum.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # roll spectra vs linear transfer function
    fig, axes = plt.subplots(1, len(done), figsize=(4 * len(done), 3.4))
    for ax, (s, run) in zip(np.atleast_1d(axes), done):
        om, sp = welch(run['roll'], run['imu_t'][1] - run['imu_t'][0])
        grid = np.linspace(0.05, 10, 200)
        lin = linear_roll_spectrum(model, s['hs'], s['tp'], s['heading_deg'], s['speed'], grid)
        ax.plot(om, sp, 'k', lw=0.8, label='time domain')
        ax.plot(grid, lin, 'tab:red', lw=0.8, label='linear RAO x wave')
        ax.axvline(2 * np.pi / model.linear_roll_period(), color='grey', ls=':', lw=0.8)
        ax.set_xlim(0, 8)
        ax.set_xlabel('encounter omega [rad/s]')
        ax.set_title(f"roll, heading {s['heading_deg']:g} deg", fontsize=9)
    np.atleast_1d(axes)[0].set_ylabel('S_roll [rad^2 s/rad]')
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    paths.append(directory / f'{FIGURE_PREFIX}roll_spectra.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # roll decay
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    for a0, (t, roll) in data['decays'].items():
        ax.plot(t, roll, lw=0.8, label=f'from {a0:g} deg')
    ax.set_xlabel('t [s]')
    ax.set_ylabel('roll [deg]')
    ax.set_title(f'Roll decay, calm water, U = {model.speed} m/s', fontsize=9)
    ax.legend()
    fig.tight_layout()
    paths.append(directory / f'{FIGURE_PREFIX}roll_decay.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # hydrodynamics: roll added inertia, damping, kernel, GZ
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    axes[0].plot(model.omega, model.added_mass[:, ROLL, ROLL], 'o-', ms=2, label='A44 (BEM)')
    axes[0].plot(model.omega, model.damping[:, ROLL, ROLL], 's-', ms=2, label='B44 (BEM)')
    axes[0].axvline(hydro.OMEGA_TRUST, color='grey', ls=':', lw=0.8)
    axes[0].set_xlabel('omega [rad/s]')
    axes[0].set_title('roll about G (KG %.2f m)' % model.kg, fontsize=9)
    axes[0].legend(fontsize=7)
    kernel = model.retardation_kernel(0.01)
    tk = np.arange(len(kernel)) * 0.01
    axes[1].plot(tk, kernel[:, ROLL, ROLL], label='K44')
    axes[1].plot(tk, kernel[:, 0, ROLL] / 10, label='K24 / 10')
    axes[1].set_xlim(0, 8)
    axes[1].set_xlabel('t [s]')
    axes[1].set_title('radiation memory kernels', fontsize=9)
    axes[1].legend(fontsize=7)
    angles = np.linspace(0, 70, 71)
    axes[2].plot(angles, model.strips.calm_gz(np.deg2rad(angles)), label='GZ (hull sections)')
    axes[2].plot(angles, model.gm * np.sin(np.deg2rad(angles)), '--', label='GM sin(phi)')
    axes[2].set_xlabel('heel [deg]')
    axes[2].set_ylabel('GZ [m]')
    axes[2].set_title('calm-water GZ', fontsize=9)
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    paths.append(directory / f'{FIGURE_PREFIX}hydrodynamics.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def main_report(done, figures=None, report=None, kg=0.25, quiet=False, n_spread_seeds=10):
    """Print the validation report; optionally write it (markdown) and the figures."""
    text, data = build_report(done, kg, n_spread_seeds=n_spread_seeds, quiet=quiet)
    print(text)
    if report is not None:
        pathlib.Path(report).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(report).write_text(text)
    if figures is not None:
        for path in write_figures(data, figures):
            if not quiet:
                print(f'validation: wrote {path}')
    return text
