"""
The stateful forecaster the live node drives, sample by sample (ROS-free).

``LiveForecaster`` owns everything between a decoded input sample and a published forecast: the
model experts and their runtimes (``roll_forecaster.forecast.experts``), the input checks
(``roll_forecaster.data.input_checks``), the frozen-gauge detectors, the grid
(``roll_forecaster.data.grid.WindowAssembler``), the choice of the inputs a vessel has, the
intervals and the counters ``/diagnostics`` reports. The node only turns messages into
``push_imu`` / ``push_gauge`` calls and the result of ``forecast`` into messages; an offline tool
that feeds the same samples in the same order gets the same forecasts, by construction.

Whatever a vessel has: the adaptive forecaster subscribes to every input it may use (the
``channels`` setting: by default the contract's IMU roll and three gauges; ``roll_rate`` on
request), watches the first ``input_settle`` seconds of IMU stamps, then keeps the inputs that
delivered samples. An expert that needs an input the vessel lacks is left out (``left_out``
says why); the in-situ RLS experts use every input present, and run alone on a ship nobody
trained a model for (no artifact: ``dt``, ``lookback`` and ``horizon`` apply). Nothing is
published until some expert may be (the RLS ones after ``rls_warmup`` updates); the intervals
start from an artifact's calibration or, without one, from the first ``interval_warmup``
matured errors.
"""

import collections
from dataclasses import dataclass
import math
import pathlib
import time

import numpy as np
from roll_forecaster import ALL_CHANNELS, CHANNELS, GAUGES
from roll_forecaster.cli import UserError
from roll_forecaster.data import grid, input_checks
from roll_forecaster.forecast import conformal, online, runtime
from roll_forecaster.forecast.experts import (  # noqa: F401 (the forecaster's public names)
    check_intervals, ExpertSet, load_experts)


TIMINGS_KEPT = 10000  # forecast / learn durations held between two take_* calls, at most
MAX_TICKS_PER_CALL = 64  # ticks one ``forecast`` call works through when none can be published
TICKS_PER_SAMPLE = 64  # forecasts the node (and ``drive``) takes after one sample, at most

# The shipped expert set: the all-heading model (where the mixture starts) and the per-heading
# ones (files under models/, installed to share/roll_forecaster/models/).
SHIPPED_EXPERTS = ('convlstmpnet_d20_p20.pt', 'convlstmpnet_d20_p20_h150.pt',
                   'convlstmpnet_d20_p20_h120.pt', 'convlstmpnet_d20_p20_h090.pt')


@dataclass
class Settings:
    """What a user may set; every value is checked by ``check_setting``."""

    runtime: str = 'auto'
    gauge_names: tuple = tuple(GAUGES)
    channels: tuple = CHANNELS  # the inputs the vessel may have (adaptive: the RLS experts' ones)
    dt: float = 0.1  # s; the grid step, p and d of the RLS experts without any artifact
    horizon: int = 20
    lookback: int = 20
    input_settle: float = 2.0  # s of IMU stamps watched before the inputs present are chosen
    max_input_staleness: float = grid.DEFAULT_MAX_GAP  # s; the ceiling of the grid's gap rule
    gap_factor: float = grid.GAP_FACTOR  # nominal sample intervals that make a dropout
    max_roll_rate: float = input_checks.DEFAULT_MAX_ROLL_RATE  # rad/s
    max_roll: float = input_checks.DEFAULT_MAX_ROLL  # rad
    max_wave_elevation: float = input_checks.DEFAULT_MAX_ELEVATION  # m
    gauge_frozen_after: float = input_checks.DEFAULT_FROZEN_AFTER  # s
    interval_level: float = 0.9
    max_future_stamp: float = input_checks.DEFAULT_MAX_FUTURE  # s ahead of ``clock()`` at most
    # Adaptive mode (more than one model, or the RLS expert): see roll_forecaster.forecast.online.
    rls_expert: bool = False  # RLS ARX on the window
    rls_stacked: bool = False  # RLS on the window and the model experts' forecasts
    rls_long: bool = False  # RLS ARX on two windows back to back (2d ticks; with rls_expert)
    rls_forgetting: float = 0.9999
    rls_ridge: float = 1e-6
    rls_warmup: int = 200  # updates before the RLS expert joins the mixture
    mixture_discount: float = 0.999
    mixture_eta_scale: float = 1.0
    mixture_scale_free: bool = True  # eta per step from the best expert's mean squared error
    mixture_warmup: int = 20  # matured truths per step before the weights move off the start
    interval_adapt_rate: float = 0.2  # quantile-tracking step, a fraction of the start quantile
    interval_warmup: int = 100  # matured errors per step that start intervals without calibration


