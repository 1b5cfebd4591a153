rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 1000000000
  starting_time:
    nanoseconds_since_epoch: 1699999999500000000
  message_count: 21
  topics_with_message_count:
    - topic_metadata:
        name: /femtrack/view_a/image
        type: sensor_msgs/msg/Image
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 50
            reliability: reliable
            durability: volatile
            deadline:
              sec: 0
              nsec: 0
            lifespan:
              sec: 0
              nsec: 0
            liveliness: system_default
            liveliness_lease_duration:
              sec: 0
              nsec: 0
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
      message_count: 6
    - topic_metadata:
        name: /femtrack/view_b/image
        type: sensor_msgs/msg/Image
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 50
            reliability: reliable
            durability: volatile
            deadline:
              sec: 0
              nsec: 0
            lifespan:
              sec: 0
              nsec: 0
            liveliness: system_default
            liveliness_lease_duration:
              sec: 0
              nsec: 0
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
      message_count: 6
    - topic_metadata:
        name: /femtrack/view_a/calibration
        type: femtrack/msg/XRayCalibration
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 1
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 0
              nsec: 0
            lifespan:
              sec: 0
              nsec: 0
            liveliness: system_default
            liveliness_lease_duration:
              sec: 0
              nsec: 0
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_d81e2334fef730558ffd65e74704c189b6d82a0a16d3a63f20cf08f411bbe79a
      message_count: 1
    - topic_metadata:
        name: /femtrack/view_b/calibration
        type: femtrack/msg/XRayCalibration
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 1
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 0
              nsec: 0
            lifespan:
              sec: 0
              nsec: 0
            liveliness: system_default
            liveliness_lease_duration:
              sec: 0
              nsec: 0
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_d81e2334fef730558ffd65e74704c189b6d82a0a16d3a63f20cf08f411bbe79a
      message_count: 1
    - topic_metadata:
        name: /femtrack/landmarks
        type: femtrack/msg/Landmarks
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 50
            reliability: reliable
            durability: volatile
            deadline:
              sec: 0
              nsec: 0
            lifespan:
              sec: 0
              nsec: 0
            liveliness: system_default
            liveliness_lease_duration:
              sec: 0
              nsec: 0
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_2ffcb5f26201ecd554d65ca5e835d1b4ca359436ee79fdff848a2e24782c1185
      message_count: 1
    - topic_metadata:
        name: /femtrack/ground_truth/pose
        type: geometry_msgs/msg/PoseStamped
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 100
            reliability: reliable
            durability: volatile
            deadline:
              sec: 0
              nsec: 0
            lifespan:
              sec: 0
              nsec: 0
            liveliness: system_default
            liveliness_lease_duration:
              sec: 0
              nsec: 0
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
      message_count: 6
  compression_format: ''
  compression_mode: ''
  relative_file_paths:
    - demo_0.mcap
  files:
    - path: demo_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1699999999500000000
      duration:
        nanoseconds: 1000000000
      message_count: 21
  custom_data: ~
  ros_distro: jazzy
