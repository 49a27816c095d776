"""
The run time: what the node loads to turn samples into forecasts, free of torch and of ROS.

``live.LiveForecaster`` is the stateful forecaster the node and the offline tools drive with the
same samples; it is made of parts that own their state: the samples in (``intake``), the choice
of the inputs a vessel has (``inputs``), the experts' mixture and its in-situ learners
(``adaptive``, ``online``), and the band and probabilities (``coverage``, ``predictive``,
``conformal``). ``model_file`` reads a model file and ``runtime`` runs its ONNX graph on the hot
path (a file without one goes through ``roll_forecaster.training.torch_fallback``, imported
only then). Nothing here imports ``roll_forecaster.training``, ``roll_forecaster.evaluation`` or
torch at import (setup.cfg's contracts); both of those rooms build on this one.
"""
