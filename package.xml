<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>femtrack</name>
  <version>0.1.0</version>
  <description>
    Femur pose and shape tracking from biplane X-ray fluoroscopy with a statistical
    shape model: a pure Python core (femtrack_core), an rclpy layer (femtrack_ros)
    and the femtrack custom messages (femtrack.msg).
  </description>
  <maintainer email="femtrack@example.com">femtrack maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>ament_cmake_python</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <!-- interfaces referenced by msg_defs/msg/*.msg -->
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <!-- /tf; the venv builds msg_defs/tf2_msgs instead (no wheel) -->
  <exec_depend>tf2_msgs</exec_depend>
  <!-- launch/femtrack.launch.py (RViz2, optional, is not a dependency) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-skimage</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- trimesh has only a pip rosdep key; mcap and mcap-ros2-support have none
       (pip install them by hand, see README.md) -->
  <exec_depend>python3-trimesh-pip</exec_depend>

  <test_depend>ament_cmake_pytest</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
