"""evaluate: the studies in quick mode end to end, and scoring a bag with a model."""
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.data import bagio
from roll_forecaster.data.dataset import save_series
from roll_forecaster.evaluation import report
from roll_forecaster.training import artifact, engine, recipe
from synthetic import oscillator_series
import torch

torch.set_num_threads(1)
HEADINGS = ('150', '120', '090')


def run_tool(*args):
    return subprocess.run([sys.executable, '-m', 'roll_forecaster.evaluate', *args],
                          capture_output=True, text=True, timeout=600, env=os.environ.copy())


@pytest.fixture(scope='module')
def study_run(tmp_path_factory):
    root = tmp_path_factory.mktemp('studies')
    (root / 'paper').mkdir()
    (root / 'bench').mkdir()
    for k, heading in enumerate(HEADINGS):
        amplitude = 0.05 * (k + 1)
        save_series(root / 'paper' / f'paper_{heading}.npz',
                    oscillator_series(300, seed=k, heading=float(heading), amplitude=amplitude))
        save_series(root / 'bench' / f'bench_{heading}.npz',
                    oscillator_series(400, seed=10 + k, heading=float(heading),
                                      amplitude=amplitude))
        save_series(root / 'bench' / f'bench_fresh_{heading}.npz',
                    oscillator_series(200, seed=20 + k, heading=float(heading),
                                      amplitude=amplitude))
    result = run_tool('studies', '--quick', '--paper-dir', str(root / 'paper'),
                      '--benchmark-dir', str(root / 'bench'), '--out-dir', str(root / 'docs'),
                      '--models-dir', str(root / 'models'),
                      '--intervals-dir', str(root / 'intervals'))  # none: not the checkout's
    return root, result


def test_quick_studies_write_tables_figures_json_and_models(study_run):
    root, result = study_run
    assert result.returncode == 0, result.stderr
    assert 'benchmark #3 (90°) 20-step mean RMSE deg: CNN' in result.stdout
    results = json.loads((root / 'docs' / 'results.json').read_text())
    assert set(results['table4']) == {'convlstmpnet', 'lstm', 'cnn'}
    for name in ('paper', 'benchmark'):
        for heading in HEADINGS:
            row = results['study2'][name][heading]
            assert set(row) == {'cnn', 'lstm', 'convlstmpnet', 'convlstmpnet_highway', 'arx',
                                'persistence'}
            assert len(row['convlstmpnet']['per_step_mean']) == 20
            assert set(results['study1'][name][heading]) == {'10', '20'}
            assert set(results['study1'][name][heading]['10']) == {'roll', 'waves', 'roll+waves'}
    figures = sorted(p.name for p in (root / 'docs' / 'figures').glob('res_*.png'))
    assert len(figures) == 11 and 'res_fig16_benchmark.png' in figures
    text = (root / 'docs' / 'results.md').read_text()
    for needle in ('Table 4', 'Table 5 (paper data)', 'Table 6 (benchmark data)', 'ARX',
                   'persistence', 'STAR-CCM+', 'Closing note', 'Wall time'):
        assert needle in text
    module, meta = artifact.load(root / 'models' / 'convlstmpnet_d20_p20.pt')
    assert sorted(meta['test_rmse_deg_per_step_by_heading']) == sorted(HEADINGS)
    assert sorted(meta['fresh_rmse_deg_per_step_by_heading']) == sorted(HEADINGS)
    assert artifact.load(root / 'models' / 'convlstmpnet_d10_p10.pt')[1]['p'] == 10
    for heading in HEADINGS:
        _, meta = artifact.load(root / 'models' / f'convlstmpnet_d20_p20_h{heading}.pt')
        assert meta['heading_deg'] == float(heading)
        assert list(meta['test_rmse_deg_per_step_by_heading']) == [heading]
    assert 'model_for_heading' in text


def test_report_rewrites_the_same_markdown_from_the_json(study_run, tmp_path):
    root, _ = study_run
    result = run_tool('report', '--results', str(root / 'docs' / 'results.json'), '--out',
                      str(tmp_path / 'again.md'))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / 'again.md').read_text() == (root / 'docs' / 'results.md').read_text()


