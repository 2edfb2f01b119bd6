# Radish CARMEN logs (180-degree SICK-class laser at the robot origin, odometry input), as
# imported by `ekf_slam_import carmen`. One file for every Radish log: it holds physical
# quantities (noise, gates, line thresholds), nothing tuned per place or per stamp.
ekf_slam:
  ros__parameters:
    control_source: 'odom'      # CARMEN logs carry odometry poses, not wheel encoders
    wheel_separation: 0.33      # m, Pioneer-class base: sets how turns map to wheel travel
    motion_noise_k: 0.001       # m, wheel travel variance per metre travelled
    laser_frame: 'laser'
