"""
Time-domain ship motions: the Cummins equation for sway, heave, roll and pitch, integrated by RK4.

    (M + A_inf) x'' + int_0^t K(t - s) x'(s) ds + B_v(x') + C x + R(x, t) = F_exc(t)

- ``M`` rigid-body mass at G, ``A_inf`` infinite-frequency added mass, ``K`` the radiation
  memory kernel from the BEM damping (``hydro.HullModel.retardation_kernel``): the hydrodynamic
  memory, sway-roll and heave-pitch coupled;
- ``B_v``: viscous roll damping, linear (friction + lift) plus quadratic (eddy making), and the
  damping of a weak course-keeping sway spring;
- ``C``: linear heave/pitch hydrostatics and the course-keeping sway spring; the roll restoring
  ``R`` is nonlinear: section integrals of the actual hull at the actual heel, heave, pitch
  and local
  wave elevation along the hull (GZ curve + parametric excitation), ``restoring.RestoringStrips``;
- ``F_exc``: linear wave excitation (Froude-Krylov + diffraction, zero-speed BEM at the wave
  frequency) with the time dependence of the encounter frequency.

The convolution runs over the kernel's length (20 s) with the trapezoid rule on the step grid;
within an RK4 step the past part is frozen and the current velocity enters through K(0).
A warm-up before t = 0 (excitation ramped in) removes the start transient from the record.
"""

from dataclasses import dataclass

import numpy as np

from roll_forecaster.sim.change import ChangingSea
from roll_forecaster.sim.hydro import HEAVE, interp_matrix, PITCH, ROLL, SWAY
from roll_forecaster.sim.ship import GRAVITY
from roll_forecaster.sim.waves import synthesize


