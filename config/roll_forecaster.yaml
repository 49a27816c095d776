# Defaults of the roll_forecaster node, for `ros2 run roll_forecaster node --ros-args
# --params-file config/roll_forecaster.yaml` (matches the node in any namespace).
/**/roll_forecaster:
  ros__parameters:
    model_path: ''                  # empty: the shipped models/convlstmpnet_d20_p20.pt
    runtime: auto                   # auto | onnxruntime | torchscript (auto: ONNX Runtime if it matches)
    imu_topic: imu                  # sensor_msgs/Imu, roll from the orientation quaternion
    wave_height_topic: wave_height  # PointStamped gauges at <wave_height_topic>/<gauge>
    gauge_names: [bow, port, starboard]
    forecast_topic: roll_forecast   # plus <forecast_topic>/trajectory
    max_input_staleness: 0.5        # s: older than this an input is dropped out (ERROR)
    max_roll: 0.7853981633974483    # rad (45 deg): larger IMU roll is rejected as implausible
    gauge_frozen_after: 1.0         # s: a gauge value unchanged this long is a stuck gauge
    interval_level: 0.9             # coverage of roll_forecast/interval (a calibrated level)
    publish_trajectory: true
    diagnostics_period: 1.0         # s
    use_sim_time: false             # true when a replay publishes /clock
