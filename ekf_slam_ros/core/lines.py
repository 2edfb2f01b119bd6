# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Split-and-merge line extraction from one laser scan, with per-line covariance.

:func:`extract_lines` turns a scan (ranges at evenly spaced bearings) into :class:`Lines`:
infinite lines (α, r) in Hessian normal form in the laser frame, each with its 2×2 covariance,
the segment it was seen on and its point count. The steps, all vectorised over the beams:

1. drop NaN, ±inf and out-of-range readings; a clockwise scan is read counter-clockwise;
2. cut where consecutive valid points are farther apart than ``max_line_gap``; a scan of a full
   turn is rotated to start at a gap (or, without any gap, at a split point);
3. iterative end-point fit (split at the point farthest from the chord while it is farther
   than ``min_split_dist``; ``cv2.approxPolyDP`` does the recursion, and every chord is checked
   again afterwards because its simplification pass may drop a vertex);
4. each split point joins the neighbouring piece whose unweighted fit it lies nearer (a point
   farther than ``min_split_dist`` from both is an outlier and is dropped);
5. weighted total least squares in polar form (Pfister et al., "Weighted line fitting
   algorithms for mobile robot map building and efficient data representation", ICRA 2003;
   Siegwart et al., "Introduction to Autonomous Mobile Robots", §4.7): each point weighted by
   the inverse variance of its error normal to the line, σ² = σ_ρ² cos²(θ − α) +
   ρ² σ_θ² sin²(θ − α) with σ_ρ = range_std + range_std_per_m·ρ; the covariance of (α, r) is
   the inverse of the normal matrix of that fit (first order), times max(1, χ²/(n − 2)) of the
   fit's weighted residuals when ``scale_by_residual`` (points scattered beyond the model);
6. merge adjacent pieces (no gap between them) whose (α, r) difference passes a χ² test with
   the sum of their covariances, the most similar pair first;
7. drop lines with fewer than ``min_line_points`` points or shorter than ``min_line_length``.

With the noise model right, the predicted covariance matches the Monte-Carlo spread of (α, r)
to about 15 % (range noise up to min_split_dist / 5); the residual scaling covers points that
scatter more than the model says (and a corner point given to the wrong wall) conservatively.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math

import cv2
from ekf_slam_ros.core.config import param_field
import numpy as np


@dataclass(frozen=True)
class Lines:
    """
    Line observations from one scan, as parallel arrays (k lines), in the laser frame.

    Attributes
    ----------
    alpha : (k,) ndarray
        Normal angle α (rad) in (−π, π].
    r : (k,) ndarray
        Distance r ≥ 0 (m) from the laser origin.
    cov : (k, 2, 2) ndarray
        Covariance R of (α, r) in rad², rad·m, m².
    endpoints : (k, 2, 2) ndarray
        Segment ends [[x0, y0], [x1, y1]] (m), projected onto the fitted line.
    n_points : (k,) ndarray of int
        Number of scan points supporting each line.

    """

    alpha: np.ndarray = field(default_factory=lambda: np.zeros(0))
    r: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    endpoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    n_points: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))

    def __len__(self) -> int:
        """Return the number of lines."""
        return int(self.alpha.shape[0])

    def z(self) -> np.ndarray:
        """Return the (k, 2) observations [α rad, r m]."""
        return np.column_stack([self.alpha, self.r]) if len(self) else np.zeros((0, 2))


_TWO_PI = 2.0 * math.pi
_atan2, _cos, _sin, _hypot = math.atan2, math.cos, math.sin, math.hypot
_RANGE_FLOOR = 1e-3
"""Ranges below 1 mm are never real returns (and would make the point weights blow up)."""
_RANGE_CAP = 1e9
"""Ranges above 10⁶ km are never real returns (and would overflow squared distances)."""


