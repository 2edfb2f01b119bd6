# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Import real and simulated recordings into rosbag2: ``ekf_slam_import carmen|mines|sim``.

::

    ekf_slam_import carmen LOG.clf OUT [--start S] [--duration D] [--relations R
                                       --relations-out F] [--odometry-scale ROT TRANS]
                                       [--odometry-noise K [--seed S]]
    ekf_slam_import mines EXP.dat OUT [--start S] [--duration D]
    ekf_slam_import sim OUT [--steps N | --duration D] [--seed S]

Common options: ``--storage mcap|sqlite3`` (default mcap, zstd chunks unless ``--no-compress``),
``--overwrite``. Topics written:

- ``/scan`` sensor_msgs/msg/LaserScan, frame ``laser``; no return = +inf (REP 117);
- ``/odom`` nav_msgs/msg/Odometry (CARMEN): raw odometry, ``odom`` → ``base_link``, covariance
  zero (the log has none; the filter applies its own motion noise);
- ``/joint_states`` sensor_msgs/msg/JointState (Mines, sim): ``wheel_left_joint`` and
  ``wheel_right_joint``, cumulative wheel angles (rad);
- ``/ground_truth`` nav_msgs/msg/Odometry (sim): the true pose, ``map`` → ``base_link``.

Header stamps come from the log's own clock and are kept as recorded, also where they go
backwards (265 times in the Intel log). Record times are strictly increasing (see
:mod:`ekf_slam_ros.bagio`): a log line's odometry/wheel message is written just before its scan,
so a reader in bag order sees "wheels moved" then "scan arrived", in the log's line order.

``--start S --duration D`` cut the log to [S, S + D) seconds after its first stamp, measured on
the running maximum of the stamps: a monotonic clock, so the cut is one contiguous range of
lines even where stamps jump back.

``--odometry-scale`` and ``--odometry-noise`` write the log with its odometry made worse
(:func:`perturb_odometry`): to see how a parameter file does with another robot's odometry.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
import logging
import math
from pathlib import Path
import sys
from typing import Iterable

from ekf_slam_ros import bagio
from ekf_slam_ros.datasets import (CarmenLog, MinesLog, read_carmen_log, read_mines_log,
                                   read_relations, Relations, write_relations)
from ekf_slam_ros.evaluation import match_stamps
import numpy as np

LOG = logging.getLogger('ekf_slam_import')

LASER_FRAME = 'laser'
ODOM_FRAME = 'odom'
BASE_FRAME = 'base_link'
MAP_FRAME = 'map'
WHEEL_JOINTS = ('wheel_left_joint', 'wheel_right_joint')

SICK_MIRROR_HZ = 75.0
"""Mirror rate (Hz) of the Intel log's SICK LMS: one 360-step turn per 1/75 s."""

URG_SCAN_TIME = 0.1
"""Scan period (s) of the Hokuyo URG-04LX (10 Hz), 1024 steps per turn."""

SIM_START_TIME = 1000.0
"""First stamp (s) of a simulated bag: clear of zero, which ROS tools read as "time not set"."""

MAX_SIM_DURATION = 36000.0
"""Longest simulated run (s) ``ekf_slam_import sim`` writes: it is simulated in memory first."""


@dataclass
class ImportSummary:
    """
    What an import wrote.

    Parameters
    ----------
    output : Path
        The bag folder.
    counts : dict of str to int
        Messages written per topic.
    n_scans : int
        Scans written.
    first_stamp, last_stamp : float
        Header stamps (s) of the first and last scan written (file order).
    n_backwards : int
        Scans whose header stamp is smaller than the previous scan's.
    n_skipped_lines : int
        Malformed log lines the parser skipped.
    n_relations : int
        Relations written with ``--relations-out`` (CARMEN only), else 0.
    size_bytes : int
        Size of the bag folder (bytes).

    """

    output: Path
    counts: dict[str, int] = field(default_factory=dict)
    n_scans: int = 0
    first_stamp: float = math.nan
    last_stamp: float = math.nan
    n_backwards: int = 0
    n_skipped_lines: int = 0
    n_relations: int = 0
    size_bytes: int = 0


OUTLIER_JUMP = 1.0
"""A stamp this far (s) ahead of the line before and the line after is an outlier to the cut."""