def test_report_before_after_counts_the_papers_claims_on_both_runs(study_run, tmp_path):
    """A data change (issue 32): results.md gets the before/after tables and the claims."""
    from roll_forecaster.evaluation import study_change
    root, _ = study_run
    after = json.loads((root / 'docs' / 'results.json').read_text())
    before = json.loads(json.dumps(after))
    for heading in HEADINGS:  # an earlier run in which the LSTM won every heading
        row = before['study2']['benchmark'][heading]
        row['lstm']['mean'] = min(row['cnn']['mean'], row['convlstmpnet']['mean']) / 2
        row['lstm']['std'] = 0.0
    (tmp_path / 'before.json').write_text(json.dumps(before))
    (tmp_path / 'results.json').write_text(json.dumps(after))
    result = run_tool('report', '--results', str(tmp_path / 'results.json'), '--out',
                      str(tmp_path / 'results.md'), '--before', str(tmp_path / 'before.json'),
                      '--before-label', 'the old sea')
    assert result.returncode == 0, result.stderr
    text = (tmp_path / 'results.md').read_text()
    assert '## Before and after: the old sea' in text
    assert 'Table 6 (benchmark data), roll + waves, p = 20: before → after' in text
    kept = json.loads((tmp_path / 'results.json').read_text())
    assert kept['before']['label'] == 'the old sea' and 'before' not in kept['before']['results']
    counted = {c[0]: c[1:] for c in study_change.claims(after, 'benchmark')}
    best = counted['ConvLSTMPNet is the best of CNN / LSTM / ConvLSTMPNet']
    assert f'| ConvLSTMPNet is the best of CNN / LSTM / ConvLSTMPNet | 0 of 3 | ' \
        f'{best[0]} of 3 | 2 of 2 |' in text
    # rewriting from the kept json gives the same page without --before
    result = run_tool('report', '--results', str(tmp_path / 'results.json'), '--out',
                      str(tmp_path / 'again.md'))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / 'again.md').read_text() == text


def test_evaluate_bag_scores_every_window(tmp_path):
    series = oscillator_series(400)
    splits = recipe.make_splits([series], CHANNELS, 10, 10, recipe.Protocol(max_epochs=1))
    module, _ = engine.train('cnn', splits, 0, recipe.Protocol(max_epochs=1))
    meta = recipe.model_meta('cnn', {}, splits, 0.1, {'data': ['synthetic']})
    artifact.save(module, meta, tmp_path / 'm.pt')
    imu_t = np.arange(0.0, 39.9, 0.01)
    gauge_t = np.arange(0.0, 39.9, 0.05)
    gauges = {name: (gauge_t, np.interp(gauge_t, series.time, series.values[:, k + 1]))
              for k, name in enumerate(('bow', 'port', 'starboard'))}
    bagio.write_bag(tmp_path / 'bag', imu_t, np.interp(imu_t, series.time, series.values[:, 0]),
                    None, gauges, {'source': 'test'})
    result = run_tool('bag', str(tmp_path / 'bag'), '--model', str(tmp_path / 'm.pt'))
    assert result.returncode == 0, result.stderr
    line = [s for s in result.stdout.splitlines() if 'RMSE deg per step' in s][0]
    assert len(line.split(':', 1)[1].split('(')[0].split()) == 10


def test_evaluate_fails_with_one_line_on_missing_data(tmp_path):
    result = run_tool('studies', '--quick', '--paper-dir', str(tmp_path))
    assert result.returncode == 2 and 'paper_150.npz' in result.stderr
    assert 'Traceback' not in result.stderr


def test_paper_numbers_are_the_published_ones():
    assert report.PAPER_TABLE6['120']['convlstmpnet'] == 3.22126
    assert report.PAPER_TABLE5['090']['20']['roll+waves'] == 1.46759


def test_evaluate_bag_scores_through_the_node_runtime_without_torch():
    # score_bag_offline runs the file's ONNX graph as the node does: no torch in the process.
    model, bag = 'models/convlstmpnet_d10_p10.pt', 'bags/paper_150'
    code = ('import json, sys\nfrom roll_forecaster.evaluation import scoring\n'
            f'r = scoring.score_bag_offline({model!r}, {bag!r})\n'
            "print(json.dumps([r['rmse_deg_per_step'], 'torch' in sys.modules]))")
    root = pathlib.Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=300, cwd=root, env=dict(os.environ, PYTHONPATH=str(root)))
    assert done.returncode == 0, done.stderr
    rmse, torch_loaded = json.loads(done.stdout.splitlines()[-1])
    assert not torch_loaded
    # The node's numbers: the stored graph's forecasts, run here in this process, to the parity
    # bound; the TorchScript module (the old path) within what save accepted for the graph's
    # 8-bit dense layers (artifact.COMPACT_TOLERANCE_RAD), its RMSE within 1 %.
    from roll_forecaster.forecast import runtime
    from roll_forecaster.evaluation import scoring
    module, meta = artifact.load(root / model)
    through_torch = scoring.offline_forecasts(module, meta, root / bag)
    through_onnx = scoring.offline_forecasts(runtime.load(root / model).runner, meta, root / bag)
    assert through_torch.keys() == through_onnx.keys()
    assert max(np.max(np.abs(through_torch[k] - through_onnx[k]))
               for k in through_torch) <= artifact.COMPACT_TOLERANCE_RAD
    truth = scoring.roll_on_grid(root / bag, meta['dt'])
    onnx = np.degrees(scoring.per_step_rmse(through_onnx, truth, meta['p'])[0])
    np.testing.assert_allclose(rmse, onnx, atol=np.degrees(runtime.PARITY_RAD))
    old = np.degrees(scoring.per_step_rmse(through_torch, truth, meta['p'])[0])
    np.testing.assert_allclose(rmse, old, rtol=0.01)
