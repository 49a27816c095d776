"""
Online learning from the truths that forecasts meet p steps later (ROS-free, numpy).

Two small pieces that ``roll_forecaster.forecast.live`` composes, each O(1) in the length of
the run per update:

- ``RecursiveLeastSquares``: an in-situ ARX expert, y[k+1..k+p] = W^T [window, 1], fitted by
  exponentially weighted recursive least squares (forgetting factor ``forgetting``), started
  from a ridge prior ``P = I / ridge``; the covariance is kept symmetric, and a non-finite value
  or a covariance that blows up resets it to the prior.
- ``ExponentialWeights``: per horizon step, the exponentially weighted average forecaster on
  discounted squared errors. With losses (forecast - truth)^2 for |forecast|, |truth| <= R the
  loss is exp-concave for eta <= 1 / (8 R^2); at that eta (``eta_scale`` = 1, R the largest
  |truth| seen) and no discount, the mixture's cumulative squared error is at most the best
  expert's plus 8 R^2 ln(N) (Kivinen & Warmuth 1999; Cesa-Bianchi & Lugosi 2006, Thm 3.3).
  The discount lets the weights follow a change of sea or ship.
"""

import math

import numpy as np

RLS_RESET_TRACE = 1e8  # trace(P) beyond this (times the prior's) is divergence: reset


class RecursiveLeastSquares:
    """Multi-output exponentially weighted RLS with a shared covariance."""

    def __init__(self, n_features, n_outputs, forgetting=0.999, ridge=1.0):
        if not 0.0 < forgetting <= 1.0:
            raise ValueError(f'forgetting factor {forgetting} is not in (0, 1]')
        if not ridge > 0.0:
            raise ValueError(f'ridge {ridge} must be positive')
        self.n, self.p = int(n_features) + 1, int(n_outputs)  # + the constant
        self.forgetting, self.ridge = float(forgetting), float(ridge)
        self.x = np.empty(self.n)
        self.resets = 0
        self.reset()

    def reset(self):
        """Back to the prior: zero weights, covariance I / ridge."""
        self.weights = np.zeros((self.n, self.p))
        self.covariance = np.eye(self.n) / self.ridge
        self._outer = np.empty((self.n, self.n))
        self.updates = 0

    def _features(self, window_features):
        self.x[:-1] = window_features
        self.x[-1] = 1.0
        return self.x

    def predict(self, window_features):
        """Forecast [p] from the flattened window."""
        return self._features(window_features) @ self.weights

    def update(self, window_features, target):
        """
        Take one matured (window, truth [p]) pair.

        P <- (P - P x x^T P / (f + x^T P x)) / f, in place; P x x^T P is formed as the outer
        product of P x with itself, which is symmetric in floating point, so P stays exactly
        symmetric. A non-finite sample or state, or trace(P) beyond ``RLS_RESET_TRACE`` times
        the prior's, resets to the prior.
        """
        x = self._features(window_features)
        px = self.covariance @ x
        denominator = self.forgetting + float(x @ px)
        error = target - x @ self.weights
        if not (math.isfinite(denominator) and denominator > 0.0 and np.isfinite(error).all()):
            self._reset_counted()
            return
        self.weights += np.outer(px / denominator, error)
        outer = np.outer(px, px, out=self._outer)
        outer *= 1.0 / denominator
        self.covariance -= outer
        self.covariance *= 1.0 / self.forgetting
        self.updates += 1
        trace = float(np.trace(self.covariance))
        if not (math.isfinite(trace) and trace < RLS_RESET_TRACE * self.n / self.ridge):
            self._reset_counted()

    def _reset_counted(self):
        self.resets += 1
        self.reset()


