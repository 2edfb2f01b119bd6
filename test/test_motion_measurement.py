# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Finite-difference checks of the motion and measurement Jacobians (seed §1, §2, §5)."""

from __future__ import annotations

from ekf_slam_ros.core.measurement import line_to_map, predict_lines
from ekf_slam_ros.core.motion import (
    compose_motion, compose_pose, dead_reckon, motion_jacobians, motion_noise, predict_pose,
    propagate_composed, propagate_covariance, relative_pose, sweep_motion, twist_between,
    wheel_travel_from_pose_delta, wrap_angle)
import numpy as np
import pytest

EPS = 1e-6
B = 0.45
MOUNTS = [np.zeros(3), np.array([0.2, -0.05, 0.3]), np.array([-0.15, 0.1, np.pi])]


def numeric_jacobian(f, x0, angle_rows=()):
    """Central differences of f at x0; rows in angle_rows are wrapped differences."""
    x0 = np.asarray(x0, dtype=float)
    cols = []
    for i in range(x0.shape[0]):
        dx = np.zeros_like(x0)
        dx[i] = EPS
        d = np.asarray(f(x0 + dx), dtype=float) - np.asarray(f(x0 - dx), dtype=float)
        for r in angle_rows:
            d[r] = wrap_angle(d[r])
        cols.append(d / (2.0 * EPS))
    return np.column_stack(cols)


@pytest.mark.parametrize('pose, u', [
    (np.array([1.0, -2.0, 0.3]), (0.10, 0.12)),
    (np.array([0.0, 0.0, 3.1]), (-0.05, 0.07)),      # spin, heading across ±π
    (np.array([-4.0, 2.0, -1.2]), (-0.2, -0.18)),    # backwards
    (np.array([0.5, 0.5, 2.0]), (0.0, 0.0)),         # standstill
])
def test_motion_jacobians_match_finite_differences(pose, u):
    F_x, F_u = motion_jacobians(pose, *u, B)
    num_x = numeric_jacobian(lambda p: predict_pose(p, *u, B), pose, angle_rows=(2,))
    num_u = numeric_jacobian(lambda uu: predict_pose(pose, uu[0], uu[1], B), np.array(u),
                             angle_rows=(2,))
    np.testing.assert_allclose(F_x, num_x, atol=1e-7)
    np.testing.assert_allclose(F_u, num_u, atol=1e-7)


def test_predict_pose_straight_and_arc():
    straight = predict_pose(np.array([1.0, 1.0, np.pi / 2]), 0.5, 0.5, B)
    np.testing.assert_allclose(straight, [1.0, 1.5, np.pi / 2], atol=1e-12)
    # A spin in place changes only the heading, by (Δs_r − Δs_l)/b.
    spin = predict_pose(np.zeros(3), -0.1, 0.1, B)
    np.testing.assert_allclose(spin, [0.0, 0.0, 0.2 / B], atol=1e-12)


def test_motion_noise_and_covariance_propagation_match_dense_form():
    rng = np.random.default_rng(3)
    Q = motion_noise(-0.3, 0.2, 0.01)
    np.testing.assert_allclose(Q, np.diag([0.003, 0.002]))
    n = 3 + 2 * 4
    A = rng.normal(size=(n, n))
    P = A @ A.T
    pose = np.array([0.3, -0.2, 0.7])
    F_x, F_u = motion_jacobians(pose, 0.1, 0.15, B)
    F = np.eye(n)
    F[:3, :3] = F_x
    G = np.zeros((n, 2))
    G[:3] = F_u
    expected = F @ P @ F.T + G @ Q @ G.T
    propagate_covariance(P, F_x, F_u, Q)
    np.testing.assert_allclose(P, expected, rtol=1e-12, atol=1e-12)
    assert np.array_equal(P, P.T)


