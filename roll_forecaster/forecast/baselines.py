"""
Baselines a sceptical reviewer asks for, on the same splits and windows as the networks.

Persistence holds the last measured roll over the horizon. ARX is the linear least-squares map
from the flattened look-back window (all input channels, plus a constant) to the p future rolls:
near-linear roll is its home ground, so a network that cannot beat it is not worth deploying.
"""

import numpy as np


def persistence_forecast(windows, p, roll_column=0):
    """Hold the last roll of each window ``[n, d, C]`` for p steps: ``[n, p]``."""
    return np.repeat(windows[:, -1, roll_column][:, None], p, axis=1)


class ARX:
    """Least-squares linear map from the flattened window to the p-step roll forecast."""

    def __init__(self, ridge=0.0):
        self.ridge = ridge  # Tikhonov term per window; 0 is plain least squares
        self.coef = None  # [d*C, p]
        self.intercept = None  # [p]

    def fit(self, windows, targets, weights=None):
        """Fit on windows ``[n, d, C]`` and targets ``[n, p]`` (optionally weighted rows)."""
        design = np.hstack([windows.reshape(len(windows), -1), np.ones((len(windows), 1))])
        targets = np.asarray(targets, dtype=np.float64)
        if weights is not None:
            root = np.sqrt(np.asarray(weights, dtype=np.float64))[:, None]
            design, targets = design * root, targets * root
        if self.ridge > 0:
            penalty = np.sqrt(self.ridge * len(design)) * np.eye(design.shape[1])[:-1]
            design = np.vstack([design, penalty])
            targets = np.vstack([targets, np.zeros((len(penalty), targets.shape[1]))])
        solution, *_ = np.linalg.lstsq(design, targets, rcond=None)
        self.coef, self.intercept = solution[:-1], solution[-1]
        return self

    def predict(self, windows):
        """Forecast ``[n, p]`` for windows ``[n, d, C]``."""
        return windows.reshape(len(windows), -1) @ self.coef + self.intercept
