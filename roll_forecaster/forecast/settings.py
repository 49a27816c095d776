"""
What a user may set on the live forecaster, and why a value is refused (ROS-free).

``Settings`` holds every value and its default, the ones the node's parameters, ``evaluate`` and
the tests start from; ``check_setting`` says why a value is not acceptable (the forecaster at
construction, the node's parameter callback at run time). ``SHIPPED_EXPERTS`` is the expert set
the package ships: the node's default ``expert_models``.
"""

from dataclasses import dataclass
import math

from roll_forecaster import ALL_CHANNELS, CHANNELS, GAUGES
from roll_forecaster.data import input_checks
from roll_forecaster.data.gaps import DEFAULT_MAX_GAP, GAP_FACTOR
from roll_forecaster.forecast import runtime
from roll_forecaster.forecast.predictive import MAX_SCALE_POWER

# The shipped expert set: the all-heading model (where the mixture starts) and the per-heading
# ones (files under models/, installed to share/roll_forecaster/models/).
SHIPPED_EXPERTS = ('convlstmpnet_d20_p20.pt', 'convlstmpnet_d20_p20_h150.pt',
                   'convlstmpnet_d20_p20_h120.pt', 'convlstmpnet_d20_p20_h090.pt')
MAX_ROLL_LIMITS = 8  # limits of the exceedance output, at most
MAX_REFIT_SAMPLES = 20000  # samples kept per RLS expert for its copy, at most (memory)
MAX_INTERVAL_MARGIN = 0.05  # of coverage: the band's tracked tails aim at most this far above


@dataclass
class Settings:
    """What a user may set; every value is checked by ``check_setting``."""

    runtime: str = 'auto'
    gauge_names: tuple = tuple(GAUGES)
    channels: tuple = CHANNELS  # the inputs the vessel may have (adaptive: the RLS experts' ones)
    dt: float = 0.1  # s; the grid step, p and d of the RLS experts without any artifact
    horizon: int = 20
    lookback: int = 20
    input_settle: float = 2.0  # s of IMU stamps watched before the inputs present are chosen
    max_input_staleness: float = DEFAULT_MAX_GAP  # s; the ceiling of the grid's gap rule
    gap_factor: float = GAP_FACTOR  # nominal sample intervals that make a dropout
    max_roll_rate: float = input_checks.DEFAULT_MAX_ROLL_RATE  # rad/s
    max_roll: float = input_checks.DEFAULT_MAX_ROLL  # rad
    max_wave_elevation: float = input_checks.DEFAULT_MAX_ELEVATION  # m
    gauge_frozen_after: float = input_checks.DEFAULT_FROZEN_AFTER  # s
    interval_level: float = 0.9
    max_future_stamp: float = input_checks.DEFAULT_MAX_FUTURE  # s ahead of ``clock()`` at most
    # Adaptive mode (more than one model, or the RLS expert): see roll_forecaster.forecast.online.
    rls_expert: bool = False  # RLS ARX on the window
    rls_stacked: bool = False  # RLS on the window and the model experts' forecasts
    rls_long: bool = False  # RLS ARX on two windows back to back (2d ticks; with rls_expert)
    rls_forgetting: float = 0.9999
    rls_ridge: float = 1e-6
    rls_warmup: int = 200  # updates before the RLS expert joins the mixture
    # A learner whose recent MSE stays this many times the best member's starts again (the
    # sea it learnt is gone; 0: never).
    rls_restart_ratio: float = 4.0
    # The learners weigh each sample by the roll's mean square over their memory over that of
    # the last rls_level_ticks (0: every sample alike): after the sea eases, the calmer sea
    # counts as much per sample as the rougher one before it.
    rls_level_ticks: int = 100
    # When the roll's mean square over the learners' memory reaches this many times that of
    # the last rls_refit_ticks, each learner gets a copy fitted from its newest
    # rls_refit_samples samples, beside it in the mixture (forecast.refit; 0: no copies).
    rls_refit_ratio: float = 3.0
    rls_refit_samples: int = 600
    rls_refit_ticks: int = 300
    mixture_discount: float = 0.999
    mixture_eta_scale: float = 1.0
    mixture_scale_free: bool = True  # eta per step from the best expert's mean squared error
    mixture_warmup: int = 20  # matured truths per step before the weights move off the start
    # No competing expert's weight falls below this fraction of the best's (0: none; one held
    # out has none): when the sea changes, the one best for the new sea takes over within seconds.
    mixture_floor: float = 1e-3
    # The scale-free eta reads the best expert's recent MSE, discounted per tick by this (50
    # ticks, 5 s: after a change the rate follows the new sea, not the old one's errors).
    mixture_scale_discount: float = 0.98
    # The predictive distribution (forecast.predictive): the newest error_window whole-horizon
    # error vectors give the band, the newest probability_window of them the probabilities,
    # once interval_warmup have matured (a long window steadies the band; the probabilities
    # read the recent sea: issue 33, docs/adaptive.md).
    error_window: int = 2000
    probability_window: int = 200
    # The probabilities' probability_window vectors: those whose forecasts were most alike the
    # served one in shape (the phase of the roll ahead; True), or the newest (False).
    probability_match: bool = True
    interval_warmup: int = 100
    # Each tail of the band tracks its miscoverage per step with this gain (0: the window's
    # plain conformal quantiles; forecast.predictive, docs/node.md).
    interval_tracking: float = 0.01
    # The tracked tails aim at interval_level + interval_margin: a tail held at its floor
    # forgets the misses beyond it, and the band would cover less than it says.
    interval_margin: float = 0.004
    # No tracked tail goes below this fraction of its target: after a burst of misses the band
    # stops at the kept errors' 0.46 % / 99.54 % quantiles (at 90 %), not at their extremes.
    interval_tail_floor: float = 0.1
    # Each error vector is kept divided by (L + Lbar) ** this, L the roll's RMS over the p ticks
    # before its issue and its forecast, Lbar its running mean; the band and the probabilities
    # multiply back by the served forecast's (0: raw errors; forecast.predictive).
    interval_scale_power: float = 0.5
    # The band's window starts again from the newest probability_window errors when their mean
    # squared error departs from the older ones' by more than this factor (0: never).
    band_restart_ratio: float = 3.0
    roll_limits: tuple = (math.radians(5.0), math.radians(10.0))  # rad: exceedance limits


