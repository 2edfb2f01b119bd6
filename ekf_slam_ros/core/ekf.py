# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
The EKF-SLAM filter over line landmarks (seed sections 4 and 5).

State ``x = [x, y, θ, α_1, r_1, ..., α_m, r_m]`` in the map frame with covariance P. The
filter predicts with the differential-drive model of :mod:`ekf_slam_ros.core.motion` (O(n)),
associates each scan's lines with :func:`ekf_slam_ros.core.association.associate`, updates
with all matched lines at once (Joseph form, expanded so it costs O(n²) per observation) and
adds landmarks through a candidate list so that a line seen once never enters the map.

Jacobians follow the first-estimates EKF (FEJ, Huang, Mourikis & Roumeliotis 2010) unless
``first_estimate_jacobians`` is off: measurement Jacobians at each landmark's first estimate,
motion Jacobians from propagated estimates. The textbook EKF gains spurious information about
the unobservable global pose and turns overconfident over long runs; FEJ keeps the filter's
unobservable directions those of the true system. Two landmarks that turn out to be one line
(parts of a wall first seen apart whose extents grew together) are fused.

x and P live in preallocated buffers whose landmark capacity doubles when full; the live P is
kept C-contiguous at the head of its buffer so the O(n²) part of the update is a single in-place
BLAS call. The public ``x`` and ``P`` are read-only views of the live part.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
from numbers import Integral, Real
from typing import Any

from ekf_slam_ros.core.association import (
    associate, Association, chi2_threshold, gain_parts, GainParts, mahalanobis_2x2_float,
    segments_to_map, spd_gain, stacked_innovation)
from ekf_slam_ros.core.config import param_field
from ekf_slam_ros.core.measurement import laser_pose, line_to_map
from ekf_slam_ros.core.motion import (
    compose_motion, POSE_DIM, propagate_composed, wrap_angle)
import numpy as np
from scipy.linalg import blas

MODES = ('mapping', 'localization')
"""Filter modes: build the map, or localise against a fixed one."""

MAP_VERSION = 1
"""Version of the dictionary written by :meth:`EkfSlam.to_map_dict`."""

MAX_INITIAL_CAPACITY = 5000
"""Largest ``EkfConfig.initial_capacity`` (landmarks): its covariance buffer is 800 MB."""


def _bad(name: str, value: Any, expected: str) -> ValueError:
    return ValueError(f'EkfConfig.{name} must be {expected}, got {value!r}')


@dataclass(frozen=True)
class EkfConfig:
    """
    Filter parameters; every field is also a ROS parameter of the same name.

    Attributes
    ----------
    wheel_separation : float
        Distance (m) between the wheel contact points, > 0 (TurtleBot3 Burger: 0.160).
    motion_noise_k : float
        Wheel-travel variance growth k (m): Q = diag(k|Δs_l|, k|Δs_r|) m², ≥ 0.
    laser_mount : tuple of float
        Laser pose (x_l m, y_l m, φ_l rad) in the robot base frame.
    gate_confidence : float
        Probability of the individual χ²₂ association gate, in (0, 1). 0.999 rather than 0.99:
        JCBB's joint test guards against false pairs, and a narrower gate loses track after
        an ordinary ~4σ odometry excursion (seen in a 4000 s simulated run).
    joint_confidence : float
        Probability of the joint χ²₂ₙ compatibility test, in (0, 1).
    extent_gap : float
        Largest gap (m) between an observed segment and a landmark's (or candidate's) known
        extent along the line for the two to be associated, ≥ 0.
    candidate_confirmations : int
        Consistent sightings (the first included) a candidate needs in distinct scans before it
        becomes a landmark, in [1, candidate_max_age + 1]; 1 maps an unmatched line at once.
    candidate_max_age : int
        Scans after its first sighting within which a candidate must be confirmed, ≥ 1.
    candidate_gate_confidence : float
        Probability of the χ²₂ gate between a new line and a candidate (map frame), in (0, 1).
    new_landmark_confidence : float
        Probability of the χ²₂ exclusion gate, in [gate_confidence, 1): a line outside every
        association gate but inside this one of an extent-compatible landmark is dropped rather
        than becoming a candidate (a known line's tail beyond the gate must not start a
        duplicate).
    mode : str
        'mapping' (SLAM) or 'localization' (map fixed: Schmidt–Kalman update, no new lines).
    min_init_points : int
        Scan points a line needs to start or confirm a candidate, ≥ 0.
    min_init_length : float
        Segment length (m) a line needs to start or confirm a candidate, ≥ 0.
    jcbb_max_pairs : int
        Compatible pairs above which the optimal assignment + joint test replaces JCBB, ≥ 0.
    jcbb_max_nodes : int
        Node budget of the JCBB search, ≥ 1 (bounds its worst-case time; past it the better of
        the partial search and assignment + joint test is used).
    initial_capacity : int
        Landmarks the state buffers hold before their first growth, 1 to
        :data:`MAX_INITIAL_CAPACITY` (the covariance buffer is (3 + 2c)² doubles: 800 MB at
        the bound; the buffers grow by doubling past it anyway).
    first_estimate_jacobians : bool
        First-estimates Jacobian EKF (FEJ, Huang, Mourikis & Roumeliotis 2010): measurement
        Jacobians at each landmark's first estimate and the motion Jacobian from propagated
        estimates, so the filter gains no spurious information about the unobservable global
        pose; without it (the textbook EKF) NEES creeps up over thousands of scans.
    line_noise_alpha : float
        Standard deviation (rad) added in quadrature to the angle of every observed line
        (after the fusion of collinear pieces), ≥ 0; 0 keeps the line fit's covariance.
    line_noise_r : float
        Standard deviation (m) added in quadrature to the distance of every observed line, ≥ 0.
        The two model the error of a wall's fit that repeats from scan to scan (bends,
        clutter along it, mixed pixels at its ends): the fit's covariance shrinks as 1/n with
        its points and, counted afresh at every scan, makes the filter overconfident until
        it can no longer re-associate after a loop.
    line_roughness : float
        Standard deviation (m) of each observed segment end's offset across its line, ≥ 0
        (0: off): a wall's bends and the clutter along it, which the fit's covariance does
        not hold and which tilt a short piece by more than a long one. Its (α, r) covariance
        (:func:`roughness_covariance`) is added to every observation after the fusion of
        collinear pieces, with the two floors above.
    recovery_xy_std, recovery_theta_std : float
        Odometry fault recovery (m, rad; ≥ 0, both 0 disables it). When some lines of a scan
        find no landmark, association is tried again with the pose covariance widened by
        diag(σ_xy², σ_xy², σ_θ²). The wider hypothesis is kept, with the widened covariance,
        only if it matches at least three lines and two more than the ordinary association,
        and the pose shift it implies is outside the χ²₃ gate of the unwidened covariance:
        a wheel slip, a bump or an odometry glitch larger than the motion model allows, which
        would otherwise map known walls twice.
    duplicate_alpha, duplicate_r, duplicate_overlap : float
        Physical duplicate test (rad, m, m; ≥ 0; duplicate_alpha or duplicate_r 0 disables
        it). Two landmarks whose normals differ by at most duplicate_alpha, whose distances
        r_w from the map origin differ by at most duplicate_r and whose extents (each along
        its own line) overlap by at least duplicate_overlap are taken for one wall seen twice:
        two same-facing surfaces that close and overlapping would hide one another from the
        laser. They are fused (as by the χ² test) even when the filter's covariance,
        overconfident after a long loop, calls them distinct; this is what closes the loop in
        the map when the first re-sightings fell outside the gates. The test is in (α, r),
        not where the segments are: far from the origin a small angle moves r a lot, so there
        it fuses less (and could take walls up to about r·duplicate_alpha apart along their
        segments for one). Measuring the gap where the segments are was tried and fused more
        pairs, wrongly on the Intel log (0.03 m turned into 0.5 m under small parameter
        changes).
    duplicate_max_sigma : float
        A pair within the physical bounds is fused only if the filter holds the two apart by
        at most this many standard deviations (√d², d² under the pair's full covariance; ≥ 0,
        0: no limit). Beyond, they are more likely two surfaces than one wall seen twice (a
        wall and a cabinet in front of it, both seen scan after scan). On the Intel log
        started at 300 s, fusing such pairs (18 cm apart, 30σ) turned the heading by 5° at a
        time, and a line started again beside the fused one was fused again a few scans
        later, for a minute.

    """

    wheel_separation: float = param_field(0.160, 'm', 'distance between the wheel contact '
                                          'points, b', low=1e-3)
    motion_noise_k: float = param_field(0.001, 'm', 'wheel travel variance per metre '
                                        'travelled: Q = diag(k|Δs_l|, k|Δs_r|)', low=0.0)
    laser_mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gate_confidence: float = param_field(0.999, '', 'probability of the individual χ²(2) '
                                         'association gate', low=0.5, high=0.9999999)
    joint_confidence: float = param_field(0.999, '', 'probability of the joint-compatibility '
                                          'χ²(2n) test of a whole assignment', low=0.5,
                                          high=0.9999999)
    extent_gap: float = param_field(1.0, 'm', 'largest gap between an observed segment and '
                                    "a landmark's known extent along the line for them to "
                                    'match (another room on the same line does not)', low=0.0)
    candidate_confirmations: int = param_field(2, 'scans', 'consistent sightings in distinct '
                                               'scans before a new line enters the map (1: at '
                                               'once; ≤ candidate_max_age + 1)', low=1)
    candidate_max_age: int = param_field(10, 'scans', 'scans after its first sighting within '
                                         'which a candidate must be confirmed, else it expires',
                                         low=1)
    candidate_gate_confidence: float = param_field(0.99, '', 'probability of the χ²(2) gate '
                                                   'between a new line and a candidate (map '
                                                   'frame)', low=0.5, high=0.9999999)
    new_landmark_confidence: float = param_field(0.99999, '', 'a line inside this χ²(2) gate '
                                                 'of a known landmark but outside its '
                                                 'association gate is dropped, not mapped '
                                                 '(≥ gate_confidence)', low=0.5,
                                                 high=0.999999999)
    mode: str = 'mapping'
    min_init_points: int = param_field(5, 'points', 'scan points a line needs to start or '
                                       'confirm a candidate', low=0)
    min_init_length: float = param_field(0.3, 'm', 'segment length a line needs to start or '
                                         'confirm a candidate', low=0.0)
    jcbb_max_pairs: int = param_field(40, 'pairs', 'compatible pairs above which optimal '
                                      'assignment + joint test replaces the JCBB search',
                                      low=0)
    jcbb_max_nodes: int = param_field(500, 'nodes', 'node budget of the JCBB search', low=1)
    initial_capacity: int = param_field(64, 'landmarks', 'landmarks the state buffers hold '
                                        'before their first growth', low=1,
                                        high=MAX_INITIAL_CAPACITY)
    first_estimate_jacobians: bool = param_field(True, '', "evaluate each landmark's "
                                                 'measurement Jacobian at its first estimate '
                                                 '(FEJ: keeps the filter consistent)')
    line_noise_alpha: float = param_field(0.0, 'rad', 'standard deviation added to the '
                                          'angle of every observed line: wall and fit error '
                                          'that does not average out over scans', low=0.0)
    line_noise_r: float = param_field(0.0, 'm', 'standard deviation added to the distance of '
                                      'every observed line: wall and fit error that does not '
                                      'average out over scans', low=0.0)
    line_roughness: float = param_field(0.0, 'm', 'standard deviation of each observed '
                                        "segment end's offset across its line (a wall's bends "
                                        'and clutter): tilts a short piece more than a long '
                                        'one', low=0.0, high=1.0)
    recovery_xy_std: float = param_field(0.05, 'm', 'position standard deviation added to the '
                                         'pose when the lines fit the map only after an '
                                         'odometry fault (slip, bump); 0 with '
                                         'recovery_theta_std: off', low=0.0)
    recovery_theta_std: float = param_field(0.03, 'rad', 'heading standard deviation added to '
                                            'the pose when the lines fit the map only after an '
                                            'odometry fault (slip, bump); 0 with '
                                            'recovery_xy_std: off', low=0.0)
    duplicate_alpha: float = param_field(0.08, 'rad', 'two landmarks facing the same way '
                                         'within this angle, duplicate_r and overlapping by '
                                         'duplicate_overlap are one wall, fused whatever '
                                         'their covariance says; 0: off', low=0.0)
    duplicate_r: float = param_field(0.2, 'm', 'distance within which two same-facing, '
                                     'overlapping landmarks are one wall; 0: off', low=0.0)
    duplicate_overlap: float = param_field(0.5, 'm', 'overlap of the extents along the line '
                                           'that makes two near landmarks one wall', low=0.0)
    duplicate_max_sigma: float = param_field(20.0, '', 'two landmarks within the physical '
                                             'duplicate bounds are fused only if the filter '
                                             'holds them apart by at most this many standard '
                                             'deviations (beyond: two surfaces, a wall and a '
                                             'cabinet in front); 0: no limit', low=0.0)

    def __post_init__(self) -> None:
        """Validate every field, raising ValueError naming the field and the bad value."""
        def real(name: str, low: float, low_open: bool, high: float | None = None,
                 high_open: bool = True) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Real) \
                    or not math.isfinite(float(value)):
                raise _bad(name, value, 'a finite number')
            v = float(value)
            if (v <= low if low_open else v < low) or (
                    high is not None and (v >= high if high_open else v > high)):
                lo = '(' if low_open else '['
                hi = 'inf)' if high is None else (f'{high})' if high_open else f'{high}]')
                raise _bad(name, value, f'in {lo}{low}, {hi}')
            object.__setattr__(self, name, v)

        def integer(name: str, low: int, high: int | None = None) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Integral) or value < low:
                raise _bad(name, value, f'an integer >= {low}')
            if high is not None and value > high:
                raise _bad(name, value, f'an integer <= {high}')
            object.__setattr__(self, name, int(value))

        real('wheel_separation', 0.0, True)
        real('motion_noise_k', 0.0, False)
        for name in ('gate_confidence', 'joint_confidence', 'candidate_gate_confidence',
                     'new_landmark_confidence'):
            real(name, 0.0, True, 1.0, True)
        if self.new_landmark_confidence < self.gate_confidence:
            raise _bad('new_landmark_confidence', self.new_landmark_confidence,
                       f'>= gate_confidence ({self.gate_confidence})')
        real('extent_gap', 0.0, False)
        real('min_init_length', 0.0, False)
        real('line_noise_alpha', 0.0, False)
        real('line_noise_r', 0.0, False)
        real('line_roughness', 0.0, False, 1.0, False)
        real('recovery_xy_std', 0.0, False)
        real('duplicate_alpha', 0.0, False)
        real('duplicate_r', 0.0, False)
        real('duplicate_overlap', 0.0, False)
        real('duplicate_max_sigma', 0.0, False)
        real('recovery_theta_std', 0.0, False)
        integer('candidate_confirmations', 1)
        integer('candidate_max_age', 1)
        if self.candidate_confirmations > self.candidate_max_age + 1:
            # A candidate is seen at most once a scan and expires candidate_max_age scans after
            # its first sighting: it could never be confirmed, and nothing would be mapped.
            raise _bad('candidate_confirmations', self.candidate_confirmations,
                       f'<= candidate_max_age + 1 ({self.candidate_max_age + 1}): a candidate '
                       'is seen at most once a scan and expires candidate_max_age scans '
                       'after its first sighting')
        integer('min_init_points', 0)
        integer('jcbb_max_pairs', 0)
        integer('jcbb_max_nodes', 1)
        integer('initial_capacity', 1, MAX_INITIAL_CAPACITY)
        if not isinstance(self.first_estimate_jacobians, (bool, np.bool_)):
            raise _bad('first_estimate_jacobians', self.first_estimate_jacobians, 'a bool')
        object.__setattr__(self, 'first_estimate_jacobians', bool(self.first_estimate_jacobians))
        mount = self.laser_mount
        try:
            values = tuple(float(v) for v in mount)
        except (TypeError, ValueError) as err:
            raise _bad('laser_mount', mount, 'three finite numbers (x m, y m, yaw rad)') from err
        if len(values) != 3 or not all(math.isfinite(v) for v in values) or any(
                isinstance(v, bool) for v in mount):
            raise _bad('laser_mount', mount, 'three finite numbers (x m, y m, yaw rad)')
        object.__setattr__(self, 'laser_mount', values)
        if self.mode not in MODES:
            raise _bad('mode', self.mode, f'one of {MODES}')


