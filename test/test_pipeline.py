# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""The shared input path: control integration to scan stamps, time and input faults."""

from __future__ import annotations

import math

from ekf_slam_ros.core.ekf import EkfConfig
from ekf_slam_ros.core.measurement import predict_lines
from ekf_slam_ros.core.motion import wrap_angle
from ekf_slam_ros.core.pipeline import (CONTROL_FLOWING, MAX_HELD_SCANS, SCAN_HOLD, ScanInput,
                                        ScanResult, SlamConfig, SlamPipeline)
from ekf_slam_ros.core.sim import cast_rays, default_world, LaserConfig, simulate_scan
import numpy as np
import pytest

WHEEL_RADIUS = 0.05
SEPARATION = 0.4


def _config(**kw) -> SlamConfig:
    ekf = EkfConfig(wheel_separation=SEPARATION, motion_noise_k=1e-4)
    return SlamConfig(ekf=ekf, wheel_radius=WHEEL_RADIUS, **kw)


def _scan(stamp: float, pose=(0.0, 0.0, 0.0), **kw) -> ScanInput:
    laser = LaserConfig()
    ranges, _ = simulate_scan(np.asarray(pose, dtype=float), default_world(), laser,
                              np.random.default_rng(0))
    base = {'stamp': stamp, 'ranges': ranges, 'angle_min': laser.angle_min,
            'angle_increment': laser.angle_increment, 'range_min': laser.range_min,
            'range_max': laser.range_max, 'frame_id': 'laser'}
    base.update(kw)
    return ScanInput(**base)


def _straight_wheels(pipe: SlamPipeline, t0: float, t1: float, speed: float = 0.0,
                     rate: float = 100.0, *, turn_rate: float = 0.0) -> None:
    """
    Feed wheel angles from t0 to t1 of a robot at ``speed`` m/s, turning at ``turn_rate`` rad/s.

    Straight by default; speed 0 with a turn rate turns it in place.
    """
    for t in np.arange(t0, t1 + 1e-9, 1.0 / rate):
        centre = speed * (t - t0)
        half = 0.5 * SEPARATION * turn_rate * (t - t0)              # each wheel, m
        pipe.add_wheel_positions(float(t), (centre - half) / WHEEL_RADIUS,
                                 (centre + half) / WHEEL_RADIUS)


def test_scan_sees_the_pose_interpolated_at_its_own_stamp():
    """A scan between two wheel samples gets the motion up to its stamp, no more."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0))
    _straight_wheels(pipe, 1.0, 3.0, speed=0.2, rate=10.0)
    result = pipe.process_scan(_scan(2.05, pose=(0.21, 0.0, 0.0)))
    assert result is not None
    # The dead reckoning is exact for straight motion: 0.2 m/s * 1.05 s.
    assert result.odom_pose[0] == pytest.approx(0.21, abs=1e-9)
    assert abs(result.pose[0] - 0.21) < 0.05
    # What is left after the scan is applied at the next scan.
    result = pipe.process_scan(_scan(3.0, pose=(0.4, 0.0, 0.0)))
    assert result.odom_pose[0] == pytest.approx(0.4, abs=1e-9)
    assert not pipe.skipped


def test_odometry_source_moves_through_the_same_kinematics():
    """Odometry poses are turned into wheel travel and give the same motion."""
    pipe = SlamPipeline(_config(control_source='odom'))
    pipe.process_scan(_scan(1.0))
    for i in range(11):
        theta = 0.05 * i
        pipe.add_odometry(1.0 + 0.1 * i, np.array([0.3 * math.sin(theta), 0.3 * (
            1.0 - math.cos(theta)), theta]))
    result = pipe.process_scan(_scan(2.0))
    assert result.odom_pose == pytest.approx([0.3 * math.sin(0.5),
                                              0.3 * (1 - math.cos(0.5)), 0.5], abs=1e-9)
    # The filter followed the arc (the scan anchors it but cannot undo the motion).
    assert result.pose[2] == pytest.approx(0.5, abs=0.1)
    # Wheel input is ignored in odometry mode.
    pipe.add_wheel_positions(2.1, 100.0, 100.0)
    assert pipe.process_scan(_scan(2.2)) is None        # held: odometry may still come
    pipe.flush()
    (later,) = pipe.take_results()
    assert later.odom_pose[0] == pytest.approx(result.odom_pose[0])


def test_velocity_only_joint_states_are_integrated():
    """Without positions, wheel velocities are integrated (trapezoid)."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0))
    for t in np.arange(1.0, 2.0001, 0.01):
        pipe.add_wheel_velocities(float(t), 0.3 / WHEEL_RADIUS, 0.3 / WHEEL_RADIUS)
    result = pipe.process_scan(_scan(2.0))
    assert result.odom_pose[0] == pytest.approx(0.3, abs=1e-6)
    # Accelerating from rest to 0.6 m/s over 1 s at 10 Hz: the trapezoid rule is exact for
    # the ramp (0.3 m); a rectangle rule would give 0.27 or 0.33 m.
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0))
    for t in np.arange(1.0, 2.0001, 0.1):
        speed = 0.6 * (float(t) - 1.0)
        pipe.add_wheel_velocities(float(t), speed / WHEEL_RADIUS, speed / WHEEL_RADIUS)
    result = pipe.process_scan(_scan(2.0))
    assert result.odom_pose[0] == pytest.approx(0.3, abs=1e-9)


