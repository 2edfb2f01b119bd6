# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""The map consistency check: near-parallel segments that cross where they overlap."""

from __future__ import annotations

import math

from ekf_slam_ros.core.mapcheck import crossing_walls
import numpy as np
import pytest


def segment(x0, y0, x1, y1):
    return [[x0, y0], [x1, y1]]


def tilted(angle_deg, length, *, centre=(0.0, 0.0)):
    """Return a segment of ``length`` m through ``centre`` at ``angle_deg`` from the x axis."""
    a = math.radians(angle_deg)
    dx, dy = 0.5 * length * math.cos(a), 0.5 * length * math.sin(a)
    return segment(centre[0] - dx, centre[1] - dy, centre[0] + dx, centre[1] + dy)


def pairs_of(result):
    return {tuple(int(v) for v in p) for p in result.pairs}


def _orientation(p, q, r):
    return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])


def reference(segments, max_angle, min_overlap):
    """Return the pairs the same test finds, pair by pair, from segment intersections."""
    out = set()
    seg = np.asarray(segments, dtype=float)
    for i in range(len(seg)):
        for j in range(i + 1, len(seg)):
            (p0, p1), (q0, q1) = seg[i], seg[j]
            ua, ub = p1 - p0, q1 - q0
            ua, ub = ua / np.linalg.norm(ua), ub / np.linalg.norm(ub)
            if ua @ ub < 0:
                ub = -ub
            angle = math.acos(min(1.0, abs(float(ua @ ub))))
            if angle > max_angle:
                continue
            bis = (ua + ub) / np.linalg.norm(ua + ub)
            sa, sb = sorted([p0 @ bis, p1 @ bis]), sorted([q0 @ bis, q1 @ bis])
            if min(sa[1], sb[1]) - max(sa[0], sb[0]) < min_overlap:
                continue
            d1, d2 = _orientation(p0, p1, q0), _orientation(p0, p1, q1)
            d3, d4 = _orientation(q0, q1, p0), _orientation(q0, q1, p1)
            if d1 * d2 < 0 and d3 * d4 < 0:
                out.add((i, j))
    return out


def test_one_wall_drawn_at_two_headings_is_found():
    """Two 6 m lines 5° apart crossing halfway: one pair, its angle and overlap."""
    walls = [tilted(0.0, 6.0), tilted(5.0, 6.0), segment(-3.0, 2.0, 3.0, 2.0)]
    result = crossing_walls(np.array(walls))
    assert pairs_of(result) == {(0, 1)}
    assert result.angle[0] == pytest.approx(math.radians(5.0))
    # Along the bisector (2.5° from each) both span 6 cos 2.5° m.
    assert result.overlap[0] == pytest.approx(6.0 * math.cos(math.radians(2.5)))
    assert len(result) == 1


@pytest.mark.parametrize('walls, why', [
    ([segment(0, 0, 6, 0), segment(0, 0.3, 6, 0.35)], 'a cabinet in front of a wall'),
    ([segment(0, 0, 6, 0), segment(3, -2, 3, 2)], 'a corridor crossing at right angles'),
    ([tilted(0.0, 4.0), tilted(20.0, 4.0)], 'steeper than 15°'),
    ([segment(0, 0, 3, 0), segment(3.05, 0.01, 6, 0.3)], 'a bend: end to end, no overlap'),
    ([tilted(0.0, 0.4), tilted(5.0, 0.4)], 'crossing, but over 0.4 m only'),
    ([segment(0, 0, 6, 0), segment(4, 0.3, 10, -0.3)], 'they meet beyond the overlap'),
])
def test_walls_that_do_not_cross_along_one_another(walls, why):
    assert len(crossing_walls(np.array(walls, dtype=float))) == 0, why


def test_the_thresholds_are_the_arguments():
    short = np.array([tilted(0.0, 0.4), tilted(5.0, 0.4)])
    assert pairs_of(crossing_walls(short, min_overlap=0.3)) == {(0, 1)}
    steep = np.array([tilted(0.0, 4.0), tilted(20.0, 4.0)])
    assert pairs_of(crossing_walls(steep, max_angle=math.radians(25))) == {(0, 1)}
    with pytest.raises(ValueError, match='max_angle'):
        crossing_walls(steep, max_angle=math.pi / 2)
    with pytest.raises(ValueError, match='min_overlap'):
        crossing_walls(steep, min_overlap=float('nan'))


def test_order_of_ends_and_of_segments_does_not_matter():
    walls = np.array([segment(-3, 2, 3, 2), tilted(0.0, 6.0), tilted(-4.0, 5.0)])
    base = pairs_of(crossing_walls(walls))
    assert base == {(1, 2)}
    assert pairs_of(crossing_walls(walls[:, ::-1])) == base
    perm = np.array([2, 0, 1])
    assert pairs_of(crossing_walls(walls[perm])) == {(0, 2)}


def test_agrees_with_a_pair_by_pair_reference_and_with_a_moved_map():
    """Random near-parallel walls, more than one block of rows: the vectorised screen is exact."""
    rng = np.random.default_rng(7)
    n = 300
    centre = rng.uniform(-6.0, 6.0, (n, 2))
    heading = rng.choice([0.0, math.pi / 2], n) + rng.normal(0.0, 0.1, n)
    length = rng.uniform(0.3, 5.0, n)
    half = 0.5 * length[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    walls = np.stack([centre - half, centre + half], axis=1)
    got = crossing_walls(walls)
    want = reference(walls, math.radians(15.0), 0.5)
    assert len(want) > 20
    assert pairs_of(got) == want
    # The same map rotated and moved: the same pairs.
    a = 0.7
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    moved = walls @ rot.T + np.array([40.0, -13.0])
    assert pairs_of(crossing_walls(moved)) == want


def test_degenerate_segments_take_part_in_no_pair():
    walls = np.array([tilted(0.0, 6.0), tilted(5.0, 6.0), segment(1, 1, 1, 1),
                      [[np.nan, 0.0], [1.0, 0.0]]])
    assert pairs_of(crossing_walls(walls)) == {(0, 1)}
    assert len(crossing_walls(np.zeros((0, 2, 2)))) == 0
