"""
A sea that changes partway through a run: the ship turns, the sea builds or eases.

A change starts at ``at_s`` seconds of the record and lasts ``duration_s``. The ship turns from
the run's relative heading to ``heading_deg`` at a constant ``turn_rate_dps`` (model scale:
the default 3 deg/s is 0.53 deg/s full scale at 1:31.6, Froude-scaled time), and the sea's Hs
and Tp ramp linearly to ``hs`` / ``tp`` over ``ramp_s``; when both change they progress
together over the longer of the two. ``fraction(t)`` is 0 before the change, 1 after it.

The sea is one realisation throughout: one set of components (frequencies over the band of
both peak periods, seeded phases, the spreading of a short-crested sea) whose amplitudes (the
Pierson-Moskowitz spectrum of the Hs and Tp in force) and directions (the heading in force)
change. Every wave-driven input (the excitation, the wave levels along the hull, the gauges'
elevation) is linear in the field, so it is synthesised for a few knots along the change (one
every ``KNOT_DEG`` of turn, at least ``SEA_KNOTS`` for a ramp) and interpolated linearly between
the two knots around the fraction in force: the quasi-steady response to the instantaneous
heading and spectrum, interpolated over at most 10 degrees (``ChangingSea.parts``).

``--change-from-start`` makes the run to set beside it: the sea after the change from the start
of the record, on the change's own components (its last knot only). For a turn that is the
steady run of the same seed at the new heading; for a ramp of Tp it is not: the steady run's
components span one peak period's band, the change's both, so the steady run of the new Hs and
Tp is another wave train (on the tuning ease of issue 33 its roll std over the scored span was
0.76x the changed run's; the run from the start matched it within 0.04 deg rms).
"""

from dataclasses import dataclass, replace
import math

import numpy as np
from roll_forecaster.cli import UserError

DEFAULT_TURN_RATE = 3.0  # deg/s, model scale (0.53 deg/s full scale at 1:31.6)
DEFAULT_RAMP = 60.0  # s, model scale (5.6 min full scale)
KNOT_DEG = 10.0  # degrees of turn between two knots, at most
SEA_KNOTS = 4  # knots of a ramp of Hs or Tp, at least


def add_arguments(parser):
    """Add the sea-change options (single scenario) to ``simulate``'s parser."""
    g = parser.add_argument_group(
        'a sea that changes (single scenario; see roll_forecaster/sim/change.py)')
    g.add_argument('--change-at', type=float, default=None, metavar='S',
                   help='the change starts S seconds into the record')
    g.add_argument('--change-heading', type=float, default=None, metavar='DEG',
                   help='the ship turns to this relative heading (deg) from --heading')
    g.add_argument('--turn-rate', type=float, default=DEFAULT_TURN_RATE, metavar='DEG_PER_S',
                   help='turn rate, deg/s at model scale')
    g.add_argument('--change-hs', type=float, default=None, metavar='M',
                   help='the significant wave height ramps to this, m')
    g.add_argument('--change-tp', type=float, default=None, metavar='S',
                   help='the peak period ramps to this, s')
    g.add_argument('--ramp', type=float, default=DEFAULT_RAMP, metavar='S',
                   help='duration of the Hs / Tp ramp, s')
    g.add_argument('--change-from-start', action='store_true',
                   help="the sea after the change from the start, on the change's own wave "
                   'components: the steady run for `evaluate change` (same seed and options)')


def from_args(args):
    """Make the scenario's ``change`` entry from ``simulate``'s options (None: none given)."""
    targets = (args.change_heading, args.change_hs, args.change_tp)
    if args.change_at is None:
        if any(value is not None for value in targets) or getattr(
                args, 'change_from_start', False):
            raise UserError('--change-heading, --change-hs, --change-tp and --change-from-start '
                            'need --change-at')
        return None
    if getattr(args, 'preset', None):
        raise UserError('--change-at applies to a single scenario, not to --preset')
    return make_change(args.change_at, args.heading, args.hs, args.tp, args.change_heading,
                       args.change_hs, args.change_tp, args.turn_rate, args.ramp,
                       getattr(args, 'change_from_start', False))


def make_change(at, heading, hs, tp, to_heading=None, to_hs=None, to_tp=None,
                turn_rate=DEFAULT_TURN_RATE, ramp=DEFAULT_RAMP, from_start=False):
    """
    Return the JSON-serialisable ``change`` entry of a scenario; a bad value: UserError.

    ``from_start``: the entry of the run that has the sea after the change from the start.
    """
    to_heading = heading if to_heading is None else float(to_heading)
    to_hs = hs if to_hs is None else float(to_hs)
    to_tp = tp if to_tp is None else float(to_tp)
    for name, value in (('--change-at', at), ('--turn-rate', turn_rate), ('--ramp', ramp),
                        ('--change-hs', to_hs), ('--change-tp', to_tp)):
        if not (np.isfinite(value) and (value >= 0 if name == '--change-at' else value > 0)):
            kind = 'non-negative' if name == '--change-at' else 'positive'
            raise UserError(f'{name} must be a {kind} number, got {value:g}')
    if not 0.0 <= to_heading <= 180.0:
        raise UserError(f'--change-heading must be in 0..180 deg, got {to_heading:g}')
    turn = abs(to_heading - heading)
    sea = (to_hs, to_tp) != (hs, tp)
    if not turn and not sea:
        raise UserError('--change-at: nothing changes (give --change-heading, --change-hs or '
                        "--change-tp other than the run's)")
    duration = max(turn / turn_rate if turn else 0.0, ramp if sea else 0.0)
    entry = {'at_s': float(at), 'duration_s': float(duration),
             'from': {'heading_deg': float(heading), 'hs': float(hs), 'tp': float(tp)},
             'to': {'heading_deg': to_heading, 'hs': to_hs, 'tp': to_tp},
             'turn_rate_dps': float(turn_rate) if turn else None,
             'ramp_s': float(ramp) if sea else None,
             'knots': knot_count(turn, sea),
             'meaning': 'the change starts at at_s s of the record and ends at at_s + '
                        'duration_s; heading, Hs and Tp go linearly from "from" to "to" in '
                        'that time'}
    if from_start:
        entry.update(from_start=True, meaning='the sea of "to" from the start of the record, on '
                     "the components of this change's sea (nothing changes in this run)")
    return entry


