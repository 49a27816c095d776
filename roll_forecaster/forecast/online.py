"""
Online learning from the truths that forecasts meet p steps later (ROS-free, numpy).

Two small pieces that ``roll_forecaster.forecast.live`` composes, each O(1) in the length of
the run per update:

- ``RecursiveLeastSquares``: an in-situ ARX expert, y[k+1..k+p] = W^T [window, 1], fitted by
  exponentially weighted recursive least squares (forgetting factor ``forgetting``), started
  from a ridge prior ``P = I / ridge``; the covariance is one symmetric matrix (its upper
  triangle, updated by BLAS), and a non-finite value or a covariance that blows up resets it to
  the prior.
- ``ExponentialWeights``: per horizon step, the exponentially weighted average forecaster on
  discounted squared errors. With losses (forecast - truth)^2 for |forecast|, |truth| <= R the
  loss is exp-concave for eta <= 1 / (8 R^2); at that eta (``eta_scale`` = 1, R the largest
  |truth| seen) and no discount, the mixture's cumulative squared error is at most the best
  expert's plus 8 R^2 ln(N) (Kivinen & Warmuth 1999; Cesa-Bianchi & Lugosi 2006, Thm 3.3).
  The discount lets the weights follow a change of sea or ship.
"""

import math

import numpy as np
from roll_forecaster.forecast import blas

RLS_RESET_TRACE = 1e8  # trace(P) beyond this (times the prior's) is divergence: reset
RLS_RESCALE = 1e6  # P's scale beyond this is multiplied into its matrix (every 138,000 updates)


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
        self._dsymv, self._dsyr = blas.routines()  # loaded at start-up, not at an update
        self.reset()

    def reset(self):
        """Back to the prior: zero weights, covariance I / ridge."""
        self.weights = np.zeros((self.n, self.p))
        # P = scale * Q, Q's upper triangle held (Fortran order: the BLAS routines' own)
        self._q = np.asfortranarray(np.eye(self.n) / self.ridge)
        self._scale = 1.0
        self.updates = 0

    @property
    def covariance(self):
        """Return P [n, n] (a symmetric copy)."""
        upper = np.triu(self._q)
        return self._scale * (upper + np.triu(upper, 1).T)

    def _features(self, window_features):
        self.x[:-1] = window_features
        self.x[-1] = 1.0
        return self.x

    def predict(self, window_features):
        """Forecast [p] from the flattened window."""
        return self._features(window_features) @ self.weights

    def update(self, window_features, target, weight=1.0):
        """
        Take one matured (window, truth [p]) pair, its squared error weighted by ``weight``.

        P <- (P - w P x x^T P / (f + w x^T P x)) / f (the weighted least squares of the
        discounted samples: x and the error scaled by sqrt(w)). P is held as ``scale`` times
        Q, of which BLAS reads and updates the upper triangle in one pass each (``blas``): P x
        by ``dsymv``, Q <- Q - (P x)(P x)^T / (scale (f + x^T P x)) by ``dsyr``, and the forgetting
        divides ``scale`` alone (Q is multiplied back in when ``scale`` passes ``RLS_RESCALE``).
        A non-finite sample or state, or trace(P) beyond ``RLS_RESET_TRACE`` times the prior's,
        resets to the prior.
        """
        x = self._features(window_features)
        error = target - x @ self.weights
        root = 1.0
        if weight != 1.0:
            root = math.sqrt(weight)
            x *= root  # the scratch vector: the next update fills it again
        px = self._dsymv(self._scale, self._q, x)
        denominator = self.forgetting + float(x @ px)
        if not (math.isfinite(denominator) and denominator > 0.0 and np.isfinite(error).all()):
            self._reset_counted()
            return
        self.weights += np.outer(px * (root / denominator), error)
        self._q = self._dsyr(-1.0 / (denominator * self._scale), px, a=self._q,
                             overwrite_a=1)
        self._scale /= self.forgetting
        if self._scale > RLS_RESCALE:
            self._q *= self._scale
            self._scale = 1.0
        self.updates += 1
        trace = self._scale * float(np.trace(self._q))
        if not (math.isfinite(trace) and trace < RLS_RESET_TRACE * self.n / self.ridge):
            self._reset_counted()

    def fit(self, features, targets, weights):
        """
        Start again from the prior and take the samples [N, n - 1], [N, p], [N] at once.

        The same estimate as N ``update`` calls in order, solved in one pass: the information
        f^N ridge I + sum_i f^(N-i) w_i x_i x_i^T and its right-hand side, by Cholesky (one
        batch of BLAS work instead of N rank-one updates). Samples, weights or an information
        matrix that is not finite and positive definite leave the prior (counted as a reset).
        numpy's LAPACK at one BLAS thread (``threadpoolctl``, which the node has loaded for its
        diagnostics long before the first fit).
        """
        from threadpoolctl import threadpool_limits
        self.reset()
        count = len(targets)
        if not count:
            return
        # One BLAS thread, whatever the process holds: a threaded product or factorisation sums
        # in another order, and the node (one thread) and an offline tool (its own threads)
        # would part by 1e-9 rad after the fit; so they agree to the bit.
        with threadpool_limits(limits=1, user_api='blas'):
            self._fit(features, targets, weights, count)

    def _fit(self, features, targets, weights, count):
        x = np.empty((count, self.n))
        x[:, :-1] = features
        x[:, -1] = 1.0
        discounts = self.forgetting ** np.arange(count - 1, -1, -1, dtype=np.float64)
        scaled = x * (np.asarray(weights, dtype=np.float64) * discounts)[:, None]
        information = x.T @ scaled
        information[np.diag_indices(self.n)] += self.forgetting ** count * self.ridge
        with np.errstate(all='ignore'):
            try:
                root = np.linalg.inv(np.linalg.cholesky(information))  # L^-1: P = L^-T L^-1
            except np.linalg.LinAlgError:  # not positive definite, or not finite
                root = None
            if root is not None:
                covariance = root.T @ root
                weights_fit = covariance @ (scaled.T @ targets)
        if root is None or not (np.isfinite(weights_fit).all() and np.isfinite(covariance).all()):
            self._reset_counted()
            return
        self.weights = weights_fit
        self._q = np.asfortranarray(covariance)
        self.updates = count

    def _reset_counted(self):
        self.resets += 1
        self.reset()

    def restart(self):
        """Start again from the prior (counted as a reset): what it learnt no longer holds."""
        self._reset_counted()