@pytest.mark.parametrize('steps', [1, 2, 7])
def test_composed_motion_equals_the_steps_one_by_one(steps):
    """compose_motion + propagate_composed give the pose and P of sequential predictions."""
    rng = np.random.default_rng(steps)
    n = 3 + 2 * 5
    A = rng.normal(size=(n, n))
    P_seq = 0.01 * A @ A.T
    P_seq = 0.5 * (P_seq + P_seq.T)
    P_comp = P_seq.copy()
    pose = np.array([0.4, -1.1, 3.05])                  # the heading crosses ±π on the way
    travels = rng.uniform(-0.02, 0.05, size=(steps, 2))
    correction = (0.003, -0.004)
    seq = pose.copy()
    for i, (ds_l, ds_r) in enumerate(travels):
        F_x, F_u = motion_jacobians(seq, ds_l, ds_r, B)
        if i == 0:                                      # the FEJ column correction, once
            F_x[0, 2] -= correction[1]
            F_x[1, 2] += correction[0]
        propagate_covariance(P_seq, F_x, F_u, motion_noise(ds_l, ds_r, 0.01))
        seq = predict_pose(seq, ds_l, ds_r, B)
    composed, F, Q = compose_motion(pose, travels, B, 0.01, first_correction=correction)
    propagate_composed(P_comp, F, Q)
    np.testing.assert_array_equal(composed, seq)        # the same float operations
    np.testing.assert_allclose(P_comp, P_seq, rtol=1e-12, atol=1e-14)
    assert np.array_equal(P_comp, P_comp.T)
    np.testing.assert_allclose(Q, Q.T, rtol=0, atol=0)


def test_composed_motion_jacobian_matches_finite_differences():
    travels = np.array([[0.05, 0.07], [-0.02, 0.04], [0.1, 0.1]])
    pose = np.array([1.0, 2.0, -3.0])
    _, F, _ = compose_motion(pose, travels, B, 0.0)
    num = numeric_jacobian(lambda p: compose_motion(p, travels, B, 0.0)[0], pose,
                           angle_rows=(2,))
    np.testing.assert_allclose(F, num, atol=1e-7)


def test_composed_motion_of_no_step_is_the_identity():
    pose, F, Q = compose_motion(np.array([1.0, 2.0, 0.5]), np.zeros((0, 2)), B, 0.01)
    np.testing.assert_array_equal(pose, [1.0, 2.0, 0.5])
    np.testing.assert_array_equal(F, np.eye(3))
    np.testing.assert_array_equal(Q, np.zeros((3, 3)))


@pytest.mark.parametrize('delta', [np.array([0.3, 0.02, 0.1]), np.array([-0.2, 0.01, -0.05]),
                                   np.array([0.0, 0.0, 0.4])])
def test_wheel_travel_inverts_prediction(delta):
    # Build a delta the midpoint model can produce exactly, then recover the wheel travel.
    ds_l, ds_r = wheel_travel_from_pose_delta(delta, B)
    moved = predict_pose(np.zeros(3), ds_l, ds_r, B)
    again = wheel_travel_from_pose_delta(moved, B)
    np.testing.assert_allclose(again, (ds_l, ds_r), atol=1e-12)
    a = np.array([1.0, 2.0, 2.5])
    np.testing.assert_allclose(relative_pose(a, compose_pose(a, moved)), moved, atol=1e-12)


def _laser(pose, mount):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return (np.array([pose[0] + c * mount[0] - s * mount[1],
                      pose[1] + s * mount[0] + c * mount[1]]), pose[2] + mount[2])


def _landmark_for_sign(pose, mount, sign):
    """Return a map line (r_w ≥ 0) whose predicted r̂ before normalisation has the given sign."""
    # r̂ = r_w − n·p_s: positive when the laser is on the map origin's side of the line,
    # negative when the line lies between the origin and the laser.
    ps, _ = _laser(pose, mount)
    alpha = np.arctan2(ps[1], ps[0]) + 0.3
    proj = float(ps @ [np.cos(alpha), np.sin(alpha)])
    assert proj > 1.2
    line = np.array([wrap_angle(alpha), proj + sign * 1.0])
    return line, float(line[1] - proj)


