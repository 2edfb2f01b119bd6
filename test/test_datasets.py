# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Parsers of the real recordings: synthetic files (any clone) and the shared datasets."""

from __future__ import annotations

import math
from pathlib import Path

from ekf_slam_ros import datasets
import numpy as np
import pytest


def _flaser(ranges, pose, stamp, *, n=None) -> str:
    n = len(ranges) if n is None else n
    values = ' '.join(f'{r:.2f}' for r in ranges)
    x, y, th = pose
    return (f'FLASER {n} {values} {x} {y} {th} {x} {y} {th} {stamp:.6f} host '
            f'{stamp - 1000.0:.6f}\n')


def _mines_line(stamp_us: int, left: int, right: int, ranges_mm) -> str:
    tokens = [str(stamp_us), '14554', str(left), str(right)] + ['0'] * 20
    tokens += [str(int(r)) for r in ranges_mm] + ['0']
    return ' '.join(tokens) + '\n'


@pytest.fixture
def carmen_file(tmp_path: Path) -> Path:
    path = tmp_path / 'tiny.clf'
    lines = [
        '# a comment\n',
        'PARAM robot_width 0.5\n',
        _flaser([1.0, 81.83, 2.5, 81.9], (0.0, 0.0, 0.1), 1000.0),
        'ODOM 0 0 0 0 0 0 1000.05 host 0.05\n',
        _flaser([1.5, 1.6, 1.7, 1.8], (0.5, 0.2, 0.2), 1000.2),
        _flaser([1.5, 1.6], (0.5, 0.2, 0.2), 1000.25, n=4),   # too short
        _flaser([1.5, 1.6, 1.7, 1.8], (0.5, float('nan'), 0.2), 1000.3),   # non-finite
        'FLASER 4 1.0 abc 1.0 1.0 0 0 0 0 0 0 1000.3 host 0.3\n',   # not a number
        _flaser([1.0, 1.0, 1.0], (0.0, 0.0, 0.0), 1000.35),   # other beam count
        _flaser([3.0, 3.1, 3.2, 3.3], (0.7, 0.3, -0.4), 1000.1),   # backwards stamp
        'FLASER 4 1.0 1.0\n',   # cut off mid-line
        _flaser([1.5, 1.6, 1.7, 1.8], (0.5, 0.2, 0.2), -1.0),    # negative stamp
        _flaser([1.5, 1.6, 1.7, 1.8], (0.5, 0.2, 0.2), 1e30),    # beyond a ROS Time
    ]
    path.write_text(''.join(lines))
    return path


def test_carmen_synthetic(carmen_file: Path) -> None:
    log = datasets.read_carmen_log(carmen_file)
    assert len(log) == 3
    assert log.n_skipped == 7
    np.testing.assert_allclose(log.stamps, [1000.0, 1000.2, 1000.1])   # kept as recorded
    assert np.isinf(log.ranges[0, 1]) and np.isinf(log.ranges[0, 3])
    assert log.ranges[0, 0] == pytest.approx(1.0) and log.ranges[0, 2] == pytest.approx(2.5)
    np.testing.assert_allclose(log.odom[2], [0.7, 0.3, -0.4])
    assert log.angle_min == pytest.approx(-math.pi / 2)
    assert log.angle_increment == pytest.approx(math.pi / 4)
    assert log.range_min < 1.0 < log.range_max < datasets.CARMEN_NO_RETURN
    with pytest.raises(ValueError):
        log.stamps[0] = 0.0   # read-only arrays


def test_carmen_beam_count_is_the_one_most_lines_give(tmp_path: Path) -> None:
    path = tmp_path / 'garbled_first.clf'
    lines = [_flaser([1.0, 1.1, 1.2], (0.0, 0.0, 0.0), 999.0)]        # count garbled to 3
    lines += [_flaser([1.5, 1.6, 1.7, 1.8], (0.1 * k, 0.0, 0.0), 1000.0 + k) for k in range(5)]
    path.write_text(''.join(lines))
    log = datasets.read_carmen_log(path)
    assert len(log) == 5 and log.n_skipped == 1 and log.ranges.shape[1] == 4


def test_carmen_angle_convention() -> None:
    assert datasets.carmen_angle_increment(180) == pytest.approx(math.radians(1.0))
    assert datasets.carmen_angle_increment(181) == pytest.approx(math.radians(1.0))
    assert datasets.carmen_angle_increment(361) == pytest.approx(math.radians(0.5))
    with pytest.raises(ValueError):
        datasets.carmen_angle_increment(1)


