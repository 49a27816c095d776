"""
The forecast's predictive distribution: its recent whole-horizon errors (ROS-free, numpy).

``HorizonErrors`` keeps the newest ``size`` matured error vectors of the published forecast,
e_k = roll(k+1..k+p) - forecast_k, each whole: the vector of tick k matures at tick k + p, when
the grid has served every tick k+1..k+p (a tick without a window, a dropout, leaves its vectors
out). Added to the forecast of tick t, they are ``size`` equally likely roll trajectories for
t+1..t+p, with the correlation between the steps' errors kept. From them:

- ``band``: per step, the equal-tailed interval of the signed errors at ``level``, with the
  finite-sample conformal ranks floor((n + 1)(1 - level)/2) and ceil((n + 1)(1 + level)/2);
- ``exceedance``: for each limit L, P(|roll| > L) at each step and P(|roll| <= L at every step
  of the horizon), each the midpoint (c + 1/2)/(n + 1) of the conformal bounds
  [c/(n + 1), (c + 1)/(n + 1)] on the count c of the n trajectories with the event.

The guarantee is split-conformal's: if the next error vector is exchangeable with the n kept
(the sea, the ship and the forecaster's accuracy steady over the last n ticks), the band covers
each step with probability >= level and each probability is within 1/(2(n + 1)) of a valid one.
It holds marginally, over the forecasts, not for each forecast: docs/node.md says what that
means on deck. Nothing is served before ``warmup`` vectors have matured. Every call is O(n p).
"""

import numpy as np

NO_TICK = np.iinfo(np.int64).min  # an empty slot of the rings: no grid tick is this


class HorizonErrors:
    """The last ``size`` whole-horizon error vectors of a forecaster; their band, probabilities."""

    def __init__(self, p, size=500, warmup=100):
        if not 1 <= warmup <= size:
            raise ValueError(f'warmup {warmup} must be in 1..size ({size})')
        self.p, self.size, self.warmup = int(p), int(size), int(warmup)
        self.errors = np.zeros((self.p, self.size))  # a column per vector: rows are steps
        self.scratch = np.empty((self.p, self.size))
        self.peaks = np.empty(self.size)
        ring = self.p + 1  # the forecasts of the last p ticks still wait for truths
        self.forecasts = np.zeros((ring, self.p))
        self.forecast_tick = np.full(ring, NO_TICK, dtype=np.int64)
        self.truths = np.zeros(ring)
        self.truth_tick = np.full(ring, NO_TICK, dtype=np.int64)
        self.offsets = np.arange(1, self.p + 1)
        self.reset()

    def reset(self):
        """Forget every error and every forecast waiting for its truths (a restarted grid)."""
        self.count = 0  # vectors matured since the reset (the newest ``size`` are kept)
        self.forecast_tick[:] = NO_TICK
        self.truth_tick[:] = NO_TICK

    @property
    def ready(self):
        """Whether ``warmup`` vectors have matured: ``band`` and ``exceedance`` are served."""
        return self.count >= self.warmup

    def vectors(self):
        """Return the kept error vectors [n, p] (rad), in no particular order."""
        return self.errors[:, :min(self.count, self.size)].T

    def observe(self, tick, truth):
        """Take the roll [rad] at ``tick``; the vector of tick - p matures if it is whole."""
        ring = len(self.truths)
        self.truths[tick % ring], self.truth_tick[tick % ring] = truth, tick
        start = tick - self.p
        slot = start % ring
        if self.forecast_tick[slot] != start:
            return
        ticks = start + self.offsets
        slots = ticks % ring
        if (self.truth_tick[slots] == ticks).all():
            self.errors[:, self.count % self.size] = self.truths[slots] - self.forecasts[slot]
            self.count += 1
        self.forecast_tick[slot] = NO_TICK

    def issue(self, tick, forecast):
        """Keep the published forecast [p] of ``tick`` until its truths have come."""
        slot = tick % len(self.forecasts)
        self.forecasts[slot] = forecast
        self.forecast_tick[slot] = tick

    def band(self, forecast, level):
        """Return (lower, upper), [p] each, around ``forecast`` at ``level``; None before ready."""
        if not self.ready:
            return None
        n = min(self.count, self.size)
        low = min(max(int(np.floor((n + 1) * (1.0 - level) / 2.0)), 1), n)
        high = min(max(int(np.ceil((n + 1) * (1.0 + level) / 2.0)), 1), n)
        ordered = np.sort(self.errors[:, :n], axis=1)  # here faster than a partition
        return forecast + ordered[:, low - 1], forecast + ordered[:, high - 1]

    def exceedance(self, forecast, limits, out=None):
        """
        Return [len(limits), p + 1]: per limit, P(|roll| > L) per step, then P(quiet horizon).

        ``forecast`` is [p] rad, ``limits`` rad; None before ready. ``out`` may receive it.
        """
        if not self.ready:
            return None
        n = min(self.count, self.size)
        trajectories, peaks = self.scratch[:, :n], self.peaks[:n]  # |roll|, [p, n] and [n]
        np.add(self.errors[:, :n], np.asarray(forecast, dtype=np.float64)[:, None],
               out=trajectories)
        np.abs(trajectories, out=trajectories)
        trajectories.max(axis=0, out=peaks)
        if out is None:
            out = np.empty((len(limits), self.p + 1))
        for row, limit in zip(out, limits):
            row[:self.p] = np.count_nonzero(trajectories > limit, axis=1)
            row[self.p] = np.count_nonzero(peaks <= limit)
        out += 0.5
        out /= n + 1
        return out