def check_setting(name, value, meta=None):
    """Return why ``value`` is not acceptable for setting ``name``, or None."""
    if name == 'gauge_names':
        unknown = [g for g in value if g not in GAUGES]
        if unknown or len(set(value)) != len(value):
            return f'gauge_names {list(value)} must be distinct names from {list(GAUGES)}'
    if name == 'channels':
        unknown = [c for c in value if c not in ALL_CHANNELS]
        if unknown or len(set(value)) != len(value) or 'roll' not in value:
            return (f'channels {list(value)} must be distinct names from {list(ALL_CHANNELS)}, '
                    'roll among them')
    if name in ('horizon', 'lookback', 'rls_warmup', 'interval_warmup') and not value >= 1:
        return f'{name} {value} must be at least 1'
    if name in ('dt', 'gap_factor') and not (math.isfinite(value) and value > 0):
        return f'{name} {value:g} must be positive'
    if name == 'input_settle' and not (math.isfinite(value) and value >= 0):
        return f'input_settle {value:g} must be a time (s) of at least 0'
    if name == 'runtime' and value not in runtime.RUNTIMES:
        return f'runtime {value!r} is not one of {runtime.RUNTIMES}'
    if name == 'rls_forgetting' and not 0.0 < value <= 1.0:
        return f'rls_forgetting {value:g} is not in (0, 1]'
    if name == 'mixture_discount' and not 0.0 < value <= 1.0:
        return f'mixture_discount {value:g} is not in (0, 1]'
    if name in ('rls_ridge', 'mixture_eta_scale', 'interval_adapt_rate') and not value > 0:
        return f'{name} {value:g} must be positive'
    if name == 'interval_level' and meta is not None and meta.get('adaptive'):
        if not 0.0 < value < 1.0:
            return f'interval_level {value:g} is not in (0, 1)'
        return None
    if name == 'interval_level' and meta is not None and 'intervals' in meta:
        levels = sorted(meta['intervals']['levels'])
        if f'{value:g}' not in levels:
            return f'interval_level {value:g}: the model is calibrated for levels {levels} only'
    return None


