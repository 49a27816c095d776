# Defaults of the roll_forecaster node, for `ros2 run roll_forecaster node --ros-args
# --params-file config/roll_forecaster.yaml` (matches the node in any namespace).
/**/roll_forecaster:
  ros__parameters:
    model_path: ''                  # empty: the shipped models/convlstmpnet_d20_p20.pt
    imu_topic: imu                  # sensor_msgs/Imu, roll from the orientation quaternion
    wave_height_topic: wave_height  # PointStamped gauges at <wave_height_topic>/<gauge>
    gauge_names: [bow, port, starboard]
    forecast_topic: roll_forecast   # plus <forecast_topic>/trajectory
    max_input_staleness: 0.5        # s
    publish_trajectory: true
    diagnostics_period: 1.0         # s
    use_sim_time: false             # true when a replay publishes /clock