@dataclass(frozen=True)
class LineExtractionConfig:
    """
    Options of :func:`extract_lines`; defaults suit TurtleBot-class 2D lidars.

    The ROS parameters are named ``lines.<field>``; each field's metadata carries its unit,
    description and allowed range.

    Attributes
    ----------
    range_std : float
        Range noise standard deviation at zero range (m), > 0.
    range_std_per_m : float
        Growth of the range standard deviation with range (m/m), ≥ 0: σ_ρ(ρ) = range_std +
        range_std_per_m·ρ (e.g. 0.01–0.05 for triangulation lidars such as the LDS-01).
    bearing_std : float
        Bearing noise standard deviation (rad), > 0.
    max_line_gap : float
        Consecutive valid points farther apart than this (m) never share a line, > 0.
    min_split_dist : float
        A piece is split at its point farthest from its chord while that distance exceeds
        this (m), > 0.
    merge_confidence : float
        Confidence of the χ² test (2 degrees of freedom) on the (α, r) difference under which
        adjacent pieces are merged, in (0, 1).
    min_line_points : int
        Lines supported by fewer points are dropped, ≥ 2.
    min_line_length : float
        Lines whose endpoints are closer than this (m) are dropped, ≥ 0.
    scale_by_residual : bool
        Multiply a line's covariance by max(1, χ²/(n − 2)), χ² the weighted sum of its squared
        point residuals: a line whose points scatter more than the noise model says (rough or
        curved surfaces, a corner point on the wrong wall, range noise underestimated) gets a
        covariance to match. Off: the covariance of the noise model alone.

    """

    range_std: float = param_field(0.01, 'm', 'range noise standard deviation at zero range',
                                   low=0.0, low_open=True)
    range_std_per_m: float = param_field(0.0, 'm/m', 'growth of the range standard deviation '
                                         'with range', low=0.0)
    bearing_std: float = param_field(0.001, 'rad', 'bearing noise standard deviation', low=0.0,
                                     low_open=True)
    max_line_gap: float = param_field(0.3, 'm', 'consecutive points farther apart than this '
                                      'never share a line', low=0.0, low_open=True)
    min_split_dist: float = param_field(0.05, 'm', 'split a piece while its farthest point from '
                                        'the chord is farther than this', low=0.0, low_open=True)
    merge_confidence: float = param_field(0.99, '', 'chi-square confidence (2 dof) under which '
                                          'adjacent collinear pieces merge', low=0.0, high=1.0,
                                          low_open=True, high_open=True)
    min_line_points: int = param_field(6, '', 'lines with fewer points are dropped', low=2)
    min_line_length: float = param_field(0.3, 'm', 'lines shorter than this are dropped', low=0.0)
    scale_by_residual: bool = param_field(True, '', 'scale each line covariance by max(1, '
                                          'chi2/(n - 2)) of its point residuals')

    def __post_init__(self) -> None:
        """Check every field, raising ValueError naming the first bad one."""
        positive = ('range_std', 'bearing_std', 'max_line_gap', 'min_split_dist')
        non_negative = ('range_std_per_m', 'min_line_length')
        for name in positive + non_negative + ('merge_confidence',):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f'{name} must be a number, got {value!r}')
            if not math.isfinite(value):
                raise ValueError(f'{name} must be finite, got {value!r}')
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise ValueError(f'{name} must be >= 0, got {getattr(self, name)!r}')
        if not 0.0 < self.merge_confidence < 1.0:
            raise ValueError(f'merge_confidence must be in (0, 1), got {self.merge_confidence!r}')
        if not isinstance(self.scale_by_residual, bool):
            raise ValueError(f'scale_by_residual must be a bool, got {self.scale_by_residual!r}')
        points = self.min_line_points
        if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
            raise ValueError(f'min_line_points must be an integer >= 2, got {points!r}')

    @property
    def merge_chi2(self) -> float:
        """χ² threshold (2 dof) of the merge test: −2 ln(1 − merge_confidence)."""
        return -2.0 * math.log1p(-self.merge_confidence)


_DEFAULT_CONFIG = LineExtractionConfig()

_NEIGHBOURS = np.array([[-1], [1]])
"""Offsets of the pieces before and after a split point."""

_DIRECTIONS: dict[tuple[int, float, float], np.ndarray] = {}
_DIRECTIONS_MAX = 16


def _beam_directions(n: int, angle_min: float, angle_increment: float) -> np.ndarray:
    """Return the read-only (2, n) [cos θ_i; sin θ_i] of the beams, memoised per geometry."""
    key = (n, angle_min, angle_increment)
    hit = _DIRECTIONS.get(key)
    if hit is not None:
        return hit
    theta = angle_min + angle_increment * np.arange(n)
    directions = np.vstack((np.cos(theta), np.sin(theta)))
    directions.flags.writeable = False
    if len(_DIRECTIONS) >= _DIRECTIONS_MAX:
        _DIRECTIONS.clear()             # a laser changing its geometry all the time: rare
    _DIRECTIONS[key] = directions
    return directions


