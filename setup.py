# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Build script of the ekf_slam_ros ament_python package."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'ekf_slam_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ekf_slam_ros maintainers',
    maintainer_email='maintainers@ekf-slam-ros.invalid',
    description='Line-landmark EKF SLAM for differential-drive robots with a 2D lidar.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'ekf_slam_node = ekf_slam_ros.node:main',
            'ekf_slam_echo = ekf_slam_ros.echo:main',
            'ekf_slam_replay = ekf_slam_ros.replay:main',
            'ekf_slam_import = ekf_slam_ros.importers:main',
            'ekf_slam_eval = ekf_slam_ros.evaluation:main',
            'ekf_slam_bench = ekf_slam_ros.bench:main',
        ],
    },
)
