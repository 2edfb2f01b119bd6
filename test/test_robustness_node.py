# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Bad input and faults at the node, over real DDS in an isolated rclpy Context.

The harness of test_node.py drives the node with a simulated 1 m run; here faults are mixed
into that stream (bad scans, encoder resets, odometry teleports, a bag played twice, a map
file that cannot be written) and each test asserts the node warned, kept going and still
ends where the robot is. Start-up errors are checked on the real executable. The slow soak
runs the node executable for 60 s and watches its resident memory and dropped scans.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
import subprocess
import sys
import time

from ekf_slam_ros import adapters, mapfile
from ekf_slam_ros.core.pipeline import ScanInput
from ekf_slam_ros.core.sim import SimConfig, simulate
from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.parameter import Parameter
from test_node import diag_values, final_pose, Harness, LEFT, RIGHT, robot_parameters
from visualization_msgs.msg import Marker

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def run():
    """Drive 1 m forward from the origin of the default world (5 scans/s, 50 Hz encoders)."""
    return simulate(SimConfig(waypoints=((1.2, 0.0),), loop=False, duration=10.0,
                              start_time=100.0), seed=3)


@pytest.fixture
def harness():
    h = Harness()
    yield h
    h.close()


def _start(harness: Harness, run, **extra):
    values = dict(robot_parameters(run), **extra)
    return harness.start(parameter_overrides=[Parameter(k, value=v)
                                              for k, v in values.items()])


def _odom_msg(stamp: float, pose) -> Odometry:
    msg = Odometry()
    msg.header.stamp.sec, msg.header.stamp.nanosec = adapters.sec_to_stamp(stamp)
    msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
    msg.pose.pose.position.x = float(pose[0])
    msg.pose.pose.position.y = float(pose[1])
    msg.pose.pose.orientation = adapters.quaternion_from_yaw(float(pose[2]))
    return msg   # covariance: all zeros, as many drivers send it


def _drive(harness: Harness, run, control) -> int:
    """
    Publish the run with ``control(i, step)`` giving the control messages of step i.

    ``control`` returns a list of (message, reaches_pipeline); scans are sent once the node
    has taken every control message that reaches the pipeline. Returns the scans sent.
    """
    sent = scans = 0
    start_calls = harness.control_calls
    before = len(harness.got['pose'])
    for i, step in enumerate(run.steps()):
        for msg, counted in control(i, step):
            (harness.odom_pub if isinstance(msg, Odometry) else harness.joint_pub).publish(msg)
            sent += int(counted)
        if step.ranges is None:
            continue
        assert harness.spin_until(lambda: harness.control_calls - start_calls >= sent)
        harness.scan_pub.publish(harness.scan_msg(step.stamp, step.ranges, run))
        scans += 1
        assert harness.spin_until(lambda: len(harness.got['pose']) - before >= scans)
    return scans


def _problems(harness: Harness) -> dict:
    msgs = harness.got['diagnostics']
    return diag_values(msgs[-1]) if msgs else {}


def _wait_for_problems(harness: Harness, wanted: dict) -> dict:
    """Spin until the diagnostics report at least the wanted counts; return the values."""
    def reached() -> bool:
        values = _problems(harness)
        return all(int(values.get(k, 0)) >= v for k, v in wanted.items())
    assert harness.spin_until(reached), _problems(harness)
    return _problems(harness)


def _close_to_truth(harness: Harness, run, tol: float = 0.05) -> None:
    np.testing.assert_allclose(final_pose(harness.got['pose'][-1])[:2], run.scan_poses[-1][:2],
                               atol=tol)


