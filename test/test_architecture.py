"""The rooms of the package and the way imports may point: setup.cfg's import-linter contracts."""
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
CONTRACTS = ('tools over ROS adapters over the ROS-free core over data over the contract',
             'rclpy and the ROS message packages are imported under roll_forecaster.ros only',
             'no import cycles between the modules of any one room')


def test_import_contracts_are_kept():
    """lint-imports over the source tree (not an installed copy) keeps every contract."""
    lint = pathlib.Path(sys.executable).parent / 'lint-imports'
    result = subprocess.run([str(lint), '--config', str(REPO / 'setup.cfg'), '--no-cache'],
                            cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
    for name in CONTRACTS:
        assert f'{name} KEPT' in ' '.join(result.stdout.split()), result.stdout[-4000:]


def test_every_module_lives_in_a_room():
    """Only the contract, cli, the thread limit and the tools sit in the package root."""
    root = {p.stem for p in (REPO / 'roll_forecaster').glob('*.py')}
    assert root == {'__init__', 'cli', 'threads', 'node', 'replay', 'simulate', 'train',
                    'evaluate', 'export', 'intervals', 'bench', 'demo', 'view'}
