"""
The colcon-installed node, started as `ros2 run` resolves it, fed by the replay tool over DDS.

Real processes on loopback: the node and the replay run as their installed executables, a probe
node in this process subscribes to the forecasts.
"""
import json
import pathlib
import signal
import subprocess
import time

from conftest import matched, spinning_node
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from roll_forecaster import CHANNELS
from roll_forecaster.data import bagio
from roll_forecaster.evaluation import scoring
from roll_forecaster.training import artifact
from std_msgs.msg import Float64MultiArray
import torch
from trajectory_msgs.msg import JointTrajectory
import yaml

REPO = pathlib.Path(__file__).resolve().parents[2]
D, P, DT = 20, 10, 0.1
TIMEOUT = 60


def reliable(*topics):
    """Return overrides making the node's inputs reliable and deep: no DDS drop under load."""
    return [arg for topic in topics for arg in (
        '-p', f'qos_overrides.{topic}.subscription.reliability:=reliable',
        '-p', f'qos_overrides.{topic}.subscription.depth:=1000')]


class WindowLinear(torch.nn.Module):
    """A linear map of the flattened window: a real, cheap TorchScript forecaster."""

    def __init__(self, channels):
        super().__init__()
        generator = torch.Generator().manual_seed(channels)
        self.weight = torch.nn.Parameter(0.05 * torch.randn(D * channels, P, generator=generator))

    def forward(self, x):
        return x.reshape(x.shape[0], -1) @ self.weight


def make_bag(path, duration):
    """IMU 100 Hz, gauges 20 Hz, roll and waves as sums of sines."""
    t = np.arange(0, duration, 0.01)
    t_gauge = np.arange(0, duration, 0.05)
    roll = 0.1 * np.sin(2 * np.pi * t / 8.0) + 0.03 * np.sin(2 * np.pi * t / 2.3)
    gauges = {name: (t_gauge, 0.05 * np.sin(2 * np.pi * t_gauge / 1.5 + phase))
              for phase, name in enumerate(('bow', 'port', 'starboard'))}
    bagio.write_bag(path, t, roll, 0.02 * np.cos(t), gauges, {'name': 'test'})
    return path


def make_model(path, channels):
    artifact.save(WindowLinear(len(channels)),
                  {'arch': 'window-linear', 'd': D, 'p': P, 'dt': DT, 'channels': channels}, path)
    return path


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp('data')
    return {'bag': make_bag(base / 'voyage', 12.0),
            'model': make_model(base / 'full.pt', list(CHANNELS)),
            'roll_model': make_model(base / 'roll.pt', ['roll']), 'dir': base}


@pytest.fixture
def probe():
    """Spin a node in this process (in a thread, in this test's domain) that collects answers."""
    with spinning_node('test_probe') as node:
        yield node


def collect(node, msg_type, topic):
    received = []
    node.create_subscription(msg_type, topic, received.append, 100)
    return received


