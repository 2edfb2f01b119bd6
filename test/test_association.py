# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Gating, extent test and unique joint assignment of ekf_slam_ros.core.association."""

from __future__ import annotations

import math

from ekf_slam_ros.core.association import (
    associate, chi2_threshold, extent_compatibility, innovations, innovations_nearest,
    landmark_blocks, mahalanobis_2x2, mahalanobis_2x2_float, predicted_covariance,
    reachable_landmarks, segments_to_map, solve_spd, spd_gain)
from ekf_slam_ros.core.measurement import predict_lines
from ekf_slam_ros.core.motion import wrap_angle
import numpy as np
import pytest
from scipy.stats import chi2

MOUNT = np.array([0.12, -0.03, 0.05])
R_LINE = np.diag([0.01 ** 2, 0.02 ** 2])


def to_laser(pose, mount, points):
    """Map-frame points (…, 2) into the laser frame."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    origin = pose[:2] + np.array([c * mount[0] - s * mount[1], s * mount[0] + c * mount[1]])
    h = pose[2] + mount[2]
    rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
    return (np.asarray(points, dtype=float) - origin) @ rot


def state(pose, lines, pose_std=(0.05, 0.05, 0.02), lm_std=(0.01, 0.02), seed=0,
          correlated=True):
    """State vector and a random SPD covariance with the given marginal scales."""
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    x = np.concatenate([pose, lines.ravel()])
    n = x.shape[0]
    scale = np.concatenate([pose_std, np.tile(lm_std, lines.shape[0])])
    if correlated:
        rng = np.random.default_rng(seed)
        A = rng.normal(size=(n, n))
        C = A @ A.T / n + np.eye(n)
        d = np.sqrt(np.diag(C))
        C = C / np.outer(d, d)
    else:
        C = np.eye(n)
    return x, C * np.outer(scale, scale)


def line_through(p0, p1):
    """Hessian normal form (α, r ≥ 0) of the line through two map points."""
    d = np.subtract(p1, p0)
    alpha = np.arctan2(d[0], -d[1])
    r = float(np.dot(p0, [np.cos(alpha), np.sin(alpha)]))
    if r < 0:
        alpha, r = alpha + np.pi, -r
    return np.array([wrap_angle(alpha), r])


def observe(pose, line, segment, mount=MOUNT, dz=(0.0, 0.0)):
    """Observation of a map line (with an offset dz) and its segment in the laser frame."""
    z_hat, _, _ = predict_lines(pose, np.asarray(line)[None], mount)
    z = z_hat[0] + np.asarray(dz)
    return z, to_laser(pose, mount, segment)


def run(x, P, obs, extents, **kw):
    z = np.array([o[0] for o in obs]).reshape(-1, 2)
    ep = np.array([o[1] for o in obs]).reshape(-1, 2, 2)
    R = np.repeat(R_LINE[None], z.shape[0], axis=0)
    kw.setdefault('mount', MOUNT)
    return associate(x, P, z, R, ep, np.asarray(extents, dtype=float).reshape(-1, 2), **kw)


def dense_H(x, j, H_pose, H_lm):
    n = x.shape[0]
    H = np.zeros((2, n))
    H[:, :3] = H_pose[j]
    H[:, 3 + 2 * j:5 + 2 * j] = H_lm[j]
    return H


def test_chi2_threshold_and_innovation_wrapping():
    assert chi2_threshold(0.95, 2) == pytest.approx(chi2.ppf(0.95, 2))
    assert chi2_threshold(0.99, 6) == pytest.approx(chi2.ppf(0.99, 6))
    with pytest.raises(ValueError, match='confidence'):
        chi2_threshold(1.0, 2)
    v = innovations(np.array([[np.pi - 0.01, 1.0]]), np.array([[-np.pi + 0.01, 0.5]]))
    np.testing.assert_allclose(v[0, 0], [-0.02, 0.5], atol=1e-12)


def test_closed_form_2x2_mahalanobis_matches_a_solve_and_flags_singular():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(50, 2, 2))
    S = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(2)
    d = rng.normal(size=(50, 2))
    expected = np.einsum('ij,ij->i', d, np.linalg.solve(S, d[..., None])[..., 0])
    np.testing.assert_allclose(mahalanobis_2x2(S, d), expected, rtol=1e-10)
    S[7] = [[1.0, 2.0], [2.0, 4.0]]                    # singular: no finite distance
    out = mahalanobis_2x2(S, d)
    assert out[7] == np.inf
    np.testing.assert_allclose(np.delete(out, 7), np.delete(expected, 7), rtol=1e-10)
    # Any leading shape, and a matrix that is not symmetric.
    S = (A @ A.transpose(0, 2, 1) + np.eye(2)).reshape(5, 10, 2, 2)
    S[..., 0, 1] += 0.3
    d = d.reshape(5, 10, 2)
    expected = np.einsum('...i,...i->...', d, np.linalg.solve(S, d[..., None])[..., 0])
    np.testing.assert_allclose(mahalanobis_2x2(S, d), expected, rtol=1e-10)


def test_gain_solve_falls_back_to_lu_when_cholesky_fails():
    rng = np.random.default_rng(2)
    B = rng.normal(size=(3, 4))
    spd = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    np.testing.assert_allclose(solve_spd(spd, B), np.linalg.solve(spd, B), rtol=1e-12)
    indefinite = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(solve_spd(indefinite, B), np.linalg.solve(indefinite, B),
                               rtol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        solve_spd(np.zeros((3, 3)), B)


def test_spd_gain_matches_a_solve_in_either_layout_and_falls_back_to_lu():
    rng = np.random.default_rng(3)
    PHt = rng.normal(size=(40, 3))
    v = rng.normal(size=3)
    spd = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    indefinite = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    for S in (spd, indefinite):
        for layout in (PHt, np.asfortranarray(PHt)):
            K, weighted = spd_gain(S, layout, v)
            np.testing.assert_allclose(K, np.linalg.solve(S.T, PHt.T).T, rtol=1e-12)
            np.testing.assert_allclose(weighted, np.linalg.solve(S, v), rtol=1e-12)
    with pytest.raises(np.linalg.LinAlgError):
        spd_gain(np.zeros((3, 3)), PHt, v)


def test_sparse_blocks_match_dense_H_P_Ht():
    pose = np.array([1.0, -0.5, 0.4])
    lines = [[0.3, 4.0], [2.0, 3.0], [-1.2, 5.0], [2.9, 0.7]]
    x, P = state(pose, lines, seed=4)
    z_hat, H_pose, H_lm = predict_lines(pose, np.array(lines), MOUNT)
    S = predicted_covariance(H_pose, H_lm, *landmark_blocks(P, 4))
    for j in range(4):
        H = dense_H(x, j, H_pose, H_lm)
        np.testing.assert_allclose(S[j], H @ P @ H.T, rtol=1e-12, atol=1e-15)


def test_reach_screen_never_drops_a_landmark_inside_the_gate():
    # Dense random correlations, wide and narrow spreads, lines near and far, observations
    # on either side of r = 0: every landmark the screen leaves out fails the exact gate for
    # every observation, and in a map that stretches far beyond the observed ranges most do.
    rng = np.random.default_rng(11)
    gate = chi2_threshold(0.999, 2)
    dropped = kept = 0
    for trial in range(60):
        m, k = int(rng.integers(1, 40)), int(rng.integers(1, 12))
        pose = rng.normal(0.0, 2.0, 3)
        lines = np.column_stack([rng.uniform(-np.pi, np.pi, m),
                                 rng.uniform(0.0, 4.0 if trial % 3 else 60.0, m)])
        spread = 10.0 ** rng.uniform(-3, 0)
        x, P = state(pose, lines, pose_std=(spread, spread, 0.3 * spread),
                     lm_std=(spread, 2 * spread), seed=trial)
        z = np.column_stack([rng.uniform(-np.pi, np.pi, k), rng.uniform(-0.5, 5.0, k)])
        R = np.repeat((R_LINE * 10.0 ** rng.uniform(-1, 2))[None], k, axis=0)
        z_hat, H_pose, H_lm = predict_lines(pose, lines, MOUNT)
        # Some observations lie inside the gate of a landmark, up to its edge (d² ≤ gate).
        inside = rng.choice(m, size=min(m, k // 2), replace=False)
        for i, j in enumerate(inside):
            H = dense_H(x, j, H_pose, H_lm)
            w = rng.normal(size=2)
            w *= np.sqrt(gate) * rng.uniform(0.9, 1.0) / np.linalg.norm(w)
            z[i] = z_hat[j] + np.linalg.cholesky(H @ P @ H.T + R[i]) @ w
        reach = reachable_landmarks(z, R, z_hat, H_pose, H_lm, P, gate)
        assert np.all(np.diff(reach) > 0)
        assert set(inside.tolist()) <= set(reach.tolist())
        v, flipped = innovations_nearest(z, z_hat)
        for j in np.setdiff1d(np.arange(m), reach):
            H = dense_H(x, j, H_pose, H_lm)
            for i in range(k):
                Ri = R[i].copy()
                if flipped[i, j]:
                    Ri[0, 1] = Ri[1, 0] = -Ri[0, 1]
                S = H @ P @ H.T + Ri
                assert v[i, j] @ np.linalg.solve(S, v[i, j]) > gate
        dropped += m - reach.size
        kept += reach.size
    assert dropped > kept / 4      # the screen does leave lines out


def test_association_is_unchanged_by_far_lines_in_the_map():
    # The same scan against a map with and without lines out of the laser's reach (enough of
    # them for the reach screen to run): same matches, d², gating and extent decisions.
    pose = np.array([0.5, -0.2, 0.3])
    near = np.array([[0.0, 3.0], [np.pi / 2, 2.5], [np.pi, 4.0], [-np.pi / 2, 3.5]])
    rng = np.random.default_rng(5)
    far = np.column_stack([rng.uniform(-np.pi, np.pi, 150), rng.uniform(40.0, 90.0, 150)])
    big = [[-100.0, -100.0], [100.0, 100.0]]
    obs = [observe(pose, near[j], big, dz=rng.normal(0, [0.01, 0.02])) for j in range(4)]
    x_near, P_near = state(pose, near, seed=2)
    x_all = np.concatenate([x_near, far.ravel()])
    P_all = np.zeros((x_all.shape[0],) * 2)
    P_all[:11, :11] = P_near
    P_all[11:, 11:] = state(pose, far, seed=3)[1][3:, 3:]
    a = run(x_near, P_near, obs, np.tile([-200.0, 200.0], (4, 1)))
    b = run(x_all, P_all, obs, np.tile([-200.0, 200.0], (154, 1)))
    np.testing.assert_array_equal(a.matches, b.matches)
    np.testing.assert_array_equal(a.d2, b.d2[:, :4])
    assert np.isinf(b.d2[:, 4:]).all() and not b.gated[:, 4:].any()
    np.testing.assert_array_equal(a.compatible, b.compatible[:, :4])
    np.testing.assert_array_equal(a.flipped, b.flipped[:, :4])
    assert a.rejected_extent == b.rejected_extent and a.nis == pytest.approx(b.nis, rel=1e-9)


def test_individual_d2_matches_dense_computation():
    rng = np.random.default_rng(7)
    pose = np.array([0.2, 0.1, -0.3])
    lines = np.array([[0.0, 3.0], [np.pi / 2, 2.5], [np.pi, 4.0], [-np.pi / 2, 3.5]])
    x, P = state(pose, lines, pose_std=(0.1, 0.1, 0.05), seed=1)
    big = [[-100.0, -100.0], [100.0, 100.0]]
    obs = []
    for j in range(4):
        z, ep = observe(pose, lines[j], big, dz=rng.normal(0, [0.02, 0.05]))
        obs.append((z, ep))
    a = run(x, P, obs, np.tile([-200.0, 200.0], (4, 1)))
    z_hat, H_pose, H_lm = predict_lines(pose, lines, MOUNT)
    gate = chi2.ppf(0.99, 2)
    for i in range(4):
        for j in range(4):
            H = dense_H(x, j, H_pose, H_lm)
            S = H @ P @ H.T + R_LINE
            v = obs[i][0] - z_hat[j]
            v[0] = wrap_angle(v[0])
            d2 = float(v @ np.linalg.solve(S, v))
            if np.isfinite(a.d2[i, j]):
                assert a.d2[i, j] == pytest.approx(d2, rel=1e-9)
            else:
                assert d2 > gate    # the cheap bound never discards a pair inside the gate
            assert a.gated[i, j] == (d2 <= gate)
    np.testing.assert_array_equal(a.matches, [[0, 0], [1, 1], [2, 2], [3, 3]])
    # The reported joint NIS is that of the stacked innovation.
    Hs = np.vstack([dense_H(x, j, H_pose, H_lm) for j in range(4)])
    S = Hs @ P @ Hs.T + np.kron(np.eye(4), R_LINE)
    v = np.concatenate([obs[j][0] - z_hat[j] for j in range(4)])
    v[0::2] = wrap_angle(v[0::2])
    assert a.nis == pytest.approx(float(v @ np.linalg.solve(S, v)), rel=1e-9)
    assert a.dof == 8


def _room_association(dr=0.0, **kw):
    """Three walls seen once each (no conflict); the two opposite ones observed dr farther."""
    pose = np.array([0.2, -0.1, 0.3])
    walls = [([3.0, -2.0], [3.0, 2.0]), ([-2.0, 2.5], [2.0, 2.5]), ([-2.0, -1.5], [-2.0, 1.5])]
    lines = [line_through(*w) for w in walls]
    x, P = state(pose, lines)
    obs = [observe(pose, lines[i], walls[i], dz=(0.0, dr if i != 1 else 0.0))
           for i in range(3)]
    extents = [[-2.0, 2.0], [-2.0, 2.0], [-1.5, 1.5]]
    return x, P, run(x, P, obs, extents, **kw)


def test_joint_test_from_the_update_products_agrees_with_jcbb():
    """With no conflict the joint test is the update's NIS; its products are returned."""
    x, P, plain = _room_association()
    _, _, prepared = _room_association(prepare_update=True)
    assert plain.gain is None and prepared.gain is not None
    np.testing.assert_array_equal(prepared.matches, plain.matches)
    assert prepared.matches.shape[0] == 3 and prepared.method == plain.method == 'jcbb'
    assert prepared.nis == pytest.approx(plain.nis, rel=1e-10)
    assert prepared.gain.nis == prepared.nis
    # The products are those of the stacked update for these matches.
    H = np.vstack([dense_H(x, j, prepared.H_pose, prepared.H_landmark)
                   for j in prepared.matches[:, 1]])
    S = H @ P @ H.T + np.kron(np.eye(3), R_LINE)
    np.testing.assert_allclose(prepared.gain.S, S, rtol=1e-10)
    np.testing.assert_allclose(prepared.gain.PHt, P @ H.T, rtol=1e-10, atol=1e-15)
    K = np.linalg.solve(S, (P @ H.T).T).T
    np.testing.assert_allclose(prepared.gain.K, K, rtol=1e-8, atol=1e-12)
    v = np.concatenate([prepared.matched_v[i] for i in range(3)])
    np.testing.assert_allclose(prepared.gain.weighted, np.linalg.solve(S, v), rtol=1e-8)