def test_positions_and_velocities_mixed_give_the_travelled_distance():
    """Samples whose positions were NaN come as velocities; positions stay the reference."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0))
    speed = 0.3 / WHEEL_RADIUS                                  # rad/s, 0.3 m/s
    for t in np.arange(1.0, 2.0001, 0.1):
        t = float(round(t, 6))
        if t in (1.2, 1.9):
            pipe.add_wheel_velocities(t, speed, speed)
        else:
            pipe.add_wheel_positions(t, speed * (t - 1.0), speed * (t - 1.0))
        if t == 1.9:
            # Its velocity sample integrates from the position at 1.8 (a fresh start: no
            # travel for that step), not from the velocity sample of 1.2 (0.21 m too far).
            at_19 = pipe.process_scan(_scan(1.9))
            assert 0.24 - 1e-9 <= at_19.odom_pose[0] <= 0.27
    result = pipe.process_scan(_scan(2.0))
    assert result.odom_pose[0] == pytest.approx(0.3, abs=1e-9)
    assert pipe.drain_warnings() == []


def test_small_stamp_regression_is_processed_at_the_newest_time():
    """A scan slightly older than the last one is used, with a warning, not dropped."""
    pipe = SlamPipeline(_config())
    assert pipe.process_scan(_scan(5.0)) is not None
    result = pipe.process_scan(_scan(4.7))
    assert result is not None and result.stamp == 4.7
    kinds = [w.kind for w in pipe.drain_warnings()]
    assert 'scan_stamp_backwards' in kinds
    assert pipe.drain_warnings() == []


@pytest.mark.parametrize('source', ['odom', 'joint_states'])
@pytest.mark.parametrize('offset', [-0.001, -0.01])
def test_stamps_going_back_with_a_scan_time_offset_keep_the_dead_reckoning_going(
        source, offset):
    """
    Control whose stamps were clamped belongs to the scan after it, even one taken earlier.

    As in the Intel log: each step is a control sample then a scan of the same stamp, and for
    ten steps the stamps lag behind the newest one. With a negative scan_time_offset the scans
    of that stretch are at the clamped time + offset, before the clamped control samples;
    they took none of them, and the dead reckoning stood still for the whole stretch.
    """
    pipe = SlamPipeline(_config(control_source=source, scan_time_offset=offset))
    speed = 0.2                                                   # m/s, 10 Hz steps
    for k in range(40):
        stamp = 1.0 + 0.1 * k
        if 20 <= k < 30:
            stamp = 1.0 + 0.1 * 19 - 0.01 * (k - 19)              # behind the newest stamp
        x = speed * 0.1 * k
        if source == 'odom':
            pipe.add_odometry(stamp, np.array([x, 0.0, 0.0]))
        else:
            pipe.add_wheel_positions(stamp, x / WHEEL_RADIUS, x / WHEEL_RADIUS)
        result = pipe.process_scan(_scan(stamp, pose=(x, 0.0, 0.0)))
        assert result is not None
        # Taken |offset| before its control sample: at most that much motion short of it.
        assert x - speed * abs(offset) - 1e-9 <= result.odom_pose[0] <= x + 1e-9, k
        assert abs(result.pose[0] - x) < 0.05, k
    assert pipe.warning_counts['scan_stamp_backwards'] == 10
    assert not pipe.skipped


def test_clock_jump_back_resets_instead_of_corrupting():
    """A bag played in a loop: the clock jumps back far, the filter restarts cleanly."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(100.0))
    _straight_wheels(pipe, 100.0, 101.0, speed=0.3)
    pipe.process_scan(_scan(101.0, pose=(0.3, 0.0, 0.0)))
    assert pipe.filter.pose[0] > 0.2
    # A scan 100 s back: one stale scan, or the first of a restarted clock? It waits.
    assert pipe.process_scan(_scan(1.0)) is None and pipe.waiting_samples == 1
    assert not pipe.warning_counts
    pipe.add_wheel_positions(1.0, 0.0, 0.0)             # the control went back too: a restart
    assert pipe.warning_counts['clock_jump_back'] == 1 and pipe.waiting_samples == 0
    (first,) = pipe.take_results()                      # the scan that waited, taken again
    assert first.stamp == 1.0 and first.pose == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert pipe.filter.pose == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)


@pytest.mark.parametrize('stale', ['scan', 'wheel'])
def test_one_stale_sample_far_back_is_dropped_and_the_map_kept(stale):
    """A second publisher, a device stamping from its boot: one sample 2 s old. No reset."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(100.0))
    _straight_wheels(pipe, 100.0, 101.0, speed=0.3)
    pipe.process_scan(_scan(101.0, pose=(0.3, 0.0, 0.0)))
    landmarks = pipe.filter.num_landmarks
    assert landmarks >= 3
    if stale == 'scan':
        assert pipe.process_scan(_scan(99.0)) is None
    else:
        pipe.add_wheel_positions(99.0, 0.0, 0.0)
    assert pipe.waiting_samples == 1
    for t in np.arange(101.01, 101.5 + 1e-9, 0.01):      # the clock goes on from before
        angle = 0.3 * (t - 100.0) / WHEEL_RADIUS
        pipe.add_wheel_positions(float(t), angle, angle)
    result = pipe.process_scan(_scan(101.5, pose=(0.45, 0.0, 0.0)))
    assert pipe.waiting_samples == 0 and 'clock_jump_back' not in pipe.warning_counts
    assert pipe.warning_counts['stamp_outlier'] == 1
    assert pipe.skipped == ({'scan_stamp_outlier': 1} if stale == 'scan' else {})
    assert pipe.filter.num_landmarks >= landmarks
    assert result.odom_pose[0] == pytest.approx(0.45, abs=1e-6)


def test_two_unrelated_stale_samples_are_no_restart():
    """A stale scan, a held scan of the old clock, then a stale wheel sample: still no reset."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(100.0))
    _straight_wheels(pipe, 100.0, 101.0, speed=0.3)
    pipe.process_scan(_scan(101.0, pose=(0.3, 0.0, 0.0)))
    landmarks = pipe.filter.num_landmarks
    pipe.process_scan(_scan(50.0))                               # stale: waits
    pipe.process_scan(_scan(101.02, pose=(0.306, 0.0, 0.0)))     # held for its control
    # Taking the held scan shows the stale scan for what it is: this one waits alone.
    pipe.add_wheel_positions(50.0, 0.0, 0.0)
    assert pipe.restarts == 0 and pipe.filter.num_landmarks >= landmarks
    for t in np.arange(101.03, 101.5 + 1e-9, 0.01):              # the old clock goes on
        angle = 0.3 * (t - 100.0) / WHEEL_RADIUS
        pipe.add_wheel_positions(float(t), angle, angle)
    result = pipe.process_scan(_scan(101.5, pose=(0.45, 0.0, 0.0)))
    assert pipe.restarts == 0 and 'clock_jump_back' not in pipe.warning_counts
    assert result.odom_pose[0] == pytest.approx(0.45, abs=1e-6)


