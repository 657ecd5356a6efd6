"""Launch simulator, controller and recorder (full ROS 2 installs: `ros2 launch slip_bringup demo.launch.py`).

Arguments: controller:=nlqr-p2 models_dir:=/path/to/models bag_dir:=bags/run record:=true steps:=0.
On machines without ros2launch (ROS 2 from PyPI) `slip demo` starts the same executables.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from slip_core.artifacts.files import default_models_dir


def generate_launch_description() -> LaunchDescription:
    """Return the demo launch description."""
    params = os.path.join(get_package_share_directory("slip_bringup"), "config", "slip.yaml")
    arg = LaunchConfiguration
    return LaunchDescription([
        DeclareLaunchArgument("controller", default_value="nlqr-p2"),
        DeclareLaunchArgument("models_dir", default_value=default_models_dir()),
        DeclareLaunchArgument("bag_dir", default_value="bags/launch-run"),
        DeclareLaunchArgument("record", default_value="true"),
        DeclareLaunchArgument("steps", default_value="0"),
        Node(package="slip_controller_node", executable="slip_controller", name="slip_controller",
             parameters=[params, {"controller": arg("controller"), "models_dir": arg("models_dir")}]),
        Node(package="slip_sim_node", executable="slip_sim", name="slip_sim",
             parameters=[params, {"steps": arg("steps")}]),
        Node(package="slip_bringup", executable="slip_recorder", name="slip_recorder",
             parameters=[params, {"bag_dir": arg("bag_dir")}], condition=IfCondition(arg("record"))),
    ])
