cmake_minimum_required(VERSION 3.16)
project(tf2_msgs C CXX)

# tf2_msgs/msg/TFMessage for a venv without ROS apt packages (no tf2_msgs
# wheel exists): the same one-line definition as the real package, so the
# same type and type hash; tools/setup_venv.sh builds it into the venv prefix.
# On a full ROS 2 install the real tf2_msgs package is used (COLCON_IGNORE
# keeps colcon from building this one).
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
