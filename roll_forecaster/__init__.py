"""Multi-step ship roll forecasting in high sea states (ConvLSTMPNet), ROS 2 Jazzy package."""

__version__ = '0.1.0'

# Input channel order of every dataset, bag and model (a model may use a subset, in this order).
CHANNELS = ('roll', 'wave_bow', 'wave_port', 'wave_starboard')
