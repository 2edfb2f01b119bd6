# Mines ParisTech corridor runs (Hokuyo URG-04LX, real wheel encoders), as imported by
# `ekf_slam_import mines`.
ekf_slam:
  ros__parameters:
    control_source: 'joint_states'
    left_wheel_joint: 'wheel_left_joint'
    right_wheel_joint: 'wheel_right_joint'
    wheel_radius: 0.077         # m
    wheel_separation: 0.33      # m
    laser_x: 0.145              # m, the URG-04LX sits 145 mm ahead of the axle (BreezySLAM's Mines laser model)
    motion_noise_k: 0.001       # m, wheel travel variance per metre travelled
    laser_frame: 'laser'
