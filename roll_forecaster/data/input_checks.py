"""
Which input samples the node must not forecast from (ROS-free, a few scalar operations each).

A rejected sample is not dropped but kept as NaN in the grid buffers, so no window over it is
ever built (``roll_forecaster.data.assembler``) and forecasting resumes once valid data covers a
window.
"""

import math

from roll_forecaster.data.bagio import roll_of

DEFAULT_MAX_ROLL = math.radians(45.0)  # rad: beyond this the IMU is wrong, or the ship is lost
QUATERNION_NORM_TOLERANCE = 0.01  # |q| of an orientation is 1; anything else is not a rotation
DEFAULT_MAX_ROLL_RATE = 5.0  # rad/s: a ship does not roll 290 deg/s; beyond it the gyro is wrong
DEFAULT_FROZEN_AFTER = 1.0  # s of a bit-identical gauge value: a live sea surface never does that
# m: no sea surface is this far from calm water at a gauge (a 30 m full-scale crest is extreme)
DEFAULT_MAX_ELEVATION = 50.0
DEFAULT_MAX_FUTURE = 1.0  # s a header stamp may be ahead of the receiving clock (skew, sim time)


def stamp_fault(stamp, now=None, max_future=DEFAULT_MAX_FUTURE):
    """
    Return why a sample's header stamp (s) is rejected, or None.

    Rejected: a stamp that is not a finite number, one at or before 0 (an unset header), and,
    given the receiving clock ``now`` (s, the same clock the stamps are in; with sim time the
    ROS clock), one more than ``max_future`` seconds ahead of it. ``now`` None, or not yet
    positive (sim time before the first /clock message), makes no clock check.
    """
    try:
        stamp = float(stamp)
    except (TypeError, ValueError):
        return 'stamp is not a number'
    if not math.isfinite(stamp):
        return 'non-finite stamp'
    if stamp <= 0.0:
        return f'stamp {stamp:.9g} s is not positive (header stamp unset?)'
    if now is not None and math.isfinite(now) and now > 0.0 and stamp - now > max_future:
        return f'stamp {stamp - now:.3g} s ahead of the clock (more than {max_future:g} s)'
    return None


def imu_roll(x, y, z, w, max_roll=DEFAULT_MAX_ROLL):
    """Return (roll, None) for a usable orientation, else (nan, the reason it is rejected)."""
    isfinite = math.isfinite
    if not (isfinite(x) and isfinite(y) and isfinite(z) and isfinite(w)):
        return math.nan, 'non-finite orientation'
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        return math.nan, f'quaternion norm {norm:.3g} is not 1'
    roll = roll_of(x, y, z, w)  # finite: atan2 of finite numbers
    if abs(roll) <= max_roll:  # the common case in one comparison; roll_fault says why not
        return roll, None
    return math.nan, roll_fault(roll, max_roll)


def _bounded_fault(value, bound, what, unit):
    """Return why ``value`` is not a finite number within +-``bound``, or None."""
    if not math.isfinite(value):
        return f'non-finite {what}'
    if abs(value) > bound:
        return f'|{what}| {value:.3g} {unit} beyond the bound {bound:.3g} {unit}'
    return None


def roll_fault(roll, max_roll=DEFAULT_MAX_ROLL):
    """Return why a roll angle (rad) is rejected, or None."""
    return _bounded_fault(roll, max_roll, 'roll', 'rad')


def roll_rate_fault(rate, max_rate=DEFAULT_MAX_ROLL_RATE):
    """Return why a roll rate (rad/s, the IMU's angular_velocity.x) is rejected, or None."""
    return _bounded_fault(rate, max_rate, 'roll rate', 'rad/s')


def gauge_fault(elevation, max_elevation=DEFAULT_MAX_ELEVATION):
    """Return why a wave elevation sample (m) is rejected, or None."""
    return _bounded_fault(elevation, max_elevation, 'elevation', 'm')


class FrozenDetector:
    """Tell a stuck gauge: the same value for ``frozen_after`` seconds or more of stamps."""

    def __init__(self, frozen_after=DEFAULT_FROZEN_AFTER):
        self.frozen_after = float(frozen_after)
        self.value = None
        self.since = None

    def update(self, stamp, value):
        """Take a sample; return the stamp the stuck value began at if it is frozen, else None."""
        if value != self.value or self.since is None or stamp < self.since:
            self.value, self.since = value, stamp
            return None
        return self.since if stamp - self.since >= self.frozen_after else None

    def reset(self):
        """Forget the last value (the clock jumped or the topic changed)."""
        self.value = self.since = None
