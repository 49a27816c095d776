"""The model file's 8-bit dense layers: what is compacted, live = offline, old files, fusion."""
import json
import pathlib
import zipfile

from conftest import PARITY_RAD
import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.evaluation import scoring
from roll_forecaster.forecast import model_file, runtime
from roll_forecaster.forecast.experts import ExpertSet, load_experts
from roll_forecaster.training import artifact, models
import torch

REPO = pathlib.Path(__file__).resolve().parents[2]
META = {'arch': 'convlstmpnet', 'd': 20, 'p': 20, 'dt': 0.1, 'channels': list(CHANNELS)}


def _net(seed, dense=(100, 50)):
    torch.manual_seed(seed)
    net = models.make_model('convlstmpnet', len(CHANNELS), 20, 20, dense=list(dense)).eval()
    return models.ScaledForecaster(net, [0.0] * 4, [1.0] * 4, 0.0, 1.0)


def _gemm_ops(graph):
    model = model_file.onnx_proto().ModelProto.FromString(graph)
    return sorted(node.op_type for node in model.graph.node
                  if node.op_type in ('Gemm', 'MatMulNBits'))


@pytest.fixture(scope='module')
def files(tmp_path_factory):
    base = tmp_path_factory.mktemp('compact')
    paths = {'compact': base / 'compact.pt', 'plain': base / 'plain.pt',
             'other': base / 'other.pt'}
    artifact.save(_net(0), META, paths['compact'])
    artifact.save(_net(0), META, paths['plain'], compact=False)
    artifact.save(_net(1), META, paths['other'])
    return {name: str(path) for name, path in paths.items()}


def test_only_the_large_dense_layer_is_stored_in_8_bits(files):
    _, graph, _ = model_file.read(files['plain'])
    small, layers = model_file.compact_graph(graph)
    assert layers == 1  # 2304 x 100; the 100 x 50 and 50 x 20 layers stay float32
    assert _gemm_ops(graph) == ['Gemm'] * 3
    assert _gemm_ops(small) == ['Gemm'] * 2 + ['MatMulNBits']
    _, stored, probes = model_file.read(files['compact'])  # what save stores: the same graph
    windows = np.float32(probes['windows'])
    np.testing.assert_array_equal(runtime.OnnxRuntimeRunner(stored).batch(windows),
                                  runtime.OnnxRuntimeRunner(small).batch(windows))
    assert model_file.compact_graph(graph, min_weights=10 ** 9) == (graph, 0)


def test_a_forecast_is_the_same_in_any_batch(files):
    # live = offline: the node runs one window, evaluate a batch of 1024 of them.
    runner = runtime.load(files['compact']).runner
    windows = np.random.default_rng(2).normal(0, 0.2, (64, 20, 4)).astype(np.float32)
    one_by_one = np.stack([runner(windows[i:i + 1]) for i in range(len(windows))])
    np.testing.assert_allclose(runner.batch(windows), one_by_one, rtol=0, atol=PARITY_RAD)


def test_the_8_bit_graph_stays_near_torchscript_or_is_not_stored(files, tmp_path, monkeypatch):
    module, meta = artifact.load(files['compact'])
    window = np.random.default_rng(6).normal(0, 0.1, (1, 20, 4)).astype(np.float32)
    with torch.no_grad():
        expected = module(torch.from_numpy(window))[0].numpy()
    got = runtime.load(files['compact']).runner(window)
    assert 0 < np.max(np.abs(got - expected)) <= artifact.COMPACT_TOLERANCE_RAD
    monkeypatch.setattr(artifact, 'COMPACT_TOLERANCE_RAD', 0.0)
    artifact.resave(module, meta, tmp_path / 'strict.pt')
    _, graph, probes = model_file.read(tmp_path / 'strict.pt')
    assert _gemm_ops(graph) == ['Gemm'] * 3 and 'torchscript_outputs' not in probes


def test_a_file_stored_before_8_bit_layers_keeps_its_float32_graph(files, tmp_path):
    # An older file (the plain export and TorchScript's outputs) loads as it did.
    model = runtime.load(files['plain'])
    assert 'stored TorchScript outputs' in model.note and model.warning is None
    assert _gemm_ops(model.runner.graph) == ['Gemm'] * 3


def test_one_session_takes_8_bit_and_float32_graphs_together(files):
    experts, channels, d = load_experts([files['compact'], files['plain'], files['other']],
                                        'auto')
    expert_set = ExpertSet(experts, (1, d, len(channels)))
    assert expert_set.fused_index == [0, 1, 2], expert_set.note
    out = np.zeros((3, 20))
    rng = np.random.default_rng(7)
    for _ in range(4):
        window = rng.normal(0, 0.3, (1, d, len(channels))).astype(np.float32)
        expert_set(window, out)
        for i, expert in enumerate(experts):  # one session or its own: another call
            np.testing.assert_allclose(out[i], expert(window), rtol=0, atol=PARITY_RAD)


def test_the_probes_check_the_stored_graph_not_a_re_export(files, tmp_path):
    # Probe outputs of another graph (here TorchScript's) do not pass the 8-bit graph.
    swapped = tmp_path / 'swapped.pt'
    with zipfile.ZipFile(files['compact']) as source, zipfile.ZipFile(swapped, 'w') as target:
        for info in source.infolist():
            data = source.read(info)
            if info.filename.endswith('/extra/probes.json'):
                probes = json.loads(data)
                probes['outputs'] = probes.pop('torchscript_outputs')
                data = json.dumps(probes)
            target.writestr(info, data)
    with pytest.raises(RuntimeError, match='differs from its stored outputs'):
        runtime.load(swapped, 'onnxruntime')


def test_the_shipped_models_hold_8_bit_layers_within_1_percent_rmse():
    # The all-heading and the 90 deg expert: evaluate bag scores their stored graph; the
    # plain float32 export of the same TorchScript scores within 1 % of it.
    bag = REPO / 'bags' / 'paper_090'
    for name in ('convlstmpnet_d20_p20.pt', 'convlstmpnet_d20_p20_h090.pt'):
        path = REPO / 'models' / name
        meta, graph, probes = model_file.read(path)
        assert 'MatMulNBits' in _gemm_ops(graph) and 'torchscript_outputs' in probes
        module, _ = artifact.load(path)
        plain = runtime.OnnxRuntimeRunner(artifact.export_onnx(module, meta))
        truth = scoring.roll_on_grid(bag, meta['dt'])
        stored = scoring.score_bag_offline(path, bag)['rmse_deg_mean']
        before = np.degrees(scoring.per_step_rmse(
            scoring.offline_forecasts(plain, meta, bag), truth, meta['p'])[0]).mean()
        assert abs(stored / before - 1) < 0.01
