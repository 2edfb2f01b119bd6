# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Tests of the ground-truth simulator: geometry, noise statistics, controller, determinism."""

from __future__ import annotations

import math

from ekf_slam_ros.core.motion import predict_pose, wrap_angle
from ekf_slam_ros.core.sim import (
    cast_rays, default_waypoints, default_world, EncoderConfig, LaserConfig, rectangle,
    RobotConfig, room_tour_waypoints, segment_lines, SimConfig, simulate, simulate_scan,
    World,
)
import numpy as np
import pytest

QUIET_LASER = LaserConfig(range_std=0.0)


def test_same_seed_same_run_other_seed_other_run():
    config = SimConfig(duration=20.0, laser=LaserConfig(missing_prob=0.05, clutter_rate=2.0,
                                                        bearing_std=0.003))
    a, b = simulate(config, seed=7), simulate(config, seed=7)
    c = simulate(config, seed=8)
    for name in ('control_stamps', 'true_poses', 'wheel_angles', 'scan_stamps', 'ranges'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert not np.array_equal(a.wheel_angles, c.wheel_angles)
    assert not np.array_equal(a.ranges, c.ranges)
    # The true motion does not depend on the noise.
    np.testing.assert_array_equal(a.true_poses, c.true_poses)


def test_wheel_noise_does_not_depend_on_the_laser():
    a = simulate(SimConfig(duration=10.0), seed=3)
    b = simulate(SimConfig(duration=10.0, laser=LaserConfig.sick(clutter_rate=5.0)), seed=3)
    np.testing.assert_array_equal(a.wheel_angles, b.wheel_angles)


def test_cast_rays_in_a_square_room_matches_hand_computed_ranges():
    room = rectangle(-2.0, -1.0, 3.0, 2.0)
    angles = np.array([0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi, 0.25 * math.pi,
                       math.atan2(2.0, 3.0), -0.75 * math.pi])
    expected = np.array([3.0, 2.0, 2.0, 1.0, 2.0 * math.sqrt(2.0), math.hypot(3.0, 2.0),
                         math.sqrt(2.0)])
    np.testing.assert_allclose(cast_rays(np.zeros(2), angles, room), expected, rtol=1e-12)
    # From an off-centre origin, and with a range limit.
    got = cast_rays(np.array([2.5, 1.5]), np.array([0.0, 0.5 * math.pi, math.pi]), room,
                    max_range=4.0)
    np.testing.assert_allclose(got, [0.5, 0.5, np.inf])


def test_cast_rays_hits_the_nearest_wall_and_misses_through_gaps():
    walls = np.array([[[2.0, -1.0], [2.0, 1.0]], [[1.0, -1.0], [1.0, -0.2]],
                      [[1.0, 0.2], [1.0, 1.0]]])
    got = cast_rays(np.zeros(2), np.array([0.0, math.atan2(-0.5, 1.0), math.pi]), walls)
    np.testing.assert_allclose(got, [2.0, math.hypot(1.0, 0.5), np.inf])


def test_scan_uses_the_mount_offset_and_nominal_geometry():
    world = World(rectangle(-2.0, -1.0, 3.0, 2.0))
    laser = LaserConfig(n_beams=4, angle_min=0.0, angle_increment=0.5 * math.pi,
                        range_std=0.0, range_max=10.0, mount=(0.2, 0.1, 0.5 * math.pi))
    # Robot at (1, 0.5) facing +y: the laser sits at (0.9, 0.7) facing −x.
    ranges, true_ranges = simulate_scan(np.array([1.0, 0.5, 0.5 * math.pi]), world, laser,
                                        np.random.default_rng(0))
    np.testing.assert_allclose(ranges, [2.9, 1.7, 2.1, 1.3])
    np.testing.assert_array_equal(ranges, true_ranges)


def test_segment_lines_hessian_form():
    segments = np.array([[[0.0, 2.0], [5.0, 2.0]],      # y = 2
                         [[1.0, -3.0], [1.0, 4.0]],     # x = 1
                         [[-4.0, 1.0], [-4.0, -1.0]],   # x = −4 (normal points to −x)
                         [[0.0, -2.0], [3.0, -2.0]],    # y = −2
                         [[2.0, 0.0], [0.0, 2.0]]])     # x + y = 2
    expected = np.array([[0.5 * math.pi, 2.0], [0.0, 1.0], [math.pi, 4.0],
                         [-0.5 * math.pi, 2.0], [0.25 * math.pi, math.sqrt(2.0)]])
    np.testing.assert_allclose(segment_lines(segments), expected, atol=1e-12)


def test_default_world_lines_and_collinear_walls():
    world = default_world()
    lines = world.lines()
    assert np.all(lines[:, 1] >= 0.0)
    assert np.all((lines[:, 0] > -math.pi) & (lines[:, 0] <= math.pi))
    # No wall line passes near the robot's start, where α would be ill-defined.
    assert lines[:, 1].min() > 1.0
    # Every endpoint lies on its own line.
    for seg, (alpha, r) in zip(world.segments, lines):
        np.testing.assert_allclose(seg @ [math.cos(alpha), math.sin(alpha)], r, atol=1e-12)
    unique, segment_line = world.unique_lines()
    assert len(unique) < len(world)
    # Walls sharing one infinite line in different rooms: the left-room shelf and the block's
    # bottom wall (y = 1.5), the right-room shelf and the block's top wall (y = 3.5).
    for y in (1.5, 3.5):
        on_line = [i for i, s in enumerate(world.segments) if np.all(s[:, 1] == y)]
        assert len(on_line) == 2
        assert segment_line[on_line[0]] == segment_line[on_line[1]]
        spread = np.ptp(world.segments[on_line][:, :, 0])
        assert spread > 5.0
    np.testing.assert_allclose(unique, world.lines()[np.unique(segment_line, return_index=True)
                                                     [1]])


def test_world_validation():
    World([[[0.0, 0.0], [1.0, 0.0]]])
    with pytest.raises(ValueError, match='shape'):
        World(np.zeros((3, 2)))
    with pytest.raises(ValueError, match='zero-length'):
        World([[[1.0, 1.0], [1.0, 1.0]]])


@pytest.mark.parametrize('kwargs', [
    {'duration': 0.0}, {'control_rate': 50.0, 'scan_rate': 7.0}, {'scan_rate': -1.0},
    {'initial_pose': (0.0, 0.0)}, {'waypoints': ()}, {'control_rate': 5.0, 'scan_rate': 10.0},
])
def test_sim_config_validation(kwargs):
    with pytest.raises(ValueError):
        SimConfig(**kwargs)


@pytest.mark.parametrize('cls, kwargs', [
    (LaserConfig, {'range_max': 0.1}), (LaserConfig, {'missing_prob': 1.0}),
    (LaserConfig, {'n_beams': 400}), (LaserConfig, {'range_std': -0.01}),
    (LaserConfig, {'mount': (0.0, 0.0)}), (EncoderConfig, {'k': -1.0}),
    (EncoderConfig, {'ticks_per_rev': 2.5}), (RobotConfig, {'wheel_separation': 0.0}),
    (RobotConfig, {'min_speed_fraction': 0.0}),
])
def test_part_config_validation(cls, kwargs):
    with pytest.raises(ValueError):
        cls(**kwargs)


def test_wheel_noise_matches_the_filter_model():
    k = 1e-4
    run = simulate(SimConfig(duration=400.0, control_rate=50.0, encoder=EncoderConfig(k=k)),
                   seed=11)
    true = run.true_wheel_travel[1:]
    error = run.wheel_travel[1:] - true
    # The controller never drives a wheel backwards; a wheel at rest measures no noise.
    assert np.all(true >= 0.0)
    assert np.all(error[true == 0.0] == 0.0)
    moving = np.all(true > 0.0, axis=1)
    # Normalised by the model's std the errors are standard normal, whatever |Δs| was.
    z = error[moving] / np.sqrt(k * true[moving])
    n = z.shape[0]
    assert n > 15000
    var = z.var(axis=0)
    # The sample variance of n normals has std sqrt(2/n) ≈ 0.01: 5σ bounds.
    np.testing.assert_allclose(var, 1.0, atol=5.0 * math.sqrt(2.0 / n))
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=5.0 / math.sqrt(n))
    assert abs(np.corrcoef(z.T)[0, 1]) < 5.0 / math.sqrt(n)
    # Variance grows with the travel: corner steps travel less than straight ones.
    short = np.abs(true[:, 0]) < np.quantile(np.abs(true[:, 0]), 0.1)
    assert error[short, 0].var() < 0.5 * error[~short, 0].var()
    # The cumulative angles carry exactly the measured travel.
    travel = np.diff(run.wheel_angles, axis=0) * run.config.robot.wheel_radius
    np.testing.assert_allclose(travel, run.wheel_travel[1:], atol=1e-12)
    np.testing.assert_array_equal(run.wheel_angles[0], [0.0, 0.0])


