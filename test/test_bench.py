"""The benchmark tool: its multiply-add count is right and it writes its report."""
import json

from roll_forecaster import bench
import torch


def test_macs_are_counted_from_the_layer_shapes():
    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = torch.nn.LSTM(4, 8, batch_first=True)
            self.conv = torch.nn.Conv1d(4, 6, 3)
            self.linear = torch.nn.Linear(10, 5)

        def forward(self, x):
            self.lstm(x)
            self.conv(x.transpose(1, 2))
            return self.linear(torch.zeros(1, 10))

    lstm = 10 * 4 * 8 * (4 + 8)
    conv = (10 - 2) * 6 * 4 * 3
    assert bench.count_macs(Net(), torch.zeros(1, 10, 4)) == lstm + conv + 10 * 5


def test_model_benchmark_writes_markdown_and_json(tmp_path):
    assert bench.main(['model', '--calls', '200', '--out', str(tmp_path)]) == 0
    results = json.loads((tmp_path / 'benchmarks.json').read_text())
    assert set(results['model']['archs']) == {'convlstmpnet', 'lstm', 'cnn'}
    for entry in results['model']['archs'].values():
        assert entry['torchscript']['n'] == 200 and entry['floor_us'] > 0
    runs = results['experts']['runs']
    assert len(runs) == 3 and all(r['after_0.1s_idle']['n'] == 10 for r in runs.values())
    text = (tmp_path / 'benchmarks.md').read_text()
    assert 'p50 ≤ 150 µs' in text and 'GFLOP/s' in text
    assert '4 experts, one session each (before)' in text and 'in one ONNX Runtime session' in text


def test_bad_arguments_give_one_line(capsys):
    assert bench.main(['model', '--calls', '5']) == 2
    assert capsys.readouterr().err.count('\n') == 1


def test_node_benchmark_runs_every_variant_against_the_installed_node(colcon_install, tmp_path):
    assert bench.main(['node', '--node-seconds', '5', '--install',
                       str(colcon_install['install']), '--out', str(tmp_path)]) == 0
    results = json.loads((tmp_path / 'benchmarks.json').read_text())
    for key in ('node_100hz', 'node_1000hz', 'node_100hz_all_outputs',
                'node_100hz_rclpy_executor'):
        run = results[key]
        assert run['exit_code'] == 0 and run['latency_ms']['n'] > 10, (key, run)
        assert run['eligible_ticks'] > 10 and 0 < run['cpu_percent_of_one_core'] < 100
    assert results['node_100hz_rclpy_executor']['node_args'] == ['--executor', 'rclpy']
    assert set(results['floor']) == {'rclpy', 'lean'}
    assert all(f['exit_code'] == 0 for f in results['floor'].values())
    text = (tmp_path / 'benchmarks.md').read_text()
    assert 'floor: no-op rclpy node' in text and 'all three outputs subscribed' in text
