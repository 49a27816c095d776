"""The benchmark tool: its multiply-add count is right and it writes its report."""
import json

from roll_forecaster import bench
from roll_forecaster.data.dataset import save_series
from roll_forecaster.evaluation import bench_report, benchmarks
from synthetic import oscillator_series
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
    assert benchmarks.count_macs(Net(), torch.zeros(1, 10, 4)) == lstm + conv + 10 * 5


def test_model_benchmark_writes_markdown_and_json(tmp_path):
    assert bench.main(['model', '--calls', '200', '--out', str(tmp_path)]) == 0
    results = json.loads((tmp_path / 'benchmarks.json').read_text())
    assert set(results['model']['archs']) == {'convlstmpnet', 'lstm', 'cnn'}
    for entry in results['model']['archs'].values():
        assert entry['torchscript']['n'] == 200 and entry['floor_us'] > 0
    runs = results['experts']['runs']
    # The shipped files hold 8-bit dense layers: their plain float32 export runs beside them.
    assert len(runs) == 5 and all(r['after_0.1s_idle']['n'] == 10 for r in runs.values())
    text = (tmp_path / 'benchmarks.md').read_text()
    assert 'p50 ≤ 150 µs' in text and 'GFLOP/s' in text
    assert '4 experts, one session each (before)' in text and 'in one ONNX Runtime session' in text
    assert '4 experts, one session, float32 dense layers (the plain export, before)' in text
    assert 'rmse' not in results['experts']  # the experts part alone scores the bags


def test_experts_part_times_both_graphs_and_scores_each_expert_on_the_bags(tmp_path):
    assert bench.main(['experts', '--calls', '100', '--out', str(tmp_path)]) == 0
    results = json.loads((tmp_path / 'benchmarks.json').read_text())
    assert 'model' not in results and len(results['experts']['runs']) == 5
    rows = results['experts']['rmse']
    assert len(rows) == 12 and all(abs(r['change']) < 0.01 for r in rows)
    assert 'Largest change' in (tmp_path / 'benchmarks.md').read_text()


def test_bad_arguments_give_one_line(capsys):
    assert bench.main(['model', '--calls', '5']) == 2
    assert capsys.readouterr().err.count('\n') == 1


def test_node_benchmark_runs_every_variant_against_the_installed_node(colcon_install, tmp_path):
    assert bench.main(['node', '--node-seconds', '5', '--node-rounds', '2', '--user-seconds', '5',
                       '--install', str(colcon_install['install']), '--out', str(tmp_path)]) == 0
    results = json.loads((tmp_path / 'benchmarks.json').read_text())
    for key in ('node_100hz', 'node_1000hz', 'node_100hz_all_outputs',
                'node_100hz_rclpy_executor'):
        run = results[key]
        assert run['exit_code'] == 0 and run['latency_ms']['n'] > 10, (key, run)
        assert run['eligible_ticks'] > 10 and 0 < run['cpu_percent_of_one_core'] < 100
        assert run['ready_s'] > 0 and isinstance(run['libtorch_mapped'], bool)
    assert results['node_100hz_rclpy_executor']['node_args'] == ['--executor', 'rclpy']
    assert set(results['floor']) == {'rclpy', 'lean'}
    assert all(f['exit_code'] == 0 and f['ready_s'] > 0 and not f['libtorch_mapped']
               for f in results['floor'].values())  # the floors are no-op nodes without torch
    text = (tmp_path / 'benchmarks.md').read_text()
    assert 'floor: no-op rclpy node' in text and 'all three outputs subscribed' in text
    assert 'default CPU / lean floor' in text and 'ready s' in text
    for key in ('node_100hz', 'node_100hz_adaptive'):  # two runs each, pooled
        assert len(results[key]['rounds']) == 2 and 'latencies_ns' not in results[key]
        assert results[key]['latency_ms']['n'] > 20
    assert len(results['floor']['lean']['rounds']) == 2
    assert 'per run (2): default p99 / one model p99' in text
    user = results['user']['this']  # the installed entry points while replay plays the bag
    assert list(user) == ['floor_rclpy', 'default', 'rls_only']
    for run in user.values():
        assert run['exit_code'] == 0 and 0 < run['cpu_percent_of_one_core'] < 200, run
        assert run['threads'] > 1 and run['busiest_threads'] and run['seconds'] == 5
    assert user['default']['command'] == ['node', '--ros-args']
    assert '## The node as a user starts it' in text and 'naive rclpy floor' in text