class ExponentialWeights:
    """Per-step weights over N experts from discounted squared errors."""

    def __init__(self, n_experts, p, discount=0.999, eta_scale=1.0, warmup=20, start=0,
                 scale_free=False, held_out=()):
        if not 0.0 < discount <= 1.0:
            raise ValueError(f'mixture discount {discount} is not in (0, 1]')
        if not eta_scale > 0.0:
            raise ValueError(f'eta scale {eta_scale} must be positive')
        self.n, self.p = int(n_experts), int(p)
        self.discount, self.eta_scale, self.warmup = float(discount), float(eta_scale), int(warmup)
        self.start = int(start)
        self.scale_free = bool(scale_free)
        self.held_out = tuple(held_out)  # experts that ``join`` later (a learner warming up)
        self.reset()

    def reset(self):
        """Forget every loss; the weights go back to the start expert."""
        self.loss = np.zeros((self.n, self.p))  # discounted sums of squared errors
        self.count = np.zeros((self.n, self.p))  # discounted counts (for the trailing RMSE)
        self.scored = np.zeros(self.p, dtype=int)
        self.range = 0.0  # R: largest |truth| seen
        self.active = np.ones(self.n, dtype=bool)
        self.active[list(self.held_out)] = False
        self.weights = np.zeros((self.n, self.p))
        self.weights[self.start] = 1.0

    def score(self, step, predictions, truth):
        """Take the truth of horizon step ``step`` (0-based) for predictions [N] made for it."""
        self.score_steps(np.array([step]), np.asarray(predictions, dtype=np.float64)[:, None],
                         truth)

    def score_steps(self, steps, predictions, truth):
        """
        Take one truth for the distinct horizon steps ``steps`` [m] (0-based) at once.

        ``predictions`` [N, m]: what each expert forecast for it at each of those steps (the
        step-j forecasts of the tick j ticks ago all meet the same roll). An expert with a
        non-finite forecast at any of them is out until a reset.
        """
        errors = (predictions - truth) ** 2
        self.active &= np.isfinite(errors).all(axis=1)
        errors = np.where(self.active[:, None], errors, 0.0)  # a held-out expert is not scored
        self.loss[:, steps] = self.discount * self.loss[:, steps] + errors
        self.count[:, steps] = self.discount * self.count[:, steps] + self.active[:, None]
        self.scored[steps] += 1
        self.range = max(self.range, abs(float(truth)))
        if self.range <= 0.0 or not self.active.any():  # no expert to weigh (all warming up)
            return
        ready = steps[self.scored[steps] >= self.warmup]
        if not len(ready):
            return
        loss = np.where(self.active[:, None], self.loss[:, ready], np.inf)
        if self.scale_free:
            best = np.argmin(loss, axis=0)
            columns = np.arange(len(ready))
            scale = loss[best, columns] / np.maximum(self.count[best, ready], 1e-12)  # its MSE
            eta = self.eta_scale / (8.0 * np.maximum(scale, 1e-30))
        else:
            eta = self.eta_scale / (8.0 * self.range ** 2)
        weights = np.exp(-eta * (loss - loss.min(axis=0)))
        self.weights[:, ready] = weights / weights.sum(axis=0)

    def join(self, expert):
        """
        Let ``expert`` (held out so far) compete from now on, level with the best active one.

        Its losses become those of the best active expert per step, so it neither starts with
        the advantage of the truths it skipped nor pays for its learning transient.
        """
        others = np.where(self.active[:, None], self.loss, np.inf)
        others[expert] = np.inf
        best = np.argmin(others, axis=0)
        steps = np.arange(self.p)
        self.loss[expert] = self.loss[best, steps]
        self.count[expert] = self.count[best, steps]
        self.active[expert] = True

    def combine(self, predictions):
        """Return the mixture [p] of predictions [N, p] (a non-finite one counts as 0)."""
        if not math.isfinite(predictions.sum()):
            predictions = np.nan_to_num(predictions)
        return np.einsum('np,np->p', self.weights, predictions)

    def trailing_rmse(self):
        """Return each expert's discounted RMSE over the steps [N] (NaN before any truth)."""
        with np.errstate(invalid='ignore', divide='ignore'):
            return np.sqrt(self.loss.sum(axis=1) / self.count.sum(axis=1))
