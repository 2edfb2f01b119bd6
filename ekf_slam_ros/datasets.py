# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
ROS-free parsers of the real recordings: CARMEN logs, Mines ParisTech runs, SLAM relations.

numpy only (no rclpy, no rosbags), so the replay, the importers, the evaluation and the tests
share one reading of each file format. The formats are those of ``shared/datasets/README.md``:

- CARMEN ``FLASER`` lines (Radish Intel Research Lab log): 180 beams of 1 degree from -90 deg,
  raw odometry pose, ``ipc_timestamp`` on the clock of the benchmark relations; a log without
  FLASER lines is read from its ``ROBOTLASER1`` lines (their own beam geometry).
- Mines ParisTech ``expN.dat`` (CoreSLAM paper): µs stamp, cumulative wheel ticks, 682 Hokuyo
  URG-04LX ranges in mm.
- Relations ``t1 t2 dx dy dz roll pitch dyaw`` (Kümmerle et al. 2009 benchmark).

Malformed lines are skipped and counted (``n_skipped``), never fatal: a real log may be cut off
mid-line. Stamps are kept exactly as recorded, including the ones that go backwards.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
import math
from pathlib import Path

import numpy as np

CARMEN_NO_RETURN = 81.83
"""Range (m) the Intel log's SICK laser writes for "no return"."""

CARMEN_NO_RETURN_THRESHOLD = 81.8
"""Ranges (m) at or above this are the no-return code and become +inf."""

CARMEN_RANGE_MAX = 50.0
"""
Physical maximum range (m) given to the Intel scans.

The SICK LMS of the Intel log reports 81.83 m for "no return"; its real returns in this log are
0.23..24.25 m, and the dataset README quotes ~50 m as the reach. 50 m sits well above every real
return and well below the no-return code, so REP-117 consumers (``r > range_max`` is invalid)
keep every real return and drop only the code (which the parser maps to +inf anyway).
"""

CARMEN_RANGE_MIN = 0.1
"""Minimum valid range (m) of the Intel scans; the log's smallest real return is 0.23 m."""

MINES_TICKS_PER_TURN = 2000
"""Encoder ticks per wheel revolution of the Mines ParisTech robot."""

MINES_WHEEL_RADIUS = 0.077
"""Wheel radius (m) of the Mines ParisTech robot."""

MINES_WHEEL_SEPARATION = 0.33
"""Distance (m) between the wheel contact points of the Mines ParisTech robot."""

MINES_N_BEAMS = 682
"""Number of ranges in one Mines scan (tokens 24..705)."""

MINES_FIRST_RANGE_TOKEN = 24
"""Index of the first range token in a Mines line."""

MINES_ANGLE_MIN = -math.radians(120.0)
"""Angle (rad) of the first Mines beam, in the laser frame (counter-clockwise, x forward)."""

MINES_ANGLE_INCREMENT = 2.0 * math.pi / 1024.0
"""
Angle (rad) between Mines beams: the URG-04LX's true step of 360/1024 deg.

The Hokuyo URG-04LX divides a turn into 1024 steps, so 682 beams cover 682 * 360/1024 ≈ 239.8 deg
(first to last beam centre: 681 steps ≈ 239.4 deg). The nominal 240/681 deg step would be 0.4%
too wide and bend long corridors.
"""

MINES_TOKENS_MAX = 707
"""Tokens of a Mines line (the ranges end at token 705, two more follow); more is two lines
run together."""

MAX_STAMP = float(2 ** 31 - 1)
"""Largest stamp (s) a ROS 2 Time holds (its ``sec`` is an int32); larger ones are garbled."""

MINES_RANGE_MIN = 0.02
"""Minimum valid range (m) of the URG-04LX; readings below 20 mm are its error codes."""

MINES_RANGE_MAX = 5.6
"""Maximum range (m) of the URG-04LX (the runs' longest return is 5.58 m)."""

MINES_ERROR_CODE_MAX_MM = 20.0
"""Mines readings (mm) below this are "no return" (0) or URG error codes (1..19), not ranges."""


def _freeze(*arrays: np.ndarray) -> None:
    for array in arrays:
        array.setflags(write=False)


