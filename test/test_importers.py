# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Importers: small synthetic logs to rosbag2 and back, the CLI, and the bundled bags."""

from __future__ import annotations

import logging
import math
from pathlib import Path

from ekf_slam_ros import bagio, importers
from ekf_slam_ros.datasets import MINES_N_BEAMS, read_carmen_log, read_relations
from ekf_slam_ros.evaluation import relation_errors
import numpy as np
import pytest

CARMEN_STAMPS = [1000.000001, 1000.2, 1000.4, 1000.3, 1000.6, 1000.8]   # one goes backwards


def _write_carmen(path: Path) -> Path:
    lines = ['# synthetic\n']
    for k, stamp in enumerate(CARMEN_STAMPS):
        ranges = [1.0 + k, 81.83, 2.0, 3.5]
        pose = (0.1 * k, -0.05 * k, 0.2 * k - 0.3)
        lines.append('FLASER 4 ' + ' '.join(f'{r:.2f}' for r in ranges)
                     + ' {0} {1} {2} {0} {1} {2} '.format(*pose)
                     + f'{stamp:.6f} host {k * 0.2:.6f}\n')
    lines.append('FLASER 4 1.0 2.0\n')   # malformed
    path.write_text(''.join(lines))
    return path


def _write_mines(path: Path) -> Path:
    lines = []
    for k, stamp_us in enumerate([5_000_000, 5_100_000, 5_050_000, 5_200_000]):
        ranges = np.full(MINES_N_BEAMS, 1000 + 100 * k)
        ranges[:3] = [0, 7, 20]
        tokens = [str(stamp_us), '0', str(100 * k), str(-50 * k)] + ['0'] * 20
        tokens += [str(int(r)) for r in ranges] + ['0']
        lines.append(' '.join(tokens) + '\n')
    path.write_text(''.join(lines))
    return path


def _messages(bag: Path) -> list[tuple[str, int, object]]:
    return list(bagio.read_messages(bag))


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_carmen_roundtrip(tmp_path: Path, storage: str) -> None:
    log_path = _write_carmen(tmp_path / 'tiny.clf')
    bag = tmp_path / 'bag'
    summary = importers.import_carmen(log_path, bag, storage=storage)
    assert summary.counts == {'/odom': 6, '/scan': 6}
    assert summary.n_backwards == 1 and summary.n_skipped_lines == 1
    messages = _messages(bag)
    assert [topic for topic, _, _ in messages] == ['/odom', '/scan'] * 6   # line order kept
    records = [t for _, t, _ in messages]
    assert all(b > a for a, b in zip(records, records[1:]))            # strictly increasing
    scans = [m for topic, _, m in messages if topic == '/scan']
    odoms = [m for topic, _, m in messages if topic == '/odom']
    expected_ns = [round(s * 1e6) * 1000 for s in CARMEN_STAMPS]
    assert [bagio.header_ns(m) for m in scans] == expected_ns          # as recorded, backwards
    assert [bagio.header_ns(m) for m in odoms] == expected_ns
    scan = scans[3]
    assert scan.header.frame_id == 'laser'
    assert scan.angle_min == pytest.approx(-math.pi / 2)
    assert scan.angle_increment == pytest.approx(math.pi / 4)
    assert scan.angle_max == pytest.approx(scan.angle_min + 3 * scan.angle_increment)
    assert scan.scan_time > 0.0 and 0.0 < scan.time_increment * 4 < scan.scan_time
    ranges = np.asarray(scan.ranges)
    assert ranges[0] == pytest.approx(4.0) and np.isinf(ranges[1]) and ranges[1] > 0
    assert np.all(ranges[np.isfinite(ranges)] <= scan.range_max)
    odom = odoms[3]
    assert (odom.header.frame_id, odom.child_frame_id) == ('odom', 'base_link')
    np.testing.assert_allclose(bagio.pose_from_odometry(odom), [0.3, -0.15, 0.3], atol=1e-9)
    assert not np.any(np.asarray(odom.pose.covariance))


def test_mines_roundtrip(tmp_path: Path) -> None:
    bag = tmp_path / 'mines'
    summary = importers.import_mines(_write_mines(tmp_path / 'exp.dat'), bag)
    assert summary.counts == {'/joint_states': 4, '/scan': 4} and summary.n_backwards == 1
    messages = _messages(bag)
    assert [topic for topic, _, _ in messages] == ['/joint_states', '/scan'] * 4
    joints = [m for topic, _, m in messages if topic == '/joint_states']
    scans = [m for topic, _, m in messages if topic == '/scan']
    assert [bagio.header_ns(m) for m in joints] == [5_000_000_000, 5_100_000_000,
                                                    5_050_000_000, 5_200_000_000]
    assert list(joints[2].name) == ['wheel_left_joint', 'wheel_right_joint']
    np.testing.assert_allclose(joints[2].position, [200 / 2000 * 2 * math.pi,
                                                    -100 / 2000 * 2 * math.pi])
    ranges = np.asarray(scans[1].ranges)
    assert len(ranges) == MINES_N_BEAMS
    assert np.isinf(ranges[0]) and np.isinf(ranges[1]) and ranges[2] == pytest.approx(0.02)
    assert ranges[3] == pytest.approx(1.1)
    assert scans[1].angle_min == pytest.approx(math.radians(-120.0))
    assert scans[1].angle_increment == pytest.approx(2 * math.pi / 1024)
    custom = bagio.read_custom_data(bag)
    assert float(custom['ekf_slam_ros.wheel_radius']) == 0.077
    assert float(custom['ekf_slam_ros.wheel_separation']) == 0.33
    assert custom['ekf_slam_ros.control_source'] == 'joint_states'