class LiveForecaster:
    """
    Forecast roll p steps ahead at every grid tick from IMU and gauge samples.

    Push samples with ``push_imu`` / ``push_roll`` / ``push_gauge`` (each returns the reason a
    sample was rejected, or None); then call ``forecast`` until it returns None: each call
    returns the next tick k whose forecast ``roll`` (p floats, rad, for (k+1..k+p)*dt) may be
    published. ``interval`` gives the bounds of that forecast.

    With one model and no RLS expert it is the static forecaster: that model's output and its
    split-conformal intervals, on the model's inputs. Otherwise it is adaptive: once the inputs
    are chosen (``choose_inputs``), every expert that can run forecasts each tick, the step-j
    forecasts made at tick k are scored when the grid reaches tick k+j (against the roll the
    window of tick k+j holds), the mixture weighs the experts per step by those scores
    (``online.ExponentialWeights``), the RLS experts learn from them, and the intervals adapt
    to the mixture's misses (``online.QuantileTracker``). Every piece restarts with the grid.
    The forecast of tick k uses what was learnt up to tick k - 1; ``learn`` (after publishing)
    adds what matured at k.
    """

    def __init__(self, model_paths, settings=None):
        self.settings = settings = settings or Settings()
        for name in ('runtime', 'gauge_names', 'channels', 'rls_forgetting', 'rls_ridge',
                     'mixture_discount', 'mixture_eta_scale', 'interval_adapt_rate', 'dt',
                     'horizon', 'lookback', 'gap_factor', 'input_settle', 'rls_warmup',
                     'interval_warmup'):
            reason = check_setting(name, getattr(settings, name))
            if reason:
                raise UserError(reason)
        paths = [model_paths] if isinstance(model_paths, (str, pathlib.Path)) else model_paths
        paths = [str(path) for path in paths]
        rls = settings.rls_expert or settings.rls_stacked
        if not paths and not rls:
            raise UserError('no expert models and no RLS expert: nothing to forecast with')
        self.candidates, bound_channels, bound_d = (
            load_experts(paths, settings.runtime) if paths else ([], (), 0))
        self.adaptive = len(self.candidates) > 1 or rls
        if self.candidates:
            first = self.candidates[0]
            self.p, self.dt = first.p, first.dt
            self.meta = dict(first.meta, adaptive=self.adaptive)
            self.model_path, self.model = first.path, first.module
            self.runtime_note = first.runtime_note
        else:
            self.p, self.dt = int(settings.horizon), float(settings.dt)
            self.meta = {'arch': 'rls', 'd': int(settings.lookback), 'p': self.p,
                         'dt': self.dt, 'channels': list(settings.channels), 'adaptive': True}
            self.model_path, self.model = 'in-situ RLS (no model artifact)', None
            self.runtime_note = 'numpy'
        reason = check_setting('interval_level', settings.interval_level, self.meta)
        if reason:
            raise UserError(f'{self.model_path}: {reason}')
        self.left_out = {}  # expert name -> why it does not run on this vessel
        if self.adaptive:
            self.inputs = tuple(c for c in ALL_CHANNELS if c in settings.channels and (
                not c.startswith('wave_') or c[len('wave_'):] in settings.gauge_names))
            for expert in self.candidates:
                missing = [c for c in expert.channels if c not in self.inputs]
                if missing:
                    self.left_out[expert.name] = f"needs {', '.join(missing)} (not an input)"
            d_probe = max([e.d for e in self.candidates] + [int(settings.lookback)])
        else:
            self.inputs = self.candidates[0].channels
            missing = [g for g in self.inputs if g.startswith('wave_')
                       and g[len('wave_'):] not in settings.gauge_names]
            if missing:
                raise UserError(f'{self.model_path}: model needs gauge(s) '
                                f"{[g[len('wave_'):] for g in missing]} but gauge_names is "
                                f'{list(settings.gauge_names)}')
            d_probe = self.candidates[0].d
        if 'roll' not in self.inputs:
            raise UserError(f'{self.model_path}: model channels {list(self.inputs)} lack roll')
        self.gauges = [c[len('wave_'):] for c in self.inputs if c.startswith('wave_')]
        # Until the inputs are chosen, the assembler holds every input (no window is built).
        self.assembler = grid.WindowAssembler(
            self.inputs, d_probe, self.dt, max_gap=settings.max_input_staleness,
            gap_factor=settings.gap_factor)
        self.channels, self.d, self.experts, self.names = self.inputs, d_probe, [], []
        self.chosen = False
        self.ready = False  # inputs chosen and some expert can run
        self.inputs_present = None
        self.ignored = dict.fromkeys(self.inputs, 0)  # samples of inputs left out after the choice
        self.warming_up = 0  # ticks forecast but not published (no expert ready yet)
        self._settle_from = None  # first IMU stamp since the grid (re)started
        self._restarts_at_settle = 0
        self.frozen = {c: input_checks.FrozenDetector(settings.gauge_frozen_after)
                       for c in self.inputs if c.startswith('wave_')}
        self.frozen_since = dict.fromkeys(self.frozen)
        self.received = dict.fromkeys(self.inputs, 0)
        self.rejected = dict.fromkeys(self.inputs, 0)
        self.rejected_total = dict.fromkeys(self.inputs, 0)
        self.rejected_reason = dict.fromkeys(self.inputs, '')
        # Durations [s] of ``forecast`` and (adaptive) ``learn`` since the last take_*: the
        # newest TIMINGS_KEPT of each, so a long offline drive that never takes them stays small.
        self.latencies = collections.deque(maxlen=TIMINGS_KEPT)
        self.learn_latencies = collections.deque(maxlen=TIMINGS_KEPT)
        self.forecasts = 0
        self.not_finite = 0
        self.tick = None
        self.roll = None
        self._forecast = None
        self._learn_tick = None  # adaptive: the tick whose matured truths ``learn`` takes next
        self._restarts_seen = 0
        self.clock = None  # callable giving the receiving clock (s), for the stamp check
        self.intervals = None
        self.tracker = None
        self._prebuilt = None  # the fused set of every candidate, built at start-up
        if self.adaptive and self.candidates:
            self._prebuilt = (bound_channels, bound_d, ExpertSet(
                self.candidates, (1, bound_d, len(bound_channels))))
        if not self.adaptive:
            self.choose_inputs(self.inputs)

    # -- which inputs this vessel has
    def settle_progress(self):
        """Return (seconds of IMU stamps watched, input_settle) while the inputs are unchosen."""
        if self._settle_from is None:
            return 0.0, self.settings.input_settle
        newest = self.assembler.buffers['roll'].newest
        return float(newest - self._settle_from), self.settings.input_settle

    def choose_inputs(self, present):
        """
        Fix the inputs to ``present`` (those that delivered): the experts, the grid, the pieces.

        The samples held so far stay (the first window needs no new ones). An expert that
        needs an input not present is left out (``left_out``); without any expert that can
        run, nothing is ever published (``stalled``).
        """
        present = tuple(c for c in self.inputs if c in present)
        self.inputs_present = present
        experts = []
        for expert in self.candidates:
            missing = [c for c in expert.channels if c not in present]
            if expert.name in self.left_out:
                continue
            if missing:
                self.left_out[expert.name] = f"needs {', '.join(missing)} (no samples)"
            else:
                experts.append(expert)
        s = self.settings
        rls = self.adaptive and (s.rls_expert or s.rls_stacked)
        used = set(present) if rls else {c for e in experts for c in e.channels}
        channels = tuple(c for c in self.inputs if c in used)
        d = max([e.d for e in experts] or [int(s.lookback)])
        self.experts, self.channels, self.d = experts, channels, d
        self.chosen = True
        self.assembler.keep_only(channels, d)
        for channel in self.inputs:
            if channel not in channels:
                self.frozen.pop(channel, None)
        if not experts and not rls:
            return
        for expert in experts:
            expert.bind(channels, d)
        self.window_input = np.zeros((1, d, len(channels)), dtype=np.float32)
        self.window_array = self.window_input[0]
        self.roll_column = channels.index('roll')
        for expert in experts:
            expert(self.window_input)  # warm-up: the first call is the slow one
        stacked = s.rls_stacked and bool(experts)  # without models it is the ARX again
        short = s.rls_expert or (s.rls_stacked and not stacked)
        self.long = short and s.rls_long and d <= self.p  # its first window is in the ring
        self.names = ([e.name for e in experts] + (['rls'] if short else [])
                      + (['rls_long'] if self.long else []) + (['rls_stacked'] if stacked else []))
        self.ready = bool(self.names) if self.adaptive else bool(experts)
        calibrated = [e for e in experts if e.meta.get('intervals') is not None]
        self.intervals = calibrated[0].meta['intervals'] if calibrated else None
        for expert in calibrated:
            reason = check_intervals(expert.meta['intervals'], self.p)
            if reason:
                raise UserError(f'{expert.path}: {reason}')
        if experts and experts[0] is not self.candidates[0]:
            self.model_path, self.model = experts[0].path, experts[0].module
            self.meta = dict(experts[0].meta, adaptive=self.adaptive)
        elif not experts:  # the in-situ experts alone, on the inputs present
            self.model_path, self.model = 'in-situ RLS (no model runs on these inputs)', None
            self.meta = {'arch': 'rls', 'd': d, 'p': self.p, 'dt': self.dt,
                         'channels': list(channels), 'adaptive': True}
        if self.adaptive:
            if d < self.p and rls:
                raise UserError(f'the RLS expert needs a look-back d >= p ({d} < {self.p})')
            if self._prebuilt is not None and self._prebuilt[:2] == (channels, d) and (
                    experts == self.candidates):
                self.expert_set = self._prebuilt[2]  # every expert kept, bound as at start-up
            else:  # a subset, or another window: built now, once
                self.expert_set = ExpertSet(experts, self.window_input.shape)
            self._prebuilt = None
            self.runtime_note = (experts[0].runtime_note + '; ' if experts else '') + (
                f'experts: {self.expert_set.note}')
            self._make_online(len(experts), stacked)

    @property
    def stalled(self):
        """Return why nothing can ever be forecast on the inputs present, or None."""
        if self.chosen and not self.ready:
            return (f'no expert can run on the inputs present ({", ".join(self.channels)}): '
                    + '; '.join(f'{name} {why}' for name, why in self.left_out.items()))
        return None

    def _watch_settle(self, channel, stamp):
        """Count IMU stamps after a (re)start; choose the inputs once enough were watched."""
        if self.assembler.restarts != self._restarts_at_settle:
            self._restarts_at_settle = self.assembler.restarts
            self._settle_from = None
        if channel != 'roll':
            return
        if self._settle_from is None:
            self._settle_from = self.assembler.buffers['roll'].oldest
        if stamp - self._settle_from >= self.settings.input_settle:
            self.choose_inputs([c for c in self.inputs if len(self.assembler.buffers[c]) >= 2])

    def _make_online(self, m, stacked):
        s, n = self.settings, len(self.names)
        window_features = self.d * len(self.channels)
        # The in-situ least-squares experts, as (index in the mixture, RLS, kind): one on the
        # window (the ARX, 'window'), one on the window of tick k - d and that of k back to
        # back ('long': 2d ticks; it nests the ARX; where the earlier window is missing, after a
        # start or a dropout, it forecasts as the ARX does), one on the window and the model
        # experts' forecasts of the tick ('stacked': linear stacking, it nests the ARX too).
        self.learners = []
        if 'rls' in self.names:
            self.learners.append((m, online.RecursiveLeastSquares(
                window_features, self.p, s.rls_forgetting, s.rls_ridge), 'window'))
        if self.long:
            self.learners.append((m + 1, online.RecursiveLeastSquares(
                2 * window_features, self.p, s.rls_forgetting, s.rls_ridge), 'long'))
        if stacked:
            self.learners.append((n - 1, online.RecursiveLeastSquares(
                window_features + m * self.p, self.p, s.rls_forgetting, s.rls_ridge),
                'stacked'))
        self.rls = self.learners[0][1] if 'rls' in self.names else None
        self.mixture = online.ExponentialWeights(
            n, self.p, s.mixture_discount, s.mixture_eta_scale, s.mixture_warmup,
            scale_free=s.mixture_scale_free, held_out=tuple(i for i, _, _ in self.learners))
        self.stacked_features = np.zeros(window_features + m * self.p)
        self.tracker = None
        if self.intervals is not None:
            self.tracker = online.QuantileTracker(
                self._start_quantiles(s.interval_level), s.interval_level, s.interval_adapt_rate)
        # Without a calibration: the newest interval_warmup matured errors per step start it.
        self.early_errors = np.zeros((s.interval_warmup, self.p))
        self.early_count = np.zeros(self.p, dtype=np.int64)
        size = self.p + 1  # the forecasts of the last p ticks are still waiting for truths
        self.ring_tick = np.full(size, -1, dtype=np.int64)
        self.ring_valid = np.zeros(size, dtype=bool)
        self.ring_predictions = np.zeros((size, n, self.p))
        self.ring_combined = np.zeros((size, self.p))
        self.ring_scale = np.ones(size)
        self.ring_q = np.full((size, self.p), np.inf)  # the q each interval was issued with
        self.ring_features = np.zeros((size, self.d * len(self.channels)))
        self.ring_long = np.zeros((size, 2 * self.d * len(self.channels)))
        self.ring_long_valid = np.zeros(size, dtype=bool)
        self.ring_roll = np.zeros((size, self.d))  # the roll column of each tick's window
        self.predictions = np.zeros((n, self.p))
        self.steps = np.arange(1, self.p + 1)  # the step-j forecast of tick k matures at k + j

    def _start_quantiles(self, level):
        """Return the start quantiles: the calibrated level nearest ``level``, or the errors."""
        if self.intervals is None:
            return conformal.calibrate(self.early_errors, np.ones(len(self.early_errors)),
                                       (level,), clip=True)[float(level)]
        levels = self.intervals['levels']
        nearest = min(levels, key=lambda key: abs(float(key) - level))
        return levels[nearest]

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

    def _restart_online(self):
        self._learn_tick = None
        self.ring_valid[:] = False
        if self.long:
            self.ring_long_valid[:] = False
        for _, learner, _ in self.learners:
            learner.reset()
        self.mixture.reset()
        if self.tracker is not None:
            self.tracker.reset()

    # -- settings that may change at run time
    def set_max_input_staleness(self, seconds):
        """Set the ceiling of the gap rule: the longest spacing ever interpolated over."""
        self.settings.max_input_staleness = seconds
        self.assembler.max_gap = seconds

    def set_gauge_frozen_after(self, seconds):
        """Set the seconds of one repeated gauge value that make the gauge frozen."""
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
    def push_imu(self, stamp, x, y, z, w, rate=None):
        """
        Take one IMU orientation (quaternion), and its roll rate if it gives one (rad/s).

        Return the rejection reason or None.
        """
        roll, reason = input_checks.imu_roll(x, y, z, w, self.settings.max_roll)
        if reason:
            self._count_rejection('roll', reason)
        return self._add_imu(stamp, roll, rate) or reason

    def push_roll(self, stamp, roll, rate=None):
        """Take one roll angle (rad), as an IMU orientation gives it; return the reason or None."""
        reason = input_checks.roll_fault(roll, self.settings.max_roll)
        if reason:
            self._count_rejection('roll', reason)
            roll = math.nan
        return self._add_imu(stamp, roll, rate) or reason

    def _add_imu(self, stamp, roll, rate):
        reason = self._refuse_stamp('roll', stamp)
        if reason:
            if 'roll_rate' in self.received and rate is not None:
                self._refuse_stamp('roll_rate', stamp)
            return reason
        self._add('roll', stamp, roll)
        if rate is not None and 'roll_rate' in self.received:
            rate_reason = input_checks.roll_rate_fault(rate, self.settings.max_roll_rate)
            if rate_reason:
                self._count_rejection('roll_rate', rate_reason)
                rate = math.nan
            self._add('roll_rate', stamp, rate)
        return None

    def push_gauge(self, channel, stamp, elevation):
        """Take one wave elevation of ``channel`` (``wave_<gauge>``); return the reason or None."""
        stamp_reason = self._refuse_stamp(channel, stamp)
        if stamp_reason:
            return stamp_reason  # before the frozen check: an untrusted stamp says nothing
        reason = input_checks.gauge_fault(elevation, self.settings.max_wave_elevation)
        detector = self.frozen.get(channel)
        since = None if reason or detector is None else detector.update(stamp, elevation)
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

    def _refuse_stamp(self, channel, stamp):
        """Return why the stamp is refused (counted; the grid blocks its place), or None."""
        now = self.clock() if self.clock is not None else None
        reason = input_checks.stamp_fault(stamp, now, self.settings.max_future_stamp)
        if reason:
            self.received[channel] += 1
            self._count_rejection(channel, reason)
            if channel in self.assembler.buffers:
                self.assembler.reject(channel)  # no window spans where that sample was
        return reason

    def _add(self, channel, stamp, value):
        """Put a sample with an accepted stamp on the grid (unless its input was left out)."""
        self.received[channel] += 1
        if channel not in self.assembler.buffers:
            self.ignored[channel] += 1
            return
        restarts = self.assembler.restarts
        accepted = self.assembler.push(channel, stamp, value)
        if self.assembler.restarts != restarts:
            self._reset_detectors()
        if accepted and not self.chosen:
            self._watch_settle(channel, stamp)

    # -- forecasts out
    def forecast(self):
        """
        Forecast the next ready tick that may be published: return k (``roll``: p values) or None.

        A tick whose forecast is not finite (counted in ``not_finite``), or made while no expert
        may be published yet (``warming_up``), is worked through and not returned; one call
        works through at most ``MAX_TICKS_PER_CALL`` ticks.
        """
        if not self.ready:
            return None
        for _ in range(MAX_TICKS_PER_CALL):
            tick = self.assembler.next_window(self.window_array)
            if tick is None:
                return None
            self.learn()  # adaptive: the last tick's truths, unless the caller learnt them
            start = time.perf_counter()
            if self.adaptive:
                if self.assembler.restarts != self._restarts_seen:
                    self._restarts_seen = self.assembler.restarts
                    self._restart_online()
                forecast = self._adapt(tick)
            else:
                forecast = self.experts[0](self.window_input)
            roll = forecast.tolist()
            self.latencies.append(time.perf_counter() - start)
            if self.adaptive and not self.mixture.active.any():
                self.warming_up += 1  # only RLS experts, none has warmed up
                continue
            if not all(map(math.isfinite, roll)):
                self.not_finite += 1
                continue
            self.forecasts += 1
            self.tick, self.roll, self._forecast = tick, roll, forecast
            return tick
        return None

    def _adapt(self, tick):
        """
        Forecast tick k with what the mixture and the learners know from ticks before k.

        The truths that mature at k (the roll its window ends on) wait for ``learn``, so the
        path from a sample to its forecast holds only the experts and the combination.
        """
        window = self.window_array.astype(np.float64)
        features = window.reshape(-1)
        predictions = self.predictions
        self.expert_set(self.window_input, predictions)
        slot = tick % len(self.ring_tick)
        if self.long:
            earlier = (tick - self.d) % len(self.ring_tick)
            known = self.ring_valid[earlier] and self.ring_tick[earlier] == tick - self.d
            self.ring_long_valid[slot] = known
            if known:
                self.ring_long[slot, :len(features)] = self.ring_features[earlier]
                self.ring_long[slot, len(features):] = features
        for index, learner, kind in self.learners:
            if kind == 'long':
                predictions[index] = (learner.predict(self.ring_long[slot])
                                      if self.ring_long_valid[slot] else predictions[index - 1])
            else:
                predictions[index] = learner.predict(
                    self._learner_features(features, predictions, kind == 'stacked'))
        combined = self.mixture.combine(predictions)
        self.ring_tick[slot], self.ring_valid[slot] = tick, True
        self.ring_predictions[slot] = predictions
        self.ring_combined[slot] = combined
        self.ring_features[slot] = features
        self.ring_roll[slot] = window[:, self.roll_column]
        self.ring_q[slot] = self.tracker.q if self.tracker is not None else np.inf
        if self.intervals is not None:
            self.ring_scale[slot] = conformal.window_scale(
                window[None, :, self.roll_column], self.intervals['scale'],
                self.intervals['scale_floor_rad'])[0]
        self._learn_tick = tick
        return combined

    def learn(self):
        """
        Score what matured at the last tick forecast, and learn from it; then nothing to do.

        The step-j forecast of tick k - j meets its truth, the roll of tick k, for j = 1..p;
        the RLS experts take the window of tick k - p and the p rolls after it. The node calls
        this after publishing the forecast of k; ``forecast`` calls it first when nobody did,
        so the numbers are the same either way (and offline equals live).
        """
        tick, self._learn_tick = self._learn_tick, None
        if tick is None:
            return
        start = time.perf_counter()
        size = len(self.ring_tick)
        roll = self.ring_roll[tick % size]
        truth = roll[-1]
        slots = (tick - self.steps) % size
        matured = self.ring_valid[slots] & (self.ring_tick[slots] == tick - self.steps)
        if matured.any():
            slots, columns = slots[matured], self.steps[matured] - 1
            self.mixture.score_steps(columns, self.ring_predictions[slots, :, columns].T, truth)
            misses = np.abs(truth - self.ring_combined[slots, columns])
            if self.tracker is not None:
                issued = self.ring_q[slots, columns]
                known = np.isfinite(issued)  # not those issued before the intervals started
                self.tracker.score_steps(columns[known], (misses / self.ring_scale[slots])[known],
                                         issued[known])
            else:
                self._take_early_errors(columns, misses)
        slot = (tick - self.p) % size
        if self.learners and self.ring_valid[slot] and self.ring_tick[slot] == tick - self.p:
            target = roll[-self.p:]
            for index, learner, kind in self.learners:
                if kind == 'long':
                    if not self.ring_long_valid[slot]:
                        continue
                    learner.update(self.ring_long[slot], target)
                else:
                    learner.update(self._learner_features(
                        self.ring_features[slot], self.ring_predictions[slot],
                        kind == 'stacked'), target)
                if learner.updates == self.settings.rls_warmup:
                    self.mixture.join(index)
                elif learner.updates == 0:  # it reset: out until it has warmed up again
                    self.mixture.active[index] = False
        self.learn_latencies.append(time.perf_counter() - start)

    def _take_early_errors(self, columns, misses):
        """Keep the newest matured errors; start the intervals from them once there are enough."""
        warmup = len(self.early_errors)
        self.early_errors[self.early_count[columns] % warmup, columns] = misses
        self.early_count[columns] += 1
        if self.early_count.min() >= warmup and self.mixture.active.any():
            s = self.settings
            self.tracker = online.QuantileTracker(
                self._start_quantiles(s.interval_level), s.interval_level, s.interval_adapt_rate)

    def _learner_features(self, window_features, predictions, stacked):
        """Return the regressors of an RLS expert: the window, and (stacked) the forecasts."""
        if not stacked:
            return window_features
        out, split = self.stacked_features, len(window_features)
        out[:split] = window_features
        out[split:] = predictions[:len(self.experts)].reshape(-1)
        if not math.isfinite(out[split:].sum()):  # an expert gone non-finite is out: zeros
            np.nan_to_num(out[split:], copy=False)
        return out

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

    def expert_weights(self):
        """Return the mixture weights [N, p] (adaptive), or None."""
        return self.mixture.weights if self.adaptive else None

    def take_latencies(self):
        """Return the forecast durations [s] since the last call, and forget them."""
        latencies = list(self.latencies)
        self.latencies.clear()
        return latencies

    def take_learn_latencies(self):
        """Return the ``learn`` durations [s] since the last call, and forget them."""
        latencies = list(self.learn_latencies)
        self.learn_latencies.clear()
        return latencies

    def take_period_counts(self, channel):
        """Return (received, rejected) samples of ``channel`` since the last call; reset them."""
        counts = self.received[channel], self.rejected[channel]
        self.received[channel] = self.rejected[channel] = 0
        return counts


