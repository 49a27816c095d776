"""Find a colcon install of the package and the environment ``source install/setup.bash`` gives."""

import os
import pathlib

from ament_index_python.packages import get_package_share_directory, PackageNotFoundError
from roll_forecaster.cli import UserError

SOURCE_MODELS = pathlib.Path(__file__).resolve().parents[2] / 'models'


def installed_environment(prefix):
    """Return the environment ``source install/setup.bash`` gives for this one package."""
    package = pathlib.Path(prefix) / 'roll_forecaster'
    sites = sorted((package / 'lib').glob('python3*/site-packages'))
    if not (package / 'lib' / 'roll_forecaster' / 'node').is_file() or not sites:
        raise UserError(f'{package}: the package is not colcon-built there (run make build)')
    env = os.environ.copy()
    for name, path in (('AMENT_PREFIX_PATH', package), ('PYTHONPATH', sites[0])):
        env[name] = os.pathsep.join([str(path)] + [p for p in [env.get(name)] if p])
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    # 101: the highest domain whose DDS ports stay below Linux's ephemeral range, and one the
    # tests never take (test/conftest.py).
    env.setdefault('ROS_DOMAIN_ID', '101')
    return env, package / 'lib' / 'roll_forecaster'


def shipped_model(name):
    """Resolve a model file: a path as given, else the package share's models/, else the source."""
    if pathlib.Path(name).is_file():
        return str(name)
    try:
        share = pathlib.Path(get_package_share_directory('roll_forecaster'))
        if (share / 'models' / name).is_file():
            return str(share / 'models' / name)
    except (PackageNotFoundError, OSError):  # not installed, or no AMENT_PREFIX_PATH at all
        pass
    return str(SOURCE_MODELS / name)