def valid_ranges(ranges: np.ndarray, range_min: float, range_max: float) -> np.ndarray:
    """
    Return which readings (n,) of a float ranges array (n,) (m) are returns.

    A return lies in [max(range_min, 1 mm), range_max) and at most 10⁹ m: NaN and ±inf are
    not, and a reading at range_max is none (many drivers and simulators report a miss so).
    """
    valid = ranges >= max(float(range_min), _RANGE_FLOOR)
    valid &= ranges < float(range_max)
    valid &= ranges <= _RANGE_CAP
    return valid


def extract_lines(ranges: np.ndarray, angle_min: float, angle_increment: float,
                  range_min: float, range_max: float, *,
                  config: LineExtractionConfig = _DEFAULT_CONFIG,
                  motion: np.ndarray | None = None) -> Lines:
    """
    Extract lines from one laser scan by split-and-merge, each with its covariance.

    Steps: discard unusable ranges; cut at gaps (consecutive valid points farther apart than
    ``max_line_gap``); split each piece recursively at its point farthest from the chord while
    that distance exceeds ``min_split_dist`` (iterative end-point fit); give each split point
    to the side whose line it lies on; fit every piece by weighted total least squares in
    polar form (each point weighted by the inverse variance of its error normal to the line,
    from the range and bearing noise); merge adjacent pieces whose (α, r) difference passes
    a χ² test; drop lines with fewer than ``min_line_points`` points or shorter than
    ``min_line_length``. A scan of a full turn is rotated to start at a gap or at a split
    point, so a wall across the seam comes out as one line.

    Parameters
    ----------
    ranges : (n,) array_like
        Ranges (m); beam i looks along angle_min + i·angle_increment in the laser frame. NaN,
        ±inf and values below range_min, at or above range_max (drivers and simulators that
        report a miss as range_max), below 1 mm or above 10⁹ m are discarded.
    angle_min : float
        Bearing of the first beam (rad), laser frame.
    angle_increment : float
        Bearing step between beams (rad); negative for a clockwise (upside-down) laser.
    range_min : float
        Smallest valid range (m).
    range_max : float
        Range (m) from which readings are no returns.
    config : LineExtractionConfig
        Extraction options.
    motion : (n, 3) ndarray, optional
        [x m, y m, θ rad] of the laser when beam i was taken, in the laser frame at the scan's
        reference time (:func:`~ekf_slam_ros.core.motion.sweep_motion`): each point is moved
        to where that laser saw it, p ← R(θ_i) p + (x_i, y_i), before anything else. None: all
        beams from one pose.

    Returns
    -------
    Lines
        The lines in counter-clockwise scan order, laser frame (at the reference time when
        ``motion`` is given); empty when there are none.

    Raises
    ------
    ValueError
        If ranges is not one-dimensional, range_min or range_max is NaN, or (with at least
        min_line_points beams) an angle is not finite or the increment is zero.

    """
    ranges = np.asarray(ranges, dtype=float)
    if ranges.ndim != 1:
        raise ValueError(f'ranges must be one-dimensional, got shape {ranges.shape}')
    if math.isnan(range_min) or math.isnan(range_max):
        raise ValueError(f'range_min and range_max must not be NaN, got {range_min!r} and '
                         f'{range_max!r}')
    cfg = config
    mlp = cfg.min_line_points
    n = ranges.shape[0]
    if n < mlp:
        return Lines()
    if not (math.isfinite(angle_min) and math.isfinite(angle_increment)
            and angle_increment != 0.0):
        raise ValueError('angle_min and angle_increment must be finite and the increment '
                         f'non-zero, got {angle_min!r} and {angle_increment!r}')
    angle_min = float(angle_min)
    inc = float(angle_increment)
    if motion is not None:
        motion = np.asarray(motion, dtype=float)
        if motion.shape != (n, 3):
            raise ValueError(f'motion must have shape ({n}, 3), got {motion.shape}')
    if inc < 0.0:
        # The same beams counter-clockwise: the result does not depend on the sweep sense.
        ranges = ranges[::-1]
        if motion is not None:
            motion = motion[::-1]
        angle_min += (n - 1) * inc
        inc = -inc
    n_turn = int((_TWO_PI - 0.5 * inc) // inc) + 1
    if n > n_turn:
        # Beams beyond one turn repeat bearings already seen.
        n = n_turn
        ranges = ranges[:n]
        if motion is not None:
            motion = motion[:n]
    directions = _beam_directions(n, angle_min, inc)

    beam = valid_ranges(ranges, range_min, range_max).nonzero()[0]
    m = beam.shape[0]
    if m < mlp:
        return Lines()
    rho = ranges.take(beam)
    xy = directions.take(beam, axis=1)
    xy *= rho
    if motion is not None:
        # Each point from the pose its beam was taken at (rho stays the measured range: the
        # noise is along the beam as it was).
        pose = motion.take(beam, axis=0)
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        x = c * xy[0] - s * xy[1] + pose[:, 0]
        xy[1] = s * xy[0] + c * xy[1] + pose[:, 1]
        xy[0] = x

    # Gap cuts: piece g spans points [bounds[g], bounds[g + 1]).
    step = xy[:, 1:] - xy[:, :-1]
    step *= step
    step2 = step[0] + step[1]
    gap2 = cfg.max_line_gap * cfg.max_line_gap
    cuts = (step2 > gap2).nonzero()[0]
    cuts += 1
    circular = False
    if n * inc >= _TWO_PI - 1.5 * inc:
        seam = xy[:, 0] - xy[:, -1]
        seam2 = seam[0] * seam[0] + seam[1] * seam[1]
        if seam2 <= gap2:
            # A piece runs across the seam: start the scan at a gap, or (no gap at all) at a
            # split point found later.
            if cuts.shape[0]:
                shift = int(cuts[0])
                xy = np.concatenate((xy[:, shift:], xy[:, :shift]), axis=1)
                rho = np.concatenate((rho[shift:], rho[:shift]))
                beam = np.concatenate((beam[shift:], beam[:shift]))
                step2 = np.concatenate((step2[shift:], [seam2], step2[:shift - 1]))
                cuts = cuts[1:] - shift
            else:
                circular = True
    bounds = np.empty(cuts.shape[0] + 2, dtype=np.intp)
    bounds[0] = 0
    bounds[1:-1] = cuts
    bounds[-1] = m
    lengths = bounds[1:] - bounds[:-1]
    keep = lengths >= mlp
    if cfg.min_line_length > 0.0:
        # A line is never longer than the path along its points: pieces whose path is shorter
        # than min_line_length cannot give one.
        path = np.empty(m)
        np.sqrt(step2, out=path[:-1])
        path[bounds[1:] - 1] = 0.0      # the steps across gaps (and past the end)
        keep &= np.add.reduceat(path, bounds[:-1]) >= cfg.min_line_length
    kept = keep.nonzero()[0]
    if kept.shape[0] < keep.shape[0]:
        # Pieces too small for a line take no further part.
        if not kept.shape[0]:
            return Lines()
        idx = keep.repeat(lengths).nonzero()[0]
        xy = xy.take(idx, axis=1)
        rho = rho.take(idx)
        beam = beam.take(idx)
        bounds = np.zeros(kept.shape[0] + 1, dtype=np.intp)
        bounds[1:] = lengths.take(kept).cumsum()
    return _split_fit_merge(xy, rho, beam, bounds, n, angle_min, inc, circular, cfg,
                            moved=motion is not None)


def _vertex_positions(vertices: np.ndarray, pos_of_beam: np.ndarray, angle_min: float,
                      inc: float) -> np.ndarray:
    """
    Positions in the point sequence of the vertices returned by cv2.approxPolyDP.

    The vertices are copies of scan points, so their bearings give back their beams. A bearing
    rounded to a beam without a point (only with absurd increments) gives −1: the last point,
    which is a split point anyway.
    """
    v = vertices.reshape(-1, 2)
    bearing = np.arctan2(v[:, 1], v[:, 0]) - angle_min
    beam = np.rint(np.mod(bearing, _TWO_PI) * (1.0 / inc)).astype(np.intp)
    beam %= pos_of_beam.shape[0]
    return pos_of_beam.take(beam)


def _vertex_positions_exact(vertices: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """
    Positions in ``pts`` (m, 2) float32 of the vertices cv2.approxPolyDP returned from it.

    For motion-corrected points, whose bearings no longer give their beams: the vertices are
    bit copies of points, found by their 8 bytes.
    """
    keys = pts.view(np.uint64).reshape(-1)
    order = np.argsort(keys, kind='stable')
    wanted = np.ascontiguousarray(vertices.reshape(-1, 2), dtype=np.float32)
    at = np.searchsorted(keys.take(order), wanted.view(np.uint64).reshape(-1))
    return order.take(np.minimum(at, order.shape[0] - 1))


def _split_fit_merge(xy: np.ndarray, rho: np.ndarray, beam: np.ndarray, bounds: np.ndarray,
                     n: int, angle_min: float, inc: float, circular: bool,
                     cfg: LineExtractionConfig, *, moved: bool = False) -> Lines:
    """
    Split the gap pieces, fit, merge and filter: the body of :func:`extract_lines`.

    Parameters
    ----------
    xy : (2, m) ndarray
        Valid points [x; y] (m) in scan order, laser frame.
    rho : (m,) ndarray
        Their ranges (m).
    beam : (m,) ndarray of int
        Their beam indices in [0, n).
    bounds : (g + 1,) ndarray of int
        Gap piece g spans points [bounds[g], bounds[g + 1]); each has ≥ min_line_points.
    n : int
        Number of beams.
    angle_min, inc : float
        Bearing of beam 0 and the (positive) step (rad).
    circular : bool
        The scan is a full turn without gaps: its last point joins its first.
    cfg : LineExtractionConfig
        Options.
    moved : bool
        The points were moved off their beams (motion correction): vertices are found by
        their coordinates, not their bearings.

    Returns
    -------
    Lines
        The lines.

    """
    m = rho.shape[0]
    eps = cfg.min_split_dist
    pts = np.ascontiguousarray(xy.T, dtype=np.float32)
    pos_of_beam = np.empty(n, dtype=np.intp)
    pos_of_beam.fill(-1)
    pos_of_beam[beam] = np.arange(m)
    starts = bounds[:-1]
    ends = bounds[1:] - 1

    # 1. Iterative end-point fit. cv2.approxPolyDP runs the recursion in C; its extra pass
    # drops nearly collinear vertices, so _enforce_split splits again wherever a point is
    # still farther than min_split_dist from its chord.
    is_vert = np.zeros(m, dtype=bool)

    def positions(vertices: np.ndarray) -> np.ndarray:
        if moved:
            return _vertex_positions_exact(vertices, pts)
        return _vertex_positions(vertices, pos_of_beam, angle_min, inc)

    if circular:
        found = positions(cv2.approxPolyDP(pts, eps, True))
        is_vert[found] = True
        found = is_vert.nonzero()[0]
        if found.shape[0]:
            shift = int(found[0])
            if found.shape[0] >= 2 and _belongs_before(xy, shift, found, m):
                shift = (shift + 1) % m
            xy = np.concatenate((xy[:, shift:], xy[:, :shift]), axis=1)
            rho = np.concatenate((rho[shift:], rho[:shift]))
            is_vert = np.concatenate((is_vert[shift:], is_vert[:shift]))
    else:
        found = [cv2.approxPolyDP(pts[s:e + 1], eps, False)
                 for s, e in zip(starts.tolist(), ends.tolist())]
        is_vert[positions(found[0] if len(found) == 1 else np.concatenate(found))] = True
    is_bound = np.zeros(m, dtype=bool)
    is_bound[starts] = True
    is_bound[ends] = True
    is_vert |= is_bound
    x = xy[0]
    y = xy[1]
    vert = _enforce_split(x, y, is_vert.nonzero()[0], eps)

    # 2. Unweighted total least squares fits, each split point on its own: a split point ends
    # one piece and starts the next, and joins the one whose fitted line it lies nearer.
    free = ~is_bound
    inner = free.take(vert).nonzero()[0]
    is_break = np.zeros(m, dtype=bool)
    is_break[starts] = True
    if inner.shape[0]:
        v = vert.take(inner)
        is_break[v] = True
        is_break[v + 1] = True
    fine = is_break.nonzero()[0]
    fine_sizes = np.empty(fine.shape[0], dtype=np.intp)
    fine_sizes[:-1] = fine[1:] - fine[:-1]
    fine_sizes[-1] = m - fine[-1]
    moments = np.empty((6, m))
    moments[0] = 1.0
    moments[1:3] = xy
    np.multiply(x, x, out=moments[3])
    np.multiply(y, y, out=moments[4])
    np.multiply(x, y, out=moments[5])
    mom = np.add.reduceat(moments, fine, axis=1)
    alpha = np.arctan2(2.0 * (mom[1] * mom[2] - mom[0] * mom[5]),
                       mom[0] * (mom[4] - mom[3]) + mom[1] * mom[1] - mom[2] * mom[2])
    alpha *= 0.5
    ca = np.cos(alpha)
    sa = np.sin(alpha)
    if inner.shape[0]:
        # A few split points: plain floats beat numpy's per-call overhead here.
        at_list = fine.searchsorted(v).tolist()
        c_w, c_x, c_y = mom[:3].tolist()
        ca_list = ca.tolist()
        sa_list = sa.tolist()
        sizes_list = fine_sizes.tolist()
        inf = math.inf
        # Each split point's neighbours are judged from the unchanged directions (ca_list,
        # sa_list); the piece after it is dropped only once all are decided (adjacent ones).
        group_list = [True] * fine.shape[0]
        new_ca = ca_list.copy()
        new_sa = sa_list.copy()
        drop_next = []
        for at, px, py in zip(at_list, x.take(v).tolist(), y.take(v).tolist()):
            # Distance of the split point to the line of each neighbour (centroid, normal).
            s = at - 1
            d_left = abs((px - c_x[s] / c_w[s]) * ca_list[s]
                         + (py - c_y[s] / c_w[s]) * sa_list[s]) if sizes_list[s] >= 2 else inf
            s = at + 1
            d_right = abs((px - c_x[s] / c_w[s]) * ca_list[s]
                          + (py - c_y[s] / c_w[s]) * sa_list[s]) if sizes_list[s] >= 2 else inf
            if d_left <= d_right and d_left <= eps:
                group_list[at] = False          # it ends the piece before
                owner = at - 1
            else:
                owner = at + 1
                if d_right <= eps:
                    drop_next.append(owner)     # it starts the piece after
                # Else farther than min_split_dist from both (an outlier): alone, dropped.
            new_ca[at] = ca_list[owner]
            new_sa[at] = sa_list[owner]
        for at in drop_next:
            group_list[at] = False
        ca = np.array(new_ca)
        sa = np.array(new_sa)
        breaks = fine[np.array(group_list)]
        sizes = np.empty(breaks.shape[0], dtype=np.intp)
        sizes[:-1] = breaks[1:] - breaks[:-1]
        sizes[-1] = m - breaks[-1]
    else:
        breaks = fine
        sizes = fine_sizes

    # 3. Weighted total least squares: each point weighted by the inverse variance of its
    # error normal to the line found above (Pfister et al., ICRA 2003):
    # σ² = σ_ρ² cos²(θ − α) + ρ² σ_θ² sin²(θ − α).
    ca = ca.repeat(fine_sizes)
    sa = sa.repeat(fine_sizes)
    normal = x * ca
    normal += y * sa
    along = y * ca
    along -= x * sa
    if cfg.range_std_per_m:
        normal *= (cfg.range_std + cfg.range_std_per_m * rho) / rho
    else:
        normal *= cfg.range_std / rho
    normal *= normal
    along *= cfg.bearing_std
    along *= along
    normal += along
    np.divide(1.0, normal, out=normal)
    np.multiply(moments, normal, out=moments)
    mom = np.add.reduceat(moments, breaks, axis=1)

    # 4. Merge adjacent collinear pieces, the pair of smallest χ² first. Per piece from here
    # on: a few scalars, so plain floats beat numpy's per-call overhead.
    keep = (sizes >= cfg.min_line_points).nonzero()[0]
    if not keep.shape[0]:
        return Lines()
    kept = breaks.take(keep)
    piece_of = starts.searchsorted(kept, side='right').tolist()
    firsts = kept.tolist()
    counts = sizes.take(keep).tolist()
    lasts = [f + c - 1 for f, c in zip(firsts, counts)]
    moms = mom.take(keep, axis=1).T.tolist()
    scale = cfg.scale_by_residual
    fits = [_fit_one(mo, c, scale) for mo, c in zip(moms, counts)]
    chi2_max = cfg.merge_chi2
    k = len(fits)
    chi2 = [_chi2_one(fits[i], fits[i + 1]) if piece_of[i] == piece_of[i + 1] else math.inf
            for i in range(k - 1)]
    while chi2:
        best = min(chi2)
        if not best < chi2_max:
            break
        i = chi2.index(best)
        moms[i] = [a + b for a, b in zip(moms[i], moms.pop(i + 1))]
        counts[i] += counts.pop(i + 1)
        lasts[i] = lasts.pop(i + 1)
        del firsts[i + 1], piece_of[i + 1], fits[i + 1], chi2[i]
        fits[i] = _fit_one(moms[i], counts[i], scale)
        if i > 0 and piece_of[i - 1] == piece_of[i]:
            chi2[i - 1] = _chi2_one(fits[i - 1], fits[i])
        if i < len(chi2):
            chi2[i] = _chi2_one(fits[i], fits[i + 1]) if piece_of[i] == piece_of[i + 1] \
                else math.inf
    if circular and len(fits) >= 2 and _chi2_one(fits[-1], fits[0]) < chi2_max:
        moms[0] = [a + b for a, b in zip(moms[0], moms.pop())]
        counts[0] += counts.pop()
        firsts[0] = firsts.pop()
        del lasts[-1], fits[-1]
        fits[0] = _fit_one(moms[0], counts[0], scale)

    # 5. Endpoints on the fitted line, then the length and sanity filters.
    k = len(fits)
    ex, ey = xy.take(firsts + lasts, axis=1).tolist()
    rows = []
    counts_out: list[int] = []
    min_length = cfg.min_line_length
    for j in range(k):
        fit = fits[j]
        if fit is None:
            continue
        alpha, r, s_aa, s_ar, s_rr, ca, sa = fit
        x0, y0, x1, y1 = ex[j], ey[j], ex[j + k], ey[j + k]
        off = x0 * ca + y0 * sa - r
        x0 -= off * ca
        y0 -= off * sa
        off = x1 * ca + y1 * sa - r
        x1 -= off * ca
        y1 -= off * sa
        length = math.hypot(x1 - x0, y1 - y0)
        if length >= min_length and math.isfinite(length + r + s_rr + s_ar):
            rows.append((alpha, r, s_aa, s_ar, s_ar, s_rr, x0, y0, x1, y1))
            counts_out.append(counts[j])
    if not rows:
        return Lines()
    table = np.array(rows)
    return Lines(table[:, 0], table[:, 1], table[:, 2:6].reshape(-1, 2, 2),
                 table[:, 6:].reshape(-1, 2, 2), np.array(counts_out))


def _fit_one(moments: list[float], n: int, scale: bool) -> tuple[float, ...] | None:
    """
    Fit one line to weighted point moments and give its covariance.

    The weighted total least squares line minimises Σ w_i (x_i cos α + y_i sin α − r)². With
    w_i the inverse variance of point i's error normal to the line, the first-order covariance
    of (α, r) is the inverse of the normal matrix [[Σw t², −Σw t], [−Σw t, Σw]], t the
    position along the line (Pfister et al., ICRA 2003; Siegwart et al., Introduction to
    Autonomous Mobile Robots, §4.7): σ_αα = 1/S_tt, σ_αr = t̄/S_tt, σ_rr = 1/Σw + t̄²/S_tt
    with S_tt = Σw (t − t̄)², Σw times the larger eigenvalue of the weighted scatter matrix.

    Parameters
    ----------
    moments : list of float
        [Σw, Σw x, Σw y, Σw x², Σw y², Σw xy] of the points (m, laser frame; w in m⁻²).
    n : int
        Number of points.
    scale : bool
        Scale the covariance by max(1, χ²/(n − 2)), χ² = Σw e² the weighted residual sum
        (Σw times the smaller eigenvalue of the scatter matrix).

    Returns
    -------
    tuple of float or None
        (α rad in (−π, π], r ≥ 0 m, σ_αα rad², σ_αr rad·m, σ_rr m², cos α, sin α); None
        when the points do not define a line.

    """
    w, sx, sy, sxx, syy, sxy = moments
    inv_w = 1.0 / w
    mx = sx * inv_w
    my = sy * inv_w
    cxx = sxx * inv_w - mx * mx
    cyy = syy * inv_w - my * my
    cxy = sxy * inv_w - mx * my
    b = -2.0 * cxy
    d = cyy - cxx
    spread = _hypot(b, d)
    s_tt = 0.5 * w * (cxx + cyy + spread)
    if not 0.0 < s_tt < math.inf:
        return None
    alpha = 0.5 * _atan2(b, d)
    ca = _cos(alpha)
    sa = _sin(alpha)
    r = mx * ca + my * sa
    if r < 0.0:
        r = -r
        ca = -ca
        sa = -sa
        alpha += math.pi if alpha <= 0.0 else -math.pi
        if alpha <= -math.pi:
            alpha += _TWO_PI
    t_bar = my * ca - mx * sa
    s_aa = 1.0 / s_tt
    s_ar = t_bar * s_aa
    s_rr = inv_w + t_bar * s_ar
    if scale and n > 2:
        ratio = 0.5 * w * (cxx + cyy - spread) / (n - 2)
        if ratio > 1.0:
            s_aa *= ratio
            s_ar *= ratio
            s_rr *= ratio
    return alpha, r, s_aa, s_ar, s_rr, ca, sa


def _chi2_one(a: tuple[float, ...] | None, b: tuple[float, ...] | None) -> float:
    """
    χ² (2 dof) of the (α, r) difference of two fitted lines; inf when undefined.

    A line through the laser origin can come out as (α + π, −r) of the other, so the
    difference is taken in that form when the angles are more than π/2 apart.
    """
    if a is None or b is None:
        return math.inf
    d_alpha = a[0] - b[0]
    if d_alpha > math.pi:
        d_alpha -= _TWO_PI
    elif d_alpha <= -math.pi:
        d_alpha += _TWO_PI
    if abs(d_alpha) > 0.5 * math.pi:
        d_alpha -= math.copysign(math.pi, d_alpha)
        d_r = a[1] + b[1]
        cross = a[3] - b[3]
    else:
        d_r = a[1] - b[1]
        cross = a[3] + b[3]
    s_aa = a[2] + b[2]
    s_rr = a[4] + b[4]
    det = s_aa * s_rr - cross * cross
    if not det > 0.0:
        return math.inf
    return (s_rr * d_alpha * d_alpha - 2.0 * cross * d_alpha * d_r + s_aa * d_r * d_r) / det


def _belongs_before(xy: np.ndarray, start: int, found: np.ndarray, m: int) -> bool:
    """
    Whether the split point ``start`` of a closed scan lies on the piece that ends there.

    Parameters
    ----------
    xy : (2, m) ndarray
        Points (m) of the closed scan, laser frame.
    start : int
        Position of the split point where the rotated scan would start.
    found : (q,) ndarray of int
        Sorted split point positions, q ≥ 2, found[0] = start.
    m : int
        Number of points.

    """
    nxt = int(found[1])
    prev = int(found[-1])
    if nxt - start < 3:
        return True            # no chord after it: fewer than two points before the next split
    if (start - prev) % m < 3:
        return False
    x, y = xy
    px, py = float(x[start]), float(y[start])

    def distance(a: int, b: int) -> float:
        ax, ay = float(x[a]), float(y[a])
        dx, dy = float(x[b]) - ax, float(y[b]) - ay
        norm = math.hypot(dx, dy)
        return abs((px - ax) * dy - (py - ay) * dx) / norm if norm > 0.0 else math.inf

    return distance((prev + 1) % m, (start - 1) % m) < distance(start + 1, nxt - 1)


def _enforce_split(x: np.ndarray, y: np.ndarray, vert: np.ndarray, eps: float) -> np.ndarray:
    """
    Split chord pieces until every point is within ``eps`` (m) of its chord.

    Parameters
    ----------
    x, y : (m,) ndarray
        Points (m), laser frame.
    vert : (q,) ndarray of int
        Sorted split points, including 0 and m − 1; consecutive ones bound a chord piece.
    eps : float
        Largest allowed distance (m) of a point from its chord.

    Returns
    -------
    (q',) ndarray of int
        The split points with those added, sorted.

    """
    x_in = x[:-1]
    y_in = y[:-1]
    for _ in range(x.shape[0]):
        a = vert[:-1]
        b = vert[1:]
        ax = x.take(a)
        ay = y.take(a)
        dx = x.take(b) - ax
        dy = y.take(b) - ay
        size = b - a
        per = np.array((ax, ay, dx, dy, np.hypot(dx, dy))).repeat(size, axis=1)
        cross = x_in - per[0]
        cross *= per[3]
        cross -= (y_in - per[1]) * per[2]
        np.abs(cross, out=cross)
        per[4] *= eps
        over = cross > per[4]
        if not np.count_nonzero(over):
            break
        worst = np.maximum.reduceat(cross, a).repeat(size)
        add = (over & (cross == worst)).nonzero()[0]
        vert = np.sort(np.concatenate((vert, add)))
    return vert