def test_jointly_incompatible_full_hypothesis_falls_back_to_the_search():
    """Opposite walls both seen 10 cm farther: each gate accepts, jointly they cannot be."""
    _, _, plain = _room_association(dr=0.1)
    _, _, prepared = _room_association(dr=0.1, prepare_update=True)
    assert plain.compatible[[0, 1, 2], [0, 1, 2]].all()
    assert plain.matches.shape[0] == 2                  # JCBB left one of the two out
    np.testing.assert_array_equal(prepared.matches, plain.matches)
    assert prepared.nis == pytest.approx(plain.nis, rel=1e-10)
    assert prepared.gain is None                        # the products were not those used


def test_two_observations_never_share_a_landmark():
    pose = np.array([0.0, 0.0, 0.0])
    wall = line_through([3.0, -2.0], [3.0, 2.0])
    x, P = state(pose, [wall])
    seg = [[3.0, -1.0], [3.0, 1.0]]
    obs = [observe(pose, wall, seg), observe(pose, wall, seg, dz=(0.0, 0.01))]
    for kw in ({}, {'jcbb_max_pairs': 0}):
        a = run(x, P, obs, [[-2.0, 2.0]], **kw)
        assert a.compatible[:, 0].all()
        assert a.matches.shape == (1, 2)
        np.testing.assert_array_equal(a.matches[0], [0, 0])    # the closer one wins
        np.testing.assert_array_equal(a.ambiguous, [1])
        assert a.unmatched.size == 0