@dataclass(frozen=True)
class Candidate:
    """
    A line seen but not yet in the map, kept in the map frame.

    Attributes
    ----------
    line : (2,) ndarray
        [α_w rad, r_w m ≥ 0] from its latest sighting, map frame.
    cov : (2, 2) ndarray
        Covariance of ``line`` (rad², rad·m, m²), observation and pose noise.
    extent : (2,) ndarray
        [t_min m, t_max m] of all sightings along (−sin α_w, cos α_w).
    first_scan : int
        Scan index of the first sighting.
    last_scan : int
        Scan index of the latest sighting.
    count : int
        Number of consistent sightings.

    """

    line: np.ndarray
    cov: np.ndarray
    extent: np.ndarray
    first_scan: int
    last_scan: int
    count: int = 1


@dataclass(frozen=True)
class UpdateReport:
    """
    What one :meth:`EkfSlam.update` did.

    Attributes
    ----------
    scan_index : int
        Index of this scan (0 for the first update since construction or reset).
    matched : list of (int, int)
        (observation index, landmark id) pairs used in the update; observation indices are
        those of the input ``Lines`` (pieces fused into one observation share the id).
    new_landmarks : list of int
        Ids of the landmarks added by this scan.
    candidates_added : int
        Candidates started by this scan.
    candidates_confirmed : int
        Candidates that became landmarks in this scan.
    candidates_expired : int
        Candidates dropped unconfirmed in this scan.
    candidates_pending : int
        Candidates left after this scan.
    candidates_reobserved : int
        Existing candidates seen again (confirmed or not) in this scan.
    dropped_ambiguous : list of int
        Observations compatible with some landmark but not assigned: neither used nor mapped.
    dropped_near : list of int
        Observations outside every gate but inside the ``new_landmark_confidence`` gate of an
        extent-compatible landmark: neither used nor mapped.
    unmatched : list of int
        Observations compatible with no landmark.
    ignored_small : list of int
        Unmatched observations too short or with too few points to start a candidate.
    rejected_extent : int
        (Observation, landmark) pairs inside the χ² gate rejected by the extent test.
    nis : float
        Joint normalised innovation squared of the update (0 without matches).
    dof : int
        Its degrees of freedom, 2 per matched line.
    association_method : str
        'none', 'jcbb', 'jcbb_budget' or 'assignment'.
    merged : list of (int, int)
        (kept id, removed id): landmarks found to be one line (same line within the χ² gate,
        extents within ``extent_gap``) and fused; the removed id leaves the map for good.
    merged_observations : list of list of int
        Observations fused as pieces of one line before association (each group is used as
        one observation; its members all appear in ``matched`` with the same id).
    num_landmarks : int
        Landmarks in the state after this scan.
    recovered : bool
        The odometry fault recovery widened the pose covariance for this scan (see
        ``EkfConfig.recovery_xy_std``).
    innovations : list of (int, float, float)
        (landmark id, ν_α, ν_r) for each matched landmark: the innovation's components over
        their standard deviations √S_αα, √S_rr (S = H P Hᵀ + R, before the update). A
        consistent filter's are white noise: uncorrelated from one scan to the next
        (:class:`InnovationWhiteness`).

    """

    scan_index: int
    matched: list[tuple[int, int]] = field(default_factory=list)
    new_landmarks: list[int] = field(default_factory=list)
    candidates_added: int = 0
    candidates_confirmed: int = 0
    candidates_expired: int = 0
    candidates_pending: int = 0
    candidates_reobserved: int = 0
    dropped_ambiguous: list[int] = field(default_factory=list)
    dropped_near: list[int] = field(default_factory=list)
    unmatched: list[int] = field(default_factory=list)
    ignored_small: list[int] = field(default_factory=list)
    rejected_extent: int = 0
    nis: float = 0.0
    dof: int = 0
    association_method: str = 'none'
    merged: list[tuple[int, int]] = field(default_factory=list)
    merged_observations: list[list[int]] = field(default_factory=list)
    num_landmarks: int = 0
    recovered: bool = False
    innovations: list[tuple[int, float, float]] = field(default_factory=list)


class InnovationWhiteness:
    """
    Running correlation of each landmark's normalised innovation with its own at the next scan.

    A consistent filter's normalised innovations are white noise, so the correlation is about
    0 (the simulated loop: −0.03 in α, 0.02 in r). A line error that repeats from scan to scan,
    as a wall's bends seen again from nearly the same place do, makes it positive: the filter
    then counts the same error as new information at every scan and grows overconfident, which
    the NIS, a spread per scan, does not show. Feed :meth:`add` every scan, in order.
    """

    def __init__(self) -> None:
        self._last: dict[int, tuple[int, float, float]] = {}
        # Σ ν_s ν_{s+1}, Σ ν_s², Σ ν_{s+1}², for α and r.
        self._sums = [0.0] * 6
        self.scans = 0
        self.pairs = 0

    def add(self, innovations: Any) -> None:
        """
        Take the next scan's :attr:`UpdateReport.innovations`.

        ``innovations``: (landmark id, ν_α, ν_r) of each matched landmark (none for a scan
        without matches). A pair is a landmark matched in two successive scans.
        """
        scan = self.scans
        self.scans += 1
        last, sums = self._last, self._sums
        for j, a, r in innovations:
            prev = last.get(j)
            if prev is not None and prev[0] == scan - 1:
                _, pa, pr = prev
                sums[0] += pa * a
                sums[1] += pa * pa
                sums[2] += a * a
                sums[3] += pr * r
                sums[4] += pr * pr
                sums[5] += r * r
                self.pairs += 1
            last[j] = (scan, a, r)

    def correlation(self) -> tuple[float, float]:
        """
        Return the correlations in α and in r, Σ ν_s ν_{s+1} / √(Σ ν_s² Σ ν_{s+1}²).

        The products are about zero, the innovations' expected mean; NaN without a pair.
        """
        s = self._sums

        def rho(xy: float, xx: float, yy: float) -> float:
            return xy / math.sqrt(xx * yy) if xx > 0.0 and yy > 0.0 else math.nan

        return rho(s[0], s[1], s[2]), rho(s[3], s[4], s[5])


