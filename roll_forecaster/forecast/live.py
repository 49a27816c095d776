"""
The stateful forecaster the live node drives, sample by sample (ROS-free).

``LiveForecaster`` owns everything between a decoded input sample and a published forecast: the
model artifact and its runtime, the input checks (``roll_forecaster.data.input_checks``), the
frozen-gauge detectors, the grid (``roll_forecaster.data.grid.WindowAssembler``), the intervals
and the counters ``/diagnostics`` reports. The node only turns messages into ``push_imu`` /
``push_gauge`` calls and the result of ``forecast`` into messages; an offline tool that feeds
the same samples in the same order gets the same forecasts, by construction.
"""

from dataclasses import dataclass
import math
import time

from roll_forecaster import GAUGES
from roll_forecaster.cli import UserError
from roll_forecaster.data import grid, input_checks
from roll_forecaster.forecast import artifact, conformal, runtime
import torch


@dataclass
class Settings:
    """What a user may set; every value is checked by ``check_setting``."""

    runtime: str = 'auto'
    gauge_names: tuple = tuple(GAUGES)
    max_input_staleness: float = grid.DEFAULT_MAX_GAP  # s; the grid bridges min(this, dt)
    max_roll: float = input_checks.DEFAULT_MAX_ROLL  # rad
    gauge_frozen_after: float = input_checks.DEFAULT_FROZEN_AFTER  # s
    interval_level: float = 0.9


def check_intervals(intervals, p):
    """Return why a model's ``meta['intervals']`` cannot give bounds for p steps, or None."""
    try:
        levels = intervals['levels']
        usable = (intervals['scale'] in conformal.SCALES
                  and float(intervals['scale_floor_rad']) >= 0 and levels and all(
                      len(q) == p and all(math.isfinite(v) and v >= 0 for v in q)
                      for q in levels.values()))
    except (AttributeError, KeyError, TypeError, ValueError):
        usable = False
    return None if usable else (
        f'model metadata intervals are not a calibration of {p} steps (conformal.to_meta)')


def check_setting(name, value, meta=None):
    """Return why ``value`` is not acceptable for setting ``name``, or None."""
    if name == 'gauge_names':
        unknown = [g for g in value if g not in GAUGES]
        if unknown or len(set(value)) != len(value):
            return f'gauge_names {list(value)} must be distinct names from {list(GAUGES)}'
    if name == 'runtime' and value not in runtime.RUNTIMES:
        return f'runtime {value!r} is not one of {runtime.RUNTIMES}'
    if name == 'interval_level' and meta is not None and 'intervals' in meta:
        levels = sorted(meta['intervals']['levels'])
        if f'{value:g}' not in levels:
            return f'interval_level {value:g}: the model is calibrated for levels {levels} only'
    return None


