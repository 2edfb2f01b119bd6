# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""The EKF-SLAM filter of ekf_slam_ros.core.ekf: update, initialisation, candidates, maps."""

from __future__ import annotations

import copy
import dataclasses
import math

from ekf_slam_ros.core.association import associate
from ekf_slam_ros.core.ekf import (EkfConfig, EkfSlam, InnovationWhiteness,
                                   roughness_covariance, UpdateReport)
from ekf_slam_ros.core.lines import Lines
from ekf_slam_ros.core.measurement import line_to_map, predict_lines
from ekf_slam_ros.core.motion import predict_pose, wrap_angle
import numpy as np
import pytest
from scipy.stats import chi2
import yaml

MOUNT = (0.15, 0.02, 0.03)
B = 0.4
R_LINE = np.diag([0.004 ** 2, 0.008 ** 2])

# A 10 m × 8 m room with two inner walls, as map segments [[x0, y0], [x1, y1]].
ROOM = np.array([
    [[-5.0, -4.0], [5.0, -4.0]],
    [[5.0, -4.0], [5.0, 4.0]],
    [[5.0, 4.0], [-5.0, 4.0]],
    [[-5.0, 4.0], [-5.0, -4.0]],
    [[-2.0, 1.5], [2.0, 1.5]],
    [[2.5, -3.0], [2.5, -1.0]],
])


def line_of(segment):
    """Hessian normal form (α, r ≥ 0) of a map segment's line."""
    p0, p1 = np.asarray(segment, dtype=float)
    d = p1 - p0
    alpha = np.arctan2(d[0], -d[1])
    r = float(p0 @ [np.cos(alpha), np.sin(alpha)])
    if r < 0:
        alpha, r = alpha + np.pi, -r
    return np.array([wrap_angle(alpha), r])


LINES = np.array([line_of(s) for s in ROOM])


def to_laser(pose, points, mount=MOUNT):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    origin = pose[:2] + np.array([c * mount[0] - s * mount[1], s * mount[0] + c * mount[1]])
    h = pose[2] + mount[2]
    rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
    return (np.asarray(points, dtype=float) - origin) @ rot


def scan(pose, segments=ROOM, rng=None, R=R_LINE, mount=MOUNT, n_points=40):
    """Lines of the given map segments seen from a true pose (noise drawn from R)."""
    lines = np.array([line_of(s) for s in segments])
    z, _, _ = predict_lines(pose, lines, mount)
    if rng is not None:
        z = z + rng.multivariate_normal(np.zeros(2), R, size=z.shape[0])
    k = z.shape[0]
    return Lines(alpha=wrap_angle(z[:, 0]), r=np.abs(z[:, 1]), cov=np.repeat(R[None], k, 0),
                 endpoints=np.array([to_laser(pose, s, mount) for s in segments]),
                 n_points=np.full(k, n_points))


def subset(lines, idx):
    idx = np.asarray(idx, dtype=int)
    return Lines(alpha=lines.alpha[idx], r=lines.r[idx], cov=lines.cov[idx],
                 endpoints=lines.endpoints[idx], n_points=lines.n_points[idx])


def config(**kw):
    kw.setdefault('laser_mount', MOUNT)
    kw.setdefault('wheel_separation', B)
    kw.setdefault('motion_noise_k', 0.002)
    return EkfConfig(**kw)


def mapped_filter(confirmations=1, moves=3, **kw):
    """Return a filter that has mapped the room and moved a bit (a correlated, realistic P)."""
    ekf = EkfSlam(config(candidate_confirmations=confirmations, **kw),
                  pose=[0.3, -0.2, 0.4], pose_cov=np.diag([1e-3, 2e-3, 1e-4]))
    truth = np.array([0.3, -0.2, 0.4])
    rng = np.random.default_rng(5)
    for _ in range(confirmations):
        ekf.update(scan(truth, rng=rng))
    for _ in range(moves):
        ekf.predict(0.2, 0.25)
        truth = predict_pose(truth, 0.2, 0.25, B)
    return ekf, truth, rng


def snapshot(ekf):
    return (ekf.x.copy(), ekf.P.copy(), ekf.landmark_ids.copy(), ekf.extents.copy(),
            [dataclasses.astuple(c) for c in ekf.candidates], ekf.scan_index)


def assert_same(a, b):
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    np.testing.assert_array_equal(a[3], b[3])
    assert len(a[4]) == len(b[4])
    for ca, cb in zip(a[4], b[4]):
        for fa, fb in zip(ca, cb):
            np.testing.assert_array_equal(fa, fb)
    assert a[5] == b[5]


def assert_psd(P):
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-12 * max(1.0, np.abs(P).max())


# ------------------------------------------------------------------------------- config

def test_config_field_names_are_stable():
    names = [f.name for f in dataclasses.fields(EkfConfig)]
    for name in ('wheel_separation', 'motion_noise_k', 'laser_mount', 'gate_confidence',
                 'joint_confidence', 'extent_gap', 'candidate_confirmations',
                 'candidate_max_age', 'candidate_gate_confidence', 'mode'):
        assert name in names
    c = EkfConfig(laser_mount=[0.1, 0, 0.2], candidate_max_age=np.int64(3))
    assert c.laser_mount == (0.1, 0.0, 0.2) and c.candidate_max_age == 3


@pytest.mark.parametrize('field, value', [
    ('wheel_separation', 0.0), ('wheel_separation', float('nan')), ('motion_noise_k', -1e-3),
    ('laser_mount', (0.0, 0.0)), ('laser_mount', (0.0, float('inf'), 0.0)),
    ('laser_mount', 'abc'), ('gate_confidence', 1.0), ('joint_confidence', 0.0),
    ('extent_gap', -0.1), ('candidate_confirmations', 0), ('candidate_confirmations', 2.5),
    ('candidate_max_age', 0), ('candidate_gate_confidence', 1.5), ('mode', 'slam'),
    ('min_init_points', -1), ('min_init_length', float('inf')), ('jcbb_max_nodes', 0),
    ('initial_capacity', True), ('wheel_separation', '0.5'),
])
def test_config_rejects_bad_values_naming_field(field, value):
    with pytest.raises(ValueError, match=field):
        EkfConfig(**{field: value})


# ------------------------------------------------------------------------------- update

def _after_update():
    """Return a mapped filter just after an update (its FEJ correction is non-zero)."""
    ekf, truth, rng = mapped_filter(moves=1)
    ekf.update(scan(truth, rng=rng))
    return ekf


def test_predict_travels_equals_one_prediction_per_step():
    """Several steps at once give the pose and P of as many predict() calls, FEJ included."""
    steps = [(0.05, 0.07), (0.0, 0.02), (-0.01, 0.03), (0.1, 0.08)]
    one = _after_update()
    many = _after_update()
    plain = _after_update()
    landmarks_before = one.P[3:, 3:].copy()
    for ds_l, ds_r in steps:
        one.predict(ds_l, ds_r)
    many.predict_travels(steps[:2])             # the correction is used by the first step only
    many.predict_travels(steps[2:])
    np.testing.assert_array_equal(many.pose, one.pose)
    np.testing.assert_allclose(many.P, one.P, rtol=1e-12, atol=1e-15)
    assert np.array_equal(many.P, many.P.T)
    # The map and its covariance are untouched by motion.
    np.testing.assert_array_equal(many.P[3:, 3:], landmarks_before)
    # The FEJ correction matters here: without it the composed P differs.
    plain._fej_offset[:] = 0.0
    plain.predict_travels(steps)
    assert np.abs(plain.P[:3] - one.P[:3]).max() > 1e3 * np.abs(many.P[:3] - one.P[:3]).max()


@pytest.mark.parametrize('travels', [[(0.1, float('nan'))], [(0.1, 0.2, 0.3)], 'fast', [[]]])
def test_predict_travels_rejects_bad_input_and_changes_nothing(travels):
    ekf, _, _ = mapped_filter(moves=1)
    before = snapshot(ekf)
    with pytest.raises(ValueError, match='travels'):
        ekf.predict_travels(travels)
    assert_same(snapshot(ekf), before)


def test_update_reusing_the_association_products_is_the_same_update(monkeypatch):
    """The association's joint-test products, reused by the update, change nothing."""
    import ekf_slam_ros.core.ekf as ekf_module
    reusing, truth, rng = mapped_filter(moves=1)
    fresh, _, _ = mapped_filter(moves=1)
    lines = scan(truth, rng=rng)
    used = []
    original = ekf_module.associate

    def spy(*args, **kwargs):
        result = original(*args, **kwargs)
        used.append(result.gain is not None)
        return result

    monkeypatch.setattr(ekf_module, 'associate', spy)
    reusing.update(lines)
    assert used == [True]
    monkeypatch.setattr(ekf_module, 'associate',
                        lambda *a, **kw: original(*a, **{**kw, 'prepare_update': False}))
    fresh.update(lines)
    assert_same(snapshot(reusing), snapshot(fresh))


def test_perfect_observation_shrinks_pose_variance_and_keeps_P_symmetric_psd():
    ekf, truth, _ = mapped_filter()
    before = np.diag(ekf.pose_cov).copy()
    report = ekf.update(scan(truth))
    assert isinstance(report, UpdateReport)
    assert len(report.matched) == len(ROOM)
    assert np.all(np.diag(ekf.pose_cov) < before)
    assert_psd(ekf.P)
    assert report.dof == 2 * len(ROOM) and 0.0 <= report.nis < chi2.ppf(0.999, report.dof)


