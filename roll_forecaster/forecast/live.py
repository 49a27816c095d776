"""
The stateful forecaster the live node drives, sample by sample (ROS-free).

``LiveForecaster`` owns everything between a decoded input sample and a published forecast: the
model artifact and its runtime, the input checks (``roll_forecaster.data.input_checks``), the
frozen-gauge detectors, the grid (``roll_forecaster.data.grid.WindowAssembler``), the intervals
and the counters ``/diagnostics`` reports. The node only turns messages into ``push_imu`` /
``push_gauge`` calls and the result of ``forecast`` into messages; an offline tool that feeds
the same samples in the same order gets the same forecasts, by construction.
"""

import collections
from dataclasses import dataclass
import math
import pathlib
import time

import numpy as np
from roll_forecaster import CHANNELS, GAUGES
from roll_forecaster.cli import UserError
from roll_forecaster.data import grid, input_checks
from roll_forecaster.forecast import artifact, conformal, online, runtime


TIMINGS_KEPT = 10000  # forecast / learn durations held between two take_* calls, at most

# The shipped expert set: the all-heading model (where the mixture starts) and the per-heading
# ones (files under models/, installed to share/roll_forecaster/models/).
SHIPPED_EXPERTS = ('convlstmpnet_d20_p20.pt', 'convlstmpnet_d20_p20_h150.pt',
                   'convlstmpnet_d20_p20_h120.pt', 'convlstmpnet_d20_p20_h090.pt')


@dataclass
class Settings:
    """What a user may set; every value is checked by ``check_setting``."""

    runtime: str = 'auto'
    gauge_names: tuple = tuple(GAUGES)
    max_input_staleness: float = grid.DEFAULT_MAX_GAP  # s; the grid bridges min(this, dt)
    max_roll: float = input_checks.DEFAULT_MAX_ROLL  # rad
    max_wave_elevation: float = input_checks.DEFAULT_MAX_ELEVATION  # m
    gauge_frozen_after: float = input_checks.DEFAULT_FROZEN_AFTER  # s
    interval_level: float = 0.9
    max_future_stamp: float = input_checks.DEFAULT_MAX_FUTURE  # s ahead of ``clock()`` at most
    # Adaptive mode (more than one model, or the RLS expert): see roll_forecaster.forecast.online.
    rls_expert: bool = False  # RLS ARX on the window
    rls_stacked: bool = False  # RLS on the window and the model experts' forecasts
    rls_forgetting: float = 0.9999
    rls_ridge: float = 1e-6
    rls_warmup: int = 200  # updates before the RLS expert joins the mixture
    mixture_discount: float = 0.999
    mixture_eta_scale: float = 1.0
    mixture_scale_free: bool = True  # eta per step from the best expert's mean squared error
    mixture_warmup: int = 20  # matured truths per step before the weights move off the start
    interval_adapt_rate: float = 0.2  # quantile-tracking step, a fraction of the start quantile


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


class Expert:
    """One model artifact of the set, with its runtime and where its window comes from."""

    def __init__(self, path, runtime_name, assembler_channels, d_max):
        self.path = str(path)
        self.module, self.meta = artifact.load(self.path)
        self.name = pathlib.Path(self.path).stem
        self.channels = tuple(self.meta['channels'])
        self.d, self.p, self.dt = self.meta['d'], self.meta['p'], float(self.meta['dt'])
        try:
            self.runner, self.runtime_note = runtime.make_runner(
                self.module, self.meta, runtime_name)
        except RuntimeError as error:
            raise UserError(f'{self.path}: {error}') from None
        self.columns = [assembler_channels.index(c) for c in self.channels]
        self.rows = slice(d_max - self.d, d_max)
        self.shares_window = self.d == d_max and tuple(self.channels) == assembler_channels
        self.input = np.zeros((1, self.d, len(self.channels)), dtype=np.float32)

    def __call__(self, window_input):
        """Forecast [p] rad from the assembler's window [1, d_max, C]."""
        if self.shares_window:
            return self.runner(window_input)
        self.input[0] = window_input[0][self.rows][:, self.columns]
        return self.runner(self.input)


