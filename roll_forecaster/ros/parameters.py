"""
The node's parameters: their declarations and descriptors, their defaults and their checks.

``PARAMETERS`` is every parameter the node declares, name -> (default, descriptor); those named
in ``SETTINGS`` are settings of the ROS-free forecaster (``roll_forecaster.forecast.settings``),
with its defaults and its checks. ``declare_parameters`` declares them all on the node when it
is created (a value refused there is declared at its default and its reason kept),
``read_parameters`` reads and checks them when the node is configured (a refused value fails
the transition with its reason; with ``autostart`` the process exits 2 with it),
``forecaster_arguments`` turns the values into the forecaster's models and settings, and
``check_parameter`` says why a value is refused: at declaration and at every change at run time
(the node's parameter callback), and ``apply_parameter`` hands a configured node's pieces a
value set at run time.
"""

import dataclasses
import math
import pathlib

from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.validate_topic_name import validate_topic_name
from roll_forecaster import ALL_CHANNELS, CHANNELS, cli, GAUGES
from roll_forecaster.data import input_checks
from roll_forecaster.data.gaps import DEFAULT_MAX_GAP
from roll_forecaster.forecast.settings import (check_setting, MAX_INTERVAL_MARGIN,
                                               MAX_SCALE_POWER, Settings, SHIPPED_EXPERTS)
from roll_forecaster.ros import install

DEFAULT_MODEL = 'convlstmpnet_d20_p20.pt'
DEFAULT_EXPERTS = list(SHIPPED_EXPERTS)
DEFAULT_ROLL_LIMITS = [math.radians(5.0), math.radians(10.0)]
DEFAULTS = Settings()


def default_model_path():
    """Return the shipped all-heading model: package share first, then the source tree."""
    return install.shipped_model(DEFAULT_MODEL)


def _descriptor(description, read_only=True, low=None, high=None):
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=low, to_value=high)]
    return descriptor


