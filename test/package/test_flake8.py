"""ROS-style lint: ament_flake8 over the package and tests."""
import pathlib

from ament_flake8.main import main_with_errors
import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
# The sources only: never build/, install/ or .venv/.
LINTED = [str(REPO / name) for name in ('roll_forecaster', 'test', 'launch', 'setup.py')]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    rc, errors = main_with_errors(argv=LINTED)
    assert rc == 0, 'Found %d code style errors / warnings:\n' % len(errors) + '\n'.join(errors)
