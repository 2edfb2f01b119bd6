rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    ekf_slam_ros.control_source: odom
    ekf_slam_ros.source: CARMEN log intel-1088s.clf, scans 0..2276
  duration:
    nanoseconds: 449944970001
  files:
  - duration:
      nanoseconds: 449944970001
    message_count: 4554
    path: intel_cut.mcap
    starting_time:
      nanoseconds_since_epoch: 976052857337530000
  message_count: 4554
  relative_file_paths:
  - intel_cut.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 976052857337530000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 2277
    topic_metadata:
      name: /odom
      offered_qos_profiles: ''
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 2277
    topic_metadata:
      name: /scan
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/LaserScan
      type_description_hash: 
        RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828
  version: 8
