# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Tests of the split-and-merge line extractor (ekf_slam_ros.core.lines)."""

from __future__ import annotations

from dataclasses import fields
import math

from ekf_slam_ros.core.lines import extract_lines, LineExtractionConfig, Lines
from ekf_slam_ros.core.motion import relative_pose, sweep_motion
from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

TWO_PI = 2.0 * math.pi

# Square room 4 m × 3 m and an L-shaped room (non-convex: occlusions make gaps), in the world
# frame as (k, 2, 2) wall segments.
SQUARE = np.array([[[0.0, 0.0], [4.0, 0.0]], [[4.0, 0.0], [4.0, 3.0]],
                   [[4.0, 3.0], [0.0, 3.0]], [[0.0, 3.0], [0.0, 0.0]]])
L_ROOM = np.array([[[0.0, 0.0], [6.0, 0.0]], [[6.0, 0.0], [6.0, 2.0]],
                   [[6.0, 2.0], [2.5, 2.0]], [[2.5, 2.0], [2.5, 5.0]],
                   [[2.5, 5.0], [0.0, 5.0]], [[0.0, 5.0], [0.0, 0.0]]])


def ray_cast(walls: np.ndarray, pose: tuple[float, float, float], n: int, angle_min: float,
             angle_increment: float, *, bearing_noise: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """
    Ranges (m) of a laser at pose (x, y, θ) and the index of the wall each beam hits.

    Beams without a hit get range inf and wall −1. bearing_noise (n,) rad perturbs the true
    direction of each beam.
    """
    theta = pose[2] + angle_min + angle_increment * np.arange(n)
    if bearing_noise is not None:
        theta = theta + bearing_noise
    d = np.column_stack([np.cos(theta), np.sin(theta)])
    a = walls[:, 0]
    e = walls[:, 1] - a
    w = a - np.array(pose[:2])
    den = d[:, :1] * e[None, :, 1] - d[:, 1:] * e[None, :, 0]
    safe = np.where(np.abs(den) > 1e-12, den, np.nan)
    t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0])[None, :] / safe
    u = (w[None, :, 0] * d[:, 1:] - w[None, :, 1] * d[:, :1]) / safe
    hit = (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
    t = np.where(hit, t, np.inf)
    wall = np.argmin(t, axis=1)
    ranges = t[np.arange(n), wall]
    wall[~np.isfinite(ranges)] = -1
    return ranges, wall


def wall_line_in_laser(wall: np.ndarray, pose: tuple[float, float, float]
                       ) -> tuple[float, float]:
    """Return (α, r) of a world wall segment in the laser frame at pose (r ≥ 0)."""
    (x0, y0), (x1, y1) = wall
    alpha_w = math.atan2(x0 - x1, y1 - y0)
    r_w = x0 * math.cos(alpha_w) + y0 * math.sin(alpha_w)
    alpha = alpha_w - pose[2]
    r = r_w - pose[0] * math.cos(alpha_w) - pose[1] * math.sin(alpha_w)
    if r < 0.0:
        alpha, r = alpha + math.pi, -r
    return math.pi - (math.pi - alpha) % TWO_PI, r


def beam_points(ranges: np.ndarray, angle_min: float, angle_increment: float) -> np.ndarray:
    """Return the (n, 2) beam end points (m) in the laser frame."""
    theta = angle_min + angle_increment * np.arange(ranges.shape[0])
    with np.errstate(invalid='ignore'):
        return np.column_stack([ranges * np.cos(theta), ranges * np.sin(theta)])


def runs_of(wall_ids: np.ndarray, wall: int, circular: bool, points: np.ndarray,
            max_gap: float) -> list[tuple[int, int]]:
    """
    (first, last) beams of each run of consecutive beams on a wall without a gap.

    A run ends where the next point on the wall is more than max_gap (m) away; with
    circular, a run continues across the seam.
    """
    n = wall_ids.shape[0]
    on = wall_ids == wall
    nxt = np.roll(np.arange(n), -1)
    with np.errstate(invalid='ignore'):
        step = np.linalg.norm(points[nxt] - points, axis=1)
    joined = on & on[nxt] & (step <= max_gap)
    if not circular:
        joined[-1] = False
    runs = []
    for i in np.flatnonzero(on):
        if joined[(i - 1) % n] and (circular or i > 0):
            continue                                    # not the start of a run
        j = i
        while joined[j] and (j + 1) % n != i:
            j = (j + 1) % n
        runs.append((int(i), int(j)))
    return runs


def match_all(lines: Lines, alpha: float, r: float, tol: float) -> list[int]:
    """Return the indices of the lines equal to (α, r) within tol."""
    d_alpha = np.abs((lines.alpha - alpha + math.pi) % TWO_PI - math.pi)
    return np.flatnonzero((d_alpha < tol) & (np.abs(lines.r - r) < tol)).tolist()


def match(lines: Lines, alpha: float, r: float, tol: float) -> int:
    """Return the index of the one line equal to (α, r) within tol, or −1."""
    hits = match_all(lines, alpha, r, tol)
    return hits[0] if len(hits) == 1 else -1


def check_invariants(lines: Lines) -> None:
    """Assert the output contract: shapes, finiteness, ranges of α and r, PSD covariance."""
    k = len(lines)
    assert lines.alpha.shape == (k,) and lines.r.shape == (k,)
    assert lines.cov.shape == (k, 2, 2) and lines.endpoints.shape == (k, 2, 2)
    assert lines.n_points.shape == (k,)
    for arr in (lines.alpha, lines.r, lines.cov, lines.endpoints):
        assert np.all(np.isfinite(arr))
    assert np.all(lines.r >= 0.0)
    assert np.all((lines.alpha > -math.pi) & (lines.alpha <= math.pi))
    assert np.array_equal(lines.cov, np.transpose(lines.cov, (0, 2, 1)))
    if k:
        assert np.all(np.linalg.eigvalsh(lines.cov) > 0.0)
        normal = np.column_stack([np.cos(lines.alpha), np.sin(lines.alpha)])
        on_line = np.einsum('kj,kej->ke', normal, lines.endpoints) - lines.r[:, None]
        assert np.all(np.abs(on_line) < 1e-6 * (1.0 + lines.r[:, None]))


# --- configuration ------------------------------------------------------------------------


def test_config_defaults_are_valid_and_documented():
    cfg = LineExtractionConfig()
    assert cfg.merge_chi2 == pytest.approx(-2.0 * math.log(1.0 - cfg.merge_confidence))
    for f in fields(cfg):
        assert f.metadata.get('description'), f.name
        assert 'unit' in f.metadata, f.name
        lo, hi = f.metadata.get('min'), f.metadata.get('max')
        value = getattr(cfg, f.name)
        assert lo is None or value >= lo, f.name
        assert hi is None or value <= hi, f.name


@pytest.mark.parametrize('name, value', [
    ('range_std', 0.0), ('range_std', -0.01), ('range_std', math.nan),
    ('range_std_per_m', -0.1), ('bearing_std', 0.0), ('max_line_gap', 0.0),
    ('min_split_dist', -1.0), ('min_split_dist', math.inf), ('merge_confidence', 0.0),
    ('merge_confidence', 1.0), ('min_line_points', 1), ('min_line_points', 2.5),
    ('min_line_points', True), ('min_line_length', -0.1), ('max_line_gap', '0.3'),
    ('scale_by_residual', 1),
])
def test_config_rejects_bad_values_naming_the_field(name, value):
    with pytest.raises(ValueError, match=name):
        LineExtractionConfig(**{name: value})


def test_bad_scan_geometry_raises():
    ranges = np.ones(10)
    with pytest.raises(ValueError, match='angle_increment'):
        extract_lines(ranges, 0.0, 0.0, 0.1, 10.0)
    with pytest.raises(ValueError, match='angle_min'):
        extract_lines(ranges, math.nan, 0.01, 0.1, 10.0)
    with pytest.raises(ValueError, match='range_min'):
        extract_lines(ranges, 0.0, 0.01, math.nan, 10.0)
    with pytest.raises(ValueError, match='one-dimensional'):
        extract_lines(np.ones((3, 4)), 0.0, 0.01, 0.1, 10.0)


# --- noise-free synthetic scans -------------------------------------------------------------


def assert_exact_walls(walls, pose, n, angle_min, inc, config=None, tol=1e-6):
    """Every wall run with enough points is one line matching the wall exactly."""
    config = config or LineExtractionConfig()
    ranges, wall_ids = ray_cast(walls, pose, n, angle_min, inc)
    lines = extract_lines(ranges, angle_min, inc, 0.05, 20.0, config=config)
    check_invariants(lines)
    circular = abs(n * inc) >= TWO_PI - 1.5 * abs(inc)
    points = beam_points(ranges, angle_min, inc)
    expected = 0
    for w in range(walls.shape[0]):
        for first, last in runs_of(wall_ids, w, circular, points, config.max_line_gap):
            count = (last - first) % n + 1
            length = np.linalg.norm(points[last] - points[first])
            if count < config.min_line_points or length < config.min_line_length:
                continue
            expected += 1
            if inc < 0:
                first, last = last, first
            alpha, r = wall_line_in_laser(walls[w], pose)
            same = match_all(lines, alpha, r, tol)
            at = [j for j in same
                  if np.allclose(lines.endpoints[j], points[[first, last]], atol=tol)]
            assert len(at) == 1, (f'wall {w} ({alpha:.4f}, {r:.4f}) beams {first}..{last} '
                                  f'not among {lines.z()} {lines.endpoints}')
            assert lines.n_points[at[0]] == count
    assert len(lines) == expected
    return lines


@pytest.mark.parametrize('pose', [(1.3, 0.9, 0.4), (2.9, 2.2, -2.0), (0.5, 2.6, 3.1),
                                  (2.0, 1.5, 0.0)])
@pytest.mark.parametrize('start', [-math.pi, -2.3, 0.0, 1.0])
def test_full_turn_square_room_exact(pose, start):
    lines = assert_exact_walls(SQUARE, pose, 360, start, TWO_PI / 360)
    assert len(lines) == 4


def test_seam_through_the_middle_of_a_wall_gives_one_line():
    pose = (1.03, 1.07, 0.0)
    # The seam (first and last beam) looks straight at the right wall.
    for n in (360, 720, 1000):
        _, wall_ids = ray_cast(SQUARE, pose, n, 0.0, TWO_PI / n)
        assert wall_ids[0] == wall_ids[-1] == 1
        lines = assert_exact_walls(SQUARE, pose, n, 0.0, TWO_PI / n)
        assert len(lines) == 4
        right = match(lines, 0.0, 2.97, 1e-6)
        assert lines.n_points[right] == np.count_nonzero(wall_ids == 1)


def test_seam_with_gaps_elsewhere_rotates_to_a_gap():
    pose = (1.03, 1.07, 0.0)
    n = 360
    ranges, wall_ids = ray_cast(SQUARE, pose, n, 0.0, TWO_PI / n)
    ranges[100:110] = np.inf        # a dropout on the top wall: a gap
    lines = extract_lines(ranges, 0.0, TWO_PI / n, 0.05, 20.0)
    check_invariants(lines)
    right = match(lines, 0.0, 2.97, 1e-6)
    assert right >= 0
    assert lines.n_points[right] == np.count_nonzero(wall_ids == 1)


@pytest.mark.parametrize('pose', [(1.0, 1.0, 0.3), (4.5, 1.0, 2.0), (1.2, 4.0, -1.4)])
def test_l_shaped_room_with_occlusions_exact(pose):
    assert_exact_walls(L_ROOM, pose, 720, -math.pi, TWO_PI / 720)


def test_partial_scans_exact():
    # Intel-like 180 beams of 1° from −90°, and Mines-like 682 beams of 360/1024° from −120°.
    assert_exact_walls(SQUARE, (1.3, 0.9, 0.4), 180, -math.pi / 2, math.pi / 180)
    assert_exact_walls(L_ROOM, (1.0, 1.0, 0.3), 682, -math.radians(120.0), TWO_PI / 1024)


def test_negative_increment_gives_the_same_lines():
    pose = (1.3, 0.9, 0.4)
    n, inc, a0 = 682, TWO_PI / 1024, -math.radians(120.0)
    ranges, _ = ray_cast(L_ROOM, pose, n, a0, inc)
    forward = extract_lines(ranges, a0, inc, 0.05, 20.0)
    backward = extract_lines(ranges[::-1], a0 + (n - 1) * inc, -inc, 0.05, 20.0)
    assert len(forward) >= 3 and len(forward) == len(backward)
    for name in ('alpha', 'r', 'cov', 'endpoints', 'n_points'):
        np.testing.assert_allclose(getattr(backward, name), getattr(forward, name),
                                   rtol=1e-9, atol=1e-9)
    assert_exact_walls(L_ROOM, pose, n, a0 + (n - 1) * inc, -inc)


def _arc_pose(t: float, start: tuple[float, float, float], speed: float, rate: float
              ) -> np.ndarray:
    """Pose (x m, y m, θ rad) at time t of a laser driving an arc from ``start``."""
    x0, y0, th0 = start
    th = th0 + rate * t
    return np.array([x0 + speed / rate * (math.sin(th) - math.sin(th0)),
                     y0 - speed / rate * (math.cos(th) - math.cos(th0)), th])


def test_motion_correction_gives_back_the_walls_of_a_sweep_taken_while_turning():
    """A 5 Hz full-turn laser turning at 1.5 rad/s: each beam from its own pose."""
    start, speed, rate, sweep, n = (1.0, 1.0, 0.3), 0.5, 1.5, 0.2, 360
    inc = TWO_PI / n
    beam_times = sweep / n * np.arange(n)
    ranges = np.array([ray_cast(L_ROOM, tuple(_arc_pose(t, start, speed, rate)), 1,
                                -math.pi + i * inc, inc)[0][0]
                       for i, t in enumerate(beam_times)])
    knot_times = np.linspace(0.0, sweep, 41)
    knots = np.array([relative_pose(np.array(start), _arc_pose(t, start, speed, rate))
                      for t in knot_times])
    knots[:, 2] = rate * knot_times
    motion = sweep_motion(knot_times, knots, beam_times, np.zeros(3))

    walls = np.array([wall_line_in_laser(w, start) for w in L_ROOM])

    def nearest(lines):
        """Each line's nearest wall and its angle (rad) and distance (m) errors."""
        out = []
        for alpha, r in zip(lines.alpha, lines.r):
            d_alpha = np.abs((walls[:, 0] - alpha + math.pi) % TWO_PI - math.pi)
            j = int(np.argmin(d_alpha + np.abs(walls[:, 1] - r)))
            out.append((j, d_alpha[j], abs(walls[j, 1] - r)))
        return np.array(out)

    def worst(lines):
        return nearest(lines)[:, 1:].max(axis=0)

    raw = extract_lines(ranges, -math.pi, inc, 0.05, 20.0)
    corrected = extract_lines(ranges, -math.pi, inc, 0.05, 20.0, motion=motion)
    check_invariants(corrected)
    assert worst(raw)[0] > math.radians(5.0), np.degrees(worst(raw))
    # Left: the linear interpolation of the arc between knots 5 ms apart.
    err_alpha, err_r = worst(corrected)
    assert err_alpha < 1e-4 and err_r < 1e-4, (err_alpha, err_r)
    # Every wall; the sweep turns 0.3 rad past a full turn, so the wall across its seam is
    # seen at both ends, as two collinear pieces.
    seen = nearest(corrected)[:, 0].astype(int).tolist()
    assert sorted(set(seen)) == list(range(len(L_ROOM))) and len(seen) == len(L_ROOM) + 1
    # With no motion the same lines as without (vertices found by coordinates, not bearings).
    still = extract_lines(ranges, -math.pi, inc, 0.05, 20.0, motion=np.zeros((n, 3)))
    for name in ('alpha', 'r', 'cov', 'endpoints', 'n_points'):
        np.testing.assert_array_equal(getattr(still, name), getattr(raw, name))
    with pytest.raises(ValueError, match='motion'):
        extract_lines(ranges, -math.pi, inc, 0.05, 20.0, motion=np.zeros((n - 1, 3)))


def test_mirrored_scene_gives_mirrored_lines():
    # An upside-down laser in the mirrored world records the same ranges: α → −α.
    pose = (1.3, 0.9, 0.4)
    n, inc = 360, TWO_PI / 360
    ranges, _ = ray_cast(SQUARE, pose, n, -math.pi, inc)
    mirrored_world = SQUARE * np.array([1.0, -1.0])
    mirrored, _ = ray_cast(mirrored_world, (1.3, -0.9, -0.4), n, math.pi, -inc)
    np.testing.assert_allclose(mirrored, ranges, atol=1e-9)
    upright = extract_lines(ranges, -math.pi, inc, 0.05, 20.0)
    flipped = extract_lines(mirrored, math.pi, -inc, 0.05, 20.0)
    assert len(upright) == len(flipped) == 4
    for j in range(4):
        assert match(flipped, -upright.alpha[j], upright.r[j], 1e-6) >= 0


def test_gap_splits_collinear_walls_and_small_pieces_are_dropped():
    # Two collinear wall pieces with a 1 m doorway between them: a gap, so two lines.
    walls = np.array([[[-3.0, 2.0], [-0.5, 2.0]], [[0.5, 2.0], [3.0, 2.0]],
                      [[-0.05, 1.0], [0.05, 1.0]]])
    ranges, wall_ids = ray_cast(walls, (0.0, 0.0, 0.0), 360, 0.0, math.pi / 360)
    lines = extract_lines(ranges, 0.0, math.pi / 360, 0.05, 20.0)
    check_invariants(lines)
    assert len(lines) == 2
    np.testing.assert_allclose(lines.alpha, math.pi / 2, atol=1e-9)
    np.testing.assert_allclose(lines.r, 2.0, atol=1e-9)
    # The 10 cm object (a few points) is too short for a line.
    assert np.count_nonzero(wall_ids == 2) > 0


def test_merge_joins_pieces_split_by_a_single_outlier():
    # A wall with one spike: the split isolates the spike, merging rejoins the wall.
    n, inc, a0 = 181, math.pi / 180, -math.pi / 2
    walls = np.array([[[2.0, -6.0], [2.0, 6.0]]])
    ranges, _ = ray_cast(walls, (0.0, 0.0, 0.0), n, a0, inc)
    ranges[:30] = ranges[-30:] = np.inf     # keep ±60°: no gaps between far-off points
    ranges[90] -= 0.2
    cfg = LineExtractionConfig(min_line_points=3)
    lines = extract_lines(ranges, a0, inc, 0.05, 20.0, config=cfg)
    check_invariants(lines)
    assert len(lines) == 1
    assert lines.alpha[0] == pytest.approx(0.0, abs=1e-3)
    assert lines.r[0] == pytest.approx(2.0, abs=1e-3)
    # The spike is left out; the segment still runs from the first to the last wall point.
    points = beam_points(ranges, a0, inc)[np.isfinite(ranges)]
    assert lines.n_points[0] == points.shape[0] - 1
    np.testing.assert_allclose(lines.endpoints[0], points[[0, -1]], atol=1e-3)


def test_shallow_corner_is_not_merged():
    # Two walls meeting at 170°: the χ² test keeps them apart.
    walls = np.array([[[-3.0, 2.0 - 3.0 * math.tan(math.radians(5))], [0.0, 2.0]],
                      [[0.0, 2.0], [3.0, 2.0 - 3.0 * math.tan(math.radians(5))]]])
    lines = assert_exact_walls(walls, (0.0123, -0.0271, 0.0), 360, 0.0, math.pi / 360)
    assert len(lines) == 2


# --- noisy synthetic scans: the covariance must be honest ----------------------------------


@pytest.mark.parametrize('range_std, per_m, bearing_std', [(0.005, 0.0, 1e-9),
                                                           (0.004, 0.002, 0.002),
                                                           (0.01, 0.0, 0.002)])
def test_monte_carlo_covariance_matches_prediction(range_std, per_m, bearing_std):
    pose = (1.3, 0.9, 0.4)
    n, inc, a0 = 360, TWO_PI / 360, -math.pi
    cfg = LineExtractionConfig(range_std=range_std, range_std_per_m=per_m,
                               bearing_std=bearing_std)
    rng = np.random.default_rng(7)
    truth = [wall_line_in_laser(w, pose) for w in SQUARE]
    z = {w: [] for w in range(4)}
    cov = {w: [] for w in range(4)}
    runs = 400
    for _ in range(runs):
        jitter = rng.normal(0.0, bearing_std, n) if bearing_std > 1e-6 else None
        ranges, _ = ray_cast(SQUARE, pose, n, a0, inc, bearing_noise=jitter)
        ranges = ranges + rng.standard_normal(n) * (range_std + per_m * ranges)
        lines = extract_lines(ranges, a0, inc, 0.05, 20.0, config=cfg)
        check_invariants(lines)
        for w, (alpha, r) in enumerate(truth):
            j = match(lines, alpha, r, 0.05)
            if j >= 0:
                z[w].append(lines.z()[j])
                cov[w].append(lines.cov[j])
    for w, (alpha, r) in enumerate(truth):
        assert len(z[w]) >= 300, f'wall {w} found in {len(z[w])} of {runs} scans'
        zw = np.array(z[w])
        zw[:, 0] = alpha + (zw[:, 0] - alpha + math.pi) % TWO_PI - math.pi
        empirical = np.cov(zw.T)
        predicted = np.mean(cov[w], axis=0)
        ratio = np.diag(empirical) / np.diag(predicted)
        assert np.all(np.abs(ratio - 1.0) < 0.3), f'wall {w}: empirical/predicted {ratio}'
        corr = [c[0, 1] / math.sqrt(c[0, 0] * c[1, 1]) for c in (empirical, predicted)]
        assert abs(corr[0] - corr[1]) < 0.15, f'wall {w}: correlation {corr}'
        # Unbiased within 4 standard errors.
        bias = zw.mean(axis=0) - [alpha, r]
        assert np.all(np.abs(bias) < 4.0 * np.sqrt(np.diag(predicted) / len(zw))), bias


def test_covariance_grows_with_unmodelled_scatter():
    # Range noise three times what the model says: scaling by the fit residual restores an
    # honest covariance; without it the prediction is far too small.
    pose = (1.3, 0.9, 0.4)
    n, inc, a0 = 360, TWO_PI / 360, -math.pi
    wall = SQUARE[2]
    alpha, r = wall_line_in_laser(wall, pose)
    rng = np.random.default_rng(11)
    ratios = {}
    for scale in (True, False):
        cfg = LineExtractionConfig(range_std=0.003, bearing_std=1e-9, min_split_dist=0.1,
                                   scale_by_residual=scale)
        z, cov = [], []
        for _ in range(200):
            ranges, _ = ray_cast(SQUARE, pose, n, a0, inc)
            lines = extract_lines(ranges + rng.normal(0.0, 0.009, n), a0, inc, 0.05, 20.0,
                                  config=cfg)
            j = match(lines, alpha, r, 0.05)
            if j >= 0:
                z.append(lines.z()[j])
                cov.append(lines.cov[j])
        assert len(z) >= 190
        ratios[scale] = np.diag(np.cov(np.array(z).T)) / np.diag(np.mean(cov, axis=0))
    assert np.all(np.abs(ratios[True] - 1.0) < 0.3), ratios[True]
    assert np.all(ratios[False] > 4.0), ratios[False]


# --- real scans ------------------------------------------------------------------------------


def near_scan_points(lines: Lines, ranges: np.ndarray, angle_min: float, inc: float,
                     tol: float) -> bool:
    """Whether every endpoint lies within tol (m) of a valid scan point."""
    pts = beam_points(ranges, angle_min, inc)[np.isfinite(ranges)]
    ends = lines.endpoints.reshape(-1, 2)
    d = np.linalg.norm(ends[:, None, :] - pts[None, :, :], axis=2).min(axis=1)
    return bool(np.all(d < tol))


def test_intel_lab_scans(shared_datasets):
    from ekf_slam_ros.datasets import read_carmen_log
    log = read_carmen_log(shared_datasets / 'intel_lab' / 'intel-1088s.clf')
    assert log.n_beams == 180
    ranges = log.ranges[::5]
    counts = []
    for scan in ranges:
        lines = extract_lines(scan, log.angle_min, log.angle_increment, log.range_min,
                              log.range_max)
        check_invariants(lines)
        assert np.all(lines.n_points >= LineExtractionConfig().min_line_points)
        counts.append(len(lines))
    counts = np.array(counts)
    assert np.mean((counts >= 2) & (counts <= 25)) > 0.9
    assert 3.0 < counts.mean() < 15.0
    # Endpoints are projections of real returns, so they sit next to one.
    for scan in ranges[::50]:
        lines = extract_lines(scan, log.angle_min, log.angle_increment, log.range_min,
                              log.range_max)
        assert near_scan_points(lines, scan, log.angle_min, log.angle_increment, 0.1)


def test_mines_corridor_scans(shared_datasets):
    from ekf_slam_ros.datasets import read_mines_log
    log = read_mines_log(shared_datasets / 'mines_paristech' / 'exp1.dat')
    assert log.n_beams == 682
    assert log.angle_increment == pytest.approx(TWO_PI / 1024)
    counts = []
    manhattan = 0
    for scan in log.ranges[::3]:
        lines = extract_lines(scan, log.angle_min, log.angle_increment, log.range_min,
                              log.range_max)
        check_invariants(lines)
        counts.append(len(lines))
        if len(lines) >= 2:
            # Corridors and rooms: the two longest lines are parallel or perpendicular walls.
            length = np.linalg.norm(lines.endpoints[:, 1] - lines.endpoints[:, 0], axis=1)
            a, b = np.argsort(length)[-2:]
            d = abs((lines.alpha[a] - lines.alpha[b]) % (0.5 * math.pi))
            manhattan += min(d, 0.5 * math.pi - d) < math.radians(10.0)
    counts = np.array(counts)
    assert np.mean((counts >= 1) & (counts <= 25)) > 0.9
    assert manhattan > 0.6 * len(counts)


# --- robustness ------------------------------------------------------------------------------


@pytest.mark.parametrize('ranges', [
    np.array([]), np.array([1.0]), np.array([1.0, 1.0]), np.full(360, np.inf),
    np.full(360, np.nan), np.full(360, -np.inf), np.zeros(360), np.full(360, 1e-6),
    np.full(360, 1e300), np.linspace(-30.0, 0.04, 360),
])
def test_degenerate_scans_give_empty_lines(ranges):
    lines = extract_lines(ranges, -math.pi, TWO_PI / 360, 0.05, 20.0)
    check_invariants(lines)
    assert len(lines) == 0


def test_misses_reported_as_range_max_are_no_returns():
    """Simulators and some drivers give a beam that hits nothing range_max, not inf."""
    pose = (1.0, 1.0, 0.3)
    n, inc = 720, TWO_PI / 720
    ranges, _ = ray_cast(L_ROOM, pose, n, -math.pi, inc)
    ranges[ranges > 3.5] = np.inf             # a 3.5 m laser in a 6 m room: many misses
    as_inf = extract_lines(ranges, -math.pi, inc, 0.05, 3.5)
    clamped = np.where(np.isinf(ranges), 3.5, ranges)
    as_max = extract_lines(clamped, -math.pi, inc, 0.05, 3.5)
    assert len(as_inf) >= 2
    for name in ('alpha', 'r', 'cov', 'endpoints', 'n_points'):
        np.testing.assert_array_equal(getattr(as_max, name), getattr(as_inf, name))


def test_nan_and_inf_laden_scan_keeps_the_walls():
    pose = (1.3, 0.9, 0.4)
    ranges, _ = ray_cast(SQUARE, pose, 720, -math.pi, TWO_PI / 720)
    rng = np.random.default_rng(3)
    bad = rng.random(720) < 0.3
    ranges[bad] = rng.choice([np.nan, np.inf, -np.inf, 0.0, 100.0], size=bad.sum())
    lines = extract_lines(ranges, -math.pi, TWO_PI / 720, 0.05, 20.0)
    check_invariants(lines)
    assert len(lines) == 4
    for w in SQUARE:
        assert match(lines, *wall_line_in_laser(w, pose), 1e-6) >= 0


def test_absurd_lengths():
    # 100 000 beams over one turn, and beams past one turn (they repeat directions).
    n = 100_000
    ranges, _ = ray_cast(SQUARE, (1.3, 0.9, 0.4), n, -math.pi, TWO_PI / n)
    lines = extract_lines(ranges, -math.pi, TWO_PI / n, 0.05, 20.0)
    check_invariants(lines)
    assert len(lines) == 4
    over, _ = ray_cast(SQUARE, (1.3, 0.9, 0.4), 1000, -math.pi, TWO_PI / 360)
    lines = extract_lines(over, -math.pi, TWO_PI / 360, 0.05, 20.0)
    check_invariants(lines)
    assert len(lines) == 4
    # A tiny increment: all beams nearly along one ray.
    lines = extract_lines(np.full(500, 2.0), 0.0, 1e-9, 0.05, 20.0)
    check_invariants(lines)
    assert len(lines) == 0


def test_infinite_range_max_discards_non_finite():
    ranges, _ = ray_cast(SQUARE, (1.3, 0.9, 0.4), 360, -math.pi, TWO_PI / 360)
    ranges[::7] = np.inf
    lines = extract_lines(ranges, -math.pi, TWO_PI / 360, 0.0, math.inf)
    check_invariants(lines)
    assert len(lines) == 4


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(st.floats(0.0, 30.0), st.sampled_from([np.nan, np.inf, -np.inf]),
                          st.floats(allow_nan=True, allow_infinity=True)),
                min_size=0, max_size=400),
       st.floats(-10.0, 10.0), st.floats(1e-4, 0.1), st.booleans(), st.integers(2, 8))
def test_random_ranges_never_break_the_contract(values, angle_min, inc, clockwise, points):
    cfg = LineExtractionConfig(min_line_points=points, min_line_length=0.0)
    lines = extract_lines(np.array(values, dtype=float), angle_min,
                          -inc if clockwise else inc, 0.05, 30.0, config=cfg)
    check_invariants(lines)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(20, 720), st.booleans())
def test_random_noisy_rooms_never_break_the_contract(seed, n, full):
    rng = np.random.default_rng(seed)
    pose = (rng.uniform(0.3, 3.7), rng.uniform(0.3, 2.7), rng.uniform(-math.pi, math.pi))
    inc = (TWO_PI if full else math.pi) / n
    ranges, _ = ray_cast(SQUARE, pose, n, -math.pi / 2, inc)
    ranges += rng.normal(0.0, rng.uniform(0.0, 0.05), n)
    ranges[rng.random(n) < 0.1] = np.nan
    lines = extract_lines(ranges, -math.pi / 2, inc, 0.05, 20.0)
    check_invariants(lines)
    assert len(lines) <= n // LineExtractionConfig().min_line_points
