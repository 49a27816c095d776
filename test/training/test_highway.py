"""
The highway's start: the ARX with the ridge validated best, exact in float32, never lost later.

The series are not from the simulator: a narrow-band sum of a few sines near one 12 s period,
sampled coarsely (dt 0.42 s), with gauges that are phase-shifted copies of the roll and small
white noise, so the flattened windows are smooth and strongly collinear. On such windows a fixed
ridge biases the large least-squares coefficients and forecasts much worse than plain least
squares; the highway must start at whichever validates best, here plain least squares. The last
test trains on a noisy narrow-band random sea and a nonlinear roll oscillator, written as a bag.
"""
import os
import subprocess
import sys

import numpy as np
from roll_forecaster import CHANNELS
from roll_forecaster.data.dataset import Series
from roll_forecaster.data.segments import segments_from_bag
from roll_forecaster.forecast.baselines import ARX
from roll_forecaster.training import artifact, engine, recipe, tsqr
import torch

torch.set_num_threads(1)
DT = 0.42
PERIODS = (11.5, 12.0, 12.5)  # s
SHIFTS = (1.1, 0.4, 2.0)  # rad, phase of the bow, port and starboard gauges against the roll


def collinear_signals(times, seed=0, noise=1e-4, periods=PERIODS, n_gauges=1):
    """Roll (rad, std 0.08) and ``n_gauges`` wave gauges (m, std 0.5) at ``times``: [n, 1+g]."""
    rng = np.random.default_rng(seed)
    omega = 2 * np.pi / np.asarray(periods)
    phases = rng.uniform(-np.pi, np.pi, len(omega))
    columns = []
    for shift, scale in zip((0.0,) + SHIFTS[:n_gauges], (0.08,) + (0.5,) * n_gauges):
        clean = np.sin(omega * np.asarray(times)[:, None] + phases + shift).sum(axis=1)
        columns.append(scale * (clean / np.sqrt(len(omega) / 2)
                                + noise * rng.normal(size=len(clean))))
    return np.column_stack(columns)


def collinear_series(n=2400, **kwargs):
    """Sample the signals on the grid t_k = k * DT: a Series (roll first, then the gauges)."""
    time = np.arange(n) * DT
    values = collinear_signals(time, **kwargs)
    return Series(time=time, values=values, channels=CHANNELS[:values.shape[1]], dt=DT,
                  scenario={'generator': 'narrow-band sines, not the simulator'})


def rmse_deg(forecast, actual):
    return float(np.degrees(np.sqrt(np.mean((forecast - actual) ** 2))))


def epoch_zero(splits, seed=0):
    """Return the highway net as training starts it (no epoch run) and its history."""
    return engine.train('convlstmpnet_highway', splits, seed,
                        recipe.Protocol(max_epochs=0))


def test_epoch_zero_is_plain_least_squares_on_a_smooth_collinear_series():
    splits = recipe.make_splits([collinear_series()], ['roll', 'wave_bow'], 20, 20)
    module, history = epoch_zero(splits)
    chosen = history['highway_arx']
    assert [row['ridge'] for row in chosen['grid']] == list(recipe.HIGHWAY_RIDGES)
    assert chosen['validation_loss'] == min(row['validation_loss'] for row in chosen['grid'])
    assert chosen['ridge'] == 0.0
    scaler, test = splits.scaler, splits.test
    plain = rmse_deg(ARX().fit(splits.fit.x, splits.fit.y).predict(test.x), test.y)
    fixed = ARX(ridge=1e-6).fit(scaler.inputs(splits.fit.x), scaler.roll(splits.fit.y))
    fixed = rmse_deg(fixed.predict(scaler.inputs(test.x)) * scaler.roll_range + scaler.roll_min,
                     test.y)
    start = rmse_deg(recipe.predict(module, test.x), test.y)
    print(f'test RMSE deg: plain LS ARX {plain:.6f}, ridge 1e-6 ARX {fixed:.6f}, epoch-0 '
          f"highway {start:.6f}; max |coef| {chosen['max_abs_coef']:.2f}")
    assert fixed > 2 * plain  # the old fixed ridge would have started far behind ARX
    assert abs(start / plain - 1) < 0.01


