"""
The band and the probabilities the live forecaster publishes, from one predictive distribution.

``Band`` is the part of ``roll_forecaster.forecast.live.LiveForecaster`` that owns them
(ROS-free). Every published forecast, static or adaptive, goes into
``roll_forecaster.forecast.predictive.HorizonErrors`` with the roll of every tick the grid
serves; once ``interval_warmup`` whole-horizon error vectors have matured, the band at
``interval_level`` comes from the newest ``error_window`` kept and the exceedance probabilities
of each of ``roll_limits`` from ``probability_window`` of them (those whose forecasts were most
alike the served one in shape, ``probability_match``, or the newest). Before that, the band
is the artifact's split-conformal one (``roll_forecaster.forecast.conformal``: the calibrated
level nearest ``interval_level``, with the calibration's scale), or nothing without a
calibration; the probabilities wait for the distribution. The errors are kept scaled by the
roll's level around each forecast's issue, gently (``interval_scale_power`` 0.5 of the level
plus its running mean: forecast.predictive); scaling them by the recent roll in full, by the
recent errors or by the forecast's amplitude widened the band by 10-100 % at equal coverage on
fresh noisy runs (docs/adaptive.md).
"""

import numpy as np
from roll_forecaster.forecast import conformal
from roll_forecaster.forecast.predictive import HorizonErrors


class Band:
    """
    The band and probabilities of forecasts p steps ahead.

    ``intervals`` is the artifact's calibration (``meta['intervals']``) the band starts from, or
    None; ``settings`` the forecaster's ``Settings`` (the level, the window of errors, the
    limits).
    """

    def __init__(self, p, settings, intervals):
        s = settings
        self.settings, self.intervals = s, intervals
        self.errors = HorizonErrors(p, s.error_window, s.interval_warmup, s.interval_tracking,
                                    s.interval_level, s.probability_window, s.band_restart_ratio,
                                    s.interval_margin, s.interval_tail_floor,
                                    s.interval_scale_power, s.probability_match)
        self.limits = tuple(float(limit) for limit in s.roll_limits)
        self.exceedance_out = np.empty((len(self.limits), p + 1))

    def restart(self):
        """Forget the errors (the grid restarted)."""
        self.errors.reset()

    def observe(self, tick, roll):
        """Take the roll [rad] at ``tick`` (every tick the grid serves)."""
        self.errors.observe(tick, roll)

    def issue(self, tick, forecast):
        """Take the forecast published at ``tick`` (its errors mature with the truths)."""
        self.errors.issue(tick, forecast)

    def interval(self, forecast, roll_window):
        """
        Return (lower, upper), p floats each, of ``forecast``; None without a band.

        ``roll_window`` is the roll column [d] of the window the forecast was made from (the
        artifact's calibration scales by it).
        """
        band = self.errors.band(forecast, self.settings.interval_level)
        if band is not None:
            return band[0].tolist(), band[1].tolist()
        if self.intervals is None:
            return None
        lower, upper = conformal.bounds(forecast[None], roll_window[None], self.intervals,
                                        self.calibrated_level())
        return lower[0].tolist(), upper[0].tolist()

    def exceedance(self, forecast):
        """
        Return the probabilities of ``forecast``, limit by limit, as one list; None before.

        Per limit L: the p probabilities P(|roll| > L) at steps 1..p, then P(|roll| <= L at
        every step of the horizon): len(roll_limits) * (p + 1) floats.
        """
        out = self.errors.exceedance(forecast, self.limits, self.exceedance_out)
        return None if out is None else out.ravel().tolist()

    def set_limits(self, limits):
        """Set the exceedance limits [rad] (the next forecast uses them)."""
        self.limits = tuple(float(limit) for limit in limits)
        self.exceedance_out = np.empty((len(self.limits), self.exceedance_out.shape[1]))

    def set_level(self, level):
        """Set the band's coverage (tracked tails start again from it)."""
        self.errors.set_level(level)

    def calibrated_level(self):
        """Return the calibrated level nearest ``interval_level`` (the band before it serves)."""
        level = self.settings.interval_level
        return float(min(self.intervals['levels'], key=lambda key: abs(float(key) - level)))

    def source(self):
        """Say where the band comes from (for the log and ``/diagnostics``)."""
        s = self.settings
        distribution = (f'the last {min(self.errors.count, s.error_window)} whole-horizon '
                        f'errors, level={s.interval_level:g}, probabilities from the '
                        f'{min(self.errors.count, s.error_window, s.probability_window)}'
                        + (' of forecasts most alike' if s.probability_match else ' newest')
                        + (f', tails tracked (gain {s.interval_tracking:g}, aiming at '
                           f'{s.interval_level + s.interval_margin:g})'
                           if s.interval_tracking else '')
                        + (f", scaled by the roll's level to the power {s.interval_scale_power:g}"
                           if s.interval_scale_power else '')
                        + (f', started again {self.errors.restarts} times on a change of the '
                           "errors' scale" if self.errors.restarts else ''))
        if self.errors.ready:
            return distribution
        waiting = (f'{self.errors.count}/{s.interval_warmup} whole-horizon errors so far, then '
                   f'the newest {s.error_window}')
        if self.intervals is not None:
            data = self.intervals.get('calibration_data') or []
            source = data[0] if len(data) == 1 else f'{len(data)} calibration files'
            return (f"{self.intervals['method']} on {source} scale={self.intervals['scale']} "
                    f'level={self.calibrated_level():g} until {waiting}')
        return f'none until {waiting}'
