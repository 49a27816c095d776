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
    text = (tmp_path / 'benchmarks.md').read_text()
    assert 'p50 ≤ 150 µs' in text and 'GFLOP/s' in text


def test_bad_arguments_give_one_line(capsys):
    assert bench.main(['model', '--calls', '5']) == 2
    assert capsys.readouterr().err.count('\n') == 1
