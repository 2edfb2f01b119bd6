# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Line-landmark EKF SLAM for differential-drive robots, as a ROS 2 package."""