def test_encoder_quantisation():
    ticks = 4096
    run = simulate(SimConfig(duration=10.0, encoder=EncoderConfig(ticks_per_rev=ticks)),
                   seed=1)
    tick = 2.0 * math.pi / ticks
    counts = run.wheel_angles / tick
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    exact = np.cumsum(run.wheel_travel, axis=0) / run.config.robot.wheel_radius
    assert np.max(np.abs(run.wheel_angles - exact)) <= 0.5 * tick + 1e-12


def test_true_motion_agrees_with_the_filter_motion_model():
    run = simulate(SimConfig(duration=30.0, encoder=EncoderConfig(k=0.0)), seed=0)
    b = run.config.robot.wheel_separation
    # With k = 0 the measured travel is the true travel.
    np.testing.assert_array_equal(run.wheel_travel, run.true_wheel_travel)
    for i in range(1, len(run.true_poses)):
        predicted = predict_pose(run.true_poses[i - 1], *run.true_wheel_travel[i], b)
        # Midpoint vs exact arc: at most Δs·Δθ²/24 ≈ 7e-8 m per step at these rates.
        np.testing.assert_allclose(predicted[:2], run.true_poses[i, :2], rtol=0, atol=1e-7)
        assert abs(wrap_angle(predicted[2] - run.true_poses[i, 2])) < 1e-12