def test_a_stale_sample_left_waiting_at_the_end_of_input_is_dropped():
    """Nothing came after it to decide: dropped as stale, counted, said."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(100.0))
    pipe.process_scan(_scan(101.0))
    assert pipe.process_scan(_scan(50.0)) is None and pipe.waiting_samples == 1
    pipe.flush()
    assert pipe.waiting_samples == 0 and pipe.skipped == {'scan_stamp_outlier': 1}
    assert pipe.scans_processed == 2 and pipe.warning_counts == {'stamp_outlier': 1}


def test_encoder_reset_is_ignored_with_a_warning():
    """A wheel position jumping back to zero (encoder reset) moves nothing."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0))
    _straight_wheels(pipe, 1.0, 3.0, speed=0.5)
    pipe.add_wheel_positions(3.01, 0.0, 0.0)          # reset after 1 m
    pipe.add_wheel_positions(3.02, 0.005 / WHEEL_RADIUS, 0.005 / WHEEL_RADIUS)
    result = pipe.process_scan(_scan(3.02, pose=(1.005, 0.0, 0.0)))
    assert pipe.warning_counts['wheel_jump'] == 1
    assert result.odom_pose[0] == pytest.approx(1.005, abs=1e-9)


def test_wheel_steps_between_scans_predict_as_one_step_at_a_time():
    """The composed prediction of a scan's wheel steps equals predict() per sample."""
    from ekf_slam_ros.core.ekf import EkfSlam
    pipe = SlamPipeline(_config())
    blind = np.full(360, np.inf)                        # scans that see nothing: pure motion
    pipe.process_scan(_scan(1.0, ranges=blind))
    reference = EkfSlam(_config().ekf)
    t = np.arange(1.01, 2.0, 0.01)
    left = np.cumsum(np.full(t.shape, 0.004)) / WHEEL_RADIUS
    right = np.cumsum(0.004 + 0.002 * np.sin(t)) / WHEEL_RADIUS
    left[50:] -= 40.0                                   # an encoder reset: 2 m back
    right[50:] -= 40.0
    for stamp, a_l, a_r in zip(t, left, right):
        pipe.add_wheel_positions(float(stamp), float(a_l), float(a_r))
    result = pipe.process_scan(_scan(float(t[-1]), ranges=blind))
    assert pipe.warning_counts['wheel_jump'] == 1
    # The reference: one predict() per sample, the reset sample moving nothing.
    travel = WHEEL_RADIUS * np.column_stack([left, right])
    steps = np.diff(travel, axis=0)
    steps[49] = 0.0
    for step in steps:
        if step.any():
            reference.predict(*step)
    np.testing.assert_allclose(result.pose, reference.pose, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.pose_cov, reference.P[:3, :3], rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(result.odom_pose, reference.pose, rtol=0, atol=1e-12)


@pytest.mark.parametrize('turn_rate', [0.0, 0.8])
@pytest.mark.parametrize('low', [-math.pi, 0.0])
def test_wheel_angles_reported_modulo_one_turn_are_unwrapped(turn_rate, low):
    """A driver giving each wheel's angle in (−π, π] or [0, 2π): wraps are turns, not jumps."""
    results = {}
    for wrapped in (False, True):
        pipe = SlamPipeline(_config())
        pipe.process_scan(_scan(1.0, ranges=np.full(360, np.inf)))
        for t in np.arange(1.0, 3.0 + 1e-9, 0.02):
            centre = 0.5 * (t - 1.0)                                  # 0.5 m/s
            half = 0.5 * SEPARATION * turn_rate * (t - 1.0)
            left, right = (centre - half) / WHEEL_RADIUS, (centre + half) / WHEEL_RADIUS
            if wrapped:
                left = low + (left - low) % (2.0 * math.pi)
                right = low + (right - low) % (2.0 * math.pi)
            pipe.add_wheel_positions(float(t), left, right)
        results[wrapped] = pipe.process_scan(_scan(3.0, ranges=np.full(360, np.inf)))
        assert not pipe.warning_counts, pipe.warning_counts
    # 1 m is more than three turns of a 5 cm wheel: every wrap was taken as the turn it is.
    assert results[True].odom_pose == pytest.approx(results[False].odom_pose, abs=1e-9)
    assert np.hypot(*results[True].odom_pose[:2]) > 0.85


@pytest.mark.parametrize('wrapped', [False, True])
def test_a_gap_in_the_wheel_readings_is_not_taken_for_a_wrap(wrapped):
    """A dropout of half a turn: the motion it is, for cumulative and for modulo angles."""
    speed, rate = 0.35, 30.0                  # m/s: 3.5 rad in 0.5 s for a 5 cm wheel
    stamps = [t for t in np.arange(1.0, 2.5 + 1e-9, 1.0 / rate) if not 1.2 < t < 1.7]
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0, ranges=np.full(360, np.inf)))
    for t in stamps:
        angle = speed * (t - 1.0) / WHEEL_RADIUS           # cumulative, from 0 at boot
        if wrapped:
            angle = (angle + math.pi) % (2.0 * math.pi) - math.pi
        pipe.add_wheel_positions(float(t), angle, angle)
    result = pipe.process_scan(_scan(stamps[-1], ranges=np.full(360, np.inf)))
    assert not pipe.warning_counts, pipe.warning_counts
    assert result.odom_pose[0] == pytest.approx(speed * (stamps[-1] - 1.0), abs=1e-9)