PARAMETERS = {
    'autostart': (True, _descriptor(
        'configure and activate at start (a failure exits 2 with its reason); false: wait '
        'unconfigured for the lifecycle transitions (~/change_state)')),
    'model_path': ('', _descriptor(
        'one TorchScript model artifact, run alone (static); empty: the adaptive mixture of '
        'expert_models')),
    'expert_models': (DEFAULT_EXPERTS, _descriptor(
        'model artifacts of the adaptive mixture (paths, or names under the share models/); '
        'the first is the start; all with one dt and p; [] for the in-situ RLS experts alone '
        '(a ship without a trained model)')),
    'channels': (list(CHANNELS), _descriptor(
        f'inputs this vessel may have, from {list(ALL_CHANNELS)} (roll_rate: the IMU '
        'angular_velocity.x); adaptive: the node uses those that deliver in the first '
        'input_settle s, leaves out each expert that needs another, and the RLS experts use '
        'them all')),
    'dt': (DEFAULTS.dt, _descriptor(
        's: grid step when no model artifact fixes it (expert_models:=[])', low=1e-3, high=10.0)),
    'lookback': (DEFAULTS.lookback, _descriptor(
        'look-back steps d of the RLS experts when no model artifact fixes it')),
    'horizon': (DEFAULTS.horizon, _descriptor(
        'forecast steps p when no model artifact fixes it')),
    'input_settle': (DEFAULTS.input_settle, _descriptor(
        's of IMU stamps watched before the adaptive node chooses the inputs present',
        low=0.0, high=600.0)),
    'gap_factor': (DEFAULTS.gap_factor, _descriptor(
        "a spacing above this many of an input's nominal sample intervals (its running median) "
        'is a dropout, never interpolated over', low=1.0, high=100.0)),
    'interval_warmup': (DEFAULTS.interval_warmup, _descriptor(
        'whole-horizon error vectors matured before the band and the exceedance probabilities '
        'come from them (before: the artifact calibration band, no probabilities)')),
    'rls_expert': (True, _descriptor(
        'adaptive: add the in-situ recursive-least-squares ARX expert')),
    'rls_long': (True, _descriptor(
        'adaptive: add the in-situ RLS ARX on two look-back windows back to back (2d steps; '
        'it nests the ARX; needs rls_expert and d = p)')),
    'rls_stacked': (True, _descriptor(
        "adaptive: add the in-situ RLS expert on the window and the model experts' forecasts "
        '(linear stacking)')),
    'rls_forgetting': (DEFAULTS.rls_forgetting, _descriptor(
        'forgetting factor of the RLS expert, (0, 1]', low=0.9, high=1.0)),
    'rls_ridge': (DEFAULTS.rls_ridge, _descriptor(
        'ridge of the RLS prior (P = I / ridge)', low=1e-6, high=1e6)),
    'mixture_discount': (DEFAULTS.mixture_discount, _descriptor(
        "per-tick discount of the experts' squared errors, (0, 1]", low=0.9, high=1.0)),
    'rls_warmup': (DEFAULTS.rls_warmup, _descriptor(
        'RLS updates before the RLS expert joins the mixture (level with the best expert)')),
    'mixture_eta_scale': (DEFAULTS.mixture_eta_scale, _descriptor(
        'learning rate of the exponential weights, in units of 1 / (8 s) with s the best '
        "expert's discounted mean squared error (mixture_scale_free) or R^2 (largest roll "
        'seen, squared)', low=1e-3, high=1e4)),
    'mixture_scale_free': (DEFAULTS.mixture_scale_free, _descriptor(
        "learning rate per step from the best expert's error (true) or from the roll range "
        '(false: the exp-concave rate with its regret bound at mixture_eta_scale 1)')),
    'mixture_warmup': (DEFAULTS.mixture_warmup, _descriptor(
        'matured truths per step before the weights leave the first expert')),
    'mixture_floor': (DEFAULTS.mixture_floor, _descriptor(
        "no competing expert's weight falls below this fraction of the best's (0: none; one "
        'held out has none); after a sea change the expert best for the new sea takes over '
        'within seconds', low=0.0, high=0.1)),
    'mixture_scale_discount': (DEFAULTS.mixture_scale_discount, _descriptor(
        "per-tick discount of the best expert's recent mean squared error that scales the "
        'learning rate (mixture_scale_free)', low=0.9, high=1.0)),
    'rls_restart_ratio': (DEFAULTS.rls_restart_ratio, _descriptor(
        'an RLS expert whose recent mean squared error stays this many times the best '
        "member's for 50 ticks starts again from its prior (0: never)", low=0.0, high=100.0)),
    'rls_level_ticks': (DEFAULTS.rls_level_ticks, _descriptor(
        "the RLS experts weigh each sample by the roll's mean square over their memory over "
        'that of the last this many ticks, within [1/10, 10] (after the sea eases the calmer '
        'sea counts as much per sample as the rougher one); 0: every sample alike')),
    'rls_refit_ratio': (DEFAULTS.rls_refit_ratio, _descriptor(
        "once the roll's mean square over the RLS experts' memory reaches this many times "
        'that of the last rls_refit_ticks (the sea eased), each RLS expert gets a copy fitted '
        'from its newest rls_refit_samples samples, beside it in the mixture (rls_refit, ...); '
        'again only after the ratio fell below 1; 0: no copies', low=0.0, high=100.0)),
    'rls_refit_samples': (DEFAULTS.rls_refit_samples, _descriptor(
        "the newest samples each RLS expert's copy is fitted from (rls_refit_ratio)")),
    'rls_refit_ticks': (DEFAULTS.rls_refit_ticks, _descriptor(
        "ticks of the roll's recent mean square that rls_refit_ratio compares with the RLS "
        "experts' memory")),
    'error_window': (DEFAULTS.error_window, _descriptor(
        'whole-horizon error vectors kept (the newest): the band comes from them')),
    'probability_window': (DEFAULTS.probability_window, _descriptor(
        'how many of the kept whole-horizon error vectors the exceedance probabilities come '
        'from (probability_match)')),
    'probability_match': (DEFAULTS.probability_match, _descriptor(
        'the probabilities come from the probability_window kept error vectors whose '
        'forecasts were most alike the served one in shape (the phase of the roll ahead); '
        'false: the newest')),
    'interval_tracking': (DEFAULTS.interval_tracking, _descriptor(
        'gain with which each tail of the band tracks its miscoverage per step (adaptive '
        "conformal: the band keeps interval_level where the window's errors drift); 0: the "
        "window's plain conformal quantiles", low=0.0, high=0.5)),
    'interval_margin': (DEFAULTS.interval_margin, _descriptor(
        "the band's tracked tails aim at interval_level plus this (a fraction of coverage): "
        'a tail held at its floor (interval_tail_floor) forgets the misses beyond it, so '
        'without it the band covers less than interval_level', low=0.0,
        high=MAX_INTERVAL_MARGIN)),
    'interval_tail_floor': (DEFAULTS.interval_tail_floor, _descriptor(
        'no tracked tail of the band goes below this fraction of its target miscoverage: '
        "after a burst of misses the band stops short of the kept errors' extremes; 0: it "
        'may reach them', low=0.0, high=0.99)),
    'interval_scale_power': (DEFAULTS.interval_scale_power, _descriptor(
        "the band's and the probabilities' error vectors are scaled by (L + Lbar) to this "
        "power, L the roll's RMS over the horizon before each forecast and the forecast, Lbar "
        'its running mean (the errors grow with the wave groups); 0: raw errors', low=0.0,
        high=MAX_SCALE_POWER)),
    'band_restart_ratio': (DEFAULTS.band_restart_ratio, _descriptor(
        "the band's window starts again from the newest probability_window errors when their "
        "mean squared error is more than this many times the older kept ones' or less than its "
        'inverse (a turn, a sea that builds); 0: never', low=0.0, high=100.0)),
    'runtime': ('auto', _descriptor(
        "inference runtime: auto (ONNX Runtime on the file's ONNX graph when it reproduces "
        'the outputs stored with it, else TorchScript through torch), onnxruntime or '
        'torchscript')),
    'imu_topic': ('imu', _descriptor(
        'sensor_msgs/Imu input; roll from the orientation', read_only=False)),
    'wave_height_topic': ('wave_height', _descriptor(
        'prefix of the PointStamped gauge inputs <prefix>/<gauge>, elevation in point.z',
        read_only=False)),
    'gauge_names': (list(GAUGES), _descriptor('wave gauges to subscribe to')),
    'forecast_topic': ('roll_forecast', _descriptor(
        'Float64MultiArray output; the JointTrajectory goes to <forecast_topic>/trajectory')),
    'max_input_staleness': (DEFAULT_MAX_GAP, _descriptor(
        's: the longest spacing of samples ever interpolated over (the ceiling of the gap '
        'rule), and the age at which /diagnostics calls an input dropped out', read_only=False,
        low=0.01, high=10.0)),
    'max_roll': (input_checks.DEFAULT_MAX_ROLL, _descriptor(
        'rad: an IMU roll beyond this is rejected as physically impossible', read_only=False,
        low=0.1, high=math.pi)),
    'max_wave_elevation': (input_checks.DEFAULT_MAX_ELEVATION, _descriptor(
        'm: a gauge elevation beyond this is rejected as physically impossible',
        read_only=False, low=0.01, high=1000.0)),
    'gauge_frozen_after': (input_checks.DEFAULT_FROZEN_AFTER, _descriptor(
        's: a gauge repeating one value this long is frozen; its samples are rejected',
        read_only=False, low=0.05, high=60.0)),
    'interval_level': (0.9, _descriptor(
        'coverage of the interval published on <forecast_topic>/interval; static: a level '
        'the model was calibrated for; adaptive: any level', read_only=False, low=0.01,
        high=0.99)),
    'roll_limits': (DEFAULT_ROLL_LIMITS, _descriptor(
        'rad: the roll limits L of roll_forecast/exceedance (P(|roll| > L) per step, and '
        'P(|roll| <= L) over the whole horizon); 1 to 8 distinct values > 0', read_only=False)),
    'max_future_stamp': (DEFAULTS.max_future_stamp, _descriptor(
        's: a header stamp further ahead of the node clock (sim time with use_sim_time) is '
        'rejected; a stamp that is not positive or not finite always is', read_only=False,
        low=0.0, high=1e9)),
    'tick_budget': (0.02, _descriptor(
        's: a message callback (decode, checks, at most one forecast and its publication) '
        'taking longer is counted and reported as WARN in /diagnostics', read_only=False,
        low=1e-4, high=10.0)),
    'publish_trajectory': (True, _descriptor(
        'also publish the stamped JointTrajectory', read_only=False)),
    'diagnostics_period': (1.0, _descriptor(
        's between /diagnostics messages', read_only=False, low=0.1, high=60.0)),
}
# The parameters that are settings of the ROS-free forecaster (roll_forecaster.forecast.settings):
# every field of Settings with a parameter of its name, so a new setting is named in Settings and
# in PARAMETERS only.
SETTINGS = tuple(field.name for field in dataclasses.fields(Settings) if field.name in PARAMETERS)


