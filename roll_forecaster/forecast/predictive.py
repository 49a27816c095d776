"""
The forecast's predictive distribution: its recent whole-horizon errors (ROS-free, numpy).

``HorizonErrors`` keeps the newest ``size`` matured error vectors of the published forecast,
e_k = roll(k+1..k+p) - forecast_k, each whole: the vector of tick k matures at tick k + p, when
the grid has served every tick k+1..k+p (a tick without a window, a dropout, leaves its vectors
out). Added to the forecast of tick t, they are ``size`` equally likely roll trajectories for
t+1..t+p, with the correlation between the steps' errors kept. From them:

- ``band``: per step, the equal-tailed interval of the signed errors at ``level``, with the
  finite-sample conformal ranks floor((n + 1)(1 - level)/2) and ceil((n + 1)(1 + level)/2);
  with ``tracking`` > 0 each tail's miscoverage per step is tracked instead (adaptive conformal
  inference, Gibbs and Candes 2021): each issued forecast keeps the band it was issued with (the
  kept errors' order statistics at each step's tracked tails); when the truth of its step j
  comes (j ticks after its issue, not p: the step's feedback as soon as it exists), the tails of
  step j move by ``tracking`` x (their target (1 - level - margin)/2 minus 1 if the truth fell
  beyond that tail, else 0), kept within [``floor`` x target, 1/2] (a floor of 0: the kept
  errors' whole range; 0.1 in the node: at 90 % their 0.46 % and 99.54 % quantiles .. their
  median). While a tail stays inside those limits, its miss frequency over any T forecasts
  whose step's truth came is within (1/2 + tracking) / (tracking T) of its target, whatever the
  errors do (their bound): the band keeps its level when the window's errors are not
  exchangeable with the next ones (errors correlated in time, a sea that changes). A tail held
  at its floor (a burst of misses) forgets the misses the limit cuts off, so the band covers
  less than its target in the long run; ``margin`` (a fraction of coverage, 0.004 in the node)
  makes up for them: the tails aim at level + margin. The floor keeps a burst from driving a
  tail to the kept errors' extreme, which widened the band for the minutes it took to come back
  (issue 33, docs/adaptive.md). Moving step j's tails j ticks after the issue instead of p, the
  early steps answer a run of misses within j ticks, and fewer misses reach a tail at its floor;
- scaled by the roll's level (``scale_power`` > 0, 0.5 in the node; locally weighted
  conformal): each vector is kept divided by s = (L + Lbar) ** ``scale_power``, L the RMS of the
  roll over the p ticks before its issue and of its forecast (4 s at dt = 0.1 s, whatever the
  phase), Lbar the running mean of L over the last ~1000 issues; the band and the probabilities
  multiply the kept vectors by the s of the forecast they serve. The forecast's errors grow with
  the wave groups (on a 120 deg run their RMS went from 0.5 deg at 3 deg of roll to 1.5 deg at
  13 deg), so a band of raw errors misses in bursts in the groups and is wider than it need be
  between them; at a power of 0.5 with Lbar added, s moves as L to the power 0.25 about the
  mean level (a full L, power 1, widened the band: docs/adaptive.md "A band scaled by the
  roll's level"). The tracked tails count the raw misses, so the tracking's bound holds;
- ``exceedance``: from ``recent`` of the kept vectors, for each limit L, P(|roll| > L) at each
  step and P(|roll| <= L at every step of the horizon), each the midpoint (c + 1/2)/(n + 1) of
  the conformal bounds [c/(n + 1), (c + 1)/(n + 1)] on the count c of the n trajectories with
  the event. Which ``recent``: the newest (the recent sea: a calm forecast is not spread by the
  errors of rough moments minutes ago), or with ``match`` those whose forecasts were most alike
  the served one in shape (the largest cosine of the two forecasts, each a vector of p steps:
  the same phase and period of the roll ahead, whatever its size, which the scale carries; an
  analog ensemble). The newest errors are those of forecasts made at every phase of the roll;
  with them the probabilities of a quiet horizon sat too near 1/2 in the middle bins, and the
  errors of forecasts alike brought those bins closer (issue 33, docs/adaptive.md
  "Probabilities from the forecasts alike": measured, not derived);
- a sea that changes (``restart_ratio`` > 1): when the mean squared error of the newest
  ``recent`` vectors is more than ``restart_ratio`` times that of the older kept ones, or less
  than 1/``restart_ratio`` of it, the window starts again from the newest ``recent`` (and the
  tails from their target): after a turn the band reads the new sea's errors within ``recent``
  ticks of the change instead of ``size``. Checked once ``2 recent`` vectors are kept, so a
  restart never leaves fewer than ``recent``.

The guarantee is split-conformal's: if the next error vector is exchangeable with the n kept
(the sea, the ship and the forecaster's accuracy steady over the last n ticks), the band covers
each step with probability >= level and each probability is within 1/(2(n + 1)) of a valid one.
It holds marginally, over the forecasts, not for each forecast: docs/node.md says what that
means on deck. Nothing is served before ``warmup`` vectors have matured. Every call is
O(n p log n).
"""