def test_cut_and_relations(tmp_path: Path) -> None:
    log_path = _write_carmen(tmp_path / 'tiny.clf')
    rel_path = tmp_path / 'all.relations'
    rel_path.write_text('1000.200000 1000.400000 0.1 0 0 0 0 0.2\n'
                        '1000.000001 1000.400000 0.2 0 0 0 0 0.4\n'
                        '1000.300000 1000.400000 0.1 0 0 0 0 0.1\n'
                        '1000.400000 1000.800000 0.2 0 0 0 0 0.4\n')
    bag = tmp_path / 'cut'
    cut_rel = tmp_path / 'cut.relations'
    rc = importers.main(['carmen', str(log_path), str(bag), '--start', '0.1', '--duration',
                         '0.4', '--relations', str(rel_path), '--relations-out', str(cut_rel)])
    assert rc == 0
    # running-max clock 0, .2, .4, .4, .6, .8: [0.1, 0.5) keeps lines 1..3 incl. the backwards one
    stamps = [bagio.header_ns(m) * 1e-9 for t, _, m in _messages(bag) if t == '/scan']
    np.testing.assert_allclose(stamps, [1000.2, 1000.4, 1000.3])
    kept = read_relations(cut_rel)
    np.testing.assert_allclose(kept.t1, [1000.2, 1000.3])
    assert importers.cut_range(np.array([5.0, 6.0, 4.0, 7.0]), start=0.5) == (1, 4)
    # One garbled stamp 10 000 s ahead does not end a 3 s cut early nor move its start.
    stamps = np.arange(100.0, 110.0, 0.5)
    stamps[4] += 10_000.0
    assert importers.cut_range(stamps, duration=3.0) == (0, 6)
    assert importers.cut_range(stamps, start=4.0) == (8, 20)
    with pytest.raises(ValueError, match='holds no scan'):
        importers.cut_range(np.array([5.0, 6.0]), start=10.0)


def test_cli_errors(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR)
    assert importers.main(['carmen', str(tmp_path / 'missing.clf'), str(tmp_path / 'o')]) != 0
    assert 'missing.clf' in caplog.text
    assert not (tmp_path / 'o').exists()
    junk = tmp_path / 'junk.dat'
    junk.write_text('not a log\n')
    assert importers.main(['mines', str(junk), str(tmp_path / 'o')]) != 0
    assert 'no parseable' in caplog.text
    log_path = _write_carmen(tmp_path / 'tiny.clf')
    assert importers.main(['carmen', str(log_path), str(tmp_path / 'o')]) == 0
    assert importers.main(['carmen', str(log_path), str(tmp_path / 'o')]) != 0   # exists
    assert 'exists' in caplog.text
    assert importers.main(['carmen', str(log_path), str(tmp_path / 'o'), '--overwrite']) == 0
    with pytest.raises(SystemExit):
        importers.main(['carmen', str(log_path), str(tmp_path / 'p'), '--storage', 'rosbag'])


def test_sim_bag(tmp_path: Path) -> None:
    bag = tmp_path / 'sim'
    summary = importers.import_sim(bag, steps=101, seed=3, storage='sqlite3')
    assert summary.counts['/joint_states'] == 101 and summary.counts['/ground_truth'] == 101
    assert 1 <= summary.counts['/scan'] < 101
    messages = _messages(bag)
    gt = [m for t, _, m in messages if t == '/ground_truth']
    assert (gt[0].header.frame_id, gt[0].child_frame_id) == ('map', 'base_link')
    assert bagio.header_ns(gt[0]) == round(importers.SIM_START_TIME * 1e9)
    np.testing.assert_allclose(bagio.pose_from_odometry(gt[0]), 0.0, atol=1e-12)
    last_pose = bagio.pose_from_odometry(gt[-1])
    assert 0.1 < last_pose[0] < 0.5   # ~0.2 m/s for 2 s along the first leg
    # every scan follows the joint state and ground truth of the same stamp
    for k, (topic, _, msg) in enumerate(messages):
        if topic == '/scan':
            assert messages[k - 1][0] == '/ground_truth'
            assert bagio.header_ns(messages[k - 1][2]) == bagio.header_ns(msg)


@pytest.mark.parametrize('length', [['--duration', '1e9'], ['--steps', '100000000000']])
def test_sim_run_too_long_to_simulate_is_a_usage_error(tmp_path: Path, caplog, length) -> None:
    """A run of years is refused at once with the limit, not after running out of memory."""
    assert importers.main(['sim', str(tmp_path / 'sim'), *length]) == 2
    assert 'longer than 36000 s' in caplog.text
    assert not (tmp_path / 'sim').exists()


