"""
The adaptive mode's work at each tick: the experts, the in-situ learners and their mixture.

``AdaptiveMixture`` is the part of ``roll_forecaster.forecast.live.LiveForecaster`` that runs
once the inputs are chosen with more than one expert, or an RLS one (ROS-free). At tick k every
expert forecasts from the window (``forecast``), the in-situ recursive-least-squares experts
(``online.RecursiveLeastSquares``: the ARX on the window, the long ARX on two windows back to
back, the stacked one on the window and the model experts' forecasts) join them, with their
copies once the sea eases (``refit.Refit``: fitted from the learners' newest samples), and the
mixture (``online.ExponentialWeights``, ``weighting``) combines them per step. ``learn`` scores
the step-j forecasts of tick k - j against the roll of tick k, updates the weights and lets the
learners take the window of tick k - p and its truths (the band and the probabilities have
their own errors: ``roll_forecaster.forecast.coverage``). A ring of the last p + 1 ticks holds
what is still waiting for its truth; everything restarts with the grid (``restart``).
"""

import collections
import math
import time

import numpy as np
from roll_forecaster.forecast import online, refit
from roll_forecaster.forecast.inputs import REFIT_SUFFIX

TIMINGS_KEPT = 10000  # learn durations held between two take_latencies calls, at most
RESTART_HOLD = 50  # ticks a learner must stay far behind the best member before it restarts
RESTART_AFTER = 10  # x rls_warmup: updates a learner needs before it may restart (again)
LEVEL_WEIGHT_LIMIT = 10.0  # the learners' sample weights stay within [1/this, this]