class _ScanLog:
    """Scan-count and beam-geometry accessors shared by the log classes."""

    stamps: np.ndarray
    ranges: np.ndarray
    angle_min: float
    angle_increment: float

    def __len__(self) -> int:
        """Return the number of scans."""
        return int(self.stamps.shape[0])

    @property
    def n_beams(self) -> int:
        """Return the number of beams of a scan."""
        return int(self.ranges.shape[1])

    @property
    def angle_max(self) -> float:
        """Return the angle (rad) of the last beam."""
        return self.angle_min + (self.n_beams - 1) * self.angle_increment


@dataclass(frozen=True)
class CarmenLog(_ScanLog):
    """
    The FLASER (or ROBOTLASER1) scans of a CARMEN log.

    Parameters
    ----------
    stamps : (n,) ndarray
        ``ipc_timestamp`` of each scan (s), as recorded (may go backwards).
    ranges : (n, k) ndarray
        Ranges (m) in the laser frame; the no-return code (>= 81.8 m) is +inf.
    odom : (n, 3) ndarray
        Raw wheel-odometry pose [x m, y m, θ rad] in the odometry frame (the ``odom_*`` fields).
    angle_min : float
        Angle (rad) of the first beam, counter-clockwise; -π/2 (right) for FLASER lines.
    angle_increment : float
        Angle (rad) between beams; π/180 for the 180-beam log.
    range_min, range_max : float
        Valid range interval (m); see :data:`CARMEN_RANGE_MAX` for the choice.
    n_skipped : int
        Number of FLASER (and ROBOTLASER1) lines skipped as malformed.

    """

    stamps: np.ndarray
    ranges: np.ndarray
    odom: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float = CARMEN_RANGE_MIN
    range_max: float = CARMEN_RANGE_MAX
    n_skipped: int = 0


@dataclass(frozen=True)
class MinesLog(_ScanLog):
    """
    The scans and wheel encoders of a Mines ParisTech run.

    Parameters
    ----------
    stamps : (n,) ndarray
        Scan stamps (s), token 0 (µs) / 1e6, as recorded.
    ticks : (n, 2) ndarray of int64
        Cumulative encoder ticks [left, right].
    wheel_angles : (n, 2) ndarray
        Cumulative wheel angles [left rad, right rad] = ticks / 2000 · 2π.
    ranges : (n, 682) ndarray
        Ranges (m) in the laser frame; no return (0) and URG error codes (< 20 mm) are +inf.
    angle_min : float
        Angle (rad) of the first beam, -120 deg, counter-clockwise.
    angle_increment : float
        Angle (rad) between beams, 360/1024 deg (see :data:`MINES_ANGLE_INCREMENT`).
    range_min, range_max : float
        Valid range interval (m) of the URG-04LX.
    wheel_radius : float
        Wheel radius (m).
    wheel_separation : float
        Distance (m) between the wheels.
    n_skipped : int
        Number of lines skipped as malformed.

    """

    stamps: np.ndarray
    ticks: np.ndarray
    wheel_angles: np.ndarray
    ranges: np.ndarray
    angle_min: float = MINES_ANGLE_MIN
    angle_increment: float = MINES_ANGLE_INCREMENT
    range_min: float = MINES_RANGE_MIN
    range_max: float = MINES_RANGE_MAX
    wheel_radius: float = MINES_WHEEL_RADIUS
    wheel_separation: float = MINES_WHEEL_SEPARATION
    n_skipped: int = 0


@dataclass(frozen=True)
class Relations:
    """
    Ground-truth relative poses of the SLAM benchmark (Kümmerle et al. 2009).

    Parameters
    ----------
    t1, t2 : (n,) ndarray
        The two stamps (s) of each relation, on the log's ``ipc_timestamp`` clock.
    delta : (n, 3) ndarray
        True pose at t2 in the robot frame at t1: [dx m, dy m, dyaw rad].
    n_skipped : int
        Number of lines skipped as malformed.

    """

    t1: np.ndarray
    t2: np.ndarray
    delta: np.ndarray
    n_skipped: int = 0

    def __len__(self) -> int:
        """Return the number of relations."""
        return int(self.t1.shape[0])

    def subset(self, mask: np.ndarray) -> Relations:
        """Return the relations selected by a boolean mask or index array."""
        return Relations(t1=self.t1[mask].copy(), t2=self.t2[mask].copy(),
                         delta=self.delta[mask].copy(), n_skipped=self.n_skipped)

    def within(self, start: float, end: float) -> Relations:
        """Return the relations whose two stamps (s) both lie in [start, end]."""
        lo, hi = min(start, end), max(start, end)
        inside = ((self.t1 >= lo) & (self.t1 <= hi) & (self.t2 >= lo) & (self.t2 <= hi))
        return self.subset(inside)