@pytest.mark.parametrize('mount', MOUNTS)
@pytest.mark.parametrize('sign', [1, -1])
@pytest.mark.parametrize('pose', [np.array([2.4, -1.3, 0.6]), np.array([-6.0, 4.0, -2.8])])
def test_measurement_jacobians_match_finite_differences(mount, sign, pose):
    line, r_hat = _landmark_for_sign(pose, mount, sign)
    assert np.sign(r_hat) == sign
    z_hat, H_pose, H_lm = predict_lines(pose, line[None], mount)
    assert z_hat[0, 1] >= 0.0
    assert -np.pi < z_hat[0, 0] <= np.pi
    # The normalised prediction is the same line in the laser frame.
    back, _, _ = line_to_map(pose, z_hat[0], mount)
    np.testing.assert_allclose([wrap_angle(back[0] - line[0]), back[1] - line[1]], 0.0,
                               atol=1e-12)
    num_pose = numeric_jacobian(lambda p: predict_lines(p, line[None], mount)[0][0], pose,
                                angle_rows=(0,))
    num_lm = numeric_jacobian(lambda m: predict_lines(pose, m[None], mount)[0][0], line,
                              angle_rows=(0,))
    np.testing.assert_allclose(H_pose[0], num_pose, atol=1e-6)
    np.testing.assert_allclose(H_lm[0], num_lm, atol=1e-6)


def test_predict_lines_is_vectorised_and_handles_no_landmarks():
    pose = np.array([2.1, 2.2, 0.3])
    mount = MOUNTS[1]
    lines = np.array([_landmark_for_sign(pose, mount, s)[0] for s in (1, -1, 1)])
    lines[2, 1] += 1.0
    z_hat, H_pose, H_lm = predict_lines(pose, lines, mount)
    for j in range(3):
        zj, hp, hl = predict_lines(pose, lines[j:j + 1], mount)
        np.testing.assert_allclose(z_hat[j], zj[0])
        np.testing.assert_allclose(H_pose[j], hp[0])
        np.testing.assert_allclose(H_lm[j], hl[0])
    z0, hp0, hl0 = predict_lines(pose, np.zeros((0, 2)), mount)
    assert z0.shape == (0, 2) and hp0.shape == (0, 2, 3) and hl0.shape == (0, 2, 2)


@pytest.mark.parametrize('mount', MOUNTS)
@pytest.mark.parametrize('expect_flip', [False, True])
@pytest.mark.parametrize('pose', [np.array([3.0, -2.0, 0.2]), np.array([-4.0, 1.0, -2.9])])
def test_line_to_map_jacobians_match_finite_differences(mount, expect_flip, pose):
    ps, heading = _laser(pose, mount)
    # Normal pointing away from (no flip) or back towards (flip) the map origin.
    a_w = np.arctan2(ps[1], ps[0]) + 0.2 + (np.pi if expect_flip else 0.0)
    z = np.array([wrap_angle(a_w - heading), 1.0])
    raw_r = z[1] + ps @ [np.cos(a_w), np.sin(a_w)]
    assert (raw_r < 0.0) == expect_flip
    line, J_pose, J_z = line_to_map(pose, z, mount)
    assert line[1] >= 0.0
    num_pose = numeric_jacobian(lambda p: line_to_map(p, z, mount)[0], pose, angle_rows=(0,))
    num_z = numeric_jacobian(lambda zz: line_to_map(pose, zz, mount)[0], z, angle_rows=(0,))
    np.testing.assert_allclose(J_pose, num_pose, atol=1e-6)
    np.testing.assert_allclose(J_z, num_z, atol=1e-6)
    # Round trip: predicting the mapped line gives the observation back.
    z_hat, _, _ = predict_lines(pose, line[None], mount)
    np.testing.assert_allclose([wrap_angle(z_hat[0, 0] - z[0]), z_hat[0, 1] - z[1]], 0.0,
                               atol=1e-12)