def cut_range(stamps: np.ndarray, *, start: float = 0.0,
              duration: float | None = None) -> tuple[int, int]:
    """
    Return the line range [i0, i1) of a log cut to [start, start + duration) s after its start.

    Times are measured on the running maximum of the stamps minus the first stamp: monotonic,
    so the cut is contiguous in line order even where stamps go backwards. A single stamp more
    than :data:`OUTLIER_JUMP` ahead of both its neighbours (a garbled stamp; the next line
    continues the clock from before it) does not move that clock.

    Parameters
    ----------
    stamps : (n,) ndarray
        Stamps (s) in file order.
    start : float, keyword-only
        Offset (s) of the cut's beginning from the first stamp, >= 0.
    duration : float, keyword-only
        Length (s) of the cut, > 0; to the end of the log when None.

    Returns
    -------
    tuple of int
        First and one-past-last line index.

    """
    if not math.isfinite(start) or start < 0.0:
        raise ValueError(f'--start must be a finite number >= 0 s, got {start!r}')
    if duration is not None and not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f'--duration must be a finite number > 0 s, got {duration!r}')
    stamps = np.asarray(stamps, dtype=float)
    if stamps.size == 0:
        return 0, 0
    steady = stamps.copy()
    if stamps.size >= 3:
        ahead = np.diff(stamps)
        outlier = np.zeros(stamps.size, dtype=bool)
        outlier[1:-1] = (ahead[:-1] > OUTLIER_JUMP) & (ahead[1:] < -OUTLIER_JUMP)
        steady[outlier] = stamps[np.flatnonzero(outlier) - 1]
    clock = np.maximum.accumulate(steady) - stamps[0]
    i0 = int(np.searchsorted(clock, start, side='left'))
    i1 = stamps.size if duration is None else int(
        np.searchsorted(clock, start + duration, side='left'))
    if i1 <= i0:
        raise ValueError(f'the cut [{start}, {start if duration is None else start + duration}) '
                         f's holds no scan; the log spans {clock[-1]:.3f} s')
    return i0, i1


def relations_in(relations: Relations, stamps: np.ndarray, *, max_dt: float = 1e-3
                 ) -> Relations:
    """
    Return the relations whose two stamps both match a scan stamp within ``max_dt``.

    Parameters
    ----------
    relations : Relations
        All relations.
    stamps : (n,) ndarray
        Scan stamps (s) of a (cut) log.
    max_dt : float, keyword-only
        Matching tolerance (s).

    """
    _, ok1 = match_stamps(stamps, relations.t1, max_dt=max_dt)
    _, ok2 = match_stamps(stamps, relations.t2, max_dt=max_dt)
    return relations.subset(ok1 & ok2)


def _progress(iterable: Iterable, *, total: int, desc: str, enabled: bool) -> Iterable:
    if not (enabled and sys.stderr.isatty()):
        return iterable
    from tqdm import tqdm
    return tqdm(iterable, total=total, desc=desc, unit='scan')


def _median_period(stamps: np.ndarray, fallback: float) -> float:
    steps = np.diff(np.asarray(stamps, dtype=float))
    steps = steps[steps > 0.0]
    return float(np.median(steps)) if steps.size else fallback


def _count_backwards(stamps: np.ndarray) -> int:
    return int(np.count_nonzero(np.diff(np.asarray(stamps, dtype=float)) < 0.0))


def carmen_geometry(log: CarmenLog) -> bagio.ScanGeometry:
    """
    Return the LaserScan geometry of a CARMEN log.

    ``scan_time`` is the log's median scan period (what a consumer sees), ``time_increment``
    the SICK's beam-to-beam time, 1/(75 Hz · 360 steps).

    Parameters
    ----------
    log : CarmenLog
        The parsed log.

    """
    return bagio.ScanGeometry(
        angle_min=log.angle_min, angle_increment=log.angle_increment, n_beams=log.n_beams,
        range_min=log.range_min, range_max=log.range_max,
        scan_time=_median_period(log.stamps, 1.0 / SICK_MIRROR_HZ),
        time_increment=1.0 / (SICK_MIRROR_HZ * 360.0))


def mines_geometry(log: MinesLog) -> bagio.ScanGeometry:
    """
    Return the LaserScan geometry of a Mines run (URG-04LX at 10 Hz, 1024 steps a turn).

    Parameters
    ----------
    log : MinesLog
        The parsed run.

    """
    return bagio.ScanGeometry(
        angle_min=log.angle_min, angle_increment=log.angle_increment, n_beams=log.n_beams,
        range_min=log.range_min, range_max=log.range_max, scan_time=URG_SCAN_TIME,
        time_increment=URG_SCAN_TIME / 1024.0)


