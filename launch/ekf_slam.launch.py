# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Launch the ekf_slam node with the package's parameters file.

Usage (ROS 2 Jazzy with ros2launch installed)::

    ros2 launch ekf_slam_ros ekf_slam.launch.py
    ros2 launch ekf_slam_ros ekf_slam.launch.py use_sim_time:=true params_file:=/path/my.yaml
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description():
    """Return the launch description: the node, its params file and use_sim_time."""
    default_params = os.path.join(get_package_share_directory('ekf_slam_ros'), 'config',
                                  'ekf_slam.yaml')
    use_sim_time = LaunchConfiguration('use_sim_time')
    params_file = LaunchConfiguration('params_file')
    return LaunchDescription([
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='Use the /clock topic (bag playback, simulation).'),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='Parameters file of the ekf_slam node.'),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='Logging level of the node.'),
        Node(
            package='ekf_slam_ros',
            executable='ekf_slam_node',
            name='ekf_slam',
            output='screen',
            emulate_tty=True,
            parameters=[params_file,
                        {'use_sim_time': ParameterValue(use_sim_time, value_type=bool)}],
            ros_arguments=['--log-level', LaunchConfiguration('log_level')],
        ),
    ])
