"""
Multi-step ship roll forecasting in high sea states (ConvLSTMPNet), ROS 2 Jazzy package.

The package's rooms, lowest first (the layers are an import-linter contract in setup.cfg):

- this module and ``cli``: the contract's constants and the tools' shared command-line
  behaviour, importable from every layer;
- ``data``: the ``Series`` dataset, rosbag2 reading and writing, the grid that puts asynchronous
  samples on the model's time steps, and the input checks (ROS-free);
- ``sim``: the physics-based sea-state-7 simulator that stands in for the paper's CFD;
- ``forecast``: models, baselines, training, the paper's studies, intervals, the artifact, the
  runtime, scoring and the stateful forecaster the node drives (ROS-free, independent of ``sim``);
- ``ros``: the rclpy adapters (the node, its executor, replay, the benchmark rig);
- the tools on top: ``simulate``, ``train``, ``evaluate``, ``export``, ``intervals``, ``bench``,
  ``demo``, ``node``, ``replay``, ``view`` (console scripts and
  ``python -m roll_forecaster.<tool>``).
"""

__version__ = '0.1.0'

# Input channel order of every dataset, bag and model (a model may use a subset, in this order).
CHANNELS = ('roll', 'wave_bow', 'wave_port', 'wave_starboard')
# Optional inputs beyond the contract: the IMU's roll rate (rad/s, angular_velocity.x) where the
# IMU fills it. The in-situ experts use it when it is listed in the node's ``channels``.
OPTIONAL_CHANNELS = ('roll_rate',)
ALL_CHANNELS = CHANNELS + OPTIONAL_CHANNELS

# The contract's wave gauges (paper Fig. 6): (x, y) in base_link, m, at model scale (KCS Lpp
# 7.2786 m, B 1.019 m; origin amidships on the centreline at the calm waterline, x forward, y to
# port). Bow gauge 0.2 Lpp ahead of the forward perpendicular on the centreline; side gauges
# 1.5 B out from the hull side, amidships. ``point.x``/``point.y`` of every gauge message.
_LPP, _BEAM = 7.2786, 1.019
GAUGES = {
    'bow': (_LPP / 2 + 0.2 * _LPP, 0.0),
    'port': (0.0, _BEAM / 2 + 1.5 * _BEAM),
    'starboard': (0.0, -(_BEAM / 2 + 1.5 * _BEAM)),
}
