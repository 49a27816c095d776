"""
The band and the probabilities the live forecaster publishes, from one predictive distribution.

``IntervalTracking`` is the part of ``roll_forecaster.forecast.live.LiveForecaster`` that owns
them (ROS-free). Every published forecast, static or adaptive, goes into
``roll_forecaster.forecast.predictive.HorizonErrors`` with the roll of every tick the grid
serves; once ``interval_warmup`` whole-horizon error vectors have matured (of the newest
``error_window`` kept), the band at ``interval_level`` and the exceedance probabilities of each
of ``roll_limits`` come from them. Before that, the band is the artifact's split-conformal one
(``roll_forecaster.forecast.conformal``: the calibrated level nearest ``interval_level``, with
the calibration's scale), or nothing without a calibration; the probabilities wait for the
distribution. The errors are not scaled: on fresh noisy runs the roll-RMS scale widened the band
by 10-25 % at equal coverage (docs/node.md), so the in-situ band does without it.
"""

import numpy as np
from roll_forecaster.forecast import conformal
from roll_forecaster.forecast.predictive import HorizonErrors


class IntervalTracking:
    """The band and probabilities of ``LiveForecaster`` (a mixin of it)."""

    def _start_intervals(self):
        """Make the predictive distribution (empty) once p and the inputs are known."""
        s = self.settings
        self.errors = HorizonErrors(self.p, s.error_window, s.interval_warmup,
                                    s.interval_tracking, s.interval_level)
        self.limits = tuple(float(limit) for limit in s.roll_limits)
        self.exceedance_out = np.empty((len(self.limits), self.p + 1))

    def interval(self):
        """Return (lower, upper), p floats each, of the last forecast; None without a band."""
        if self._forecast is None:
            return None
        band = self.errors.band(self._forecast, self.settings.interval_level)
        if band is not None:
            return band[0].tolist(), band[1].tolist()
        if self.intervals is None:
            return None
        lower, upper = conformal.bounds(
            self._forecast[None], self.window_array[None, :, self.roll_column],
            self.intervals, self._calibrated_level())
        return lower[0].tolist(), upper[0].tolist()

    def exceedance(self):
        """
        Return the last forecast's probabilities, limit by limit, as one list; None before.

        Per limit L: the p probabilities P(|roll| > L) at steps 1..p, then P(|roll| <= L at
        every step of the horizon): len(roll_limits) * (p + 1) floats.
        """
        if self._forecast is None:
            return None
        out = self.errors.exceedance(self._forecast, self.limits, self.exceedance_out)
        return None if out is None else out.ravel().tolist()

    def set_roll_limits(self, limits):
        """Set the exceedance limits [rad] (at run time: the next forecast uses them)."""
        self.settings.roll_limits = tuple(float(limit) for limit in limits)
        if self.chosen and self.ready:
            self.limits = self.settings.roll_limits
            self.exceedance_out = np.empty((len(self.limits), self.p + 1))

    def _calibrated_level(self):
        """Return the calibrated level nearest ``interval_level`` (the band before it serves)."""
        level = self.settings.interval_level
        return float(min(self.intervals['levels'], key=lambda key: abs(float(key) - level)))

    def interval_source(self):
        """Say where the band comes from (for the log and ``/diagnostics``)."""
        s = self.settings
        if not self.chosen:
            return 'chosen with the inputs'
        if not self.ready:
            return 'none: nothing forecasts on these inputs'
        distribution = (f'the last {min(self.errors.count, s.error_window)} whole-horizon '
                        f'errors, level={s.interval_level:g}'
                        + (f', tails tracked (gain {s.interval_tracking:g})'
                           if s.interval_tracking else ''))
        if self.errors.ready:
            return distribution
        waiting = (f'{self.errors.count}/{s.interval_warmup} whole-horizon errors so far, then '
                   f'the newest {s.error_window}')
        if self.intervals is not None:
            data = self.intervals.get('calibration_data') or []
            source = data[0] if len(data) == 1 else f'{len(data)} calibration files'
            return (f"{self.intervals['method']} on {source} scale={self.intervals['scale']} "
                    f'level={self._calibrated_level():g} until {waiting}')
        return f'none until {waiting}'

    def set_interval_level(self, level):
        """Coverage of the published band (tracked tails start again from it)."""
        self.settings.interval_level = level
        if getattr(self, 'errors', None) is not None:
            self.errors.set_level(level)
