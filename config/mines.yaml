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
    # Error of a wall's line fit that repeats from scan to scan (see config/radish.yaml). These
    # rooms are full of furniture: most lines are under 1 m, and the walls bend by a few
    # centimetres between their pieces, which tilts a short piece by degrees. line_roughness
    # gives each segment end that offset across the line (a 0.3 m piece: ±6.7° in angle, a 2 m
    # wall: ±1°); the floor covers the rest. With these the NIS per degree of freedom is 1.02
    # (exp2) and 0.91 (exp1).
    ekf.line_roughness: 0.025   # m, standard deviation of each segment end across its line
    ekf.line_noise_alpha: 0.03  # rad, added to every observed line's angle
    ekf.line_noise_r: 0.1       # m, added to every observed line's distance
    # The logs stamp a scan after it was taken: at offset 0 the matched lines' angle
    # innovations follow the rotation rate (+1.6° on average above 0.6 rad/s on exp2, as if
    # taken 38 ms before the stamp). -0.067 s, the 240° sweep of the 10 Hz URG, halves that
    # and keeps both runs' final-map passes (exp1's was lost at 0).
    scan_time_offset: -0.067    # s
    laser_frame: 'laser'
    # One encoder reading a scan: the motion during a sweep is not observed. Measured with it on
    # (six neighbouring settings): exp2 0 doubled-wall pairs either way, axis share 0.58
    # against 0.49, but exp1 1.3 pairs against 0.67 and axis share 0.43 against 0.52.
    deskew: false
