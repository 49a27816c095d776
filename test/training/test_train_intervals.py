"""The interval calibration ``train`` writes: split conformal on its own validation slice."""
import json
import math

import numpy as np
import pytest
from roll_forecaster import CHANNELS, intervals
from roll_forecaster.data.dataset import load_series, save_series
from roll_forecaster.data.segments import segments_from_bag
from roll_forecaster.forecast import conformal
from roll_forecaster.forecast.experts import check_intervals
from roll_forecaster.training import artifact, distributed, engine, layout, recipe, sources
from roll_forecaster.training.calibration import calibrate, windows
from scipy import stats
from synthetic import calibration_series, oscillator_series
from test_fleet import run_train, TINY, write_ship_bag

D = P = 10


def direct_quantiles(residuals, scale, levels):
    """Compute the split-conformal quantile per step of |residual| / scale directly."""
    scores = np.abs(residuals) / scale[:, None]
    n = len(scores)
    return {level: np.sort(scores, axis=0)[math.ceil((n + 1) * level) - 1] for level in levels}


def check_against_the_validation_slice(module, meta, series):
    """Check that the stored calibration is the one computed here from the artifact."""
    calibration = meta['intervals']
    assert check_intervals(calibration, meta['p']) is None
    assert set(calibration['levels']) == {f'{level:g}' for level in conformal.DEFAULT_LEVELS}
    for q in calibration['levels'].values():
        assert len(q) == meta['p'] and all(math.isfinite(v) and v >= 0 for v in q)
    protocol = recipe.Protocol(**meta['training']['protocol'])
    splits = recipe.make_splits(series, meta['channels'], meta['d'], meta['p'], protocol)
    n = len(splits.validation.x)
    assert calibration['n_calibration_windows'] == calibration['validation_windows'] == n
    assert calibration['calibration_stride'] == 1
    assert calibration['calibration_data'] == [f'train validation slice ({n} windows)']
    assert calibration['small_calibration'] is False
    assert calibration['levels_at_largest_score'] == []
    residuals = splits.validation.y - recipe.predict(module, splits.validation.x)
    # The scale rule of intervals calibrate: Spearman rho of |residual| vs the window roll RMS.
    rms = np.sqrt(np.mean(splits.validation.x[:, :, 0] ** 2, axis=1))
    rho = stats.spearmanr(np.abs(residuals).mean(axis=1), rms).statistic
    assert np.isclose(calibration['spearman_abs_residual_vs_roll_rms'], rho, rtol=1e-9)
    assert calibration['scale'] == ('roll_rms' if rho > conformal.NORMALISE_ABOVE else 'none')
    assert calibration['scale'] == 'none'  # these series: the plain |y - forecast| scores
    assert calibration['scale_floor_rad'] == 0.0
    expected = direct_quantiles(residuals, np.ones(n), conformal.DEFAULT_LEVELS)
    for level in conformal.DEFAULT_LEVELS:
        np.testing.assert_allclose(calibration['levels'][f'{level:g}'], expected[level],
                                   rtol=1e-6, atol=1e-9)
        assert np.all(np.asarray(calibration['levels'][f'{level:g}']) > 0)


@pytest.fixture(scope='module')
def grid_model(tmp_path_factory):
    folder = tmp_path_factory.mktemp('grid_model')
    paths = []
    for heading, seed in (('150', 1), ('090', 2)):
        paths.append(folder / f'run_{heading}.npz')
        save_series(paths[-1], oscillator_series(500, seed=seed, heading=float(heading)))
    out = folder / 'model.pt'
    result = run_train(['--data', *paths, '-d', D, '-p', P, '--quick',
                        '--hyperparameters', json.dumps(TINY), '--out', out])
    assert result.returncode == 0, result.stderr[-3000:]
    assert 'intervals: split conformal on train validation slice (' in result.stdout
    return out, paths