@pytest.mark.parametrize('mode', ['mapping', 'localization'])
def test_expanded_joseph_form_equals_textbook_update(mode):
    ekf, truth, rng = mapped_filter()
    if mode == 'localization':
        d = ekf.to_map_dict()
        pose, pose_cov = ekf.pose, ekf.pose_cov
        ekf = EkfSlam(config(mode='localization'), pose=pose, pose_cov=pose_cov)
        ekf.load_map_dict(d)
        ekf.predict(0.1, 0.12)     # robot/landmark correlation builds up only in mapping
        truth = predict_pose(truth, 0.1, 0.12, B)
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    lines = scan(truth, rng=rng)
    cfg = ekf.config
    a = associate(x0, P0, lines.z(), lines.cov, lines.endpoints, ekf.extents,
                  mount=np.array(MOUNT), gate_confidence=cfg.gate_confidence,
                  joint_confidence=cfg.joint_confidence, extent_gap=cfg.extent_gap,
                  linearisation=ekf.first_estimates)
    n = x0.shape[0]
    rows = []
    for i, j in a.matches:
        H = np.zeros((2, n))
        H[:, :3] = a.H_pose[j]
        H[:, 3 + 2 * j:5 + 2 * j] = a.H_landmark[j]
        rows.append(H)
    H = np.vstack(rows)
    R = np.kron(np.eye(len(rows)), R_LINE)
    v = np.concatenate([lines.z()[i] - a.z_hat[j] for i, j in a.matches])
    v[0::2] = wrap_angle(v[0::2])
    S = H @ P0 @ H.T + R
    K = np.linalg.solve(S, H @ P0).T
    if mode == 'localization':
        K[3:] = 0.0
    IKH = np.eye(n) - K @ H
    P_expected = IKH @ P0 @ IKH.T + K @ R @ K.T
    x_expected = x0 + K @ v
    ids = ekf.landmark_ids.copy()
    report = ekf.update(lines)
    assert [i for i, _ in report.matched] == a.matches[:, 0].tolist()
    # Each match's innovation over its own predicted standard deviations, before the update.
    nu = v / np.sqrt(np.diagonal(S))
    assert [j for j, _, _ in report.innovations] == ids[a.matches[:, 1]].tolist()
    np.testing.assert_allclose([(ra, rr) for _, ra, rr in report.innovations],
                               nu.reshape(-1, 2), rtol=1e-9)
    dx = ekf.x - x_expected
    dx[2::2] = wrap_angle(dx[2::2])
    np.testing.assert_allclose(dx, 0.0, atol=1e-12)
    np.testing.assert_allclose(ekf.P, P_expected, rtol=1e-9, atol=1e-14)
    assert report.nis == pytest.approx(float(v @ np.linalg.solve(S, v)), rel=1e-9)
    assert_psd(ekf.P)


def test_localization_mode_keeps_the_map_fixed_and_adds_nothing():
    ekf, truth, rng = mapped_filter()
    loc = EkfSlam(config(mode='localization', candidate_confirmations=1), pose=ekf.pose,
                  pose_cov=ekf.pose_cov)
    loc.load_map_dict(ekf.to_map_dict())
    lines0, P_ll0 = loc.landmarks, loc.P[3:, 3:].copy()
    ids0, ext0 = loc.landmark_ids, loc.extents
    stray = [[[-1.0, -2.5], [0.5, -2.0]]]            # a wall not in the map
    for _ in range(5):
        loc.predict(0.05, 0.1)
        truth = predict_pose(truth, 0.05, 0.1, B)
        report = loc.update(scan(truth, segments=np.concatenate([ROOM, stray]), rng=rng))
        assert report.new_landmarks == [] and report.candidates_added == 0
        assert len(report.matched) == len(ROOM)
    np.testing.assert_array_equal(loc.landmarks, lines0)
    np.testing.assert_array_equal(loc.P[3:, 3:], P_ll0)
    np.testing.assert_array_equal(loc.landmark_ids, ids0)
    np.testing.assert_array_equal(loc.extents, ext0)
    assert loc.candidates == ()
    err = loc.pose - truth
    err[2] = wrap_angle(err[2])
    assert float(err @ np.linalg.solve(loc.pose_cov, err)) < chi2.ppf(0.999, 3)


def test_update_normalises_a_landmark_pushed_to_negative_r(monkeypatch):
    # A line 1 cm from the map origin with a loose r; the robot sees it 5 cm on the other side.
    ekf = EkfSlam(config(), pose=[-3.0, 0.0, 0.0], pose_cov=np.diag([1e-6, 1e-6, 1e-8]))
    ekf.load_map_dict({'version': 1, 'landmarks': [
        {'id': 7, 'alpha': 0.0, 'r': 0.01, 'extent': [-2.0, 2.0],
         'cov': [[1e-6, 0.0], [0.0, 0.04]]}]})
    seg = np.array([[-0.05, -1.0], [-0.05, 1.0]])
    truth = np.array([-3.0, 0.0, 0.0])
    lines = scan(truth, segments=[seg], R=np.diag([1e-6, 1e-6]))
    z_before = predict_lines(ekf.pose, ekf.landmarks, np.array(MOUNT))[0]
    # The same update without the normalisation, for the covariance it must transform.
    raw = copy.deepcopy(ekf)
    with monkeypatch.context() as patch:
        patch.setattr(EkfSlam, '_normalise_landmarks', lambda self: None)
        raw.update(lines)
    assert raw.landmarks[0, 1] < 0.0
    report = ekf.update(lines)
    # (α, r) → (α + π, −r): P becomes J P Jᵀ with J = diag(1, 1, 1, 1, −1).
    J = np.diag([1.0, 1.0, 1.0, 1.0, -1.0])
    np.testing.assert_allclose(ekf.P, J @ raw.P @ J, rtol=1e-12, atol=1e-18)
    assert raw.P[0, 4] != 0.0
    assert report.matched == [(0, 7)]
    alpha, r = ekf.landmarks[0]
    assert r >= 0.0 and abs(wrap_angle(alpha - np.pi)) < 1e-3 and r == pytest.approx(0.05, 1e-2)
    # The same line, so the prediction from it is unchanged by the normalisation.
    z_after = predict_lines(ekf.pose, ekf.landmarks, np.array(MOUNT))[0]
    assert z_after[0, 1] == pytest.approx(lines.r[0], abs=2e-3)
    assert abs(wrap_angle(z_after[0, 0] - z_before[0, 0])) < 1e-3
    # Extent follows the reversed direction: the segment spans y ∈ [−1, 1] ∪ [−2, 2].
    np.testing.assert_allclose(ekf.extents[0], [-2.0, 2.0], atol=1e-2)
    seg_map = ekf.endpoints(7)
    np.testing.assert_allclose(seg_map[:, 0], -0.05, atol=2e-3)
    assert_psd(ekf.P)


# ------------------------------------------------------------------------ initialisation

def test_new_landmark_covariance_matches_augmented_state_jacobian():
    ekf, truth, rng = mapped_filter()
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    new_wall = np.array([[-3.0, -3.0], [-1.0, -2.2]])
    lines = scan(truth, segments=[new_wall], rng=rng)
    report = ekf.update(lines)
    assert report.matched == [] and len(report.new_landmarks) == 1
    n = x0.shape[0]
    pose = x0[:3]
    z = lines.z()[0]
    m_w, J_pose, J_z = line_to_map(pose, z, np.array(MOUNT))
    np.testing.assert_allclose(ekf.landmarks[-1], m_w, atol=1e-12)
    # Seed formula for the diagonal block.
    P_mm = J_z @ R_LINE @ J_z.T + J_pose @ P0[:3, :3] @ J_pose.T
    np.testing.assert_allclose(ekf.P[n:, n:], P_mm, rtol=1e-12, atol=1e-18)
    # The whole augmented covariance: G P Gᵀ + G_z R G_zᵀ with G = [I; J_pose 0].
    G = np.zeros((n + 2, n))
    G[:n] = np.eye(n)
    G[n:, :3] = J_pose
    G_z = np.zeros((n + 2, 2))
    G_z[n:] = J_z
    np.testing.assert_allclose(ekf.P, G @ P0 @ G.T + G_z @ R_LINE @ G_z.T, rtol=1e-12,
                               atol=1e-18)
    np.testing.assert_array_equal(ekf.x[:n], x0)
    assert_psd(ekf.P)


def test_new_landmark_cross_covariance_matches_sampling():
    ekf, truth, rng = mapped_filter()
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    lines = scan(truth, segments=[[[-3.0, -3.0], [-1.0, -2.2]]])
    ekf.update(lines)
    n = x0.shape[0]
    samples = rng.multivariate_normal(x0, P0, size=20000)
    zs = rng.multivariate_normal(lines.z()[0], R_LINE, size=20000)
    m = np.array([line_to_map(s[:3], zz, np.array(MOUNT))[0] for s, zz in zip(samples, zs)])
    joint = np.cov(np.column_stack([samples[:, :5], m]).T)
    scale = np.sqrt(np.outer(np.diag(joint), np.diag(joint)))
    got = ekf.P[np.ix_([0, 1, 2, 3, 4, n, n + 1], [0, 1, 2, 3, 4, n, n + 1])]
    # Correlation coefficients agree to sampling error (~1/√N).
    np.testing.assert_allclose(got / scale, joint / scale, atol=0.03)


def test_spurious_single_line_never_enters_the_map():
    ekf, truth, rng = mapped_filter(confirmations=2)
    m0 = ekf.num_landmarks
    ghost = [[[-1.0, -2.5], [0.5, -2.0]]]
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, ghost]), rng=rng))
    assert report.candidates_added == 1 and report.new_landmarks == []
    for _ in range(ekf.config.candidate_max_age + 2):
        report = ekf.update(scan(truth, rng=rng))
        assert report.new_landmarks == []
    assert ekf.num_landmarks == m0
    assert ekf.candidates == ()


