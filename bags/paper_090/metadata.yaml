rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    beam: '1.019'
    channels: '["roll", "wave_bow", "wave_port", "wave_starboard"]'
    components: '240'
    displacement: '1.649'
    draft: '0.3418'
    dt: '0.01'
    duration: '80.0'
    gauge_rate: '20.0'
    gauges: '{"bow": [5.09502, 0.0], "port": [0.0, 2.038], "starboard": [0.0, -2.038]}'
    generator: '"roll_forecaster.simulate 0.1.0"'
    grid_dt: '0.1'
    heading_convention: '"180 = head seas, 90 = waves from port"'
    heading_deg: '90.0'
    hs: '0.2215'
    imu_rate: '100.0'
    kg: '0.217'
    kxx_over_beam: '0.4'
    lpp: '7.2786'
    name: '"paper_090"'
    noise: '{"roll_white_deg": 0.0, "roll_markov_deg": 0.0, "roll_tau_s": 10.0, "gauge_white_m":
      0.0, "gauge_markov_m": 0.0, "gauge_tau_s": 2.0}'
    paper_dataset: '"#3"'
    scenario: "{\"name\": \"paper_090\", \"generator\": \"roll_forecaster.simulate
      0.1.0\", \"stand_in_for\": \"physics-based stand-in for the paper's STAR-CCM+
      URANS CFD: capytaine BEM (zero speed) + Cummins time-domain sway-heave-roll-pitch,
      Ikeda viscous roll damping, nonlinear wave-dependent roll restoring; not CFD\"\
      , \"ship\": \"KCS model scale 1:31.599 (paper Table 1), parametric KCS-like
      hull\", \"lpp\": 7.2786, \"beam\": 1.019, \"draft\": 0.3418, \"displacement\"\
      : 1.649, \"kxx_over_beam\": 0.4, \"kg\": 0.217, \"speed\": 2.196, \"hs\": 0.2215,
      \"tp\": 2.16, \"spectrum\": \"Pierson-Moskowitz (paper eq. 15)\", \"heading_deg\"\
      : 90.0, \"heading_convention\": \"180 = head seas, 90 = waves from port\", \"\
      seed\": 3, \"components\": 240, \"duration\": 80.0, \"short_crested\": false,
      \"spreading_s\": null, \"dt\": 0.01, \"imu_rate\": 100.0, \"gauge_rate\": 20.0,
      \"grid_dt\": 0.1, \"noise\": {\"roll_white_deg\": 0.0, \"roll_markov_deg\":
      0.0, \"roll_tau_s\": 10.0, \"gauge_white_m\": 0.0, \"gauge_markov_m\": 0.0,
      \"gauge_tau_s\": 2.0}, \"gauges\": {\"bow\": [5.09502, 0.0], \"port\": [0.0,
      2.038], \"starboard\": [0.0, -2.038]}, \"channels\": [\"roll\", \"wave_bow\"\
      , \"wave_port\", \"wave_starboard\"], \"units\": {\"lpp, beam, draft, kg, hs,
      gauges\": \"m\", \"displacement\": \"m^3\", \"speed\": \"m/s\", \"tp, duration,
      dt, grid_dt\": \"s\", \"imu_rate, gauge_rate\": \"Hz\", \"series\": \"SI: roll
      rad, wave elevation m\"}, \"stamp_origin\": 1700000000, \"paper_dataset\": \"\
      #3\"}"
    seed: '3'
    ship: '"KCS model scale 1:31.599 (paper Table 1), parametric KCS-like hull"'
    short_crested: 'false'
    spectrum: '"Pierson-Moskowitz (paper eq. 15)"'
    speed: '2.196'
    spreading_s: 'null'
    stamp_origin: '1700000000'
    stand_in_for: "\"physics-based stand-in for the paper's STAR-CCM+ URANS CFD: capytaine
      BEM (zero speed) + Cummins time-domain sway-heave-roll-pitch, Ikeda viscous
      roll damping, nonlinear wave-dependent roll restoring; not CFD\""
    tp: '2.16'
    units: '{"lpp, beam, draft, kg, hs, gauges": "m", "displacement": "m^3", "speed":
      "m/s", "tp, duration, dt, grid_dt": "s", "imu_rate, gauge_rate": "Hz", "series":
      "SI: roll rad, wave elevation m"}'
  duration:
    nanoseconds: 80000000000
  files:
  - duration:
      nanoseconds: 80000000000
    message_count: 12804
    path: paper_090.mcap
    starting_time:
      nanoseconds_since_epoch: 1700000000000000000
  message_count: 12804
  relative_file_paths:
  - paper_090.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700000000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 8001
    topic_metadata:
      name: /imu
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 1601
    topic_metadata:
      name: /wave_height/bow
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  - message_count: 1601
    topic_metadata:
      name: /wave_height/port
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  - message_count: 1601
    topic_metadata:
      name: /wave_height/starboard
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  version: 9
