# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Line-landmark EKF SLAM for differential-drive robots, as a ROS 2 package."""

import os

# The filter works on many small matrices, where a multi-threaded BLAS only adds thread
# hand-offs (measured: the 1000-landmark update is ~6x slower with OpenBLAS threads). One
# thread unless the user chose otherwise; this must happen before numpy is first imported.
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')
del _var
