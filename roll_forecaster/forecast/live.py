"""
The stateful forecaster the live node drives, sample by sample (ROS-free).

``LiveForecaster`` owns everything between a decoded input sample and a published forecast: the
model experts and their runtimes (``roll_forecaster.forecast.experts``), the input checks
(``roll_forecaster.data.input_checks``), the frozen-gauge detectors, the grid
(``roll_forecaster.data.assembler.WindowAssembler``), the choice of the inputs a vessel has, the
intervals and the counters ``/diagnostics`` reports. The node only turns messages into
``push_imu`` / ``push_gauge`` calls and the result of ``forecast`` into messages; an offline tool
that feeds the same samples in the same order (``roll_forecaster.forecast.feed.drive``) gets the
same forecasts, by construction.

Whatever a vessel has: the adaptive forecaster subscribes to every input it may use (the
``channels`` setting: by default the contract's IMU roll and three gauges; ``roll_rate`` on
request), watches the first ``input_settle`` seconds of IMU stamps, then keeps the inputs that
delivered samples. An expert that needs an input the vessel lacks is left out (``left_out``
says why); the in-situ RLS experts use every input present, and run alone on a ship nobody
trained a model for (no artifact: ``dt``, ``lookback`` and ``horizon`` apply). Nothing is
published until some expert may be (the RLS ones after ``rls_warmup`` updates). The band and
the exceedance probabilities come from the forecast's recent whole-horizon errors
(``forecast.predictive``) once ``interval_warmup`` have matured; the band starts from an
artifact's calibration before that.

This module wires the object's parts and forecasts each tick. The parts own their state and
live in their own modules, one idea each; none reads another's attributes, the forecaster hands
each what it needs: the samples in and the grid (``intake.SampleIntake``), the settling watch
and the choice of inputs (``inputs.SettleWatch``, ``inputs.choose``), the mixture and its
learners (``adaptive.AdaptiveMixture``), and the band and probabilities (``coverage.Band``);
the settings are ``settings.Settings``.
"""

import collections
import dataclasses
import math
import pathlib
import time

import numpy as np
from roll_forecaster import ALL_CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.forecast.adaptive import AdaptiveMixture
from roll_forecaster.forecast.coverage import Band
from roll_forecaster.forecast.experts import check_intervals, ExpertSet, load_experts
from roll_forecaster.forecast.inputs import choose, SettleWatch
from roll_forecaster.forecast.intake import SampleIntake
from roll_forecaster.forecast.settings import check_setting, Settings


TIMINGS_KEPT = 10000  # forecast durations held between two take_latencies calls, at most
MAX_TICKS_PER_CALL = 64  # ticks one ``forecast`` call works through when none can be published


