"""Each tool resolves the way `ros2 run roll_forecaster <tool>` does, after a colcon build."""
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
TOOLS = ['node', 'replay', 'simulate', 'train', 'evaluate', 'export', 'bench']


@pytest.fixture(scope='module')
def install_prefix(tmp_path_factory):
    """Colcon-build the package into a temporary install base, as a user would."""
    base = tmp_path_factory.mktemp('colcon')
    colcon = pathlib.Path(sys.executable).parent / 'colcon'
    subprocess.run(
        [str(colcon), '--log-base', str(base / 'log'), 'build', '--base-paths', str(REPO),
         '--build-base', str(base / 'build'), '--install-base', str(base / 'install'),
         '--packages-select', 'roll_forecaster'],
        cwd=base, check=True, capture_output=True, env=os.environ.copy())
    return base / 'install'


@pytest.mark.parametrize('tool', TOOLS)
def test_ros2_run_resolves_and_shows_help(install_prefix, tool, monkeypatch):
    from ament_index_python.packages import get_package_prefix
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(install_prefix / 'roll_forecaster'))
    executable = pathlib.Path(get_package_prefix('roll_forecaster')) / 'lib' / 'roll_forecaster' / tool
    assert os.access(executable, os.X_OK), f'{executable} is not an executable'
    result = subprocess.run([str(executable), '--help'], capture_output=True, text=True,
                            timeout=120, env=os.environ.copy())
    assert result.returncode == 0, result.stderr
    assert 'usage:' in result.stdout


def test_share_holds_the_default_model_and_config(install_prefix):
    share = install_prefix / 'roll_forecaster' / 'share' / 'roll_forecaster'
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'roll_forecaster.yaml').is_file()
    assert list((share / 'models').glob('*.pt')), 'no default model installed'
