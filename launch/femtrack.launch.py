"""Launch the femtrack node on a full ROS 2 Jazzy install; optionally replay a bag and open RViz2.

::

    ros2 launch femtrack femtrack.launch.py                                # the node in /femtrack
    ros2 launch femtrack femtrack.launch.py bag:=/path/to/bags/demo rviz:=true
    ros2 launch femtrack femtrack.launch.py namespace:=/knee1 params_file:=my_params.yaml

The node is ``femtrack_node`` (a lifecycle node that configures and activates
itself, ``autostart``), with the parameters of ``params_file`` (default: the
installed ``config/femtrack_node.yaml``, every parameter at its default) and
``mode``. ``bag`` replays a bag with ``femtrack bag play`` (its topics keep the
recorded names, ``/femtrack/...``: a node in another namespace needs a bag
recorded there). ``rviz`` opens RViz2 with ``config/femtrack.rviz`` (RViz2 is not
a dependency of the package: install ``ros-jazzy-rviz2``).

Not runnable in the pip-only venv (launch and launch_ros have no wheels):
there, start ``femtrack node`` and ``femtrack bag play`` in two terminals.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    share = FindPackageShare("femtrack")
    arguments = [
        DeclareLaunchArgument("namespace", default_value="/femtrack",
                              description="namespace of the node and its topics"),
        DeclareLaunchArgument("params_file", default_value=PathJoinSubstitution([share, "config",
                                                                                  "femtrack_node.yaml"]),
                              description="ROS params file of femtrack_node"),
        DeclareLaunchArgument("mode", default_value="default", description="tracking mode: default or paper"),
        DeclareLaunchArgument("bag", default_value="", description="bag to replay into the node (empty: none)"),
        DeclareLaunchArgument("rviz", default_value="false", description="open RViz2 with config/femtrack.rviz"),
    ]
    node = Node(
        package="femtrack",
        executable="femtrack_node",
        name="femtrack_node",
        namespace=LaunchConfiguration("namespace"),
        parameters=[LaunchConfiguration("params_file"), {"mode": LaunchConfiguration("mode")}],
        output="screen",
    )
    player = ExecuteProcess(
        cmd=["ros2", "run", "femtrack", "femtrack", "bag", "play", LaunchConfiguration("bag")],
        condition=IfCondition(PythonExpression(["'", LaunchConfiguration("bag"), "' != ''"])),
        output="screen",
    )
    rviz = Node(
        package="rviz2",
        executable="rviz2",
        arguments=["-d", PathJoinSubstitution([share, "config", "femtrack.rviz"])],
        condition=IfCondition(LaunchConfiguration("rviz")),
    )
    return LaunchDescription([*arguments, node, player, rviz])