def _modulo(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@pytest.mark.parametrize('case', ['stop_then_silent', 'outlier_stamp', 'batched_stamps'])
def test_modulo_wheel_angles_gain_no_turn_that_did_not_happen(case):
    """A silent driver after a stop, one stamp far ahead, stamps 1 ms apart: no extra turn."""
    speed = 0.3                                            # 6 rad/s on a 5 cm wheel
    pipe = SlamPipeline(_config(), scan_hold=0.0)
    pipe.process_scan(_scan(1.0, ranges=np.full(360, np.inf)))
    samples = []
    if case == 'stop_then_silent':
        samples = [(1.0 + 0.01 * i, speed * 0.01 * i) for i in range(1, 101)]
        samples += [(5.0 + 0.01 * i, speed * 1.0) for i in range(50)]     # 3 s of silence
        travel = speed * 1.0
    elif case == 'outlier_stamp':
        samples = [(1.0 + 0.01 * i + (100.0 if i == 100 else 0.0), speed * 0.01 * i)
                   for i in range(1, 201)]
        travel = speed * 2.0
    else:
        # Sampled every 20 ms, delivered in pairs, the second stamped 1 ms after the first.
        samples = [(1.0 + 0.02 * i - (0.019 if i % 2 else 0.0), speed * 0.02 * i)
                   for i in range(101)]
        travel = speed * 2.0
    for stamp, distance in samples:
        angle = _modulo(distance / WHEEL_RADIUS)
        pipe.add_wheel_positions(stamp, angle, angle)
    result = pipe.process_scan(_scan(samples[-1][0] + 0.001, ranges=np.full(360, np.inf)))
    assert result.odom_pose[0] == pytest.approx(travel, abs=0.01)
    assert 'wheel_jump' not in pipe.warning_counts


def test_odometry_teleport_is_ignored_with_a_warning():
    """An odometry jump of metres in one message does not move the robot."""
    pipe = SlamPipeline(_config(control_source='odom'))
    pipe.process_scan(_scan(1.0))
    pipe.add_odometry(1.0, np.zeros(3))
    pipe.add_odometry(1.1, np.array([0.02, 0.0, 0.0]))
    pipe.add_odometry(1.2, np.array([5.02, 3.0, 1.0]))   # teleport
    pipe.add_odometry(1.3, np.array([5.02 + 0.02 * math.cos(1.0),
                                     3.0 + 0.02 * math.sin(1.0), 1.0]))
    result = pipe.process_scan(_scan(1.3, pose=(0.04, 0.0, 0.0)))
    assert pipe.warning_counts['odom_jump'] == 1
    assert result.odom_pose[:2] == pytest.approx([0.04, 0.0], abs=1e-9)
    assert wrap_angle(result.odom_pose[2]) == pytest.approx(0.0, abs=1e-9)
    # The odometry's own frame (its odom → base TF) jumped with it: map → odom is computed
    # against that pose, which the result gives as well.
    assert result.input_odom_pose == pytest.approx(
        [5.02 + 0.02 * math.cos(1.0), 3.0 + 0.02 * math.sin(1.0), 1.0], abs=1e-9)
    assert SlamPipeline(_config()).process_scan(_scan(1.0)).input_odom_pose is None


def test_input_odometry_pose_of_a_scan_held_over_an_odometry_reset():
    """A scan waiting for control when the driver resets its odometry: its own time's frame."""
    pipe = SlamPipeline(_config(control_source='odom'))
    t = 1.0
    for _ in range(30):
        pipe.add_odometry(t, np.array([10.0 + 0.5 * (t - 1.0), 0.0, 0.0]))   # 0.5 m/s from x 10
        t += 0.02
    assert pipe.process_scan(_scan(t + 0.005, ranges=np.full(360, np.inf))) is None   # held
    pipe.add_odometry(t + 0.02, np.zeros(3))        # the reset releases it
    (held,) = pipe.take_results()
    assert pipe.warning_counts['odom_jump'] == 1
    # The odometry read about 10.3 m then (the jump's own motion is not taken), not 0.
    assert held.input_odom_pose[0] == pytest.approx(10.0 + 0.5 * (t - 0.02 - 1.0), abs=1e-9)
    pipe.add_odometry(t + 0.04, np.array([0.01, 0.0, 0.0]))
    after = pipe.process_scan(_scan(t + 0.04, ranges=np.full(360, np.inf)))
    assert after.input_odom_pose == pytest.approx([0.01, 0.0, 0.0], abs=1e-9)


def test_odometry_yaw_snap_is_a_jump_even_on_a_narrow_base():
    """A 90° heading snap in place is 0.13 m of wheel travel on a 0.16 m base: a jump too."""
    narrow = SlamConfig(ekf=EkfConfig(wheel_separation=0.16, motion_noise_k=1e-4),
                        wheel_radius=WHEEL_RADIUS, control_source='odom')
    pipe = SlamPipeline(narrow)
    pipe.process_scan(_scan(1.0))
    for k in range(6):
        pipe.add_odometry(1.0 + 0.02 * k, np.array([0.002 * k, 0.0, 0.0]))
    pipe.add_odometry(1.12, np.array([0.012, 0.0, 0.5 * math.pi]))     # the snap
    pipe.add_odometry(1.14, np.array([0.012, 0.002, 0.5 * math.pi]))
    result = pipe.process_scan(_scan(1.14))
    assert pipe.warning_counts['odom_jump'] == 1
    assert result.odom_pose == pytest.approx([0.012, 0.0, 0.0], abs=1e-9)
    # A real turn of 1 rad/s passes.
    pipe = SlamPipeline(narrow)
    for k in range(20):
        pipe.add_odometry(1.0 + 0.02 * k, np.array([0.0, 0.0, 0.02 * k]))
    assert pipe.process_scan(_scan(1.38)).odom_pose[2] == pytest.approx(0.38, abs=1e-9)
    assert not pipe.warning_counts


@pytest.mark.parametrize('change, kind', [
    ({'angle_increment': 0.0}, 'scan_malformed'),
    ({'angle_increment': float('nan')}, 'scan_malformed'),
    ({'ranges': np.array([1.0])}, 'scan_malformed'),
    ({'range_min': 5.0, 'range_max': 1.0}, 'scan_malformed'),
    ({'angle_min': 100.0}, 'scan_malformed'),
    ({'stamp': 0.0}, 'scan_bad_stamp'),
    ({'stamp': float('nan')}, 'scan_bad_stamp'),
])
def test_malformed_scans_are_skipped_and_counted(change, kind):
    """Each malformed scan is skipped with a reason; the state is untouched; the next works."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0))
    x_before, p_before = pipe.filter.x.copy(), pipe.filter.P.copy()
    change = dict(change)
    assert pipe.process_scan(_scan(change.pop('stamp', 2.0), **change)) is None
    assert pipe.skipped[kind] == 1
    assert np.array_equal(pipe.filter.x, x_before) and np.array_equal(pipe.filter.P, p_before)
    assert pipe.process_scan(_scan(2.5)) is not None


def test_scan_time_offset_processes_the_scan_when_it_was_taken():
    """With scan_time_offset the control is integrated to stamp + offset, and so stamped."""
    rate = 1.0                                                       # rad/s
    results = {}
    for offset in (0.0, -0.067, 0.05):
        pipe = SlamPipeline(_config(scan_time_offset=offset))
        _straight_wheels(pipe, 1.0, 3.0, turn_rate=rate)
        first = pipe.process_scan(_scan(1.5, ranges=np.full(360, np.inf)))
        second = pipe.process_scan(_scan(2.5, ranges=np.full(360, np.inf)))
        assert first is not None and second is not None
        assert first.stamp == pytest.approx(1.5 + offset)
        assert second.stamp == pytest.approx(2.5 + offset)
        # Turning in place from t = 1: the heading at the time the scan was taken.
        assert second.odom_pose[2] == pytest.approx(rate * (1.5 + offset), abs=1e-9)
        assert second.pose[2] == pytest.approx(rate * (1.5 + offset), abs=1e-9)
        results[offset] = second
    assert not pipe.skipped
    # 67 ms at 1 rad/s is 3.8°: what a stamp that late costs when it is not corrected.
    assert results[0.0].pose[2] - results[-0.067].pose[2] == pytest.approx(0.067, abs=1e-9)


def test_scan_time_offset_decides_whether_a_scan_waits_for_control():
    """A scan waits for control up to the time it was taken, not up to its late stamp."""
    for offset, waits in ((0.0, True), (-0.067, False)):
        pipe = SlamPipeline(_config(scan_time_offset=offset))
        _straight_wheels(pipe, 1.0, 2.0, turn_rate=1.0)
        assert pipe.process_scan(_scan(1.5, ranges=np.full(360, np.inf))) is not None
        # Control has reached 2.0 s: a scan stamped 2.05 s was taken at 1.983 s.
        result = pipe.process_scan(_scan(2.05, ranges=np.full(360, np.inf)))
        assert (result is None) == waits
        if not waits:
            assert result.odom_pose[2] == pytest.approx(2.05 - 0.067 - 1.0, abs=1e-9)


@pytest.mark.parametrize('offset', [math.nan, math.inf, 1.5, -1.01])
def test_scan_time_offset_out_of_bounds_is_refused(offset):
    """An offset that is not a latency (not finite, or beyond ±1 s) is a configuration error."""
    with pytest.raises(ValueError, match='scan_time_offset'):
        _config(scan_time_offset=offset)


SWEEP = 0.2
"""Sweep (s) of the deskew tests' laser: 360 beams at 5 Hz, as a TurtleBot's LDS."""


def _turning_scan(stamp: float, t0: float, rate: float) -> ScanInput:
    """Sweep from stamp on, each beam from the pose of a robot turning in place since t0."""
    laser = LaserConfig()
    dt = SWEEP / laser.n_beams
    walls = default_world().segments
    ranges = np.array([cast_rays(np.zeros(2), np.array([rate * (stamp + i * dt - t0) + a]),
                                 walls)[0] for i, a in enumerate(laser.beam_angles())])
    return _scan(stamp, ranges=ranges, time_increment=dt)


def _line_errors(result: ScanResult, truth: np.ndarray) -> np.ndarray:
    """Angle error (rad) of each line of a result against the nearest true line."""
    z_hat, _, _ = predict_lines(result.odom_pose, truth)
    return np.array([np.min(np.abs(wrap_angle(z_hat[:, 0] - a)) + 10.0 * np.abs(z_hat[:, 1] - r))
                     for a, r in zip(result.lines.alpha, result.lines.r)])


@pytest.mark.parametrize('source', ['joint_states', 'odom'])
def test_deskew_takes_every_beam_from_the_pose_at_its_time(source):
    """Turning in place at 1.5 rad/s, a 0.2 s sweep ends 17° further: corrected, no error."""
    rate = 1.5
    truth = default_world().lines()
    errors = {}
    for deskew in (True, False):
        pipe = SlamPipeline(_config(deskew=deskew, control_source=source))
        if source == 'odom':
            for t in np.arange(1.0, 2.5 + 1e-9, 0.01):
                pipe.add_odometry(float(t), np.array([0.0, 0.0, wrap_angle(rate * (t - 1.0))]))
        else:
            _straight_wheels(pipe, 1.0, 2.5, turn_rate=rate)
        result = pipe.process_scan(_turning_scan(2.0, 1.0, rate))
        assert result is not None and len(result.lines) >= 3
        # The scan's own time is its first beam's: the pose is there.
        assert result.odom_pose[2] == pytest.approx(wrap_angle(rate * 1.0), abs=1e-9)
        errors[deskew] = _line_errors(result, truth)
        assert pipe.scans_deskewed == int(deskew)
    assert errors[False].max() > np.radians(5.0), np.degrees(errors[False])
    assert errors[True].max() < 1e-3, errors[True]
    # Standing still there is nothing to correct (and no cost for it).
    pipe = SlamPipeline(_config())
    _straight_wheels(pipe, 1.0, 2.5)
    assert pipe.process_scan(_turning_scan(2.0, 1.0, 0.0)) is not None
    assert pipe.scans_deskewed == 0


def test_deskew_waits_for_control_to_the_end_of_the_sweep():
    """The scan is held until control reaches its last beam, not only its stamp."""
    for deskew in (True, False):
        pipe = SlamPipeline(_config(deskew=deskew))
        _straight_wheels(pipe, 1.0, 2.1, turn_rate=1.0)
        # Control is at 2.1 s; the sweep runs from 2.0 to 2.2 s.
        result = pipe.process_scan(_turning_scan(2.0, 1.0, 1.0))
        assert (result is None) == deskew
        if deskew:
            half = 0.5 * SEPARATION * 1.0 * (2.2 - 1.0) / WHEEL_RADIUS
            pipe.add_wheel_positions(2.2, -half, half)    # the turn goes on to 2.2 s
            assert [r.stamp for r in pipe.take_results()] == [2.0]
            assert pipe.scans_deskewed == 1


@pytest.mark.parametrize('time_increment', [-1e-4, math.nan, 0.01])
def test_deskew_with_an_implausible_time_increment_takes_the_scan_from_one_pose(
        time_increment):
    """Negative, NaN, or a 3.6 s sweep: a warning, and the scan is used as if taken at once."""
    pipe = SlamPipeline(_config())
    _straight_wheels(pipe, 1.0, 3.0, turn_rate=1.0)
    scan = _turning_scan(2.0, 1.0, 0.0)
    result = pipe.process_scan(ScanInput(**{**scan.__dict__, 'time_increment': time_increment}))
    assert result is not None
    assert pipe.scans_deskewed == 0
    assert [w.kind for w in pipe.drain_warnings()] == ['scan_time_increment']


def test_deskew_ignores_control_faster_than_the_wheels():
    """Control samples bunched in time (a clamped stamp) cannot be the sweep's motion."""
    pipe = SlamPipeline(_config())
    _straight_wheels(pipe, 1.0, 2.0, speed=0.2, rate=10.0)
    # 0.5 m more within 1 ms: 500 m/s, far above max_wheel_speed.
    pipe.add_wheel_positions(2.001, 0.7 / WHEEL_RADIUS, 0.7 / WHEEL_RADIUS)
    pipe.add_wheel_positions(2.4, 0.78 / WHEEL_RADIUS, 0.78 / WHEEL_RADIUS)
    result = pipe.process_scan(_turning_scan(1.95, 1.0, 0.0))
    assert result is not None
    assert (pipe.scans_deskewed, pipe.scans_not_deskewed) == (0, 1)


def test_an_upside_down_laser_gives_the_lines_of_the_upright_one():
    """Turned over, beam i looks along −(angle_min + i·increment): mirrored back, same lines."""
    upright = _scan(1.0, pose=(0.3, 0.2, 0.4))
    n = upright.ranges.size
    assert upright.angle_min == 0.0 and n * upright.angle_increment == pytest.approx(2 * math.pi)
    mirrored = ScanInput(**{**upright.__dict__, 'ranges': upright.ranges[(-np.arange(n)) % n]})
    results = {}
    for flag, scan in ((False, upright), (True, mirrored), (False, mirrored)):
        result = SlamPipeline(_config(laser_upside_down=flag)).process_scan(scan)
        order = np.lexsort((result.lines.r, result.lines.alpha))
        results[flag, scan is upright] = np.column_stack([result.lines.alpha,
                                                          result.lines.r])[order]
    np.testing.assert_allclose(results[True, False], results[False, True], atol=1e-9)
    # Taken for upright, the mirrored scan is another room.
    assert results[False, False].shape != results[False, True].shape or not np.allclose(
        results[False, False], results[False, True], atol=1e-3)


def test_all_no_return_scan_is_processed_with_no_lines():
    """A scan with only NaN/inf is a valid scan that sees nothing."""
    pipe = SlamPipeline(_config())
    ranges = np.full(360, np.inf)
    ranges[::3] = np.nan
    result = pipe.process_scan(_scan(1.0, ranges=ranges))
    assert result is not None and len(result.lines) == 0


def test_bad_control_values_are_skipped():
    """Skip NaN wheel angles or odometry and a zero stamp: give warnings and no motion."""
    pipe = SlamPipeline(_config())
    pipe.add_wheel_positions(1.0, 0.0, 0.0)
    pipe.add_wheel_positions(1.1, float('nan'), 1.0)
    pipe.add_wheel_positions(0.0, 1.0, 1.0)
    assert pipe.warning_counts['wheel_nan'] == 1
    assert pipe.warning_counts['wheel_bad_stamp'] == 1
    assert pipe.process_scan(_scan(1.2)) is None         # held: control may still come
    pipe.flush()
    (result,) = pipe.take_results()
    assert result.odom_pose == pytest.approx([0.0, 0.0, 0.0])
    odom = SlamPipeline(_config(control_source='odom'))
    odom.add_odometry(1.0, np.array([np.nan, 0.0, 0.0]))
    assert odom.warning_counts['odom_nan'] == 1


def test_expected_laser_frame_mismatch_warns_but_processes():
    """A scan in another frame than configured is still used, with a warning."""
    pipe = SlamPipeline(_config(laser_frame='base_scan'))
    assert pipe.process_scan(_scan(1.0, frame_id='laser')) is not None
    assert pipe.warning_counts['scan_frame'] == 1


def test_map_to_odom_composes_to_the_estimate():
    """map→odom ⊕ odom→base equals the map-frame pose (REP-105)."""
    from ekf_slam_ros.core.motion import compose_pose
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(1.0))
    for i, t in enumerate(np.arange(1.0, 2.0001, 0.01)):
        pipe.add_wheel_positions(float(t), 0.2 * i * 0.01 / WHEEL_RADIUS,
                                 0.3 * i * 0.01 / WHEEL_RADIUS)
    result = pipe.process_scan(_scan(2.0, pose=(0.25, 0.0, 0.25)))
    composed = compose_pose(pipe.map_to_odom(), result.odom_pose)
    assert composed == pytest.approx(result.pose, abs=1e-9)