@pytest.mark.parametrize('confirmations, max_age', [(2, 10), (4, 10), (4, 3)])
def test_candidate_reobserved_enough_times_enters_the_map(confirmations, max_age):
    # (4, 3): the most confirmations a candidate_max_age allows, seen in every scan.
    ekf, truth, rng = mapped_filter(confirmations=confirmations, candidate_max_age=max_age)
    m0 = ekf.num_landmarks
    wall = np.array([[-1.0, -2.5], [0.5, -2.0]])
    for k in range(confirmations):
        ekf.predict(0.02, 0.02)
        truth = predict_pose(truth, 0.02, 0.02, B)
        report = ekf.update(scan(truth, segments=np.concatenate([ROOM, [wall]]), rng=rng))
        if k < confirmations - 1:
            assert report.new_landmarks == [] and len(ekf.candidates) == 1
            assert ekf.candidates[0].count == k + 1
        else:
            assert len(report.new_landmarks) == 1 and report.candidates_confirmed == 1
    assert ekf.num_landmarks == m0 + 1 and ekf.candidates == ()
    line = ekf.landmarks[-1]
    expected = line_of(wall)
    assert abs(wrap_angle(line[0] - expected[0])) < 0.02 and abs(line[1] - expected[1]) < 0.05
    # The new landmark's segment is the observed wall.
    np.testing.assert_allclose(np.sort(ekf.endpoints(report.new_landmarks[0]), axis=0),
                               np.sort(wall, axis=0), atol=0.08)
    # Seen again, it is matched rather than mapped twice.
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, [wall]]), rng=rng))
    assert report.new_landmarks == [] and len(report.matched) == len(ROOM) + 1


def test_candidates_expire_and_small_lines_are_ignored():
    ekf, truth, rng = mapped_filter(confirmations=3, candidate_max_age=3, min_init_points=10,
                                    min_init_length=0.5)
    wall = np.array([[-1.0, -2.5], [0.5, -2.0]])
    ekf.update(scan(truth, segments=np.concatenate([ROOM, [wall]]), rng=rng))
    assert len(ekf.candidates) == 1
    expired = 0
    for _ in range(3):
        expired += ekf.update(scan(truth, rng=rng)).candidates_expired
    assert expired == 1 and ekf.candidates == ()
    # Seen again after expiry: a fresh candidate, not a landmark.
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, [wall]]), rng=rng))
    assert report.candidates_added == 1 and ekf.candidates[0].count == 1
    few = scan(truth, segments=[[[-1.0, -2.8], [0.5, -3.3]]], n_points=5)
    short = scan(truth, segments=[[[-1.0, 0.0], [-0.8, 0.0]]])
    for lines in (few, short):
        report = ekf.update(lines)
        assert report.ignored_small == [0] and report.candidates_added == 0


def test_confirmations_a_candidate_cannot_reach_are_refused():
    """
    Refuse more confirmations than a candidate can get before it expires.

    A candidate expires candidate_max_age scans after its first sighting, seen once a scan.
    More confirmations than candidate_max_age + 1 could never be reached: nothing would ever
    be mapped, silently. The configuration refuses it, naming both parameters.
    """
    with pytest.raises(ValueError, match=r'candidate_confirmations must be <= '
                       r'candidate_max_age \+ 1 \(4\)'):
        EkfConfig(candidate_confirmations=5, candidate_max_age=3)
    assert EkfConfig(candidate_confirmations=4, candidate_max_age=3).candidate_max_age == 3


def test_capacity_growth_gives_the_same_filter():
    results = []
    for capacity in (1, 64):
        ekf = EkfSlam(config(candidate_confirmations=1, initial_capacity=capacity),
                      pose_cov=np.diag([1e-4, 1e-4, 1e-5]))
        rng = np.random.default_rng(2)
        truth = np.zeros(3)
        for k in range(len(ROOM)):
            ekf.update(scan(truth, segments=ROOM[:k + 1], rng=rng))
            ekf.predict(0.05, 0.07)
            truth = predict_pose(truth, 0.05, 0.07, B)
        results.append(snapshot(ekf))
    assert results[0][0].shape == (3 + 2 * len(ROOM),)
    np.testing.assert_allclose(results[0][0], results[1][0], atol=0, rtol=0)
    np.testing.assert_allclose(results[0][1], results[1][1], atol=0, rtol=0)
    np.testing.assert_array_equal(results[0][2], np.arange(len(ROOM)))


# ------------------------------------------------------------------------- bad numbers

@pytest.mark.parametrize('field, index', [('alpha', (1,)), ('r', (0,)), ('cov', (2, 1, 1)),
                                          ('endpoints', (3, 0, 1))])
@pytest.mark.parametrize('bad', [float('nan'), float('inf')])
def test_bad_numbers_in_lines_raise_and_leave_state_unchanged(field, index, bad):
    ekf, truth, rng = mapped_filter(confirmations=2)
    ekf.update(scan(truth, segments=np.concatenate([ROOM, [[[-1, -2.5], [0.5, -2]]]]), rng=rng))
    assert len(ekf.candidates) == 1
    before = snapshot(ekf)
    lines = scan(truth, rng=rng)
    arr = getattr(lines, field).astype(float)
    arr[index] = bad
    lines = dataclasses.replace(lines, **{field: arr})
    with pytest.raises(ValueError, match=f'lines.{field}'):
        ekf.update(lines)
    assert_same(snapshot(ekf), before)


@pytest.mark.parametrize('u', [(float('nan'), 0.1), (0.1, float('inf')), (0.1, None)])
def test_bad_wheel_travel_raises_and_leaves_state_unchanged(u):
    ekf, _, _ = mapped_filter()
    before = snapshot(ekf)
    with pytest.raises(ValueError, match='ds_l' if u[0] != 0.1 else 'ds_r'):
        ekf.predict(*u)
    assert_same(snapshot(ekf), before)


def test_malformed_covariance_and_shapes_raise():
    ekf, truth, _ = mapped_filter()
    before = snapshot(ekf)
    lines = scan(truth)
    cov = lines.cov.copy()
    cov[0] = [[1e-4, 0.0], [0.0, -1e-4]]
    with pytest.raises(ValueError, match=r'lines.cov\[0\]'):
        ekf.update(dataclasses.replace(lines, cov=cov))
    with pytest.raises(ValueError, match='lines.r'):
        ekf.update(dataclasses.replace(lines, r=lines.r[:-1]))
    assert_same(snapshot(ekf), before)


@pytest.mark.parametrize('field, index', [('r', (2,)), ('r', (0,)), ('endpoints', (1, 1, 0))])
def test_lines_beyond_any_laser_range_raise_and_leave_state_unchanged(field, index):
    # A line 1e300 m away would square to inf in the gate; it is refused, not mapped.
    ekf, truth, rng = mapped_filter()
    before = snapshot(ekf)
    lines = scan(truth, rng=rng)
    arr = getattr(lines, field).astype(float)
    arr[index] = -1e300 if index == (0,) else 1e300
    with pytest.raises(ValueError, match='no laser sees that far'):
        ekf.update(dataclasses.replace(lines, **{field: arr}))
    assert_same(snapshot(ekf), before)
    lines = scan(truth, rng=rng)
    arr = getattr(lines, field).astype(float)
    arr[index] = 9e5                                  # far, but within the bound
    ekf.update(dataclasses.replace(lines, **{field: arr}))
    assert np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))


# ------------------------------------------------------------------------------- maps

def test_map_dict_round_trip_through_yaml():
    ekf, truth, rng = mapped_filter()
    ekf.update(scan(truth, rng=rng))
    d = yaml.safe_load(yaml.safe_dump(ekf.to_map_dict()))
    assert d['version'] == 1 and len(d['landmarks']) == len(ROOM)
    other = EkfSlam(config(), pose=[1.0, 2.0, 0.5], pose_cov=np.eye(3) * 1e-3)
    other.load_map_dict(d)
    np.testing.assert_array_equal(other.landmark_ids, ekf.landmark_ids)
    np.testing.assert_allclose(other.landmarks, ekf.landmarks, rtol=0, atol=0)
    np.testing.assert_allclose(other.extents, ekf.extents, rtol=0, atol=0)
    np.testing.assert_allclose(other.P[3:, 3:], ekf.P[3:, 3:], rtol=0, atol=0)
    np.testing.assert_array_equal(other.P[:3, 3:], 0.0)
    np.testing.assert_array_equal(other.pose, [1.0, 2.0, 0.5])
    # Without the full block, the per-landmark blocks are used.
    small = ekf.to_map_dict(full_covariance=False)
    assert 'covariance' not in small
    other.load_map_dict(small)
    j = 2 * 2 + 3
    np.testing.assert_allclose(other.P[j:j + 2, j:j + 2], ekf.P[j:j + 2, j:j + 2])
    assert other.P[3, 5] == 0.0
    # New ids continue after the loaded ones.
    new = EkfSlam(config(candidate_confirmations=1))
    new.load_map_dict(d)
    report = new.update(scan(np.zeros(3), segments=[[[-1.0, -2.5], [0.5, -2.0]]]))
    assert report.new_landmarks == [max(ekf.landmark_ids) + 1]


