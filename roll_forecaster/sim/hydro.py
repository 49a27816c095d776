"""
Hydrodynamic model of the KCS-like hull: BEM coefficients, memory kernels, damping and restoring.

Everything here is derived from the shipped BEM file (``data/kcs_bem.npz``, see ``bem``) and the
hull geometry (``hull``); nothing is scaled by a tuning factor except one labelled calibration,
``ROLL_EXCITATION_GAIN`` (the roll excitation in bow-quartering seas, see its comment).
Degrees of freedom, in this order, at the centre of gravity G = (x_G, 0, KG - T) in base_link:
sway (m, +y to port), heave (m, +z up), roll (rad, starboard down +), pitch (rad, bow down +).

- Re-referencing: the BEM ran about (x_G, 0, 0); for a rotation centre d = z_G below/above it the
  sway-roll block transforms with T = [[1, d], [0, 1]]: A' = T^T A T, F' = T^T F (heave-pitch are
  unchanged: a vertical shift of the pitch axis only couples surge, not modelled).
- Radiation memory (Cummins): K(t) = 2/pi * int_0^inf B(omega) cos(omega t) d omega, with the BEM
  damping up to ``OMEGA_TRUST`` and an omega^-3 tail above it.
- Viscous roll damping, Ikeda's component method at forward speed: skin friction (Kato, with
  Ikeda's speed correction), eddy making (the Kawahara-Maekawa-Ikeda simplified formula for C_R,
  with Ikeda's forward-speed reduction) as a quadratic term, and lift damping (Ikeda, Himeno &
  Tanaka 1978) as a linear term. Wave damping comes from the BEM (the memory kernel). No bilge
  keels.
- Roll restoring: the GZ curve and its change in waves, from the hull's sections
  (``restoring.RestoringStrips``).
"""

from dataclasses import dataclass
from functools import lru_cache
import pathlib

import numpy as np

from roll_forecaster.sim import hull
from roll_forecaster.sim.restoring import RestoringStrips
from roll_forecaster.sim.ship import GRAVITY, KCS_MODEL, WATER_DENSITY

DATA_FILE = pathlib.Path(__file__).resolve().parent / 'data' / 'kcs_bem.npz'
SWAY, HEAVE, ROLL, PITCH = range(4)
OMEGA_TRUST = 9.5  # rad/s: above it the 2k-panel mesh is too coarse (panel > wavelength/8)
KINEMATIC_VISCOSITY = 1.14e-6  # m^2/s, fresh water ~15 C
KYY_OVER_LPP = 0.25  # pitch radius of gyration (not in the paper; the usual 0.25 Lpp)
# Labelled calibration (not physics): gain on the linear roll wave excitation moment against the
# wave heading (deg, folded to 0..180; linear in between, 1 at and below 90 deg). The physics
# (BEM excitation, Ikeda damping, nonlinear restoring with parametric excitation) leaves the 80 s
# roll range at 150 deg at about 0.6 of the paper's Fig. 7 while 90 and 120 deg match; this gain
# closes that residual. Printed by the validation report; docs/simulator.md, "Calibration".
ROLL_EXCITATION_GAIN = ((90.0, 1.0), (120.0, 1.0), (150.0, 1.45), (180.0, 1.45))


@lru_cache(maxsize=4)
def load_bem(path=DATA_FILE):
    """Load the BEM arrays as a dict (read once)."""
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


def _interp_complex(x_grid, values, x):
    """Interpolate complex ``values[len(x_grid), ...]`` at ``x`` (magnitude, unwrapped phase)."""
    mag = np.abs(values)
    phase = np.unwrap(np.angle(values), axis=0)
    x = np.asarray(x, dtype=float)
    flat_mag = mag.reshape(len(x_grid), -1)
    flat_phase = phase.reshape(len(x_grid), -1)
    out_mag = np.stack([np.interp(x, x_grid, flat_mag[:, j], left=0.0, right=0.0)
                        for j in range(flat_mag.shape[1])], axis=-1)
    out_phase = np.stack([np.interp(x, x_grid, flat_phase[:, j])
                          for j in range(flat_phase.shape[1])], axis=-1)
    out = out_mag * np.exp(1j * out_phase)
    return out.reshape(x.shape + values.shape[1:])