@pytest.mark.parametrize('force_assignment', [False, True])
def test_collinear_wall_far_from_extent_is_not_matched(force_assignment):
    pose = np.array([0.0, 0.0, 0.3])
    wall = line_through([4.0, 0.0], [4.0, 1.0])     # x = 4
    x, P = state(pose, [wall])
    # Extent along the direction (−sin α, cos α) = (0, 1): the known part is y ∈ [−1, 1].
    extent = [[-1.0, 1.0]]
    kw = {'extent_gap': 0.5, 'jcbb_max_pairs': 0 if force_assignment else 40}
    far = run(x, P, [observe(pose, wall, [[4.0, 9.0], [4.0, 12.0]])], extent, **kw)
    assert far.gated[0, 0] and not far.compatible[0, 0]
    assert far.rejected_extent == 1
    assert far.matches.shape[0] == 0
    np.testing.assert_array_equal(far.unmatched, [0])
    near = run(x, P, [observe(pose, wall, [[4.0, 1.3], [4.0, 3.0]])], extent, **kw)
    np.testing.assert_array_equal(near.matches, [[0, 0]])
    assert near.rejected_extent == 0
    overlap = run(x, P, [observe(pose, wall, [[4.0, -3.0], [4.0, 3.0]])], extent, **kw)
    np.testing.assert_array_equal(overlap.matches, [[0, 0]])