def test_a_map_without_landmarks_loads_as_saved():
    """Saved before any landmark was confirmed: the 0 × 0 covariance is written as []."""
    empty = EkfSlam(config()).to_map_dict()
    assert empty['landmarks'] == [] and empty['covariance'] == []
    ekf, _, _ = mapped_filter()
    full = ekf.to_map_dict()
    pose, pose_cov = ekf.pose.copy(), ekf.pose_cov.copy()
    for d in (empty, yaml.safe_load(yaml.safe_dump(empty))):
        ekf.load_map_dict(d)
        assert ekf.num_landmarks == 0 and ekf.P.shape == (3, 3)
        np.testing.assert_array_equal(ekf.pose, pose)
        np.testing.assert_array_equal(ekf.pose_cov, pose_cov)
        ekf.load_map_dict(full)
        assert ekf.num_landmarks == len(full['landmarks']) > 0
    fresh = EkfSlam(config())
    fresh.load_map_dict(empty)
    assert fresh.num_landmarks == 0 and fresh.to_map_dict() == empty


def _mutations():
    base = {'version': 1, 'landmarks': [
        {'id': 3, 'alpha': 0.5, 'r': 2.0, 'extent': [-1.0, 1.0],
         'cov': [[1e-4, 0.0], [0.0, 1e-3]]},
        {'id': 4, 'alpha': -1.0, 'r': 3.0, 'extent': [0.0, 2.0],
         'cov': [[1e-4, 1e-5], [1e-5, 1e-3]]}]}

    def edit(fn):
        d = yaml.safe_load(yaml.safe_dump(base))
        fn(d)
        return d
    return base, [
        ('version', edit(lambda d: d.update(version=2))),
        ('list', edit(lambda d: d.update(landmarks={'a': 1}))),
        ('lacks', edit(lambda d: d['landmarks'][0].pop('r'))),
        ('id', edit(lambda d: d['landmarks'][0].update(id=-1))),
        ('unique', edit(lambda d: d['landmarks'][1].update(id=3))),
        ('alpha', edit(lambda d: d['landmarks'][0].update(alpha=float('nan')))),
        ('r must be', edit(lambda d: d['landmarks'][0].update(r=-1.0))),
        ('extent', edit(lambda d: d['landmarks'][0].update(extent=[2.0, 1.0]))),
        ('extent', edit(lambda d: d['landmarks'][0].update(extent=[1.0]))),
        ('cov', edit(lambda d: d['landmarks'][0].update(cov='x'))),
        ('positive', edit(lambda d: d['landmarks'][0].update(cov=[[1e-4, 0], [0, -1e-3]]))),
        ('symmetric', edit(lambda d: d['landmarks'][1].update(cov=[[1e-4, 0], [1e-5, 1e-3]]))),
        ('covariance', edit(lambda d: d.update(covariance=[[1.0]]))),
        ('covariance', edit(lambda d: d.update(covariance=[]))),
        ('next_id', edit(lambda d: d.update(next_id='7'))),
    ]


def test_load_map_dict_rejects_malformed_maps_and_leaves_state_untouched():
    ekf, truth, rng = mapped_filter(confirmations=2)
    ekf.update(scan(truth, segments=np.concatenate([ROOM, [[[-1, -2.5], [0.5, -2]]]]), rng=rng))
    before = snapshot(ekf)
    base, bad = _mutations()
    for needle, d in bad:
        with pytest.raises(ValueError, match=needle):
            ekf.load_map_dict(d)
        assert_same(snapshot(ekf), before)
    with pytest.raises(ValueError, match='dict'):
        ekf.load_map_dict([1, 2])
    ekf.load_map_dict(base)
    np.testing.assert_array_equal(ekf.landmark_ids, [3, 4])


def test_reset_clears_the_map_and_ids_are_never_reused():
    ekf, truth, _ = mapped_filter()
    ids = set(ekf.landmark_ids.tolist())
    ekf.reset(pose=[1.0, 1.0, 0.0])
    assert ekf.num_landmarks == 0 and ekf.x.shape == (3,) and ekf.scan_index == 0
    np.testing.assert_array_equal(ekf.pose, [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(ekf.pose_cov, 0.0)
    report = ekf.update(scan(np.array([1.0, 1.0, 0.0])))
    assert len(report.new_landmarks) == len(ROOM)
    assert not ids & set(report.new_landmarks)
    kept = ekf.landmarks
    ekf.reset(pose=[0.0, 0.0, 0.1], pose_cov=np.eye(3) * 1e-4, keep_map=True)
    np.testing.assert_array_equal(ekf.landmarks, kept)
    np.testing.assert_array_equal(ekf.P[:3, 3:], 0.0)
    with pytest.raises(ValueError, match='pose_cov'):
        ekf.reset(pose_cov=-np.eye(3))


def test_state_views_are_read_only_and_segments_lie_on_their_lines():
    ekf, truth, _ = mapped_filter()
    with pytest.raises(ValueError):
        ekf.x[0] = 1.0
    with pytest.raises(ValueError):
        ekf.P[0, 0] = 1.0
    seg = ekf.segments()
    assert seg.shape == (len(ROOM), 2, 2)
    lines = ekf.landmarks
    normal = np.stack([np.cos(lines[:, 0]), np.sin(lines[:, 0])], axis=1)
    np.testing.assert_allclose(np.einsum('kij,kj->ki', seg, normal), lines[:, 1:2] * [1, 1],
                               atol=1e-12)
    # Each landmark's segment covers the wall it came from.
    for j, wall in enumerate(ROOM):
        lengths = np.linalg.norm(seg[j, 1] - seg[j, 0])
        assert lengths == pytest.approx(np.linalg.norm(wall[1] - wall[0]), abs=0.1)
    with pytest.raises(ValueError, match='unknown landmark id'):
        ekf.endpoints(999)


# ------------------------------------------------------------------------- consistency

def toy_world_nees(*, runs, steps, k_noise, u_true, seed):
    """
    Run the room with noisy wheel travel; return pose NEES (runs, steps) and the filters.

    Each run starts from a true pose drawn from the filter's prior and drives a constant
    (Δs_l, Δs_r) = ``u_true`` (m) with wheel noise of variance k|Δs|, seeing every wall.
    """
    u_true = np.asarray(u_true, dtype=float)
    nees = np.zeros((runs, steps))
    filters = []
    for run in range(runs):
        rng = np.random.default_rng(seed + run)
        P0 = np.diag([1e-4, 1e-4, 2e-5])
        truth = rng.multivariate_normal([0.0, 0.0, 0.0], P0)
        ekf = EkfSlam(config(motion_noise_k=k_noise), pose=np.zeros(3), pose_cov=P0)
        for t in range(steps):
            truth = predict_pose(truth, *u_true, B)
            u = u_true + rng.normal(0.0, np.sqrt(k_noise * np.abs(u_true)))
            ekf.predict(*u)
            ekf.update(scan(truth, rng=rng))
            e = ekf.pose - truth
            e[2] = wrap_angle(e[2])
            nees[run, t] = e @ np.linalg.solve(ekf.pose_cov, e)
        filters.append(ekf)
    return nees, filters


def test_pose_nees_on_a_toy_world_is_consistent():
    # Wheel noise and step length of a real robot at 10 Hz (heading σ ≈ 0.01 rad per step): in
    # that regime the linearised filter is consistent. (With much larger heading noise per step
    # EKF-SLAM is known to turn overconfident; that is the filter, not these checks.) The path
    # is a 1.8 m-radius circle that passes through the inner wall's line, so the laser also sees
    # a line from both sides and edge-on.
    runs = 20
    nees, filters = toy_world_nees(runs=runs, steps=150, k_noise=2e-4, u_true=(0.04, 0.05),
                                   seed=100)
    assert all(ekf.num_landmarks == len(ROOM) for ekf in filters)
    # Average NEES over the runs inside its two-sided 95 % band at most steps.
    lo, hi = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    anees = nees.mean(axis=0)
    assert np.mean((anees >= lo) & (anees <= hi)) >= 0.85, anees
    # Single-run NEES below the 95 % bound about 95 % of the time.
    assert np.mean(nees <= chi2.ppf(0.95, 3)) >= 0.88


def test_outlier_of_a_known_line_does_not_start_a_candidate():
    ekf, truth, rng = mapped_filter(confirmations=2)
    lines = scan(truth)
    # Push one line outside its association gate but inside the exclusion gate.
    a = associate(ekf.x.copy(), ekf.P.copy(), lines.z(), lines.cov, lines.endpoints,
                  ekf.extents, mount=np.array(MOUNT))
    j = a.matches[0, 1]
    H = np.zeros((2, ekf.x.shape[0]))
    H[:, :3] = a.H_pose[j]
    H[:, 3 + 2 * j:5 + 2 * j] = a.H_landmark[j]
    assert a.matches[0, 0] == 0
    S = H @ ekf.P @ H.T + R_LINE
    alpha, r = lines.alpha.copy(), lines.r.copy()
    alpha[0] = a.z_hat[j, 0]
    cfg = ekf.config
    d2 = 0.5 * (chi2.ppf(cfg.gate_confidence, 2) + chi2.ppf(cfg.new_landmark_confidence, 2))
    r[0] = a.z_hat[j, 1] + np.sqrt(d2 / np.linalg.solve(S, [0.0, 1.0])[1])
    report = ekf.update(dataclasses.replace(lines, alpha=alpha, r=r))
    assert report.dropped_near == [0]
    assert report.candidates_added == 0 and ekf.candidates == ()
    assert len(report.matched) == len(ROOM) - 1


def test_empty_scan_only_ages_candidates():
    ekf, truth, rng = mapped_filter(confirmations=2, candidate_max_age=2)
    ekf.update(scan(truth, segments=np.concatenate([ROOM, [[[-1, -2.5], [0.5, -2]]]]), rng=rng))
    x0 = ekf.x.copy()
    r1 = ekf.update(Lines())
    assert r1.matched == [] and r1.nis == 0.0 and r1.dof == 0
    np.testing.assert_array_equal(ekf.x, x0)
    assert ekf.update(Lines()).candidates_expired == 1


@pytest.mark.parametrize('confirmations', [1, 2])
def test_a_new_wall_split_in_two_pieces_becomes_one_landmark(confirmations):
    ekf, truth, rng = mapped_filter(confirmations=confirmations)
    m0 = ekf.num_landmarks
    pieces = np.array([[[-1.0, -2.5], [-0.4, -2.3]], [[0.0, -2.1667], [0.5, -2.0]]])
    for _ in range(confirmations):
        report = ekf.update(scan(truth, segments=np.concatenate([ROOM, pieces]), rng=rng))
    assert len(report.new_landmarks) == 1 and ekf.num_landmarks == m0 + 1
    t = ekf.extents[-1]
    assert t[1] - t[0] == pytest.approx(np.linalg.norm(pieces[1, 1] - pieces[0, 0]), abs=0.05)
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, pieces]), rng=rng))
    assert report.new_landmarks == [] and report.candidates_added == 0
    # The pieces are fused into one observation of the landmark, never mapped twice.
    new_id = int(ekf.landmark_ids[-1])
    piece_obs = [len(ROOM), len(ROOM) + 1]
    assert piece_obs in report.merged_observations
    assert sorted(i for i, j in report.matched if j == new_id) == piece_obs
    assert not set(piece_obs) & set(report.dropped_ambiguous)


