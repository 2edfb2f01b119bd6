rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    ekf_slam_ros.control_source: joint_states
    ekf_slam_ros.source: Mines ParisTech run exp2.dat, scans 0..640
    ekf_slam_ros.wheel_radius: '0.077'
    ekf_slam_ros.wheel_separation: '0.33'
  duration:
    nanoseconds: 63162132001
  files:
  - duration:
      nanoseconds: 63162132001
    message_count: 1282
    path: mines_exp2.mcap
    starting_time:
      nanoseconds_since_epoch: 361431443000
  message_count: 1282
  relative_file_paths:
  - mines_exp2.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 361431443000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 641
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 641
    topic_metadata:
      name: /scan
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/LaserScan
      type_description_hash: 
        RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828
  version: 8