def _feed_control(pipe: SlamPipeline, source: str, t: float, speed: float) -> None:
    """Feed one control sample of a robot driving straight at ``speed`` m/s since t = 1 s."""
    travel = speed * (t - 1.0)
    if source == 'positions':
        pipe.add_wheel_positions(t, travel / WHEEL_RADIUS, travel / WHEEL_RADIUS)
    elif source == 'velocities':
        pipe.add_wheel_velocities(t, speed / WHEEL_RADIUS, speed / WHEEL_RADIUS)
    else:
        pipe.add_odometry(t, np.array([travel, 0.0, 0.0]))


def _drive_with_outlier(source: str, outlier: str | None, *, future: float = 1000.0):
    """Drive 0.1 m/s for 3 s, scans at 5 Hz; one control or scan stamp +``future`` s at 2 s."""
    pipe = SlamPipeline(_config(control_source='odom' if source == 'odom' else 'joint_states'))
    results = []
    for k in range(301):
        t = 1.0 + 0.01 * k
        stamp = t + future if outlier == 'control' and k == 100 else t
        _feed_control(pipe, source, stamp, 0.1)
        if k % 20 == 0:
            stamp = t + future if outlier == 'scan' and k == 100 else t
            results.append(pipe.process_scan(_scan(stamp, pose=(0.1 * (t - 1.0), 0.0, 0.0))))
    return pipe, results


