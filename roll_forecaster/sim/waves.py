"""
Irregular waves: PM spectrum by superposition of regular components (paper eqs. 13-15).

Conventions (paper, section 4.1): the wave heading ``mu`` is where the waves come from relative to
the ship's course, 180 deg = head seas, 90 deg = from port, 0 deg = following seas. In the
ship frame
(base_link, x forward, y to port) a component travels in the direction ``beta = -mu``. The ship
moves at speed ``U`` along +x, so a point fixed in the ship frame sees

    zeta(t; x, y) = sum_i a_i cos(omega_e,i t - k_i (x cos mu_i - y sin mu_i) + eps_i),
    omega_e = omega - k U cos mu,  k = omega^2 / g (deep water).

Components sit at equal frequency intervals ``omega_i = j_i * d_omega`` (integer ``j_i``), so the
record repeats only after ``2 pi / d_omega`` and a record of exactly that length holds every
component on its own FFT bin (used to check the spectral moments). Amplitudes follow eq. (14),
``a_i = sqrt(2 S(omega_i) d_omega)``; phases are uniform in [-pi, pi) from a seeded generator.
Short-crested seas give each frequency component its own direction, drawn from the cos-2s
spreading function (single-summation model: no phase locking, the elevation at any point keeps
the point spectrum, and points apart see partly independent seas).
"""

from dataclasses import dataclass
import math

import numpy as np

from roll_forecaster.sim.ship import GRAVITY

# Band of the components, in units of the peak frequency: it reproduces the "theoretical" spectral
# moments of the paper's Table 3 (m0 0.003055, m1 0.01149, m2 0.049561) within 0.2 %.
BAND = (2.0 / 3.0, 6.0)


def pm_spectrum(omega, hs, tp):
    """Pierson-Moskowitz spectrum S(omega), m^2 s/rad (paper eq. 15)."""
    omega = np.asarray(omega, dtype=float)
    wp = 2.0 * np.pi / tp
    with np.errstate(divide='ignore', over='ignore', invalid='ignore'):
        s = 5.0 / 16.0 * hs ** 2 * wp ** 4 * omega ** -5.0 * np.exp(-1.25 * (omega / wp) ** -4.0)
    return np.where(omega > 0, s, 0.0)


def spectral_moment(k, hs, tp, lo=0.0, hi=np.inf, n=20001):
    """m_k = integral of omega^k S(omega) over [lo, hi] (theory; eq. 16)."""
    wp = 2.0 * np.pi / tp
    lo = max(lo, 0.05 * wp)
    hi = min(hi, 200.0 * wp)
    # integrate in log-frequency: accurate for the steep low side and the long tail
    u = np.linspace(np.log(lo), np.log(hi), n)
    w = np.exp(u)
    return float(np.trapezoid(w ** (k + 1) * pm_spectrum(w, hs, tp), u))


def spreading_s_pdf(theta, s):
    """cos-2s directional spreading D(theta) = C(s) cos^(2s)(theta/2), theta in [-pi, pi]."""
    c = 2.0 ** (2 * s - 1) * math.gamma(s + 1) ** 2 / (np.pi * math.gamma(2 * s + 1))
    return c * np.cos(np.asarray(theta) / 2.0) ** (2 * s)


def sample_spreading(rng, s, n, grid=4001):
    """Draw n directions (rad, relative to the mean) from the cos-2s distribution."""
    theta = np.linspace(-np.pi, np.pi, grid)
    cdf = np.cumsum(spreading_s_pdf(theta, s))
    cdf = (cdf - cdf[0]) / (cdf[-1] - cdf[0])
    return np.interp(rng.random(n), cdf, theta)


