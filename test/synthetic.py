"""Synthetic roll series for tests: a damped oscillator driven by a random-phase wave sum."""
import math

import numpy as np
from roll_forecaster import CHANNELS
from roll_forecaster.data.dataset import save_series, Series


def ar2(n, theta, rng, radius=0.99):
    """Return an AR(2) series (unit std): a lightly damped oscillation at ``theta`` rad/tick."""
    a1, a2 = 2 * radius * math.cos(theta), -radius ** 2
    x = np.zeros(n)
    for k in range(2, n):
        x[k] = a1 * x[k - 1] + a2 * x[k - 2] + rng.normal(0, 0.01)
    return x / x.std()


def oscillator_series(n=800, dt=0.1, seed=0, amplitude=0.1, heading=90.0):
    """Roll (rad) of a lightly damped oscillator and three phase-shifted gauge signals (m)."""
    rng = np.random.default_rng(seed)
    omega = np.linspace(2.0, 4.5, 24)
    phases = rng.uniform(-np.pi, np.pi, (3, len(omega)))
    time = np.arange(n) * dt
    fine = np.arange(10 * n) * (dt / 10)
    waves = 0.02 * np.cos(omega[None, None, :] * fine[None, :, None] + phases[:, None, :]).sum(-1)
    forcing = waves.mean(axis=0)
    natural, damping = 2.9, 0.05
    roll, rate = 0.0, 0.0
    history = np.empty(len(fine))
    step = dt / 10
    for i, force in enumerate(forcing):
        acceleration = -natural ** 2 * roll - 2 * damping * natural * rate + 10.0 * force
        rate += acceleration * step
        roll += rate * step
        history[i] = roll
    roll = history[::10]
    roll *= amplitude / np.std(roll)
    values = np.column_stack([roll, waves[0, ::10], waves[1, ::10], waves[2, ::10]])
    return Series(time=time, values=values, channels=CHANNELS, dt=dt,
                  scenario={'heading_deg': heading, 'generator': 'test oscillator', 'seed': seed})


def calibration_series(path, seed, n=12000):
    """Roll oscillating with a slowly varying amplitude (errors grow with it), plus noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    amplitude = 0.05 + 0.3 * np.abs(np.convolve(rng.normal(size=n), np.ones(400) / 20, 'same'))
    roll = amplitude * np.sin(2 * np.pi * t / 2.1 + rng.uniform(0, 6)) + rng.normal(0, 0.002, n)
    waves = rng.normal(0, 0.05, (n, 3))
    save_series(path, Series(t, np.column_stack([roll, waves]), CHANNELS, 0.1,
                             {'heading_deg': 90.0}))
    return str(path)