@pytest.mark.parametrize('source', ['positions', 'velocities', 'odom'])
@pytest.mark.parametrize('outlier', ['control', 'scan'])
def test_far_future_outlier_stamp_keeps_the_map_and_pose(source, outlier):
    """One stamp far ahead, then the old clock again: an outlier, dropped; no reset."""
    reference, expected = _drive_with_outlier(source, None)
    assert not reference.warning_counts
    pipe, results = _drive_with_outlier(source, outlier)
    assert all(r is not None for r in results)
    assert pipe.warning_counts == {'stamp_outlier': 1}
    message = pipe.drain_warnings()[0].message
    assert 'outlier' in message and 'dropped' in message
    # The map was not lost: every scan was used and the landmarks are those of the clean run.
    assert pipe.scans_processed == reference.scans_processed == len(results)
    assert pipe.filter.num_landmarks == reference.filter.num_landmarks >= 3
    assert results[-1].odom_pose == pytest.approx(expected[-1].odom_pose, abs=1e-6)
    assert results[-1].odom_pose[0] == pytest.approx(0.3, abs=1e-6)
    assert pipe.filter.pose == pytest.approx(reference.filter.pose, abs=1e-3)


def test_clock_that_stays_ahead_then_jumps_back_still_resets():
    """A forward jump confirmed by further samples is real: going back later is a restart."""
    pipe = SlamPipeline(_config())
    for t in (1.0, 1.2, 1.4):
        pipe.process_scan(_scan(t))
    for t in (50.0, 50.2, 50.4, 50.6, 50.8):        # the new clock goes on
        pipe.process_scan(_scan(t))
    # Back again, for good: after more than OUTLIER_MAX_RUN scans on it, a restart.
    for t in (1.6, 1.8, 2.0, 2.2):
        assert pipe.process_scan(_scan(t)) is None
    assert [r.stamp for r in pipe.take_results()] == [1.6, 1.8, 2.0, 2.2]
    assert pipe.warning_counts == {'clock_jump_back': 1}
    assert pipe.filter.scan_index == 4