def drive(forecaster, samples, on_forecast=None):
    """
    Feed recorded samples to ``forecaster`` as the node does; call ``on_forecast(forecaster)``.

    ``samples`` maps channel to (stamps s, values): roll in rad (from the IMU quaternion, as the
    node computes it), ``roll_rate`` in rad/s (from the same IMU messages), elevations in m; an
    input the forecaster may use but ``samples`` lacks is a sensor the vessel does not have.
    They are pushed in stamp order (roll with its rate, as one IMU message), then ``forecast``
    until it returns None (at most ``TICKS_PER_SAMPLE`` times) with ``learn`` after each
    forecast, exactly as the node's callbacks do, so the forecasts equal the live ones.
    """
    rates = {}
    if 'roll_rate' in forecaster.inputs and 'roll_rate' in samples:
        rates = dict(zip(map(float, samples['roll_rate'][0]), map(float, samples['roll_rate'][1])))
    events = []
    for order, channel in enumerate(forecaster.inputs):
        if channel == 'roll_rate' or channel not in samples:
            continue
        stamps, values = samples[channel]
        events += [(float(s), order, channel, float(v)) for s, v in zip(stamps, values)]
    events.sort(key=lambda event: (event[0], event[1]))
    for stamp, _, channel, value in events:
        if channel == 'roll':
            forecaster.push_roll(stamp, value, rates.get(stamp))
        else:
            forecaster.push_gauge(channel, stamp, value)
        for _ in range(TICKS_PER_SAMPLE):
            if forecaster.forecast() is None:
                break
            if on_forecast is not None:
                on_forecast(forecaster)
            forecaster.learn()  # as the node does after publishing
