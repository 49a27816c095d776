"""
The model experts of the live forecaster: artifacts with their runtimes (ROS-free).

``load_experts`` loads the artifacts of a set (one dt and p for all); ``Expert.bind`` tells an
expert where its window comes from in the assembler's window (its look-back rows and channel
columns), once the forecaster knows which inputs the vessel has; ``ExpertSet`` runs the bound
experts of one window, the ONNX Runtime ones in one fused session when that reproduces them.
"""

import math
import pathlib

import numpy as np
from roll_forecaster import ALL_CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.forecast import conformal, model_file, runtime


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


class Expert:
    """One model artifact of the set, with its runtime and where its window comes from."""

    def __init__(self, path, runtime_name):
        self.path = str(path)
        try:
            model = runtime.load(self.path, runtime_name)
        except RuntimeError as error:
            raise UserError(f'{self.path}: {error}') from None
        self.meta, self.runner, self.runtime_note = model.meta, model.runner, model.note
        self.load_warning = model.warning  # one line to log: run through torch, and why
        self.name = pathlib.Path(self.path).stem
        self.channels = tuple(self.meta['channels'])
        self.d, self.p, self.dt = self.meta['d'], self.meta['p'], float(self.meta['dt'])
        self.input = np.zeros((1, self.d, len(self.channels)), dtype=np.float32)
        self.bind(self.channels, self.d)

    def bind(self, assembler_channels, d_max):
        """Take the window from the assembler's [1, d_max, channels] window."""
        self.columns = [list(assembler_channels).index(c) for c in self.channels]
        self.rows = slice(d_max - self.d, d_max)
        self.shares_window = self.d == d_max and self.channels == tuple(assembler_channels)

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
                     experts[i].columns) for i in onnx], window_shape)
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


def window_of(experts):
    """Return (channels in contract order, d_max) of the window every expert's window is in."""
    used = {c for expert in experts for c in expert.channels}
    return tuple(c for c in ALL_CHANNELS if c in used), max(e.d for e in experts)


def load_experts(paths, runtime_name):
    """
    Load every artifact, bound to the window of them all: (experts, channels, d_max).

    A different dt or p than the first's is a UserError.
    """
    metas = [(path, model_file.read(path)[0]) for path in paths]
    if not metas:
        raise UserError('no expert models given')
    first_path, first = metas[0]
    for path, meta in metas[1:]:
        if float(meta['dt']) != float(first['dt']) or meta['p'] != first['p']:
            raise UserError(
                f"{path}: dt={meta['dt']} p={meta['p']} differ from {first_path}'s dt="
                f"{first['dt']} p={first['p']}: every expert forecasts the same steps")
    experts = [Expert(path, runtime_name) for path, _ in metas]
    channels, d_max = window_of(experts)
    for expert in experts:
        expert.bind(channels, d_max)
    return experts, channels, d_max