def check_setting(name, value, meta=None):
    """Return why ``value`` is not acceptable for setting ``name``, or None."""
    if name == 'gauge_names':
        unknown = [g for g in value if g not in GAUGES]
        if unknown or len(set(value)) != len(value):
            return f'gauge_names {list(value)} must be distinct names from {list(GAUGES)}'
    if name == 'channels':
        unknown = [c for c in value if c not in ALL_CHANNELS]
        if unknown or len(set(value)) != len(value) or 'roll' not in value:
            return (f'channels {list(value)} must be distinct names from {list(ALL_CHANNELS)}, '
                    'roll among them')
    if name == 'rls_level_ticks' and not (isinstance(value, int) and value >= 0):
        return f'rls_level_ticks {value} must be 0 (off) or a number of ticks'
    if name == 'rls_refit_ratio' and not (value == 0 or (math.isfinite(value) and value > 1)):
        return f'rls_refit_ratio {value:g} must be 0 (no copies) or above 1'
    if name == 'rls_refit_samples' and not value <= MAX_REFIT_SAMPLES:
        return f'rls_refit_samples {value} must be at most {MAX_REFIT_SAMPLES} (kept per expert)'
    if name in ('horizon', 'lookback', 'rls_warmup', 'interval_warmup', 'rls_refit_samples',
                'rls_refit_ticks',
                'error_window', 'probability_window') and not value >= 1:
        return f'{name} {value} must be at least 1'
    if name == 'band_restart_ratio' and not (value == 0.0 or value > 1.0):
        return f'band_restart_ratio {value} must be 0 (never) or above 1'
    if name == 'interval_tracking' and not 0.0 <= value < 1.0:
        return f'interval_tracking {value} must be in [0, 1)'
    if name == 'interval_margin' and not 0.0 <= value <= MAX_INTERVAL_MARGIN:
        return f'interval_margin {value} must be in [0, {MAX_INTERVAL_MARGIN}]'
    if name == 'interval_scale_power' and not 0.0 <= value <= MAX_SCALE_POWER:
        return f'interval_scale_power {value} must be in [0, {MAX_SCALE_POWER:g}]'
    if name == 'interval_tail_floor' and not 0.0 <= value < 1.0:
        return f'interval_tail_floor {value} must be in [0, 1) (a fraction of the target)'
    if name == 'roll_limits':
        values = list(value)
        if not 1 <= len(values) <= MAX_ROLL_LIMITS or len(set(values)) != len(values) or not all(
                math.isfinite(v) and v > 0 for v in values):
            return (f'roll_limits {values} must be 1 to {MAX_ROLL_LIMITS} distinct positive '
                    'angles (rad)')
    if name in ('dt', 'gap_factor') and not (math.isfinite(value) and value > 0):
        return f'{name} {value:g} must be positive'
    if name == 'input_settle' and not (math.isfinite(value) and value >= 0):
        return f'input_settle {value:g} must be a time (s) of at least 0'
    if name == 'runtime' and value not in runtime.RUNTIMES:
        return f'runtime {value!r} is not one of {runtime.RUNTIMES}'
    if name == 'rls_forgetting' and not 0.0 < value <= 1.0:
        return f'rls_forgetting {value:g} is not in (0, 1]'
    if name in ('mixture_discount', 'mixture_scale_discount') and not 0.0 < value <= 1.0:
        return f'{name} {value:g} is not in (0, 1]'
    if name == 'mixture_floor' and not 0.0 <= value < 1.0:
        return f'mixture_floor {value:g} is not in [0, 1)'
    if name == 'rls_restart_ratio' and not (value == 0 or (math.isfinite(value) and value > 1)):
        return f'rls_restart_ratio {value:g} must be 0 (never) or above 1'
    if name in ('rls_ridge', 'mixture_eta_scale') and not value > 0:
        return f'{name} {value:g} must be positive'
    if name == 'interval_level' and meta is not None and meta.get('adaptive'):
        if not 0.0 < value < 1.0:
            return f'interval_level {value:g} is not in (0, 1)'
        return None
    if name == 'interval_level' and meta is not None and 'intervals' in meta:
        levels = sorted(meta['intervals']['levels'])
        if f'{value:g}' not in levels:
            return f'interval_level {value:g}: the model is calibrated for levels {levels} only'
    return None