def test_after_an_outlier_the_clock_from_before_goes_on_or_restarts():
    """After a far-future stamp: a little older than the one before it goes on; far, restarts."""
    pipe = SlamPipeline(_config())
    for t in (10.0, 10.2, 10.4):
        pipe.process_scan(_scan(t))
    pipe.process_scan(_scan(500.0))
    assert pipe.process_scan(_scan(10.3)) is not None          # a small regression: goes on
    assert pipe.warning_counts == {'stamp_outlier': 1} and pipe.filter.scan_index == 5
    pipe.process_scan(_scan(500.0))
    for t in (1.0, 1.2, 1.4, 1.6):                             # far back: they wait, then
        assert pipe.process_scan(_scan(t)) is None             # the fourth makes it a restart
    assert [r.stamp for r in pipe.take_results()] == [1.0, 1.2, 1.4, 1.6]
    assert pipe.warning_counts['clock_jump_back'] == 1


def _late_control_run(order: str):
    """
    Drive 0.2 m/s, wheels at 100 Hz, scans at 5 Hz; each scan sent before or after its wheels.

    With ``order == 'scan_first'`` every scan arrives before the wheel samples stamped up to
    10 ms before it (a ROS executor taking one message per subscription per cycle).
    """
    pipe = SlamPipeline(_config())
    results = []
    stamps = 1.0 + 0.01 * np.arange(301)
    pending = []
    for k, t in enumerate(stamps):
        angle = 0.2 * (t - 1.0) / WHEEL_RADIUS
        pending.append((float(t), angle))
        if k % 20 == 10:
            scan = _scan(float(t) + 0.005, pose=(0.2 * (t + 0.005 - 1.0), 0.0, 0.0))
            if order == 'scan_first':
                kept = pending[-1:]
                for s, a in pending[:-1]:
                    pipe.add_wheel_positions(s, a, a)
                    results += pipe.take_results()
                result = pipe.process_scan(scan)
                assert result is None and pipe.held_scans == 1
                pending = kept
            else:
                for s, a in pending:
                    pipe.add_wheel_positions(s, a, a)
                pending = []
                result = pipe.process_scan(scan)
            results += pipe.take_results() + ([result] if result is not None else [])
    for s, a in pending:
        pipe.add_wheel_positions(s, a, a)
        results += pipe.take_results()
    pipe.flush()
    results += pipe.take_results()
    return pipe, results