def test_float32_highway_reproduces_the_float64_lstsq_solution():
    # four nearly collinear channels with very little noise: large coefficients
    series = collinear_series(n=2400, noise=1e-5, periods=np.linspace(10.5, 13.5, 8),
                              n_gauges=3)
    splits = recipe.make_splits([series], CHANNELS, 20, 20)
    module, history = epoch_zero(splits)
    arx, chosen = tsqr.select_arx(engine.plan_of(splits, arx=True))
    assert chosen['ridge'] == history['highway_arx']['ridge'] == 0.0
    assert chosen['max_abs_coef'] > 10
    linear = module.net.linear
    assert torch.equal(linear.weight, torch.as_tensor(arx.coef.T, dtype=torch.float32))
    scaler, test = splits.scaler, splits.test
    exact = arx.predict(scaler.inputs(test.x)) * scaler.roll_range + scaler.roll_min
    single = recipe.predict(module, test.x)
    print(f"max |coef| {chosen['max_abs_coef']:.1f}; test RMSE deg float64 "
          f'{rmse_deg(exact, test.y):.3e}, float32 {rmse_deg(single, test.y):.3e}, '
          f'max |float32 - float64| {np.degrees(np.max(np.abs(single - exact))):.2e} deg')
    assert abs(rmse_deg(single, test.y) / rmse_deg(exact, test.y) - 1) < 0.01
    assert np.isclose(history['validation_loss'][0], chosen['validation_loss'], rtol=0.01)