def perturb_odometry(odom: np.ndarray, *, rotation_scale: float = 0.0,
                     translation_scale: float = 0.0, noise_k: float = 0.0,
                     wheel_separation: float = 0.33, seed: int = 0) -> np.ndarray:
    """
    Return an odometry made worse: scaled increments and wheel-travel noise, integrated again.

    For testing a parameter file on odometry other than the log's own (another robot). Each
    increment between consecutive poses, in the robot frame of the first, has its rotation
    scaled by 1 + ``rotation_scale`` and its translation by 1 + ``translation_scale`` (a
    miscalibrated wheel base or radius); then each wheel's travel Δs_l, Δs_r (the increment
    on a differential drive of ``wheel_separation``) gets a zero-mean error of variance
    ``noise_k`` · |Δs| (m), the motion model's own noise. The first pose is kept.

    Parameters
    ----------
    odom : (n, 3) ndarray
        Odometry poses [x m, y m, θ rad], in time order.
    rotation_scale, translation_scale : float, keyword-only
        Relative scale errors (0.02: 2 % more).
    noise_k : float, keyword-only
        Wheel travel variance per metre travelled (m), ≥ 0.
    wheel_separation : float, keyword-only
        b (m) the increments are split into wheel travels with.
    seed : int, keyword-only
        Seed of the noise.

    Returns
    -------
    (n, 3) ndarray
        The new poses, θ wrapped to (−π, π].

    """
    from ekf_slam_ros.core.motion import compose_pose, relative_pose, wrap_angle
    if not (noise_k >= 0.0 and math.isfinite(noise_k)):
        raise ValueError(f'the odometry noise must be a finite k >= 0 m, got {noise_k!r}')
    if not (math.isfinite(rotation_scale) and math.isfinite(translation_scale)
            and rotation_scale > -1.0 and translation_scale > -1.0):
        raise ValueError('the odometry scale errors must be finite and > -1, got '
                         f'{rotation_scale!r}, {translation_scale!r}')
    odom = np.asarray(odom, dtype=float).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    half = 0.5 * float(wheel_separation)
    out = odom.copy()
    for i in range(1, odom.shape[0]):
        dx, dy, dth = relative_pose(odom[i - 1], odom[i])
        dx, dy = dx * (1.0 + translation_scale), dy * (1.0 + translation_scale)
        dth *= 1.0 + rotation_scale
        if noise_k > 0.0:
            left, right = dx - half * dth, dx + half * dth
            left += rng.normal(0.0, math.sqrt(noise_k * abs(left)))
            right += rng.normal(0.0, math.sqrt(noise_k * abs(right)))
            dx, dth = 0.5 * (left + right), (right - left) / (2.0 * half)
        out[i] = compose_pose(out[i - 1], np.array([dx, dy, dth]))
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def import_carmen(log_path: str | Path, output: str | Path, *, start: float = 0.0,
                  duration: float | None = None, storage: str = 'mcap',
                  compress: bool = True, overwrite: bool = False,
                  relations: str | Path | None = None,
                  relations_out: str | Path | None = None,
                  odometry_error: dict[str, float] | None = None,
                  progress: bool = False) -> ImportSummary:
    """
    Import a CARMEN log's FLASER scans and raw odometry into a rosbag2 bag.

    Parameters
    ----------
    log_path : str or Path
        The CARMEN log.
    output : str or Path
        Bag folder to create.
    start, duration : float, keyword-only
        Cut (s) after the log's first stamp; see :func:`cut_range`.
    storage : str, keyword-only
        ``'mcap'`` or ``'sqlite3'``.
    compress : bool, keyword-only
        zstd chunk compression (mcap only).
    overwrite : bool, keyword-only
        Replace an existing bag.
    relations, relations_out : str or Path, keyword-only
        When both are given, the relations of ``relations`` whose two stamps are scans of the
        cut are written to ``relations_out``.
    odometry_error : dict, keyword-only
        Make the odometry worse before writing it: the keyword arguments of
        :func:`perturb_odometry` (over the whole log, before the cut). None: as recorded.
    progress : bool, keyword-only
        Show a progress bar when stderr is a terminal.

    Returns
    -------
    ImportSummary
        What was written.

    """
    log = read_carmen_log(log_path)
    odom = log.odom if not odometry_error else perturb_odometry(log.odom, **odometry_error)
    all_relations = read_relations(relations) if relations is not None else None
    i0, i1 = cut_range(log.stamps, start=start, duration=duration)
    geometry = carmen_geometry(log)
    stamps = log.stamps[i0:i1]
    summary = ImportSummary(output=Path(output), n_skipped_lines=log.n_skipped)
    custom = {'ekf_slam_ros.source': f'CARMEN log {Path(log_path).name}, scans {i0}..{i1 - 1}',
              'ekf_slam_ros.control_source': 'odom'}
    if odometry_error:
        custom['ekf_slam_ros.odometry_error'] = repr(dict(sorted(odometry_error.items())))
    with bagio.BagWriter(output, storage=storage, compress=compress, overwrite=overwrite,
                         custom_data=custom) as writer:
        for i in _progress(range(i0, i1), total=i1 - i0, desc='carmen', enabled=progress):
            stamp_ns = bagio.stamp_to_ns(float(log.stamps[i]), resolution_ns=1000)
            writer.write('/odom', bagio.odometry(stamp_ns, ODOM_FRAME, BASE_FRAME, odom[i]))
            writer.write('/scan', bagio.laser_scan(stamp_ns, LASER_FRAME, geometry,
                                                   log.ranges[i]))
        summary.counts = dict(writer.counts)
    if all_relations is not None and relations_out is not None:
        cut = relations_in(all_relations, stamps)
        write_relations(relations_out, cut)
        summary.n_relations = len(cut)
    return _finish(summary, stamps)