def _mirror_heading(mu):
    """Map directions to [0, 180] deg; True where the wave comes from starboard (mirrored)."""
    deg = np.mod(np.rad2deg(np.asarray(mu, dtype=float)), 360.0)
    mirrored = deg > 180.0
    return np.where(mirrored, 360.0 - deg, deg), mirrored


@dataclass
class Ikeda:
    """Roll damping components (N m s / rad) at the roll natural frequency and ship speed."""

    friction: float
    lift: float
    eddy_quadratic: float  # N m s^2 / rad^2: moment = eddy_quadratic |p| p
    eddy_equivalent_10deg: float
    wave_bem: float


class HullModel:
    """Mass, BEM hydrodynamics, damping and restoring of the ship for one KG."""

    def __init__(self, kg=0.217, speed=KCS_MODEL.speed, ship=KCS_MODEL, bem_path=DATA_FILE,
                 kernel_duration=20.0, n_strips=21, calibrated=True):
        self.ship = ship
        self.calibrated = bool(calibrated)
        self.kg = float(kg)
        self.speed = float(speed)
        self.form = hull.kcs_like()
        self.hydrostatics = self.form.hydrostatics()
        self.z_g = self.kg - ship.draft  # G relative to the calm waterline (negative: below)
        self.x_g = ship.lcg_from_aft - ship.lpp / 2
        self.gm = self.hydrostatics['kb'] + self.hydrostatics['bm'] - self.kg
        bem = load_bem(str(bem_path))
        self.bem = bem
        self.omega = bem['omega']
        self.mu_deg = bem['mu_deg']
        d = self.z_g - float(bem['rotation_center'][2])
        t = np.eye(4)
        t[SWAY, ROLL] = d
        self.transform = t
        self.added_mass = np.einsum('ji,wjk,kl->wil', t, bem['added_mass'], t)
        self.damping = np.einsum('ji,wjk,kl->wil', t, bem['damping'], t)
        self.added_mass_inf = t.T @ bem['added_mass_inf'] @ t
        self.excitation = np.einsum('ji,whj->whi', t, bem['excitation'])
        self.radiated = np.einsum('wjg,jk->wkg', bem['radiated_elevation'], t)  # [w, dof, gauge]
        self.diffracted = bem['diffracted_elevation']  # [w, mu, gauge]
        m = ship.mass
        self.mass = np.diag([m, m, m * (ship.kxx_over_beam * ship.beam) ** 2,
                             m * (KYY_OVER_LPP * ship.lpp) ** 2])
        self.stiffness = self._linear_stiffness()
        self.kernel_dt = None
        self.kernel_duration = kernel_duration
        self.strips = RestoringStrips(self.form, self.z_g, n_strips=n_strips)
        self.ikeda = None

    # ----- linear hydrostatics -------------------------------------------------------------
    def _linear_stiffness(self):
        h = self.hydrostatics
        rho_g = WATER_DENSITY * GRAVITY
        x = np.linspace(-self.ship.lpp / 2, self.ship.lpp / 2, 801)
        b2 = 2.0 * self.form.waterline_half_breadth(x)
        c = np.zeros((4, 4))
        c[HEAVE, HEAVE] = rho_g * np.trapezoid(b2, x)
        c[HEAVE, PITCH] = c[PITCH, HEAVE] = -rho_g * np.trapezoid(b2 * (x - self.x_g), x)
        c[PITCH, PITCH] = rho_g * (np.trapezoid(b2 * (x - self.x_g) ** 2, x)
                                   + h['volume'] * (h['kb'] - self.kg))
        c[ROLL, ROLL] = rho_g * h['volume'] * self.gm  # linear value (the model uses the GZ curve)
        return c

    def linear_roll_period(self):
        """Undamped linear roll natural period (s) with the BEM added inertia at that frequency."""
        period = 2.0
        for _ in range(20):
            w = 2 * np.pi / period
            a44 = np.interp(w, self.omega, self.added_mass[:, ROLL, ROLL])
            period = 2 * np.pi * \
                np.sqrt((self.mass[ROLL, ROLL] + a44) / self.stiffness[ROLL, ROLL])
        return float(period)

    # ----- radiation memory ------------------------------------------------------------------
    def damping_extended(self, w):
        """B(omega) [len(w), 4, 4]: BEM values up to OMEGA_TRUST, omega^-3 tail above, 0 at 0."""
        w = np.asarray(w, dtype=float)
        grid = np.concatenate([[0.0], self.omega[self.omega <= OMEGA_TRUST]])
        vals = np.concatenate([np.zeros((1, 4, 4)), self.damping[self.omega <= OMEGA_TRUST]])
        out = np.empty((len(w), 4, 4))
        for i in range(4):
            for j in range(4):
                out[:, i, j] = np.interp(w, grid, vals[:, i, j])
        top = grid[-1]
        above = w > top
        out[above] = vals[-1][None] * (top / w[above])[:, None, None] ** 3
        return out

    def retardation_kernel(self, dt):
        """
        K(t) [L, 4, 4] at t = 0, dt, ..., kernel_duration (cached per dt).

        B(omega) is piecewise linear between the BEM frequencies (and on a fine grid along the
        omega^-3 tail up to 80 rad/s), so the cosine transform is integrated exactly per segment.
        """
        if self.kernel_dt == dt:
            return self._kernel
        t = np.arange(0.0, self.kernel_duration + 0.5 * dt, dt)
        grid = np.concatenate([[0.0], self.omega[self.omega <= OMEGA_TRUST]])
        w = np.concatenate([grid, np.geomspace(grid[-1], 80.0, 200)[1:]])
        b = self.damping_extended(w).reshape(len(w), 16)
        w0, w1 = w[:-1], w[1:]
        slope = (b[1:] - b[:-1]) / (w1 - w0)[:, None]
        kernel = np.empty((len(t), 16))
        kernel[0] = np.sum(0.5 * (b[1:] + b[:-1]) * (w1 - w0)[:, None], axis=0)
        tt = t[1:, None]
        s1, s0 = np.sin(w1[None] * tt), np.sin(w0[None] * tt)
        c1, c0 = np.cos(w1[None] * tt), np.cos(w0[None] * tt)
        # int_{w0}^{w1} (b0 + s (w - w0)) cos(w t) dw = [B sin(wt)/t + s cos(wt)/t^2]_{w0}^{w1}
        kernel[1:] = ((s1 / tt) @ b[1:] - (s0 / tt) @ b[:-1]
                      + ((c1 - c0) / tt ** 2) @ slope)
        kernel = 2.0 / np.pi * kernel.reshape(len(t), 4, 4)
        # fade the last second out so the truncation adds no ringing
        taper = np.clip((self.kernel_duration - t) / 1.0, 0.0, 1.0)
        kernel *= taper[:, None, None]
        self.kernel_dt, self._kernel = dt, kernel
        return kernel

    def added_mass_from_kernel(self, dt=0.01):
        """Ogilvie's relation A(w) = A_inf - 1/w int K(t) sin(w t) dt at the BEM frequencies."""
        kernel = self.retardation_kernel(dt)
        t = np.arange(len(kernel)) * dt
        s = np.sin(np.outer(self.omega, t))
        return self.added_mass_inf[None] - np.trapezoid(
            s[:, :, None, None] * kernel[None], t, axis=1) / self.omega[:, None, None]

    # ----- excitation and gauge transfers ----------------------------------------------------
    def excitation_transfer(self, omega, mu, calibrated=None):
        """
        Complex excitation per unit incident amplitude [N, 4] (exp(-i w t), origin phase).

        The BEM's; with ``calibrated`` (default: the model's setting) the roll moment is scaled
        by ``roll_excitation_gain`` (the labelled calibration ``ROLL_EXCITATION_GAIN``).
        """
        heading, mirrored = _mirror_heading(mu)
        out = np.empty((len(omega), 4), dtype=complex)
        by_w = _interp_complex(self.omega, self.excitation, omega)  # [N, H, 4]
        for i in range(len(omega)):
            out[i] = _interp_heading(self.mu_deg, by_w[i], heading[i])
        out[mirrored] *= np.array([-1, 1, -1, 1])
        if self.calibrated if calibrated is None else calibrated:
            out[:, ROLL] *= roll_excitation_gain(heading)
        return out

    def diffraction_transfer(self, omega, mu):
        """Diffracted elevation per unit incident amplitude at the gauges [N, 3]."""
        heading, mirrored = _mirror_heading(mu)
        by_w = _interp_complex(self.omega, self.diffracted, omega)  # [N, H, 3]
        out = np.empty((len(omega), 3), dtype=complex)
        for i in range(len(omega)):
            out[i] = _interp_heading(self.mu_deg, by_w[i], heading[i])
        out[mirrored] = out[mirrored][:, [0, 2, 1]]
        return out

    def radiation_transfer(self, omega):
        """Radiated elevation at the gauges per unit motion of each dof [N, 4, 3]."""
        return _interp_complex(self.omega, self.radiated, omega)

    def linear_response(self, omega_e, force, roll_damping=None):
        """
        Motion amplitudes [N, 4] for complex forces [N, 4] at encounter frequencies (any sign).

        Zero-speed coefficients at |omega_e|; negative encounter frequencies are handled by
        conjugation. ``roll_damping``: extra linear roll damping (the equivalent viscous value).
        """
        omega_e = np.asarray(omega_e, dtype=float)
        w = np.abs(omega_e)
        neg = omega_e < 0
        a = interp_matrix(w, self.omega, self.added_mass)
        b = interp_matrix(w, self.omega, self.damping)
        if roll_damping is None:
            roll_damping = self.roll_damping_equivalent(np.deg2rad(5.0))
        b = b.copy()
        b[:, ROLL, ROLL] += roll_damping
        c = self.stiffness + self.course_keeping_stiffness()
        z = (-(w ** 2)[:, None, None] * (self.mass[None] + a)
             - 1j * w[:, None, None] * b + c[None])
        f = np.where(neg[:, None], np.conj(force), force)
        x = np.linalg.solve(z, f[..., None])[..., 0]
        return np.where(neg[:, None], np.conj(x), x)

    # ----- course keeping (weak sway spring), damping ----------------------------------------
    def course_keeping_stiffness(self, period=40.0):
        """Return a weak sway spring for course keeping (the free ship has no sway restoring)."""
        c = np.zeros((4, 4))
        c[SWAY, SWAY] = (self.mass[SWAY, SWAY] + self.added_mass[0,
                         SWAY, SWAY]) * (2 * np.pi / period) ** 2
        return c

    def course_keeping_damping(self, period=40.0, zeta=0.7):
        """Damping of the course-keeping spring."""
        b = np.zeros((4, 4))
        mass = self.mass[SWAY, SWAY] + self.added_mass[0, SWAY, SWAY]
        b[SWAY, SWAY] = 2 * zeta * mass * 2 * np.pi / period
        return b

    def roll_damping_components(self):
        """Ikeda's components at the linear roll natural frequency (see the module docstring)."""
        if self.ikeda is not None:
            return self.ikeda
        s = self.ship
        rho = WATER_DENSITY
        w = 2 * np.pi / self.linear_roll_period()
        lpp, beam, draft = s.lpp, s.beam, s.draft
        cb = self.hydrostatics['cb']
        cm = self.form.cm
        bd = beam / draft
        og = -self.z_g  # Ikeda's OG: still water level to G, positive downward
        ogd = og / draft
        u = self.speed
        # skin friction (Kato) with Ikeda's forward-speed correction; Cf at 10 deg amplitude
        phi_a = np.deg2rad(10.0)
        r_f = draft * ((0.887 + 0.145 * cb) * (1.7 + cb * bd) - 2.0 * ogd) / np.pi
        s_f = lpp * (1.75 * draft + cb * beam)
        period = 2 * np.pi / w
        c_f = 1.328 * (3.22 * r_f ** 2 * phi_a ** 2 / (period * KINEMATIC_VISCOSITY)) ** -0.5
        b_f0 = 4.0 / (3.0 * np.pi) * rho * s_f * r_f ** 3 * phi_a * w * c_f
        b_f = b_f0 * (1.0 + 4.1 * u / (w * lpp))
        # eddy making: C_R of the simplified formula, B_E = 4/(3 pi) rho L d^4 w phi_a C_R at zero
        # speed (equivalent linear), reduced at speed by (0.04 K)^2 / (1 + (0.04 K)^2), K = w L / U
        fe1 = (-0.0182 * cb + 0.0155) * (bd - 1.8) ** 3
        fe2 = -79.414 * cb ** 4 + 215.695 * cb ** 3 - 215.883 * cb ** 2 + 93.894 * cb - 14.848
        be1 = ((3.98 * cb - 5.1525) * (-0.2 * bd + 1.6) * ogd
               * ((0.9717 * cb ** 2 - 1.55 * cb + 0.723) * ogd + 0.04567 * cb + 0.9408))
        be2 = (0.25 * ogd + 0.95) * ogd - 219.2 * cb ** 3 + 443.7 * cb ** 2 - 283.3 * cb + 59.6
        be3 = -15.0 * cb * bd + 46.5 * cb + 11.2 * bd - 28.6
        c_r = (fe1 + fe2) * np.exp(be1 + be2 * cm ** be3)
        k_red = 0.04 * w * lpp / u if u > 0 else np.inf
        speed_factor = 1.0 if not np.isfinite(k_red) else k_red ** 2 / (1.0 + k_red ** 2)
        # equivalent linear B_E = (8 / 3 pi) w phi_a B_q  ->  B_q = 4/(3 pi) rho L
        # d^4 C_R * 3 pi / 8
        b_q = 0.5 * rho * lpp * draft ** 4 * c_r * speed_factor
        # lift (Ikeda, Himeno & Tanaka): linear in U
        kappa = 0.0 if cm <= 0.92 else (0.1 if cm <= 0.97 else 0.3)
        k_n = 2 * np.pi * draft / lpp + kappa * (4.1 * beam / lpp - 0.045)
        l_o, l_r = 0.3 * draft, 0.5 * draft
        b_l = (0.5 * rho * lpp * draft * u * k_n * l_o * l_r
               * (1.0 - 1.4 * og / l_r + 0.7 * og ** 2 / (l_o * l_r)))
        b_w = float(np.interp(w, self.omega, self.damping[:, ROLL, ROLL]))
        self.ikeda = Ikeda(friction=float(b_f), lift=float(b_l), eddy_quadratic=float(b_q),
                           eddy_equivalent_10deg=float(8 / (3 * np.pi) * w * phi_a * b_q),
                           wave_bem=b_w)
        return self.ikeda

    def roll_damping_linear(self):
        """Viscous linear roll damping (friction + lift), N m s / rad."""
        c = self.roll_damping_components()
        return c.friction + c.lift

    def roll_damping_equivalent(self, amplitude):
        """Equivalent linear viscous roll damping at a roll amplitude (rad)."""
        c = self.roll_damping_components()
        w = 2 * np.pi / self.linear_roll_period()
        return c.friction + c.lift + 8 / (3 * np.pi) * w * amplitude * c.eddy_quadratic

    def critical_roll_damping(self):
        """2 sqrt(C44 (I44 + A44)) at the natural frequency."""
        w = 2 * np.pi / self.linear_roll_period()
        a44 = np.interp(w, self.omega, self.added_mass[:, ROLL, ROLL])
        return 2 * np.sqrt(self.stiffness[ROLL, ROLL] * (self.mass[ROLL, ROLL] + a44))


def roll_excitation_gain(heading_deg, table=ROLL_EXCITATION_GAIN):
    """Calibration gain on the roll excitation at wave headings (deg, any; folded to 0..180)."""
    folded, _ = _mirror_heading(np.deg2rad(np.asarray(heading_deg, dtype=float)))
    grid, gain = zip(*table)
    return np.interp(folded, grid, gain, left=1.0, right=gain[-1])


def interp_matrix(w, grid, values):
    """Interpolate ``values[len(grid), 4, 4]`` at frequencies ``w``: [len(w), 4, 4]."""
    out = np.empty((len(w), 4, 4))
    for i in range(4):
        for j in range(4):
            out[:, i, j] = np.interp(w, grid, values[:, i, j])
    return out


def _interp_heading(mu_grid, values, heading):
    """Linear interpolation of complex ``values[H, ...]`` over headings (deg)."""
    j = int(np.clip(np.searchsorted(mu_grid, heading) - 1, 0, len(mu_grid) - 2))
    f = (heading - mu_grid[j]) / (mu_grid[j + 1] - mu_grid[j])
    return (1 - f) * values[j] + f * values[j + 1]
