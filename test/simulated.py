"""Run ``simulate`` on one scenario inside the test process (the sim room's tests, and others)."""
from roll_forecaster import simulate
from roll_forecaster.data import bagio
from roll_forecaster.sim import batch, scenarios


def simulate_in_process(out, *argv, common=()):
    """Run ``simulate`` on one scenario in this process: (scenario, run, bag read back)."""
    args = simulate.parse_args([*map(str, (*common, *argv)), '--out', str(out)])
    scenario = scenarios.single_scenario(args)
    ((scenario, run),) = batch.produce(out, [scenario], bags=True, truth=True, quiet=True)
    return scenario, run, bagio.read_bag(out / scenario['name'])
