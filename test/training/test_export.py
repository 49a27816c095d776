"""TorchScript artifacts: eager/scripted parity, export and re-export, refusal of bad files."""
import json
import os
import pathlib
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.cli import UserError
from roll_forecaster.training import artifact, engine, recipe
from roll_forecaster.training.artifact import (load_checkpoint, model_for_heading,
                                               PER_HEADING_MODELS, save_checkpoint)
from roll_forecaster.training.models import ARCHS
from synthetic import oscillator_series
import torch

torch.set_num_threads(1)
REPO = pathlib.Path(__file__).resolve().parents[2]
QUICK = recipe.Protocol(max_epochs=2, patience=1)


@pytest.fixture(scope='module')
def splits():
    return recipe.make_splits([oscillator_series(500)], CHANNELS, 20, 20)


def write_model(splits, arch, path):
    module, _ = engine.train(arch, splits, 0, QUICK)
    meta = recipe.model_meta(arch, {}, splits, 0.1, {'data': ['synthetic'], 'seed': 0})
    return module, artifact.save(module, meta, path)


@pytest.mark.parametrize('arch', sorted(ARCHS))
def test_scripted_artifact_matches_the_eager_model(splits, arch, tmp_path):
    eager, _ = write_model(splits, arch, tmp_path / 'm.pt')
    scripted, meta = artifact.load(tmp_path / 'm.pt')
    real = splits.test.x[:64].astype(np.float32)
    scale = splits.scaler
    random = (scale.input_min + scale.input_range
              * np.random.default_rng(0).uniform(size=(64, 20, 4))).astype(np.float32)
    for windows in (real[:1], real, random[:1], random):
        x = torch.from_numpy(windows)
        with torch.no_grad():
            expected, actual = eager(x), scripted(x)
        assert actual.shape == (len(windows), meta['p'])
        assert torch.max(torch.abs(expected - actual)) <= 1e-6


def test_export_cli_from_checkpoint_and_reexport(splits, tmp_path):
    module, meta = write_model(splits, 'convlstmpnet', tmp_path / 'first.pt')
    save_checkpoint(module, meta, tmp_path / 'm.ckpt')
    rebuilt, _ = load_checkpoint(tmp_path / 'm.ckpt')
    x = torch.from_numpy(splits.test.x[:8].astype(np.float32))
    with torch.no_grad():
        assert torch.equal(rebuilt(x), module(x))
    env = os.environ.copy()
    result = subprocess.run([sys.executable, '-m', 'roll_forecaster.export',
                             str(tmp_path / 'm.ckpt'), '--out', str(tmp_path / 'exported.pt')],
                            capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    result = subprocess.run([sys.executable, '-m', 'roll_forecaster.export', '--model',
                             str(tmp_path / 'exported.pt'), '--out', str(tmp_path / 'again.pt')],
                            capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    for name in ('exported.pt', 'again.pt'):
        scripted, meta = artifact.load(tmp_path / name)
        assert meta['normalisation'] == json.loads(json.dumps(splits.scaler.as_meta(CHANNELS)))
        with torch.no_grad():
            assert torch.max(torch.abs(scripted(x) - module(x))) <= 1e-6
    result = subprocess.run([sys.executable, '-m', 'roll_forecaster.export',
                             str(tmp_path / 'exported.pt'), '--out', str(tmp_path / 'x.pt')],
                            capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 2 and 'not a roll_forecaster checkpoint' in result.stderr


def rewrite_meta(source, target, change):
    """Copy a TorchScript zip, replacing its meta.json by change(meta) (None drops it)."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, 'w') as new:
        for item in old.infolist():
            data = old.read(item)
            if item.filename.endswith('extra/meta.json'):
                meta = change(json.loads(data))
                if meta is None:
                    continue
                data = json.dumps(meta).encode()
            new.writestr(item, data)


@pytest.mark.parametrize('change,message', [
    (lambda meta: None, 'has no meta.json'),
    (lambda meta: {k: v for k, v in meta.items() if k != 'p'}, "lacks ['p']"),
    (lambda meta: dict(meta, d=7), 'does not accept'),
    (lambda meta: dict(meta, p=3), 'is not [1, p=3]'),
    (lambda meta: dict(meta, channels=['roll', 'pitch']), 'not a subset'),
])
def test_missing_or_inconsistent_metadata_is_refused_clearly(splits, tmp_path, change, message):
    write_model(splits, 'cnn', tmp_path / 'good.pt')
    rewrite_meta(tmp_path / 'good.pt', tmp_path / 'bad.pt', change)
    with pytest.raises(artifact.ArtifactError, match=message.replace('[', r'\[')):
        artifact.load(tmp_path / 'bad.pt')


def test_heading_selector_picks_the_nearest_trained_heading():
    assert model_for_heading(180) == 'convlstmpnet_d20_p20_h150.pt'
    assert model_for_heading(134) == 'convlstmpnet_d20_p20_h120.pt'
    assert model_for_heading(0) == 'convlstmpnet_d20_p20_h090.pt'
    with pytest.raises(UserError, match='outside 0-180'):
        model_for_heading(270)


def test_shipped_models_load_with_their_metadata():
    for heading, name in PER_HEADING_MODELS.items():
        _, meta = artifact.load(REPO / 'models' / name)
        assert meta['heading_deg'] == heading and meta['d'] == meta['p'] == 20
    for name, p in (('convlstmpnet_d20_p20.pt', 20), ('convlstmpnet_d10_p10.pt', 10)):
        module, meta = artifact.load(REPO / 'models' / name)
        assert meta['d'] == meta['p'] == p and meta['channels'] == list(CHANNELS)
        assert meta['arch'].startswith('convlstmpnet')
        assert sorted(meta['test_rmse_deg_per_step_by_heading']) == ['090', '120', '150']
        assert all(len(v) == p for v in meta['test_rmse_deg_per_step_by_heading'].values())
        assert len(meta['validation_rmse_deg_per_step']) == p
        with torch.no_grad():
            assert module(torch.zeros(64, p, 4)).shape == (64, p)
