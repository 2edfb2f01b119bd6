# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Consistency checks of a line map that need no ground truth.

Two walls a laser sees cannot cross at a shallow angle over a long stretch: on each side of the
crossing one of them would stand in front of the other and hide it. Two near-parallel map
segments that cross where they overlap are therefore one wall (or the two faces of one
partition) drawn at two headings: the filter placed it twice and took the copies for
different walls. That happens when the robot comes back to a wall with its heading off by
more than its covariance admits (the loop was not closed), or when the pieces of one wall
are fitted at angles that differ scan after scan and match two landmarks in turn.

The check works on the segments as drawn (each landmark's line over its observed extent), so
it does not depend on how the lines are parametrised.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any

import numpy as np

CROSSING_MAX_ANGLE = math.radians(15.0)
"""Largest angle (rad) between two crossing segments for them to count as one wall drawn twice."""

CROSSING_MIN_OVERLAP = 0.5
"""Shortest stretch (m) along which the two segments must run side by side."""

_BLOCK = 256
"""Rows of the pair screen handled at once, so that a large map's grid stays small."""


@dataclass(frozen=True)
class CrossingWalls:
    """
    Pairs of map segments that cross at a shallow angle where they overlap.

    Attributes
    ----------
    pairs : (k, 2) ndarray of int
        Indices (i < j) into the segments given to :func:`crossing_walls`, by i then j.
    angle : (k,) ndarray
        Angle (rad, in [0, max_angle]) between the two segments, as undirected lines.
    overlap : (k,) ndarray
        Length (m) of the stretch along which both segments run, measured along the
        bisector of their directions.

    """

    pairs: np.ndarray
    angle: np.ndarray
    overlap: np.ndarray

    def __len__(self) -> int:
        """Return the number of crossing pairs."""
        return int(self.pairs.shape[0])

    def summary(self, ids: np.ndarray, *, max_listed: int = 100) -> dict[str, Any]:
        """
        Return the pairs by landmark id, as the replay report and ``ekf_slam_eval`` give them.

        Parameters
        ----------
        ids : (m,) ndarray of int
            Landmark id of each segment given to :func:`crossing_walls`.
        max_listed : int
            Pairs listed at most (all are counted).

        Returns
        -------
        dict
            ``crossing_walls``: the number of pairs; ``pairs``: [id, id, angle deg, overlap m]
            for each of the first ``max_listed``.

        """
        ids = np.asarray(ids, dtype=int).reshape(-1)
        listed = [[int(ids[i]), int(ids[j]), round(math.degrees(float(angle)), 2),
                   round(float(overlap), 3)]
                  for (i, j), angle, overlap in zip(self.pairs[:max_listed].tolist(),
                                                    self.angle, self.overlap)]
        return {'crossing_walls': len(self), 'pairs': listed}


def crossing_walls(segments: np.ndarray, *, max_angle: float = CROSSING_MAX_ANGLE,
                   min_overlap: float = CROSSING_MIN_OVERLAP) -> CrossingWalls:
    """
    Find the pairs of map segments that cross at a shallow angle where they overlap.

    Two segments A and B are such a pair when the angle between them (as undirected lines)
    is at most ``max_angle``, their projections onto the bisector of their directions
    overlap by at least ``min_overlap``, and within that overlap they intersect: the
    difference of their offsets across the bisector changes sign. The test is symmetric in A
    and B and unchanged by a rotation or translation of the map. Segments shorter than 1 mm
    or with a non-finite end take part in no pair.

    Parameters
    ----------
    segments : (m, 2, 2) ndarray
        Segment ends [[x0, y0], [x1, y1]] (m) in the map frame.
    max_angle : float
        Largest angle (rad) between the two segments, in [0, π/2).
    min_overlap : float
        Shortest overlap (m), ≥ 0.

    Returns
    -------
    CrossingWalls
        The pairs, their angles and overlaps.

    """
    if not 0.0 <= max_angle < 0.5 * math.pi:
        raise ValueError(f'max_angle must be in [0, pi/2) rad, got {max_angle!r}')
    if not min_overlap >= 0.0:
        raise ValueError(f'min_overlap must be >= 0 m, got {min_overlap!r}')
    seg = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    delta = seg[:, 1] - seg[:, 0]
    length = np.hypot(delta[:, 0], delta[:, 1])
    usable = np.flatnonzero(np.all(np.isfinite(seg.reshape(-1, 4)), axis=1) & (length > 1e-3))
    direction = delta[usable] / length[usable, None]
    heading = np.arctan2(direction[:, 1], direction[:, 0])
    # Segments that cross have overlapping bounding boxes: a cheap screen that leaves, in a
    # large map, few of the near-parallel pairs (half of them in a building of right angles).
    low = seg[usable].min(axis=1)
    high = seg[usable].max(axis=1)
    found_i, found_j, found_angle, found_overlap = [], [], [], []
    n = usable.size
    for first in range(0, n, _BLOCK):
        rows = np.arange(first, min(first + _BLOCK, n))
        # The angle between undirected lines: the heading difference folded into [-π/2, π/2).
        diff = heading[None, :] - heading[rows, None]
        diff = (diff + 0.5 * math.pi) % math.pi - 0.5 * math.pi
        near = np.abs(diff) <= max_angle
        near &= np.arange(n)[None, :] > rows[:, None]           # each pair once, i < j
        for axis in (0, 1):
            near &= low[None, :, axis] <= high[rows, None, axis]
            near &= high[None, :, axis] >= low[rows, None, axis]
        a_local, b = np.nonzero(near)
        if a_local.size == 0:
            continue
        a = rows[a_local]
        overlap, cross = _crossing_in_overlap(seg[usable[a]], seg[usable[b]], direction[a],
                                              direction[b], min_overlap)
        found_i.append(usable[a[cross]])
        found_j.append(usable[b[cross]])
        found_angle.append(np.abs(diff[a_local, b])[cross])
        found_overlap.append(overlap[cross])
    if not found_i:
        return CrossingWalls(pairs=np.zeros((0, 2), dtype=int), angle=np.zeros(0),
                             overlap=np.zeros(0))
    # Blocks of increasing rows, each scanned row by row: the pairs come ordered by (i, j).
    pairs = np.column_stack([np.concatenate(found_i), np.concatenate(found_j)]).astype(int)
    return CrossingWalls(pairs=pairs, angle=np.concatenate(found_angle),
                         overlap=np.concatenate(found_overlap))


def _ends_along(seg: np.ndarray, along: np.ndarray, across: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Return segments' ends (q, 2) along (s, ordered) and across (w) per-pair axes (q, 2)."""
    s = np.einsum('qej,qj->qe', seg, along)
    w = np.einsum('qej,qj->qe', seg, across)
    swap = s[:, 0] > s[:, 1]
    s[swap] = s[swap, ::-1]
    w[swap] = w[swap, ::-1]
    return s, w


def _offset_at(s: np.ndarray, w: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Return each segment's offset across its pair's bisector at position ``at`` along it."""
    # Within max_angle < π/2 of the bisector a segment's s-span is never empty.
    return w[:, 0] + (at - s[:, 0]) * (w[:, 1] - w[:, 0]) / (s[:, 1] - s[:, 0])


def _crossing_in_overlap(seg_a: np.ndarray, seg_b: np.ndarray, dir_a: np.ndarray,
                         dir_b: np.ndarray, min_overlap: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """
    Test q candidate pairs exactly: return their overlap (q,) (m) and whether they cross (q,).

    ``seg_a``, ``seg_b`` (q, 2, 2) the two segments of each pair, ``dir_a``, ``dir_b`` (q, 2)
    their unit directions. Measured along the bisector of the two directions (B turned to run
    the way A does); a pair crosses when its overlap is at least ``min_overlap`` and the
    difference of the offsets across the bisector changes sign within it.
    """
    dir_b = dir_b * np.where(np.einsum('ij,ij->i', dir_a, dir_b) < 0.0, -1.0, 1.0)[:, None]
    along = dir_a + dir_b
    along /= np.hypot(along[:, 0], along[:, 1])[:, None]
    across = np.column_stack([-along[:, 1], along[:, 0]])
    sa, wa = _ends_along(seg_a, along, across)
    sb, wb = _ends_along(seg_b, along, across)
    lo = np.maximum(sa[:, 0], sb[:, 0])
    hi = np.minimum(sa[:, 1], sb[:, 1])
    overlap = hi - lo
    cross = overlap >= min_overlap
    if cross.any():
        k = np.flatnonzero(cross)
        gap_lo = _offset_at(sb[k], wb[k], lo[k]) - _offset_at(sa[k], wa[k], lo[k])
        gap_hi = _offset_at(sb[k], wb[k], hi[k]) - _offset_at(sa[k], wa[k], hi[k])
        cross[k] = gap_lo * gap_hi < 0.0
    return overlap, cross