import math

import numpy as np

NO_TICK = np.iinfo(np.int64).min  # an empty slot of the rings: no grid tick is this
LEVEL_MEMORY = 0.999  # the running mean level Lbar: discounted by this per issued forecast
LEVEL_FLOOR = 1e-4  # rad: s never divides by less than this (a roll of exactly zero)
MAX_SCALE_POWER = 2.0  # the errors' scale (L + Lbar) ** power: at most this power


class HorizonErrors:
    """The last ``size`` whole-horizon error vectors of a forecaster; their band, probabilities."""

    def __init__(self, p, size=500, warmup=100, tracking=0.0, level=0.9, recent=None,
                 restart_ratio=0.0, margin=0.0, floor=0.0, scale_power=0.0, match=False):
        if not 1 <= warmup <= size:
            raise ValueError(f'warmup {warmup} must be in 1..size ({size})')
        self.recent = size if recent is None else int(recent)  # vectors of the probabilities
        if self.recent < 1:
            raise ValueError(f'recent {recent} must be at least 1')
        if restart_ratio and not restart_ratio > 1.0:
            raise ValueError(f'restart_ratio {restart_ratio} must be 0 (never) or above 1')
        self.restart_ratio = float(restart_ratio)
        self.restarts = 0  # times the window started again from the newest ``recent``
        if not 0.0 <= tracking < 1.0:
            raise ValueError(f'tracking {tracking} must be in [0, 1)')
        self.p, self.size, self.warmup = int(p), int(size), int(warmup)
        self.tracking = float(tracking)
        if not 0.0 <= margin < 1.0:
            raise ValueError(f'margin {margin} must be in [0, 1)')
        self.margin = float(margin)
        if not 0.0 <= floor < 1.0:
            raise ValueError(f'floor {floor} must be in [0, 1) (a fraction of the target)')
        self.floor = float(floor)
        if not 0.0 <= scale_power <= MAX_SCALE_POWER:
            raise ValueError(f'scale_power {scale_power} must be in [0, {MAX_SCALE_POWER:g}]')
        self.scale_power = float(scale_power)
        self.tails = np.empty((2, self.p))  # tracked miscoverage of the lower and upper tail
        self.level = float(level)
        self.errors = np.zeros((self.p, self.size))  # a column per vector: rows are steps
        self.energy = np.zeros(self.size)  # each kept vector's mean squared error
        self.match = bool(match)  # the probabilities from the vectors of forecasts alike
        self.shapes = np.zeros((self.p, self.size if self.match else 0))  # unit forecasts
        self.scratch = np.empty((self.p, min(self.recent, self.size)))
        self.peaks = np.empty(self.scratch.shape[1])
        ring = self.p + 1  # the forecasts of the last p ticks still wait for truths
        self.forecasts = np.zeros((ring, self.p))
        self.forecast_tick = np.full(ring, NO_TICK, dtype=np.int64)
        self.truths = np.zeros(ring)
        self.issued = np.zeros((ring, 2, self.p))  # tracked: the band offsets each was issued with
        self.scales = np.ones(ring)  # the roll level's scale s each forecast was issued with
        self.banded = np.zeros(ring, dtype=bool)  # ... if the band served when it was issued
        self.last_slot = 0
        self.truth_tick = np.full(ring, NO_TICK, dtype=np.int64)
        self.offsets = np.arange(1, self.p + 1)
        self.reset()

    def reset(self):
        """Forget every error and every forecast waiting for its truths (a restarted grid)."""
        self.count = 0  # vectors matured since the reset (the newest ``size`` are kept)
        self.scale_now = 1.0  # s of the last issued forecast (the band and probabilities use it)
        self.mean_level = None  # Lbar: none before the first issue
        self.tails[:] = self.target
        self.forecast_tick[:] = NO_TICK
        self.truth_tick[:] = NO_TICK
        self.banded[:] = False

    def set_level(self, level):
        """Set the band's level; the tracked tails start again from their target."""
        self.level = float(level)
        self.tails[:] = self.target

    @property
    def target(self):
        """Return each tracked tail's target miscoverage, (1 - level - margin) / 2 (>= 0)."""
        return max(0.0, (1.0 - self.level - self.margin) / 2.0)

    @property
    def ready(self):
        """Whether ``warmup`` vectors have matured: ``band`` and ``exceedance`` are served."""
        return self.count >= self.warmup

    def vectors(self):
        """Return the kept error vectors [n, p] (rad), in no particular order."""
        return self.errors[:, :min(self.count, self.size)].T

    def newest(self):
        """Return the columns of the newest ``recent`` kept vectors (those of ``exceedance``)."""
        m = min(self.count, self.size, self.recent)
        return (self.count - 1 - np.arange(m)) % self.size

    def alike(self, forecast):
        """
        Return the columns of the ``recent`` kept vectors whose forecasts were most alike.

        Alike: the largest cosine between their forecast and ``forecast`` [p] (O(n p)); the
        newest where ``forecast`` has no direction (all zero, or not finite) or ``recent``
        holds every kept vector.
        """
        n = min(self.count, self.size)
        m = min(n, self.recent)
        direction = _unit(forecast)
        if m == n or not direction.any():
            return self.newest()
        cosine = direction @ self.shapes[:, :n]
        return np.argpartition(cosine, n - m)[n - m:]

    def observe(self, tick, truth):
        """Take the roll [rad] at ``tick``; the vector of tick - p matures if it is whole."""
        ring = len(self.truths)
        again = self.truth_tick[tick % ring] == tick  # a tick served twice: its truth counted once
        self.truths[tick % ring], self.truth_tick[tick % ring] = truth, tick
        if self.tracking and not again:
            self._track(tick, truth)
        start = tick - self.p
        slot = start % ring
        if self.forecast_tick[slot] != start:
            return
        ticks = start + self.offsets
        slots = ticks % ring
        if (self.truth_tick[slots] == ticks).all():
            error = self.truths[slots] - self.forecasts[slot]
            column = self.count % self.size
            self.errors[:, column] = error / self.scales[slot]
            self.energy[column] = np.dot(error, error) / self.p
            if self.match:
                self.shapes[:, column] = _unit(self.forecasts[slot])
            self.count += 1
            if self.restart_ratio:
                self._restart_on_change()
        self.forecast_tick[slot] = NO_TICK

    def _restart_on_change(self):
        """Start the window again from the newest ``recent`` if their scale departs (O(n))."""
        n, m = min(self.count, self.size), self.recent
        if n < 2 * m:
            return
        newest = self.newest()
        recent = self.energy[newest].mean()
        older = (self.energy[:n].sum() - recent * m) / (n - m)
        if not np.isfinite(recent + older) or (
                older * self.restart_ratio >= recent >= older / self.restart_ratio):
            return
        order = newest[::-1]  # oldest first: they fill columns 0..m-1, the next goes to m
        self.errors[:, :m], self.energy[:m] = self.errors[:, order], self.energy[order]
        if self.match:
            self.shapes[:, :m] = self.shapes[:, order]
        self.count = m
        self.tails[:] = self.target
        self.restarts += 1

    def issue(self, tick, forecast):
        """Keep the published forecast [p] of ``tick`` until its truths have come."""
        slot = tick % len(self.forecasts)
        self.forecasts[slot] = forecast
        self.forecast_tick[slot] = tick
        self.last_slot = slot
        if self.scale_power:
            self.scale_now = self.scales[slot] = self._scale(tick, self.forecasts[slot])
        self.banded[slot] = bool(self.tracking) and self.ready
        if self.banded[slot]:  # the band this forecast is issued with, at the tracked tails
            self.issued[slot] = self._offsets(None)

    def _scale(self, tick, forecast):
        """Return s = (L + Lbar) ** scale_power of a forecast issued at ``tick`` (O(p))."""
        ring = len(self.truths)
        ticks = tick - np.arange(self.p)  # the p ticks up to the issue, those the grid served
        past = self.truths[ticks % ring][self.truth_tick[ticks % ring] == ticks]
        square = float(np.dot(forecast, forecast)) / self.p
        if past.size:
            square = 0.5 * (square + float(np.dot(past, past)) / past.size)
        level = math.sqrt(square) if math.isfinite(square) else 0.0
        self.mean_level = level if self.mean_level is None else (
            LEVEL_MEMORY * self.mean_level + (1.0 - LEVEL_MEMORY) * level)
        return max(level + self.mean_level, LEVEL_FLOOR) ** self.scale_power

    def _ranks(self, n, level=None):
        """Return the band's order statistics (1-based), [p] each: tracked, or at ``level``."""
        if level is None:
            low = np.floor((n + 1) * self.tails[0])
            high = np.ceil((n + 1) * (1.0 - self.tails[1]))
        else:
            low = np.full(self.p, np.floor((n + 1) * (1.0 - level) / 2.0))
            high = np.full(self.p, np.ceil((n + 1) * (1.0 + level) / 2.0))
        return np.clip(low, 1, n).astype(np.int64), np.clip(high, 1, n).astype(np.int64)

    def _offsets(self, level):
        """Return [2, p]: the band's lower and upper error offsets (tracked, or at ``level``)."""
        n = min(self.count, self.size)
        low, high = self._ranks(n, level)
        ordered = np.sort(self.errors[:, :n], axis=1)  # here faster than a partition
        steps = np.arange(self.p)
        offsets = np.stack((ordered[steps, low - 1], ordered[steps, high - 1]))
        return offsets * self.scale_now if self.scale_power else offsets

    def _track(self, tick, truth):
        """
        Move the tails of each step j whose truth is ``truth``: the forecast of tick - j's (O(p)).

        Each forecast issued with the tracked band meets the truth of its step j once, at tick
        + j; whether the band it was issued with held it moves that step's two tails.
        """
        ring = len(self.truths)
        issued_at = tick - self.offsets  # step j of the forecast of tick - j is due now
        slots = issued_at % ring
        due = (self.forecast_tick[slots] == issued_at) & self.banded[slots]
        if not due.any():
            return
        slots, steps = slots[due], self.offsets[due] - 1
        error = truth - self.forecasts[slots, steps]
        target = self.target
        self.tails[0, steps] += self.tracking * (target - (error < self.issued[slots, 0, steps]))
        self.tails[1, steps] += self.tracking * (target - (error > self.issued[slots, 1, steps]))
        np.clip(self.tails, self.floor * target, 0.5, out=self.tails)  # the floor .. the median

    def band(self, forecast, level):
        """Return (lower, upper), [p] each, around ``forecast`` at ``level``; None before ready."""
        if not self.ready:
            return None
        if self.tracking and level == self.level and self.banded[self.last_slot]:
            offsets = self.issued[self.last_slot]  # the last issued forecast's tracked band
        else:
            offsets = self._offsets(level)
        return forecast + offsets[0], forecast + offsets[1]

    def exceedance(self, forecast, limits, out=None):
        """
        Return [len(limits), p + 1]: per limit, P(|roll| > L) per step, then P(quiet horizon).

        ``forecast`` is [p] rad, ``limits`` rad; None before ready. ``out`` may receive it.
        """
        if not self.ready:
            return None
        columns = self.alike(forecast) if self.match else self.newest()
        n = len(columns)
        trajectories, peaks = self.scratch[:, :n], self.peaks[:n]  # |roll|, [p, n] and [n]
        np.take(self.errors, columns, axis=1, out=trajectories)
        if self.scale_power:
            trajectories *= self.scale_now
        trajectories += np.asarray(forecast, dtype=np.float64)[:, None]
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


def _unit(vector):
    """Return ``vector`` [p] over its length; zeros where it has none (zero, not finite)."""
    vector = np.asarray(vector, dtype=np.float64)
    length = math.sqrt(float(np.dot(vector, vector)))
    if not (length > 0.0 and math.isfinite(length)):
        return np.zeros(len(vector))
    return vector / length