def test_robot_reaches_its_waypoints_and_closes_the_loop():
    config = SimConfig(duration=200.0)
    run = simulate(config, seed=0)
    xy = run.true_poses[:, :2]
    tol = config.robot.waypoint_tolerance
    # Waypoints are reached in order, lap after lap.
    waypoints = np.array(default_waypoints())
    i, reached = 0, []
    for lap in range(2):
        for w in waypoints:
            d = np.linalg.norm(xy[i:] - w, axis=1)
            close = np.flatnonzero(d <= tol + 1e-9)
            assert close.size, f'waypoint {w} of lap {lap} never reached'
            i += int(close[0])
            reached.append(i)
    assert reached == sorted(reached)
    # The waypoint polygon is 19 m long; the robot cuts its corners a little, at ≤ 0.2 m/s.
    end = reached[len(waypoints) - 1]
    lap_length = np.sum(np.linalg.norm(np.diff(xy[:end + 1], axis=0), axis=1))
    assert 18.0 < lap_length < 19.0
    lap_time = run.control_stamps[end] - run.control_stamps[0]
    assert lap_length / config.robot.speed <= lap_time < 1.2 * lap_length / config.robot.speed
    # The loop closes at the start and the heading turned by 2π per lap.
    assert np.linalg.norm(xy[end]) <= tol
    turned = np.sum(wrap_angle(np.diff(run.true_poses[:end, 2])))
    assert abs(turned - 2.0 * math.pi) < 0.3
    # Never into a wall.
    assert run.world.distance_to_walls(xy).min() > 0.5
    # Speeds within limits.
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) * config.control_rate
    assert speed.max() <= config.robot.speed + 1e-9