def check_parameter(name, value, meta=None):
    """Return why ``value`` is not acceptable for parameter ``name``, or None."""
    if value is None and isinstance(PARAMETERS.get(name, (None,))[0], list):
        value = []  # -p name:=[] is an untyped empty list (rclpy: not set)
    if name in ('imu_topic', 'wave_height_topic', 'forecast_topic'):
        try:
            validate_topic_name(value)
        except Exception as error:  # rclpy raises InvalidTopicNameException with the reason
            return f'{name}: {error}'.splitlines()[0]
    if name == 'model_path' and value and not pathlib.Path(value).is_file():
        return f'model_path {value!r} is not a file'
    return check_setting(name, value, meta)


def declare_parameters(node):
    """
    Declare every parameter on ``node``; return {name: why its value was refused}.

    A value refused at declaration (its type, its range, ``check_parameter``) leaves the
    parameter at its default, and ``read_parameters`` fails with the reason; a value set later
    at run time takes the refusal back (the node's parameter callback).
    """
    refused = {}
    for name, (default, descriptor) in PARAMETERS.items():
        try:
            node.declare_parameter(name, default, descriptor)
        except (InvalidParameterTypeException, InvalidParameterValueException) as error:
            refused[name] = str(error).splitlines()[0]
            node.declare_parameter(name, default, descriptor, ignore_override=True)
    return refused


