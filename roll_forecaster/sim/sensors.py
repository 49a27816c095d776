"""
Sensors as they are at sea: stated, configurable measurement noise.

Each channel gets white Gaussian noise of a stated standard deviation plus an optional
first-order Gauss-Markov (exponentially correlated) error of stated standard deviation and
correlation time (a slowly wandering bias, as an AHRS or a wave radar shows). All noise is drawn
from its own seeded generator, so a run is reproducible and the noise-free truth is kept apart.
The IMU's angular velocity may get white gyro noise (``gyro_noise``, the hardware-like streams of
``timing``); without it the angular velocity is the noise-free truth.
"""

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class NoiseModel:
    """Noise standard deviations (SI: rad and m) and correlation times (s)."""

    roll_white: float = 0.0  # rad, IMU roll (and pitch) angle
    roll_markov: float = 0.0  # rad
    roll_tau: float = 10.0  # s
    gauge_white: float = 0.0  # m, each gauge
    gauge_markov: float = 0.0  # m
    gauge_tau: float = 2.0  # s

    @property
    def is_zero(self):
        """Tell whether no noise is added at all."""
        return not any((self.roll_white, self.roll_markov, self.gauge_white, self.gauge_markov))

    def describe(self):
        """Describe the model as a plain dict (for the scenario), in degrees and metres."""
        d = asdict(self)
        d['roll_white_deg'] = float(np.rad2deg(d.pop('roll_white')))
        d['roll_markov_deg'] = float(np.rad2deg(d.pop('roll_markov')))
        d['roll_tau_s'] = d.pop('roll_tau')
        d['gauge_white_m'] = d.pop('gauge_white')
        d['gauge_markov_m'] = d.pop('gauge_markov')
        d['gauge_tau_s'] = d.pop('gauge_tau')
        return d


# The benchmark's default sensors: a good marine AHRS (0.1 deg roll noise, 0.1 deg slow bias over
# ~10 s at model scale) and wave gauges / a wave radar with 5 mm white noise and a 5 mm error
# correlated over 2 s (about 2 % and 2 % of Hs; ~0.16 m each at full scale).
SEA_SENSORS = NoiseModel(roll_white=np.deg2rad(0.1), roll_markov=np.deg2rad(0.1), roll_tau=10.0,
                         gauge_white=0.005, gauge_markov=0.005, gauge_tau=2.0)
NO_NOISE = NoiseModel()


def _noise(rng, n, dt, white, markov, tau):
    """White plus first-order Gauss-Markov noise, n samples at step dt."""
    noise = rng.standard_normal(n) * white if white > 0 else np.zeros(n)
    if markov > 0:
        from scipy.signal import lfilter
        phi = np.exp(-dt / tau)
        drive = rng.standard_normal(n) * markov * np.sqrt(1.0 - phi ** 2)
        drive[0] = rng.standard_normal() * markov
        noise = noise + lfilter([1.0], [1.0, -phi], drive)
    return noise


def add_imu_noise(model, seed, dt, roll, pitch):
    """Noisy (roll, pitch) samples at the IMU rate."""
    rng = np.random.default_rng([seed, 1])
    n = len(roll)
    roll_n = roll + _noise(rng, n, dt, model.roll_white, model.roll_markov, model.roll_tau)
    pitch_n = pitch + _noise(rng, n, dt, model.roll_white, model.roll_markov, model.roll_tau)
    return roll_n, pitch_n


def gauge_noise(model, seed, index, dt, n):
    """
    Draw the noise of one gauge: n samples at step dt, from the gauge's own generator.

    ``index`` is the gauge's place in the sorted names (bow 0, port 1, starboard 2), so a gauge
    gets the same noise whichever other gauges are simulated.
    """
    rng = np.random.default_rng([seed, 2, index])
    return _noise(rng, n, dt, model.gauge_white, model.gauge_markov, model.gauge_tau)


def add_gauge_noise(model, seed, dt, gauges):
    """Noisy copies of ``{name: z}`` gauge samples (independent noise per gauge)."""
    out = {}
    for i, name in enumerate(sorted(gauges)):
        z = gauges[name]
        out[name] = z + gauge_noise(model, seed, i, dt, len(z))
    return out


def gyro_noise(seed, white, n):
    """
    White noise [n, 3] (rad/s, std ``white``) of the IMU's angular velocity, seeded by ``seed``.

    Its generator is its own (apart from the roll, pitch and gauge noise), so adding gyro noise
    leaves every other channel's noise as it was.
    """
    if white <= 0:
        return np.zeros((n, 3))
    rng = np.random.default_rng([seed, 3, 0])
    return rng.standard_normal((n, 3)) * white