def test_in_place_product_and_symmetrisation():
    from ekf_slam_ros.core.ekf import _subtract_product, _symmetrise_in_place
    rng = np.random.default_rng(9)
    n = 301
    X = rng.normal(size=(n, n))
    P = X @ X.T
    At, Bt = rng.normal(size=(8, n)), rng.normal(size=(8, n))
    expected = P - At.T @ Bt
    work = P.copy()
    _subtract_product(work, At, Bt)
    np.testing.assert_allclose(work, expected, rtol=1e-12, atol=1e-10)
    asym = rng.normal(size=(n, n))
    sym = asym.copy()
    _symmetrise_in_place(sym)
    np.testing.assert_array_equal(sym, sym.T)
    np.testing.assert_array_equal(sym, 0.5 * (asym + asym.T))


def test_large_map_update_matches_textbook_and_stays_symmetric():
    # 80 landmarks (n = 163): past the size where P is re-symmetrised only every 16th update.
    rng = np.random.default_rng(4)
    m = 80
    alpha = rng.uniform(-np.pi, np.pi, m)
    r = rng.uniform(1.0, 8.0, m)
    d = {'version': 1, 'landmarks': [
        {'id': j, 'alpha': float(alpha[j]), 'r': float(r[j]), 'extent': [-50.0, 50.0],
         'cov': [[1e-5, 0.0], [0.0, 1e-4]]} for j in range(m)]}
    # Random lines with one huge extent: some pairs pass the physical duplicate test, and
    # this test is about the update algebra alone (no fusion, no recovery).
    ekf = EkfSlam(config(duplicate_alpha=0.0, recovery_xy_std=0.0, recovery_theta_std=0.0),
                  pose_cov=np.diag([1e-3, 1e-3, 1e-4]))
    ekf.load_map_dict(d)
    truth = np.zeros(3)
    lines_true = np.column_stack([alpha, r])
    for step in range(20):
        ekf.predict(0.02, 0.03)
        truth = predict_pose(truth, 0.02, 0.03, B)
        pick = rng.choice(m, size=10, replace=False)
        z, _, _ = predict_lines(truth, lines_true[pick], np.array(MOUNT))
        z = z + rng.multivariate_normal(np.zeros(2), R_LINE, size=10)
        ends = np.zeros((10, 2, 2))
        ends[:, 1, 0] = 0.01          # extents are huge, so any short segment will do
        lines = Lines(alpha=wrap_angle(z[:, 0]), r=z[:, 1], cov=np.repeat(R_LINE[None], 10, 0),
                      endpoints=ends, n_points=np.full(10, 30))
        x0, P0 = ekf.x.copy(), ekf.P.copy()
        a = associate(x0, P0, lines.z(), lines.cov, lines.endpoints, ekf.extents,
                      mount=np.array(MOUNT), exclusion_confidence=0.9999,
                      linearisation=ekf.first_estimates)
        ekf.update(lines)
        if a.matches.shape[0] == 0:
            continue
        n = x0.shape[0]
        H = np.zeros((2 * a.matches.shape[0], n))
        for row, (_, j) in enumerate(a.matches):
            H[2 * row:2 * row + 2, :3] = a.H_pose[j]
            H[2 * row:2 * row + 2, 3 + 2 * j:5 + 2 * j] = a.H_landmark[j]
        R = np.zeros((H.shape[0], H.shape[0]))
        for row in range(a.matches.shape[0]):
            R[2 * row:2 * row + 2, 2 * row:2 * row + 2] = a.matched_R[row]
        S = H @ P0 @ H.T + R
        K = np.linalg.solve(S, H @ P0).T
        IKH = np.eye(n) - K @ H
        np.testing.assert_allclose(ekf.P, IKH @ P0 @ IKH.T + K @ R @ K.T, rtol=1e-8,
                                   atol=1e-13)
        P = ekf.P
        assert np.abs(P - P.T).max() <= 1e-12 * np.abs(P).max()
    assert_psd(0.5 * (ekf.P + ekf.P.T))


def test_two_landmarks_of_one_wall_are_fused_when_their_extents_meet():
    ekf, truth, rng = mapped_filter(confirmations=1)
    m0 = ekf.num_landmarks
    low = np.array([[-3.5, -3.0], [-3.5, -2.0]])     # two far-apart parts of the line x = −3.5
    high = np.array([[-3.5, 1.5], [-3.5, 3.0]])
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, [low, high]]), rng=rng))
    assert len(report.new_landmarks) == 2 and ekf.num_landmarks == m0 + 2
    first, second = report.new_landmarks
    whole = np.array([[-3.5, -3.0], [-3.5, 3.0]])
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, [whole]]), rng=rng))
    assert report.merged == [(first, second)]
    assert ekf.num_landmarks == m0 + 1 and second not in ekf.landmark_ids
    seg = ekf.endpoints(first)
    assert np.ptp(seg[:, 1]) == pytest.approx(6.0, abs=0.05)
    assert_psd(ekf.P)
    # Seen again: one landmark, matched, nothing new.
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, [whole]]), rng=rng))
    assert report.new_landmarks == [] and report.merged == []
    assert (len(ROOM), first) in report.matched


def test_fusion_is_the_exact_constraint_update_then_marginalisation():
    ekf, truth, rng = mapped_filter(confirmations=1)
    low = np.array([[-3.5, -3.0], [-3.5, -2.0]])
    high = np.array([[-3.5, 1.5], [-3.5, 3.0]])
    ekf.update(scan(truth, segments=np.concatenate([ROOM, [low, high]]), rng=rng))
    m = ekf.num_landmarks
    keep, drop = m - 2, m - 1
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    n = x0.shape[0]
    H = np.zeros((2, n))
    H[:, 3 + 2 * keep:5 + 2 * keep] = np.eye(2)
    H[:, 3 + 2 * drop:5 + 2 * drop] = -np.eye(2)
    v = -(H @ x0)
    v[0] = wrap_angle(v[0])
    S = H @ P0 @ H.T
    K = np.linalg.solve(S, H @ P0).T
    IKH = np.eye(n) - K @ H
    x1 = x0 + K @ v
    P1 = IKH @ P0 @ IKH.T
    rest = np.r_[0:3 + 2 * drop, 5 + 2 * drop:n]
    ekf._fuse(keep, drop)
    dx = ekf.x - x1[rest]
    dx[2::2] = wrap_angle(dx[2::2])
    np.testing.assert_allclose(dx, 0.0, atol=1e-10)
    np.testing.assert_allclose(ekf.P, P1[np.ix_(rest, rest)], rtol=1e-7, atol=1e-12)
    assert ekf.num_landmarks == m - 1


def test_first_estimate_jacobians_keep_a_noisy_run_consistent():
    # Heading noise of ≈ 0.05 rad per step with lines known to a few mrad: the textbook EKF
    # grows overconfident (its average NEES climbs past 10 within 100 steps here), the FEJ
    # filter stays near the χ²(3) mean.
    nees, filters = toy_world_nees(runs=20, steps=100, k_noise=0.002, u_true=(0.08, 0.11),
                                   seed=300)
    assert all(ekf.config.first_estimate_jacobians for ekf in filters)
    anees = nees.mean(axis=0)
    # Both ways: a filter with ten times the motion noise averages about 1.1 here.
    assert 2.0 < anees.mean() < 5.0 and anees.max() < 8.0, np.round(anees[::10], 2)


def _rotation_direction(ekf):
    """
    Return FEJ's unobservable direction, the world rotated about the map origin.

    Robot (−y, x, 1) at the propagated estimate x̂(k|k−1) = x − the pending correction; each
    line (1, 0): its angle turns, its distance to the origin does not.
    """
    x, y = ekf.x[:2] - ekf._fej_offset
    return np.concatenate([[-y, x, 1.0], np.tile([1.0, 0.0], ekf.num_landmarks)])


def test_a_robot_standing_still_gains_no_heading_information():
    """
    The global heading is unobservable: P_θθ cannot fall below its initial variance.

    Scans seen standing still (no prediction between the updates: the pipeline skips
    steps without wheel travel) must each be linearised as after a zero-motion step from
    the propagated pose, or each gains heading information the map cannot give (here 9 %
    of σ_θ0² after 200 scans).
    """
    theta_var = 1e-3
    rng = np.random.default_rng(4)
    truth = np.zeros(3)
    ekf = EkfSlam(config(motion_noise_k=0.02, candidate_confirmations=1),
                  pose=truth, pose_cov=np.diag([1e-6, 1e-6, theta_var]))
    ekf.update(scan(truth, rng=rng))
    for k in range(60):
        if k < 3:
            ekf.predict(0.3 + rng.normal() * 0.05, 0.35 + rng.normal() * 0.05)
            truth = predict_pose(truth, 0.3, 0.35, B)
        ekf.update(scan(truth, rng=rng))
        assert ekf.P[2, 2] >= theta_var * (1.0 - 1e-9), (k, ekf.P[2, 2] / theta_var)