def test_bad_scans_are_warned_skipped_and_the_run_goes_on(harness, run, capfd):
    """NaN/inf/out-of-limit ranges, wrong frame, bad angle_max and intensities, bad geometry."""
    _start(harness, run, laser_frame='laser')
    t0 = 50.0
    harness.joint_pub.publish(adapters.joint_state_msg(t0, [LEFT, RIGHT], position=[0.0, 0.0]))
    assert harness.spin_until(lambda: harness.control_calls == 1)
    good = np.asarray(run.ranges[0], dtype=float)
    laden = good.copy()
    laden[::4] = np.nan
    laden[1::4] = np.inf
    laden[2::8] = 0.5 * run.range_min
    laden[6::8] = 10.0 * run.range_max
    wrong_frame = harness.scan_msg(t0 + 0.1, good, run)
    wrong_frame.header.frame_id = 'base_scan'
    odd = harness.scan_msg(t0 + 0.2, good, run)
    odd.intensities = [1.0, 2.0, 3.0]
    odd.angle_max = odd.angle_max + 1.0
    empty = harness.scan_msg(t0 + 0.3, [], run)
    many_turns = harness.scan_msg(t0 + 0.4, good, run)
    many_turns.angle_increment = -1.0
    flat = harness.scan_msg(t0 + 0.5, good, run)
    flat.angle_increment = 0.0
    absurd_min = harness.scan_msg(t0 + 0.6, good, run)
    absurd_min.angle_min = 1e12
    for msg in (harness.scan_msg(t0 + 0.05, laden, run), wrong_frame, odd, empty, many_turns,
                flat, absurd_min):
        harness.scan_pub.publish(msg)
        harness.spin_for(0.05)
    # The three good scans are ahead of the last control: out once the hold expires.
    values = _wait_for_problems(harness, {'problem: scan_frame': 1,
                                          'problem: scan_angle_max': 1,
                                          'skipped: scan_malformed': 4,
                                          'scans processed': 3})
    assert values['scans processed'] == '3'
    assert len(harness.got['pose']) == 3
    # The NaN-laden scan still saw the corridor walls.
    assert len(harness.got['scan_lines'][0].markers[0].points) >= 4
    # Each scan's lines are drawn in the frame of its points, the expected one or not.
    assert [m.markers[0].header.frame_id for m in harness.got['scan_lines'][:2]] == [
        'laser', 'base_scan']
    # Everything after goes through.
    harness.got['pose'].clear()
    n_scans = harness.drive(run)
    assert len(harness.got['pose']) == n_scans
    _close_to_truth(harness, run)
    err = capfd.readouterr().err
    assert "'base_scan'" in err and 'angle_max' in err and 'scan skipped' in err


def test_joint_state_faults(harness, run, capfd):
    """Velocities only, a zero stamp, an encoder reset mid-run, extra joints in any order."""
    # A reset is told from motion by speed: the 0.5 m jump back is beyond 1 m/s · 0.1 s.
    _start(harness, run, max_wheel_speed=1.0)
    reset_at = len(run.control_stamps) // 2
    offset = run.wheel_angles[reset_at - 1]

    def control(i, step):
        angles = step.wheel_angles - (offset if i >= reset_at else 0.0)
        msgs = [(adapters.joint_state_msg(step.stamp, ['caster', RIGHT, 'arm', LEFT],
                                          position=[0.3, angles[1], -1.0, angles[0]]), True)]
        if i % 10 == 5:
            msgs.append((adapters.joint_state_msg(0.0, [LEFT, RIGHT],
                                                  position=[1e3, 1e3]), True))
        return msgs
    n_scans = _drive(harness, run, control)
    assert n_scans == len(run.scan_stamps)
    _close_to_truth(harness, run)
    values = _wait_for_problems(harness, {'problem: wheel_jump': 1,
                                          'problem: wheel_bad_stamp': 10})
    assert int(values['problem: wheel_jump']) == 1
    assert 'encoder reset or wrap' in capfd.readouterr().err
    # Velocity-only joint states move the robot too (a second node, same stream as rates).
    harness.stop_node()
    harness.got['pose'].clear()
    node = _start(harness, run)
    dt = run.config.control_period
    rates = np.vstack([np.zeros(2), np.diff(run.wheel_angles, axis=0) / dt])
    n_scans = _drive(harness, run, lambda i, step: [(adapters.joint_state_msg(
        step.stamp, [LEFT, RIGHT], velocity=rates[i]), True)])
    _close_to_truth(harness, run, tol=0.1)
    assert node.pipeline.warning_counts == {}


def test_odometry_faults(harness, run, capfd):
    """Odometry with NaN poses, a lasting teleport, zero covariance: the robot is tracked."""
    _start(harness, run, control_source='odom')
    jump_at = len(run.control_stamps) // 3
    jump = np.array([5.0, -3.0, 0.0])

    def control(i, step):
        pose = step.true_pose + (jump if i >= jump_at else 0.0)
        msgs = [(_odom_msg(step.stamp, pose), True)]
        if i % 25 == 7:
            msgs.append((_odom_msg(step.stamp + 1e-3, [math.nan, 0.0, 0.0]), True))
        return msgs
    n_scans = _drive(harness, run, control)
    assert n_scans == len(run.scan_stamps)
    _close_to_truth(harness, run)
    values = _wait_for_problems(harness, {'problem: odom_jump': 1, 'problem: odom_nan': 10})
    assert int(values['problem: odom_jump']) == 1
    assert 'teleport' in capfd.readouterr().err


