"""
The forecasting networks of the paper (section 3.2, 5.2) and the scripted wrapper the node runs.

All networks map a normalised window ``[batch, d, channels]`` to a normalised roll forecast
``[batch, p]``. Activations, which the paper leaves unstated: ReLU after every Conv1D layer and
after the two hidden dense layers (100, 50), a linear output layer, the LSTM's own tanh/sigmoid
gates. Conv1D layers use 'valid' padding (the Keras default), no pooling (as the paper says).
"""

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class ConvLSTMPNetConfig:
    """LSTM (whole hidden sequence) beside two Conv1D layers, then dense 100 -> 50 -> p."""

    lstm_units: int = 64
    filters: tuple = (32, 64)
    kernel: int = 3
    dense: tuple = (100, 50)
    highway: bool = False  # add the linear (ARX) map of the flattened window, as LSTNet does


@dataclass
class LSTMConfig:
    """LSTM whose last hidden state feeds the dense head (the paper's LSTM baseline)."""

    units: int = 100
    dense: tuple = (100, 50)


@dataclass
class CNNConfig:
    """Two Conv1D layers, flattened into the dense head (the paper's CNN baseline)."""

    filters: tuple = (64, 64)
    kernel: int = 3
    dense: tuple = (100, 50)


def dense_head(n_in, dense, p):
    """Fully connected layers ``n_in -> dense... -> p`` with ReLU between, linear output."""
    layers = []
    for width in dense:
        layers += [nn.Linear(n_in, width), nn.ReLU()]
        n_in = width
    layers.append(nn.Linear(n_in, p))
    return nn.Sequential(*layers)


def conv_stack(n_channels, filters, kernel):
    """Conv1D layers over time ('valid' padding, ReLU), input ``[batch, channels, d]``."""
    layers = []
    for width in filters:
        layers += [nn.Conv1d(n_channels, width, kernel), nn.ReLU()]
        n_channels = width
    return nn.Sequential(*layers)


class ConvLSTMPNet(nn.Module):
    """The paper's parallel net: eqs. (2)-(5), optionally with a linear highway."""

    def __init__(self, n_channels, d, p, config=ConvLSTMPNetConfig()):
        super().__init__()
        if d <= len(config.filters) * (config.kernel - 1):
            raise ValueError(f'look-back d={d} is too short for {len(config.filters)} Conv1D')
        self.lstm = nn.LSTM(n_channels, config.lstm_units, batch_first=True)
        self.conv = conv_stack(n_channels, config.filters, config.kernel)
        conv_length = d - len(config.filters) * (config.kernel - 1)
        n_features = d * config.lstm_units + conv_length * config.filters[-1]
        self.head = dense_head(n_features, config.dense, p)

    def forward(self, x):
        """Forecast from a normalised window ``x`` ``[batch, d, channels]``."""
        sequence, _ = self.lstm(x)
        convolved = self.conv(x.transpose(1, 2))
        features = torch.cat([sequence.flatten(1), convolved.flatten(1)], dim=1)
        return self.head(features)


class Highway(nn.Module):
    """
    A network plus a linear map of its flattened window (LSTNet's highway), trained end to end.

    The linear part is the ARX model, so the network only has to learn what is nonlinear.
    """

    def __init__(self, net, n_channels, d, p):
        super().__init__()
        self.net = net
        self.linear = nn.Linear(d * n_channels, p)

    def forward(self, x):
        """Forecast from a normalised window ``x`` ``[batch, d, channels]``."""
        return self.net(x) + self.linear(x.flatten(1))


class LSTMNet(nn.Module):
    """The paper's LSTM baseline."""

    def __init__(self, n_channels, d, p, config=LSTMConfig()):
        super().__init__()
        self.lstm = nn.LSTM(n_channels, config.units, batch_first=True)
        self.head = dense_head(config.units, config.dense, p)

    def forward(self, x):
        """Forecast from a normalised window ``x`` ``[batch, d, channels]``."""
        sequence, _ = self.lstm(x)
        return self.head(sequence[:, -1])


class CNNNet(nn.Module):
    """The paper's CNN baseline."""

    def __init__(self, n_channels, d, p, config=CNNConfig()):
        super().__init__()
        if d <= len(config.filters) * (config.kernel - 1):
            raise ValueError(f'look-back d={d} is too short for {len(config.filters)} Conv1D')
        self.conv = conv_stack(n_channels, config.filters, config.kernel)
        conv_length = d - len(config.filters) * (config.kernel - 1)
        self.head = dense_head(conv_length * config.filters[-1], config.dense, p)

    def forward(self, x):
        """Forecast from a normalised window ``x`` ``[batch, d, channels]``."""
        return self.head(self.conv(x.transpose(1, 2)).flatten(1))


# arch name -> (network class, config class, config overrides)
ARCHS = {
    'convlstmpnet': (ConvLSTMPNet, ConvLSTMPNetConfig, {}),
    'convlstmpnet_highway': (ConvLSTMPNet, ConvLSTMPNetConfig, {'highway': True}),
    'lstm': (LSTMNet, LSTMConfig, {}),
    'cnn': (CNNNet, CNNConfig, {}),
}


def make_config(arch, **hyperparameters):
    """Return the config dataclass of ``arch`` with ``hyperparameters`` applied."""
    if arch not in ARCHS:
        raise ValueError(f'unknown architecture {arch!r}; choose from {sorted(ARCHS)}')
    _, config_class, fixed = ARCHS[arch]
    values = {key: tuple(v) if isinstance(v, list) else v for key, v in hyperparameters.items()}
    return config_class(**dict(values, **fixed))


def make_model(arch, n_channels, d, p, **hyperparameters):
    """Build the network ``arch`` for ``n_channels`` inputs, look-back d and horizon p."""
    config = make_config(arch, **hyperparameters)
    net = ARCHS[arch][0](n_channels, d, p, config)
    if getattr(config, 'highway', False):
        return Highway(net, n_channels, d, p)
    return net


def hyperparameters_of(config):
    """JSON-ready hyperparameters of a config dataclass."""
    return {key: list(v) if isinstance(v, tuple) else v for key, v in asdict(config).items()}


class ScaledForecaster(nn.Module):
    """
    Raw SI window ``[batch, d, channels]`` in, roll ``[batch, p]`` in rad out.

    Min-max normalisation of the inputs and its inverse on the output are buffers of the module,
    so the node cannot apply the wrong constants.
    """

    def __init__(self, net, input_min, input_range, roll_min, roll_range):
        super().__init__()
        self.net = net
        self.register_buffer('input_min', torch.as_tensor(input_min, dtype=torch.float32))
        self.register_buffer('input_range', torch.as_tensor(input_range, dtype=torch.float32))
        self.register_buffer('roll_min', torch.as_tensor(roll_min, dtype=torch.float32))
        self.register_buffer('roll_range', torch.as_tensor(roll_range, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Forecast roll [rad] from raw inputs."""
        normalised = (x - self.input_min) / self.input_range
        return self.net(normalised) * self.roll_range + self.roll_min
