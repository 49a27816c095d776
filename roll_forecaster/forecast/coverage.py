"""
The intervals the live forecaster publishes: where they start, how they adapt, their bounds.

``IntervalTracking`` is the part of ``roll_forecaster.forecast.live.LiveForecaster`` that owns
the intervals (ROS-free). The static forecaster gives its model's split-conformal bounds at
``interval_level`` (``roll_forecaster.forecast.conformal``). The adaptive one tracks a quantile
of the mixture's misses per step (``online.QuantileTracker``), scaled by each window's roll
scale where the artifact's calibration has one: it starts from the calibrated level nearest
``interval_level`` or, without a calibration, from the first ``interval_warmup`` matured errors
per step (nothing is published on the interval before). Each forecast keeps the quantile it was
issued with, so a bound is scored against the quantile it had.
"""

import numpy as np
from roll_forecaster.forecast import conformal, online


class IntervalTracking:
    """The intervals of ``LiveForecaster``: their start, adaptation and bounds (a mixin of it)."""

    def _start_intervals(self):
        """Start the quantile tracker from the calibration, or wait for the first errors."""
        s = self.settings
        self.tracker = None
        if self.intervals is not None:
            self.tracker = online.QuantileTracker(
                self._start_quantiles(s.interval_level), s.interval_level, s.interval_adapt_rate)
        # Without a calibration: the newest interval_warmup matured errors per step start it.
        self.early_errors = np.zeros((s.interval_warmup, self.p))
        self.early_count = np.zeros(self.p, dtype=np.int64)

    def _take_early_errors(self, columns, misses):
        """Keep the newest matured errors; start the intervals from them once there are enough."""
        warmup = len(self.early_errors)
        self.early_errors[self.early_count[columns] % warmup, columns] = misses
        self.early_count[columns] += 1
        if self.early_count.min() >= warmup and self.mixture.active.any():
            s = self.settings
            self.tracker = online.QuantileTracker(
                self._start_quantiles(s.interval_level), s.interval_level, s.interval_adapt_rate)

    def _start_quantiles(self, level):
        """Return the start quantiles: the calibrated level nearest ``level``, or the errors."""
        if self.intervals is None:
            return conformal.calibrate(self.early_errors, np.ones(len(self.early_errors)),
                                       (level,), clip=True)[float(level)]
        levels = self.intervals['levels']
        nearest = min(levels, key=lambda key: abs(float(key) - level))
        return levels[nearest]

    def interval(self):
        """Return (lower, upper), p floats each, of the last forecast; None before intervals."""
        if self._forecast is None:
            return None
        if self.adaptive:
            slot = self.tick % len(self.ring_tick)
            if not np.isfinite(self.ring_q[slot]).all():
                return None  # no calibration, and too few matured errors yet
            half = self.ring_scale[slot] * self.ring_q[slot]
            return (self._forecast - half).tolist(), (self._forecast + half).tolist()
        if self.intervals is None:
            return None
        lower, upper = conformal.bounds(
            self._forecast[None], self.window_array[None, :, self.roll_column],
            self.intervals, self.settings.interval_level)
        return lower[0].tolist(), upper[0].tolist()

    def interval_source(self):
        """Say where the intervals come from (for the log and ``/diagnostics``)."""
        if self.intervals is not None:
            data = self.intervals.get('calibration_data') or []
            source = data[0] if len(data) == 1 else f'{len(data)} calibration files'
            return (f"{self.intervals['method']} on {source} scale={self.intervals['scale']} "
                    f'level={self.settings.interval_level:g}')
        if self.adaptive and self.chosen and self.names:
            state = ('started' if self.tracker is not None else
                     f'{int(self.early_count.min())}/{self.settings.interval_warmup} so far')
            return (f'no calibration: quantile tracking from the first '
                    f'{self.settings.interval_warmup} matured errors per step ({state}), '
                    f'level={self.settings.interval_level:g}')
        if self.adaptive and not self.chosen:
            return 'chosen with the inputs'
        return 'none: the model carries no calibration, nothing is published on .../interval'

    def set_interval_level(self, level):
        """Coverage of the published interval (adaptive: any level in (0, 1))."""
        self.settings.interval_level = level
        if self.adaptive and self.tracker is not None:
            self.tracker.start = np.asarray(self._start_quantiles(level), dtype=np.float64)
            self.tracker.set_level(level)
            self.tracker.reset()