def test_carmen_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match='missing.clf'):
        datasets.read_carmen_log(tmp_path / 'missing.clf')
    empty = tmp_path / 'empty.clf'
    empty.write_text('# nothing\nODOM 0 0 0 0 0 0 1.0 host 0.0\nFLASER 3 1 2\n')
    with pytest.raises(ValueError, match='no parseable FLASER or ROBOTLASER1'):
        datasets.read_carmen_log(empty)


def _robotlaser(ranges, pose, stamp, *, start=-math.pi / 2, res=math.pi / 180,
                max_range=81.9) -> str:
    values = ' '.join(f'{r:.2f}' for r in ranges)
    x, y, th = pose
    fov = res * (len(ranges) - 1)
    return (f'ROBOTLASER1 0 {start} {fov} {res} {max_range} 0.01 0 {len(ranges)} {values} 0 '
            f'{x} {y} {th} {x} {y} {th} 0.1 0.0 0.5 0.2 0.0 {stamp:.6f} host {stamp:.6f}\n')


def test_carmen_robotlaser_lines_when_there_is_no_flaser(tmp_path: Path) -> None:
    path = tmp_path / 'robot.clf'
    path.write_text(''.join([
        'ODOM 0 0 0 0 0 0 1000.0 host 0.0\n',
        _robotlaser([1.0, 81.9, 2.5, 2.6, 2.7], (0.0, 0.0, 0.1), 1000.0),
        _robotlaser([1.5, 1.6, 1.7, 1.8, 1.9], (0.5, 0.2, 0.2), 1000.2),
        _robotlaser([1.5, 1.6, 1.7, 1.8], (0.5, 0.2, 0.2), 1000.3),   # other beam count
        _robotlaser([1.5] * 5, (0.5, 0.2, 0.2), 1000.4, res=0.01),     # other resolution
        'ROBOTLASER1 0 -1.57 3.14 0.0174 81.9 0.01 0 5 1 2\n',          # cut off
    ]))
    log = datasets.read_carmen_log(path)
    assert len(log) == 2 and log.n_skipped == 3
    assert log.angle_min == pytest.approx(-math.pi / 2)
    assert log.angle_increment == pytest.approx(math.pi / 180)
    assert np.isinf(log.ranges[0, 1]) and log.ranges[0, 2] == pytest.approx(2.5)
    np.testing.assert_allclose(log.odom[1], [0.5, 0.2, 0.2])
    np.testing.assert_allclose(log.stamps, [1000.0, 1000.2])
    # A first line with a bad geometry or a negative remission count does not decide it.
    bad = tmp_path / 'bad_first.clf'
    negative = _robotlaser([1.0] * 5, (0.0, 0.0, 0.0), 999.5)
    negative = negative.replace(' 0 0.0 0.0 0.0 0.0', ' -3 0.0 0.0 0.0 0.0', 1)
    bad.write_text(_robotlaser([1.0] * 5, (0.0, 0.0, 0.0), 999.0, res=0.0) + negative
                   + path.read_text())
    log = datasets.read_carmen_log(bad)
    assert len(log) == 2 and log.n_skipped == 5
    assert log.angle_increment == pytest.approx(math.pi / 180)
    # FLASER lines win when a log has both.
    both = tmp_path / 'both.clf'
    both.write_text(path.read_text() + _flaser([1.0, 1.1, 1.2, 1.3], (0.0, 0.0, 0.0), 1001.0))
    assert datasets.read_carmen_log(both).n_beams == 4