class LiveForecaster:
    """
    Forecast roll p steps ahead at every grid tick from IMU and gauge samples.

    Push samples with ``push_imu`` / ``push_roll`` / ``push_gauge`` (each returns the reason a
    sample was rejected, or None); then call ``forecast`` until it returns None: each call
    returns the next tick k whose forecast ``roll`` (p floats, rad, for (k+1..k+p)*dt) may be
    published. ``interval`` gives the bounds of that forecast, ``exceedance`` its probabilities.

    With one model and no RLS expert it is the static forecaster: that model's output on the
    model's inputs. Otherwise it is adaptive: once the inputs are chosen (``choose_inputs``),
    every expert that can run forecasts each tick, the step-j forecasts made at tick k are
    scored when the grid reaches tick k+j (against the roll the window of tick k+j holds), the
    mixture weighs the experts per step by those scores (``online.ExponentialWeights``) and the
    RLS experts learn from them (``mixture``, an ``adaptive.AdaptiveMixture``). Either way the
    band and the probabilities come from the published forecasts' whole-horizon errors
    (``band``, a ``coverage.Band``). Every part restarts with the grid (``intake``).
    The forecast of tick k uses what was learnt up to tick k - 1; ``learn`` (after publishing)
    adds what matured at k.
    """

    def __init__(self, model_paths, settings=None):
        self.settings = settings = settings or Settings()
        for name in (field.name for field in dataclasses.fields(settings)):
            reason = check_setting(name, getattr(settings, name))
            if reason:
                raise UserError(reason)
        if settings.interval_warmup > settings.error_window:  # at start, not at the input choice
            raise UserError(f'interval_warmup {settings.interval_warmup} exceeds error_window '
                            f'{settings.error_window}: the band would never come from the errors')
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
            self.model_path = first.path
            self.runtime_note = first.runtime_note
        else:
            self.p, self.dt = int(settings.horizon), float(settings.dt)
            self.meta = {'arch': 'rls', 'd': int(settings.lookback), 'p': self.p,
                         'dt': self.dt, 'channels': list(settings.channels), 'adaptive': True}
            self.model_path = 'in-situ RLS (no model artifact)'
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
        # Until the inputs are chosen, the grid holds every input (no window is built).
        self.intake = SampleIntake(self.inputs, d_probe, self.dt, settings, self._accepted)
        self.watch = SettleWatch(settings.input_settle)
        self.channels, self.d, self.experts, self.names = self.inputs, d_probe, [], []
        self.chosen = False
        self.ready = False  # inputs chosen and some expert can run
        self.inputs_present = None
        self.mixture = None  # the adaptive mixture, once the inputs are chosen
        self.band = None  # the band and the probabilities, once the inputs are chosen
        self.intervals = None  # the artifact's calibration the band starts from
        self.warming_up = 0  # ticks forecast but not published (no expert ready yet)
        # Durations [s] of ``forecast`` since the last take_latencies: the newest TIMINGS_KEPT,
        # so a long offline drive that never takes them stays small.
        self.latencies = collections.deque(maxlen=TIMINGS_KEPT)
        self.forecasts = 0
        self.not_finite = 0
        self.tick = None
        self.roll = None
        self._forecast = None
        self._restarts_seen = 0
        self._prebuilt = None  # the fused set of every candidate, built at start-up
        if self.adaptive and self.candidates:
            self._prebuilt = (bound_channels, bound_d, ExpertSet(
                self.candidates, (1, bound_d, len(bound_channels))))
        if not self.adaptive:
            self.choose_inputs(self.inputs)

    # -- samples in (``intake``), and the choice of inputs they lead to
    def push_imu(self, stamp, x, y, z, w, rate=None):
        """Take one IMU orientation (quaternion) and its roll rate (rad/s) if it gives one."""
        return self.intake.push_imu(stamp, x, y, z, w, rate)

    def push_roll(self, stamp, roll, rate=None):
        """Take one roll angle (rad), as an IMU orientation gives it; return the reason or None."""
        return self.intake.push_roll(stamp, roll, rate)

    def push_gauge(self, channel, stamp, elevation):
        """Take one wave elevation of ``channel`` (``wave_<gauge>``); return the reason or None."""
        return self.intake.push_gauge(channel, stamp, elevation)

    def hold(self, channel, stamp, push, *args):
        """Hold back a sample that completes no window (``SampleIntake.hold``)."""
        return self.intake.hold(channel, stamp, push, *args)

    def release(self, channel=None, push=None, *args):
        """Push the held samples, then ``push(*args)`` if given (``SampleIntake.release``)."""
        return self.intake.release(channel, push, *args)

    def count_undecodable(self, channel, reason):
        """Count a message that could not be decoded (nothing enters the grid)."""
        self.intake.count_undecodable(channel, reason)

    def restart(self):
        """Forget every sample (a new input source never shares a window with the old one)."""
        self.intake.restart()

    def set_max_input_staleness(self, seconds):
        """Set the ceiling of the gap rule: the longest spacing ever interpolated over."""
        self.intake.set_max_input_staleness(seconds)

    def set_gauge_frozen_after(self, seconds):
        """Set the seconds of one repeated gauge value that make the gauge frozen."""
        self.intake.set_gauge_frozen_after(seconds)

    def _accepted(self, channel, stamp):
        """Watch the IMU stamps of a (re)start; choose the inputs once enough were watched."""
        if self.chosen:
            return
        buffers = self.intake.assembler.buffers
        if self.watch.sample(channel, stamp, self.intake.assembler.restarts,
                             buffers['roll'].oldest):
            self.choose_inputs(self.intake.delivered())

    def settle_progress(self):
        """Return (seconds of IMU stamps watched, input_settle) while the inputs are unchosen."""
        return self.watch.progress(self.intake.assembler.buffers['roll'].newest)

    def choose_inputs(self, present):
        """
        Fix the inputs to ``present`` (those that delivered): the experts, the grid, the parts.

        The samples held so far stay (the first window needs no new ones). An expert that
        needs an input not present is left out (``left_out``); without any expert that can
        run, nothing is ever published (``stalled``).
        """
        choice = choose(self.candidates, self.inputs, present, self.left_out, self.settings,
                        self.p, self.adaptive)
        experts, channels, d = choice.experts, choice.channels, choice.d
        self.inputs_present = choice.present
        self.experts, self.channels, self.d = experts, channels, d
        self.chosen = True
        self.intake.keep_only(channels, d)
        if not experts and not choice.rls:
            return
        for expert in experts:
            expert.bind(channels, d)
        self.window_input = np.zeros((1, d, len(channels)), dtype=np.float32)
        self.window_array = self.window_input[0]
        self.roll_column = channels.index('roll')
        for expert in experts:
            expert(self.window_input)  # warm-up: the first call is the slow one
        self.names = choice.names
        self.ready = choice.ready if self.adaptive else bool(experts)
        calibrated = [e for e in experts if e.meta.get('intervals') is not None]
        self.intervals = calibrated[0].meta['intervals'] if calibrated else None
        for expert in calibrated:
            reason = check_intervals(expert.meta['intervals'], self.p)
            if reason:
                raise UserError(f'{expert.path}: {reason}')
        self.band = Band(self.p, self.settings, self.intervals)
        if experts and experts[0] is not self.candidates[0]:
            self.model_path = experts[0].path
            self.meta = dict(experts[0].meta, adaptive=self.adaptive)
        elif not experts:  # the in-situ experts alone, on the inputs present
            self.model_path = 'in-situ RLS (no model runs on these inputs)'
            self.meta = {'arch': 'rls', 'd': d, 'p': self.p, 'dt': self.dt,
                         'channels': list(channels), 'adaptive': True}
        if self.adaptive:
            if d < self.p and choice.rls:
                raise UserError(f'the RLS expert needs a look-back d >= p ({d} < {self.p})')
            if self._prebuilt is not None and self._prebuilt[:2] == (channels, d) and (
                    experts == self.candidates):
                expert_set = self._prebuilt[2]  # every expert kept, bound as at start-up
            else:  # a subset, or another window: built now, once
                expert_set = ExpertSet(experts, self.window_input.shape)
            self._prebuilt = None
            self.runtime_note = (experts[0].runtime_note + '; ' if experts else '') + (
                f'experts: {expert_set.note}')
            self.mixture = AdaptiveMixture(
                expert_set, len(experts), self.names, self.p, d, len(channels),
                self.roll_column, choice.long, choice.stacked, self.settings)

    @property
    def stalled(self):
        """Return why nothing can ever be forecast on the inputs present, or None."""
        if self.chosen and not self.ready:
            return (f'no expert can run on the inputs present ({", ".join(self.channels)}): '
                    + '; '.join(f'{name} {why}' for name, why in self.left_out.items()))
        return None

    # -- forecasts out
    def forecast(self):
        """
        Forecast the next ready tick that may be published: return k (``roll``: p values) or None.

        A tick whose forecast is not finite (counted in ``not_finite``), or made while no expert
        may be published yet (``warming_up``), is worked through and not returned; one call
        works through at most ``MAX_TICKS_PER_CALL`` ticks.
        """
        assembler = self.intake.assembler
        if not self.ready or assembler.short:  # no expert yet, or no window due: O(1)
            return None
        for _ in range(MAX_TICKS_PER_CALL):
            tick = assembler.next_window(self.window_array)
            if tick is None:
                return None
            self.learn()  # adaptive: the last tick's truths, unless the caller learnt them
            start = time.perf_counter()
            if assembler.restarts != self._restarts_seen:
                self._restarts_seen = assembler.restarts
                self.band.restart()
                if self.mixture is not None:
                    self.mixture.restart()
            self.band.observe(tick, float(self.window_array[-1, self.roll_column]))
            if self.mixture is not None:
                forecast = self.mixture.forecast(tick, self.window_input)
            else:
                forecast = self.experts[0](self.window_input)
            roll = forecast.tolist()
            self.latencies.append(time.perf_counter() - start)
            if self.mixture is not None and self.mixture.warming_up:
                self.warming_up += 1  # only RLS experts, none has warmed up
                continue
            if not all(map(math.isfinite, roll)):
                self.not_finite += 1
                continue
            self.forecasts += 1
            self.tick, self.roll, self._forecast = tick, roll, forecast
            self.band.issue(tick, forecast)
            return tick
        return None

    def learn(self):
        """
        Learn what matured at the last tick forecast (adaptive; ``AdaptiveMixture.learn``).

        The node calls this after publishing the forecast of k; ``forecast`` calls it first
        when nobody did, so the numbers are the same either way (and offline equals live).
        """
        if self.mixture is not None:
            self.mixture.learn()

    def interval(self):
        """Return (lower, upper), p floats each, of the last forecast; None without a band."""
        if self._forecast is None:
            return None
        return self.band.interval(self._forecast, self.window_array[:, self.roll_column])

    def exceedance(self):
        """
        Return the last forecast's probabilities, limit by limit, as one list; None before.

        Per limit L: the p probabilities P(|roll| > L) at steps 1..p, then P(|roll| <= L at
        every step of the horizon): len(roll_limits) * (p + 1) floats.
        """
        if self._forecast is None:
            return None
        return self.band.exceedance(self._forecast)

    def expert_weights(self):
        """Return the mixture weights [N, p] (adaptive), or None."""
        return self.mixture.weights if self.mixture is not None else None

    def set_roll_limits(self, limits):
        """Set the exceedance limits [rad] (at run time: the next forecast uses them)."""
        self.settings.roll_limits = tuple(float(limit) for limit in limits)
        if self.band is not None:
            self.band.set_limits(self.settings.roll_limits)

    def set_interval_level(self, level):
        """Coverage of the published band (tracked tails start again from it)."""
        self.settings.interval_level = level
        if self.band is not None:
            self.band.set_level(level)

    def interval_source(self):
        """Say where the band comes from (for the log and ``/diagnostics``)."""
        if not self.chosen:
            return 'chosen with the inputs'
        if not self.ready:
            return 'none: nothing forecasts on these inputs'
        return self.band.source()

    def take_latencies(self):
        """Return the forecast durations [s] since the last call, and forget them."""
        latencies = list(self.latencies)
        self.latencies.clear()
        return latencies

    def take_learn_latencies(self):
        """Return the ``learn`` durations [s] since the last call (adaptive), and forget them."""
        return self.mixture.take_latencies() if self.mixture is not None else []