class ExpertSet:
    """
    Every expert's forecast of one window: the ONNX Runtime ones in one session, others alone.

    The fused session (``runtime.FusedOnnxRunner``) is used only if it reproduces each expert's
    own runner on probe windows within ``runtime.PARITY_RAD``; ``note`` says what runs.
    """

    def __init__(self, experts, window_shape, seed=0):
        self.experts = experts
        onnx = [i for i, expert in enumerate(experts)
                if isinstance(expert.runner, runtime.OnnxRuntimeRunner)]
        self.fused, self.fused_index = None, []
        self.note = f'{len(experts)} runner(s), one call each'
        if len(onnx) > 1:
            try:
                fused = runtime.FusedOnnxRunner([
                    (experts[i].runner, None if experts[i].shares_window else experts[i].rows,
                     experts[i].columns) for i in onnx])
                rng = np.random.default_rng(seed)
                error = 0.0
                for _ in range(4):
                    window = rng.uniform(-0.5, 0.5, window_shape).astype(np.float32)
                    error = max(error, max(float(np.max(np.abs(value - experts[i](window))))
                                           for i, value in zip(onnx, fused(window))))
            except Exception as exc:  # an ONNX graph the composition cannot take
                reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                self.note += f' (no fused session: {reason})'
            else:
                if error <= runtime.PARITY_RAD:
                    self.fused, self.fused_index = fused, onnx
                    self.note = (f'{len(onnx)} in one ONNX Runtime session (parity {error:.1e}'
                                 f' rad), {len(experts) - len(onnx)} alone')
        self.alone = [i for i in range(len(experts)) if i not in self.fused_index]

    def __call__(self, window_input, out):
        """Write each expert's forecast [p] of the window [1, d, C] into the rows of ``out``."""
        if self.fused is not None:
            for i, value in zip(self.fused_index, self.fused(window_input)):
                out[i] = value
        for i in self.alone:
            out[i] = self.experts[i](window_input)


def load_experts(paths, runtime_name):
    """Load every artifact; a different dt or p than the first's is a UserError."""
    metas = [(path, artifact.load(path)[1]) for path in paths]
    if not metas:
        raise UserError('no expert models given')
    first_path, first = metas[0]
    for path, meta in metas[1:]:
        if float(meta['dt']) != float(first['dt']) or meta['p'] != first['p']:
            raise UserError(
                f"{path}: dt={meta['dt']} p={meta['p']} differ from {first_path}'s dt="
                f"{first['dt']} p={first['p']}: every expert forecasts the same steps")
    used = {c for _, meta in metas for c in meta['channels']}
    channels = tuple(c for c in CHANNELS if c in used)
    d_max = max(meta['d'] for _, meta in metas)
    return [Expert(path, runtime_name, channels, d_max) for path, _ in metas], channels, d_max