def test_a_line_mapped_after_a_correction_turns_with_the_map():
    """
    A landmark started in the scan of a correction keeps the rotation direction.

    Its cross-covariance with the robot is J_pose P_rr, so J_pose = (P_rr⁻¹ P_r,m)ᵀ. Rotating
    the whole world about the origin turns the new line by the same angle and leaves its
    distance to the origin: J_pose N_robot = (1, 0), with N_robot at FEJ's pose.
    """
    ekf, truth, rng = mapped_filter(moves=3)
    wall = np.array([[-1.0, -2.5], [0.5, -2.0]])
    report = ekf.update(scan(truth, segments=np.concatenate([ROOM, [wall]]), rng=rng))
    assert len(report.new_landmarks) == 1 and len(report.matched) == len(ROOM)
    # The update corrected the position by millimetres: the FEJ pose differs from x.
    assert np.hypot(*ekf._fej_offset) > 3e-3
    j = ekf.landmark_index(report.new_landmarks[0])
    J_pose = np.linalg.solve(ekf.P[:3, :3], ekf.P[:3, 3 + 2 * j:5 + 2 * j]).T
    np.testing.assert_allclose(J_pose @ _rotation_direction(ekf)[:3], [1.0, 0.0], atol=1e-9)


def test_pieces_of_one_line_are_fused_by_information_weighting():
    from ekf_slam_ros.core.ekf import _merge_collinear
    R1 = np.array([[4e-6, 1e-6], [1e-6, 9e-6]])
    R2 = np.array([[1e-6, -2e-7], [-2e-7, 4e-6]])
    z = np.array([[0.30, 2.000], [0.301, 2.002], [0.30, 2.0]])
    R = np.stack([R1, R2, R1])
    # Pieces along the line α = 0.3, r = 2: t ∈ [0, 1], [1.5, 2.5] and far away [9, 10].
    n = np.array([np.cos(0.3), np.sin(0.3)])
    tan = np.array([-n[1], n[0]])
    ends = np.array([[n * 2 + tan * a, n * 2 + tan * b] for a, b in ((0, 1), (1.5, 2.5), (9, 10))])
    fz, fR, fe, fn, groups = _merge_collinear(z, R, ends, np.array([10, 20, 30]),
                                              gate=chi2.ppf(0.999, 2), gap=1.0)
    assert groups == [[0, 1], [2]]
    info = np.linalg.solve(R1, np.eye(2)) + np.linalg.solve(R2, np.eye(2))
    R_expected = np.linalg.solve(info, np.eye(2))
    z_expected = R_expected @ (np.linalg.solve(R1, z[0]) + np.linalg.solve(R2, z[1]))
    np.testing.assert_allclose(fR[0], R_expected, rtol=1e-9)
    np.testing.assert_allclose(fz[0], z_expected, rtol=1e-9)
    assert fn.tolist() == [30, 30]
    t = fe[0] @ np.array([-np.sin(fz[0, 0]), np.cos(fz[0, 0])])
    assert t.min() == pytest.approx(0.0, abs=0.01) and t.max() == pytest.approx(2.5, abs=0.01)


# ------------------------------------------------------------------- line noise floor

@pytest.mark.parametrize('field', ['line_noise_alpha', 'line_noise_r', 'line_roughness'])
@pytest.mark.parametrize('value', [-1e-3, float('nan'), 'x'])
def test_line_noise_floor_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        EkfConfig(**{field: value})


def _floor_pair(floor):
    """Two filters that mapped the room alike: one with the floor, one fed the inflated lines."""
    cov_floor = np.diag(np.asarray(floor, dtype=float) ** 2)
    pose, pose_cov = [0.3, -0.2, 0.4], np.diag([1e-3, 2e-3, 1e-4])
    with_floor = EkfSlam(config(candidate_confirmations=1, line_noise_alpha=floor[0],
                                line_noise_r=floor[1]), pose=pose, pose_cov=pose_cov)
    inflated = EkfSlam(config(candidate_confirmations=1), pose=pose, pose_cov=pose_cov)
    truth = np.array(pose)
    lines = scan(truth, rng=np.random.default_rng(5))
    with_floor.update(lines)
    inflated.update(dataclasses.replace(lines, cov=lines.cov + cov_floor))
    for _ in range(3):
        for ekf in (with_floor, inflated):
            ekf.predict(0.2, 0.25)
        truth = predict_pose(truth, 0.2, 0.25, B)
    return with_floor, inflated, truth, cov_floor


