"""
The model grid itself, t_k = k*dt: its ticks, and a channel's samples placed on them (ROS-free).

The live ``assembler`` and the offline ``segments`` compute the grid times, find the samples
either side of each (by header stamp) and interpolate between them with the same functions here,
so both build the same window from the same samples. Each grid value is the linear interpolation
between the two samples either side of t_k (``bracket_indices``, ``place``). A stamp the grid
cannot resolve (not finite, or beyond ``MAX_TICKS`` grid steps) is no usable time
(``usable_stamp``).
"""

import math

import numpy as np

MAX_TICKS = 2 ** 44  # |stamp| / dt beyond this is no usable grid time (float spacing > dt / 256)


def usable_stamp(stamp, dt):
    """Return True if ``stamp`` (s) is a finite time the grid of step ``dt`` can resolve."""
    return math.isfinite(stamp) and abs(stamp) <= MAX_TICKS * dt


def first_tick(t, dt):
    """Return the smallest k with k*dt >= t (computed exactly as the grid times are)."""
    k = math.ceil(t / dt)
    while (k - 1) * dt >= t:
        k -= 1
    while k * dt < t:
        k += 1
    return k


def last_tick(t, dt):
    """Return the largest k with k*dt <= t."""
    k = math.floor(t / dt)
    while (k + 1) * dt <= t:
        k += 1
    while k * dt > t:
        k -= 1
    return k


def tick_times(k_first, k_last, dt):
    """Grid times k*dt for k_first..k_last inclusive."""
    return np.arange(k_first, k_last + 1) * dt


def bracket_indices(stamps, times):
    """
    Return (left, right): the indices of the samples interpolated between at each time.

    Both are the sample's index where one lies on the time. ``stamps`` must be increasing and
    cover ``times``.
    """
    right = np.minimum(np.searchsorted(stamps, times, side='left'), len(stamps) - 1)
    on_sample = stamps[right] == times
    left = np.where(on_sample, right, np.maximum(right - 1, 0))
    return left, right


def place(stamps, values, times, out=None):
    """Linearly interpolate one channel's samples at the grid ``times``."""
    placed = np.interp(times, stamps, values)
    if out is None:
        return placed
    out[:] = placed
    return out