def test_extent_compatibility_uses_map_frame_projection():
    pose = np.array([1.0, 2.0, 1.0])
    seg_map = np.array([[[5.0, 0.0], [5.0, 2.0]]])
    back = segments_to_map(pose, to_laser(pose, MOUNT, seg_map), MOUNT)
    np.testing.assert_allclose(back, seg_map, atol=1e-12)
    lines = np.array([[0.0, 5.0], [np.pi, 5.0]])     # same set of points, flipped direction
    ok = extent_compatibility(seg_map, lines, np.array([[2.5, 3.0], [2.5, 3.0]]), 0.4)
    # Along (0, 1) the segment covers [0, 2]; along (0, −1) it covers [−2, 0].
    np.testing.assert_array_equal(ok, [[False, False]])
    ok = extent_compatibility(seg_map, lines, np.array([[2.3, 3.0], [-3.0, -2.3]]), 0.4)
    np.testing.assert_array_equal(ok, [[True, True]])


@pytest.mark.parametrize('force_assignment', [False, True])
def test_ambiguous_observation_between_parallel_landmarks_is_dropped(force_assignment):
    pose = np.array([0.0, 0.0, 0.0])
    a_line = np.array([0.0, 3.0])
    b_line = np.array([0.0, 3.1])                    # parallel, 10 cm further
    x, P = state(pose, [a_line, b_line], pose_std=(0.01, 0.01, 0.005), lm_std=(0.005, 0.01),
                 correlated=False)
    seg_a = [[3.0, -1.0], [3.0, 1.0]]
    seg_b = [[3.1, -1.0], [3.1, 1.0]]
    obs = [observe(pose, a_line, seg_a), observe(pose, b_line, seg_b),
           observe(pose, [0.0, 3.05], [[3.05, -0.5], [3.05, 0.5]])]
    a = run(x, P, obs, [[-2.0, 2.0], [-2.0, 2.0]],
            jcbb_max_pairs=0 if force_assignment else 40)
    assert a.compatible[2].all()                    # inside both gates
    assert not a.compatible[0, 1] and not a.compatible[1, 0]
    np.testing.assert_array_equal(a.matches, [[0, 0], [1, 1]])
    np.testing.assert_array_equal(a.ambiguous, [2])
    assert a.unmatched.size == 0