def import_mines(log_path: str | Path, output: str | Path, *, start: float = 0.0,
                 duration: float | None = None, storage: str = 'mcap', compress: bool = True,
                 overwrite: bool = False, progress: bool = False) -> ImportSummary:
    """
    Import a Mines ParisTech run's scans and wheel encoders into a rosbag2 bag.

    Parameters
    ----------
    log_path : str or Path
        The ``expN.dat`` file.
    output : str or Path
        Bag folder to create.
    start, duration : float, keyword-only
        Cut (s) after the run's first stamp; see :func:`cut_range`.
    storage : str, keyword-only
        ``'mcap'`` or ``'sqlite3'``.
    compress : bool, keyword-only
        zstd chunk compression (mcap only).
    overwrite : bool, keyword-only
        Replace an existing bag.
    progress : bool, keyword-only
        Show a progress bar when stderr is a terminal.

    Returns
    -------
    ImportSummary
        What was written.

    """
    log = read_mines_log(log_path)
    i0, i1 = cut_range(log.stamps, start=start, duration=duration)
    geometry = mines_geometry(log)
    summary = ImportSummary(output=Path(output), n_skipped_lines=log.n_skipped)
    custom = {'ekf_slam_ros.source': f'Mines ParisTech run {Path(log_path).name}, scans '
              f'{i0}..{i1 - 1}', 'ekf_slam_ros.control_source': 'joint_states',
              'ekf_slam_ros.wheel_radius': repr(log.wheel_radius),
              'ekf_slam_ros.wheel_separation': repr(log.wheel_separation)}
    with bagio.BagWriter(output, storage=storage, compress=compress, overwrite=overwrite,
                         custom_data=custom) as writer:
        for i in _progress(range(i0, i1), total=i1 - i0, desc='mines', enabled=progress):
            stamp_ns = bagio.stamp_to_ns(float(log.stamps[i]), resolution_ns=1000)
            writer.write('/joint_states',
                         bagio.joint_state(stamp_ns, WHEEL_JOINTS, log.wheel_angles[i]))
            writer.write('/scan', bagio.laser_scan(stamp_ns, LASER_FRAME, geometry,
                                                   log.ranges[i]))
        summary.counts = dict(writer.counts)
    return _finish(summary, log.stamps[i0:i1])