def read_parameters(node, refused):
    """Return {name: value} of every parameter of ``node`` (a refused or bad one: UserError)."""
    value = {}
    for name, (default, _) in PARAMETERS.items():
        if name in refused:
            raise cli.UserError(refused[name])
        try:
            value[name] = node.get_parameter(name).value
        except ParameterUninitializedException:  # -p name:=[] (an untyped empty list)
            if not isinstance(default, list):
                raise cli.UserError(f'parameter {name} has no value') from None
            value[name] = []
    for name in ('channels', 'lookback', 'horizon', 'interval_warmup', 'rls_warmup'):
        reason = check_parameter(name, value[name])
        if reason:
            raise cli.UserError(reason)
    return value


def forecaster_arguments(value):
    """Return (model paths, ``Settings``) of the forecaster the parameter values ask for."""
    settings = Settings(**{name: value[name] for name in SETTINGS})
    settings.gauge_names, settings.channels = tuple(settings.gauge_names), tuple(
        settings.channels)
    settings.roll_limits = tuple(float(limit) for limit in settings.roll_limits)
    if value['model_path']:
        settings.rls_expert = settings.rls_stacked = settings.rls_long = False
        models = [value['model_path']]
    else:
        models = [install.shipped_model(name) for name in value['expert_models']]
    return models, settings


def apply_parameter(node, name, value):
    """Give the piece of the configured ``node`` that ``name`` sets its new ``value``."""
    fc = node.forecaster
    if name == 'max_input_staleness':
        fc.set_max_input_staleness(value)
    elif name == 'tick_budget':
        node.diagnostics.tick_budget = value
    elif name == 'publish_trajectory':
        node.outputs.publish_trajectory = value
    elif name == 'diagnostics_period' and node.diagnostics_timer is not None:  # active
        node.destroy_timer(node.diagnostics_timer)
        node.diagnostics_timer = node.create_timer(value, node.diagnose)
    elif name in ('max_future_stamp', 'max_wave_elevation', 'max_roll'):
        setattr(fc.settings, name, value)
    elif name == 'gauge_frozen_after':
        fc.set_gauge_frozen_after(value)
    elif name == 'interval_level':
        fc.set_interval_level(value)
    elif name == 'roll_limits':
        fc.set_roll_limits(value)
        node.outputs.make_messages()  # the exceedance output's layout: one row per limit
        node.outputs.publish_limits()  # before the next forecast (dropped while inactive)
    elif name in ('imu_topic', 'wave_height_topic') and node.active:
        topics = {n: node.get_parameter(n).value for n in ('imu_topic', 'wave_height_topic')}
        topics[name] = value
        node.subscribe(topics['imu_topic'], topics['wave_height_topic'])
        fc.restart()  # a new source never shares a window with the old one
