rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 2610000000
  starting_time:
    nanoseconds_since_epoch: 1765000000000000000
  message_count: 262
  topics_with_message_count:
  - topic_metadata:
      name: /feedback/demonstration
      type: std_msgs/msg/String
      serialization_format: cdr
      offered_qos_profiles:
      - history: keep_last
        depth: 10
        reliability: reliable
        durability: volatile
        deadline:
          sec: 9223372036
          nsec: 854775807
        lifespan:
          sec: 9223372036
          nsec: 854775807
        liveliness: automatic
        liveliness_lease_duration:
          sec: 9223372036
          nsec: 854775807
        avoid_ros_namespace_conventions: false
      type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
    message_count: 4
  - topic_metadata:
      name: /feedback/preference
      type: std_msgs/msg/String
      serialization_format: cdr
      offered_qos_profiles:
      - history: keep_last
        depth: 10
        reliability: reliable
        durability: volatile
        deadline:
          sec: 9223372036
          nsec: 854775807
        lifespan:
          sec: 9223372036
          nsec: 854775807
        liveliness: automatic
        liveliness_lease_duration:
          sec: 9223372036
          nsec: 854775807
        avoid_ros_namespace_conventions: false
      type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
    message_count: 204
  - topic_metadata:
      name: /feedback/star_rating
      type: std_msgs/msg/String
      serialization_format: cdr
      offered_qos_profiles:
      - history: keep_last
        depth: 10
        reliability: reliable
        durability: volatile
        deadline:
          sec: 9223372036
          nsec: 854775807
        lifespan:
          sec: 9223372036
          nsec: 854775807
        liveliness: automatic
        liveliness_lease_duration:
          sec: 9223372036
          nsec: 854775807
        avoid_ros_namespace_conventions: false
      type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
    message_count: 52
  - topic_metadata:
      name: /feedback/oracle
      type: std_msgs/msg/String
      serialization_format: cdr
      offered_qos_profiles:
      - history: keep_last
        depth: 10
        reliability: reliable
        durability: volatile
        deadline:
          sec: 9223372036
          nsec: 854775807
        lifespan:
          sec: 9223372036
          nsec: 854775807
        liveliness: automatic
        liveliness_lease_duration:
          sec: 9223372036
          nsec: 854775807
        avoid_ros_namespace_conventions: false
      type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
    message_count: 2
  compression_format: ''
  compression_mode: ''
  relative_file_paths:
  - malformed_contradictory_0.mcap
  files:
  - path: malformed_contradictory_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1765000000000000000
    duration:
      nanoseconds: 2610000000
    message_count: 262
  custom_data:
    mdp: '"gridworld:8"'
    true_reward_seed: '7'
    true_theta: '[62.509547, 89.72138, 77.568569, 22.520719, 30.016628, 87.355345, 0.52653, 82.122842, 79.706943, 46.793495, 30.303243, 27.842561, 25.486959, 44.507631, 50.454826, 55.349735, 99.550028, 79.266192, 62.217923, 98.896015, 21.53087, 16.021203, 61.25396, 4.394201, 3.568028, 51.488882, 46.620603, 91.716777, 62.922625, 51.411765, 49.687344, 24.751492, 1.179403, 19.240214, 69.203212, 20.060672, 36.953631, 0.373424, 83.004773, 15.446108, 26.75993, 88.033215, 50.979081, 84.715025, 63.971717, 74.177095, 9.149561, 54.114382, 50.777224, 87.133938, 36.126406, 59.818407, 5.925164, 38.76318, 32.303635, 15.019973, 81.63381, 37.944617, 97.874788, 58.999169, 60.505625, 63.799658, 67.645024, 15.078802]'
  ros_distro: jazzy