class LiveForecaster:
    """
    Forecast roll p steps ahead at every grid tick from IMU and gauge samples.

    Push samples with ``push_imu`` / ``push_gauge`` (each returns the reason a sample was
    rejected, or None); then call ``forecast`` until it returns None: each call assembles at
    most one window and returns the tick k whose forecast ``roll`` (p floats, rad, for
    (k+1..k+p)*dt) it made. ``interval`` gives the bounds of that forecast.

    With one model and no RLS expert it is the static forecaster: that model's output and its
    split-conformal intervals. With several models (``model_paths``) or ``rls_expert`` it is
    adaptive: every expert forecasts each tick, the step-j forecasts made at tick k are scored
    when the grid reaches tick k+j (against the roll the window of tick k+j holds), the
    mixture weighs the experts per step by those scores (``online.ExponentialWeights``), the RLS
    expert learns from them, and the intervals adapt to the mixture's misses
    (``online.QuantileTracker``). Every piece restarts with the grid. The forecast of tick k
    uses what was learnt up to tick k - 1; ``learn`` (after publishing) adds what matured at k.
    """

    def __init__(self, model_paths, settings=None):
        self.settings = settings = settings or Settings()
        for name in ('runtime', 'gauge_names', 'rls_forgetting', 'rls_ridge', 'mixture_discount',
                     'mixture_eta_scale', 'interval_adapt_rate'):
            reason = check_setting(name, getattr(settings, name))
            if reason:
                raise UserError(reason)
        paths = [model_paths] if isinstance(model_paths, (str, pathlib.Path)) else model_paths
        self.experts, self.channels, self.d = load_experts([str(p) for p in paths],
                                                           settings.runtime)
        first = self.experts[0]
        self.model_path, self.model = first.path, first.module
        self.p, self.dt = first.p, first.dt
        self.adaptive = len(self.experts) > 1 or settings.rls_expert or settings.rls_stacked
        self.meta = dict(first.meta, adaptive=self.adaptive)
        self.runtime_note = first.runtime_note
        self.gauges = [c[len('wave_'):] for c in self.channels if c != 'roll']
        if 'roll' not in self.channels:
            raise UserError(f'{self.model_path}: model channels {list(self.channels)} lack roll')
        missing = [g for g in self.gauges if g not in settings.gauge_names]
        if missing:
            raise UserError(f'{self.model_path}: model needs gauge(s) {missing} but gauge_names '
                            f'is {list(settings.gauge_names)}')
        calibrated = [e for e in self.experts if e.meta.get('intervals') is not None]
        self.intervals = calibrated[0].meta['intervals'] if calibrated else None
        for expert in calibrated:
            reason = check_intervals(expert.meta['intervals'], self.p)
            if reason:
                raise UserError(f'{expert.path}: {reason}')
        reason = check_setting('interval_level', settings.interval_level, self.meta)
        if reason:
            raise UserError(f'{self.model_path}: {reason}')
        if self.adaptive and (settings.rls_expert or settings.rls_stacked) and self.d < self.p:
            raise UserError(f'the RLS expert needs a look-back d >= p ({self.d} < {self.p})')
        self.assembler = grid.WindowAssembler(self.channels, self.d, self.dt,
                                              max_gap=min(settings.max_input_staleness, self.dt))
        self.window_input = np.zeros((1, self.d, len(self.channels)), dtype=np.float32)
        self.window_array = self.window_input[0]
        self.roll_column = self.channels.index('roll')
        for expert in self.experts:
            expert(self.window_input)  # warm-up: the first call is the slow one
        self.names = ([e.name for e in self.experts] + (['rls'] if settings.rls_expert else [])
                      + (['rls_stacked'] if settings.rls_stacked else []))
        if self.adaptive:
            self.expert_set = ExpertSet(self.experts, self.window_input.shape)
            self.runtime_note += f'; experts: {self.expert_set.note}'
            self._make_online()
        self.frozen = {f'wave_{g}': input_checks.FrozenDetector(settings.gauge_frozen_after)
                       for g in self.gauges}
        self.frozen_since = dict.fromkeys(self.frozen)
        self.received = dict.fromkeys(self.channels, 0)
        self.rejected = dict.fromkeys(self.channels, 0)
        self.rejected_total = dict.fromkeys(self.channels, 0)
        self.rejected_reason = dict.fromkeys(self.channels, '')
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

    def _make_online(self):
        s, n, m = self.settings, len(self.names), len(self.experts)
        window_features = self.d * len(self.channels)
        # The in-situ least-squares experts, as (index in the mixture, RLS, stacked?): one on
        # the window (ARX), one on the window and the model experts' forecasts of the tick
        # (linear stacking; it nests the ARX, so it cannot lose to it by more than its noise).
        self.learners = []
        if s.rls_expert:
            self.learners.append((m, online.RecursiveLeastSquares(
                window_features, self.p, s.rls_forgetting, s.rls_ridge), False))
        if s.rls_stacked:
            self.learners.append((n - 1, online.RecursiveLeastSquares(
                window_features + m * self.p, self.p, s.rls_forgetting, s.rls_ridge), True))
        self.rls = self.learners[0][1] if s.rls_expert else None
        self.mixture = online.ExponentialWeights(
            n, self.p, s.mixture_discount, s.mixture_eta_scale, s.mixture_warmup,
            scale_free=s.mixture_scale_free, held_out=tuple(i for i, _, _ in self.learners))
        self.stacked_features = np.zeros(window_features + m * self.p)
        self.tracker = None
        if self.intervals is not None:
            self.tracker = online.QuantileTracker(
                self._start_quantiles(s.interval_level), s.interval_level, s.interval_adapt_rate)
        size = self.p + 1  # the forecasts of the last p ticks are still waiting for truths
        self.ring_tick = np.full(size, -1, dtype=np.int64)
        self.ring_valid = np.zeros(size, dtype=bool)
        self.ring_predictions = np.zeros((size, n, self.p))
        self.ring_combined = np.zeros((size, self.p))
        self.ring_scale = np.ones(size)
        self.ring_q = np.zeros((size, self.p))  # the quantiles each interval was issued with
        self.ring_features = np.zeros((size, self.d * len(self.channels)))
        self.ring_roll = np.zeros((size, self.d))  # the roll column of each tick's window
        self.predictions = np.zeros((n, self.p))
        self.steps = np.arange(1, self.p + 1)  # the step-j forecast of tick k matures at k + j

    def _start_quantiles(self, level):
        """Return the split-conformal quantiles of the calibrated level nearest ``level``."""
        levels = self.intervals['levels']
        nearest = min(levels, key=lambda key: abs(float(key) - level))
        return levels[nearest]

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
        for _, learner, _ in self.learners:
            learner.reset()
        self.mixture.reset()
        if self.tracker is not None:
            self.tracker.reset()

    # -- settings that may change at run time
    def set_max_input_staleness(self, seconds):
        """Set the longest dropout bridged (never more than one grid step)."""
        self.settings.max_input_staleness = seconds
        self.assembler.max_gap = min(seconds, self.dt)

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
    def push_imu(self, stamp, x, y, z, w):
        """Take one IMU orientation (quaternion); return the rejection reason or None."""
        roll, reason = input_checks.imu_roll(x, y, z, w, self.settings.max_roll)
        if reason:
            self._count_rejection('roll', reason)
        return self._add('roll', stamp, roll) or reason

    def push_roll(self, stamp, roll):
        """Take one roll angle (rad), as an IMU orientation gives it; return the reason or None."""
        reason = input_checks.roll_fault(roll, self.settings.max_roll)
        if reason:
            self._count_rejection('roll', reason)
            roll = math.nan
        return self._add('roll', stamp, roll) or reason

    def push_gauge(self, channel, stamp, elevation):
        """Take one wave elevation of ``channel`` (``wave_<gauge>``); return the reason or None."""
        detector = self.frozen[channel]
        stamp_reason = self._refuse_stamp(channel, stamp)
        if stamp_reason:
            return stamp_reason  # before the frozen check: an untrusted stamp says nothing
        reason = input_checks.gauge_fault(elevation, self.settings.max_wave_elevation)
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

    def _refuse_stamp(self, channel, stamp):
        """Return why the stamp is refused (counted; the grid blocks its place), or None."""
        now = self.clock() if self.clock is not None else None
        reason = input_checks.stamp_fault(stamp, now, self.settings.max_future_stamp)
        if reason:
            self.received[channel] += 1
            self._count_rejection(channel, reason)
            self.assembler.reject(channel)  # no window spans where that sample was
        return reason

    def _add(self, channel, stamp, value):
        """Put a sample on the grid unless its stamp is refused; return that reason or None."""
        if channel == 'roll':
            reason = self._refuse_stamp(channel, stamp)
            if reason:
                return reason
        self.received[channel] += 1
        restarts = self.assembler.restarts
        self.assembler.push(channel, stamp, value)
        if self.assembler.restarts != restarts:
            self._reset_detectors()
        return None

    # -- forecasts out
    def forecast(self):
        """
        Forecast the next ready tick: return k (``self.roll`` holds the p values) or None.

        A non-finite forecast is counted in ``not_finite`` and not returned.
        """
        tick = self.assembler.next_window(self.window_array)
        if tick is None:
            return None
        self.learn()  # adaptive: what the last tick's truths teach, unless the caller learnt it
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
        if not all(map(math.isfinite, roll)):
            self.not_finite += 1
            return None
        self.forecasts += 1
        self.tick, self.roll, self._forecast = tick, roll, forecast
        return tick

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
        for index, learner, stacked in self.learners:
            predictions[index] = learner.predict(
                self._learner_features(features, predictions, stacked))
        combined = self.mixture.combine(predictions)
        slot = tick % len(self.ring_tick)
        self.ring_tick[slot], self.ring_valid[slot] = tick, True
        self.ring_predictions[slot] = predictions
        self.ring_combined[slot] = combined
        self.ring_features[slot] = features
        self.ring_roll[slot] = window[:, self.roll_column]
        if self.intervals is not None:
            self.ring_q[slot] = self.tracker.q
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
            if self.tracker is not None:
                misses = np.abs(truth - self.ring_combined[slots, columns])
                self.tracker.score_steps(columns, misses / self.ring_scale[slots],
                                         self.ring_q[slots, columns])
        slot = (tick - self.p) % size
        if self.learners and self.ring_valid[slot] and self.ring_tick[slot] == tick - self.p:
            target = roll[-self.p:]
            for index, learner, stacked in self.learners:
                learner.update(self._learner_features(
                    self.ring_features[slot], self.ring_predictions[slot], stacked), target)
                if learner.updates == self.settings.rls_warmup:
                    self.mixture.join(index)
                elif learner.updates == 0:  # it reset: out until it has warmed up again
                    self.mixture.active[index] = False
        self.learn_latencies.append(time.perf_counter() - start)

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
        """Return (lower, upper), p floats each, of the last forecast; None without calibration."""
        if self.intervals is None or self._forecast is None:
            return None
        if self.adaptive:
            slot = self.tick % len(self.ring_tick)
            half = self.ring_scale[slot] * self.ring_q[slot]
            return (self._forecast - half).tolist(), (self._forecast + half).tolist()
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
    node computes it), elevations in m. They are pushed in stamp order, one ``forecast`` call
    after each sample and ``learn`` after each forecast, exactly as the node's callbacks do, so
    the forecasts equal the live ones.
    """
    events = []
    for order, channel in enumerate(forecaster.channels):
        stamps, values = samples[channel]
        events += [(float(s), order, channel, float(v)) for s, v in zip(stamps, values)]
    events.sort(key=lambda event: (event[0], event[1]))
    for stamp, _, channel, value in events:
        if channel == 'roll':
            forecaster.push_roll(stamp, value)
        else:
            forecaster.push_gauge(channel, stamp, value)
        if forecaster.forecast() is not None:
            if on_forecast is not None:
                on_forecast(forecaster)
            forecaster.learn()  # as the node does after publishing
