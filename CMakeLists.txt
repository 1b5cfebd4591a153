cmake_minimum_required(VERSION 3.16)
project(femtrack C CXX)

# Build the femtrack interfaces (Python module `femtrack.msg`) and, unless
# switched off, install the pure Python packages femtrack_core and femtrack_ros.
# tools/setup_venv.sh builds into a venv with this OFF (pip installs them
# editable there); a colcon build on a full ROS 2 install leaves it ON.
option(FEMTRACK_INSTALL_PYTHON_PACKAGES
  "Install femtrack_core and femtrack_ros with ament_python_install_package" ON)

find_package(ament_cmake REQUIRED)
find_package(ament_cmake_python REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

# rosidl takes the interface kind from the parent folder name (msg).
set(msg_files
  "msg_defs/msg/XRayCalibration.msg"
  "msg_defs/msg/Landmark.msg"
  "msg_defs/msg/Landmarks.msg"
  "msg_defs/msg/Silhouette.msg"
  "msg_defs/msg/TrackerState.msg"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  DEPENDENCIES std_msgs geometry_msgs
)
ament_export_dependencies(rosidl_default_runtime)

if(FEMTRACK_INSTALL_PYTHON_PACKAGES)
  # Not named `femtrack`: that Python package is the generated interface module.
  ament_python_install_package(femtrack_core)
  ament_python_install_package(femtrack_ros)

  # `ros2 run femtrack femtrack ...` (the same entry point as the pip console script).
  set(_femtrack_cli "${CMAKE_CURRENT_BINARY_DIR}/femtrack_cli/femtrack")
  file(WRITE "${_femtrack_cli}"
    "#!/usr/bin/env python3\nimport sys\n\nfrom femtrack_ros.cli import main\n\nsys.exit(main())\n")
  # `ros2 run femtrack femtrack_node` (the lifecycle node, as `femtrack node`).
  set(_femtrack_node "${CMAKE_CURRENT_BINARY_DIR}/femtrack_cli/femtrack_node")
  file(WRITE "${_femtrack_node}"
    "#!/usr/bin/env python3\nimport sys\n\nfrom femtrack_ros.node import main\n\nsys.exit(main(sys.argv))\n")
  install(PROGRAMS "${_femtrack_cli}" "${_femtrack_node}" DESTINATION lib/${PROJECT_NAME})
  # `ros2 launch femtrack femtrack.launch.py`; the params file, RViz2 config and Foxglove layout.
  install(FILES femtrack_ros/femtrack_node.yaml config/femtrack.rviz config/femtrack.foxglove.json
    DESTINATION share/${PROJECT_NAME}/config)
  install(FILES launch/femtrack.launch.py DESTINATION share/${PROJECT_NAME}/launch)
endif()

if(BUILD_TESTING)
  find_package(ament_cmake_pytest REQUIRED)
  ament_add_pytest_test(femtrack_tests tests
    WORKING_DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}"
    TIMEOUT 600
  )
endif()

ament_package()
