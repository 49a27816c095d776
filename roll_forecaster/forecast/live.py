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

This module holds the object, its construction and the forecast of each tick; its parts live
in their own modules, one idea each: the settings (``forecast.settings``), the samples in
(``forecast.intake``), the choice of inputs (``forecast.inputs``), the adaptive mixture and its
learners (``forecast.adaptive``), and the band and probabilities (``forecast.coverage``).
"""

import collections
import math
import pathlib
import time

from roll_forecaster import ALL_CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.data import input_checks
from roll_forecaster.data.assembler import WindowAssembler
from roll_forecaster.forecast.adaptive import AdaptiveMixture
from roll_forecaster.forecast.coverage import IntervalTracking
from roll_forecaster.forecast.experts import ExpertSet, load_experts
from roll_forecaster.forecast.inputs import InputChoice
from roll_forecaster.forecast.intake import SampleIntake
from roll_forecaster.forecast.settings import check_setting, Settings


TIMINGS_KEPT = 10000  # forecast / learn durations held between two take_* calls, at most
MAX_TICKS_PER_CALL = 64  # ticks one ``forecast`` call works through when none can be published


class LiveForecaster(InputChoice, SampleIntake, AdaptiveMixture, IntervalTracking):
    """
    Forecast roll p steps ahead at every grid tick from IMU and gauge samples.

    Push samples with ``push_imu`` / ``push_roll`` / ``push_gauge`` (each returns the reason a
    sample was rejected, or None); then call ``forecast`` until it returns None: each call
    returns the next tick k whose forecast ``roll`` (p floats, rad, for (k+1..k+p)*dt) may be
    published. ``interval`` gives the bounds of that forecast, ``exceedance`` its probabilities.

    With one model and no RLS expert it is the static forecaster: that model's output on the
    model's inputs. Otherwise it is adaptive: once the inputs
    are chosen (``choose_inputs``), every expert that can run forecasts each tick, the step-j
    forecasts made at tick k are scored when the grid reaches tick k+j (against the roll the
    window of tick k+j holds), the mixture weighs the experts per step by those scores
    (``online.ExponentialWeights``) and the RLS experts learn from them. Either way the band
    and the probabilities come from the published forecasts' whole-horizon errors
    (``forecast.coverage``). Every piece restarts with the grid.
    The forecast of tick k uses what was learnt up to tick k - 1; ``learn`` (after publishing)
    adds what matured at k.
    """

    def __init__(self, model_paths, settings=None):
        self.settings = settings = settings or Settings()
        for name in ('runtime', 'gauge_names', 'channels', 'rls_forgetting', 'rls_ridge',
                     'mixture_discount', 'mixture_eta_scale', 'dt', 'horizon', 'lookback',
                     'gap_factor', 'input_settle', 'rls_warmup', 'interval_warmup',
                     'error_window', 'interval_tracking', 'roll_limits'):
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
        # Until the inputs are chosen, the assembler holds every input (no window is built).
        self.assembler = WindowAssembler(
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
        self.now = None  # the clock reading of the sample being pushed, if taken when it arrived
        self.held, self.held_reached = [], set()  # samples held back (``hold``)
        self.intervals = None
        self.errors = None  # the predictive distribution, once the inputs are chosen
        self._prebuilt = None  # the fused set of every candidate, built at start-up
        if self.adaptive and self.candidates:
            self._prebuilt = (bound_channels, bound_d, ExpertSet(
                self.candidates, (1, bound_d, len(bound_channels))))
        if not self.adaptive:
            self.choose_inputs(self.inputs)

    # -- forecasts out
    def forecast(self):
        """
        Forecast the next ready tick that may be published: return k (``roll``: p values) or None.

        A tick whose forecast is not finite (counted in ``not_finite``), or made while no expert
        may be published yet (``warming_up``), is worked through and not returned; one call
        works through at most ``MAX_TICKS_PER_CALL`` ticks.
        """
        if not self.ready or self.assembler.short:  # no expert yet, or no window due: O(1)
            return None
        for _ in range(MAX_TICKS_PER_CALL):
            tick = self.assembler.next_window(self.window_array)
            if tick is None:
                return None
            self.learn()  # adaptive: the last tick's truths, unless the caller learnt them
            start = time.perf_counter()
            if self.assembler.restarts != self._restarts_seen:
                self._restarts_seen = self.assembler.restarts
                self.errors.reset()
                if self.adaptive:
                    self._restart_online()
            self.errors.observe(tick, float(self.window_array[-1, self.roll_column]))
            if self.adaptive:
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
            self.errors.issue(tick, forecast)
            return tick
        return None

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