def knot_count(turn_deg, sea_changes):
    """Return the number of knot intervals along a change."""
    return max(1, math.ceil(turn_deg / KNOT_DEG - 1e-9), SEA_KNOTS if sea_changes else 1)


def ending(change):
    """Return the record time [s] at which the change is complete."""
    return change['at_s'] + change['duration_s']


@dataclass
class ChangingSea:
    """The knots of a changing sea (one ``WaveField`` each, one set of components) in time."""

    knots: list  # WaveField per knot, knot j at fraction j / (len - 1)
    at: float  # s, the change starts
    duration: float  # s

    def fraction(self, t):
        """Return the fraction of the change done at record times ``t`` (0 before, 1 after)."""
        t = np.asarray(t, dtype=float)
        if self.duration <= 0:
            return (t >= self.at).astype(float)
        return np.clip((t - self.at) / self.duration, 0.0, 1.0)

    def weights(self, t):
        """Return the knots' weights [T, K + 1] at ``t``: linear between the two around it."""
        position = self.fraction(t) * (len(self.knots) - 1)
        index = np.arange(len(self.knots))
        return np.clip(1.0 - np.abs(position[:, None] - index[None, :]), 0.0, 1.0)

    def combine(self, t, inputs, even=False):
        """
        Return sum_j w_j(t) inputs(knot_j, times) [T, ...] over the knots with weight at ``t``.

        ``inputs(field, times)`` gives one field's input at ``times`` (a slice of ``t``: the
        knot's support, where its weight is not 0). With ``even`` each slice starts and ends
        at an even index of ``t`` (inputs formed on the full steps of a Runge-Kutta stage grid).
        """
        weights = self.weights(t)
        total = None
        for j, knot in enumerate(self.knots):
            live = np.flatnonzero(weights[:, j] > 0)
            if not len(live):
                continue
            first, last = live[0], live[-1]
            if even:
                first -= first % 2
                last = min(len(t) - 1, last + last % 2)
            part = inputs(knot, t[first:last + 1])
            if total is None:
                total = np.zeros((len(t),) + part.shape[1:])
            weight = weights[first:last + 1, j]
            total[first:last + 1] += weight.reshape((-1,) + (1,) * (part.ndim - 1)) * part
        return total


def make_sea(field_of, scenario):
    """
    Return the scenario's sea: ``field_of(hs, tp, heading, band)`` or a ``ChangingSea``.

    ``field_of`` makes one seeded field (``waves.make_field`` with the scenario's speed, seed,
    spreading and component count); a change shares its components over the band of both peak
    periods and gives each knot its spectrum and heading.
    """
    from roll_forecaster.sim import waves

    s = scenario
    change = s.get('change')
    if change is None:
        return field_of(s['hs'], s['tp'], s['heading_deg'], waves.BAND, s['components'])
    a, b = change['from'], change['to']
    band, components = waves.BAND, s['components']  # before the change: the steady run's sea
    if b['tp'] != a['tp']:  # the band of both peak periods, at the same frequency spacing
        ratio = a['tp'] / b['tp']  # the peak frequency after, in units of the one before
        band = (waves.BAND[0] * min(1.0, ratio), waves.BAND[1] * max(1.0, ratio))
        components = int(math.ceil(components * (band[1] - band[0])
                                   / (waves.BAND[1] - waves.BAND[0])))
    base = field_of(a['hs'], a['tp'], a['heading_deg'], band, components)
    offsets = base.mu - np.deg2rad(a['heading_deg'])  # a short-crested sea's spreading
    knots = []
    for j in range(change['knots'] + 1):
        f = j / change['knots']
        hs, tp = (1 - f) * a['hs'] + f * b['hs'], (1 - f) * a['tp'] + f * b['tp']
        heading = (1 - f) * a['heading_deg'] + f * b['heading_deg']
        amplitude = np.sqrt(2.0 * waves.pm_spectrum(base.omega, hs, tp) * base.d_omega)
        knots.append(replace(base, amplitude=amplitude, mu=np.deg2rad(heading) + offsets,
                             hs=float(hs), tp=float(tp)))
    if change.get('from_start'):  # the sea after the change, throughout
        return ChangingSea(knots[-1:], 0.0, 0.0)
    return ChangingSea(knots, float(change['at_s']), float(change['duration_s']))
