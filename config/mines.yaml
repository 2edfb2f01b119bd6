# Mines ParisTech corridor runs (Hokuyo URG-04LX, real wheel encoders), as imported by
# `ekf_slam_import mines`.
/**/ekf_slam:               # the node in any namespace (a plain ekf_slam: is the root one only)
  ros__parameters:
    control_source: 'joint_states'
    left_wheel_joint: 'wheel_left_joint'
    right_wheel_joint: 'wheel_right_joint'
    wheel_radius: 0.077         # m
    wheel_separation: 0.33      # m
    motion_noise_k: 0.001       # m, wheel travel variance per metre travelled
    lines.range_std_per_m: 0.01 # m/m, URG-04LX datasheet: ±1 % of the range beyond 1 m
    # Error of a wall's line fit that repeats from scan to scan (see config/radish.yaml): with
    # it the map of exp2 has 10 doubled-wall pairs (near-parallel, 5-30 cm apart, overlapping)
    # instead of 199.
    ekf.line_noise_alpha: 0.01  # rad, added to every observed line's angle
    ekf.line_noise_r: 0.03      # m, added to every observed line's distance
    # The logs stamp a scan after it was taken: at offset 0 the matched lines' angle
    # innovations follow the rotation rate (+1.6° on average above 0.6 rad/s on exp2, as if
    # taken 38 ms before the stamp). -0.067 s, the 240° sweep of the 10 Hz URG, halves that
    # and keeps both runs' final-map passes (exp1's was lost at 0).
    scan_time_offset: -0.067    # s
    laser_frame: 'laser'
    # One encoder reading a scan: the motion during a sweep is not observed. Measured with it on
    # (six neighbouring settings): exp1 7.7 doubled-wall pairs either way, exp2 3.3 against 5.0
    # but with less straight corridors (axis share 0.27 against 0.44).
    deskew: false