def import_sim(output: str | Path, *, steps: int | None = None, duration: float | None = None,
               seed: int = 0, storage: str = 'mcap', compress: bool = True,
               overwrite: bool = False, progress: bool = False) -> ImportSummary:
    """
    Write a simulated run (:func:`ekf_slam_ros.core.sim.simulate`) as a rosbag2 bag.

    Every control step gives a ``/joint_states`` and a ``/ground_truth`` message, every scan
    step additionally a ``/scan`` after them. Stamps start at :data:`SIM_START_TIME`.

    Parameters
    ----------
    output : str or Path
        Bag folder to create.
    steps : int, keyword-only
        Control steps to simulate (the first is the start pose); overrides ``duration``.
    duration : float, keyword-only
        Simulated time (s); the simulator's default (60 s) when neither is given.
    seed : int, keyword-only
        Random seed of the run.
    storage : str, keyword-only
        ``'mcap'`` or ``'sqlite3'``.
    compress : bool, keyword-only
        zstd chunk compression (mcap only).
    overwrite : bool, keyword-only
        Replace an existing bag.
    progress : bool, keyword-only
        Show a progress bar when stderr is a terminal.

    Returns
    -------
    ImportSummary
        What was written.

    """
    from ekf_slam_ros.core import sim
    options: dict[str, float] = {'start_time': SIM_START_TIME}
    defaults = sim.SimConfig()
    if steps is not None:
        if steps < 2:
            raise ValueError(f'--steps must be >= 2, got {steps}')
        options['duration'] = (steps - 1) / defaults.control_rate
    elif duration is not None:
        options['duration'] = duration
    if options.get('duration', 0.0) > MAX_SIM_DURATION:
        raise ValueError(f'a simulated run of {options["duration"]:g} s is longer than '
                         f'{MAX_SIM_DURATION:g} s: the run is simulated in memory first (at '
                         f'{defaults.control_rate:g} Hz control and {defaults.scan_rate:g} Hz '
                         'scans); write longer runs as several bags')
    run = sim.simulate(sim.SimConfig(**options), seed=seed)
    laser = run.config.laser
    geometry = bagio.ScanGeometry(
        angle_min=run.angle_min, angle_increment=run.angle_increment, n_beams=laser.n_beams,
        range_min=run.range_min, range_max=run.range_max,
        scan_time=1.0 / run.config.scan_rate, time_increment=0.0)
    dt = run.config.control_period
    wheel_separation = run.config.robot.wheel_separation
    travel = run.true_wheel_travel
    speed = 0.5 * (travel[:, 0] + travel[:, 1]) / dt
    turn_rate = (travel[:, 1] - travel[:, 0]) / (wheel_separation * dt)
    scan_at = {int(i): j for j, i in enumerate(run.scan_index)}
    summary = ImportSummary(output=Path(output))
    n = run.control_stamps.shape[0]
    custom = {'ekf_slam_ros.source': f'ekf_slam_ros.core.sim seed {seed}, '
              f'{run.config.duration:g} s',
              'ekf_slam_ros.control_source': 'joint_states',
              'ekf_slam_ros.wheel_radius': repr(run.config.robot.wheel_radius),
              'ekf_slam_ros.wheel_separation': repr(wheel_separation)}
    with bagio.BagWriter(output, storage=storage, compress=compress, overwrite=overwrite,
                         custom_data=custom) as writer:
        for i in _progress(range(n), total=n, desc='sim', enabled=progress):
            stamp_ns = bagio.stamp_to_ns(float(run.control_stamps[i]))
            writer.write('/joint_states',
                         bagio.joint_state(stamp_ns, WHEEL_JOINTS, run.wheel_angles[i]))
            writer.write('/ground_truth', bagio.odometry(
                stamp_ns, MAP_FRAME, BASE_FRAME, run.true_poses[i],
                twist=(speed[i], 0.0, turn_rate[i])))
            j = scan_at.get(i)
            if j is not None:
                writer.write('/scan', bagio.laser_scan(stamp_ns, LASER_FRAME, geometry,
                                                       run.ranges[j]))
        summary.counts = dict(writer.counts)
    return _finish(summary, run.scan_stamps)


def _finish(summary: ImportSummary, scan_stamps: np.ndarray) -> ImportSummary:
    summary.n_scans = summary.counts.get('/scan', 0)
    if scan_stamps.size:
        summary.first_stamp = float(scan_stamps[0])
        summary.last_stamp = float(scan_stamps[-1])
    summary.n_backwards = _count_backwards(scan_stamps)
    summary.size_bytes = bagio.bag_size(summary.output)
    return summary


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--storage', choices=bagio.STORAGES, default='mcap',
                        help='rosbag2 storage plugin (default %(default)s)')
    parser.add_argument('--no-compress', action='store_true',
                        help='do not zstd-compress mcap chunks')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing bag')


