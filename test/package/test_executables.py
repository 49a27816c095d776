"""Each tool resolves the way `ros2 run roll_forecaster <tool>` does, after a colcon build."""
import os
import pathlib
import subprocess

import pytest

TOOLS = ['node', 'replay', 'simulate', 'train', 'evaluate', 'export', 'intervals', 'bench', 'demo',
         'view']


@pytest.mark.parametrize('tool', TOOLS)
def test_ros2_run_resolves_and_shows_help(colcon_install, tool, monkeypatch):
    from ament_index_python.packages import get_package_prefix
    monkeypatch.setenv('AMENT_PREFIX_PATH', colcon_install['env']['AMENT_PREFIX_PATH'])
    executable = pathlib.Path(get_package_prefix('roll_forecaster')) / 'lib' / 'roll_forecaster'
    executable /= tool
    assert os.access(executable, os.X_OK), f'{executable} is not an executable'
    result = subprocess.run([str(executable), '--help'], capture_output=True, text=True,
                            timeout=120, env=colcon_install['env'])
    assert result.returncode == 0, result.stderr
    assert 'usage:' in result.stdout


def test_share_holds_the_default_model_and_config(colcon_install):
    share = colcon_install['install'] / 'roll_forecaster' / 'share' / 'roll_forecaster'
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'roll_forecaster.yaml').is_file()
    assert list((share / 'models').glob('*.pt')), 'no default model installed'