def _finite_or_raise(name: str, arr: np.ndarray) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        index = ', '.join(str(int(i)) for i in bad)
        raise ValueError(f'{name}[{index}] must be finite, got {arr[tuple(bad)]!r}')


_TWO_PI = 2.0 * math.pi

_ZERO_TRAVEL = np.zeros((1, 2))
"""One step of no wheel travel: the FEJ prediction of a robot standing still."""

FULL_DUPLICATE_CHECK_PERIOD = 50
"""Every this many scans the duplicate test runs over the whole map, not only the matched."""

_DUPLICATE_BLOCK = 128
"""Rows of the whole-map duplicate screen handled at once."""

MAX_LINE_VARIANCE = 1e6
"""Largest accepted variance (rad², m²) of an observed line; beyond it the update overflows."""

MAX_LINE_DISTANCE = 1e6
"""Largest accepted |r| and segment-end coordinate (m) of an observed line: no laser sees
farther, and the squares of larger values overflow in the gate."""

_FAST_BOUND = min(MAX_LINE_VARIANCE, MAX_LINE_DISTANCE)
"""Lines whose every entry is within this bound pass the magnitude checks without detail."""


def _check_lines(alpha: np.ndarray, r: np.ndarray, cov: np.ndarray, endpoints: np.ndarray,
                 n_points: np.ndarray) -> None:
    """Raise ValueError naming the first bad entry of one scan's lines (see _validate_lines)."""
    if not np.isfinite(np.concatenate((alpha, r, cov.reshape(-1), endpoints.reshape(-1)))).all():
        for name, arr in (('alpha', alpha), ('r', r), ('cov', cov), ('endpoints', endpoints)):
            _finite_or_raise(f'lines.{name}', arr)
    far = (np.abs(r) > MAX_LINE_DISTANCE) | (
        np.abs(endpoints).reshape(-1, 4).max(axis=1, initial=0.0) > MAX_LINE_DISTANCE)
    if far.any():
        i = int(np.flatnonzero(far)[0])
        raise ValueError(f'lines[{i}] lies beyond {MAX_LINE_DISTANCE:g} m (r {r[i]!r}, '
                         f'endpoints {endpoints[i].tolist()!r}): no laser sees that far')
    if not (n_points >= 0).all():       # NaN fails the comparison too
        raise ValueError(f'lines.n_points must be >= 0, got {n_points.tolist()!r}')
    c00 = cov[:, 0, 0]
    c11 = cov[:, 1, 1]
    not_positive = (c00 <= 0.0) | (c11 <= 0.0)
    if not_positive.any():
        i = int(np.flatnonzero(not_positive)[0])
        raise ValueError(f'lines.cov[{i}] must be symmetric positive definite, got '
                         f'{cov[i].tolist()!r}')
    # The bound before any product, which then cannot overflow (an off-diagonal entry beyond
    # it cannot belong to a positive definite matrix of smaller variances either).
    huge = np.abs(cov).reshape(-1, 4).max(axis=1) > MAX_LINE_VARIANCE
    if huge.any():
        i = int(np.flatnonzero(huge)[0])
        raise ValueError(f'lines.cov[{i}] has a variance above {MAX_LINE_VARIANCE:g} (rad² or '
                         f'm²) or an entry beyond it, got {cov[i].tolist()!r}: such a line '
                         'carries no information')
    asym = np.abs(cov[:, 0, 1] - cov[:, 1, 0])
    det = c00 * c11 - cov[:, 0, 1] * cov[:, 1, 0]
    bad = (det <= 0.0) | (asym > 1e-9 * np.sqrt(c00 * c11) + 1e-300)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f'lines.cov[{i}] must be symmetric positive definite, got '
                         f'{cov[i].tolist()!r}')