def test_train_on_grid_arrays_stores_its_validation_calibration(grid_model):
    out, paths = grid_model
    module, meta = artifact.load(out)
    assert meta['training']['distributed']['engine'] == 'stream'  # the one engine
    check_against_the_validation_slice(module, meta, [load_series(p) for p in paths])
    assert meta['intervals']['calibrated_by'] == 'train'


def test_intervals_calibrate_still_replaces_the_train_calibration(grid_model, tmp_path):
    out, _ = grid_model
    copy = tmp_path / 'copy.pt'
    copy.write_bytes(out.read_bytes())
    data = [calibration_series(tmp_path / f'calib_{i}.npz', i, n=3000) for i in range(2)]
    assert intervals.main(['calibrate', str(copy), '--data', *data]) == 0
    module, meta = artifact.load(copy)
    calibration = meta['intervals']
    assert calibration['calibration_data'] == data and 'calibrated_by' not in calibration
    assert check_intervals(calibration, P) is None
    x, y = windows(meta, data)
    assert calibration['n_calibration_windows'] == len(x)
    assert calibration == calibrate(module, meta, x, y, data)


def test_train_on_bags_stores_its_validation_calibration(tmp_path):
    bags = [write_ship_bag(tmp_path / 'fleet' / f'ship_{k}', seed=30 + k, n=800)
            for k in range(2)]
    out = tmp_path / 'bag.pt'
    result = run_train(['--bag', tmp_path / 'fleet', '-d', D, '-p', P, '--quick', '--seed', 2,
                        '--hyperparameters', json.dumps(TINY), '--out', out])
    assert result.returncode == 0, result.stderr[-3000:]
    module, meta = artifact.load(out)
    assert meta['training']['distributed']['engine'] == 'stream'
    series = [s for bag in bags for s in segments_from_bag(bag, 0.1, list(CHANNELS))]
    check_against_the_validation_slice(module, meta, series)
    assert (meta['intervals']['n_calibration_windows']
            == meta['training']['data_seen']['windows']['validation'])


def test_a_tiny_validation_slice_is_calibrated_conservatively_and_marked():
    splits = recipe.make_splits([oscillator_series(150)], CHANNELS, D, P)
    n = len(splits.validation.x)
    assert n == 15  # too few for 95 %: ceil(16 x 0.95) = 16 > 15
    forecast = np.repeat(splits.validation.x[:, -1, :1], P, axis=1)  # persistence
    calibration = recipe.splits_intervals(splits, forecast)
    assert calibration['small_calibration'] is True and calibration['n_calibration_windows'] == n
    assert calibration['levels_at_largest_score'] == ['0.95']
    assert check_intervals(calibration, P) is None
    scale = conformal.scale_from_rms(recipe.roll_rms_of(splits.validation.x, CHANNELS),
                                     calibration['scale'], calibration['scale_floor_rad'])
    scores = np.abs(splits.validation.y - forecast) / scale[:, None]
    np.testing.assert_array_equal(calibration['levels']['0.95'], scores.max(axis=0))
    expected = direct_quantiles(splits.validation.y - forecast, scale, (0.5, 0.9))
    np.testing.assert_array_equal(calibration['levels']['0.9'], expected[0.9])
    np.testing.assert_array_equal(calibration['levels']['0.5'], expected[0.5])
    with pytest.raises(ValueError, match='too few'):  # without clip, as intervals calibrate
        conformal.fit(splits.validation.y - forecast, None, 'x')