def test_jcbb_rejects_individually_compatible_but_jointly_incompatible_pairs():
    pose = np.array([0.0, 0.0, 0.0])
    east = np.array([0.0, 2.0])                      # x = 2
    west = np.array([np.pi, 2.0])                    # x = −2
    north = np.array([np.pi / 2, 3.0])              # y = 3
    x, P = state(pose, [east, west, north], pose_std=(0.15, 0.02, 0.002),
                 lm_std=(0.002, 0.005), correlated=False)
    seg_e = [[2.0, -1.0], [2.0, 1.0]]
    seg_w = [[-2.0, -1.0], [-2.0, 1.0]]
    seg_n = [[-1.0, 3.0], [1.0, 3.0]]
    # Both side walls look 0.3 m closer: each alone is explained by an x error of the robot,
    # together they contradict each other.
    obs = [observe(pose, east, seg_e, dz=(0.0, -0.3)), observe(pose, west, seg_w, dz=(0.0, -0.3)),
           observe(pose, north, seg_n)]
    ext = [[-2.0, 2.0], [-2.0, 2.0], [-2.0, 2.0]]
    for kw in ({}, {'jcbb_max_pairs': 0}):
        a = run(x, P, obs, ext, **kw)
        assert a.compatible[0, 0] and a.compatible[1, 1]
        assert a.matches.shape[0] == 2
        assert [2, 2] in a.matches.tolist()
        assert a.nis <= chi2.ppf(0.99, a.dof)
        assert a.ambiguous.size == 1