class LiveForecaster:
    """
    Forecast roll p steps ahead at every grid tick from IMU and gauge samples.

    Push samples with ``push_imu`` / ``push_gauge`` (each returns the reason a sample was
    rejected, or None); then call ``forecast`` until it returns None: each call costs at most one
    model call and returns the tick k whose forecast ``roll`` (p floats, rad, for
    (k+1..k+p)*dt) it made. ``interval`` gives the bounds of that forecast.
    """

    def __init__(self, model_path, settings=None):
        self.settings = settings = settings or Settings()
        for name in ('runtime', 'gauge_names'):
            reason = check_setting(name, getattr(settings, name))
            if reason:
                raise UserError(reason)
        self.model_path = str(model_path)
        self.model, self.meta = artifact.load(self.model_path)
        self.channels = tuple(self.meta['channels'])
        self.d, self.p, self.dt = self.meta['d'], self.meta['p'], float(self.meta['dt'])
        self.gauges = [c[len('wave_'):] for c in self.channels if c != 'roll']
        if 'roll' not in self.channels:
            raise UserError(f'{self.model_path}: model channels {list(self.channels)} lack roll')
        missing = [g for g in self.gauges if g not in settings.gauge_names]
        if missing:
            raise UserError(f'{self.model_path}: model needs gauge(s) {missing} but gauge_names '
                            f'is {list(settings.gauge_names)}')
        self.intervals = self.meta.get('intervals')
        reason = None if self.intervals is None else check_intervals(self.intervals, self.p)
        reason = reason or check_setting('interval_level', settings.interval_level, self.meta)
        if reason:
            raise UserError(f'{self.model_path}: {reason}')
        self.assembler = grid.WindowAssembler(self.channels, self.d, self.dt,
                                              max_gap=min(settings.max_input_staleness, self.dt))
        self.window = torch.zeros(1, self.d, len(self.channels))
        self.window_input = self.window.numpy()  # [1, d, C] float32, filled in place
        self.window_array = self.window_input[0]
        self.roll_column = self.channels.index('roll')
        try:
            self.runner, self.runtime_note = runtime.make_runner(
                self.model, self.meta, settings.runtime)
        except RuntimeError as error:
            raise UserError(str(error)) from None
        self.runner(self.window_input)  # warm-up: the first call is the slow one
        self.frozen = {f'wave_{g}': input_checks.FrozenDetector(settings.gauge_frozen_after)
                       for g in self.gauges}
        self.frozen_since = dict.fromkeys(self.frozen)
        self.received = dict.fromkeys(self.channels, 0)
        self.rejected = dict.fromkeys(self.channels, 0)
        self.rejected_total = dict.fromkeys(self.channels, 0)
        self.rejected_reason = dict.fromkeys(self.channels, '')
        self.latencies = []
        self.forecasts = 0
        self.not_finite = 0
        self.tick = None
        self.roll = None
        self._forecast = None

    # -- settings that may change at run time
    def set_max_input_staleness(self, seconds):
        """Longest dropout bridged: never more than one grid step."""
        self.settings.max_input_staleness = seconds
        self.assembler.max_gap = min(seconds, self.dt)

    def set_gauge_frozen_after(self, seconds):
        """Seconds of one repeated gauge value that make the gauge frozen."""
        self.settings.gauge_frozen_after = seconds
        for detector in self.frozen.values():
            detector.frozen_after = seconds

    def restart(self):
        """Forget every sample (a new input source never shares a window with the old one)."""
        self.assembler.restart()
        self._reset_detectors()

    def _reset_detectors(self):
        for detector in self.frozen.values():
            detector.reset()

    # -- samples in
    def push_imu(self, stamp, x, y, z, w):
        """Take one IMU orientation (quaternion); return the rejection reason or None."""
        roll, reason = input_checks.imu_roll(x, y, z, w, self.settings.max_roll)
        if reason:
            self._count_rejection('roll', reason)
        self._add('roll', stamp, roll)
        return reason

    def push_gauge(self, channel, stamp, elevation):
        """Take one wave elevation of ``channel`` (``wave_<gauge>``); return the reason or None."""
        detector = self.frozen[channel]
        reason = input_checks.gauge_fault(elevation)
        since = None if reason else detector.update(stamp, elevation)
        if since is not None:
            if self.frozen_since[channel] is None:
                self.assembler.buffers[channel].invalidate_since(since)
            reason = f'frozen at {elevation:.6g} m since {since:.3f} s'
        self.frozen_since[channel] = since
        if reason:
            self._count_rejection(channel, reason)
            elevation = math.nan
        self._add(channel, stamp, elevation)
        return reason

    def count_undecodable(self, channel, reason):
        """Count a message that could not be decoded (nothing enters the grid)."""
        self._count_rejection(channel, reason)

    def _count_rejection(self, channel, reason):
        self.rejected[channel] += 1
        self.rejected_total[channel] += 1
        self.rejected_reason[channel] = reason

    def _add(self, channel, stamp, value):
        self.received[channel] += 1
        restarts = self.assembler.restarts
        self.assembler.push(channel, stamp, value)
        if self.assembler.restarts != restarts:
            self._reset_detectors()

    # -- forecasts out
    def forecast(self):
        """
        Forecast the next ready tick: return k (``self.roll`` holds the p values) or None.

        A non-finite model output is counted in ``not_finite`` and not returned.
        """
        tick = self.assembler.next_window(self.window_array)
        if tick is None:
            return None
        start = time.perf_counter()
        forecast = self.runner(self.window_input)
        roll = forecast.tolist()
        self.latencies.append(time.perf_counter() - start)
        if not all(map(math.isfinite, roll)):
            self.not_finite += 1
            return None
        self.forecasts += 1
        self.tick, self.roll, self._forecast = tick, roll, forecast
        return tick

    def interval(self):
        """Return (lower, upper), p floats each, of the last forecast; None without calibration."""
        if self.intervals is None or self._forecast is None:
            return None
        lower, upper = conformal.bounds(
            self._forecast[None], self.window_array[None, :, self.roll_column],
            self.intervals, self.settings.interval_level)
        return lower[0].tolist(), upper[0].tolist()

    def take_latencies(self):
        """Return the model-call durations [s] since the last call, and forget them."""
        latencies, self.latencies = self.latencies, []
        return latencies

    def take_period_counts(self, channel):
        """Return (received, rejected) samples of ``channel`` since the last call; reset them."""
        counts = self.received[channel], self.rejected[channel]
        self.received[channel] = self.rejected[channel] = 0
        return counts
