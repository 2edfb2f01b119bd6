# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""ROS-free EKF-SLAM core: numpy, scipy and OpenCV only, never rclpy or rosbags."""