def test_room_tour_visits_both_rooms_and_ends():
    config = SimConfig(waypoints=room_tour_waypoints(), loop=False, duration=500.0)
    run = simulate(config, seed=0)
    xy = run.true_poses[:, :2]
    assert xy[:, 0].min() < -4.0 and xy[:, 0].max() > 4.0
    assert run.control_stamps[-1] < config.duration
    assert np.linalg.norm(xy[-1]) <= config.robot.waypoint_tolerance + 1e-9
    assert run.world.distance_to_walls(xy).min() > 0.5


def test_scan_rate_and_stamps():
    config = SimConfig(duration=10.0, control_rate=100.0, scan_rate=10.0)
    run = simulate(config, seed=0)
    assert run.control_stamps.shape == (1001,)
    np.testing.assert_allclose(np.diff(run.control_stamps), 0.01)
    np.testing.assert_array_equal(run.scan_index, np.arange(0, 1001, 10))
    np.testing.assert_allclose(np.diff(run.scan_stamps), 0.1)
    np.testing.assert_array_equal(run.scan_poses, run.true_poses[run.scan_index])
    assert run.ranges.shape == (101, 360)
    steps = list(run.steps())
    assert len(steps) == 1001
    with_scan = [i for i, s in enumerate(steps) if s.ranges is not None]
    np.testing.assert_array_equal(with_scan, run.scan_index)
    np.testing.assert_array_equal(steps[20].ranges, run.ranges[2])
    np.testing.assert_array_equal(steps[5].wheel_angles, run.wheel_angles[5])


def test_range_noise_statistics_and_true_ranges():
    std = 0.02
    run = simulate(SimConfig(duration=20.0, laser=LaserConfig(range_std=std)), seed=4)
    for pose, true in zip(run.scan_poses[::10], run.true_ranges[::10]):
        quiet, _ = simulate_scan(pose, run.world, QUIET_LASER, np.random.default_rng(0))
        np.testing.assert_array_equal(quiet, true)
    both = np.isfinite(run.ranges) & np.isfinite(run.true_ranges)
    assert both.sum() > 10000
    err = run.ranges[both] - run.true_ranges[both]
    assert abs(err.std() / std - 1.0) < 0.05
    assert abs(err.mean()) < 5.0 * std / math.sqrt(err.size)


def test_missing_returns_are_inf_and_out_of_range_is_inf():
    laser = LaserConfig(missing_prob=0.3, range_std=0.0)
    run = simulate(SimConfig(duration=20.0, laser=laser), seed=5)
    seen = np.isfinite(run.true_ranges)
    # The world is bigger than the LDS range: some beams see nothing at all.
    assert np.any(~seen)
    assert np.all(np.isposinf(run.ranges[~seen]))
    missing = ~np.isfinite(run.ranges[seen])
    assert np.all(np.isposinf(run.ranges[seen][missing]))
    assert abs(missing.mean() - 0.3) < 0.02
    finite = run.ranges[np.isfinite(run.ranges)]
    assert finite.min() >= run.range_min and finite.max() <= run.range_max
    # Without missing returns every beam that sees a wall returns a range (noise is small
    # compared with the distance to range_max here).
    clean = simulate(SimConfig(duration=20.0), seed=5)
    near = clean.true_ranges < clean.range_max - 0.1
    assert np.all(np.isfinite(clean.ranges[near]))


def test_clutter_is_short_of_the_wall():
    laser = LaserConfig(range_std=0.0, clutter_rate=4.0)
    run = simulate(SimConfig(duration=20.0, laser=laser), seed=6)
    differs = run.ranges != run.true_ranges
    per_scan = differs.sum(axis=1)
    assert abs(per_scan.mean() - 4.0) < 0.6
    cluttered = run.ranges[differs]
    assert np.all(cluttered < np.where(np.isfinite(run.true_ranges[differs]),
                                       run.true_ranges[differs], run.range_max))
    assert np.all(cluttered >= run.range_min)