def _read_lines(path: str | Path) -> list[str]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'no such log file: {path}')
    with path.open('r', encoding='utf-8', errors='replace') as stream:
        return stream.readlines()


def _valid_stamp(stamp: float) -> bool:
    """Whether a log stamp (s) is one a ROS 2 Time can hold: finite, 0 to :data:`MAX_STAMP`."""
    return 0.0 <= stamp <= MAX_STAMP


def _floats(tokens: list[str]) -> list[float] | None:
    try:
        values = [float(token) for token in tokens]
    except ValueError:
        return None
    if not all(math.isfinite(value) for value in values):
        return None
    return values


def carmen_angle_increment(n_beams: int) -> float:
    """
    Return the beam spacing (rad) of a CARMEN 180-degree scan of ``n_beams`` beams.

    CARMEN's convention: an odd count (181, 361) spans -90..+90 deg inclusive, an even count
    (180, 360) starts at -90 deg and steps 180/n deg.

    Parameters
    ----------
    n_beams : int
        Number of beams of the scan.

    Returns
    -------
    float
        Angle (rad) between consecutive beams.

    """
    if n_beams < 2:
        raise ValueError(f'a scan needs at least 2 beams, got {n_beams}')
    if n_beams % 2 == 1:
        return math.pi / (n_beams - 1)
    return math.pi / n_beams


def read_carmen_log(path: str | Path) -> CarmenLog:
    """
    Read the FLASER lines of a CARMEN log (or, without any, its ROBOTLASER1 lines).

    A FLASER line is ``FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_timestamp
    ipc_hostname logger_timestamp``. Other message types and ``#`` comments are ignored. A FLASER
    line is skipped (and counted in ``n_skipped``) when it is too short, holds a non-number or
    non-finite value, or has a beam count different from the first good line. A log with no
    FLASER line is read from its ``ROBOTLASER1`` lines instead (see
    :func:`_read_robotlaser`).

    Parameters
    ----------
    path : str or Path
        The ``.clf`` / ``.log`` file.

    Returns
    -------
    CarmenLog
        The scans in file order, stamps as recorded.

    Raises
    ------
    FileNotFoundError
        When ``path`` is not a file.
    ValueError
        When the file holds no parseable FLASER or ROBOTLASER1 line.

    """
    stamps: list[float] = []
    ranges: list[list[float]] = []
    odom: list[list[float]] = []
    n_beams: int | None = None
    n_skipped = 0
    lines = _read_lines(path)
    # The laser's beam count is the one most lines give (a garbled count on the first line
    # must not decide it).
    beam_counts = Counter(head[1] for head in (line.split(None, 2) for line in lines)
                          if len(head) > 2 and head[0] == 'FLASER' and head[1].isdigit())
    expected = int(beam_counts.most_common(1)[0][0]) if beam_counts else None
    for line in lines:
        tokens = line.split()
        if not tokens or tokens[0] != 'FLASER':
            continue
        try:
            n = int(tokens[1])
        except (IndexError, ValueError):
            n_skipped += 1
            continue
        # ranges, the laser pose (3), the odometry pose (3) and the ipc stamp are required;
        # hostname and logger stamp are not used.
        if n < 2 or len(tokens) < 2 + n + 7 or n != expected:
            n_skipped += 1
            continue
        values = _floats(tokens[2:2 + n + 7])
        if values is None:
            n_skipped += 1
            continue
        if not _valid_stamp(values[n + 6]):
            n_skipped += 1
            continue
        n_beams = n
        ranges.append(values[:n])
        odom.append(values[n + 3:n + 6])
        stamps.append(values[n + 6])
    if n_beams is None:
        robot = _read_robotlaser(lines)
        if robot is not None:
            return replace(robot, n_skipped=robot.n_skipped + n_skipped)
        raise ValueError(f'no parseable FLASER or ROBOTLASER1 line in {path} ({n_skipped} '
                         'malformed)')
    return _carmen_log(stamps, ranges, odom, no_return=CARMEN_NO_RETURN_THRESHOLD,
                       angle_min=-0.5 * math.pi, angle_increment=carmen_angle_increment(n_beams),
                       range_max=CARMEN_RANGE_MAX, n_skipped=n_skipped)


