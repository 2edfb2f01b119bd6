# The bundled simulated run (bags/sim_loop, ekf_slam_ros.core.sim defaults): TurtleBot3-like
# base and a 360-beam lidar. The filter's noise is the simulator's truth.
/**/ekf_slam:               # the node in any namespace (a plain ekf_slam: is the root one only)
  ros__parameters:
    control_source: 'joint_states'
    wheel_radius: 0.033         # m
    wheel_separation: 0.160     # m
    motion_noise_k: 2.5e-5      # m, the simulator's encoder noise
    laser_frame: 'laser'