def test_wrap_angle_range():
    a = np.array([-3 * np.pi, -np.pi, -1e-12, 0.0, np.pi, 3 * np.pi + 0.1, 7.0])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)


def test_twist_between_two_poses_and_its_covariance_from_wheel_noise():
    """The twist is Δpose/Δt in the start frame; its covariance matches sampled wheel noise."""
    b, k, dt = 0.3, 0.002, 0.1
    start = np.array([1.0, 2.0, 0.4])
    ds_l, ds_r = 0.030, 0.045                                    # a turning step
    end = predict_pose(start, ds_l, ds_r, b)
    twist, cov = twist_between(start, end, dt, b, k)
    np.testing.assert_allclose(twist, relative_pose(start, end) / dt, atol=1e-12)
    rng = np.random.default_rng(3)
    noise = rng.normal(size=(40000, 2)) * np.sqrt([k * ds_l, k * ds_r])
    samples = np.array([relative_pose(start, predict_pose(start, ds_l + a, ds_r + c, b)) / dt
                        for a, c in noise])
    np.testing.assert_allclose(cov, np.cov(samples.T), rtol=0.05, atol=1e-9)
    # Standing still: no motion, no noise.
    twist, cov = twist_between(start, start, dt, b, k)
    assert not twist.any() and not cov.any()


def test_dead_reckon_is_predict_pose_step_by_step():
    rng = np.random.default_rng(3)
    travels = rng.normal(0.0, 0.05, (40, 2))
    poses = dead_reckon(travels, 0.3)
    pose = np.zeros(3)
    assert poses[0] == pytest.approx([0.0, 0.0, 0.0])
    for step, expected in zip(travels, poses[1:]):
        pose = predict_pose(pose, step[0], step[1], 0.3)
        assert expected[:2] == pytest.approx(pose[:2], abs=1e-12)
        assert wrap_angle(expected[2] - pose[2]) == pytest.approx(0.0, abs=1e-12)
    # The heading is left continuous: a full turn on the spot reads 2π, not 0.
    spin = dead_reckon(np.tile([-0.3 * np.pi / 40, 0.3 * np.pi / 40], (40, 1)), 0.3)
    assert spin[-1, 2] == pytest.approx(2.0 * np.pi)


@pytest.mark.parametrize('mount', [(0.0, 0.0, 0.0), (0.12, -0.05, 0.4), (-0.2, 0.1, np.pi)])
def test_sweep_motion_puts_each_beam_point_in_the_reference_laser_frame(mount):
    """A point seen from the laser at a beam's time lands where the reference laser sees it."""
    mount = np.array(mount)
    rng = np.random.default_rng(5)
    times = np.array([0.0, 0.04, 0.1, 0.2])
    knots = np.vstack([np.zeros(3), rng.normal(0.0, [0.05, 0.05, 0.2], (3, 3))])
    beams = np.array([0.0, 0.04, 0.07, 0.1, 0.15, 0.2, 0.3])
    motion = sweep_motion(times, knots, beams, mount)
    assert motion.shape == (beams.size, 3)
    world = np.array([2.0, -1.0])
    reference = compose_pose(np.zeros(3), mount)                 # the laser at the reference
    for t, laser_motion in zip(beams, motion):
        # The robot's motion, linear between the knots and held after the last one.
        delta = np.array([np.interp(t, times, knots[:, i]) for i in range(3)])
        laser = compose_pose(delta, mount)
        seen = relative_pose(laser, np.array([*world, 0.0]))[:2]  # the point from that laser
        c, s = np.cos(laser_motion[2]), np.sin(laser_motion[2])
        moved = np.array([c * seen[0] - s * seen[1], s * seen[0] + c * seen[1]]) \
            + laser_motion[:2]
        assert moved == pytest.approx(relative_pose(reference, np.array([*world, 0.0]))[:2],
                                      abs=1e-12)
    assert motion[0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-15)