def _validate_lines(lines: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Check one scan's lines and return (z (k,2), R (k,2,2), endpoints (k,2,2), n_points (k,)).

    A line given with r < 0 is normalised to (α + π, −r) with its α/r covariance negated.
    """
    try:
        alpha = np.array(lines.alpha, dtype=float).reshape(-1)
        r = np.array(lines.r, dtype=float).reshape(-1)
        cov = np.array(lines.cov, dtype=float)
        endpoints = np.array(lines.endpoints, dtype=float)
        n_points = getattr(lines, 'n_points', None)
        n_points = np.full(alpha.shape, np.inf) if n_points is None else np.array(
            n_points, dtype=float).reshape(-1)
    except (AttributeError, TypeError, ValueError) as err:
        raise ValueError(f'lines must provide numeric alpha, r, cov, endpoints: {err}') from err
    k = alpha.shape[0]
    for name, arr, shape in (('r', r, (k,)), ('cov', cov, (k, 2, 2)),
                             ('endpoints', endpoints, (k, 2, 2)), ('n_points', n_points, (k,))):
        if arr.shape != shape:
            raise ValueError(f'lines.{name} must have shape {shape}, got {arr.shape}')
    c00 = cov[:, 0, 0]
    c11 = cov[:, 1, 1]
    asym = np.abs(cov[:, 0, 1] - cov[:, 1, 0])
    # One pass for what every good line passes (finite and within both bounds, n_points ≥ 0,
    # symmetric positive definite covariance); the checks one by one, which say what is
    # wrong, only when it fails.
    if not (k and np.abs(np.concatenate((alpha, r, cov.reshape(-1), endpoints.reshape(-1)))
                         ).max() <= _FAST_BOUND
            and np.concatenate((c00, c11, c00 * c11 - cov[:, 0, 1] * cov[:, 1, 0])).min() > 0.0
            and np.concatenate((n_points, 1e-9 * np.sqrt(c00 * c11) + 1e-300 - asym)
                               ).min() >= 0.0):
        _check_lines(alpha, r, cov, endpoints, n_points)
    flip = r < 0.0
    if flip.any():
        alpha = np.where(flip, alpha + np.pi, alpha)
        r = np.abs(r)
        cov[flip, 0, 1] *= -1.0
        cov[flip, 1, 0] *= -1.0
    if asym.any():
        cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    z = np.empty((k, 2))
    if k:
        z[:, 0] = wrap_angle(alpha)
        z[:, 1] = r
    return z, cov, endpoints, n_points


def roughness_covariance(alpha: np.ndarray, endpoints: np.ndarray, roughness: float
                         ) -> np.ndarray:
    """
    Covariance of a line's (α, r) from independent offsets of its segment's two ends.

    A wall's bends and the clutter along it move each end of a fitted segment across the line
    by a few centimetres, whatever the point count. With the ends at t₁, t₂ along the line
    direction (−sin α, cos α) from the foot of its normal and independent offsets e₁, e₂ along
    the normal (cos α, sin α), of standard deviation σ, δα = (e₁ − e₂)/L and
    δr = (e₁ t₂ − e₂ t₁)/L (L = t₂ − t₁), so Σ = σ²/L² [[2, t₁ + t₂], [t₁ + t₂, t₁² + t₂²]]: a
    short piece's angle is poorly known, and a piece far from the foot couples its angle to its
    distance. A segment shorter than 1 mm counts as 1 mm long.

    Parameters
    ----------
    alpha : (k,) ndarray
        Line angles (rad) in the laser frame.
    endpoints : (k, 2, 2) ndarray
        Segment ends (m) in the laser frame.
    roughness : float
        σ (m).

    Returns
    -------
    (k, 2, 2) ndarray
        Covariances (rad², rad·m, m²) to add to the fit's.

    """
    t = endpoints[:, :, 1] * np.cos(alpha)[:, None] - endpoints[:, :, 0] * np.sin(alpha)[:, None]
    t1, t2 = t[:, 0], t[:, 1]
    scale = roughness ** 2 / np.maximum((t2 - t1) ** 2, 1e-6)
    out = np.empty((alpha.shape[0], 2, 2))
    out[:, 0, 0] = 2.0 * scale
    out[:, 0, 1] = out[:, 1, 0] = (t1 + t2) * scale
    out[:, 1, 1] = (t1 * t1 + t2 * t2) * scale
    return out


def _segment_extent(line: np.ndarray, segment: np.ndarray) -> np.ndarray:
    """[t_min m, t_max m] of a map-frame segment (2, 2) along a line's direction."""
    t = segment @ np.array([-math.sin(line[0]), math.cos(line[0])])
    return np.array([t.min(), t.max()])


def _merge_collinear(z: np.ndarray, R: np.ndarray, endpoints: np.ndarray, n_points: np.ndarray,
                     *, gate: float, gap: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[list[int]]]:
    """
    Fuse the pieces of one line seen in one scan (split by an occlusion or a doorway).

    Two observations are pieces of one line when their (α, r) difference is inside the χ²₂
    gate under R_i + R_j and their segments are within ``gap`` (m) of each other along it, the
    rule that makes them one landmark. Left apart, only one piece could be paired with the
    landmark, and the one kept would be the nearer to the prediction: a selection that makes
    the filter overconfident. The pieces' points are disjoint, so their noises are independent
    and the fusion is the information-weighted mean z = z_i + R_i (R_i + R_j)⁻¹ (z_j − z_i),
    R = R_i − R_i (R_i + R_j)⁻¹ R_i; the segment spans both pieces.

    Parameters
    ----------
    z : (k, 2) ndarray
        [α rad, r m] in the laser frame.
    R : (k, 2, 2) ndarray
        Their covariances.
    endpoints : (k, 2, 2) ndarray
        Segment ends (m) in the laser frame.
    n_points : (k,) ndarray
        Supporting points.
    gate : float
        χ²₂ threshold.
    gap : float
        Largest gap (m) between the pieces.

    Returns
    -------
    tuple
        (z, R, endpoints, n_points) of the fused observations and, for each, the input
        indices it stands for.

    """
    k = z.shape[0]
    groups = [[i] for i in range(k)]
    if k < 2:
        return z, R, endpoints, n_points, groups
    alive = np.ones(k, dtype=bool)
    idx = np.arange(k)
    copied = False
    slack = gate * (1.0 + 1e-9)
    while True:
        # Necessary for the χ² gate (d² ≥ d_α² / S_αα and d² ≥ d_r² / S_rr for a positive
        # definite S, with a relative slack for the rounding): checked first, they usually
        # leave no pair and the geometry is not needed. A scan has a handful of lines: plain
        # floats cost less here than numpy's per-call overhead (and give numpy's results, bit
        # for bit).
        z_a, z_r = z[idx, 0].tolist(), z[idx, 1].tolist()
        r_aa, r_rr = R[idx, 0, 0].tolist(), R[idx, 1, 1].tolist()
        ends = None
        best, best_d2 = None, math.inf
        for u, (a_u, r_u, s_a, s_r) in enumerate(zip(z_a, z_r, r_aa, r_rr)):
            for v, (a_v, r_v, t_a, t_r) in enumerate(zip(z_a, z_r, r_aa, r_rr)):
                d_r = r_u - r_v
                if v == u or d_r * d_r > slack * (s_r + t_r):
                    continue
                d_a = wrap_angle(a_u - a_v)
                if d_a * d_a > slack * (s_a + t_a) or abs(d_a) >= 0.5 * math.pi:
                    continue
                # The geometry: piece v's ends along line u's direction, against the span of
                # u's own ends.
                if ends is None:
                    ends = endpoints[idx].reshape(-1, 4).tolist()
                    covs = R[idx].reshape(-1, 4).tolist()
                dx, dy = -math.sin(a_u), math.cos(a_u)
                e = ends[u]
                tu0, tu1 = e[0] * dx + e[1] * dy, e[2] * dx + e[3] * dy
                e = ends[v]
                tv0, tv1 = e[0] * dx + e[1] * dy, e[2] * dx + e[3] * dy
                if max(min(tv0, tv1) - max(tu0, tu1), min(tu0, tu1) - max(tv0, tv1)) > gap:
                    continue
                # The χ² test under R_u + R_v; the closest pair is fused (the first in row
                # order on a tie).
                c_u, c_v = covs[u], covs[v]
                d2 = mahalanobis_2x2_float(c_u[0] + c_v[0], c_u[1] + c_v[1], c_u[2] + c_v[2],
                                           c_u[3] + c_v[3], d_a, d_r)
                if d2 <= gate and d2 < best_d2:
                    best, best_d2 = (u, v), d2
        if best is None:
            break
        if not copied:
            # The inputs are left as they were: the fusions write into copies.
            z, R, endpoints, n_points = z.copy(), R.copy(), endpoints.copy(), n_points.copy()
            copied = True
        i, j = int(idx[best[0]]), int(idx[best[1]])
        gain = np.linalg.solve(R[i] + R[j], R[i]).T                  # R_i (R_i + R_j)⁻¹
        dz = np.array([wrap_angle(z[j, 0] - z[i, 0]), z[j, 1] - z[i, 1]])
        z_new = z[i] + gain @ dz
        R_new = R[i] - gain @ R[i]
        R[i] = 0.5 * (R_new + R_new.T)
        z[i] = [wrap_angle(z_new[0]), z_new[1]]
        if z[i, 1] < 0.0:
            z[i] = [wrap_angle(z[i, 0] + np.pi), -z[i, 1]]
            R[i, 0, 1] *= -1.0
            R[i, 1, 0] *= -1.0
        # The fused segment: the extreme ends of both pieces, projected onto the fused line.
        normal = np.array([math.cos(z[i, 0]), math.sin(z[i, 0])])
        tangent = np.array([-normal[1], normal[0]])
        ends = np.concatenate([endpoints[i], endpoints[j]]) @ tangent
        endpoints[i] = [normal * z[i, 1] + tangent * ends.min(),
                        normal * z[i, 1] + tangent * ends.max()]
        n_points[i] = n_points[i] + n_points[j]
        groups[i] = groups[i] + groups[j]
        alive[j] = False
        idx = np.flatnonzero(alive)
    if not copied:
        return z, R, endpoints, n_points, groups
    keep = np.flatnonzero(alive)
    return z[keep], R[keep], endpoints[keep], n_points[keep], [groups[i] for i in keep]


def _subtract_product(P: np.ndarray, At: np.ndarray, Bt: np.ndarray) -> None:
    """
    P ← P − Atᵀ Bt in place, P (n, n) C-contiguous, At and Bt (k, n) C-contiguous, one BLAS call.

    Pᵀ is Fortran-ordered on the same memory, so dgemm with β = 1 updates it in place:
    Pᵀ ← Pᵀ − Btᵀ At, i.e. P ← P − Atᵀ Bt. Atᵀ and Btᵀ are Fortran-ordered (n, k) views, which
    dgemm reads as they are (a C-ordered (n, k) operand would be copied, which at n = 400
    costs as much as the product).
    """
    out = blas.dgemm(-1.0, Bt.T, At.T, beta=1.0, c=P.T, trans_b=1, overwrite_c=1)
    if not np.shares_memory(out, P):
        P[...] = out.T


def _symmetrise_in_place(P: np.ndarray) -> None:
    """P ← ½(P + Pᵀ) in place (one transposed copy: faster than tiles in Python up to n ≈ 400)."""
    transposed = P.T.copy()
    P += transposed
    P *= 0.5


class EkfSlam:
    """
    Line-landmark EKF-SLAM filter.

    Parameters
    ----------
    config : EkfConfig, optional
        Filter parameters (defaults when None).
    pose : (3,) array_like, optional
        Initial robot [x m, y m, θ rad] in the map frame (zeros when None).
    pose_cov : (3, 3) array_like, optional
        Initial pose covariance (m², m·rad, rad²); zeros when None (the map frame is the start
        pose).

    """

    def __init__(self, config: EkfConfig | None = None, *, pose: Any = None,
                 pose_cov: Any = None) -> None:
        self._config = config if config is not None else EkfConfig()
        if not isinstance(self._config, EkfConfig):
            raise ValueError(f'config must be an EkfConfig, got {type(config).__name__}')
        self._mount = np.array(self._config.laser_mount)
        self._gate_candidate = chi2_threshold(self._config.candidate_gate_confidence, 2)
        # Warm the χ² quantile cache so the first scans pay no scipy start-up cost.
        for dof in range(2, 2 * max(self._config.jcbb_max_pairs, 20) + 1, 2):
            chi2_threshold(self._config.joint_confidence, dof)
        self._next_id = 0
        self._updates = 0
        self._m = 0
        self._allocate(self._config.initial_capacity)
        self._P = self._Pflat[:POSE_DIM * POSE_DIM].reshape(POSE_DIM, POSE_DIM)
        self.reset(pose=pose, pose_cov=pose_cov)

    # ----------------------------------------------------------------------------- storage

    def _allocate(self, capacity: int) -> None:
        n = POSE_DIM + 2 * capacity
        self._capacity = capacity
        self._xbuf = np.zeros(n)
        self._Pflat = np.zeros(n * n)
        self._ids = np.zeros(capacity, dtype=np.int64)
        self._ext = np.zeros((capacity, 2))
        self._lin = np.zeros((capacity, 2))

    def _resize(self, m: int) -> None:
        """
        Make room for m landmarks, keeping the leading block of x and P.

        The live P is kept C-contiguous (n × n at the start of a flat buffer) so the update can
        run as one in-place BLAS call; growing re-lays it out in the buffer, O(n²) per batch of
        new landmarks, and the buffer's landmark capacity doubles when full. Entries of new
        rows and columns are undefined until the caller writes them.
        """
        n_old = POSE_DIM + 2 * self._m
        n_new = POSE_DIM + 2 * m
        keep = min(n_old, n_new)
        if m > self._capacity:
            xbuf, P_old, ids, ext, lin = (self._xbuf, self._P, self._ids, self._ext,
                                          self._lin)
            self._allocate(max(m, 2 * self._capacity))
            self._xbuf[:keep] = xbuf[:keep]
            self._ids[:self._m] = ids[:self._m]
            self._ext[:self._m] = ext[:self._m]
            self._lin[:self._m] = lin[:self._m]
            P_new = self._Pflat[:n_new * n_new].reshape(n_new, n_new)
            P_new[:keep, :keep] = P_old[:keep, :keep]
        elif n_new != n_old:
            flat = self._Pflat
            # Move rows to the new row length in place, in the order that never overwrites a
            # row not yet moved (last row first when growing, first row first when shrinking).
            rows = range(keep - 1, 0, -1) if n_new > n_old else range(1, keep)
            for i in rows:
                flat[i * n_new:i * n_new + keep] = flat[i * n_old:i * n_old + keep]
            P_new = flat[:n_new * n_new].reshape(n_new, n_new)
        else:
            P_new = self._P
        self._m = m
        self._P = P_new

    @property
    def _n(self) -> int:
        return POSE_DIM + 2 * self._m

    def _xv(self) -> np.ndarray:
        return self._xbuf[:self._n]

    def _symmetrise(self, *, force: bool = False) -> None:
        """Re-symmetrise P: after every update while small, else every 16th (~1 ulp drift)."""
        self._updates += 1
        n = self._n
        if force or n <= 128 or self._updates % 16 == 0:
            _symmetrise_in_place(self._P)

    # ------------------------------------------------------------------------- properties

    @property
    def config(self) -> EkfConfig:
        """Return the filter parameters."""
        return self._config

    @property
    def x(self) -> np.ndarray:
        """Return the state (3 + 2m,) [x m, y m, θ rad, α_1 rad, r_1 m, ...], read-only view."""
        view = self._xv()
        view.flags.writeable = False
        return view

    @property
    def P(self) -> np.ndarray:
        """Return the state covariance (3 + 2m, 3 + 2m) in the map frame, read-only view."""
        view = self._P.view()
        view.flags.writeable = False
        return view

    @property
    def pose(self) -> np.ndarray:
        """Return a copy of the robot [x m, y m, θ rad] (3,) in the map frame."""
        return self._xbuf[:POSE_DIM].copy()

    @property
    def pose_cov(self) -> np.ndarray:
        """Return a copy of the pose covariance (3, 3) (m², m·rad, rad²)."""
        return self._P[:POSE_DIM, :POSE_DIM].copy()

    @property
    def num_landmarks(self) -> int:
        """Return the number of landmarks m in the state."""
        return self._m

    @property
    def landmark_ids(self) -> np.ndarray:
        """Return the stable ids (m,) of the landmarks, in state order; ids are never reused."""
        return self._ids[:self._m].copy()

    @property
    def landmarks(self) -> np.ndarray:
        """Return a copy of the landmark lines (m, 2) [α_w rad, r_w m] in the map frame."""
        return self._xbuf[POSE_DIM:self._n].reshape(self._m, 2).copy()

    @property
    def extents(self) -> np.ndarray:
        """Return a copy of the (m, 2) [t_min m, t_max m] along (−sin α_w, cos α_w)."""
        return self._ext[:self._m].copy()

    @property
    def first_estimates(self) -> np.ndarray:
        """
        Return the (m, 2) [α_w rad, r_w m] at which measurement Jacobians are evaluated.

        Each landmark's first estimate (its value at initialisation or map load); used when
        ``first_estimate_jacobians`` is set.
        """
        return self._lin[:self._m].copy()

    @property
    def candidates(self) -> tuple[Candidate, ...]:
        """Return the pending new-landmark candidates, oldest first."""
        return tuple(replace(c, line=c.line.copy(), cov=c.cov.copy(), extent=c.extent.copy())
                     for c in self._candidates)

    @property
    def scan_index(self) -> int:
        """Return the index the next scan will get."""
        return self._scan

    def landmark_index(self, landmark_id: int) -> int:
        """Return the state position (0..m−1) of a landmark id; ValueError if unknown."""
        hits = np.flatnonzero(self._ids[:self._m] == landmark_id)
        if hits.size == 0:
            raise ValueError(f'unknown landmark id {landmark_id!r}')
        return int(hits[0])

    def segments(self) -> np.ndarray:
        """
        Return every landmark's known segment in the map frame.

        Returns
        -------
        (m, 2, 2) ndarray
            [[x0, y0], [x1, y1]] (m): the points at t_min and t_max on each line.

        """
        lines = self._xbuf[POSE_DIM:self._n].reshape(self._m, 2)
        normal = np.column_stack([np.cos(lines[:, 0]), np.sin(lines[:, 0])])
        direction = np.column_stack([-normal[:, 1], normal[:, 0]])
        foot = normal * lines[:, 1:2]
        ext = self._ext[:self._m]
        return np.stack([foot + direction * ext[:, 0:1], foot + direction * ext[:, 1:2]],
                        axis=1)

    def endpoints(self, landmark_id: int) -> np.ndarray:
        """Return one landmark's segment (2, 2) [[x0, y0], [x1, y1]] (m) in the map frame."""
        return self.segments()[self.landmark_index(landmark_id)]

    # -------------------------------------------------------------------------- lifecycle

    def reset(self, *, pose: Any = None, pose_cov: Any = None, keep_map: bool = False) -> None:
        """
        Restart the filter at a pose.

        Parameters
        ----------
        pose : (3,) array_like, optional
            Robot [x m, y m, θ rad] in the map frame (zeros when None).
        pose_cov : (3, 3) array_like, optional
            Pose covariance (zeros when None).
        keep_map : bool
            Keep the landmarks and their covariance (e.g. to relocalise); the robot/landmark
            correlation is cleared. Otherwise the map is emptied. Ids are never reused.

        """
        p = POSE_DIM
        pose = np.zeros(p) if pose is None else np.array(pose, dtype=float).reshape(-1)
        cov = np.zeros((p, p)) if pose_cov is None else np.array(pose_cov, dtype=float)
        if pose.shape != (p,):
            raise ValueError(f'pose must have 3 entries, got shape {pose.shape}')
        if cov.shape != (p, p):
            raise ValueError(f'pose_cov must be 3 x 3, got shape {cov.shape}')
        _finite_or_raise('pose', pose)
        _finite_or_raise('pose_cov', cov)
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12) or \
                np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() < -1e-12:
            raise ValueError(f'pose_cov must be symmetric positive semi-definite, '
                             f'got {cov.tolist()!r}')
        if not keep_map:
            self._resize(0)
        self._xbuf[:p] = [pose[0], pose[1], wrap_angle(pose[2])]
        self._P[:p, :] = 0.0
        self._P[:, :p] = 0.0
        self._P[:p, :p] = 0.5 * (cov + cov.T)
        self._candidates: list[Candidate] = []
        self._scan = 0
        self._fej_offset = np.zeros(2)

    # ------------------------------------------------------------------------- prediction

    def predict(self, ds_l: float, ds_r: float) -> None:
        """
        Propagate the pose with wheel travel (seed §1), O(n).

        Parameters
        ----------
        ds_l, ds_r : float
            Left and right wheel travel (m) since the last prediction.

        """
        for name, value in (('ds_l', ds_l), ('ds_r', ds_r)):
            try:
                v = float(value)
            except (TypeError, ValueError) as err:
                raise ValueError(f'{name} must be a finite number (m), got {value!r}') from err
            if not math.isfinite(v):
                raise ValueError(f'{name} must be a finite number (m), got {value!r}')
        self.predict_travels([(float(ds_l), float(ds_r))])

    def predict_travels(self, travels: Any) -> None:
        """
        Propagate the pose through consecutive wheel travels, as many :meth:`predict` calls.

        The steps are composed (:func:`~ekf_slam_ros.core.motion.compose_motion`), so the
        robot/landmark block of P, O(n), is updated once whatever the number of steps.

        Parameters
        ----------
        travels : (k, 2) array_like
            [Δs_l, Δs_r] (m) of each step, in order.

        Raises
        ------
        ValueError
            If travels is not (k, 2) or holds a value that is not finite.

        """
        try:
            steps = np.asarray(travels, dtype=float)
        except (TypeError, ValueError) as err:
            raise ValueError(f'travels must be numbers (m), got {travels!r}') from err
        if steps.ndim != 2 or steps.shape[1] != 2:
            raise ValueError(f'travels must have shape (k, 2), got {steps.shape}')
        if not steps.shape[0]:
            return
        if not np.isfinite(steps).all():
            row = int(np.flatnonzero(~np.isfinite(steps).all(axis=1))[0])
            raise ValueError(f'travels[{row}] must be finite (m), got {steps[row].tolist()!r}')
        cfg = self._config
        # FEJ (Huang, Mourikis, Roumeliotis 2010): Φ's position/heading column from the
        # propagated estimates, p̂(k+1|k) − p̂(k|k−1) rotated by 90°, i.e. the textbook column
        # plus the last update's position correction (in the first step).
        correction = (float(self._fej_offset[0]), float(self._fej_offset[1])) \
            if cfg.first_estimate_jacobians else (0.0, 0.0)
        self._fej_offset[:] = 0.0
        pose, F, Q = compose_motion(self._xbuf[:POSE_DIM], steps, cfg.wheel_separation,
                                    cfg.motion_noise_k, first_correction=correction)
        self._xbuf[:POSE_DIM] = pose
        propagate_composed(self._P, F, Q)

    # ----------------------------------------------------------------------------- update

    def update(self, lines: Any) -> UpdateReport:
        """
        Associate one scan's lines, update the state and manage candidates (seed §3–5).

        Parameters
        ----------
        lines : Lines
            Observed lines in the laser frame (alpha (k,) rad, r (k,) m, cov (k, 2, 2),
            endpoints (k, 2, 2) m, n_points (k,)).

        Returns
        -------
        UpdateReport
            What was matched, added, dropped and the joint NIS.

        """
        z, R, endpoints, n_points = _validate_lines(lines)
        cfg = self._config
        if cfg.first_estimate_jacobians and (self._fej_offset[0] or self._fej_offset[1]):
            # No prediction since the last correction (the robot stands still): FEJ's
            # Jacobians are those of a zero-motion step from the propagated estimate. Without
            # it this update's H is taken at the corrected pose, and each scan seen standing
            # gains heading information the map cannot give (the unobservable rotation).
            self.predict_travels(_ZERO_TRAVEL)
        z, R, endpoints, n_points, groups = _merge_collinear(
            z, R, endpoints, n_points, gate=chi2_threshold(cfg.gate_confidence, 2),
            gap=cfg.extent_gap)
        if cfg.line_noise_alpha > 0.0 or cfg.line_noise_r > 0.0:
            # A line fit's covariance shrinks with its point count, but a wall's bends, the
            # clutter along it and the fit's bias repeat scan after scan: without this floor
            # the filter counts the same error again at every scan and grows overconfident.
            R = R.copy()
            R[:, 0, 0] += cfg.line_noise_alpha ** 2
            R[:, 1, 1] += cfg.line_noise_r ** 2
        if cfg.line_roughness > 0.0:
            R = R + roughness_covariance(z[:, 0], endpoints, cfg.line_roughness)
        assoc = self._associate(z, R, endpoints)
        recovered = False
        # The retry can only be kept with two more matches: it needs two unmatched lines.
        if (cfg.recovery_xy_std > 0.0 or cfg.recovery_theta_std > 0.0) and self._m \
                and (assoc.near.size or assoc.unmatched.size) \
                and z.shape[0] - assoc.matches.shape[0] >= 2:
            assoc, recovered = self._recover(assoc, z, R, endpoints)
        matches = assoc.matches
        mapping = cfg.mode == 'mapping'
        nis = 0.0
        innovations: list[tuple[int, float, float]] = []
        if matches.shape[0]:
            nis, normalised = self._kalman_update(
                matches, assoc.matched_v, assoc.matched_R, assoc.H_pose, assoc.H_landmark,
                schmidt=not mapping, gain=assoc.gain)
            innovations = [(j, a, r) for j, (a, r) in
                           zip(self._ids[matches[:, 1]].tolist(), normalised.tolist())]
            if mapping:
                self._grow_extents(matches[:, 1], endpoints[matches[:, 0]])
        matched = [(o, j) for i, j in zip(matches[:, 0].tolist(),
                                          self._ids[matches[:, 1]].tolist()) for o in groups[i]]
        merged: list[tuple[int, int]] = []
        if mapping:
            touched = matches[:, 1].tolist()
            if self._scan % FULL_DUPLICATE_CHECK_PERIOD == FULL_DUPLICATE_CHECK_PERIOD - 1:
                # Now and then every landmark: two walls a later loop closure brought together
                # are not necessarily seen again.
                touched = list(range(self._m))
            merged = self._merge_duplicates(touched)

        counts = {'added': 0, 'confirmed': 0, 'expired': 0, 'reobserved': 0}
        new_ids: list[int] = []
        ignored: list[int] = []
        if mapping:
            eligible = []
            for i in assoc.unmatched.tolist():
                x0, y0, x1, y1 = endpoints[i].reshape(4).tolist()
                dx, dy = x1 - x0, y1 - y0
                if n_points[i] >= cfg.min_init_points and \
                        math.sqrt(dx * dx + dy * dy) >= cfg.min_init_length:
                    eligible.append(i)
                else:
                    ignored.append(i)
            new_ids = self._handle_candidates(eligible, z, R, endpoints, counts)
        report = UpdateReport(
            scan_index=self._scan, matched=matched, new_landmarks=new_ids,
            candidates_added=counts['added'], candidates_confirmed=counts['confirmed'],
            candidates_expired=counts['expired'], candidates_pending=len(self._candidates),
            candidates_reobserved=counts['reobserved'],
            dropped_ambiguous=sorted(o for i in assoc.ambiguous.tolist() for o in groups[i]),
            dropped_near=sorted(o for i in assoc.near.tolist() for o in groups[i]),
            unmatched=sorted(o for i in assoc.unmatched.tolist() for o in groups[i]),
            ignored_small=sorted(o for i in ignored for o in groups[i]),
            merged_observations=[g for g in groups if len(g) > 1],
            rejected_extent=assoc.rejected_extent, nis=float(nis), dof=assoc.dof,
            association_method=assoc.method, merged=merged, num_landmarks=self._m,
            recovered=recovered, innovations=innovations)
        self._scan += 1
        return report

    def _associate(self, z: np.ndarray, R: np.ndarray, endpoints: np.ndarray) -> Association:
        """Associate observations (k, 2) in the laser frame with the map at the current x, P."""
        cfg = self._config
        m = self._m
        return associate(self._xv(), self._P, z, R, endpoints, self._ext[:m],
                         linearisation=self._lin[:m] if cfg.first_estimate_jacobians else None,
                         mount=self._mount, gate_confidence=cfg.gate_confidence,
                         joint_confidence=cfg.joint_confidence, extent_gap=cfg.extent_gap,
                         exclusion_confidence=cfg.new_landmark_confidence,
                         jcbb_max_pairs=cfg.jcbb_max_pairs, jcbb_max_nodes=cfg.jcbb_max_nodes,
                         prepare_update=cfg.mode == 'mapping')

    def _recover(self, assoc: Association, z: np.ndarray, R: np.ndarray,
                 endpoints: np.ndarray) -> tuple[Association, bool]:
        """
        Retry association after an odometry fault; return the association to use and whether.

        The robot block of P is widened by diag(σ_xy², σ_xy², σ_θ²) and the scan associated
        again. The widened hypothesis is kept (and P keeps the added noise, as process noise of
        the fault) only if it matches at least three lines and two more than ``assoc`` (one
        more line is what a wider gate gives by chance), and the pose shift its update
        would make, δ = (P Hᵀ S⁻¹ v)_robot, has δᵀ P_rr⁻¹ δ beyond the χ²₃ gate of the
        unwidened P_rr: the ordinary covariance could not have produced it. Otherwise P is
        restored bit for bit and ``assoc`` is returned unchanged.
        """
        cfg = self._config
        p = POSE_DIM
        P = self._P
        saved = P[:p, :p].copy()
        P[:p, :p] += np.diag([cfg.recovery_xy_std ** 2, cfg.recovery_xy_std ** 2,
                              cfg.recovery_theta_std ** 2])
        try:
            alt = self._associate(z, R, endpoints)
        except (ValueError, np.linalg.LinAlgError):
            P[:p, :p] = saved
            raise
        q = alt.matches.shape[0]
        if q >= 3 and q >= assoc.matches.shape[0] + 2:
            # The update's own products give the shift; kept with the association for it.
            gain = alt.gain
            try:
                if gain is None:
                    gain = gain_parts(alt.matches, alt.matched_v, alt.matched_R, P,
                                      alt.H_pose, alt.H_landmark)
                shift = gain.PHt[:p] @ gain.weighted
                # A tiny floor keeps the test defined when the pose is still exactly known.
                d2 = float(shift @ np.linalg.solve(saved + 1e-12 * np.eye(p), shift))
            except np.linalg.LinAlgError:
                d2 = 0.0
            if d2 > chi2_threshold(cfg.gate_confidence, p):
                return replace(alt, gain=gain), True
        P[:p, :p] = saved
        return assoc, False

    def _kalman_update(self, matches: np.ndarray, v: np.ndarray, R: np.ndarray,
                       H_pose: np.ndarray, H_landmark: np.ndarray, *, schmidt: bool,
                       gain: GainParts | None = None) -> tuple[float, np.ndarray]:
        """
        Stacked EKF update on the matched pairs (seed §4).

        Returns the joint NIS and the (q, 2) normalised innovations of the q matches, each
        component of v over the square root of its diagonal entry of S = H P Hᵀ + R.

        Only the robot and matched landmark columns of H are non-zero, so P Hᵀ = P[:, idx] H_idxᵀ.
        The Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ is applied as the algebraically equal
        P − K(HP) − (HP)ᵀKᵀ + K S Kᵀ = P − (D + Dᵀ), D = K (HP − ½ S Kᵀ), valid for any gain,
        so the Schmidt gain (landmark rows of K zero) of the localization mode uses it too.
        ``gain``: the products :func:`~ekf_slam_ros.core.association.gain_parts` gives for these
        matches at the current P, when the association formed them (mapping mode only).
        """
        p = POSE_DIM
        x = self._xv()
        P = self._P
        prior_xy = x[:2].copy()
        if schmidt:
            # Schmidt–Kalman: only the robot rows of K are non-zero; the map stays fixed.
            v = v.ravel()                                       # (2q,) stacked innovation
            _, _, PHt, S = stacked_innovation(matches, R, P, H_pose, H_landmark)
            K_r, weighted = spd_gain(S, PHt[:p], v)              # (3, 2q), S⁻¹ v
            nis = float(v @ weighted)
            normalised = v / np.sqrt(np.diagonal(S))
            x[:p] += K_r @ v
            C = PHt.copy()
            C[:p] -= 0.5 * (K_r @ S)
            D_r = K_r @ C.T                                      # (3, n)
            P[:p, :] -= D_r
            P[:, :p] -= D_r.T
        else:
            if gain is None:
                gain = gain_parts(matches, v, R, P, H_pose, H_landmark)
            K = gain.K                                           # (n, 2q)
            nis = gain.nis
            normalised = v.ravel() / np.sqrt(np.diagonal(gain.S))
            x += K @ v.ravel()
            # Kᵀ and Cᵀ = H P − ½ S Kᵀ as C-contiguous (2q, n) rows.
            Kt = K.T
            Ct = gain.PHt.T - 0.5 * (gain.S @ Kt)
            # Joseph form, P ← P − (K Cᵀ + C Kᵀ), as one rank-4q product: [K C] [C K]ᵀ. The
            # shorter P − K S Kᵀ is equal only for the exact optimal gain; this form stays
            # right (and symmetric PSD to first order) for a gain with rounding error in it.
            _subtract_product(P, np.concatenate([Kt, Ct]), np.concatenate([Ct, Kt]))
        if schmidt:
            # Only the robot rows and columns changed.
            P[:p, :p] = 0.5 * (P[:p, :p] + P[:p, :p].T)
        else:
            self._symmetrise()
        x[2] = wrap_angle(x[2])
        self._fej_offset += x[:2] - prior_xy
        if self._m:
            x[p::2] = wrap_angle(x[p::2])
            self._normalise_landmarks()
        return nis, normalised.reshape(-1, 2)

    def _normalise_landmarks(self) -> None:
        """Keep r_w ≥ 0: (α, r) → (α + π, −r), negating r's rows/columns of P and the extent."""
        neg = np.flatnonzero(self._xv()[POSE_DIM + 1::2] < 0.0)
        if neg.size:
            self._flip_landmarks(neg)

    def _flip_landmarks(self, neg: np.ndarray) -> None:
        """Write the landmarks ``neg`` (state indices) as (α + π, −r): the same lines."""
        p = POSE_DIM
        x = self._xv()
        P = self._P
        r_idx = p + 2 * neg + 1
        x[r_idx - 1] = wrap_angle(x[r_idx - 1] + np.pi)
        x[r_idx] = -x[r_idx]
        P[r_idx, :] *= -1.0
        P[:, r_idx] *= -1.0
        self._ext[neg] = -self._ext[neg][:, ::-1]
        self._lin[neg] = np.column_stack([wrap_angle(self._lin[neg, 0] + np.pi),
                                          -self._lin[neg, 1]])

    def _grow_extents(self, lm: np.ndarray, endpoints: np.ndarray) -> None:
        """Extend the matched landmarks' extents with the observed segments (map frame)."""
        p = POSE_DIM
        # A few matches a scan: plain floats cost less than numpy's per-call overhead.
        xs, ys, _, _, heading = laser_pose(self._xbuf[:p], self._mount)
        c, s = math.cos(heading), math.sin(heading)
        ext = self._ext
        for j, (x0, y0, x1, y1), alpha in zip(lm.tolist(), endpoints.reshape(-1, 4).tolist(),
                                              self._xbuf[p + 2 * lm].tolist()):
            # The segment's ends in the map frame, along the line's direction.
            dx, dy = -math.sin(alpha), math.cos(alpha)
            t0 = (x0 * c - y0 * s + xs) * dx + (x0 * s + y0 * c + ys) * dy
            t1 = (x1 * c - y1 * s + xs) * dx + (x1 * s + y1 * c + ys) * dy
            lo, hi = ext[j].tolist()
            ext[j] = (min(lo, t0, t1), max(hi, t0, t1))

    def _merge_duplicates(self, touched: list[int]) -> list[tuple[int, int]]:
        """
        Fuse landmarks that turned out to be one line; returns (kept id, removed id) pairs.

        ``touched``: the state indices (0..m−1) of the landmarks to compare with all others.
        Two landmarks are one line when their difference m_a − m_b is inside the χ²₂ gate
        (with the full covariance, cross terms included) and their extents overlap or lie
        within ``extent_gap``. That happens when two parts of a wall were first seen apart
        and grew together. The fusion is the exact constraint m_a − m_b = 0 applied as a
        noise-free measurement (Joseph form as in :meth:`_kalman_update`), after which b is a
        copy of a and is marginalised out; the extent spans both segments, projected onto the fused
        line (each extent is a coordinate along its own line). Pairs within the
        physical duplicate bounds (``duplicate_alpha``, ``duplicate_r``, ``duplicate_overlap``)
        are fused beyond the χ² gate, up to ``duplicate_max_sigma`` standard deviations.
        """
        merged: list[tuple[int, int]] = []
        cfg = self._config
        gate = chi2_threshold(cfg.gate_confidence, 2)
        physical_max = cfg.duplicate_max_sigma ** 2 if cfg.duplicate_max_sigma > 0.0 \
            else math.inf
        p = POSE_DIM
        pending = set(touched)
        while pending and self._m >= 2:
            m = self._m
            ids = self._ids[:m]
            rows = np.array(sorted(pending), dtype=np.intp)
            lines = self._xbuf[p:p + 2 * m].reshape(m, 2)
            ext = self._ext[:m]
            sd = np.sqrt(np.maximum(np.diagonal(self._P)[p:p + 2 * m], 0.0)).reshape(m, 2)
            candidates = self._duplicate_candidates(rows, lines, sd, ext)
            if candidates is None:
                break
            pair_a, pair_b, d_alpha, d_r, physical, flipped = candidates
            # The few pairs left, one by one in plain floats: d² under S = P_aa + P_bb − P_ab
            # − P_ba (a singular S, det 0, gives no distance and no fusion), with b's r rows
            # and columns negated when b is compared in its other form. The first pair that
            # fuses ends the pass: the indices change, and the screen runs again.
            P = self._P
            fused = False
            for a, b, d_alpha, d_r, physical, flip in zip(pair_a, pair_b, d_alpha, d_r,
                                                          physical, flipped):
                ia, ib = p + 2 * a, p + 2 * b
                (p00, p01), (p10, p11) = P[ia:ia + 2, ia:ia + 2].tolist()
                (q00, q01), (q10, q11) = P[ib:ib + 2, ib:ib + 2].tolist()
                (c00, c01), (c10, c11) = P[ia:ia + 2, ib:ib + 2].tolist()
                (e00, e01), (e10, e11) = P[ib:ib + 2, ia:ia + 2].tolist()
                if flip:
                    q01, q10, c01, c11, e10, e11 = -q01, -q10, -c01, -c11, -e10, -e11
                d2 = mahalanobis_2x2_float(p00 + q00 - c00 - e00, p01 + q01 - c01 - e01,
                                           p10 + q10 - c10 - e10, p11 + q11 - c11 - e11,
                                           d_alpha, d_r)
                if not (math.isfinite(d2) and (d2 <= gate or (physical and d2 <= physical_max))):
                    continue
                keep, drop = (a, b) if ids[a] < ids[b] else (b, a)
                keep_id, drop_id = int(ids[keep]), int(ids[drop])
                if flip:
                    # The one to drop in the kept one's form (r < 0 until it is removed).
                    self._flip_landmarks(np.array([drop]))
                if not self._fuse(keep, drop):
                    if flip:
                        self._normalise_landmarks()
                    continue
                merged.append((keep_id, drop_id))
                # Landmark ``drop`` is gone and the ones after it moved up by one; the kept
                # landmark moved and grew: compare it with the others again.
                pending = {i - (i > drop) for i in pending if i != drop}
                pending.add(keep - (keep > drop))
                fused = True
                break
            if not fused:
                break
        return merged

    def _duplicate_candidates(self, rows: np.ndarray, lines: np.ndarray, sd: np.ndarray,
                              ext: np.ndarray
                              ) -> tuple[list, list, list, list, list, list] | None:
        """
        Pairs (a in ``rows``, b) that pass the duplicate test's cheap exact tests, in row order.

        Returns lists (a, b, Δα rad, Δr m, within the physical bounds, b compared in its
        (α + π, −r) form) or None when none pass.
        ``lines`` (m, 2), ``sd`` (m, 2) the standard deviations of α and r, ``ext`` (m, 2).
        """
        cfg = self._config
        gate = chi2_threshold(cfg.gate_confidence, 2)
        gap = cfg.extent_gap
        physical_test = cfg.duplicate_alpha > 0.0 and cfg.duplicate_r > 0.0
        m = lines.shape[0]
        full = rows.size == m
        # The whole map (the periodic check) in blocks of rows, each pair once (b > a): (b, a)
        # passes every test (a, b) passes, so the first pair in row order is the same. A
        # block's grids stay in the CPU caches, where a whole-map grid at 1000 landmarks
        # would not.
        step = _DUPLICATE_BLOCK if full else max(rows.size, 1)
        found = ([], [], [], [], [], [])
        for start in range(0, rows.size, step):
            block = rows[start:start + step]
            first = int(block[0]) if full else 0           # full: block[i] == start + i
            # Cheap vectorised screen on the angle alone, |Δα| within the gate of
            # var(d_α) ≤ (σ_a + σ_b)² (a bound for any correlation) or within
            # duplicate_alpha, with a relative slack for the rounding: it leaves few pairs,
            # on which the tests below are made exactly.
            d_alpha = np.abs(lines[None, first:, 0] - lines[block, None, 0])     # (w, m)
            np.minimum(d_alpha, _TWO_PI - d_alpha, out=d_alpha)                # |wrapped|
            # Of the nearer forms: a line near the map origin may be stored as (α, r) in one
            # landmark and (α + π, r') in the other (r and r' ≥ 0 on either side of it).
            np.minimum(d_alpha, np.pi - d_alpha, out=d_alpha)
            limit = sd[None, first:, 0] + sd[block, None, 0]
            limit *= limit
            limit *= gate * (1.0 + 1e-9)
            near = d_alpha * d_alpha <= limit
            if physical_test:
                near |= d_alpha <= cfg.duplicate_alpha * (1.0 + 1e-9)
            if full:
                near = np.triu(near, 1)
            else:
                near[np.arange(block.size), block] = False
            pair_i, pair_b = np.nonzero(near)
            if pair_i.size == 0:
                continue
            pair_a = block[pair_i]
            pair_b += first
            # Each pair in b's nearer form: a line near the map origin may be stored as (α, r)
            # and (α + π, r'), and b's extent then runs the other way along the line.
            d_alpha = wrap_angle(lines[pair_b, 0] - lines[pair_a, 0])
            d_r = lines[pair_b, 1] - lines[pair_a, 1]
            ext_b = ext[pair_b]
            flipped = np.abs(d_alpha) > 0.5 * np.pi
            if flipped.any():
                d_alpha[flipped] = wrap_angle(d_alpha[flipped] - np.pi)
                d_r[flipped] = -lines[pair_b[flipped], 1] - lines[pair_a[flipped], 1]
                ext_b = ext_b.copy()
                ext_b[flipped] = -ext_b[flipped][:, ::-1]
            # The extents within the gap, then the tests the screen approximated.
            ext_a = ext[pair_a]
            near = (ext_b[:, 1] >= ext_a[:, 0] - gap) & (ext_b[:, 0] <= ext_a[:, 1] + gap)
            bound = (sd[pair_b] + sd[pair_a]) ** 2 * gate
            inside = near & (d_alpha ** 2 <= bound[:, 0]) & (d_r ** 2 <= bound[:, 1])
            if physical_test:
                overlap = (np.minimum(ext_a[:, 1], ext_b[:, 1])
                           - np.maximum(ext_a[:, 0], ext_b[:, 0]))
                physical = (near & (np.abs(d_alpha) <= cfg.duplicate_alpha)
                            & (np.abs(d_r) <= cfg.duplicate_r)
                            & (overlap >= cfg.duplicate_overlap))
                inside |= physical
            else:
                physical = np.zeros_like(inside)
            keep = inside.nonzero()[0]
            for out, values in zip(found, (pair_a, pair_b, d_alpha, d_r, physical, flipped)):
                out.extend(values[keep].tolist())
        return found if found[0] else None

    def _fuse(self, keep: int, drop: int) -> bool:
        """
        Apply m_keep − m_drop = 0 exactly, then remove landmark ``drop`` (state indices).

        Returns False, changing nothing, when the constraint's covariance is singular.
        """
        p = POSE_DIM
        x = self._xv()
        P = self._P
        ra = np.arange(p + 2 * keep, p + 2 * keep + 2)
        rb = np.arange(p + 2 * drop, p + 2 * drop + 2)
        v = x[rb] - x[ra]
        v[0] = wrap_angle(v[0])
        HP = P[ra] - P[rb]                               # H = [.. I(keep) .. −I(drop)], (2, n)
        S = HP[:, ra] - HP[:, rb]
        S = 0.5 * (S + S.T)
        try:
            K, _ = spd_gain(S, HP.T, v)
        except np.linalg.LinAlgError:
            return False
        # Both segments in the map frame, each from its own line: an extent is a coordinate
        # along its own line (from the foot of the normal through the origin), so the two
        # cannot be compared as numbers when the lines differ in angle (by r·Δα).
        both = self.segments()[[keep, drop]].reshape(4, 2)
        prior_xy = x[:2].copy()
        x += K @ v
        # The fusion moves the pose too; the next prediction's FEJ Jacobian needs it.
        self._fej_offset += x[:2] - prior_xy
        Kt = K.T
        Ct = HP - 0.5 * (S @ Kt)
        _subtract_product(P, np.concatenate([Kt, Ct]), np.concatenate([Ct, Kt]))
        self._symmetrise(force=True)
        x[2] = wrap_angle(x[2])
        x[p::2] = wrap_angle(x[p::2])
        # The fused extent: both segments projected onto the fused line.
        self._ext[keep] = _segment_extent(x[p + 2 * keep:p + 2 * keep + 2], both)
        self._remove_landmark(drop)
        self._normalise_landmarks()
        return True

    def _remove_landmark(self, j: int) -> None:
        """Marginalise landmark j (state index) out of x and P, O(n²)."""
        p = POSE_DIM
        n = self._n
        keep = np.r_[0:p + 2 * j, p + 2 * j + 2:n]
        x_new = self._xbuf[keep].copy()
        P_new = self._P[np.ix_(keep, keep)]
        m = self._m - 1
        self._ids[j:m] = self._ids[j + 1:m + 1].copy()
        self._ext[j:m] = self._ext[j + 1:m + 1].copy()
        self._lin[j:m] = self._lin[j + 1:m + 1].copy()
        self._m = m
        n_new = n - 2
        self._xbuf[:n_new] = x_new
        self._P = self._Pflat[:n_new * n_new].reshape(n_new, n_new)
        self._P[...] = P_new

    # ------------------------------------------------------------------------- candidates

    def _world_line(self, z: np.ndarray, R: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Map-frame line of an observation, its covariance and Jacobians (seed §5)."""
        p = POSE_DIM
        line, J_pose, J_z = line_to_map(self._xbuf[:p], z, self._mount)
        cov = J_z @ R @ J_z.T + J_pose @ self._P[:p, :p] @ J_pose.T
        return line, 0.5 * (cov + cov.T), J_pose, J_z

    def _handle_candidates(self, eligible: list[int], z: np.ndarray, R: np.ndarray,
                           endpoints: np.ndarray, counts: dict[str, int]) -> list[int]:
        """Match unmatched lines to candidates, start, confirm and expire candidates."""
        cfg = self._config
        scan = self._scan
        batch: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        old = self._candidates
        seg = segments_to_map(self._xbuf[:POSE_DIM], endpoints, self._mount) if eligible \
            else endpoints
        worlds = {i: self._world_line(z[i], R[i]) for i in eligible}
        spans = {i: _segment_extent(worlds[i][0], seg[i]) for i in eligible}
        # All compatible (observation, candidate) pairs, then greedily by increasing d².
        options = []
        if eligible and old:
            obs_line = np.array([worlds[i][0] for i in eligible])          # (u, 2)
            obs_cov = np.array([worlds[i][1] for i in eligible])           # (u, 2, 2)
            cand_line = np.array([c.line for c in old])                     # (c, 2)
            cand_cov = np.array([c.cov for c in old])
            alive = np.array([scan - c.first_scan <= cfg.candidate_max_age for c in old])
            # Compare with the nearer of the candidate's forms (α, r) and (α + π, −r); the
            # second has its α/r covariance negated.
            d_a = wrap_angle(obs_line[:, None, 0] - cand_line[None, :, 0])
            d_a_flip = wrap_angle(d_a - np.pi)
            flip = np.abs(d_a_flip) < np.abs(d_a)
            d = np.stack([np.where(flip, d_a_flip, d_a),
                          obs_line[:, None, 1] - np.where(flip, -1.0, 1.0)
                          * cand_line[None, :, 1]], axis=-1)
            S = obs_cov[:, None] + cand_cov[None]
            S[..., 0, 1] = obs_cov[:, None, 0, 1] + np.where(flip, -1.0, 1.0) * cand_cov[
                None, :, 0, 1]
            S[..., 1, 0] = S[..., 0, 1]
            d2 = np.einsum('uck,uck->uc', d, np.linalg.solve(S, d[..., None])[..., 0])
            for u, c in zip(*np.nonzero(alive[None, :] & (d2 <= self._gate_candidate))):
                i = eligible[u]
                ext = -old[c].extent[::-1] if flip[u, c] else old[c].extent
                t = spans[i]
                if t[1] < ext[0] - cfg.extent_gap or t[0] > ext[1] + cfg.extent_gap:
                    continue
                options.append((float(d2[u, c]), i, int(c), ext))
        options.sort(key=lambda o: (o[0], o[1], o[2]))
        taken_obs: set[int] = set()
        taken_cand: set[int] = set()
        keep = list(old)
        confirmed: set[int] = set()
        for _, i, c, ext in options:
            if i in taken_obs or c in taken_cand:
                continue
            taken_obs.add(i)
            taken_cand.add(c)
            counts['reobserved'] += 1
            line, cov = worlds[i][0], worlds[i][1]
            t = spans[i]
            extent = np.array([min(ext[0], t[0]), max(ext[1], t[1])])
            count = old[c].count + 1
            if count >= cfg.candidate_confirmations:
                batch.append((z[i], R[i], extent))
                confirmed.add(c)
                counts['confirmed'] += 1
            else:
                keep[c] = replace(old[c], line=line, cov=cov, extent=extent, last_scan=scan,
                                  count=count)
        # New lines of this scan; pieces of one line (a wall split by an occlusion) are merged
        # into the first piece rather than started twice.
        fresh: list[Candidate] = []
        fresh_obs: list[int] = []
        for i in eligible:
            if i in taken_obs:
                continue
            line, cov = worlds[i][0], worlds[i][1]
            extent = spans[i]
            same = self._same_line(line, cov, extent, [worlds[f][0] for f in fresh_obs],
                                   [worlds[f][1] for f in fresh_obs],
                                   [spans[f] for f in fresh_obs])
            if same is not None:
                f = fresh_obs[same]
                ext = spans[f]
                spans[f] = np.array([min(ext[0], extent[0]), max(ext[1], extent[1])])
                if cfg.candidate_confirmations > 1:
                    fresh[same] = replace(fresh[same], extent=spans[f])
                else:
                    # Without candidates the batch holds exactly this scan's new lines.
                    batch[same] = (z[f], R[f], spans[f])
                continue
            fresh_obs.append(i)
            if cfg.candidate_confirmations <= 1:
                batch.append((z[i], R[i], extent))
                fresh.append(Candidate(line=line, cov=cov, extent=extent, first_scan=scan,
                                       last_scan=scan, count=1))
            else:
                fresh.append(Candidate(line=line, cov=cov, extent=extent, first_scan=scan,
                                       last_scan=scan, count=1))
                counts['added'] += 1
        if cfg.candidate_confirmations <= 1:
            fresh = []
        survivors = []
        for c, cand in enumerate(keep):
            if c in confirmed:
                continue
            # Expire once it can no longer be confirmed by the next scan.
            if scan + 1 - cand.first_scan > cfg.candidate_max_age:
                counts['expired'] += 1
                continue
            survivors.append(cand)
        self._candidates = survivors + fresh
        return self._add_landmarks(batch)

    def _same_line(self, line: np.ndarray, cov: np.ndarray, extent: np.ndarray,
                   lines: list[np.ndarray], covs: list[np.ndarray],
                   extents: list[np.ndarray]) -> int | None:
        """Index of the first map-frame line compatible with ``line`` (χ² and extent), or None."""
        gap = self._config.extent_gap
        for f, (other, other_cov, other_ext) in enumerate(zip(lines, covs, extents)):
            d = np.array([wrap_angle(line[0] - other[0]), line[1] - other[1]])
            if abs(d[0]) > 0.5 * np.pi:
                continue      # opposite normals: only the same line when r ≈ 0, not merged
            if float(d @ np.linalg.solve(cov + other_cov, d)) > self._gate_candidate:
                continue
            if extent[1] < other_ext[0] - gap or extent[0] > other_ext[1] + gap:
                continue
            return f
        return None

    def _add_landmarks(self, batch: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
                       ) -> list[int]:
        """
        Append landmarks initialised from observations (seed §5); returns their ids.

        Each is initialised in turn (so later ones are correlated with earlier ones through the
        pose): m_w = line_to_map(pose, z), P_mm = J_z R J_zᵀ + J_pose P_rr J_poseᵀ and the
        cross-covariance with the whole state P_m,x = J_pose P[0:3, :].

        Parameters
        ----------
        batch : list of (z (2,), R (2, 2), extent (2,))
            Observation [α rad, r m] in the laser frame, its covariance and the extent
            [t_min m, t_max m] of the new line.

        """
        if not batch:
            return []
        p = POSE_DIM
        m0 = self._m
        self._resize(m0 + len(batch))
        P = self._P
        pose = self._xbuf[:p]
        # FEJ: the pose Jacobian as at the propagated estimate, the pose the next prediction's
        # Jacobian starts from, x̂(k|k) minus this scan's correction o. Only ∂r_w/∂θ depends on
        # the position: at the corrected pose it would give the new line a share of the
        # rotation about the map origin that the rest of the state does not have.
        fej_x, fej_y = (self._fej_offset.tolist() if self._config.first_estimate_jacobians
                        else (0.0, 0.0))
        ids = []
        for b, (z, R, extent) in enumerate(batch):
            n = p + 2 * (m0 + b)
            line, J_pose, J_z = line_to_map(pose, z, self._mount)
            if fej_x or fej_y:
                J_pose[1, 2] += fej_x * math.sin(line[0]) - fej_y * math.cos(line[0])
            P_mx = J_pose @ P[:p, :n]                             # (2, n)
            P_mm = J_z @ R @ J_z.T + J_pose @ P[:p, :p] @ J_pose.T
            self._xbuf[n:n + 2] = line
            P[n:n + 2, :n] = P_mx
            P[:n, n:n + 2] = P_mx.T
            P[n:n + 2, n:n + 2] = 0.5 * (P_mm + P_mm.T)
            self._ids[m0 + b] = self._next_id
            self._ext[m0 + b] = extent
            self._lin[m0 + b] = line
            ids.append(self._next_id)
            self._next_id += 1
        return ids

    # ----------------------------------------------------------------------------- maps

    def to_map_dict(self, *, full_covariance: bool = True,
                    frame: str = 'map') -> dict[str, Any]:
        """
        Return the map as plain Python types (for a YAML map file).

        Parameters
        ----------
        full_covariance : bool
            Also store the full (2m × 2m) landmark covariance block; per-landmark 2 × 2 blocks
            are always stored.
        frame : str
            Name of the map frame the landmarks are in (the node's ``map_frame``).

        Returns
        -------
        dict
            ``{'version': 1, 'frame': frame, 'next_id': int, 'landmarks': [{'id', 'alpha' rad,
            'r' m, 'extent' [t_min m, t_max m], 'cov' 2 × 2}, ...], 'covariance': 2m × 2m}``
            (``covariance`` only with ``full_covariance``), in state order.

        """
        p = POSE_DIM
        n = self._n
        lines = self._xbuf[p:n].reshape(self._m, 2)
        P_ll = self._P[p:n, p:n]
        landmarks = []
        for j in range(self._m):
            block = P_ll[2 * j:2 * j + 2, 2 * j:2 * j + 2]
            landmarks.append({'id': int(self._ids[j]), 'alpha': float(lines[j, 0]),
                              'r': float(lines[j, 1]),
                              'extent': [float(self._ext[j, 0]), float(self._ext[j, 1])],
                              'cov': block.tolist()})
        out: dict[str, Any] = {'version': MAP_VERSION, 'frame': str(frame),
                               'next_id': int(self._next_id), 'landmarks': landmarks}
        if full_covariance:
            out['covariance'] = P_ll.tolist()
        return out

    def load_map_dict(self, d: Any) -> None:
        """
        Replace the map by one from :meth:`to_map_dict`; the pose and its covariance stay.

        Everything is validated before the state changes; on any problem a ValueError says what
        is wrong and the filter is untouched. Candidates are cleared and the robot/landmark
        correlation is zero.

        Parameters
        ----------
        d : dict
            The map dictionary (see :meth:`to_map_dict`); ``covariance`` is optional.

        """
        lines, extents, ids, P_ll, next_id = _parse_map_dict(d)
        m = lines.shape[0]
        p = POSE_DIM
        P_rr = self._P[:p, :p].copy()
        self._resize(m)
        n = self._n
        self._xbuf[p:n] = lines.ravel()
        self._P[:, :] = 0.0
        self._P[:p, :p] = P_rr
        self._P[p:n, p:n] = P_ll
        self._ids[:m] = ids
        self._ext[:m] = extents
        self._lin[:m] = lines
        self._next_id = max(self._next_id, next_id, int(ids.max()) + 1 if m else 0)
        self._candidates = []


def _parse_map_dict(d: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Validate a map dictionary; return lines (m,2), extents (m,2), ids (m,), P_ll, next_id."""
    if not isinstance(d, dict):
        raise ValueError(f'map must be a dict, got {type(d).__name__}')
    if d.get('version') != MAP_VERSION:
        raise ValueError(f'map version must be {MAP_VERSION}, got {d.get("version")!r}')
    entries = d.get('landmarks')
    if not isinstance(entries, list):
        raise ValueError(f'map landmarks must be a list, got {type(entries).__name__}')
    m = len(entries)
    lines = np.zeros((m, 2))
    extents = np.zeros((m, 2))
    ids = np.zeros(m, dtype=np.int64)
    blocks = np.zeros((m, 2, 2))
    for j, e in enumerate(entries):
        where = f'map landmarks[{j}]'
        if not isinstance(e, dict):
            raise ValueError(f'{where} must be a dict, got {type(e).__name__}')
        missing = {'id', 'alpha', 'r', 'extent', 'cov'} - set(e)
        if missing:
            raise ValueError(f'{where} lacks {sorted(missing)}')
        if isinstance(e['id'], bool) or not isinstance(e['id'], Integral) or e['id'] < 0:
            raise ValueError(f'{where}.id must be an integer >= 0, got {e["id"]!r}')
        ids[j] = int(e['id'])
        for key, shape in (('alpha', ()), ('r', ()), ('extent', (2,)), ('cov', (2, 2))):
            try:
                arr = np.array(e[key], dtype=float)
            except (TypeError, ValueError) as err:
                raise ValueError(f'{where}.{key} must be numeric, got {e[key]!r}') from err
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise ValueError(f'{where}.{key} must be finite with shape {shape}, '
                                 f'got {e[key]!r}')
        lines[j] = [wrap_angle(float(e['alpha'])), float(e['r'])]
        if lines[j, 1] < 0.0:
            raise ValueError(f'{where}.r must be >= 0 m, got {e["r"]!r}')
        extents[j] = e['extent']
        if extents[j, 0] > extents[j, 1]:
            raise ValueError(f'{where}.extent must have t_min <= t_max, got {e["extent"]!r}')
        blocks[j] = e['cov']
    if np.unique(ids).shape[0] != m:
        raise ValueError(f'map landmark ids must be unique, got {ids.tolist()!r}')
    if 'covariance' in d and d['covariance'] is not None:
        try:
            P_ll = np.array(d['covariance'], dtype=float)
        except (TypeError, ValueError) as err:
            raise ValueError('map covariance must be a numeric 2m x 2m matrix') from err
        if m == 0 and P_ll.size == 0:
            # The 0 × 0 block of a map without landmarks is written as [] (to_map_dict's
            # tolist(), and so in YAML), which reads back with shape (0,).
            P_ll = P_ll.reshape(0, 0)
        if P_ll.shape != (2 * m, 2 * m) or not np.all(np.isfinite(P_ll)):
            raise ValueError(f'map covariance must be finite with shape {(2 * m, 2 * m)}, got '
                             f'shape {P_ll.shape}')
        r = np.arange(m)[:, None] * 2 + np.arange(2)
        if not np.allclose(P_ll[r[:, :, None], r[:, None, :]], blocks, rtol=1e-6, atol=1e-12):
            raise ValueError('map covariance diagonal blocks disagree with the landmark cov')
        name = 'map covariance'
    else:
        P_ll = np.zeros((2 * m, 2 * m))
        r = np.arange(m)[:, None] * 2 + np.arange(2)
        P_ll[r[:, :, None], r[:, None, :]] = blocks
        name = 'map landmark cov'
    if m:
        scale = max(float(np.abs(P_ll).max()), 1e-300)
        if not np.allclose(P_ll, P_ll.T, rtol=1e-9, atol=1e-12 * scale):
            raise ValueError(f'{name} must be symmetric')
        P_ll = 0.5 * (P_ll + P_ll.T)
        try:
            np.linalg.cholesky(P_ll + 1e-9 * scale * np.eye(2 * m))
        except np.linalg.LinAlgError as err:
            raise ValueError(f'{name} must be positive semi-definite') from err
    next_id = d.get('next_id', 0)
    if isinstance(next_id, bool) or not isinstance(next_id, Integral) or next_id < 0:
        raise ValueError(f'map next_id must be an integer >= 0, got {next_id!r}')
    return lines, extents, ids, P_ll, int(next_id)
