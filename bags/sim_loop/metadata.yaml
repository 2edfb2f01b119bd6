rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    ekf_slam_ros.control_source: joint_states
    ekf_slam_ros.source: ekf_slam_ros.core.sim seed 1, 200 s
    ekf_slam_ros.wheel_radius: '0.033'
    ekf_slam_ros.wheel_separation: '0.16'
  duration:
    nanoseconds: 200000000002
  files:
  - duration:
      nanoseconds: 200000000002
    message_count: 21003
    path: sim_loop.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000000000
  message_count: 21003
  relative_file_paths:
  - sim_loop.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1000000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 10001
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 10001
    topic_metadata:
      name: /ground_truth
      offered_qos_profiles: ''
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 1001
    topic_metadata:
      name: /scan
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/LaserScan
      type_description_hash: 
        RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828
  version: 8