def test_bearing_noise_moves_hits_along_the_wall():
    laser = LaserConfig(range_std=0.0, bearing_std=0.01)
    run = simulate(SimConfig(duration=5.0, laser=laser), seed=2)
    both = np.isfinite(run.ranges) & np.isfinite(run.true_ranges)
    diff = run.ranges[both] - run.true_ranges[both]
    assert np.mean(diff != 0.0) > 0.9
    # A 0.01 rad jitter at a few metres moves a hit by centimetres, not metres.
    assert np.median(np.abs(diff)) < 0.05


def test_sick_laser_geometry():
    laser = LaserConfig.sick()
    angles = laser.beam_angles()
    assert angles.shape == (181,)
    np.testing.assert_allclose([angles[0], angles[-1]], [-0.5 * math.pi, 0.5 * math.pi])
    run = simulate(SimConfig(duration=2.0, laser=laser), seed=0)
    assert run.ranges.shape[1] == 181
    assert (run.angle_min, run.angle_increment, run.range_max) == (
        laser.angle_min, laser.angle_increment, 8.0)
    # Facing +x from the origin the middle beam hits the right partition at x = 3.
    assert abs(run.true_ranges[0, 90] - 3.0) < 1e-9


def test_dead_reckoning_from_the_encoders_is_consistent_with_the_motion_model():
    # Monte Carlo over independent seeds: dead reckoning from the measured wheel angles with
    # the filter's own motion model and Q; the mean pose NEES at the end must be χ²(3)/N.
    from scipy.stats import chi2

    from ekf_slam_ros.core.motion import motion_jacobians, motion_noise, propagate_covariance

    config = SimConfig(duration=15.0, control_rate=50.0, scan_rate=1.0,
                       laser=LaserConfig(n_beams=2, range_std=0.0))
    runs = 80
    nees = np.empty(runs)
    for seed in range(runs):
        run = simulate(config, seed=seed)
        b = run.config.robot.wheel_separation
        k = run.config.encoder.k
        travel = np.diff(run.wheel_angles, axis=0) * run.config.robot.wheel_radius
        pose = np.array(run.config.initial_pose)
        P = np.zeros((3, 3))
        for ds_l, ds_r in travel:
            F_x, F_u = motion_jacobians(pose, ds_l, ds_r, b)
            propagate_covariance(P, F_x, F_u, motion_noise(ds_l, ds_r, k))
            pose = predict_pose(pose, ds_l, ds_r, b)
        err = pose - run.true_poses[-1]
        err[2] = wrap_angle(err[2])
        nees[seed] = err @ np.linalg.solve(P, err)
    # The end of the run is past the first corner, so heading error has grown into x/y.
    assert run.true_poses[-1, 2] > 1.0
    low, high = chi2.ppf([0.005, 0.995], 3 * runs) / runs
    assert low < nees.mean() < high, f'mean NEES {nees.mean():.2f} outside [{low:.2f}, {high:.2f}]'


def test_range_limit_applies_after_the_noise():
    # A wall 5 mm beyond range_max, 1 cm range noise: Φ(−0.5) ≈ 31 % of the returns land
    # inside the range (as on a real scanner); the noise-free range is out of range.
    laser = LaserConfig(n_beams=50, angle_min=-0.0025, angle_increment=1e-4, range_max=3.0,
                        range_std=0.01)
    world = World([[[3.005, -1.0], [3.005, 1.0]]])
    rng = np.random.default_rng(0)
    scans = [simulate_scan(np.zeros(3), world, laser, rng) for _ in range(40)]
    ranges = np.array([s[0] for s in scans])
    assert np.all(np.isposinf([s[1] for s in scans]))
    inside = np.isfinite(ranges)
    assert abs(inside.mean() - 0.3085) < 0.05
    assert np.all((ranges[inside] > 2.95) & (ranges[inside] <= 3.0))
