"""The networks: shapes, scripting, the highway's ARX start, and the baselines."""
import numpy as np
import pytest
from roll_forecaster import CHANNELS
from roll_forecaster.forecast.baselines import ARX, persistence_forecast
from roll_forecaster.training import engine, recipe
from roll_forecaster.training.models import ARCHS, Highway, make_model, ScaledForecaster
from synthetic import oscillator_series
import torch

torch.set_num_threads(1)


@pytest.mark.parametrize('arch', sorted(ARCHS))
@pytest.mark.parametrize('channels,d,p', [(4, 20, 20), (1, 10, 10), (3, 12, 5)])
def test_every_network_maps_a_window_to_p_steps_and_scripts(arch, channels, d, p):
    net = make_model(arch, channels, d, p).eval()
    x = torch.rand(7, d, channels)
    assert net(x).shape == (7, p)
    scripted = torch.jit.script(net)
    assert torch.allclose(scripted(x), net(x), atol=1e-6)


def test_paper_sizes_and_configurable_hyperparameters():
    net = make_model('convlstmpnet', 4, 20, 20)
    assert net.lstm.hidden_size == 64
    assert [m.out_channels for m in net.conv if isinstance(m, torch.nn.Conv1d)] == [32, 64]
    assert [m.out_features for m in net.head if isinstance(m, torch.nn.Linear)] == [100, 50, 20]
    assert make_model('lstm', 4, 20, 20).lstm.hidden_size == 100
    cnn = make_model('cnn', 4, 20, 20, filters=[32, 128])
    assert [m.out_channels for m in cnn.conv if isinstance(m, torch.nn.Conv1d)] == [32, 128]
    assert isinstance(make_model('convlstmpnet_highway', 4, 20, 20), Highway)


def test_bad_architecture_or_window_is_refused():
    with pytest.raises(ValueError, match='unknown architecture'):
        make_model('transformer', 4, 20, 20)
    with pytest.raises(ValueError, match='too short'):
        make_model('cnn', 4, 4, 4)


def test_scaled_forecaster_undoes_the_normalisation():
    net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(2 * 3, 1))
    with torch.no_grad():
        net[1].weight.zero_()
        net[1].bias.fill_(0.5)
    module = ScaledForecaster(net, torch.zeros(3), torch.ones(3), -0.2, 0.4)
    assert torch.allclose(module(torch.rand(2, 2, 3)), torch.full((2, 1), 0.0))


def noisy_series(seed=0, n=800):
    series = oscillator_series(n, seed=seed)
    rng = np.random.default_rng(seed + 100)
    series.values = series.values + rng.normal(size=series.values.shape) * [2e-3, 2e-3, 2e-3, 2e-3]
    return series


def test_highway_starts_at_the_arx_fit():
    splits = recipe.make_splits([noisy_series()], CHANNELS, 20, 20)
    module, history = engine.train('convlstmpnet_highway', splits, 0,
                                   recipe.Protocol(max_epochs=0))  # the start, no epoch run
    net = module.net
    chosen = history['highway_arx']
    assert chosen['ridge'] in recipe.HIGHWAY_RIDGES
    scaler = splits.scaler
    arx = ARX(ridge=chosen['ridge']).fit(scaler.inputs(splits.fit.x), scaler.roll(splits.fit.y))
    with torch.no_grad():
        out = net.eval()(torch.as_tensor(scaler.inputs(splits.test.x), dtype=torch.float32))
    assert np.allclose(out.numpy(), arx.predict(scaler.inputs(splits.test.x)), atol=1e-4)


def test_arx_recovers_a_linear_process_and_persistence_holds_the_last_roll():
    rng = np.random.default_rng(0)
    roll = np.zeros(600)
    for t in range(2, 600):
        roll[t] = 1.6 * roll[t - 1] - 0.8 * roll[t - 2] + 0.01 * rng.normal()
    inputs = roll[:, None]
    from roll_forecaster.data.dataset import sliding_windows
    x, y = sliding_windows(inputs, roll, 5, 1)
    arx = ARX().fit(x, y)
    assert np.allclose(arx.coef[-2:, 0], [-0.8, 1.6], atol=0.05)
    assert np.allclose(persistence_forecast(x, 3), np.repeat(x[:, -1, :1], 3, axis=1))