@dataclass
class MotionResult:
    """Motions at G on the step grid: t [N] (s), position q and velocity v [N, 4], accel [N, 4]."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    wall_seconds: float = 0.0

    @property
    def roll(self):
        """Roll angle, rad."""
        return self.q[:, ROLL]

    @property
    def pitch(self):
        """Pitch angle, rad."""
        return self.q[:, PITCH]

    def angular_velocity_body(self):
        """Body-axis angular velocity [N, 3] (yaw held at zero), rad/s."""
        phi = self.q[:, ROLL]
        p, q = self.v[:, ROLL], self.v[:, PITCH]
        return np.stack([p, np.cos(phi) * q, -np.sin(phi) * q], axis=1)

    def specific_force_body(self):
        """Accelerometer reading at G in body axes [N, 3] (m/s^2): R^T (a_earth + g e_z)."""
        phi, theta = self.q[:, ROLL], self.q[:, PITCH]
        ay, az = self.a[:, SWAY], self.a[:, HEAVE] + GRAVITY
        sp, cp, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
        # R = Ry(theta) Rx(phi) (yaw 0); R^T (0, ay, az)
        fx = -st * az
        fy = cp * ay + sp * ct * az
        fz = -sp * ay + cp * ct * az
        return np.stack([fx, fy, fz], axis=1)


@dataclass
class MotionOptions:
    """Switches of the physics (all on by default) and the integration step."""

    dt: float = 0.01
    warmup: float = 30.0  # s simulated before t = 0 (excitation ramped in over the first third)
    nonlinear_restoring: bool = True  # GZ curve instead of GM phi
    parametric: bool = True  # wave profile, heave and pitch change the roll restoring
    memory: bool = True  # radiation memory (else constant damping at the roll natural frequency)
    smith: bool = True  # depth attenuation of the wave pressure in the restoring
    sway_fixed: bool = False  # restrain sway (a towed model free in heave, roll and pitch only)


def _excitation(model, field, t):
    """Return the wave excitation [len(t), 4] of ``field`` at times ``t``."""
    ex = model.excitation_transfer(field.omega, field.mu)
    return synthesize(t, field.omega_e, field.complex_amplitudes()[:, None] * ex)


def _wave_levels(model, field, t, opt):
    """
    Return the wave levels [len(t), S] along the hull's strips at the stage times ``t``.

    Synthesised at the full steps (even indices, ``t`` of odd length), the half steps between
    them interpolated; zero without the parametric roll restoring.
    """
    strips = model.strips
    n_s = len(strips.x)
    zeta = np.zeros((len(t), n_s))
    if not opt.parametric:
        return zeta
    phase = np.exp(1j * field.spatial_phase(strips.x, np.zeros(n_s))).T  # [N, S]
    att = np.exp(-field.k * model.ship.draft / 2.0) if opt.smith else np.ones_like(field.k)
    c = field.complex_amplitudes()
    zeta[::2] = synthesize(t[::2], field.omega_e, (c * att)[:, None] * phase)
    zeta[1::2] = 0.5 * (zeta[:-1:2] + zeta[2::2])
    return zeta


def simulate_motion(model, field, duration, options=None, initial_roll=0.0, progress=None):
    """
    Integrate the motions for ``duration`` seconds of the record (plus the warm-up).

    ``field`` may be None (calm water: roll decay from ``initial_roll``), a ``WaveField`` or a
    ``change.ChangingSea`` (a sea that changes partway). Returns a MotionResult on t = 0, dt,
    ..., duration.
    """
    import time

    opt = options or MotionOptions()
    dt = float(opt.dt)
    started = time.time()
    warm = 0.0 if field is None else float(opt.warmup)
    n_warm = int(round(warm / dt))
    n_rec = int(round(duration / dt))
    n = n_warm + n_rec
    t_half = (np.arange(2 * n + 1) * 0.5 - n_warm) * dt  # stage times, record time axis
    strips = model.strips
    xs_rel = strips.x - model.x_g
    n_s = len(strips.x)

    # wave-driven inputs at every stage time: excitation [4] and strip wave levels [S]
    if field is not None:
        ramp_len = max(warm / 3.0, 1e-9)
        ramp = np.clip((t_half + n_warm * dt) / ramp_len, 0.0, 1.0)
        ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
        if isinstance(field, ChangingSea):  # a sea that changes: its knots, interpolated
            force = field.combine(t_half, lambda f, t: _excitation(model, f, t))
            zeta = field.combine(t_half, lambda f, t: _wave_levels(model, f, t, opt), even=True)
        else:
            force = _excitation(model, field, t_half)
            zeta = _wave_levels(model, field, t_half, opt)
        force *= ramp[:, None]
        zeta *= ramp[:, None]
    else:
        force = np.zeros((len(t_half), 4))
        zeta = np.zeros((len(t_half), n_s))

    stiffness = model.stiffness + model.course_keeping_stiffness()
    linear_c44 = stiffness[ROLL, ROLL]
    stiffness = stiffness.copy()
    stiffness[ROLL, ROLL] = 0.0
    damping = model.course_keeping_damping().copy()
    damping[ROLL, ROLL] += model.roll_damping_linear()
    b_quad = model.roll_damping_components().eddy_quadratic
    if opt.memory:
        kernel = model.retardation_kernel(dt)
        inertia = model.mass + model.added_mass_inf
    else:
        w_n = np.array([2 * np.pi / model.linear_roll_period()])
        kernel = np.zeros((2, 4, 4))
        inertia = model.mass + interp_matrix(w_n, model.omega, model.added_mass)[0]
        damping = damping + interp_matrix(w_n, model.omega, model.damping)[0]
    if opt.sway_fixed:
        inv_inertia = np.zeros((4, 4))
        inv_inertia[1:, 1:] = np.linalg.inv(inertia[1:, 1:])
    else:
        inv_inertia = np.linalg.inv(inertia)
    n_k = len(kernel)
    k0 = 0.5 * dt * kernel[0]
    # past part of the convolution: dt * sum_{l=1}^{L-1} K_l v_{n-l}, as one matrix product on a
    # zero-padded history (rows oldest..newest)
    k_past = dt * np.transpose(kernel[1:][::-1], (1, 0, 2)).reshape(4, -1)  # [4, (L-1)*4]
    history = np.zeros((n + n_k, 4))

    def roll_moment(k, q):
        phi = q[ROLL]
        if not opt.nonlinear_restoring:
            return -linear_c44 * phi
        if opt.parametric:
            h = zeta[k] - q[HEAVE] + xs_rel * q[PITCH]
        else:
            h = np.zeros(n_s)
        return strips.moment_in_waves(h, phi)

    def accel(k, q, v, past):
        f = force[k] - past - k0 @ v - stiffness @ q - damping @ v
        f[ROLL] += roll_moment(k, q) - b_quad * abs(v[ROLL]) * v[ROLL]
        return inv_inertia @ f

    q = np.zeros(4)
    v = np.zeros(4)
    q[ROLL] = initial_roll
    out_q = np.empty((n_rec + 1, 4))
    out_v = np.empty((n_rec + 1, 4))
    out_a = np.empty((n_rec + 1, 4))
    report = max(1, n // 20)
    for step in range(n + 1):
        row = n_k - 1 + step
        history[row] = v
        past = k_past @ history[row - n_k + 1:row].ravel() if n_k > 1 else np.zeros(4)
        k = 2 * step
        a1 = accel(k, q, v, past)
        if step >= n_warm:
            i = step - n_warm
            out_q[i], out_v[i], out_a[i] = q, v, a1
        if step == n:
            break
        q2, v2 = q + 0.5 * dt * v, v + 0.5 * dt * a1
        a2 = accel(k + 1, q2, v2, past)
        q3, v3 = q + 0.5 * dt * v2, v + 0.5 * dt * a2
        a3 = accel(k + 1, q3, v3, past)
        q4, v4 = q + dt * v3, v + dt * a3
        a4 = accel(k + 2, q4, v4, past)
        q = q + dt / 6.0 * (v + 2 * v2 + 2 * v3 + v4)
        v = v + dt / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        if not np.all(np.isfinite(q)) or abs(q[ROLL]) > strips.phi[-1]:
            raise FloatingPointError(
                f'motion diverged at t = {t_half[k]:.2f} s (roll {np.rad2deg(q[ROLL]):.0f} deg)')
        if progress is not None and step % report == 0:
            progress(step / n)
    t = np.arange(n_rec + 1) * dt
    return MotionResult(t=t, q=out_q, v=out_v, a=out_a, wall_seconds=time.time() - started)
