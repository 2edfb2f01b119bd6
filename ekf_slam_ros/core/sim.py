# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Ground-truth simulator: a 2D world of walls, a differential-drive robot, encoders, a laser.

The simulated sensors draw their noise from exactly the models the filter assumes, so a
consistent filter must pass statistical tests against the ground truth:

* wheel travel per control step: ``Δs_meas = Δs_true + N(0, k|Δs_true|)`` for each wheel
  independently (seed §1's ``Q = diag(k|Δs_l|, k|Δs_r|)``), reported as cumulative wheel
  angles (rad) like a ``sensor_msgs/JointState``;
* laser ranges: ray-cast against the wall segments plus N(0, σ_r²), with optional bearing
  jitter, missing returns (+inf), clutter (random short ranges) and a mount offset.

Frames: the world (map) frame is the frame of the wall segments; with the default
``initial_pose = (0, 0, 0)`` it coincides with the robot's start pose, which is where a SLAM
filter puts its map origin. Nothing here uses ROS; numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Iterator

from ekf_slam_ros.core.motion import wrap_angle
import numpy as np

_PARALLEL_EPS = 1e-12
"""|d × e| below which a beam counts as parallel to a wall (m)."""


def _as_segments(segments) -> np.ndarray:
    arr = np.asarray(segments, dtype=float)
    if arr.ndim != 3 or arr.shape[1:] != (2, 2) or arr.shape[0] == 0:
        raise ValueError(f'segments must have shape (k, 2, 2) with k >= 1, got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError('segments must be finite')
    lengths = np.linalg.norm(arr[:, 1] - arr[:, 0], axis=1)
    if np.any(lengths <= 0.0):
        bad = np.flatnonzero(lengths <= 0.0).tolist()
        raise ValueError(f'segments must have non-zero length, got zero-length segments {bad}')
    return arr


def segment_lines(segments: np.ndarray) -> np.ndarray:
    """
    Infinite lines of wall segments in Hessian normal form.

    Each line is the set of points p with p·(cos α, sin α) = r, normalised to r ≥ 0 and α in
    (−π, π]. A line through the origin (r = 0) keeps the normal that points to the left of the
    segment's direction.

    Parameters
    ----------
    segments : (k, 2, 2) ndarray
        Segments [[x0, y0], [x1, y1]] (m) in the world frame.

    Returns
    -------
    (k, 2) ndarray
        [α rad, r m] per segment, in the world frame.

    """
    seg = _as_segments(segments)
    e = seg[:, 1] - seg[:, 0]
    normal = np.column_stack([-e[:, 1], e[:, 0]]) / np.linalg.norm(e, axis=1)[:, None]
    r = np.einsum('ij,ij->i', normal, seg[:, 0])
    normal = np.where((r < 0.0)[:, None], -normal, normal)
    return np.column_stack([wrap_angle(np.arctan2(normal[:, 1], normal[:, 0])), np.abs(r)])


def rectangle(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """
    Return the four walls of an axis-aligned rectangle.

    Parameters
    ----------
    x0, y0, x1, y1 : float
        Opposite corners (m) in the world frame.

    Returns
    -------
    (4, 2, 2) ndarray
        Segments (m), counter-clockwise from the (x0, y0) corner.

    """
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)
    return np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)


@dataclass(frozen=True, eq=False)
class World:
    """
    A 2D world of wall segments.

    Attributes
    ----------
    segments : (k, 2, 2) ndarray
        Walls [[x0, y0], [x1, y1]] (m) in the world frame; read-only.

    """

    segments: np.ndarray

    def __post_init__(self) -> None:
        """Validate and freeze the segment array."""
        seg = _as_segments(self.segments).copy()
        seg.setflags(write=False)
        object.__setattr__(self, 'segments', seg)

    def __len__(self) -> int:
        """Return the number of wall segments."""
        return int(self.segments.shape[0])

    def lines(self) -> np.ndarray:
        """Return the (k, 2) Hessian lines [α rad, r m] of every segment (world frame)."""
        return segment_lines(self.segments)

    def unique_lines(self, *, alpha_tol: float = 1e-6, r_tol: float = 1e-6
                     ) -> tuple[np.ndarray, np.ndarray]:
        """
        Distinct infinite lines: collinear segments (e.g. both sides of a door) share one.

        Parameters
        ----------
        alpha_tol : float
            Angle tolerance (rad) under which two lines are the same.
        r_tol : float
            Distance tolerance (m) under which two lines are the same.

        Returns
        -------
        lines : (u, 2) ndarray
            [α rad, r m] of each distinct line, in order of first appearance.
        segment_line : (k,) ndarray of int
            Index into ``lines`` of each segment's line.

        """
        per_segment = self.lines()
        lines: list[np.ndarray] = []
        segment_line = np.empty(len(per_segment), dtype=int)
        for i, line in enumerate(per_segment):
            for j, known in enumerate(lines):
                if (abs(wrap_angle(line[0] - known[0])) <= alpha_tol
                        and abs(line[1] - known[1]) <= r_tol):
                    segment_line[i] = j
                    break
            else:
                segment_line[i] = len(lines)
                lines.append(line)
        return np.array(lines).reshape(-1, 2), segment_line

    def distance_to_walls(self, points: np.ndarray) -> np.ndarray:
        """Return the Euclidean distance (m) from each of (n, 2) points (m) to the nearest wall."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        a = self.segments[:, 0]
        e = self.segments[:, 1] - a
        w = pts[:, None, :] - a[None, :, :]
        u = np.clip(np.einsum('nkj,kj->nk', w, e) / np.einsum('kj,kj->k', e, e), 0.0, 1.0)
        nearest = a[None] + u[..., None] * e[None]
        return np.linalg.norm(pts[:, None, :] - nearest, axis=2).min(axis=1)


def default_world() -> World:
    """
    Build the default 12 m × 8 m test world.

    Layout in the world frame (m); the origin (the robot's default start) lies in the bottom
    corridor, so no wall line passes through it (r = 0 would make α ambiguous):

    * outer walls x ∈ [−6, 6], y ∈ [−1.5, 6.5];
    * an inner block x ∈ [−1.5, 1.5], y ∈ [1.5, 3.5]: the robot drives loops around it;
    * partitions at x = ±3 with 1.6 m door gaps at y ∈ [1.7, 3.3], separating a left and a
      right room from the loop; the two pieces of each partition are collinear;
    * a shelf in the left room on y = 1.5 (the same infinite line as the block's bottom wall)
      and one in the right room on y = 3.5 (the block's top wall), for data association tests
      where one map line is seen in several rooms.

    Returns
    -------
    World
        The world.

    """
    walls = [
        rectangle(-6.0, -1.5, 6.0, 6.5),
        rectangle(-1.5, 1.5, 1.5, 3.5),
        [[[-3.0, -1.5], [-3.0, 1.7]], [[-3.0, 3.3], [-3.0, 6.5]]],
        [[[3.0, -1.5], [3.0, 1.7]], [[3.0, 3.3], [3.0, 6.5]]],
        [[[-6.0, 1.5], [-4.5, 1.5]]],
        [[[4.5, 3.5], [6.0, 3.5]]],
    ]
    return World(np.concatenate([np.asarray(w, dtype=float) for w in walls]))


def default_waypoints() -> tuple[tuple[float, float], ...]:
    """
    Return the loop around the default world's inner block, from and back to the origin.

    Returns
    -------
    tuple of (float, float)
        Waypoints (x m, y m) in the world frame; counter-clockwise, 19 m per lap.

    """
    return ((2.25, 0.0), (2.25, 5.0), (-2.25, 5.0), (-2.25, 0.0), (0.0, 0.0))


def room_tour_waypoints() -> tuple[tuple[float, float], ...]:
    """
    Return a lap of the default world that also visits both rooms through their doors.

    Returns
    -------
    tuple of (float, float)
        Waypoints (x m, y m) in the world frame.

    """
    return ((2.25, 0.0), (2.25, 2.5), (4.5, 2.5), (5.0, 1.0), (4.0, 0.0), (3.9, 2.5),
            (2.25, 2.5), (2.25, 5.0), (-2.25, 5.0), (-2.25, 2.5), (-4.5, 2.5), (-4.5, 5.0),
            (-5.0, 3.0), (-3.9, 2.5), (-2.25, 2.5), (-2.25, 0.0), (0.0, 0.0))


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f'{name} must be a finite number > 0, got {value!r}')


def _check_non_negative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f'{name} must be a finite number >= 0, got {value!r}')


@dataclass(frozen=True)
class RobotConfig:
    """
    Differential-drive geometry and the waypoint-following controller.

    The defaults are those of a TurtleBot3 Burger.

    Attributes
    ----------
    wheel_radius : float
        Wheel radius (m), default 0.033.
    wheel_separation : float
        Distance b (m) between the wheel contact points, default 0.160.
    speed : float
        Cruise speed (m/s), default 0.2.
    min_speed_fraction : float
        Fraction of ``speed`` kept while turning towards a waypoint, in (0, 1]; default 0.3.
    max_turn_rate : float
        Turn-rate limit (rad/s), default 1.0. The controller also keeps |ω| ≤ 2v/b so no wheel
        ever turns backwards (the travel summed over many steps then carries the same noise
        as the filter's Q of the summed travel).
    heading_gain : float
        Turn rate per heading error (1/s), default 2.0.
    waypoint_tolerance : float
        Distance (m) at which a waypoint counts as reached, default 0.2.

    """

    wheel_radius: float = 0.033
    wheel_separation: float = 0.160
    speed: float = 0.2
    min_speed_fraction: float = 0.3
    max_turn_rate: float = 1.0
    heading_gain: float = 2.0
    waypoint_tolerance: float = 0.2

    def __post_init__(self) -> None:
        """Validate the values."""
        for name in ('wheel_radius', 'wheel_separation', 'speed', 'max_turn_rate',
                     'heading_gain', 'waypoint_tolerance'):
            _check_positive(name, getattr(self, name))
        if not 0.0 < self.min_speed_fraction <= 1.0:
            raise ValueError('min_speed_fraction must be in (0, 1], got '
                             f'{self.min_speed_fraction!r}')


@dataclass(frozen=True)
class EncoderConfig:
    """
    Wheel encoder noise (seed §1) and quantisation.

    Attributes
    ----------
    k : float
        Noise growth (m): the variance (m²) of a wheel's measured travel per metre it
        travelled, i.e. the filter's Q = diag(k|Δs_l|, k|Δs_r|). Default 2.5e-5 (5 mm std per
        metre per wheel, about 2.5°/m of heading drift at b = 0.16 m).
    ticks_per_rev : int
        Encoder resolution (ticks per wheel revolution); 0 (default) reports continuous angles.
        Quantisation adds error outside the filter's model.

    """

    k: float = 2.5e-5
    ticks_per_rev: int = 0

    def __post_init__(self) -> None:
        """Validate the values."""
        _check_non_negative('k', self.k)
        if int(self.ticks_per_rev) != self.ticks_per_rev or self.ticks_per_rev < 0:
            raise ValueError(f'ticks_per_rev must be an integer >= 0, got {self.ticks_per_rev!r}')


@dataclass(frozen=True)
class LaserConfig:
    """
    A planar laser scanner.

    The defaults approximate a 360° TurtleBot LDS (360 beams at 1°, 0.12–3.5 m) with a range
    noise of 1 cm; :meth:`sick` gives a 180° SICK-like scanner.

    Attributes
    ----------
    n_beams : int
        Number of beams, default 360.
    angle_min : float
        Angle (rad) of the first beam in the laser frame, default 0.
    angle_increment : float
        Angle (rad) between beams, > 0; default 2π/360.
    range_min : float
        Minimum range (m), default 0.12; closer hits report −inf (REP 117).
    range_max : float
        Maximum range (m), default 3.5; no hit within it reports +inf.
    range_std : float
        Standard deviation (m) of the additive Gaussian range noise, default 0.01.
    bearing_std : float
        Standard deviation (rad) of the true direction of a beam around its nominal angle,
        default 0.
    missing_prob : float
        Probability in [0, 1) that a beam returns nothing (+inf), default 0.
    clutter_rate : float
        Mean number (Poisson) of beams per scan replaced by a uniformly random range shorter
        than the true one, default 0.
    mount : tuple of float
        Laser pose (x m, y m, yaw rad) in the robot frame, default (0, 0, 0).

    """

    n_beams: int = 360
    angle_min: float = 0.0
    angle_increment: float = 2.0 * math.pi / 360.0
    range_min: float = 0.12
    range_max: float = 3.5
    range_std: float = 0.01
    bearing_std: float = 0.0
    missing_prob: float = 0.0
    clutter_rate: float = 0.0
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        """Validate the values."""
        if int(self.n_beams) != self.n_beams or self.n_beams < 1:
            raise ValueError(f'n_beams must be an integer >= 1, got {self.n_beams!r}')
        if not math.isfinite(self.angle_min):
            raise ValueError(f'angle_min must be finite, got {self.angle_min!r}')
        _check_positive('angle_increment', self.angle_increment)
        if self.angle_increment * (self.n_beams - 1) >= 2.0 * math.pi + 1e-9:
            raise ValueError('the beams must span less than 2π: n_beams - 1 = '
                             f'{self.n_beams - 1} times angle_increment = '
                             f'{self.angle_increment!r} rad')
        _check_positive('range_min', self.range_min)
        _check_positive('range_max', self.range_max)
        if self.range_max <= self.range_min:
            raise ValueError(f'range_max ({self.range_max!r} m) must exceed range_min '
                             f'({self.range_min!r} m)')
        _check_non_negative('range_std', self.range_std)
        _check_non_negative('bearing_std', self.bearing_std)
        _check_non_negative('clutter_rate', self.clutter_rate)
        if not 0.0 <= self.missing_prob < 1.0:
            raise ValueError(f'missing_prob must be in [0, 1), got {self.missing_prob!r}')
        mount = tuple(float(v) for v in self.mount)
        if len(mount) != 3 or not all(math.isfinite(v) for v in mount):
            raise ValueError(f'mount must be three finite numbers (x m, y m, yaw rad), '
                             f'got {self.mount!r}')
        object.__setattr__(self, 'mount', mount)

    @classmethod
    def sick(cls, **overrides) -> LaserConfig:
        """
        Return a 180° SICK LMS-like scanner: 181 beams at 1° from −90°, 0.05–8 m.

        Parameters
        ----------
        **overrides
            Any other :class:`LaserConfig` field.

        Returns
        -------
        LaserConfig
            The configuration.

        """
        values = {'n_beams': 181, 'angle_min': -0.5 * math.pi,
                  'angle_increment': math.pi / 180.0, 'range_min': 0.05, 'range_max': 8.0,
                  'range_std': 0.01}
        values.update(overrides)
        return cls(**values)

    def beam_angles(self) -> np.ndarray:
        """Return the (n_beams,) nominal beam angles (rad) in the laser frame."""
        return self.angle_min + self.angle_increment * np.arange(self.n_beams)


@dataclass(frozen=True)
class SimConfig:
    """
    One simulated run.

    Attributes
    ----------
    world : World
        The walls; default :func:`default_world`.
    waypoints : tuple of (float, float)
        Waypoints (x m, y m) in the world frame; default :func:`default_waypoints`.
    loop : bool
        Start over at the first waypoint after the last (default True); otherwise the run ends
        when the last waypoint is reached.
    initial_pose : tuple of float
        Start pose (x m, y m, θ rad) in the world frame, default (0, 0, 0).
    duration : float
        Longest run time (s), default 60.
    control_rate : float
        Controller and wheel-encoder rate (Hz), default 50.
    scan_rate : float
        Laser rate (Hz), default 5; ``control_rate / scan_rate`` must be an integer, so every
        scan is taken exactly at a control step.
    start_time : float
        Stamp (s) of the first sample, default 1 (ROS takes a zero stamp for "unset").
    robot : RobotConfig
        Robot geometry and controller.
    encoder : EncoderConfig
        Wheel encoder noise.
    laser : LaserConfig
        Laser scanner.

    """

    world: World = field(default_factory=default_world)
    waypoints: tuple[tuple[float, float], ...] = field(default_factory=default_waypoints)
    loop: bool = True
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration: float = 60.0
    control_rate: float = 50.0
    scan_rate: float = 5.0
    start_time: float = 1.0
    robot: RobotConfig = field(default_factory=RobotConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    laser: LaserConfig = field(default_factory=LaserConfig)

    def __post_init__(self) -> None:
        """Validate the values."""
        waypoints = tuple((float(p[0]), float(p[1])) for p in self.waypoints)
        if not waypoints or not np.all(np.isfinite(waypoints)):
            raise ValueError(f'waypoints must be a non-empty list of finite (x, y), '
                             f'got {self.waypoints!r}')
        object.__setattr__(self, 'waypoints', waypoints)
        pose = tuple(float(v) for v in self.initial_pose)
        if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
            raise ValueError(f'initial_pose must be three finite numbers, got '
                             f'{self.initial_pose!r}')
        object.__setattr__(self, 'initial_pose', pose)
        _check_positive('duration', self.duration)
        _check_positive('control_rate', self.control_rate)
        _check_positive('scan_rate', self.scan_rate)
        if not math.isfinite(self.start_time):
            raise ValueError(f'start_time must be finite, got {self.start_time!r}')
        ratio = self.control_rate / self.scan_rate
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-9 * ratio:
            raise ValueError(f'control_rate / scan_rate must be an integer >= 1, got '
                             f'{self.control_rate!r} / {self.scan_rate!r} = {ratio!r}')

    @property
    def control_period(self) -> float:
        """Return the time (s) between control steps."""
        return 1.0 / self.control_rate

    @property
    def scan_every(self) -> int:
        """Return the number of control steps between scans."""
        return int(round(self.control_rate / self.scan_rate))


@dataclass(frozen=True)
class SimStep:
    """
    One control step of a run, as a node would receive it.

    Attributes
    ----------
    stamp : float
        Time (s).
    wheel_angles : (2,) ndarray
        Measured cumulative [left, right] wheel angles (rad).
    true_pose : (3,) ndarray
        True [x m, y m, θ rad] in the world frame.
    ranges : (n_beams,) ndarray or None
        The scan (m) taken at this step, or None.

    """

    stamp: float
    wheel_angles: np.ndarray
    true_pose: np.ndarray
    ranges: np.ndarray | None


@dataclass(frozen=True, eq=False)
class SimRun:
    """
    A whole simulated run as arrays (n control steps, m scans).

    Sample 0 is the start: zero wheel angles at ``initial_pose``. Control step i (i ≥ 1)
    moves the robot from ``true_poses[i-1]`` to ``true_poses[i]``. Scan j is taken at control
    sample ``scan_index[j]``: feed wheel sample i before the scan of the same stamp.

    Attributes
    ----------
    config : SimConfig
        The configuration that produced the run.
    control_stamps : (n,) ndarray
        Times (s) of the control samples.
    true_poses : (n, 3) ndarray
        True [x m, y m, θ rad] in the world frame.
    true_wheel_travel : (n, 2) ndarray
        True [left, right] travel (m) of control step i (row 0 is zero).
    wheel_travel : (n, 2) ndarray
        Measured travel (m) per step before quantisation: true + N(0, k|true|) per wheel.
    wheel_angles : (n, 2) ndarray
        Measured cumulative [left, right] wheel angles (rad), quantised when configured.
    scan_index : (m,) ndarray of int
        Control sample of each scan.
    scan_stamps : (m,) ndarray
        Times (s) of the scans.
    scan_poses : (m, 3) ndarray
        True robot pose [x m, y m, θ rad] at each scan, in the world frame.
    ranges : (m, n_beams) ndarray
        Measured ranges (m); +inf: no return, −inf: closer than range_min.
    true_ranges : (m, n_beams) ndarray
        Noise-free ranges (m) along the nominal beams; +inf when no wall within range_max.

    """

    config: SimConfig
    control_stamps: np.ndarray
    true_poses: np.ndarray
    true_wheel_travel: np.ndarray
    wheel_travel: np.ndarray
    wheel_angles: np.ndarray
    scan_index: np.ndarray
    scan_stamps: np.ndarray
    scan_poses: np.ndarray
    ranges: np.ndarray
    true_ranges: np.ndarray

    @property
    def world(self) -> World:
        """Return the simulated world."""
        return self.config.world

    @property
    def angle_min(self) -> float:
        """Return the first beam's angle (rad) in the laser frame."""
        return float(self.config.laser.angle_min)

    @property
    def angle_increment(self) -> float:
        """Return the angle (rad) between beams."""
        return float(self.config.laser.angle_increment)

    @property
    def range_min(self) -> float:
        """Return the laser's minimum range (m)."""
        return float(self.config.laser.range_min)

    @property
    def range_max(self) -> float:
        """Return the laser's maximum range (m)."""
        return float(self.config.laser.range_max)

    @property
    def mount(self) -> np.ndarray:
        """Return the (3,) laser mount [x m, y m, yaw rad] in the robot frame."""
        return np.array(self.config.laser.mount)

    def true_lines(self) -> np.ndarray:
        """Return the distinct (u, 2) wall lines [α rad, r m ≥ 0] in the world frame."""
        return self.world.unique_lines()[0]

    def steps(self) -> Iterator[SimStep]:
        """Yield the control samples in time order, each with its scan when one was taken."""
        scan_at = {int(i): j for j, i in enumerate(self.scan_index)}
        for i, stamp in enumerate(self.control_stamps):
            j = scan_at.get(i)
            yield SimStep(stamp=float(stamp), wheel_angles=self.wheel_angles[i],
                          true_pose=self.true_poses[i],
                          ranges=None if j is None else self.ranges[j])


def cast_rays(origin: np.ndarray, angles: np.ndarray, segments: np.ndarray,
              *, max_range: float = math.inf) -> np.ndarray:
    """
    Distance along each ray to the first wall it hits (vectorised over rays × walls).

    Parameters
    ----------
    origin : (2,) ndarray
        Ray origin (m) in the world frame.
    angles : (B,) ndarray
        Ray directions (rad) in the world frame.
    segments : (k, 2, 2) ndarray
        Walls (m) in the world frame.
    max_range : float
        Hits farther than this (m) are ignored.

    Returns
    -------
    (B,) ndarray
        Range (m) to the nearest hit, +inf when there is none within ``max_range``. A ray
        parallel to a wall does not hit it.

    """
    o = np.asarray(origin, dtype=float)
    ang = np.asarray(angles, dtype=float)
    d = np.column_stack([np.cos(ang), np.sin(ang)])              # (B, 2)
    a = segments[:, 0]
    e = segments[:, 1] - a                                      # (k, 2)
    w = a - o                                                   # (k, 2)
    # o + t d = a + u e  ⇒  t = (w × e)/(d × e), u = (w × d)/(d × e).
    denom = d[:, :1] * e[None, :, 1] - d[:, 1:] * e[None, :, 0]   # (B, k)
    w_cross_e = w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]             # (k,)
    w_cross_d = w[None, :, 0] * d[:, 1:] - w[None, :, 1] * d[:, :1]   # (B, k)
    ok = np.abs(denom) > _PARALLEL_EPS
    safe = np.where(ok, denom, 1.0)
    t = w_cross_e[None, :] / safe
    u = w_cross_d / safe
    hit = ok & (t > 0.0) & (u >= 0.0) & (u <= 1.0) & (t <= max_range)
    return np.where(hit, t, np.inf).min(axis=1, initial=np.inf)


def laser_origin(pose: np.ndarray, mount: tuple[float, float, float]
                 ) -> tuple[np.ndarray, float]:
    """
    Laser position and heading in the world frame.

    Parameters
    ----------
    pose : (3,) ndarray
        Robot [x m, y m, θ rad] in the world frame.
    mount : tuple of float
        Laser (x m, y m, yaw rad) in the robot frame.

    Returns
    -------
    position : (2,) ndarray
        Laser origin (m) in the world frame.
    heading : float
        Laser heading (rad) in the world frame.

    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    position = np.array([pose[0] + c * mount[0] - s * mount[1],
                         pose[1] + s * mount[0] + c * mount[1]])
    return position, float(pose[2] + mount[2])


def simulate_scan(pose: np.ndarray, world: World, laser: LaserConfig,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """
    One laser scan from a robot pose.

    Parameters
    ----------
    pose : (3,) ndarray
        Robot [x m, y m, θ rad] in the world frame.
    world : World
        The walls.
    laser : LaserConfig
        The scanner.
    rng : numpy.random.Generator
        Noise source.

    Returns
    -------
    ranges : (n_beams,) ndarray
        Measured ranges (m): +inf for no return, −inf for a hit closer than range_min.
    true_ranges : (n_beams,) ndarray
        Noise-free ranges (m) along the nominal beams, +inf beyond range_max.

    """
    position, heading = laser_origin(pose, laser.mount)
    nominal = heading + laser.beam_angles()
    # Cast without the range limit and apply it after the noise, so that a wall just beyond
    # range_max can return as just inside it, as on a real scanner.
    exact = cast_rays(position, nominal, world.segments)
    true_ranges = np.where(exact <= laser.range_max, exact, np.inf)
    n = laser.n_beams
    if laser.bearing_std > 0.0:
        jittered = nominal + rng.normal(0.0, laser.bearing_std, n)
        hit = cast_rays(position, jittered, world.segments)
    else:
        hit = exact
    ranges = hit + rng.normal(0.0, laser.range_std, n) if laser.range_std > 0.0 else hit.copy()
    n_clutter = int(rng.poisson(laser.clutter_rate)) if laser.clutter_rate > 0.0 else 0
    if n_clutter:
        beams = rng.choice(n, size=min(n_clutter, n), replace=False)
        upper = np.minimum(hit[beams], laser.range_max)
        ranges[beams] = laser.range_min + rng.random(beams.size) * (upper - laser.range_min)
    ranges[ranges > laser.range_max] = np.inf
    ranges[ranges < laser.range_min] = -np.inf
    if laser.missing_prob > 0.0:
        ranges[rng.random(n) < laser.missing_prob] = np.inf
    return ranges, true_ranges


def _wrap(angle: float) -> float:
    # Scalar wrap_angle to (−π, π] without numpy: the controller loop calls it every step.
    return math.pi - (math.pi - angle) % (2.0 * math.pi)


def _drive(config: SimConfig, n_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Run the waypoint controller; return true poses (n, 3) and wheel travel (n, 2) in m."""
    robot = config.robot
    dt = config.control_period
    b = robot.wheel_separation
    waypoints = np.array(config.waypoints)
    poses = np.empty((n_max, 3))
    travel = np.zeros((n_max, 2))
    poses[0] = config.initial_pose
    x, y, th = config.initial_pose
    target = 0
    n = n_max
    for i in range(1, n_max):
        dx, dy = waypoints[target, 0] - x, waypoints[target, 1] - y
        if math.hypot(dx, dy) <= robot.waypoint_tolerance:
            target += 1
            if target == len(waypoints):
                if not config.loop:
                    n = i
                    break
                target = 0
            dx, dy = waypoints[target, 0] - x, waypoints[target, 1] - y
        err = _wrap(math.atan2(dy, dx) - th)
        v = robot.speed * max(math.cos(err), robot.min_speed_fraction)
        # |ω| ≤ 2v/b keeps both wheels rolling forwards.
        w_max = min(robot.max_turn_rate, 2.0 * v / b)
        w = min(max(robot.heading_gain * err, -w_max), w_max)
        ds, dth = v * dt, w * dt
        # Exact arc for constant (v, ω) over the step: chord Δs·sinc(Δθ/2) at θ + Δθ/2.
        chord = ds * np.sinc(0.5 * dth / math.pi)
        x += chord * math.cos(th + 0.5 * dth)
        y += chord * math.sin(th + 0.5 * dth)
        th = _wrap(th + dth)
        poses[i] = (x, y, th)
        travel[i] = (ds - 0.5 * b * dth, ds + 0.5 * b * dth)
    return poses[:n], travel[:n]


def simulate(config: SimConfig | None = None, *, seed: int) -> SimRun:
    """
    Simulate a run: robot motion, noisy wheel encoders and laser scans.

    Deterministic for a seed. Wheel and laser noise come from independent streams spawned
    from the seed, so changing the laser leaves the wheel noise unchanged.

    Parameters
    ----------
    config : SimConfig, optional
        The run; default ``SimConfig()``.
    seed : int
        Random seed.

    Returns
    -------
    SimRun
        The run's arrays.

    """
    config = SimConfig() if config is None else config
    wheel_seq, laser_seq = np.random.SeedSequence(seed).spawn(2)
    wheel_rng = np.random.default_rng(wheel_seq)
    laser_rng = np.random.default_rng(laser_seq)

    n_max = int(math.floor(config.duration * config.control_rate + 1e-9)) + 1
    poses, true_travel = _drive(config, n_max)
    n = poses.shape[0]
    stamps = config.start_time + np.arange(n) * config.control_period

    std = np.sqrt(config.encoder.k * np.abs(true_travel))
    travel = true_travel + std * wheel_rng.standard_normal(true_travel.shape)
    angles = np.cumsum(travel, axis=0) / config.robot.wheel_radius
    ticks = config.encoder.ticks_per_rev
    if ticks:
        tick = 2.0 * math.pi / ticks
        angles = np.round(angles / tick) * tick

    scan_index = np.arange(0, n, config.scan_every)
    scans = [simulate_scan(poses[i], config.world, config.laser, laser_rng) for i in scan_index]
    ranges = np.array([s[0] for s in scans]).reshape(len(scan_index), config.laser.n_beams)
    true_ranges = np.array([s[1] for s in scans]).reshape(ranges.shape)
    return SimRun(config=config, control_stamps=stamps, true_poses=poses,
                  true_wheel_travel=true_travel, wheel_travel=travel, wheel_angles=angles,
                  scan_index=scan_index, scan_stamps=stamps[scan_index],
                  scan_poses=poses[scan_index], ranges=ranges, true_ranges=true_ranges)