def _add_cut(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--start', type=float, default=0.0,
                        help='start of the cut, s after the first stamp (default 0)')
    parser.add_argument('--duration', type=float, default=None,
                        help='length of the cut in s (default: to the end)')


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='ekf_slam_import',
                                     description='Import recordings into rosbag2 bags.')
    sub = parser.add_subparsers(dest='format', required=True)
    carmen = sub.add_parser('carmen',
                            help='CARMEN log (FLASER or ROBOTLASER1 scans + raw odometry)')
    carmen.add_argument('log', type=Path, help='CARMEN .clf/.log file')
    carmen.add_argument('output', type=Path, help='bag folder to create')
    _add_cut(carmen)
    carmen.add_argument('--relations', type=Path, default=None,
                        help='benchmark relations file to cut along with the log')
    carmen.add_argument('--relations-out', type=Path, default=None,
                        help='where to write the relations inside the cut')
    carmen.add_argument('--odometry-scale', type=float, nargs=2, default=None,
                        metavar=('ROTATION', 'TRANSLATION'),
                        help='make the odometry worse: scale its increments by 1 + these '
                             '(0.02: 2 %% more)')
    carmen.add_argument('--odometry-noise', type=float, default=None, metavar='K',
                        help='make the odometry worse: add wheel-travel noise of variance '
                             "K·|Δs| (m), the motion model's, to each increment")
    carmen.add_argument('--seed', type=int, default=0,
                        help='seed of --odometry-noise (default 0)')
    _add_common(carmen)
    mines = sub.add_parser('mines', help='Mines ParisTech run (scans + wheel encoders)')
    mines.add_argument('log', type=Path, help='expN.dat file')
    mines.add_argument('output', type=Path, help='bag folder to create')
    _add_cut(mines)
    _add_common(mines)
    simulated = sub.add_parser('sim', help='simulated run with ground truth')
    simulated.add_argument('output', type=Path, help='bag folder to create')
    length = simulated.add_mutually_exclusive_group()
    length.add_argument('--steps', type=int, default=None,
                        help='control steps (50 Hz) to simulate')
    length.add_argument('--duration', type=float, default=None,
                        help='simulated time in s (default: the simulator default, 60 s)')
    simulated.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    _add_common(simulated)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``ekf_slam_import`` command line; return the exit code."""
    logging.basicConfig(level=logging.INFO, format='%(name)s: %(message)s')
    args = _build_parser().parse_args(argv)
    common = {'storage': args.storage, 'compress': not args.no_compress,
              'overwrite': args.overwrite, 'progress': True}
    try:
        if args.format == 'carmen':
            if (args.relations is None) != (args.relations_out is None):
                raise ValueError('--relations and --relations-out go together')
            error: dict[str, float] = {}
            if args.odometry_scale is not None:
                error.update(rotation_scale=args.odometry_scale[0],
                             translation_scale=args.odometry_scale[1])
            if args.odometry_noise is not None:
                error.update(noise_k=args.odometry_noise, seed=args.seed)
            summary = import_carmen(args.log, args.output, start=args.start,
                                    duration=args.duration, relations=args.relations,
                                    relations_out=args.relations_out,
                                    odometry_error=error or None, **common)
        elif args.format == 'mines':
            summary = import_mines(args.log, args.output, start=args.start,
                                   duration=args.duration, **common)
        else:
            summary = import_sim(args.output, steps=args.steps, duration=args.duration,
                                 seed=args.seed, **common)
    except (OSError, ValueError) as err:
        LOG.error('error: %s', err)
        return 2
    counts = ', '.join(f'{topic} {count}' for topic, count in summary.counts.items())
    LOG.info('wrote %s (%.2f MB): %s; scans %.6f..%.6f s, %d backwards stamps, '
             '%d malformed lines skipped', summary.output, summary.size_bytes / 1e6, counts,
             summary.first_stamp, summary.last_stamp, summary.n_backwards,
             summary.n_skipped_lines)
    if args.format == 'carmen' and args.relations_out is not None:
        LOG.info('wrote %d relations to %s', summary.n_relations, args.relations_out)
    return 0


if __name__ == '__main__':
    sys.exit(main())
