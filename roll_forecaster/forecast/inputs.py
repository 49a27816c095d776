"""
Which inputs this vessel has: the settling watch and the choice it leads to (ROS-free).

The adaptive forecaster holds every input it may use until the first ``input_settle`` seconds
of IMU stamps since the grid (re)started have been watched (``SettleWatch``, told of each sample
the grid accepts), then keeps those that delivered: ``choose`` says which experts run on them,
the grid's channels and look-back, the names of the mixture's members and which in-situ
learners join. An expert that needs an input the vessel lacks is left out (its reason goes into
``left_out``); without any expert that can run, nothing is ever published. The static
forecaster chooses its model's inputs at construction.
"""

import dataclasses

REFIT_SUFFIX = '_refit'  # a learner's copy, fitted when the sea eases: 'rls' -> 'rls_refit'


class SettleWatch:
    """The first ``settle`` seconds of IMU stamps since the grid (re)started."""

    def __init__(self, settle):
        self.settle = settle
        self.start = None  # the first IMU stamp since the grid (re)started
        self.restarts = 0  # the grid's restarts when the watch last (re)started

    def sample(self, channel, stamp, restarts, roll_oldest):
        """
        Watch one accepted sample; return True once ``settle`` seconds of IMU stamps passed.

        ``restarts`` is the grid's restart count, ``roll_oldest`` the oldest roll stamp it holds.
        """
        if restarts != self.restarts:
            self.restarts = restarts
            self.start = None
        if channel != 'roll':
            return False
        if self.start is None:
            self.start = roll_oldest
        return stamp - self.start >= self.settle

    def progress(self, roll_newest):
        """Return (seconds of IMU stamps watched, settle)."""
        if self.start is None:
            return 0.0, self.settle
        return float(roll_newest - self.start), self.settle


@dataclasses.dataclass
class Choice:
    """What runs on the inputs present."""

    present: tuple  # the inputs that delivered, in input order
    experts: list  # the model experts that run on them
    channels: tuple  # the grid's channels: those some expert (or an RLS one) reads
    d: int  # the windows' look-back
    # The mixture's members: the experts', then 'rls', 'rls_long', 'rls_stacked', then the
    # learners' copies ('rls_refit', ...: forecast.refit) where rls_refit_ratio is not 0.
    names: list
    long: bool  # the long RLS expert joins
    stacked: bool  # the stacked RLS expert joins
    rls: bool  # an in-situ RLS expert (any kind) runs

    @property
    def ready(self):
        """Tell whether something forecasts on these inputs."""
        return bool(self.names)


def choose(candidates, inputs, present, left_out, settings, p, adaptive):
    """
    Return the ``Choice`` for the inputs ``present``; add the experts left out to ``left_out``.

    ``candidates`` are the loaded experts, ``inputs`` every input the forecaster may use, ``p``
    its horizon; ``adaptive`` is False for the static forecaster (its one model, no RLS).
    """
    present = tuple(c for c in inputs if c in present)
    experts = []
    for expert in candidates:
        missing = [c for c in expert.channels if c not in present]
        if expert.name in left_out:
            continue
        if missing:
            left_out[expert.name] = f"needs {', '.join(missing)} (no samples)"
        else:
            experts.append(expert)
    s = settings
    rls = adaptive and (s.rls_expert or s.rls_stacked)
    used = set(present) if rls else {c for e in experts for c in e.channels}
    channels = tuple(c for c in inputs if c in used)
    d = max([e.d for e in experts] or [int(s.lookback)])
    if not experts and not rls:
        return Choice(present, experts, channels, d, [], False, False, False)
    stacked = s.rls_stacked and bool(experts)  # without models it is the ARX again
    short = s.rls_expert or (s.rls_stacked and not stacked)
    long = bool(short and s.rls_long and d <= p)  # its first window is in the ring
    learners = ((['rls'] if short else []) + (['rls_long'] if long else [])
                + (['rls_stacked'] if stacked else []))
    copies = [name + REFIT_SUFFIX for name in learners] if s.rls_refit_ratio else []
    names = [e.name for e in experts] + learners + copies
    return Choice(present, experts, channels, d, names, long, stacked, bool(rls))