def test_bag_played_twice_restarts_cleanly(harness, run, capfd):
    """The clock jumps back (bag loop): reset with a message, path and markers restart."""
    _start(harness, run)
    n_scans = harness.drive(run)
    first_landmarks = harness.node.pipeline.filter.num_landmarks
    assert first_landmarks >= 3
    harness.got['landmarks'].clear()
    harness.got['pose'].clear()
    harness.got['path'].clear()
    assert harness.drive(run) == n_scans          # the same stamps again
    values = _wait_for_problems(harness, {'problem: clock_jump_back': 1})
    assert int(values['problem: clock_jump_back']) == 1
    _close_to_truth(harness, run)
    # The path holds the second pass only, not both passes stitched together.
    assert len(harness.got['path'][-1].poses) == n_scans
    assert harness.spin_until(lambda: any(m.action == Marker.DELETEALL
                                          for a in harness.got['landmarks'] for m in a.markers))
    assert abs(harness.node.pipeline.filter.num_landmarks - first_landmarks) <= 1
    assert 'the filter was reset' in capfd.readouterr().err


def test_duplicate_and_backward_stamps_are_absorbed(harness, run):
    """Every control message twice, then late scans (< 1 s old): warned, never a reset."""
    _start(harness, run)

    def control(i, step):
        msg = adapters.joint_state_msg(step.stamp, [LEFT, RIGHT], position=step.wheel_angles)
        return [(msg, True), (msg, True)]
    n_scans = _drive(harness, run, control)
    _close_to_truth(harness, run)
    last = harness.got['pose'][-1]
    before = len(harness.got['pose'])
    late = 0
    for j in range(1, 5):       # the last scans again, 0.2 s to 0.8 s older than the newest
        harness.scan_pub.publish(harness.scan_msg(run.scan_stamps[-1 - j], run.ranges[-1 - j],
                                                  run))
        late += 1
        assert harness.spin_until(lambda: len(harness.got['pose']) - before >= late)
    values = _wait_for_problems(harness, {'problem: scan_stamp_backwards': 4})
    assert 'problem: clock_jump_back' not in values
    assert values['scans processed'] == str(n_scans + late)
    assert 'problem: wheel_stamp_backwards' not in values     # duplicates are not backwards
    np.testing.assert_allclose(final_pose(harness.got['pose'][-1]), final_pose(last),
                               atol=0.02)


def test_save_map_failure_keeps_the_running_map(harness, run, tmp_path):
    """save_map into an unwritable place fails with a message; the map and node carry on."""
    blocker = tmp_path / 'not_a_folder'
    blocker.write_text('a file where the map folder should be')
    node = _start(harness, run, map_file=str(blocker / 'map.yaml'))
    harness.drive(run)
    x = node.pipeline.filter.x.copy()
    response = harness.call('/ekf_slam/save_map')
    assert not response.success and 'cannot save map' in response.message
    assert str(blocker) in response.message
    np.testing.assert_array_equal(node.pipeline.filter.x, x)
    assert not any(p.name.endswith('.tmp') for p in tmp_path.rglob('*'))
    # A good target works right after, and holds the running map.
    harness.stop_node()
    target = tmp_path / 'ok' / 'map.yaml'
    node = _start(harness, run, map_file=str(target))
    harness.drive(run, stamp_offset=20.0)
    assert harness.call('/ekf_slam/save_map').success
    saved = mapfile.load_map(target)
    assert len(saved['landmarks']) == node.pipeline.filter.num_landmarks >= 3


def _node_command() -> list[str]:
    script = Path(sys.executable).with_name('ekf_slam_node')
    return [str(script)] if script.exists() else [sys.executable, '-m', 'ekf_slam_ros.node']


