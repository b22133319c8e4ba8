rosbag2_bagfile_information:
  compression_format: zstd
  compression_mode: file
  custom_data:
    episode: '010'
  duration:
    nanoseconds: 7633496522
  files:
  - duration:
      nanoseconds: 7633496522
    message_count: 962
    path: episode_010.db3.zstd
    starting_time:
      nanoseconds_since_epoch: 1700036000000045257
  message_count: 962
  relative_file_paths:
  - episode_010.db3.zstd
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1700036000000045257
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 381
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 381
    topic_metadata:
      name: /joint_command
      offered_qos_profiles: ''
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 77
    topic_metadata:
      name: /gripper/command
      offered_qos_profiles: ''
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 115
    topic_metadata:
      name: /camera/color/image_raw/compressed
      offered_qos_profiles: ''
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  - message_count: 8
    topic_metadata:
      name: /instruction
      offered_qos_profiles: ''
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  version: 8
