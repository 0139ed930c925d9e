"""Launch change_node with a parameter file (ROS 2 installs that have `launch`).

    ros2 launch objcd_ros change_node.launch.py [params_file:=my.yaml] [namespace:=cam0]

The node configures and activates itself (`autostart: true` in the file); set it
to false to let a lifecycle manager drive the transitions.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode


def generate_launch_description() -> LaunchDescription:
    default_params = os.path.join(get_package_share_directory("objcd_ros"), "config", "change_node.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="ROS 2 parameter file of change_node"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node"),
        LifecycleNode(
            package="objcd_ros", executable="change_node", name="change_node",
            namespace=LaunchConfiguration("namespace"), output="screen",
            parameters=[LaunchConfiguration("params_file")],
        ),
    ])
