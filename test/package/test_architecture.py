"""The rooms of the package and the way imports may point: setup.cfg's import-linter contracts."""
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[2]
CONTRACTS = ('tools over ROS adapters over evaluation over training over the run time over data',
             'rclpy and the ROS message packages are imported under roll_forecaster.ros only',
             'no import cycles between the modules of any one room',
             "the run time and the ROS adapters import no torch (a model file's ONNX graph runs "
             'without it)',
             'the node, replay and view load the run time only, neither training nor evaluation')
ROOMS = ('data', 'forecast', 'training', 'evaluation', 'sim', 'ros')
MAX_MODULES, MAX_LINES = 25, 3500  # a folder a reader takes in at a glance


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


def test_rooms_stay_small():
    """Every room is a package with a docstring, of at most 25 modules and 3,500 lines."""
    package = REPO / 'roll_forecaster'
    folders = {p.parent.name for p in package.glob('*/__init__.py')}
    assert folders == set(ROOMS)
    for room in ROOMS:
        modules = sorted((package / room).glob('*.py'))
        lines = sum(len(m.read_text().splitlines()) for m in modules)
        assert len(modules) <= MAX_MODULES and lines <= MAX_LINES, (room, len(modules), lines)
        init = (package / room / '__init__.py').read_text()
        assert init.startswith('"""') and len(init.split('"""')[1].split()) > 40, room
