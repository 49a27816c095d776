"""
Which inputs this vessel has: the live forecaster's settling watch and its choice (ROS-free).

``InputChoice`` is the part of ``roll_forecaster.forecast.live.LiveForecaster`` that fixes the
inputs. The adaptive forecaster holds every input it may use until the first ``input_settle``
seconds of IMU stamps since the grid (re)started have been watched (``_watch_settle``, called
for each accepted sample), then keeps those that delivered (``choose_inputs``): the experts that
can run on them, the grid's channels and look-back, the window the experts read, the names of
the mixture's members and, through ``_make_online``, the adaptive pieces. An expert that needs
an input the vessel lacks is left out (``left_out`` says why); without any expert that can run,
nothing is ever published (``stalled``). The static forecaster chooses its model's inputs at
construction.
"""

import numpy as np
from roll_forecaster.cli import UserError
from roll_forecaster.forecast.experts import check_intervals, ExpertSet


class InputChoice:
    """The settling watch and the choice of inputs of ``LiveForecaster`` (a mixin of it)."""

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
        self._start_intervals()
        if experts and experts[0] is not self.candidates[0]:
            self.model_path = experts[0].path
            self.meta = dict(experts[0].meta, adaptive=self.adaptive)
        elif not experts:  # the in-situ experts alone, on the inputs present
            self.model_path = 'in-situ RLS (no model runs on these inputs)'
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