def test_line_noise_floor_is_the_observation_covariance_plus_its_diagonal():
    """A floor (σ_α, σ_r) updates exactly as lines whose covariance already holds it."""
    with_floor, inflated, truth, cov_floor = _floor_pair((0.01, 0.03))
    np.testing.assert_allclose(with_floor.P, inflated.P, rtol=0, atol=1e-15)
    lines = scan(truth, rng=np.random.default_rng(6))
    report_floor = with_floor.update(lines)
    report_inflated = inflated.update(dataclasses.replace(lines, cov=lines.cov + cov_floor))
    assert report_floor.matched == report_inflated.matched
    assert len(report_floor.matched) == len(ROOM)
    np.testing.assert_allclose(with_floor.x, inflated.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(with_floor.P, inflated.P, rtol=0, atol=1e-15)
    assert report_floor.nis == pytest.approx(report_inflated.nis, rel=1e-9)
    assert_psd(with_floor.P)


def test_line_noise_floor_associates_a_wall_seen_a_bend_away():
    """A line 8 cm off its landmark (a wall's bend) is matched with the floor, not without."""
    with_floor, _, truth, _ = _floor_pair((0.01, 0.03))
    plain, _, _ = mapped_filter()
    for ekf in (with_floor, plain):
        lines = scan(truth)
        bend = np.where(np.arange(len(ROOM)) == 0, 0.08, 0.0)
        lines = dataclasses.replace(lines, r=lines.r + bend)
        matched = {o for o, _ in ekf.update(lines).matched}
        if ekf is with_floor:
            assert matched == set(range(len(ROOM)))
        else:
            assert 0 not in matched and len(matched) == len(ROOM) - 1


def test_roughness_covariance_is_that_of_a_line_through_two_offset_ends():
    """Σ of (α, r) from independent offsets of the segment's ends, against Monte Carlo."""
    rng = np.random.default_rng(11)
    sigma = 0.02
    for alpha, r, t1, t2 in [(0.7, 2.0, 1.2, 1.9), (-2.5, 1.0, -0.4, 0.3), (3.0, 4.0, -3.0, -1.0)]:
        normal = np.array([np.cos(alpha), np.sin(alpha)])
        along = np.array([-normal[1], normal[0]])
        ends = r * normal + np.array([t1, t2])[:, None] * along          # (2, 2)
        cov = roughness_covariance(np.array([alpha]), ends[None], sigma)[0]
        offsets = rng.normal(0.0, sigma, (100_000, 2))
        p0 = ends[0] + offsets[:, :1] * normal
        p1 = ends[1] + offsets[:, 1:] * normal
        d = p1 - p0
        n = np.column_stack([d[:, 1], -d[:, 0]]) / np.linalg.norm(d, axis=1)[:, None]
        n *= np.sign(n @ normal)[:, None]                                  # the same side
        samples = np.column_stack([wrap_angle(np.arctan2(n[:, 1], n[:, 0]) - alpha),
                                   (n * p0).sum(axis=1) - r])
        # Whitened by the formula's Σ, the sampled covariance is the identity.
        chol = np.linalg.cholesky(cov)
        whitened = np.linalg.solve(chol, np.linalg.solve(chol, np.cov(samples.T)).T)
        np.testing.assert_allclose(whitened, np.eye(2), atol=0.03)
        assert cov[0, 0] == pytest.approx(2 * sigma ** 2 / (t2 - t1) ** 2)


def test_line_roughness_is_the_observation_covariance_plus_the_segment_term():
    """line_roughness σ updates exactly as lines whose covariance already holds its term."""
    pose, pose_cov = [0.3, -0.2, 0.4], np.diag([1e-3, 2e-3, 1e-4])
    rough = EkfSlam(config(candidate_confirmations=1, line_roughness=0.03), pose=pose,
                    pose_cov=pose_cov)
    inflated = EkfSlam(config(candidate_confirmations=1), pose=pose, pose_cov=pose_cov)
    truth = np.array(pose)
    rng = np.random.default_rng(5)
    for step in range(3):
        lines = scan(truth, rng=rng)
        extra = roughness_covariance(lines.alpha, lines.endpoints, 0.03)
        reports = [rough.update(lines),
                   inflated.update(dataclasses.replace(lines, cov=lines.cov + extra))]
        assert reports[0].matched == reports[1].matched
        assert len(reports[0].matched) == (0 if step == 0 else len(ROOM))
        np.testing.assert_allclose(rough.x, inflated.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rough.P, inflated.P, rtol=0, atol=1e-15)
        for ekf in (rough, inflated):
            ekf.predict(0.2, 0.25)
        truth = predict_pose(truth, 0.2, 0.25, B)
    assert_psd(rough.P)


def test_line_roughness_matches_a_tilted_short_piece_but_not_a_tilted_wall():
    """A 0.3 m piece tilted 8° by a wall's bend is matched; the whole wall tilted 8° is not."""
    matched = {}
    for roughness in (0.0, 0.02):
        for length in (0.3, None):
            ekf, truth, _ = mapped_filter(line_roughness=roughness)
            lines = scan(truth)
            ends = lines.endpoints.copy()
            if length is not None:
                # Wall 3's piece nearest the foot of its normal, tilted about its middle.
                foot = lines.r[3] * np.array([np.cos(lines.alpha[3]), np.sin(lines.alpha[3])])
                along = np.array([-np.sin(lines.alpha[3]), np.cos(lines.alpha[3])])
                ends[3] = foot + np.array([-0.5, 0.5])[:, None] * length * along
            tilt = np.radians(8.0)
            middle = ends[3].mean(axis=0)
            alpha = lines.alpha[3] + tilt
            r = middle @ np.array([np.cos(alpha), np.sin(alpha)])
            lines = dataclasses.replace(lines, alpha=lines.alpha + np.where(
                np.arange(len(ROOM)) == 3, alpha - lines.alpha, 0.0),
                r=np.where(np.arange(len(ROOM)) == 3, r, lines.r), endpoints=ends)
            matched[roughness, length] = 3 in {o for o, _ in ekf.update(lines).matched}
    assert matched == {(0.0, 0.3): False, (0.0, None): False, (0.02, 0.3): True,
                       (0.02, None): False}


# ------------------------------------------------------------------ odometry fault recovery

def faulted_filter(**kw):
    """Return a mapped filter whose odometry then misses 5° and 0.15 m of the motion."""
    # Low motion noise: the fault is many σ of the motion model (σ_θ ≈ 0.6°, σ_xy ≈ 4 cm).
    kw.setdefault('motion_noise_k', 1e-5)
    ekf, truth, rng = mapped_filter(confirmations=1, **kw)
    ekf.predict(0.2, 0.25)
    truth = predict_pose(truth, 0.2, 0.25, B)
    # The fault: the true pose moved on without the wheels telling (a slip, a bump).
    truth = truth + np.array([0.15 * np.cos(truth[2]), 0.15 * np.sin(truth[2]), np.radians(5)])
    return ekf, truth, rng


@pytest.mark.parametrize('field', ['recovery_xy_std', 'recovery_theta_std', 'duplicate_alpha',
                                   'duplicate_r', 'duplicate_overlap'])
@pytest.mark.parametrize('value', [-0.01, float('nan'), float('inf')])
def test_recovery_and_duplicate_options_reject_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        EkfConfig(**{field: value})


def test_an_odometry_fault_is_recovered_instead_of_mapping_the_room_twice():
    ekf, truth, rng = faulted_filter(recovery_xy_std=0.0, recovery_theta_std=0.0)
    m0 = ekf.num_landmarks
    lines = scan(truth, rng=rng)
    report = ekf.update(lines)
    # Without recovery the known walls fall outside their gates: nothing matches.
    assert not report.recovered and len(report.matched) <= 1
    assert len(report.new_landmarks) + len(report.dropped_near) + len(report.unmatched) >= 4

    ekf, truth, rng = faulted_filter()
    prior_sigma = np.sqrt(np.diag(ekf.pose_cov))
    report = ekf.update(scan(truth, rng=rng))
    assert report.recovered
    # Most walls match at once (the far ones moved too much even for the widened gate) ...
    assert len(report.matched) >= 4 and report.new_landmarks == []
    # ... and all of them from the corrected pose at the next scan: nothing mapped twice.
    report = ekf.update(scan(truth, rng=rng))
    assert len(report.matched) == len(ROOM) and not report.recovered
    assert ekf.num_landmarks == m0
    err = ekf.pose - truth
    err[2] = wrap_angle(err[2])
    assert np.all(np.abs(err) < [0.02, 0.02, np.radians(0.5)]), err
    # The widened covariance stays: afterwards the pose is less certain than the bare update
    # of an unfaulted scan would leave it, but still consistent with the error.
    assert np.all(np.sqrt(np.diag(ekf.pose_cov)) < prior_sigma + 0.01)
    assert err @ np.linalg.solve(ekf.pose_cov, err) < chi2.ppf(0.999, 3)
    assert_psd(ekf.P)


def test_an_ordinary_scan_never_triggers_recovery_and_is_unchanged_by_it():
    ekf_on, truth, rng = mapped_filter(confirmations=1)
    ekf_off, _, _ = mapped_filter(confirmations=1, recovery_xy_std=0.0, recovery_theta_std=0.0)
    # Two new walls (unmatched, so the retry runs) inside the known room.
    extra = np.array([[[0.0, -2.5], [1.5, -2.5]], [[-3.0, 0.0], [-3.0, 1.0]]])
    lines = scan(truth, segments=np.concatenate([ROOM, extra]), rng=rng)
    rep_on, rep_off = ekf_on.update(lines), ekf_off.update(lines)
    assert not rep_on.recovered
    assert rep_on.new_landmarks and rep_on.matched == rep_off.matched
    np.testing.assert_array_equal(ekf_on.x, ekf_off.x)
    np.testing.assert_array_equal(ekf_on.P, ekf_off.P)


# --------------------------------------------------------------- physical duplicate fusion

def two_copies_filter(offset, r_var=3.2e-5, **kw):
    """
    Return a map with one wall twice, ``offset`` (m) apart, each r known to √r_var.

    The default: 0.12 m apart is 15σ of their difference, beyond the χ² gate (3σ) and
    within duplicate_max_sigma (20σ).
    """
    base = line_of(ROOM[4])
    d = {'version': 1, 'landmarks': [
        {'id': 0, 'alpha': float(base[0]), 'r': float(base[1]), 'extent': [-2.0, 2.0],
         'cov': [[1e-8, 0.0], [0.0, r_var]]},
        {'id': 1, 'alpha': float(base[0]), 'r': float(base[1] + offset),
         'extent': [-1.0, 1.5], 'cov': [[1e-8, 0.0], [0.0, r_var]]}]}
    ekf = EkfSlam(config(**kw), pose_cov=np.diag([1e-6, 1e-6, 1e-8]))
    ekf.load_map_dict(d)
    return ekf


def test_one_wall_mapped_twice_is_fused_whatever_the_covariance_says():
    lines = scan(np.zeros(3), segments=ROOM[4:5])
    ekf = two_copies_filter(0.12)
    report = ekf.update(lines)
    assert report.merged == [(0, 1)] and list(ekf.landmark_ids) == [0]
    # The fused wall lies between the two copies and spans both extents.
    assert line_of(ROOM[4])[1] < ekf.landmarks[0, 1] < line_of(ROOM[4])[1] + 0.12
    np.testing.assert_allclose(ekf.extents[0], [-2.0, 2.0], atol=1e-4)
    assert_psd(ekf.P)
    # Switched off, or farther apart than duplicate_r, or barely overlapping: two walls.
    for ekf in (two_copies_filter(0.12, duplicate_alpha=0.0), two_copies_filter(0.3),
                two_copies_filter(0.12, duplicate_overlap=3.0)):
        report = ekf.update(lines)
        assert report.merged == [] and ekf.num_landmarks == 2


def test_two_surfaces_the_filter_holds_far_apart_are_not_fused():
    """
    Within the physical bounds but 85σ apart (each known to 1 mm): two surfaces.

    A wall and a cabinet 12 cm in front of it, both seen scan after scan, are known that
    well; fusing them moves the map and the pose by the whole difference. duplicate_max_sigma
    (20σ) leaves them apart; 0 removes the limit.
    """
    lines = scan(np.zeros(3), segments=ROOM[4:5])
    for sigma, merged in ((20.0, []), (90.0, [(0, 1)]), (0.0, [(0, 1)])):
        ekf = two_copies_filter(0.12, r_var=1e-6, duplicate_max_sigma=sigma)
        assert ekf.update(lines).merged == merged, sigma
    ekf = two_copies_filter(0.12, r_var=1e-6, duplicate_max_sigma=20.0)
    assert ekf.update(lines).merged == [] and ekf.num_landmarks == 2
    # The same pair at 15σ apart is one wall seen twice.
    assert two_copies_filter(0.12).update(lines).merged == [(0, 1)]


def test_two_copies_of_a_line_through_the_origin_in_opposite_forms_are_fused():
    """
    A wall whose line passes 1 cm from the map origin (the robot started in its doorway).

    Its two copies can be stored on either side of the origin: (α, 0.01) and (α + π, 0.01),
    the same line 2 cm apart, whose extents run opposite ways. The duplicate test compares
    the nearer forms, and the fusion writes the dropped copy in the kept one's form first.
    """
    alpha, cov = 0.5, [[1e-4, 0.0], [0.0, 4e-4]]
    ekf = EkfSlam(config(), pose=[2.0, 0.0, 0.0], pose_cov=np.diag([1e-4] * 3))
    ekf.load_map_dict({'version': 1, 'landmarks': [
        {'id': 0, 'alpha': alpha, 'r': 0.01, 'extent': [-2.0, 0.5], 'cov': cov},
        {'id': 1, 'alpha': alpha - math.pi, 'r': 0.01, 'extent': [-1.0, 3.0], 'cov': cov}]})
    # In landmark 0's direction the second copy spans [−3, 1].
    assert ekf._merge_duplicates([0, 1]) == [(0, 1)] and ekf.num_landmarks == 1
    line = ekf.landmarks[0]
    if abs(wrap_angle(line[0] - alpha)) > 0.5 * math.pi:
        line = np.array([wrap_angle(line[0] + math.pi), -line[1]])
    # Equal, independent covariances: the fused line is their mean, the line through 0.
    np.testing.assert_allclose([wrap_angle(line[0] - alpha), line[1]], [0.0, 0.0], atol=1e-9)
    assert ekf.landmarks[0, 1] >= 0.0
    length = float(np.ptp(ekf.extents[0]))
    assert length == pytest.approx(4.0, abs=1e-6)            # the union [−3, 1]
    assert_psd(ekf.P)
    # Two copies of a line 0.3 m on either side of the origin are two walls.
    far = EkfSlam(config(), pose=[2.0, 0.0, 0.0], pose_cov=np.diag([1e-4] * 3))
    far.load_map_dict({'version': 1, 'landmarks': [
        {'id': 0, 'alpha': alpha, 'r': 0.3, 'extent': [-2.0, 0.5], 'cov': cov},
        {'id': 1, 'alpha': alpha - math.pi, 'r': 0.3, 'extent': [-1.0, 3.0], 'cov': cov}]})
    assert far._merge_duplicates([0, 1]) == [] and far.num_landmarks == 2


def _origin_pair(extents, cov=((1e-4, 0.0), (0.0, 4e-4)), **kw):
    """Two copies of the line α = 0.5 rad, r = 0.01 m: the second in its (α − π, r) form."""
    ekf = EkfSlam(config(**kw), pose=[2.0, 0.0, 0.0], pose_cov=np.diag([1e-4] * 3))
    ekf.load_map_dict({'version': 1, 'landmarks': [
        {'id': 0, 'alpha': 0.5, 'r': 0.01, 'extent': list(extents[0]), 'cov': cov},
        {'id': 1, 'alpha': 0.5 - math.pi, 'r': 0.01, 'extent': list(extents[1]),
         'cov': cov}]})
    return ekf


def test_a_flipped_copy_is_tested_as_if_written_in_the_same_form():
    """
    Test a copy in the other form as the same copy written first as (α, −r).

    With a correlated P: the same decision (χ² alone here), the same fused state.
    """
    rng = np.random.default_rng(11)
    decisions = []
    for _ in range(40):
        ekf = _origin_pair(([-2.0, 2.0], [-2.0, 2.0]), duplicate_alpha=0.0)
        A = rng.normal(size=(7, 7)) * rng.uniform(0.0005, 0.005)
        ekf._P[...] = A @ A.T + 1e-6 * np.eye(7)
        same = copy.deepcopy(ekf)
        same._flip_landmarks(np.array([1]))              # (α, −r): the same line, a's form
        merged, merged_same = ekf._merge_duplicates([0, 1]), same._merge_duplicates([0, 1])
        assert merged == merged_same
        decisions.append(bool(merged))
        same._normalise_landmarks()                     # not fused: b back in its own form
        np.testing.assert_allclose(ekf.x, same.x, atol=1e-12)
        np.testing.assert_allclose(ekf.P, same.P, atol=1e-15)
    # The draws fall on both sides of the gate: a wrong sign would change some decisions.
    assert 5 <= sum(decisions) <= 35, sum(decisions)


def test_a_flipped_copys_extent_runs_the_other_way():
    """Landmark b spans [−3, −1] along its own direction, [1, 3] (0.5 m beyond a) along a's."""
    cov = ((1e-4, 0.0), (0.0, 4e-4))
    apart = _origin_pair(([-2.0, 0.5], [-3.0, -1.0]), cov, extent_gap=0.25)
    assert apart._merge_duplicates([0, 1]) == [] and apart.num_landmarks == 2
    near = _origin_pair(([-2.0, 0.5], [-3.0, -1.0]), cov, extent_gap=1.0)
    assert near._merge_duplicates([0, 1]) == [(0, 1)]
    np.testing.assert_allclose(np.ptp(near.extents[0]), 5.0, atol=1e-6)     # [−2, 3]


def test_fusing_two_far_copies_at_an_angle_keeps_the_wall_where_it_is():
    """Extents are coordinates along each line: fused, they are re-projected, not unioned."""
    wall = np.array([[20.0, -1.0], [20.0, 1.0]])                 # 2 m, 20 m from the origin
    tilted = 0.05                                                 # the copy turned by 0.05 rad
    normal = np.array([math.cos(tilted), math.sin(tilted)])
    t_copy = wall @ np.array([-normal[1], normal[0]])             # ≈ [−2.0, 0.0] along its line
    ekf = EkfSlam(config(), pose=[18.0, 0.0, 0.0], pose_cov=np.diag([1e-6, 1e-6, 1e-8]))
    # Angles known to 3 mrad: the copies are 12σ apart, fused by the physical test.
    ekf.load_map_dict({'version': 1, 'landmarks': [
        {'id': 0, 'alpha': 0.0, 'r': 20.0, 'extent': [-1.0, 1.0],
         'cov': [[1e-5, 0.0], [0.0, 1e-4]]},
        {'id': 1, 'alpha': tilted, 'r': float(wall[0] @ normal),
         'extent': [float(t_copy.min()), float(t_copy.max())],
         'cov': [[1e-5, 0.0], [0.0, 1e-4]]}]})
    report = ekf.update(scan(np.array([18.0, 0.0, 0.0]), segments=[wall]))
    assert report.merged == [(0, 1)] and ekf.num_landmarks == 1
    lo, hi = ekf.extents[0]
    assert hi - lo == pytest.approx(2.0, abs=0.02)      # the union as numbers gave 3 m
    seg = ekf.endpoints(0)
    np.testing.assert_allclose(np.sort(seg[:, 1]), [-1.0, 1.0], atol=0.05)
    np.testing.assert_allclose(seg[:, 0], 20.0, atol=0.05)


def test_a_line_with_a_huge_variance_is_refused_and_changes_nothing():
    # Found by the property test: a variance of 9e307 m² overflowed S and made P NaN.
    ekf, truth, rng = mapped_filter(confirmations=1)
    before = snapshot(ekf)
    lines = subset(scan(truth, rng=rng), [0])
    lines = dataclasses.replace(lines, cov=np.array([[[1.0, 0.0], [0.0, 8.98846567431158e307]]]))
    with pytest.raises(ValueError, match='cov.0. has a variance above'):
        ekf.update(lines)
    assert_same(before, snapshot(ekf))
    # Small variances with an off-diagonal entry beyond the bound: refused before any product.
    lines = dataclasses.replace(lines, cov=np.array([[[1e-4, 3e300], [3e300, 1e-4]]]))
    with np.errstate(all='raise'):
        with pytest.raises(ValueError, match='entry beyond it'):
            ekf.update(lines)
    assert_same(before, snapshot(ekf))


def test_duplicates_no_scan_sees_again_are_fused_by_the_periodic_whole_map_check():
    from ekf_slam_ros.core.ekf import FULL_DUPLICATE_CHECK_PERIOD
    ekf = two_copies_filter(0.12)
    merged = []
    for scan_index in range(FULL_DUPLICATE_CHECK_PERIOD):
        assert ekf.num_landmarks == 2, scan_index
        merged += ekf.update(Lines()).merged       # nothing seen: only the periodic check
    assert merged == [(0, 1)] and list(ekf.landmark_ids) == [0]
    assert_psd(ekf.P)


# ------------------------------------------------------------------------ innovation whiteness


def whiteness_of(records):
    """Feed (scan, landmark id, ν_α, ν_r) records to an InnovationWhiteness, scan by scan."""
    white = InnovationWhiteness()
    by_scan: dict[int, list] = {}
    for scan_number, j, a, r in records:
        by_scan.setdefault(scan_number, []).append((j, a, r))
    for scan_number in range(max(by_scan) + 1):
        white.add(by_scan.get(scan_number, []))
    return white


def test_innovation_whiteness_pairs_each_landmark_with_itself_at_the_next_scan():
    # Landmark 7 at scans 0, 1, 3; landmark 9 at scans 1, 2: the pairs are 7 (0, 1) and
    # 9 (1, 2), never 7 at 1 with 9 at 2, nor 7 (1, 3) two scans apart.
    white = whiteness_of([(0, 7, 1.0, 2.0), (1, 7, 2.0, -1.0), (3, 7, 5.0, 5.0),
                          (1, 9, -1.0, 1.0), (2, 9, 3.0, 1.0)])
    assert white.pairs == 2
    alpha, r = white.correlation()
    # α: (1·2 + (−1)·3) / √((1 + 1)(4 + 9)); r: (2·(−1) + 1·1) / √((4 + 1)(1 + 1)).
    assert alpha == pytest.approx(-1.0 / math.sqrt(26.0))
    assert r == pytest.approx(-1.0 / math.sqrt(10.0))
    # A scan without landmark 1 between two with it: no pair.
    apart = whiteness_of([(0, 1, 0.5, 0.5), (1, 2, 1.0, 1.0), (2, 1, 0.5, 0.5)])
    assert apart.scans == 3 and apart.pairs == 0
    assert all(math.isnan(c) for c in apart.correlation())


def test_innovation_whiteness_is_zero_for_white_and_rho_for_ar1_innovations():
    rng = np.random.default_rng(4)
    scans, landmarks, rho = 400, 30, 0.6
    white = rng.standard_normal((landmarks, scans, 2))
    ar1 = white.copy()
    for t in range(1, scans):
        ar1[:, t] = rho * ar1[:, t - 1] + math.sqrt(1.0 - rho ** 2) * white[:, t]

    def records(nu):
        return [(t, 100 + j, *nu[j, t]) for j in range(landmarks) for t in range(scans)
                if (t + j) % 7]                            # some scans unmatched

    w = whiteness_of(records(white))
    assert w.pairs > 8000 and all(abs(c) < 0.04 for c in w.correlation())
    a, r = whiteness_of(records(ar1)).correlation()
    assert a == pytest.approx(rho, abs=0.04) and r == pytest.approx(rho, abs=0.04)