def test_the_shared_rule_normalises_growing_errors_and_needs_roll():
    rng = np.random.default_rng(0)
    roll = rng.normal(size=(400, D)) * rng.uniform(0.02, 0.4, size=(400, 1))
    rms = conformal.window_scale(roll, 'roll_rms', 0.0)
    residuals = rng.normal(size=(400, P)) * rms[:, None]
    calibration = conformal.fit(residuals, rms, ['synthetic'])
    assert calibration['scale'] == 'roll_rms'
    floor = conformal.FLOOR_FRACTION * np.median(rms)
    assert calibration['scale_floor_rad'] == floor
    scale = conformal.window_scale(roll, 'roll_rms', floor)
    expected = direct_quantiles(residuals, scale, conformal.DEFAULT_LEVELS)
    for level in conformal.DEFAULT_LEVELS:
        np.testing.assert_array_equal(calibration['levels'][f'{level:g}'], expected[level])
    plain = conformal.fit(residuals, None, ['synthetic'])  # no roll input: plain scores
    assert plain['scale'] == 'none' and plain['spearman_abs_residual_vs_roll_rms'] is None
    constant = conformal.fit(np.ones((30, P)), np.ones(30), ['synthetic'])
    assert constant['scale'] == 'none' and constant['spearman_abs_residual_vs_roll_rms'] is None


class FakeRank(distributed.Context):
    """A rank of a two-process run, played in turn in this process (rank 1 first)."""

    sent = {}

    def gather_to_root(self, obj):
        """Hand the object to rank 0, as ``gather_object`` does."""
        FakeRank.sent[self.rank] = obj
        return [FakeRank.sent[r] for r in range(self.world_size)] if self.rank == 0 else None


def test_every_kth_window_of_every_rank_calibrates_a_long_slice(tmp_path, monkeypatch):
    bags = [write_ship_bag(tmp_path / f'ship_{k}', seed=40 + k, n=700) for k in range(2)]
    columns = layout.Layout(list(CHANNELS), list(CHANNELS), D, P)
    found = [sources.Source(str(p), 'bag', i) for i, p in enumerate(bags)]
    protocol = recipe.Protocol(max_epochs=1, patience=1)
    (tmp_path / 'cache').mkdir()
    plan = engine.prepare(distributed.Context(), found, columns, protocol, 0.1,
                          str(tmp_path / 'cache'))
    module, _ = engine.fit(distributed.Context(), plan, 'convlstmpnet', TINY, 0, protocol,
                           engine.Options())
    series = [s for bag in bags for s in segments_from_bag(bag, 0.1, list(CHANNELS))]
    splits = recipe.make_splits(series, CHANNELS, D, P, protocol)
    n = len(splits.validation.x)
    assert n == plan.counts['validation']
    monkeypatch.setattr(recipe, 'CALIBRATION_WINDOWS', 40)
    stride = recipe.calibration_stride(n)
    assert stride >= 3 and (n // 2) % stride  # rank 1's share starts between kept windows
    forecast = recipe.predict(module, splits.validation.x)
    memory = recipe.splits_intervals(splits, forecast)  # the rule on windows in memory
    kept = len(range(0, n, stride))
    assert memory['n_calibration_windows'] == kept and memory['validation_windows'] == n
    assert memory['calibration_data'] == [
        f'train validation slice ({kept} of {n} windows: one in {stride})']
    residuals = (splits.validation.y - forecast)[::stride]
    rms = recipe.roll_rms_of(splits.validation.x[::stride], CHANNELS)
    kind, floor, _ = conformal.choose_scale(residuals, rms)
    expected = direct_quantiles(residuals, conformal.scale_from_rms(rms, kind, floor),
                                conformal.DEFAULT_LEVELS)
    one = engine.validation_intervals(distributed.Context(), plan, module)
    FakeRank.sent.clear()
    assert engine.validation_intervals(FakeRank(rank=1, world_size=2), plan, module) is None
    two = engine.validation_intervals(FakeRank(rank=0, world_size=2), plan, module)
    assert sum(len(r) for r, _ in FakeRank.sent.values()) == kept
    for calibration in (memory, one, two):
        assert calibration['scale'] == kind and calibration['n_calibration_windows'] == kept
        assert calibration['calibration_data'] == memory['calibration_data']
        for level in conformal.DEFAULT_LEVELS:
            np.testing.assert_allclose(calibration['levels'][f'{level:g}'], expected[level],
                                       rtol=1e-6, atol=1e-9)