def test_jcbb_node_budget_keeps_a_valid_hypothesis():
    pose = np.zeros(3)
    lines = np.array([[0.0, 3.0 + 0.02 * j] for j in range(5)])
    x, P = state(pose, lines, pose_std=(0.2, 0.2, 0.01), lm_std=(0.01, 0.05),
                 correlated=False)
    seg = [[3.0, -1.0], [3.0, 1.0]]
    obs = [observe(pose, lines[j], seg) for j in range(5)]
    full = run(x, P, obs, np.tile([-2.0, 2.0], (5, 1)))
    capped = run(x, P, obs, np.tile([-2.0, 2.0], (5, 1)), jcbb_max_nodes=8)
    assert full.method == 'jcbb' and capped.method == 'jcbb_budget'
    for a in (full, capped):
        assert len(set(a.matches[:, 0])) == a.matches.shape[0]
        assert len(set(a.matches[:, 1])) == a.matches.shape[0]
        assert a.nis <= chi2.ppf(0.99, max(a.dof, 1))
    assert full.matches.shape[0] == 5


def test_empty_inputs():
    pose = np.zeros(3)
    x, P = state(pose, np.zeros((0, 2)))
    a = run(x, P, [observe(pose, [0.0, 2.0], [[2.0, 0.0], [2.0, 1.0]])], np.zeros((0, 2)))
    np.testing.assert_array_equal(a.unmatched, [0])
    assert a.matches.shape == (0, 2) and a.method == 'none'
    x, P = state(pose, [[0.0, 2.0]])
    a = associate(x, P, np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)),
                  np.array([[0.0, 1.0]]), mount=MOUNT)
    assert a.matches.shape == (0, 2) and a.d2.shape == (0, 1)