class ExponentialWeights:
    """Per-step weights over N experts from discounted squared errors."""

    def __init__(self, n_experts, p, discount=0.999, eta_scale=1.0, warmup=20, start=0,
                 scale_free=False, held_out=(), floor=0.0, scale_discount=None):
        if not 0.0 < discount <= 1.0:
            raise ValueError(f'mixture discount {discount} is not in (0, 1]')
        if not eta_scale > 0.0:
            raise ValueError(f'eta scale {eta_scale} must be positive')
        self.n, self.p = int(n_experts), int(p)
        self.discount, self.eta_scale, self.warmup = float(discount), float(eta_scale), int(warmup)
        self.start = int(start)
        self.scale_free = bool(scale_free)
        self.held_out = tuple(held_out)  # experts that ``join`` later (a learner warming up)
        if not 0.0 <= floor < 1.0:
            raise ValueError(f'mixture floor {floor} is not in [0, 1)')
        # The weight of a competing expert relative to the best's never falls below ``floor``:
        # its lead in the losses the weights read is held at -ln(floor) / eta (0: no floor);
        # one held out (``active`` False) has no weight.
        self.lead_cap = -math.log(floor) if floor > 0.0 else math.inf
        # The scale-free eta's MSE: discounted as the losses are, or faster (recent errors).
        self.scale_discount = self.discount if scale_discount is None else float(scale_discount)
        self.reset()

    def reset(self):
        """Forget every loss; the weights go back to the start expert."""
        self.loss = np.zeros((self.n, self.p))  # discounted sums of squared errors
        self.lead = np.zeros((self.n, self.p))  # the same, each held within its cap of the best
        self.recent = np.zeros((self.n, self.p))  # squared errors discounted by scale_discount
        self.recent_count = np.zeros((self.n, self.p))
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
        step-j forecasts of the tick j ticks ago all meet the same roll); ``steps`` None: all p
        steps in order (every tick once the ring is full: slices instead of gathers, the same
        arithmetic). An expert with a non-finite forecast at any of them is out until a reset.
        """
        columns = slice(None) if steps is None else steps
        errors = (predictions - truth) ** 2
        self.active &= np.isfinite(errors).all(axis=1)
        everyone = self.active.all()
        if not everyone:
            errors = np.where(self.active[:, None], errors, 0.0)  # held out: not scored
        self.loss[:, columns] = self.discount * self.loss[:, columns] + errors
        self.lead[:, columns] = self.discount * self.lead[:, columns] + errors
        self.recent[:, columns] = self.scale_discount * self.recent[:, columns] + errors
        self.recent_count[:, columns] = (self.scale_discount * self.recent_count[:, columns]
                                         + self.active[:, None])
        self.count[:, columns] = self.discount * self.count[:, columns] + self.active[:, None]
        self.scored[columns] += 1
        self.range = max(self.range, abs(float(truth)))
        if self.range <= 0.0 or not (everyone or self.active.any()):  # all warming up
            return
        warm = self.scored[columns] >= self.warmup
        if steps is None and warm.all():
            ready = columns
        else:
            ready = (np.arange(self.p) if steps is None else steps)[warm]
            if not len(ready):
                return
        loss = self.lead[:, ready]
        if not everyone:
            loss = np.where(self.active[:, None], loss, np.inf)
        if self.scale_free:
            best = np.argmin(loss, axis=0)
            index = np.arange(loss.shape[1])
            scale = (self.recent[:, ready][best, index]
                     / np.maximum(self.recent_count[:, ready][best, index], 1e-12))
            eta = self.eta_scale / (8.0 * np.maximum(scale, 1e-30))  # per step: the best's MSE
        else:
            eta = self.eta_scale / (8.0 * self.range ** 2)
        excess = loss - loss.min(axis=0)
        if self.lead_cap < math.inf:  # the best's lead held: a new best takes over in a few ticks
            cap = self.lead_cap / eta
            over = excess > cap
            if over.any():
                excess = np.minimum(excess, cap)
                if not everyone:  # held out (warming up, restarted, non-finite): no weight
                    excess[~self.active] = np.inf
                self.lead[:, ready] = np.where(over & self.active[:, None],
                                               loss.min(axis=0) + cap, self.lead[:, ready])
        weights = np.exp(-eta * excess)
        self.weights[:, ready] = weights / weights.sum(axis=0)

    def join(self, expert):
        """
        Let ``expert`` (held out so far) compete from now on, level with the best active one.

        Its losses become those of the best active expert per step, so it neither starts with
        the advantage of the truths it skipped nor pays for its learning transient.
        """
        others = np.where(self.active[:, None], self.lead, np.inf)
        others[expert] = np.inf
        best = np.argmin(others, axis=0)
        steps = np.arange(self.p)
        self.loss[expert] = self.loss[best, steps]
        self.lead[expert] = self.lead[best, steps]
        self.recent[expert] = self.recent[best, steps]
        self.recent_count[expert] = self.recent_count[best, steps]
        self.count[expert] = self.count[best, steps]
        self.active[expert] = True

    def combine(self, predictions):
        """Return the mixture [p] of predictions [N, p] (a non-finite one counts as 0)."""
        if not math.isfinite(predictions.sum()):
            predictions = np.nan_to_num(predictions)
        return np.einsum('np,np->p', self.weights, predictions)

    def recent_mse(self):
        """Return each expert's recent mean squared error over the steps [N] (scale_discount)."""
        with np.errstate(invalid='ignore', divide='ignore'):
            return self.recent.sum(axis=1) / self.recent_count.sum(axis=1)

    def trailing_rmse(self):
        """Return each expert's discounted RMSE over the steps [N] (NaN before any truth)."""
        with np.errstate(invalid='ignore', divide='ignore'):
            return np.sqrt(self.loss.sum(axis=1) / self.count.sum(axis=1))