def _carmen_log(stamps: list[float], ranges: list[list[float]], odom: list[list[float]], *,
                no_return: float, angle_min: float, angle_increment: float, range_max: float,
                n_skipped: int) -> CarmenLog:
    """Return the read-only CarmenLog of parsed rows; ranges >= ``no_return`` (m) become inf."""
    ranges_arr = np.asarray(ranges, dtype=float)
    ranges_arr[ranges_arr >= no_return] = np.inf
    stamps_arr = np.asarray(stamps, dtype=float)
    odom_arr = np.asarray(odom, dtype=float)
    _freeze(stamps_arr, ranges_arr, odom_arr)
    return CarmenLog(stamps=stamps_arr, ranges=ranges_arr, odom=odom_arr, angle_min=angle_min,
                     angle_increment=angle_increment, range_max=range_max,
                     n_skipped=n_skipped)


def _read_robotlaser(lines: list[str]) -> CarmenLog | None:
    """
    Read the ROBOTLASER1 lines of a CARMEN log; None when there is none.

    ``ROBOTLASER1 laser_type start_angle field_of_view angular_resolution maximum_range accuracy
    remission_mode n r_1 .. r_n n_rem rem_1 .. rem_n_rem laser_x laser_y laser_theta robot_x
    robot_y robot_theta tv rv forward_safety side_safety turn_axis timestamp hostname
    logger_timestamp``. The geometry comes from the first good line (lines with another beam
    count, start angle or resolution are skipped); readings at or above ``maximum_range`` are
    no return (+inf); the robot pose is the odometry. The laser is taken at the robot origin.
    """
    stamps: list[float] = []
    ranges: list[list[float]] = []
    odom: list[list[float]] = []
    geometry: tuple[float, float, float] | None = None
    n_skipped = 0
    for line in lines:
        tokens = line.split()
        if not tokens or tokens[0] != 'ROBOTLASER1':
            continue
        try:
            n = int(tokens[8])
            n_rem = int(tokens[9 + n])
            head = _floats(tokens[2:6])
            tail = _floats(tokens[10 + n + n_rem:10 + n + n_rem + 12])
            values = _floats(tokens[9:9 + n])
        except (IndexError, ValueError):
            n_skipped += 1
            continue
        if head is None or tail is None or values is None or len(tail) < 12 or n < 2 \
                or n_rem < 0:
            n_skipped += 1
            continue
        start, _, resolution, max_range = head
        if resolution <= 0.0 or max_range <= 0.0 or not _valid_stamp(tail[11]):
            n_skipped += 1
            continue
        if geometry is None:
            geometry = (start, resolution, max_range)
        if (n != (len(ranges[0]) if ranges else n) or abs(start - geometry[0]) > 1e-9
                or abs(resolution - geometry[1]) > 1e-9):
            n_skipped += 1
            continue
        ranges.append(values)
        odom.append(tail[3:6])
        stamps.append(tail[11])
    if geometry is None or not ranges:
        return None
    return _carmen_log(stamps, ranges, odom, no_return=geometry[2], angle_min=geometry[0],
                       angle_increment=geometry[1],
                       range_max=min(CARMEN_RANGE_MAX, geometry[2]), n_skipped=n_skipped)