def test_mines_synthetic(tmp_path: Path) -> None:
    path = tmp_path / 'exp.dat'
    ranges = np.full(datasets.MINES_N_BEAMS, 1500.0)
    ranges[0] = 0.0          # no return
    ranges[1] = 7.0          # URG error code
    ranges[2] = 20.0         # the shortest real range
    ranges[-1] = 5580.0
    lines = [
        _mines_line(361431443, 234835, 231727, ranges),
        _mines_line(361531443, 236835, 231727, ranges),
        '361631443 14554 1 2 0 0\n',                                   # too short
        _mines_line(361500000, 236835, 233727, ranges).replace('1500', 'x', 1),   # bad token
        _mines_line(361481443, 236835, 233727, ranges),                # backwards stamp
        _mines_line(-5, 236835, 233727, ranges),                       # negative stamp
        (_mines_line(361581443, 236835, 233727, ranges).rstrip('\n') + ' '
         + _mines_line(361681443, 236835, 233727, ranges)),           # two lines run together
    ]
    path.write_text(''.join(lines))
    log = datasets.read_mines_log(path)
    assert len(log) == 3 and log.n_skipped == 4
    np.testing.assert_allclose(log.stamps, [361.431443, 361.531443, 361.481443])
    assert log.ticks.dtype == np.int64
    np.testing.assert_array_equal(log.ticks[1], [236835, 231727])
    # 2000 ticks are exactly one wheel turn
    assert log.wheel_angles[1, 0] - log.wheel_angles[0, 0] == pytest.approx(2.0 * math.pi)
    assert log.wheel_angles[1, 1] == log.wheel_angles[0, 1]
    assert log.ranges.shape == (3, 682)
    assert np.isinf(log.ranges[0, 0]) and np.isinf(log.ranges[0, 1])
    assert log.ranges[0, 2] == pytest.approx(0.02)
    assert log.ranges[0, 3] == pytest.approx(1.5)
    assert log.ranges[0, -1] == pytest.approx(5.58) and log.ranges[0, -1] <= log.range_max
    assert log.angle_min == pytest.approx(math.radians(-120.0))
    # the URG-04LX's 1024-step resolution: 682 beams cover ~239.8 deg
    assert log.n_beams * log.angle_increment == pytest.approx(math.radians(239.765625))
    assert log.wheel_radius == 0.077 and log.wheel_separation == 0.33


def test_mines_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        datasets.read_mines_log(tmp_path / 'nope.dat')
    bad = tmp_path / 'bad.dat'
    bad.write_text('1 2 3\n\n')
    with pytest.raises(ValueError, match='no parseable'):
        datasets.read_mines_log(bad)


def test_relations_roundtrip(tmp_path: Path) -> None:
    path = tmp_path / 'r.relations'
    path.write_text('10.0 11.5 0.5 -0.1 0 0 0 0.25\n'
                    'garbage line\n'
                    '11.5 12.0 1.0 0.0 0.0 0.0 0.0 -3.0 extra\n'
                    '12.0 13.0 1.0\n')
    rel = datasets.read_relations(path)
    assert len(rel) == 2 and rel.n_skipped == 2
    np.testing.assert_allclose(rel.delta, [[0.5, -0.1, 0.25], [1.0, 0.0, -3.0]])
    out = tmp_path / 'copy.relations'
    datasets.write_relations(out, rel)
    again = datasets.read_relations(out)
    np.testing.assert_allclose(again.t1, rel.t1)
    np.testing.assert_allclose(again.t2, rel.t2)
    np.testing.assert_allclose(again.delta, rel.delta)
    inside = rel.within(11.0, 12.0)
    assert len(inside) == 1 and inside.t1[0] == 11.5


def test_real_intel(shared_datasets: Path) -> None:
    log = datasets.read_carmen_log(shared_datasets / 'intel_lab' / 'intel-1088s.clf')
    assert len(log) == 5505 and log.n_beams == 180 and log.n_skipped == 0
    assert int(np.count_nonzero(np.diff(log.stamps) < 0.0)) == 265
    assert log.stamps[-1] - log.stamps[0] == pytest.approx(1088.6, abs=0.05)
    finite = log.ranges[np.isfinite(log.ranges)]
    assert finite.min() >= log.range_min and finite.max() < log.range_max
    assert np.isinf(log.ranges).any()
    assert log.angle_max == pytest.approx(math.radians(89.0))
    assert np.all(np.isfinite(log.odom))


def test_real_mines(shared_datasets: Path) -> None:
    for name, n_scans, duration in (('exp1.dat', 756, 74.6), ('exp2.dat', 641, 63.2)):
        log = datasets.read_mines_log(shared_datasets / 'mines_paristech' / name)
        assert len(log) == n_scans and log.n_skipped == 0
        assert log.stamps[-1] - log.stamps[0] == pytest.approx(duration, abs=0.05)
        finite = log.ranges[np.isfinite(log.ranges)]
        assert finite.min() >= log.range_min and finite.max() <= log.range_max
        travel = np.abs(np.diff(log.wheel_angles, axis=0)).sum(axis=0) * log.wheel_radius
        driven = {'exp1.dat': 46.0, 'exp2.dat': 44.0}[name]   # README: ~46 m and ~44 m
        assert 0.5 * travel.sum() == pytest.approx(driven, rel=0.1)


def test_real_relations(shared_datasets: Path) -> None:
    rel = datasets.read_relations(shared_datasets / 'intel_lab' / 'intel.relations')
    assert len(rel) == 2984 and rel.n_skipped == 0
    assert np.all(np.abs(rel.delta[:, 2]) <= math.pi + 1e-6)