def test_perturbed_odometry_has_the_scale_and_noise_asked_for() -> None:
    """Scaled increments, and wheel-travel noise of the motion model's variance k·|Δs|."""
    from ekf_slam_ros.evaluation import relative_poses
    n, step, b = 20001, 0.01, 0.33
    straight = np.column_stack([step * np.arange(n), np.zeros(n), np.zeros(n)])
    turning = np.column_stack([np.zeros(n), np.zeros(n), 0.001 * np.arange(n)])
    assert importers.perturb_odometry(straight) == pytest.approx(straight, abs=1e-12)
    far = importers.perturb_odometry(straight, translation_scale=0.03)
    assert far[-1, 0] == pytest.approx(1.03 * straight[-1, 0], rel=1e-9)
    turned = importers.perturb_odometry(turning, rotation_scale=0.1)
    assert np.unwrap(turned[:, 2])[-1] == pytest.approx(1.1 * turning[-1, 2], rel=1e-9)
    k = 2e-3
    noisy = importers.perturb_odometry(straight, noise_k=k, wheel_separation=b, seed=1)
    steps = relative_poses(noisy[:-1], noisy[1:])
    # Each wheel travels 0.01 m a step: var(Δs) = k·(0.01 + 0.01)/4, var(Δθ) = k·0.02/b².
    assert np.var(steps[:, 0]) == pytest.approx(k * 2 * step / 4, rel=0.05)
    assert np.var(steps[:, 2]) == pytest.approx(k * 2 * step / b ** 2, rel=0.05)
    assert np.mean(steps[:, 0]) == pytest.approx(step, abs=1e-4)
    again = importers.perturb_odometry(straight, noise_k=k, wheel_separation=b, seed=1)
    np.testing.assert_array_equal(noisy, again)
    with pytest.raises(ValueError):
        importers.perturb_odometry(straight, noise_k=-1.0)


def test_bundled_bags(bags_dir: Path) -> None:
    """The bundled bags exist, stay small, and the Intel cut scores like its source log."""
    total = sum(bagio.bag_size(p) for p in bags_dir.iterdir() if p.is_dir())
    assert total < 20e6
    for name in ('mines_exp2', 'intel_cut', 'sim_loop'):
        assert (bags_dir / name / 'metadata.yaml').is_file(), name
    odom = [(bagio.header_ns(m) * 1e-9, bagio.pose_from_odometry(m))
            for _, _, m in bagio.read_messages(bags_dir / 'intel_cut', ['/odom'])]
    stamps = np.array([s for s, _ in odom])
    poses = np.array([p for _, p in odom])
    relations = read_relations(bags_dir / 'intel_cut.relations')
    score = relation_errors(stamps, poses, relations)
    assert len(relations) >= 100 and score.n_scored == len(relations)


def test_bundled_cut_matches_source(bags_dir: Path, shared_datasets: Path) -> None:
    log = read_carmen_log(shared_datasets / 'intel_lab' / 'intel-1088s.clf')
    scans = [m for _, _, m in bagio.read_messages(bags_dir / 'intel_cut', ['/scan'])]
    n = len(scans)
    stamps = np.array([bagio.header_ns(m) * 1e-9 for m in scans])
    np.testing.assert_allclose(stamps, log.stamps[:n], atol=1e-6)
    got = np.array([np.asarray(m.ranges) for m in scans[::50]])
    np.testing.assert_allclose(got, log.ranges[:n:50], atol=1e-5)
    relations = read_relations(bags_dir / 'intel_cut.relations')
    full = read_relations(shared_datasets / 'intel_lab' / 'intel.relations')
    inside = full.within(log.stamps[:n].min(), log.stamps[:n].max())
    assert len(relations) == len(inside)


def test_a_failed_write_leaves_no_bag_and_keeps_the_one_it_would_replace(tmp_path: Path) -> None:
    from ekf_slam_ros import bagio
    bag = tmp_path / 'bag'
    geometry = bagio.ScanGeometry(angle_min=-1.0, angle_increment=0.5, n_beams=5, range_min=0.1,
                                  range_max=5.0, scan_time=0.1, time_increment=0.0)
    scan = bagio.laser_scan(1_000_000_000, 'laser', geometry, np.ones(5))
    with pytest.raises(RuntimeError):
        with bagio.BagWriter(bag) as writer:
            writer.write('/scan', scan)
            raise RuntimeError('the log ended in garbage')
    assert not bag.exists() and list(tmp_path.iterdir()) == []
    with bagio.BagWriter(bag) as writer:
        writer.write('/scan', scan)
    before = sorted(p.name for p in bag.iterdir())
    with pytest.raises(RuntimeError):
        with bagio.BagWriter(bag, overwrite=True) as writer:
            raise RuntimeError('failed again')
    assert sorted(p.name for p in bag.iterdir()) == before and len(list(tmp_path.iterdir())) == 1
    with bagio.BagWriter(bag, overwrite=True) as writer:
        writer.write('/scan', scan)
        writer.write('/scan', scan)
    assert len(list(bagio.read_messages(bag, ['/scan']))) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bag']