def test_early_stopping_never_returns_weights_worse_than_epoch_zero():
    splits = recipe.make_splits([collinear_series(n=1200, noise=1e-3)], ['roll', 'wave_bow'],
                                20, 20)
    start, _ = epoch_zero(splits, seed=1)
    ruinous = recipe.Protocol(max_epochs=3, patience=5, learning_rate=0.05,
                              highway_lr_factor=1.0)
    module, history = engine.train('convlstmpnet_highway', splits, 1, ruinous)
    losses = history['validation_loss']
    assert history['epochs_run'] == 3 and min(losses[1:]) > losses[0]
    assert history['best_epoch'] == 0
    x = torch.as_tensor(splits.validation.x, dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(module(x), start(x))


def train_on_bag(bag, tmp_path):
    """Run ``train --bag`` with its defaults (3 epochs) on a roll + bow-gauge bag."""
    out = tmp_path / 'model.pt'
    result = subprocess.run(
        [sys.executable, '-m', 'roll_forecaster.train', '--bag', str(bag), '--dt', str(DT),
         '--channels', 'roll,wave_bow', '--max-epochs', '3', '--out', str(out)],
        capture_output=True, text=True, timeout=300, env=os.environ.copy())
    assert result.returncode == 0, result.stderr
    print(result.stdout)
    return out, result


def test_train_on_a_bag_of_a_ship_we_did_not_simulate_does_not_lose_to_arx(tmp_path):
    from roll_forecaster.data import bagio
    rng = np.random.default_rng(5)
    duration = 2400 * DT
    imu_t = np.cumsum(rng.uniform(0.04, 0.06, int(duration / 0.05)))  # IMU around 20 Hz
    gauge_t = np.arange(0.0, imu_t[-1], 0.1)
    roll = collinear_signals(imu_t, seed=3)[:, 0]
    bow = collinear_signals(gauge_t, seed=3)[:, 1]
    bag = tmp_path / 'unknown_ship'
    bagio.write_bag(bag, imu_t, roll, None, {'bow': (gauge_t, bow)}, {'source': 'test'})
    out, result = train_on_bag(bag, tmp_path)
    assert 'highway ARX ridge chosen on validation: ' in result.stdout
    _, meta = artifact.load(out)
    assert meta['arch'] == 'convlstmpnet_highway' and meta['d'] == meta['p'] == 20
    assert meta['training']['highway_arx']['ridge'] in recipe.HIGHWAY_RIDGES
    # the same splits and ARX as the tool: on validation the model can never lose to ARX
    splits = recipe.make_splits(segments_from_bag(bag, DT, ['roll', 'wave_bow']),
                                ['roll', 'wave_bow'], 20, 20)
    arx = ARX().fit(splits.fit.x, splits.fit.y)
    arx_validation = np.mean((arx.predict(splits.validation.x) - splits.validation.y) ** 2)
    model_validation = np.mean(np.radians(meta['validation_rmse_deg_per_step']) ** 2)
    (label,) = meta['test_rmse_deg_per_step_by_heading']
    model_test = np.mean(meta['test_rmse_deg_per_step_by_heading'][label])
    arx_test = np.mean(meta['baseline_test_rmse_deg_per_step_by_heading']['arx'][label])
    print(f'validation MSE model / ARX {model_validation / arx_validation:.4f}; test RMSE deg '
          f'model {model_test:.6f}, ARX {arx_test:.6f} (ratio {model_test / arx_test:.4f})')
    assert model_validation <= arx_validation * (1 + 1e-3)  # float32 apart
    # on the test part early stopping gives no guarantee; no more than noise may be lost
    assert model_test <= 1.02 * arx_test


def narrow_band_ship(seed, duration):
    """
    Return a ship we did not simulate: roll (rad) of a nonlinear oscillator, one gauge (m).

    The wave is a narrow-band random process (200 components, Gaussian spectrum 8 % wide at a
    12 s peak); the roll obeys phi'' + 2 zeta w phi' + w^2 (phi + 8 phi^3) = 0.02 w^2 eta, with a
    13 s natural period and zeta 0.05. Returns (times s, roll, a function of time: the wave).
    """
    from scipy.integrate import solve_ivp
    rng = np.random.default_rng(seed)
    omega = np.linspace(2 * np.pi / 16, 2 * np.pi / 9, 200)
    peak = 2 * np.pi / 12
    amplitude = np.sqrt(np.exp(-((omega - peak) / (0.08 * peak)) ** 2))
    amplitude *= 0.5 / np.sqrt((amplitude ** 2).sum() / 2)  # std 0.5 m
    phases = rng.uniform(-np.pi, np.pi, len(omega))

    def wave(t):
        return (amplitude * np.cos(np.outer(np.atleast_1d(t), omega) + phases)).sum(axis=1)
    natural, zeta = 2 * np.pi / 13.0, 0.05

    def rhs(t, y):
        return [y[1], -2 * zeta * natural * y[1] - natural ** 2 * (y[0] + 8 * y[0] ** 3)
                + 0.02 * natural ** 2 * wave(t)[0]]
    times = np.arange(0.0, duration, 0.05)
    solution = solve_ivp(rhs, (0.0, duration), [0.0, 0.0], t_eval=times, max_step=0.1,
                         rtol=1e-7)
    return times, solution.y[0], wave


def test_train_on_a_noisy_narrow_band_ship_is_no_worse_than_arx_on_held_out_data(tmp_path):
    from roll_forecaster.data import bagio
    settle, duration = 200.0, 2400 * DT + 200.0  # 200 s of start-up transient are dropped
    times, roll, wave = narrow_band_ship(3, duration)
    rng = np.random.default_rng(103)
    imu_t = np.cumsum(rng.uniform(0.04, 0.06, int((duration - settle) / 0.05))) + settle
    imu_t = imu_t[imu_t < duration - 1.0]  # IMU around 20 Hz, uneven, 0.05 deg noise
    imu_roll = np.interp(imu_t, times, roll) + np.radians(0.05) * rng.normal(size=len(imu_t))
    gauge_t = np.arange(settle, duration - 1.0, 0.1)  # gauge at 10 Hz, 1 cm noise
    bow = wave(gauge_t) + 0.01 * rng.normal(size=len(gauge_t))
    bag = tmp_path / 'narrow_band_ship'
    bagio.write_bag(bag, imu_t - settle, imu_roll, None, {'bow': (gauge_t - settle, bow)},
                    {'source': 'test: nonlinear oscillator in a narrow-band random sea'})
    out, result = train_on_bag(bag, tmp_path)
    _, meta = artifact.load(out)
    assert meta['arch'] == 'convlstmpnet_highway'  # the default
    (label,) = meta['test_rmse_deg_per_step_by_heading']
    model_test = np.mean(meta['test_rmse_deg_per_step_by_heading'][label])
    arx_test = np.mean(meta['baseline_test_rmse_deg_per_step_by_heading']['arx'][label])
    print(f'held-out RMSE deg: model {model_test:.6f}, ARX {arx_test:.6f} '
          f'(ratio {model_test / arx_test:.4f})')
    assert model_test <= arx_test * (1 + 1e-3)  # float32 apart at most
