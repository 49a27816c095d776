"""ROS-style lint: ament_pep257 docstring conventions."""
import pathlib

from ament_pep257.main import main
import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
# The sources only: never build/, install/ or .venv/.
LINTED = [str(REPO / name) for name in ('roll_forecaster', 'test', 'launch', 'setup.py')]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=LINTED)
    assert rc == 0, 'Found code style errors / warnings'
