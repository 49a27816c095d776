"""
Training: the torch world that turns datasets and bags into model files.

``recipe`` holds the paper's protocol (splits, scaling, windows), ``models`` the networks
(ConvLSTMPNet, LSTM, CNN, the highway net), ``engine`` the one training loop over
``sources`` / ``layout`` / ``stream`` (bags and datasets streamed in fixed memory), ``tsqr`` the
least-squares start, ``distributed`` the torchrun fleet, and ``artifact`` / ``calibration`` the
model file with its split-conformal band. It builds on the run time's ``model_file`` and
``conformal`` pieces (a model file is read the way the node reads it) and on nothing above:
neither ``roll_forecaster.evaluation`` nor ROS.
"""