def test_train_part_alternates_the_baseline_and_this_checkout(colcon_install, tmp_path):
    data = tmp_path / 'series.npz'
    save_series(data, oscillator_series(500))
    assert bench.main(['train', '--no-fleet', '--epochs', '2', '--train-repeats', '2', '--data',
                       str(data), '--baseline-install', str(colcon_install['install']),
                       '--baseline-label', 'the fixture install', '--out', str(tmp_path)]) == 0
    train = json.loads((tmp_path / 'benchmarks.json').read_text())['train']
    before = train['baseline']
    assert before['package'].startswith(str(colcon_install['install']))
    assert train['package'] == str(benchmarks.CHECKOUT)
    assert before['label'] == 'the fixture install'
    for side in (train, before):
        assert len(side['runs']) == 2 and side['epochs'] == 2 and side['train_windows'] > 100
        for run in side['runs']:
            assert run['windows_per_s'] == run['fit_windows'] * run['epochs'] / run['wall_s']
    assert train['ratio']['windows_per_s'] == train['windows_per_s'] / before['windows_per_s']
    assert train['ratio']['wall_s'] == train['wall_s'] / before['wall_s']
    text = (tmp_path / 'benchmarks.md').read_text()
    assert '| before: the fixture install (`' in text and '| this checkout / before |' in text


def test_train_section_shows_both_sides_and_the_ratio():
    side = {'epochs': 5, 'train_windows': 474, 'wall_s': 4.0, 'windows_per_s': 592.5,
            'runs': [{}, {}, {}]}
    results = {'train': dict(side, arch='convlstmpnet', data=['a.npz'], repeats=3,
                             command='python -m roll_forecaster.train --data a.npz',
                             baseline=dict(side, wall_s=5.0, windows_per_s=474.0, label='v0',
                                           install='/tmp/base/install'),
                             ratio={'windows_per_s': 1.25, 'wall_s': 0.8})}
    text = '\n'.join(bench_report.train_section(results))
    assert '5 epochs over 474 windows in 4.0 s = 592 windows/s' in text
    assert 'Median of 3 runs of `python -m roll_forecaster.train --data a.npz`' in text
    assert '| before: v0 (`/tmp/base/install`) | 5 x 474 | 5.00 | 474 |' in text
    assert '| this checkout | 5 x 474 | 4.00 | 592 |' in text
    assert '| this checkout / before | | 0.80 | 1.25 |' in text
    old = {'train': {'arch': 'convlstmpnet', 'data': ['a.npz'], 'epochs': 5,
                     'train_windows': 474, 'wall_s': 1.5, 'windows_per_s': 1564.0}}
    assert bench_report.train_section(old)[2].endswith('= 1564 windows/s (one thread).')


def _run(cpu, latencies_ms, ready=None):
    return {'cpu_percent_of_one_core': cpu, 'rss_mb_start': 100.0 + cpu, 'rss_mb_end': 101.0 + cpu,
            'ready_s': ready, 'libtorch_mapped': False, 'eligible_ticks': len(latencies_ms),
            'missed_ticks': 1, 'imu_rate_hz': 100.0, 'gauge_rate_hz': 20.0, 'duration_s': 30.0,
            'latencies_ns': [int(v * 1e6) for v in latencies_ms],
            **({'latency_ms': {'p99': max(latencies_ms)}} if latencies_ms else {})}


def test_runs_that_took_turns_are_pooled_and_each_ratio_is_shown():
    floor = bench_report.pool_runs([_run(6.0, []), _run(8.0, [])])
    one = bench_report.pool_runs([_run(7.0, [2.0] * 99 + [3.0], 0.8),
                                  _run(9.0, [2.0] * 99 + [5.0], 0.9)])
    default = bench_report.pool_runs([_run(8.4, [3.0] * 100, 1.1), _run(9.6, [3.0] * 100, 1.0)])
    assert 'latencies_ns' not in one and one['latency_ms']['n'] == 200
    assert one['cpu_percent_of_one_core'] == 8.0 and one['ready_s'] == 0.9
    assert one['missed_ticks'] == 2 and one['eligible_ticks'] == 200
    assert one['rss_mb_start'] == 107.0 and one['rss_mb_end'] == 110.0
    assert one['rounds'] == [{'cpu_percent_of_one_core': 7.0, 'p99_ms': 3.0},
                             {'cpu_percent_of_one_core': 9.0, 'p99_ms': 5.0}]
    table = '\n'.join(bench_report.lean_goals(
        {'node_100hz': one, 'node_100hz_adaptive': default, 'floor': {'lean': floor}}))
    assert '| default CPU / lean floor | 1.29 | ≤ 1.35 |' in table  # 9.0 / 7.0
    assert '| per run (2): default CPU / lean floor | 1.40, 1.20 |  |' in table
    assert '| per run (2): default p99 / one model p99 | 1.00, 0.60 |  |' in table
    alone = bench_report.pool_runs([_run(7.0, [2.0, 3.0])])
    assert 'latencies_ns' not in alone and 'rounds' not in alone


def test_the_report_says_which_earlier_runs_its_kept_sections_come_from(tmp_path):
    results = {'machine': 'x86_64', 'command': 'python -m roll_forecaster.bench node',
               'parts': ['node'], 'earlier_runs': [
                   {'command': 'python -m roll_forecaster.bench train', 'started': 'day 1',
                    'parts': ['train']}]}
    bench_report.write_report(results, tmp_path)
    assert ('This run measured node; the other sections were kept from earlier runs (newest '
            'first): train: `python -m roll_forecaster.bench train` (day 1).'
            in (tmp_path / 'benchmarks.md').read_text())
