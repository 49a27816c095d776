"""
The forecasting core, ROS-free: models, baselines, training, studies, intervals, runtime, scoring.

``artifact`` is the TorchScript model file the node loads; ``runtime`` runs it on the hot path;
``live`` is the stateful forecaster that the node and the offline tools drive with the same
samples. Independent of ``roll_forecaster.sim``.
"""