def start_node(install, *ros_args):
    return subprocess.Popen(
        [str(install['lib'] / 'node'), '--ros-args', *ros_args], env=install['env'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(condition, process=None):
    end = time.monotonic() + TIMEOUT
    while not condition():
        if process is not None and process.poll() is not None:
            raise AssertionError(f'node exited {process.returncode}: {process.communicate()}')
        assert time.monotonic() < end, 'timed out'
        time.sleep(0.05)


def replay(install, *args):
    result = subprocess.run(
        [str(install['lib'] / 'replay'), *map(str, args), '--wait-for-subscribers', '30'],
        env=install['env'], capture_output=True, text=True, timeout=TIMEOUT)
    assert result.returncode == 0, result.stderr
    return result


def stop(process, sig=signal.SIGINT):
    process.send_signal(sig)
    out, err = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 0, err
    return err


def tick_of(trajectory):
    return round((trajectory.header.stamp.sec + trajectory.header.stamp.nanosec * 1e-9) / DT)


def test_live_forecasts_equal_the_offline_model_on_the_same_windows(
        colcon_install, data, probe):
    trajectories = collect(probe, JointTrajectory, '/roll_forecast/trajectory')
    # A drop of 0.1 s of samples is a gap the node never forecasts across (issue 6).
    node = start_node(colcon_install, '-p', f"model_path:={data['model']}",
                      '-p', 'use_sim_time:=true', '-p', 'diagnostics_period:=0.5',
                      *reliable('/imu', '/wave_height/bow', '/wave_height/port',
                                '/wave_height/starboard'))
    diagnostics = collect(probe, DiagnosticArray, '/diagnostics')
    wait_for(lambda: probe.count_publishers('/roll_forecast/trajectory') > 0
             and matched(probe, '/roll_forecast/trajectory', '/diagnostics'), node)
    record = data['dir'] / 'live'
    module, meta = artifact.load(data['model'])
    offline = scoring.offline_forecasts(module, meta, data['bag'])
    replay(colcon_install, data['bag'], '--clock', '--rate', '2', '--record', record,
           '--linger', '2')
    wait_for(lambda: len(trajectories) >= 0.98 * len(offline), node)
    stop(node)

    live = {tick_of(t): np.array([point.positions[0] for point in t.points])
            for t in trajectories}
    eligible = sorted(offline)
    assert len(set(live) & set(eligible)) >= 0.98 * len(eligible)
    assert set(live) <= set(eligible)
    for tick, forecast in live.items():
        np.testing.assert_allclose(forecast, offline[tick], atol=1e-5, rtol=0)
    assert trajectories[0].joint_names == ['roll']
    assert trajectories[0].points[-1].time_from_start.nanosec == round(P * DT * 1e9) % 10**9

    score = scoring.score_live(record, data['bag'], data['model'])
    assert score['fraction_forecast'] >= 0.98
    assert score['max_abs_diff_rad'] <= 1e-5
    np.testing.assert_allclose(score['live']['rmse_deg_per_step'],
                               score['offline_on_live_ticks']['rmse_deg_per_step'], atol=1e-4)
    offline_score = scoring.score_bag_offline(data['model'], data['bag'])
    assert offline_score['rmse_deg_per_step'] == score['offline']['rmse_deg_per_step']
    np.testing.assert_allclose(score['live']['rmse_deg_mean'], offline_score['rmse_deg_mean'],
                               rtol=0.02)
    assert score['latency_ms_median'] > 0

    # use_sim_time: the node's clock followed the bag's /clock, not the wall clock.
    bag_start = bagio.STAMP_ORIGIN
    stamps = [m.header.stamp.sec for m in diagnostics if m.header.stamp.sec > 0]
    assert stamps and all(bag_start <= s <= bag_start + 12 for s in stamps)
    model_status = next(s for s in diagnostics[-1].status if s.name.endswith('model'))
    values = {kv.key: kv.value for kv in model_status.values}
    assert (values['arch'], values['d'], values['p']) == ('window-linear', str(D), str(P))


def test_namespace_remap_params_file_and_a_roll_only_model(colcon_install, data, probe):
    overrides = data['dir'] / 'overrides.yaml'
    overrides.write_text(yaml.safe_dump({'/**/roll_forecaster': {'ros__parameters': {
        'model_path': str(data['roll_model']), 'forecast_topic': 'roll_ahead'}}}))
    arrays = collect(probe, Float64MultiArray, '/ship/roll_ahead')
    trajectories = collect(probe, JointTrajectory, '/ship/roll_ahead/trajectory')
    node = start_node(
        colcon_install, '-r', '__ns:=/ship', '-r', 'imu:=sensors/imu',
        '--params-file', str(REPO / 'config' / 'roll_forecaster.yaml'),
        '--params-file', str(overrides), *reliable('/ship/sensors/imu'))
    wait_for(lambda: probe.count_publishers('/ship/roll_ahead') > 0
             and matched(probe, '/ship/roll_ahead', '/ship/roll_ahead/trajectory'), node)
    wait_for(lambda: probe.count_subscribers('/ship/sensors/imu') == 1, node)
    assert probe.count_subscribers('/ship/wave_height/bow') == 0  # roll-only: no gauges
    module, meta = artifact.load(data['roll_model'])
    offline = scoring.offline_forecasts(module, meta, data['bag'])
    replay(colcon_install, data['bag'], '--rate', '4', '--topics', '/imu',
           '--remap', '/imu:=/ship/sensors/imu')
    wait_for(lambda: len(arrays) == len(trajectories) >= 0.98 * len(offline), node)
    stop(node, signal.SIGTERM)
    for trajectory in trajectories:
        live = [point.positions[0] for point in trajectory.points]
        np.testing.assert_allclose(live, offline[tick_of(trajectory)], atol=1e-5, rtol=0)
    dim = arrays[0].layout.dim[0]
    assert (dim.label, dim.size, dim.stride, len(arrays[0].data)) == ('horizon', P, P, P)


def test_parameters_are_validated_with_a_reason(colcon_install, data, probe):
    node = start_node(colcon_install, '-r', '__node:=checked',
                      '-p', f"model_path:={data['model']}")
    client = AsyncParameterClient(probe, 'checked')
    assert client.wait_for_services(timeout_sec=TIMEOUT)

    def set_parameter(name, value):
        future = client.set_parameters([Parameter(name, value=value)])
        wait_for(future.done, node)
        return future.result().results[0]

    assert set_parameter('max_input_staleness', 0.3).successful
    rejected = set_parameter('diagnostics_period', -1.0)
    assert not rejected.successful and 'diagnostics_period' in rejected.reason
    assert not set_parameter('model_path', '/elsewhere.pt').successful  # read-only
    stop(node)


@pytest.mark.parametrize('ros_args, reason', [
    (['-p', 'gauge_names:=[bow]'], "needs gauge(s) ['port', 'starboard']"),
    (['-p', 'max_input_staleness:=-1.0'], 'max_input_staleness'),
    (['-p', 'model_path:=/no/such/model.pt'], 'not a file'),
])
def test_unusable_configuration_exits_at_start_up_with_one_line(
        colcon_install, data, ros_args, reason):
    ros_args = ['-p', f"model_path:={data['model']}", *ros_args]  # a later -p wins
    result = subprocess.run([str(colcon_install['lib'] / 'node'), '--ros-args', *ros_args],
                            env=colcon_install['env'], capture_output=True, text=True,
                            timeout=TIMEOUT)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and reason in result.stderr


def _maps(pid):
    return pathlib.Path(f'/proc/{pid}/maps').read_text()


def test_the_node_process_holds_no_torch_and_an_older_file_says_it_needs_it(
        colcon_install, data, probe):
    """The file's ONNX graph runs without torch; a file without one loads through it, once said."""
    experts = f"expert_models:=['{data['model']}', '{data['roll_model']}']"
    node = start_node(colcon_install, '-p', experts)
    wait_for(lambda: probe.count_publishers('/roll_forecast/trajectory') > 0, node)
    maps = _maps(node.pid)
    assert 'libonnxruntime' in maps and 'libtorch' not in maps and '/torch/' not in maps
    assert 'through torch' not in stop(node)

    old = data['dir'] / 'old.pt'  # as written before files held their ONNX graph
    torch.jit.script(WindowLinear(len(CHANNELS))).save(str(old), _extra_files={
        'meta.json': json.dumps({'format': 'roll_forecaster/1', 'arch': 'window-linear',
                                 'd': D, 'p': P, 'dt': DT, 'channels': list(CHANNELS)})})
    node = start_node(colcon_install, '-p', f'model_path:={old}', '-p', 'forecast_topic:=old')
    wait_for(lambda: probe.count_publishers('/old/trajectory') > 0, node)
    assert 'libtorch' in _maps(node.pid)
    said = [line for line in stop(node).splitlines() if 'through torch' in line]
    assert len(said) == 1 and 'no ONNX graph in the file' in said[0]
