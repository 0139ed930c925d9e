"""Launch change_node with config/change_node.yaml (ROS 2 installs that have `launch`).

    ros2 launch objcd_ros change_node.launch.py [params_file:=...] [namespace:=...] [map_bag:=...]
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
        DeclareLaunchArgument("map_bag", default_value="", description="rosbag2 with map keyframes"),
        LifecycleNode(
            package="objcd_ros", executable="change_node", name="change_node",
            namespace=LaunchConfiguration("namespace"), output="screen",
            parameters=[LaunchConfiguration("params_file"), {"map_bag": LaunchConfiguration("map_bag")}],
        ),
    ])
