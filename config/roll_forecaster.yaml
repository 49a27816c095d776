# Defaults of the roll_forecaster node, for `ros2 run roll_forecaster node --ros-args
# --params-file config/roll_forecaster.yaml` (matches the node in any namespace).
/**/roll_forecaster:
  ros__parameters:
    autostart: true                 # configure and activate at start; false: wait unconfigured (lifecycle)
    model_path: ''                  # one model, static; empty: the adaptive mixture of expert_models
    expert_models: [convlstmpnet_d20_p20.pt, convlstmpnet_d20_p20_h150.pt, convlstmpnet_d20_p20_h120.pt, convlstmpnet_d20_p20_h090.pt]
    rls_expert: true                # in-situ recursive-least-squares ARX expert
    rls_stacked: true               # in-situ RLS on the window and the models' forecasts
    rls_long: true                  # in-situ RLS ARX on two windows back to back (2d steps)
    rls_forgetting: 0.9999
    rls_ridge: 0.000001
    mixture_discount: 0.999         # per tick, on each expert's squared errors
    rls_warmup: 200                 # RLS updates before it joins the mixture
    mixture_eta_scale: 1.0          # exponential weights' rate in units of 1/(8 s)
    mixture_scale_free: true        # s: best expert's mean squared error per step (false: R^2)
    mixture_warmup: 20
    mixture_floor: 0.001            # no competing expert's weight below this fraction of the best's (a new best takes over fast; one held out has none)
    mixture_scale_discount: 0.98    # the learning rate reads the best expert's recent (5 s) error
    rls_restart_ratio: 4.0          # an RLS expert 4x the best member's recent MSE for 5 s starts again
    rls_level_ticks: 100            # RLS samples weighed by the roll's long mean square over its last 10 s'
    rls_refit_ratio: 3.0            # the roll's long mean square 3x its last 30 s' (the sea eased): each RLS expert gets a copy
    rls_refit_samples: 600          # fitted from its newest 600 samples (60 s), beside it in the mixture
    rls_refit_ticks: 300            # the recent mean square's ticks (30 s)
    error_window: 2000              # whole-horizon error vectors kept: the band's (200 s at dt 0.1 s)
    probability_window: 200         # of them: the exceedance probabilities'
    probability_match: true         # those of the forecasts most alike in shape (false: the newest, 20 s)
    interval_warmup: 100            # of them matured before the band and probabilities use them
    interval_tracking: 0.01         # gain of the band's tracked tails per step (0: plain window quantiles)
    interval_margin: 0.004          # the tracked tails aim at interval_level + this
    interval_tail_floor: 0.1        # no tracked tail goes below this fraction of its target
    interval_scale_power: 0.5       # errors scaled by (roll level + its mean) ** this (0: raw)
    band_restart_ratio: 3.0         # the band starts again from the newest 200 errors if their MSE is 3x off
    max_future_stamp: 1.0           # s: stamps further ahead of the node clock are rejected
    runtime: auto                   # auto | onnxruntime | torchscript (auto: ONNX Runtime if it matches)
    imu_topic: imu                  # sensor_msgs/Imu, roll from the orientation quaternion
    wave_height_topic: wave_height  # PointStamped gauges at <wave_height_topic>/<gauge>
    gauge_names: [bow, port, starboard]
    forecast_topic: roll_forecast   # plus <forecast_topic>/trajectory
    max_input_staleness: 0.5        # s: older than this an input is dropped out (ERROR)
    max_roll: 0.7853981633974483    # rad (45 deg): larger IMU roll is rejected as implausible
    gauge_frozen_after: 1.0         # s: a gauge value unchanged this long is a stuck gauge
    interval_level: 0.9             # coverage of roll_forecast/interval (static: a calibrated level)
    roll_limits: [0.08726646259971647, 0.17453292519943295]  # rad (5 and 10 deg): roll_forecast/exceedance, settable
    publish_trajectory: true
    diagnostics_period: 1.0         # s
    use_sim_time: false             # true when a replay publishes /clock
