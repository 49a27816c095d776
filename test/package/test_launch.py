"""The launch file compiles and names what the package installs (launch_ros is not here)."""
import ast
import pathlib

REPO = pathlib.Path(__file__).resolve().parents[2]
LAUNCH = REPO / 'launch' / 'roll_forecaster.launch.py'


def test_launch_file_compiles_and_starts_the_installed_node_with_the_config():
    source = LAUNCH.read_text()
    compile(source, str(LAUNCH), 'exec')
    tree = ast.parse(source)
    functions = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    keywords = {k.arg: k.value.value for n in ast.walk(tree) if isinstance(n, ast.Call)
                for k in n.keywords if isinstance(k.value, ast.Constant)}
    assert (keywords['package'], keywords['executable']) == ('roll_forecaster', 'node')
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)}
    assert 'roll_forecaster.yaml' in strings
    assert (REPO / 'config' / 'roll_forecaster.yaml').is_file()