def test_scan_before_earlier_control_is_held_until_control_reaches_it():
    """A scan delivered before the wheel samples up to its stamp waits for them: exact pose."""
    in_order, expected = _late_control_run('control_first')
    late, results = _late_control_run('scan_first')
    assert not late.warning_counts and not late.skipped
    assert [r.stamp for r in results] == [r.stamp for r in expected]
    for got, want in zip(results, expected):
        # Interpolated at the scan's own stamp, as if the control had come first.
        assert got.odom_pose == pytest.approx(want.odom_pose, abs=1e-12)
        assert got.odom_pose[0] == pytest.approx(0.2 * (got.stamp - 1.0), abs=1e-9)
        assert got.frame_id == 'laser'
    np.testing.assert_allclose(late.filter.x, in_order.filter.x, atol=1e-12)


def test_held_scans_are_bounded_in_number_and_data_time():
    """Control that stops: held scans go out with what is there, in order, never lost."""
    hold = 0.2
    assert hold < SCAN_HOLD <= CONTROL_FLOWING
    pipe = SlamPipeline(_config(), scan_hold=hold)
    pipe.add_wheel_positions(1.0, 0.0, 0.0)
    assert pipe.process_scan(_scan(1.1)) is None
    assert pipe.process_scan(_scan(1.2)) is None
    assert pipe.take_results() == []
    # A scan more than the hold after the oldest held one: that one waited long enough.
    assert pipe.process_scan(_scan(1.1 + hold + 0.05)) is None
    assert [r.stamp for r in pipe.take_results()] == [1.1]
    assert pipe.held_scans == 2
    pipe.release_expired(1.2 + hold - 0.01)         # not yet
    assert pipe.held_scans == 2
    pipe.release_expired(10.0)                      # the node's clock moved on
    assert [r.stamp for r in pipe.take_results()] == pytest.approx([1.2, 1.35])
    # Never more than MAX_HELD_SCANS at once.
    pipe.add_wheel_positions(2.0, 0.0, 0.0)
    for k in range(1, 6):
        assert pipe.process_scan(_scan(2.0 + 0.01 * k)) is None
        assert pipe.held_scans <= MAX_HELD_SCANS
    assert len(pipe.take_results()) == 5 - MAX_HELD_SCANS
    pipe.flush()
    assert len(pipe.take_results()) == MAX_HELD_SCANS and pipe.held_scans == 0
    assert not pipe.warning_counts and pipe.scans_processed == 8


def test_scan_is_not_held_without_recent_control():
    """No control within CONTROL_FLOWING s of the scan (laser only, or stopped): no waiting."""
    pipe = SlamPipeline(_config())
    assert pipe.process_scan(_scan(1.0)) is not None              # no control at all
    pipe.add_wheel_positions(1.0, 0.0, 0.0)
    assert pipe.process_scan(_scan(1.0 + CONTROL_FLOWING + 0.1)) is not None
    # The same with the hold switched off.
    off = SlamPipeline(_config(), scan_hold=0.0)
    off.add_wheel_positions(1.0, 0.0, 0.0)
    assert off.process_scan(_scan(1.1)) is not None


def test_clock_restart_processes_held_scans_of_the_old_run_first():
    """Control jumping back (bag loop) releases the held scans before the reset."""
    pipe = SlamPipeline(_config())
    _straight_wheels(pipe, 100.0, 101.0, speed=0.3)
    assert pipe.process_scan(_scan(101.05, pose=(0.3, 0.0, 0.0))) is None
    pipe.add_wheel_positions(1.0, 0.0, 0.0)                     # waits: stale, or a restart?
    assert pipe.held_scans == 1 and pipe.waiting_samples == 1
    assert pipe.process_scan(_scan(1.0)) is None                # the scans' clock too: restart
    old, new = pipe.take_results()
    assert old.stamp == 101.05 and old.odom_pose[0] == pytest.approx(0.3, abs=1e-9)
    assert new.stamp == 1.0 and new.pose == pytest.approx([0.0, 0.0, 0.0])
    assert pipe.warning_counts == {'clock_jump_back': 1}
    assert pipe.held_scans == 0 and pipe.filter.pose == pytest.approx([0.0, 0.0, 0.0])


def test_rejected_velocity_sample_does_not_touch_the_clock():
    """A too-fast velocity sample with an old stamp is skipped without resetting the filter."""
    pipe = SlamPipeline(_config())
    pipe.process_scan(_scan(10.0))
    for t in (10.0, 10.1, 10.2):
        pipe.add_wheel_velocities(t, 1.0, 1.0)
    pipe.add_wheel_velocities(2.0, 1e6, 1e6)
    assert pipe.warning_counts['wheel_jump'] == 1
    assert pipe.warning_counts['clock_jump_back'] == 0
    pipe.add_wheel_velocities(10.3, 1.0, 1.0)
    assert pipe.warning_counts['wheel_stamp_backwards'] == 0