@dataclass
class WaveField:
    """A realisation of the sea: one entry per regular component."""

    omega: np.ndarray  # rad/s, absolute
    amplitude: np.ndarray  # m
    phase: np.ndarray  # rad
    mu: np.ndarray  # rad, direction each component comes from (paper convention)
    speed: float  # m/s, ship speed along +x
    hs: float
    tp: float
    d_omega: float

    @property
    def k(self):
        """Deep-water wavenumbers, rad/m."""
        return self.omega ** 2 / GRAVITY

    @property
    def omega_e(self):
        """Encounter frequencies omega - k U cos mu, rad/s."""
        return self.omega - self.k * self.speed * np.cos(self.mu)

    @property
    def repeat_period(self):
        """Return the period (s) after which the record repeats (earth-fixed frame)."""
        return 2.0 * np.pi / self.d_omega

    def spatial_phase(self, x, y):
        """Return k (x cos mu - y sin mu) for ship-frame points: [P, N]."""
        x = np.atleast_1d(np.asarray(x, dtype=float))[:, None]
        y = np.atleast_1d(np.asarray(y, dtype=float))[:, None]
        return self.k[None, :] * (x * np.cos(self.mu)[None, :] - y * np.sin(self.mu)[None, :])

    def complex_amplitudes(self, transfer=None):
        """Return ``a_i exp(-i eps_i) transfer_i`` (x exp(-i omega_e t), real part = signal)."""
        c = self.amplitude * np.exp(-1j * self.phase)
        return c if transfer is None else c * transfer

    def elevation(self, t, x=0.0, y=0.0, chunk=4096):
        """Incident elevation [T, P] at ship-frame points (x, y) moving with the ship."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        spatial = np.exp(1j * self.spatial_phase(x, y)).T  # [N, P]
        coeff = self.complex_amplitudes()[:, None] * spatial
        return synthesize(t, self.omega_e, coeff, chunk=chunk)

    def elevation_fixed(self, t, x=0.0, y=0.0, chunk=4096):
        """Elevation [T] at an earth-fixed point (the ship's start position), no Doppler shift."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        fixed = self.k * (x * np.cos(self.mu) - y * np.sin(self.mu))
        coeff = (self.complex_amplitudes() * np.exp(1j * fixed))[:, None]
        return synthesize(t, self.omega, coeff, chunk=chunk)[:, 0]


def synthesize(t, omega, coeff, chunk=2048):
    """
    Re(sum_i coeff[i, :] exp(-i omega_i t)) for each t: [T, P] (chunked complex matmul).

    Only the real part is formed: cos(w t) Re(c) + sin(w t) Im(c). On a uniform time grid the
    cosines and sines of a chunk come from those at its start and a table for the offsets
    j h built once (angle addition), so there are no per-sample transcendental functions.
    """
    t = np.asarray(t, dtype=float)
    omega = np.asarray(omega, dtype=float)
    coeff = np.asarray(coeff, dtype=complex)
    if coeff.ndim == 1:
        coeff = coeff[:, None]
    re, im = np.ascontiguousarray(coeff.real), np.ascontiguousarray(coeff.imag)
    out = np.empty((len(t), coeff.shape[1]))
    step = t[1] - t[0] if len(t) > 1 else 0.0
    uniform = len(t) > chunk and np.allclose(np.diff(t), step, rtol=0, atol=1e-9 * max(1.0, step))
    if uniform:
        offsets = np.outer(np.arange(chunk) * step, omega)
        cos_table, sin_table = np.cos(offsets), np.sin(offsets)
    for start in range(0, len(t), chunk):
        tt = t[start:start + chunk]
        if uniform:
            n = len(tt)
            c0, s0 = np.cos(omega * tt[0]), np.sin(omega * tt[0])
            cos = cos_table[:n] * c0 - sin_table[:n] * s0
            sin = sin_table[:n] * c0 + cos_table[:n] * s0
        else:
            angle = np.outer(tt, omega)
            cos, sin = np.cos(angle), np.sin(angle)
        out[start:start + chunk] = cos @ re + sin @ im
    return out


def auto_components(duration, hs, tp, band=BAND, minimum=240):
    """Enough equal-interval components that the record does not repeat within ``duration``."""
    wp = 2.0 * np.pi / tp
    span = (band[1] - band[0]) * wp
    return max(minimum, int(math.ceil(1.05 * duration * span / (2.0 * np.pi))))


def make_field(hs, tp, heading_deg, speed, n_components=240, seed=0, band=BAND,
               spreading_s=None):
    """
    Make the seeded sea for one run.

    ``n_components`` at equal intervals ``d_omega`` over ``band`` (in units of the peak
    frequency), on integer multiples of ``d_omega``; ``spreading_s`` None = long-crested, else the
    cos-2s exponent of a short-crested sea around ``heading_deg``.
    """
    if n_components < 2:
        raise ValueError('need at least two wave components')
    wp = 2.0 * np.pi / tp
    lo, hi = band[0] * wp, band[1] * wp
    d_omega = (hi - lo) / n_components
    j0 = max(1, int(round(lo / d_omega)))
    omega = (j0 + np.arange(n_components)) * d_omega
    amplitude = np.sqrt(2.0 * pm_spectrum(omega, hs, tp) * d_omega)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(-np.pi, np.pi, n_components)
    mu0 = np.deg2rad(heading_deg)
    if spreading_s is None:
        mu = np.full(n_components, mu0)
    else:
        mu = mu0 + sample_spreading(rng, spreading_s, n_components)
    return WaveField(omega=omega, amplitude=amplitude, phase=phase, mu=mu, speed=float(speed),
                     hs=float(hs), tp=float(tp), d_omega=float(d_omega))


def periodogram_moments(t, zeta, kmax=2, taper=False):
    """
    Spectral moments m_0..m_kmax of a uniformly sampled record (one-sided periodogram).

    ``taper``: Hann window (normalised to keep the variance) against leakage when the record
    is not a whole number of periods of its components.
    """
    zeta = np.asarray(zeta, dtype=float) - np.mean(zeta)
    n = len(zeta)
    dt = float(t[1] - t[0])
    if taper:
        window = np.hanning(n)
        zeta = zeta * window / np.sqrt(np.mean(window ** 2))
    spec = np.fft.rfft(zeta)
    omega = 2.0 * np.pi * np.fft.rfftfreq(n, dt)
    # one-sided S(omega) d_omega: |Z|^2 * 2 / n^2 per bin (DC and Nyquist once)
    power = np.abs(spec) ** 2 / n ** 2
    power[1:] *= 2.0
    if n % 2 == 0:
        power[-1] /= 2.0
    d_omega = omega[1]
    return [float(np.sum(omega ** k * power)) for k in range(kmax + 1)], omega, power / d_omega
