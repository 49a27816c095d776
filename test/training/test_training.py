"""The training protocol: splits without leakage, scaling, determinism, CV, the train CLI."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.data.dataset import save_series
from roll_forecaster.training import artifact, engine, recipe
from synthetic import oscillator_series
import torch

torch.set_num_threads(1)
QUICK = recipe.Protocol(max_epochs=3, patience=2)


def test_split_is_chronological_and_scaler_sees_the_training_part_only():
    series = oscillator_series(800)
    splits = recipe.make_splits([series], CHANNELS, 20, 20)
    # targets: fit < 512 <= validation < 640 <= test
    assert len(splits.fit.x) == 512 - 20 - 20 + 1
    assert len(splits.validation.x) == 128 - 20 + 1
    assert len(splits.test.x) == 160 - 20 + 1
    assert np.array_equal(splits.test.y[0], series.values[640:660, 0])
    assert np.array_equal(splits.test.x[0], series.values[620:640])
    spiked = oscillator_series(800)
    spiked.values[700:] *= 50.0  # a change in the test part must not move the scaler
    other = recipe.make_splits([spiked], CHANNELS, 20, 20)
    assert np.array_equal(other.scaler.input_min, splits.scaler.input_min)
    assert other.scaler.roll_range == splits.scaler.roll_range
    train_roll = series.values[:640, 0]
    assert splits.scaler.roll_min == train_roll.min()
    assert np.isclose(splits.scaler.roll(train_roll).max(), 1.0)


def test_channel_subset_and_several_series():
    series = [oscillator_series(400, seed=1), oscillator_series(600, seed=2)]
    splits = recipe.make_splits(series, ['wave_bow', 'wave_port'], 10, 10)
    assert splits.fit.x.shape[1:] == (10, 2)
    assert set(splits.test.group) == {0, 1}
    with pytest.raises(recipe.UserError, match='too short'):
        recipe.make_splits([oscillator_series(60)], CHANNELS, 20, 20)


def test_balanced_weights_equalise_the_series():
    small, large = oscillator_series(600, amplitude=0.02), oscillator_series(600, amplitude=0.3)
    splits = recipe.make_splits([small, large], CHANNELS, 20, 20,
                                recipe.Protocol(balance=True))
    plan = engine.plan_of(splits)  # the engine's weights, per series (segment)
    weights = np.array([s.fit_weight for s in plan.segments])[splits.fit.group]
    assert np.isclose(weights.mean(), 1.0)
    normalised = splits.scaler.roll(splits.fit.y)
    contribution = [np.sum(weights[splits.fit.group == g][:, None]
                           * (normalised[splits.fit.group == g]
                              - normalised[splits.fit.group == g].mean()) ** 2)
                    / np.sum(splits.fit.group == g) for g in (0, 1)]
    assert np.isclose(contribution[0], contribution[1], rtol=1e-6)


def test_training_is_deterministic_by_seed_and_restores_the_best_epoch():
    splits = recipe.make_splits([oscillator_series(500)], CHANNELS, 10, 10)
    first, history = engine.train('cnn', splits, seed=3, protocol=QUICK)
    again, _ = engine.train('cnn', splits, seed=3, protocol=QUICK)
    other, _ = engine.train('cnn', splits, seed=4, protocol=QUICK)
    x = torch.as_tensor(splits.test.x, dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(first(x), again(x))
        assert not torch.equal(first(x), other(x))
    assert history['validation_loss'][history['best_epoch']] == min(history['validation_loss'])
    scaler = splits.scaler
    with torch.no_grad():
        val = first.net(torch.as_tensor(scaler.inputs(splits.validation.x), dtype=torch.float32))
    loss = np.mean((val.numpy() - scaler.roll(splits.validation.y)) ** 2)
    assert np.isclose(loss, min(history['validation_loss']), rtol=1e-4)


def test_early_stopping_stops_after_patience():
    splits = recipe.make_splits([oscillator_series(400)], ['roll'], 10, 10)
    _, history = engine.train('lstm', splits, 0, recipe.Protocol(max_epochs=50, patience=1,
                                                                 learning_rate=0.5))
    assert history['epochs_run'] < 50


def test_rolling_origin_folds_grow_and_stay_inside_the_training_part():
    series = oscillator_series(1000)
    rounds = recipe.rolling_origin_folds([series], blocks=5, first=2)
    assert [len(r[0][0].time) for r in rounds] == [480, 640, 800]
    assert [r[1] for r in rounds] == [2 / 3, 3 / 4, 4 / 5]
    for truncated, fraction in rounds:
        splits = recipe.make_splits(truncated, CHANNELS, 20, 20,
                                    recipe.Protocol(train_fraction=fraction))
        assert len(splits.test.x) > 0


def run_tool(*args):
    return subprocess.run([sys.executable, '-m', *args], capture_output=True, text=True,
                          timeout=300, env=os.environ.copy())


def test_train_cli_writes_an_artifact_with_full_metadata(tmp_path):
    paths = []
    for heading, seed in (('150', 1), ('090', 2)):
        paths.append(tmp_path / f'bench_{heading}.npz')
        save_series(paths[-1], oscillator_series(500, seed=seed, heading=float(heading)))
    out = tmp_path / 'new' / 'model.pt'  # a folder that does not exist yet is made
    result = run_tool('roll_forecaster.train', '--data', *map(str, paths), '--arch',
                      'convlstmpnet_highway', '-d', '10', '-p', '10', '--balance', '--quick',
                      '--hyperparameters', '{"lstm_units": 16, "filters": [8, 16]}',
                      '--out', str(out), '--checkpoint', str(tmp_path / 'ckpt' / 'model.ckpt'))
    assert result.returncode == 0, result.stderr
    assert 'arx' in result.stdout and 'persistence' in result.stdout
    module, meta = artifact.load(out)
    for key in ('arch', 'hyperparameters', 'd', 'p', 'dt', 'channels', 'normalisation',
                'training', 'validation_rmse_deg_per_step', 'test_rmse_deg_per_step_by_heading'):
        assert key in meta
    assert meta['arch'] == 'convlstmpnet_highway' and meta['d'] == 10 and meta['p'] == 10
    assert meta['hyperparameters']['lstm_units'] == 16
    assert meta['hyperparameters']['filters'] == [8, 16] and meta['hyperparameters']['highway']
    assert sorted(meta['test_rmse_deg_per_step_by_heading']) == ['150', '90']
    assert len(meta['validation_rmse_deg_per_step']) == 10
    assert meta['training']['protocol']['balance'] is True
    assert meta['training']['highway_arx']['ridge'] in recipe.HIGHWAY_RIDGES
    assert 'highway ARX ridge chosen on validation: ' in result.stdout
    assert (tmp_path / 'ckpt' / 'model.ckpt').is_file()


def test_train_cli_reads_a_bag_with_some_gauges(tmp_path):
    from roll_forecaster.data import bagio
    series = oscillator_series(600)
    rng = np.random.default_rng(0)
    imu_t = np.cumsum(rng.uniform(0.008, 0.012, 5400))  # uneven IMU sampling around 100 Hz
    roll = np.interp(imu_t, series.time, series.values[:, 0])
    gauge_t = np.arange(0.0, imu_t[-1], 0.05)
    bow = np.interp(gauge_t, series.time, series.values[:, 1])
    bag = tmp_path / 'voyage'
    bagio.write_bag(bag, imu_t, roll, None, {'bow': (gauge_t, bow)}, {'source': 'test'})
    out = tmp_path / 'bag_model.pt'
    result = run_tool('roll_forecaster.train', '--bag', str(bag), '--channels', 'roll,wave_bow',
                      '--dt', '0.1', '-d', '10', '-p', '10', '--arch', 'cnn', '--quick',
                      '--out', str(out))
    assert result.returncode == 0, result.stderr
    _, meta = artifact.load(out)
    assert meta['channels'] == ['roll', 'wave_bow'] and meta['dt'] == 0.1
    assert json.dumps(meta['training']['data']).count('voyage') == 1


@pytest.mark.parametrize('args,message', [
    (['--data', 'missing.npz', '--out', 'x.pt'], 'missing.npz'),
    (['--data', 'x.npz', '--channels', 'pitch', '--out', 'x.pt'], 'pitch'),
    (['--out', 'x.pt'], '--data'),
    (['--data', 'x.npz', '--hyperparameters', '{"units": 8}', '--out', 'x.pt'],
     'bad --hyperparameters'),
    (['--data', 'x.npz', '--out', '/dev/null/x.pt'], 'cannot write /dev/null/x.pt'),
])
def test_train_cli_fails_with_one_line(args, message):
    result = run_tool('roll_forecaster.train', *args)
    assert result.returncode == 2
    assert message in result.stderr and 'Traceback' not in result.stderr


def test_long_runs_keep_every_kth_training_window_and_all_test_windows():
    series = oscillator_series(2000)
    full = recipe.make_splits([series], CHANNELS, 20, 20)
    capped = recipe.make_splits([series], CHANNELS, 20, 20,
                                recipe.Protocol(max_fit_windows=400))
    stride = -(-len(full.fit.x) // 400)
    assert len(capped.fit.x) <= 400
    assert np.array_equal(capped.fit.x, full.fit.x[::stride])
    assert np.array_equal(capped.test.y, full.test.y)