def test_association_of_many_landmarks_is_vectorised_and_correct():
    rng = np.random.default_rng(11)
    m = 400
    # A grid of short walls: many parallel lines with far-apart extents.
    alpha = rng.choice([0.0, np.pi / 2], size=m)
    r = rng.uniform(1.0, 50.0, size=m)
    t0 = rng.uniform(-50.0, 50.0, size=m)
    lines = np.column_stack([alpha, r])
    extents = np.column_stack([t0, t0 + 2.0])
    pose = np.array([0.0, 0.0, 0.1])
    x, P = state(pose, lines, pose_std=(0.03, 0.03, 0.005), lm_std=(0.002, 0.01),
                 correlated=False)
    chosen = rng.choice(m, size=15, replace=False)
    obs = []
    for j in chosen:
        n = np.array([np.cos(alpha[j]), np.sin(alpha[j])])
        d = np.array([-n[1], n[0]])
        seg = [n * r[j] + d * (t0[j] + 0.5), n * r[j] + d * (t0[j] + 1.5)]
        obs.append(observe(pose, lines[j], seg, dz=rng.normal(0.0, [0.005, 0.01])))
    a = run(x, P, obs, extents, extent_gap=0.2)
    got = dict(a.matches.tolist())
    # Every observation is matched to the landmark it came from unless that landmark has a
    # compatible twin (then it is matched or ambiguous, never mapped as a new landmark).
    for i, j in enumerate(chosen):
        if a.compatible[i].sum() == 1:
            assert got[i] == j
        assert i not in a.unmatched


def test_line_seen_edge_on_is_compared_in_its_flipped_form():
    # The laser 1 cm in front of the line x = 3 (normal +x): the prediction is (α̂ ≈ 0, r̂ ≈ 0.01);
    # noise puts the observation 1 cm behind it, which normalises to (α ≈ π, r ≈ 0.01).
    wall = np.array([0.0, 3.0])
    mount = np.zeros(3)
    pose = np.array([2.99, 0.0, 0.0])
    x, P = state(pose, [wall], correlated=False)
    z_hat, _, _ = predict_lines(pose, wall[None], mount)
    assert z_hat[0, 1] == pytest.approx(0.01)
    z = np.array([[np.pi - 0.002, 0.008]])
    R = np.repeat(R_LINE[None], 1, axis=0)
    ep = np.array([to_laser(pose, mount, [[3.0, -1.0], [3.0, 1.0]])])
    a = associate(x, P, z, R, ep, np.array([[-2.0, 2.0]]), mount=mount)
    assert a.flipped[0, 0]
    np.testing.assert_allclose(a.matched_v[0], [-0.002, -0.018], atol=1e-9)
    np.testing.assert_allclose(a.matched_R[0], R_LINE * [[1, -1], [-1, 1]])
    np.testing.assert_array_equal(a.matches, [[0, 0]])
    # Far from the line the flipped form is far off in r and is rejected.
    far = np.array([[np.pi - 0.002, 3.0]])
    a = associate(x, P, far, R, ep, np.array([[-2.0, 2.0]]), mount=mount)
    assert a.matches.shape[0] == 0 and not a.gated[0, 0]


def test_observation_just_outside_the_gate_is_near_not_unmatched():
    pose = np.zeros(3)
    wall = np.array([0.0, 3.0])
    x, P = state(pose, [wall], pose_std=(0.01, 0.01, 0.001), lm_std=(0.001, 0.01),
                 correlated=False)
    seg = [[3.0, -1.0], [3.0, 1.0]]
    s_rr = 0.01 ** 2 + 0.01 ** 2 + R_LINE[1, 1]
    # d² ≈ 12: outside the 99 % gate (9.2), inside the 99.99 % exclusion gate (18.4).
    obs = [observe(pose, wall, seg, dz=(0.0, np.sqrt(12.0 * s_rr)))]
    a = run(x, P, obs, [[-2.0, 2.0]], exclusion_confidence=0.9999)
    assert not a.gated[0, 0]
    np.testing.assert_array_equal(a.near, [0])
    assert a.unmatched.size == 0 and a.ambiguous.size == 0
    a = run(x, P, obs, [[-2.0, 2.0]])
    np.testing.assert_array_equal(a.unmatched, [0])
    # Far along the line (other room), the exclusion does not apply.
    obs = [observe(pose, wall, [[3.0, 10.0], [3.0, 12.0]], dz=(0.0, np.sqrt(12.0 * s_rr)))]
    a = run(x, P, obs, [[-2.0, 2.0]], exclusion_confidence=0.9999)
    np.testing.assert_array_equal(a.unmatched, [0])


