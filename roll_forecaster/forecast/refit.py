"""
The in-situ learners' copies, fitted to their newest samples when the sea eases (ROS-free).

After the sea eases, a least-squares learner with a long memory (``rls_forgetting``) still
fits the rougher sea it learnt for minutes: the sample weights (``rls_level_ticks``) count the
calmer sea by its samples, but the samples of the rougher one are still most of its memory.
Starting the learner again would throw away what is right in it, and a lull in a steady sea
looks the same as an ease for a while. So ``Refit`` keeps each learner's newest ``samples``
(features, truths, weights, as the learner took them) and watches the roll's mean square over
the learners' memory against that of the last ``ticks`` truths. When the long one reaches
``ratio`` times the recent one (the sea eased, or a deep lull), each learner gets a copy fitted
from its kept samples in one batch (``RecursiveLeastSquares.fit``), which joins the mixture
beside it: the weights pick the copy if the new sea is the one it fitted, and the old learner if
the lull passes. The copies learn on from then as the learners do. It fires again only once the
ratio has been back below 1 (the learners' memory caught up with the sea), so a run costs one
batch fit per ease, never one per tick.
"""

import math

import numpy as np
from roll_forecaster.forecast import online


class Refit:
    """The kept samples of the learners, the ease detector and the learners' copies."""

    def __init__(self, sizes, p, settings):
        """``sizes``: each learner's number of features; ``settings``: the ``Settings``."""
        s = settings
        self.ratio, self.samples = s.rls_refit_ratio, s.rls_refit_samples
        self.gains = (1.0 - s.rls_forgetting, 1.0 / s.rls_refit_ticks)
        self.copies = [online.RecursiveLeastSquares(size, p, s.rls_forgetting, s.rls_ridge)
                       for size in sizes]
        self.features = [np.zeros((self.samples, size)) for size in sizes]
        self.targets = np.zeros((len(sizes), self.samples, p))
        self.weights = np.zeros((len(sizes), self.samples))
        self.fits = 0  # times the copies were fitted (the sea eased, or a deep lull)
        self.reset()

    def reset(self):
        """Forget the samples and the levels; the copies go back to the prior, unarmed."""
        self.kept = [0] * len(self.copies)  # samples taken by each learner (its ring's head)
        self.long_level = self.recent_level = 0.0  # the roll's two mean squares [rad^2]
        self.count = 0  # finite truths the levels hold
        self.armed = False  # the copies forecast and learn (from the first fit on)
        self.ready = True  # may fire (again: once the ratio fell back below 1)
        for copy in self.copies:
            copy.reset()

    def keep(self, learner, features, target, weight):
        """Keep the sample that learner ``learner`` (its position) took: the newest ones."""
        row = self.kept[learner] % self.samples
        self.features[learner][row] = features
        self.targets[learner, row] = target
        self.weights[learner, row] = weight
        self.kept[learner] += 1

    def watch(self, truth):
        """
        Take the roll that matured; return True if the copies were fitted just now.

        The two mean squares are discounted per truth (the long one as the learners forget,
        the recent one over ``ticks``), each the plain mean until it holds as many; the copies
        are fitted once the levels hold more truths than ``samples`` (a full memory to fit
        from) and the long one is ``ratio`` times the recent one. A non-finite roll leaves
        the levels as they were.
        """
        square = truth * truth
        if not math.isfinite(square):
            return False
        self.count += 1
        plain = 1.0 / self.count
        long_gain, recent_gain = self.gains
        self.long_level += max(long_gain, plain) * (square - self.long_level)
        self.recent_level += max(recent_gain, plain) * (square - self.recent_level)
        if not self.ready:
            self.ready = self.long_level < self.recent_level
            return False
        if self.count <= self.samples or not (
                self.recent_level > 0.0 and self.long_level >= self.ratio * self.recent_level):
            return False
        self.ready = False
        for index, copy in enumerate(self.copies):
            kept = min(self.kept[index], self.samples)
            order = (np.arange(self.kept[index] - kept, self.kept[index]) % self.samples)
            copy.fit(self.features[index][order], self.targets[index, order],
                     self.weights[index, order])
        self.armed = True
        self.fits += 1
        return True