@pytest.mark.parametrize('args, words', [
    (['-p', 'control_source:=imu'], ["'control_source'", 'joint_states', 'odom', "'imu'"]),
    (['-p', 'lines.min_line_points:=1'], ["'lines.min_line_points'", '>= 2']),
    (['-p', 'ekf.gate_confidence:=1.5'], ["'ekf.gate_confidence'", '1.5']),
    (['-p', 'wheel_separation:=abc'], ["'wheel_separation'", 'number', "'abc'"]),
    (['-p', 'publish_tf:=maybe'], ["'publish_tf'", 'bool']),
    (['-p', 'motion_noise_k:=.nan'], ["'motion_noise_k'", 'finite']),
    ('params_file', ["'path_max_length'", '>= 1']),
])
def test_invalid_parameters_stop_the_node_naming_them(args, words, tmp_path):
    """Representative invalid values (CLI and params file): exit 2, the name in the message."""
    if args == 'params_file':
        path = tmp_path / 'bad.yaml'
        path.write_text('ekf_slam:\n  ros__parameters:\n    path_max_length: 0\n')
        args = ['--params-file', str(path)]
    proc = subprocess.run(_node_command() + ['--ros-args', *args], env=dict(os.environ),
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert 'invalid parameter' in proc.stderr and 'Traceback' not in proc.stderr
    for word in words:
        assert word in proc.stderr


# --- Soak ------------------------------------------------------------------------------------

SOAK_SECONDS = 60.0
"""Length (s, wall time) of the soak."""

SOAK_MAX_RSS_GROWTH_MB = 15.0
"""Largest accepted growth of the node's resident memory after its warm-up (MB)."""


@pytest.mark.slow
def test_soak_node_for_a_minute(tmp_path):
    """The node executable for 60 s at 10 scans/s, 50 Hz encoders: RSS flat, no scan lost."""
    psutil = pytest.importorskip('psutil')
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import JointState, LaserScan

    sim_run = simulate(SimConfig(duration=SOAK_SECONDS + 5.0, scan_rate=10.0, start_time=100.0),
                       seed=11)
    robot = sim_run.config.robot
    cmd = _node_command() + ['--ros-args', '-p', f'wheel_radius:={robot.wheel_radius}',
                             '-p', f'wheel_separation:={robot.wheel_separation}',
                             '-p', f'motion_noise_k:={sim_run.config.encoder.k}',
                             '-p', 'diagnostics_period:=0.5', '-p', 'path_max_length:=200']
    log = (tmp_path / 'node.log').open('w')
    proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=log, stderr=subprocess.STDOUT)
    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    driver = rclpy.create_node('soak_driver', context=context)
    executor.add_node(driver)
    try:
        scan_pub = driver.create_publisher(LaserScan, '/scan', 10)
        joint_pub = driver.create_publisher(JointState, '/joint_states', 100)
        poses, diags = [], []
        driver.create_subscription(PoseWithCovarianceStamped, '/ekf_slam/pose',
                                   poses.append, 100)
        driver.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
        deadline = time.monotonic() + 30.0
        while not (scan_pub.get_subscription_count() and joint_pub.get_subscription_count()
                   and driver.count_publishers('/ekf_slam/pose')):
            assert time.monotonic() < deadline and proc.poll() is None, 'node did not start'
            executor.spin_once(timeout_sec=0.05)
        node = psutil.Process(proc.pid)
        rss: list[tuple[float, float]] = []
        # Discovery done both ways before the first scan (best effort drops early samples).
        settle = time.monotonic() + 1.0
        while time.monotonic() < settle:
            executor.spin_once(timeout_sec=0.05)
        start = time.monotonic()
        scans_sent = 0
        for step in sim_run.steps():
            due = start + (step.stamp - sim_run.control_stamps[0])
            if due - start > SOAK_SECONDS:
                break
            while time.monotonic() < due:
                executor.spin_once(timeout_sec=max(0.0, min(0.005, due - time.monotonic())))
            joint_pub.publish(adapters.joint_state_msg(step.stamp, [LEFT, RIGHT],
                                                       position=step.wheel_angles))
            if step.ranges is not None:
                scan_pub.publish(adapters.laser_scan_msg(ScanInput(
                    stamp=step.stamp, ranges=step.ranges, angle_min=sim_run.angle_min,
                    angle_increment=sim_run.angle_increment, range_min=sim_run.range_min,
                    range_max=sim_run.range_max, frame_id='laser')))
                scans_sent += 1
                if scans_sent % 50 == 0:
                    rss.append((time.monotonic() - start, node.memory_info().rss / 2**20))
            assert proc.poll() is None, 'the node died'

        def accounted() -> int:
            if not diags:
                return 0
            values = diag_values(diags[-1])
            return int(values['scans processed']) + int(values['scans skipped'])
        deadline = time.monotonic() + 15.0
        while (len(poses) < scans_sent or accounted() < scans_sent) and \
                time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert proc.poll() is None
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        executor.shutdown()
        driver.destroy_node()
        rclpy.try_shutdown(context=context)
    assert scans_sent >= 0.95 * SOAK_SECONDS * sim_run.config.scan_rate
    values = diag_values(diags[-1])
    got = {round(adapters.stamp_to_sec(p.header.stamp), 3) for p in poses}
    missing = sorted(set(np.round(sim_run.scan_stamps[:scans_sent], 3)) - got)
    assert values['scans processed'] == str(scans_sent), (values, missing)   # none dropped
    assert values['scans skipped'] == '0'
    assert len(poses) == scans_sent
    assert np.all(np.isfinite([final_pose(p) for p in poses]))
    warm = [mb for t, mb in rss if t > 15.0]
    growth = max(warm) - warm[0]
    report = ', '.join(f'{t:.0f} s: {mb:.1f} MB' for t, mb in rss)
    (tmp_path / 'rss.txt').write_text(report + '\n')
    print(f'node RSS {report}; growth after warm-up {growth:.1f} MB')
    assert growth < SOAK_MAX_RSS_GROWTH_MB, report