def test_incremental_joint_d2_equals_direct_solve():
    from ekf_slam_ros.core.association import _JointModel
    rng = np.random.default_rng(21)
    pose = np.array([0.3, -0.2, 0.1])
    lines = np.column_stack([rng.uniform(-np.pi, np.pi, 6), rng.uniform(1.0, 6.0, 6)])
    x, P = state(pose, lines, pose_std=(0.1, 0.1, 0.05), seed=3)
    z_hat, H_pose, H_lm = predict_lines(pose, lines, MOUNT)
    pairs = np.array([[i, j] for i in range(4) for j in range(6)])
    v = rng.normal(0.0, 0.05, size=(4, 6, 2))
    R_pairs = np.repeat(R_LINE[None], pairs.shape[0], axis=0)
    model = _JointModel(pairs, v, R_pairs, P, H_pose, H_lm)
    hyp = []
    for a in (3, 8, 13, 22):           # obs 0..3 with distinct landmarks
        d2 = model.extend(len(hyp), hyp, a)
        hyp.append(a)
        assert d2 == pytest.approx(model.d2(hyp), rel=1e-10)
    # Backtrack one level and branch: the prefix factor is reused.
    d2 = model.extend(3, hyp, 19)
    assert d2 == pytest.approx(model.d2(hyp[:3] + [19]), rel=1e-10)


def test_first_estimate_jacobians_are_taken_at_the_linearisation_point():
    """FEJ: ẑ from the estimate, H from finite differences of the model at the first estimate."""
    pose = np.array([0.3, -0.2, 0.1])
    walls = np.array([line_through([4.0, -2.0], [4.5, 2.0]), line_through([-2.0, 3.0],
                                                                          [2.0, 3.5])])
    first = walls + np.array([[0.06, 0.25], [-0.05, -0.2]])      # where each was first seen
    x, P = state(pose, walls, seed=5)
    obs = [observe(pose, walls[0], [[4.0, -2.0], [4.5, 2.0]]),
           observe(pose, walls[1], [[-2.0, 3.0], [2.0, 3.5]])]
    a = run(x, P, obs, [[-3.0, 3.0], [-3.0, 3.0]], linearisation=first)
    np.testing.assert_allclose(a.z_hat, predict_lines(pose, walls, MOUNT)[0], atol=1e-12)

    def h(p, lines):
        return predict_lines(p, lines, MOUNT)[0]
    eps = 1e-6
    for j in range(2):
        for i in range(3):
            d = np.zeros(3)
            d[i] = eps
            col = (h(pose + d, first) - h(pose - d, first))[j] / (2 * eps)
            np.testing.assert_allclose(a.H_pose[j, :, i], col, atol=1e-6)
        for i in range(2):
            d = np.zeros_like(first)
            d[j, i] = eps
            col = (h(pose, first + d) - h(pose, first - d))[j] / (2 * eps)
            np.testing.assert_allclose(a.H_landmark[j, :, i], col, atol=1e-6)
    # Not the Jacobians at the estimate: the test tells the two apart.
    _, H_pose_x, _ = predict_lines(pose, walls, MOUNT)
    assert np.abs(a.H_pose - H_pose_x).max() > 1e-2


def test_the_float_mahalanobis_is_the_array_one_bit_for_bit():
    rng = np.random.default_rng(21)
    A = rng.normal(size=(500, 2, 2))
    S = A @ A.transpose(0, 2, 1) + rng.uniform(0.0, 1e-3, size=(500, 1, 1)) * np.eye(2)
    S[:, 0, 1] += rng.normal(scale=1e-12, size=500)      # not exactly symmetric either
    d = rng.normal(size=(500, 2)) * rng.uniform(1e-3, 1e3, size=(500, 1))
    expected = mahalanobis_2x2(S, d)
    got = [mahalanobis_2x2_float(*s.reshape(4).tolist(), *v.tolist()) for s, v in zip(S, d)]
    np.testing.assert_array_equal(got, expected)
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    assert mahalanobis_2x2_float(*singular.reshape(4).tolist(), 1.0, 0.0) == math.inf
    assert mahalanobis_2x2(singular[None], np.array([[1.0, 0.0]]))[0] == math.inf