class AdaptiveMixture:
    """
    The experts' mixture and the in-situ learners, for windows of ``d`` ticks of ``channels``.

    ``expert_set`` runs the ``m`` model experts at once (``experts.ExpertSet``); ``names`` are
    the mixture's members (the experts', then ``rls``, ``rls_long``, ``rls_stacked``, then their
    copies ``rls_refit``, ...), ``p``
    the horizon, ``roll_column`` the roll's column of the window, ``settings`` the forecaster's
    ``Settings`` (the learners' and the weights' constants, ``rls_warmup``).
    """

    def __init__(self, expert_set, m, names, p, d, channels, roll_column, long, stacked,
                 settings):
        s, n = settings, len(names)
        self.expert_set, self.m, self.names, self.p, self.d = expert_set, m, names, p, d
        self.roll_column, self.long, self.rls_warmup = roll_column, long, s.rls_warmup
        self.restart_ratio = s.rls_restart_ratio
        # The learners' sample weights: the roll's mean square over the learners' memory (its
        # discount, rls_forgetting) over that of the last rls_level_ticks (0: every sample 1).
        self.level_gains = ((1.0 - s.rls_forgetting, 1.0 / s.rls_level_ticks)
                            if s.rls_level_ticks else None)
        self.slow_level = self.fast_level = 0.0  # the two mean squares [rad^2]
        self.level_count = 0  # truths they hold (each the plain mean until its memory is full)
        window_features = d * channels
        # The in-situ least-squares experts, as (index in the mixture, RLS, kind): one on the
        # window (the ARX, 'window'), one on the window of tick k - d and that of k back to
        # back ('long': 2d ticks; it nests the ARX; where the earlier window is missing, after a
        # start or a dropout, it forecasts as the ARX does), one on the window and the model
        # experts' forecasts of the tick ('stacked': linear stacking, it nests the ARX too).
        self.learners = []
        sizes = {'window': window_features, 'long': 2 * window_features,
                 'stacked': window_features + m * p}
        for name, kind in (('rls', 'window'), ('rls_long', 'long'), ('rls_stacked', 'stacked')):
            if name in names:
                self.learners.append((names.index(name), online.RecursiveLeastSquares(
                    sizes[kind], p, s.rls_forgetting, s.rls_ridge), kind))
        self.rls = self.learners[0][1] if 'rls' in names else None
        # The learners' copies (``refit``): members of the mixture beside them, held out, and
        # silent until the sea eases and they are fitted from the learners' newest samples.
        self.primaries = len(self.learners)
        copied = [(names.index(names[index] + REFIT_SUFFIX), kind)
                  for index, _, kind in self.learners if names[index] + REFIT_SUFFIX in names]
        if len(copied) not in (0, self.primaries):  # ``refit.keep`` counts by position
            raise ValueError(f'members {names}: every RLS expert has a copy, or none does')
        self.refit, self.refit_tick = None, None  # the tick of the copies' last fit
        if copied:
            self.refit = refit.Refit([sizes[kind] for _, kind in copied], p, s)
            self.learners += [(index, copy, kind) for (index, kind), copy in
                              zip(copied, self.refit.copies)]
        self.weighting = online.ExponentialWeights(
            n, p, s.mixture_discount, s.mixture_eta_scale, s.mixture_warmup,
            scale_free=s.mixture_scale_free, held_out=tuple(i for i, _, _ in self.learners),
            floor=s.mixture_floor, scale_discount=s.mixture_scale_discount)
        self.stacked_features = np.zeros(window_features + m * p)
        size = p + 1  # the forecasts of the last p ticks are still waiting for truths
        self.ring_tick = np.full(size, -1, dtype=np.int64)
        self.ring_valid = np.zeros(size, dtype=bool)
        self.ring_predictions = np.zeros((size, n, p))
        self.ring_features = np.zeros((size, window_features))
        self.ring_long = np.zeros((size, 2 * window_features))
        self.ring_long_valid = np.zeros(size, dtype=bool)
        self.ring_roll = np.zeros((size, d))  # the roll column of each tick's window
        self.predictions = np.zeros((n, p))  # every member's forecast of the last tick
        self.steps = np.arange(1, p + 1)  # the step-j forecast of tick k matures at k + j
        self._learn_tick = None  # the tick whose matured truths ``learn`` takes next
        self.behind = dict.fromkeys(range(n), 0)  # ticks each learner has been far behind
        self.restarts = 0  # learners started again because the sea they learnt is gone
        # Durations [s] of ``learn`` since the last take_latencies: the newest TIMINGS_KEPT, so
        # a long offline drive that never takes them stays small.
        self.latencies = collections.deque(maxlen=TIMINGS_KEPT)

    def forecast(self, tick, window_input):
        """
        Forecast tick k from ``window_input`` [1, d, C] with what was learnt before k.

        The truths that mature at k (the roll its window ends on) wait for ``learn``, so the
        path from a sample to its forecast holds only the experts and the combination.
        """
        window = window_input[0].astype(np.float64)
        features = window.reshape(-1)
        predictions = self.predictions
        self.expert_set(window_input, predictions)
        slot = tick % len(self.ring_tick)
        if self.long:
            earlier = (tick - self.d) % len(self.ring_tick)
            known = self.ring_valid[earlier] and self.ring_tick[earlier] == tick - self.d
            self.ring_long_valid[slot] = known
            if known:
                self.ring_long[slot, :len(features)] = self.ring_features[earlier]
                self.ring_long[slot, len(features):] = features
        silent = self.refit is not None and not self.refit.armed
        for position, (index, learner, kind) in enumerate(self.learners):
            if silent and position >= self.primaries:  # the copies, not fitted yet
                predictions[index] = 0.0
            elif kind == 'long':
                predictions[index] = (learner.predict(self.ring_long[slot])
                                      if self.ring_long_valid[slot] else predictions[index - 1])
            else:
                predictions[index] = learner.predict(
                    self._learner_features(features, predictions, kind == 'stacked'))
        combined = self.weighting.combine(predictions)
        self.ring_tick[slot], self.ring_valid[slot] = tick, True
        self.ring_predictions[slot] = predictions
        self.ring_features[slot] = features
        self.ring_roll[slot] = window[:, self.roll_column]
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
        if matured.all():  # every step (the ring is full): the mixture's fast path
            self.weighting.score_steps(
                None, self.ring_predictions[slots, :, self.steps - 1].T, truth)
        elif matured.any():
            slots, columns = slots[matured], self.steps[matured] - 1
            self.weighting.score_steps(columns, self.ring_predictions[slots, :, columns].T, truth)
        weight = self._sample_weight(truth) if self.level_gains else 1.0
        if self.refit is not None and self.refit.watch(truth):  # the sea eased: copies in
            self.refit_tick = tick
            for index, copy, _ in self.learners[self.primaries:]:
                if copy.updates >= self.rls_warmup:
                    self.weighting.join(index)
        slot = (tick - self.p) % size
        if self.learners and self.ring_valid[slot] and self.ring_tick[slot] == tick - self.p:
            target = roll[-self.p:]
            learners = (self.learners if self.refit is not None and self.refit.armed
                        else self.learners[:self.primaries])
            for position, (index, learner, kind) in enumerate(learners):
                if kind == 'long':
                    if not self.ring_long_valid[slot]:
                        continue
                    features = self.ring_long[slot]
                else:
                    features = self._learner_features(
                        self.ring_features[slot], self.ring_predictions[slot],
                        kind == 'stacked')
                learner.update(features, target, weight)
                if self.refit is not None and position < self.primaries:
                    self.refit.keep(position, features, target, weight)
                if learner.updates == self.rls_warmup:
                    self.weighting.join(index)
                elif learner.updates == 0:  # it reset: out until it has warmed up again
                    self.weighting.active[index] = False
        if self.restart_ratio and self.learners:
            self._restart_the_stale()
        self.latencies.append(time.perf_counter() - start)

    def _sample_weight(self, truth):
        """
        Return the weight of the sample that matures now: the roll's long mean square / recent.

        Least squares weighs each sample by its square, so after the sea eases the rougher sea
        before rules the fit for as long as the learners remember it; weighted by the long
        level over the recent one (each mean square discounted per tick, the long one as the
        learners forget; each the plain mean of the samples until it holds as many as its
        memory), every sea counts by its samples, not by their size. In a steady sea the weight
        stays near 1. Kept within [1/``LEVEL_WEIGHT_LIMIT``,
        ``LEVEL_WEIGHT_LIMIT``]; a non-finite roll leaves the levels as they were.
        """
        square = truth * truth
        if not math.isfinite(square):
            return 1.0
        self.level_count += 1
        plain = 1.0 / self.level_count
        slow_gain, fast_gain = self.level_gains
        self.slow_level += max(slow_gain, plain) * (square - self.slow_level)
        self.fast_level += max(fast_gain, plain) * (square - self.fast_level)
        slow, fast = self.slow_level, self.fast_level
        if not fast > 0.0:
            return LEVEL_WEIGHT_LIMIT if slow > 0.0 else 1.0
        return min(max(slow / fast, 1.0 / LEVEL_WEIGHT_LIMIT), LEVEL_WEIGHT_LIMIT)

    def _restart_the_stale(self):
        """
        Start a learner again once its recent MSE stayed ``restart_ratio`` x the best's.

        After the sea changes, a least-squares fit with a long memory (``rls_forgetting``)
        forecasts the old sea for minutes; far behind the best member for ``RESTART_HOLD``
        ticks, it starts again from the prior and rejoins after ``rls_warmup`` updates on the
        new sea. A learner restarts only once it has ``RESTART_AFTER`` x ``rls_warmup`` updates
        (200 s at 10 Hz): one that learnt the new sea only is not started again for being
        slower than the best. In a steady sea the learners stay close to the best and never
        restart.
        """
        weighting = self.weighting
        recent = weighting.recent_mse()
        live = weighting.active & np.isfinite(recent)
        if not live.any():
            return
        best = recent[live].min()
        for index, learner, _ in self.learners:
            if weighting.active[index] and recent[index] > self.restart_ratio * best and (
                    learner.updates >= RESTART_AFTER * self.rls_warmup):
                self.behind[index] += 1
            else:
                self.behind[index] = 0
            if self.behind[index] >= RESTART_HOLD:
                self.behind[index] = 0
                learner.restart()
                weighting.active[index] = False  # out until it has warmed up again
                self.restarts += 1

    def _learner_features(self, window_features, predictions, stacked):
        """Return the regressors of an RLS expert: the window, and (stacked) the forecasts."""
        if not stacked:
            return window_features
        out, split = self.stacked_features, len(window_features)
        out[:split] = window_features
        out[split:] = predictions[:self.m].reshape(-1)
        if not math.isfinite(out[split:].sum()):  # an expert gone non-finite is out: zeros
            np.nan_to_num(out[split:], copy=False)
        return out

    def restart(self):
        """Forget what was learnt and what waits for its truth (the grid restarted)."""
        self._learn_tick = None
        self.ring_valid[:] = False
        if self.long:
            self.ring_long_valid[:] = False
        for _, learner, _ in self.learners:
            learner.reset()
        self.slow_level = self.fast_level = 0.0  # the sample weights start again with them
        self.level_count = 0
        if self.refit is not None:
            self.refit.reset()
        self.weighting.reset()

    @property
    def weights(self):
        """Return the mixture weights [N, p]."""
        return self.weighting.weights

    @property
    def warming_up(self):
        """Tell whether no member may be published yet (only RLS ones, none warmed up)."""
        return not self.weighting.active.any()

    def trailing_rmse(self):
        """Return each member's recent RMSE [rad] (the weights' scores)."""
        return self.weighting.trailing_rmse()

    def take_latencies(self):
        """Return the ``learn`` durations [s] since the last call, and forget them."""
        latencies = list(self.latencies)
        self.latencies.clear()
        return latencies
