"""
Which input samples the node must not forecast from (ROS-free, a few scalar operations each).

A rejected sample is not dropped but kept as NaN in the grid buffers, so no window over it is
ever built (``roll_forecaster.grid``) and forecasting resumes once valid data covers a window.
"""

import math

from roll_forecaster.data.bagio import roll_from_quaternion

DEFAULT_MAX_ROLL = math.radians(45.0)  # rad: beyond this the IMU is wrong, or the ship is lost
QUATERNION_NORM_TOLERANCE = 0.01  # |q| of an orientation is 1; anything else is not a rotation
DEFAULT_FROZEN_AFTER = 1.0  # s of a bit-identical gauge value: a live sea surface never does that


def imu_roll(x, y, z, w, max_roll=DEFAULT_MAX_ROLL):
    """Return (roll, None) for a usable orientation, else (nan, the reason it is rejected)."""
    if not all(map(math.isfinite, (x, y, z, w))):
        return math.nan, 'non-finite orientation'
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        return math.nan, f'quaternion norm {norm:.3g} is not 1'
    roll = float(roll_from_quaternion(x, y, z, w))
    if abs(roll) > max_roll:
        return math.nan, f'|roll| {roll:.3g} rad beyond the bound {max_roll:.3g} rad'
    return roll, None


def gauge_fault(elevation):
    """Return why a wave elevation sample is rejected, or None."""
    return None if math.isfinite(elevation) else 'non-finite elevation'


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