def read_mines_log(path: str | Path) -> MinesLog:
    """
    Read a Mines ParisTech ``expN.dat`` run.

    Token 0 is the stamp (µs), tokens 2 and 3 the cumulative left and right encoder ticks,
    tokens 24..705 the 682 ranges (mm). A line is skipped (and counted) when it is too short or
    holds a non-number in those tokens.

    Parameters
    ----------
    path : str or Path
        The ``.dat`` file.

    Returns
    -------
    MinesLog
        The scans in file order, stamps as recorded.

    Raises
    ------
    FileNotFoundError
        When ``path`` is not a file.
    ValueError
        When the file holds no parseable line.

    """
    end = MINES_FIRST_RANGE_TOKEN + MINES_N_BEAMS
    stamps: list[float] = []
    ticks: list[list[float]] = []
    ranges: list[list[float]] = []
    n_skipped = 0
    for line in _read_lines(path):
        tokens = line.split()
        if not tokens or tokens[0].startswith('#'):
            continue
        if not end <= len(tokens) <= MINES_TOKENS_MAX:
            n_skipped += 1
            continue
        head = _floats([tokens[0], tokens[2], tokens[3]])
        scan = _floats(tokens[MINES_FIRST_RANGE_TOKEN:end])
        if head is None or scan is None or not _valid_stamp(head[0] * 1e-6):
            n_skipped += 1
            continue
        stamps.append(head[0] * 1e-6)
        ticks.append(head[1:])
        ranges.append(scan)
    if not stamps:
        raise ValueError(f'no parseable Mines scan line in {path} ({n_skipped} malformed)')
    stamps_arr = np.asarray(stamps, dtype=float)
    ticks_arr = np.rint(np.asarray(ticks, dtype=float)).astype(np.int64)
    wheel_angles = ticks_arr.astype(float) * (2.0 * math.pi / MINES_TICKS_PER_TURN)
    ranges_mm = np.asarray(ranges, dtype=float)
    ranges_arr = np.where(ranges_mm < MINES_ERROR_CODE_MAX_MM, np.inf, ranges_mm * 1e-3)
    _freeze(stamps_arr, ticks_arr, wheel_angles, ranges_arr)
    return MinesLog(stamps=stamps_arr, ticks=ticks_arr, wheel_angles=wheel_angles,
                    ranges=ranges_arr, n_skipped=n_skipped)


def read_relations(path: str | Path) -> Relations:
    """
    Read a relations file ``t1 t2 dx dy dz roll pitch dyaw`` (s, m, rad).

    Only the planar part (dx, dy, dyaw) is kept; dz, roll and pitch are zero in the 2D benchmark.
    Lines with fewer than 8 numbers are skipped and counted.

    Parameters
    ----------
    path : str or Path
        The ``.relations`` file.

    Returns
    -------
    Relations
        The relations in file order.

    Raises
    ------
    FileNotFoundError
        When ``path`` is not a file.
    ValueError
        When the file holds no parseable relation.

    """
    rows: list[list[float]] = []
    n_skipped = 0
    for line in _read_lines(path):
        tokens = line.split()
        if not tokens or tokens[0].startswith('#'):
            continue
        values = _floats(tokens[:8]) if len(tokens) >= 8 else None
        if values is None:
            n_skipped += 1
            continue
        rows.append(values)
    if not rows:
        raise ValueError(f'no parseable relation in {path} ({n_skipped} malformed)')
    table = np.asarray(rows, dtype=float)
    t1 = table[:, 0].copy()
    t2 = table[:, 1].copy()
    delta = table[:, [2, 3, 7]].copy()
    _freeze(t1, t2, delta)
    return Relations(t1=t1, t2=t2, delta=delta, n_skipped=n_skipped)


def write_relations(path: str | Path, relations: Relations) -> None:
    """
    Write relations in the benchmark's format ``t1 t2 dx dy dz roll pitch dyaw``.

    Parameters
    ----------
    path : str or Path
        Output file.
    relations : Relations
        The relations; dz, roll and pitch are written as zero.

    """
    with Path(path).open('w', encoding='utf-8') as stream:
        for t1, t2, (dx, dy, dyaw) in zip(relations.t1, relations.t2, relations.delta):
            stream.write(f'{t1:.6f} {t2:.6f} {dx:.6f} {dy:.6f} 0.000000 0.000000 0.000000 '
                         f'{dyaw:.6f}\n')
