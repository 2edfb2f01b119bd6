# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Bad input at the pipeline level: every case is warned about, skipped or absorbed, never fatal.

Complements test_pipeline.py (malformed scan geometry, clock jumps, encoder resets, teleports),
test_lines.py (degenerate and random ranges) and test_ekf.py (non-finite lines and travel):
the cases here are the rest of the README's robustness catalogue, property-based tests of
whole input streams, and a static check that no input is ever evaluated or unpickled.
"""

from __future__ import annotations

import ast
from collections import Counter
import math
from pathlib import Path

from ekf_slam_ros import adapters
from ekf_slam_ros.core import pipeline as pipeline_module
from ekf_slam_ros.core.ekf import EkfConfig
from ekf_slam_ros.core.lines import extract_lines, Lines
from ekf_slam_ros.core.pipeline import ScanInput, SlamConfig, SlamPipeline
from ekf_slam_ros.core.sim import default_world, LaserConfig, simulate_scan
from hypothesis import given, HealthCheck, settings, strategies as st
from nav_msgs.msg import Odometry
import numpy as np
import pytest

WHEEL_RADIUS = 0.05
SEPARATION = 0.4
LASER = LaserConfig()
PACKAGE = Path(__file__).resolve().parents[1] / 'ekf_slam_ros'


def _config(**kw) -> SlamConfig:
    mode = kw.pop('mode', 'mapping')
    ekf = EkfConfig(wheel_separation=SEPARATION, motion_noise_k=1e-4, mode=mode,
                    candidate_confirmations=1)
    return SlamConfig(ekf=ekf, wheel_radius=WHEEL_RADIUS, **kw)


def _ranges(pose=(0.0, 0.0, 0.0), seed: int = 0) -> np.ndarray:
    ranges, _ = simulate_scan(np.asarray(pose, dtype=float), default_world(), LASER,
                              np.random.default_rng(seed))
    return ranges


def _scan(stamp: float, ranges=None, **kw) -> ScanInput:
    base = {'stamp': stamp, 'ranges': _ranges() if ranges is None else ranges,
            'angle_min': LASER.angle_min, 'angle_increment': LASER.angle_increment,
            'range_min': LASER.range_min, 'range_max': LASER.range_max, 'frame_id': 'laser'}
    base.update(kw)
    return ScanInput(**base)


def _mapped_pipeline(**kw) -> SlamPipeline:
    """Return a pipeline that has mapped the default world from the origin."""
    pipe = SlamPipeline(_config(**kw))
    for i in range(3):
        assert pipe.process_scan(_scan(1.0 + 0.2 * i)) is not None
    assert pipe.filter.num_landmarks >= 3
    pipe.drain_warnings()
    return pipe


def assert_state_sane(pipe: SlamPipeline) -> None:
    """Assert x and P are finite and P is symmetric positive semi-definite."""
    x, P = pipe.filter.x, pipe.filter.P
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))
    assert np.array_equal(P, P.T) or np.allclose(P, P.T, rtol=0.0, atol=1e-12)
    if P.size:
        assert np.linalg.eigvalsh(P).min() >= -1e-9 * max(np.trace(P), 1e-12)


def _lines_equal(a: Lines, b: Lines) -> bool:
    return (len(a) == len(b) and np.allclose(a.alpha, b.alpha, atol=1e-12)
            and np.allclose(a.r, b.r, atol=1e-12))


# --- LaserScan -------------------------------------------------------------------------------


def test_out_of_limit_ranges_are_exactly_no_returns():
    """Beams below range_min or at or above range_max are no returns (same lines as NaN)."""
    clean = _ranges()
    rng = np.random.default_rng(4)
    bad = rng.random(clean.size) < 0.25
    junk = rng.choice([0.0, -1.0, 0.5 * LASER.range_min, LASER.range_max, 2.0 * LASER.range_max,
                       1e9],
                      size=int(bad.sum()))
    noisy, holes = clean.copy(), clean.copy()
    noisy[bad] = junk
    holes[bad] = np.nan
    a = extract_lines(noisy, LASER.angle_min, LASER.angle_increment, LASER.range_min,
                      LASER.range_max)
    b = extract_lines(holes, LASER.angle_min, LASER.angle_increment, LASER.range_min,
                      LASER.range_max)
    assert len(a) >= 3 and _lines_equal(a, b)
    pipe = _mapped_pipeline()
    result = pipe.process_scan(_scan(2.0, noisy))
    assert result is not None and len(result.report.matched) >= 3
    assert not pipe.skipped


def test_infinite_range_max_is_accepted():
    """range_max = +inf (some drivers, simulators) is a valid scan, not a malformed one."""
    pipe = _mapped_pipeline()
    result = pipe.process_scan(_scan(2.0, range_max=math.inf))
    assert result is not None and len(result.lines) >= 3
    assert not pipe.skipped
    assert pipe.process_scan(_scan(2.2, range_max=math.nan)) is None
    assert pipe.skipped['scan_malformed'] == 1


@pytest.mark.parametrize('angle_max, warns', [
    (None, False),                                                    # not given
    (LASER.angle_min + (LASER.n_beams - 1) * LASER.angle_increment, False),  # the last beam
    (LASER.angle_min + LASER.n_beams * LASER.angle_increment, False),        # off by one beam
    (LASER.angle_min + (LASER.n_beams + 20) * LASER.angle_increment, True),  # inconsistent
    (-LASER.angle_min, True),
    (math.nan, True),
])
def test_inconsistent_angle_max_warns_and_beams_follow_the_increment(angle_max, warns):
    """angle_max is only checked: the beams are placed by angle_min and angle_increment."""
    reference = _mapped_pipeline().process_scan(_scan(2.0))
    pipe = _mapped_pipeline()
    result = pipe.process_scan(_scan(2.0, angle_max=angle_max))
    assert result is not None
    assert _lines_equal(result.lines, reference.lines)
    np.testing.assert_array_equal(result.pose, reference.pose)
    assert (pipe.warning_counts['scan_angle_max'] == 1) == warns
    if warns:
        message = pipe.drain_warnings()[-1].message
        assert 'angle_max' in message and str(LASER.n_beams) in message


def test_scan_message_with_mismatched_intensities_and_angle_max():
    """A LaserScan whose intensities and angle_max disagree with its ranges is still used."""
    msg = adapters.laser_scan_msg(_scan(2.0))
    msg.intensities = [1.0] * 7
    msg.angle_max = msg.angle_max + 0.5
    scan = adapters.scan_input(msg)
    assert scan.ranges.size == LASER.n_beams and scan.angle_max == pytest.approx(msg.angle_max)
    pipe = _mapped_pipeline()
    assert pipe.process_scan(scan) is not None
    assert set(pipe.warning_counts) == {'scan_angle_max'}


def test_negative_increment_gives_the_same_estimate():
    """An upside-down laser (angle_increment < 0, beams reversed) gives the same filter."""
    forward, reverse = SlamPipeline(_config()), SlamPipeline(_config())
    for i, pose in enumerate([(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.1, 0.0, 0.0)]):
        ranges = _ranges(pose, seed=i)
        last = LASER.angle_min + (ranges.size - 1) * LASER.angle_increment
        for pipe in (forward, reverse):
            travel = 0.1 / WHEEL_RADIUS if i == 2 else 0.0
            pipe.add_wheel_positions(1.0 + i, travel, travel)
        a = forward.process_scan(_scan(1.0 + i, ranges))
        b = reverse.process_scan(_scan(1.0 + i, ranges[::-1], angle_min=last,
                                       angle_increment=-LASER.angle_increment))
        assert a is not None and b is not None
    np.testing.assert_allclose(reverse.filter.x, forward.filter.x, atol=1e-9)
    assert forward.filter.num_landmarks >= 3
    assert not reverse.skipped and not reverse.warning_counts


@pytest.mark.parametrize('change', [
    {'angle_min': 1e300}, {'angle_min': -math.inf}, {'angle_min': -7.0},
    {'angle_increment': 1.0},          # 360 beams of 1 rad: many turns
    {'angle_increment': -1e-300},      # all beams along one ray
    {'angle_increment': 1e-7}, {'angle_increment': -0.0},
    {'range_min': -1.0}, {'range_min': math.inf}, {'range_max': 0.0},
    {'ranges': np.array([])}, {'ranges': np.ones((2, 180))},
])
def test_absurd_scan_geometry_is_skipped_and_the_state_untouched(change):
    """Each absurd geometry: None, a scan_malformed count, no change, the next scan works."""
    pipe = _mapped_pipeline()
    x, P = pipe.filter.x.copy(), pipe.filter.P.copy()
    assert pipe.process_scan(_scan(2.0, **change)) is None
    assert pipe.skipped == {'scan_malformed': 1}
    assert 'scan skipped' in pipe.drain_warnings()[-1].message
    np.testing.assert_array_equal(pipe.filter.x, x)
    np.testing.assert_array_equal(pipe.filter.P, P)
    assert pipe.process_scan(_scan(2.2)) is not None


# --- JointState and Odometry ------------------------------------------------------------------


def test_encoder_wrap_is_ignored_and_motion_continues():
    """An int32 tick counter wrapping (position jumps from +big to −big) moves nothing."""
    pipe = _mapped_pipeline()
    wrap = 2.0 ** 31 / 4096 * 2.0 * math.pi   # rad of a 4096-tick encoder at the wrap
    step = 0.002 / WHEEL_RADIUS               # 2 mm per 10 ms sample: 0.2 m/s
    angles = [wrap - 0.5 * step + k * step for k in range(50)]
    angles = [a if a < wrap else a - 2.0 * wrap for a in angles]
    for k, angle in enumerate(angles):
        pipe.add_wheel_positions(2.0 + 0.01 * k, angle, angle)
    result = pipe.process_scan(_scan(2.0 + 0.01 * 49, _ranges((0.098, 0.0, 0.0))))
    assert pipe.warning_counts['wheel_jump'] == 1
    assert result.odom_pose[0] == pytest.approx(49 * 0.002 - 0.002, abs=1e-6)
    assert_state_sane(pipe)


def test_odometry_with_zero_covariance_and_bad_quaternion():
    """Odometry covariance is not used (all zeros is fine); a NaN quaternion is refused."""
    pipe = SlamPipeline(_config(control_source='odom'))
    pipe.process_scan(_scan(1.0))
    for k in range(11):
        msg = Odometry()
        msg.header.stamp.sec, msg.header.stamp.nanosec = adapters.sec_to_stamp(1.0 + 0.1 * k)
        msg.pose.pose.position.x = 0.01 * k
        msg.pose.pose.orientation.w = 1.0
        msg.pose.covariance = [0.0] * 36
        pipe.add_odometry(*adapters.odom_pose(msg))
    bad = Odometry()
    bad.header.stamp.sec = 3
    bad.pose.pose.orientation.w = math.nan
    pipe.add_odometry(*adapters.odom_pose(bad))
    result = pipe.process_scan(_scan(2.0, _ranges((0.1, 0.0, 0.0))))
    assert result.odom_pose == pytest.approx([0.1, 0.0, 0.0], abs=1e-9)
    assert pipe.warning_counts == {'odom_nan': 1}
    assert_state_sane(pipe)


# --- Time -----------------------------------------------------------------------------------


def test_duplicate_stamps_are_harmless():
    """Duplicate control stamps and a repeated scan stamp: no warning, no division by zero."""
    pipe = _mapped_pipeline()
    for t in (2.0, 2.0, 2.1, 2.1, 2.1, 2.2):
        angle = (t - 2.0) * 0.2 / WHEEL_RADIUS
        pipe.add_wheel_positions(t, angle, angle)
    first = pipe.process_scan(_scan(2.1, _ranges((0.02, 0.0, 0.0))))
    again = pipe.process_scan(_scan(2.1, _ranges((0.02, 0.0, 0.0), seed=1)))
    assert first is not None and again is not None
    np.testing.assert_array_equal(first.odom_pose, again.odom_pose)
    assert first.odom_pose[0] == pytest.approx(0.02, abs=1e-9)
    assert not pipe.warning_counts and not pipe.skipped
    assert_state_sane(pipe)


def test_scan_older_than_the_last_processed_one_is_clamped_not_reordered():
    """A late scan is used at the newest time: the motion is never integrated backwards."""
    pipe = _mapped_pipeline()
    for k in range(21):
        angle = 0.01 * k * 0.2 / WHEEL_RADIUS
        pipe.add_wheel_positions(2.0 + 0.01 * k, angle, angle)
    newest = pipe.process_scan(_scan(2.2, _ranges((0.04, 0.0, 0.0))))
    late = pipe.process_scan(_scan(2.1, _ranges((0.02, 0.0, 0.0))))
    assert late is not None and late.stamp == 2.1
    np.testing.assert_array_equal(late.odom_pose, newest.odom_pose)
    assert pipe.warning_counts == {'scan_stamp_backwards': 1}
    assert_state_sane(pipe)


def test_bag_loop_in_localization_keeps_the_fixed_map():
    """The clock jumping back restarts the pose; in localization mode the map is kept."""
    mapper = _mapped_pipeline()
    pipe = SlamPipeline(_config(mode='localization'))
    pipe.filter.load_map_dict(mapper.filter.to_map_dict())
    landmarks = pipe.filter.landmarks.copy()
    assert pipe.process_scan(_scan(100.0)) is not None
    # The bag starts over: the first scans back wait; the fourth makes it a restart.
    for t in (1.0, 1.2, 1.4, 1.6):
        assert pipe.process_scan(_scan(t)) is None
    assert len(pipe.take_results()) == 4
    assert pipe.warning_counts['clock_jump_back'] == 1
    assert 'fixed map is kept' in pipe.drain_warnings()[0].message
    np.testing.assert_allclose(pipe.filter.landmarks, landmarks, atol=1e-6)
    assert len(pipe.process_scan(_scan(1.8)).report.matched) >= 3
    # In mapping mode the restart is a clean reset (see test_pipeline.py): an empty map.
    for t in (100.0, 100.2, 100.4, 100.6, 100.8):            # a clock that went on ahead
        mapper.process_scan(_scan(t))
    for t in (1.0, 1.2, 1.4, 1.6):                           # and starts over
        mapper.process_scan(_scan(t))
    assert mapper.warning_counts['clock_jump_back'] == 1
    assert mapper.filter.num_landmarks >= 3                  # mapped again from these scans
    assert mapper.filter.scan_index == 4


def test_control_on_another_clock_than_the_scans_is_reported():
    """Joint states in wall time, scans in sim time: said, not silently a robot standing still."""
    pipe = _mapped_pipeline()
    wall = 1.7e9
    for k in range(20):
        pipe.add_wheel_positions(wall + 0.01 * k, 0.01 * k, 0.01 * k)
    result = pipe.process_scan(_scan(2.0))
    assert result is not None
    assert pipe.warning_counts == {'control_ahead_of_scan': 1}
    assert 'different clocks' in pipe.drain_warnings()[0].message
    # Control just after the scan (normal jitter) is not reported.
    pipe = _mapped_pipeline()
    pipe.add_wheel_positions(2.05, 0.0, 0.0)
    assert pipe.process_scan(_scan(2.0)) is not None
    assert not pipe.warning_counts


@pytest.mark.parametrize('skew, reported', [
    (0.0, False), (0.05, False), (-0.3, True), (0.7, True)])
def test_a_lasting_clock_offset_between_control_and_scans_is_reported(skew, reported):
    """
    Control stamped ``skew`` s off the scans' clock (computers without NTP) is said.

    At 50 Hz control and 10 Hz scans, each scan arriving after the control of its time:
    the newest control stamp at a scan's arrival leads it by ``skew`` (+ one control
    period at most). A lag beyond 0.1 s or a lead beyond 0.5 s, the median of 20 scans,
    is reported once per 20 scans; a few tens of ms of driver latency is not.
    """
    window = pipeline_module.CONTROL_LEAD_WINDOW
    pipe = SlamPipeline(_config(), scan_hold=0.0)
    ranges = _ranges()
    for k in range(2 * window + 5):
        t = 1.0 + 0.1 * k
        for j in range(5):
            pipe.add_wheel_positions(t - 0.08 + 0.02 * j + skew, 0.0, 0.0)
        assert pipe.process_scan(_scan(t, ranges)) is not None
    assert pipe.control_lead == pytest.approx(skew, abs=1e-9)
    warnings = [w for w in pipe.drain_warnings() if w.kind == 'control_clock_offset']
    assert len(warnings) == (2 if reported else 0)
    if skew < 0:
        assert 'control arrives 0.300 s behind the scans' in warnings[0].message
    elif reported:
        assert 'control is 0.700 s ahead of each scan' in warnings[0].message


def test_control_that_stops_is_not_taken_for_a_clock_offset():
    """Control for 1 s, then scans only (a driver died): no clock advice; slow odometry neither."""
    window = pipeline_module.CONTROL_LEAD_WINDOW
    ranges = _ranges()
    pipe = SlamPipeline(_config(), scan_hold=0.0)
    for k in range(3 * window):
        t = 1.0 + 0.1 * k
        if k < 10:
            for j in range(5):
                pipe.add_wheel_positions(t - 0.08 + 0.02 * j, 0.0, 0.0)
        pipe.process_scan(_scan(t, ranges))
    assert pipe.warning_counts['control_clock_offset'] == 0
    assert pipe.control_lead == pytest.approx(0.0, abs=1e-9)
    # Control at half the scan rate, on one clock: each scan after new control leads by 5 ms.
    pipe = SlamPipeline(_config(), scan_hold=0.0)
    for k in range(3 * window):
        t = 1.0 + 0.1 * k
        if k % 2 == 0:
            pipe.add_wheel_positions(t, 0.0, 0.0)
        pipe.process_scan(_scan(t + 0.005, ranges))
    assert pipe.warning_counts['control_clock_offset'] == 0
    assert pipe.control_lead == pytest.approx(-0.005, abs=1e-9)


@pytest.mark.parametrize('skew, reported', [(0.0, False), (-0.1, False), (-0.3, True)])
def test_slow_control_on_the_scans_clock_is_not_taken_for_a_clock_offset(skew, reported):
    """
    Odometry at 5 Hz, scans at 5 Hz 0.15 s after each sample: control lags by up to one interval.

    The newest control at a scan's arrival is 0.15 s older than the scan, legitimately (the
    next sample is due 0.05 s later); only a lag beyond 0.1 s more than the control's own
    interval (0.2 s) is reported.
    """
    window = pipeline_module.CONTROL_LEAD_WINDOW
    ranges = _ranges()
    pipe = SlamPipeline(_config(), scan_hold=0.0)
    for k in range(2 * window + 5):
        t = 1.0 + 0.2 * k
        pipe.add_wheel_positions(t + skew, 0.0, 0.0)
        pipe.process_scan(_scan(t + 0.15, ranges))
    assert pipe.control_lead == pytest.approx(skew - 0.15, abs=1e-9)
    assert (pipe.warning_counts['control_clock_offset'] > 0) == reported


def test_control_buffer_is_bounded_without_scans():
    """Hours of encoder data without a scan (laser down) do not pile up in memory."""
    limit = pipeline_module.MAX_BUFFERED_CONTROL
    buffered, eager = SlamPipeline(_config()), SlamPipeline(_config())
    n = 3 * limit
    t = 1.0 + 0.01 * np.arange(n)
    left = np.cumsum(np.full(n, 0.002)) / WHEEL_RADIUS
    right = np.cumsum(np.full(n, 0.0021)) / WHEEL_RADIUS
    for k in range(n):
        buffered.add_wheel_positions(float(t[k]), float(left[k]), float(right[k]))
        assert len(buffered._track.samples) <= limit
    # Integrating early gives the same estimate as a scan after every sample would.
    for k in range(n):
        eager.add_wheel_positions(float(t[k]), float(left[k]), float(right[k]))
        if k % 997 == 0:
            eager._integrate_to(float(t[k]))
    a = buffered.process_scan(_scan(float(t[-1]), np.full(LASER.n_beams, np.inf)))
    b = eager.process_scan(_scan(float(t[-1]), np.full(LASER.n_beams, np.inf)))
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)
    np.testing.assert_allclose(a.pose_cov, b.pose_cov, rtol=1e-9, atol=1e-15)
    assert a.odom_pose[:2] == pytest.approx(b.odom_pose[:2], abs=1e-9)
    assert math.hypot(*a.odom_pose[:2]) > 5.0      # 60 m driven on a circle of 8 m radius


# --- Property-based: any stream of inputs -----------------------------------------------------

_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
_STAMP_STEP = st.one_of(st.floats(-0.05, 0.2), st.sampled_from([0.0, -5.0, math.nan, -1e9]))
_OPS = st.lists(st.one_of(
    st.tuples(st.just('wheel'), _STAMP_STEP, st.one_of(st.floats(-1e6, 1e6), _ANY_FLOAT),
              st.floats(-1e6, 1e6)),
    st.tuples(st.just('velocity'), _STAMP_STEP, st.one_of(st.floats(-200.0, 200.0),
                                                          _ANY_FLOAT), st.floats(-50.0, 50.0)),
    st.tuples(st.just('odom'), _STAMP_STEP, st.one_of(st.floats(-1e6, 1e6), _ANY_FLOAT),
              st.floats(-10.0, 10.0)),
    st.tuples(st.just('scan'), _STAMP_STEP, st.integers(0, 2**31), st.floats(0.0, 1.0)),
), min_size=1, max_size=40)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=_OPS, source=st.sampled_from(['joint_states', 'odom']))
def test_any_input_stream_never_raises_or_corrupts(ops, source):
    """Random control and scan streams (NaN, inf, huge, backwards): finite, PSD, no raise."""
    pipe = SlamPipeline(_config(control_source=source))
    stamp = 10.0
    results, n_scans = [], 0
    for kind, step, a, b in ops:
        stamp = stamp + step if math.isfinite(step) else step
        if kind == 'wheel':
            pipe.add_wheel_positions(stamp, a, b)
        elif kind == 'velocity':
            pipe.add_wheel_velocities(stamp, a, b)
        elif kind == 'odom':
            pipe.add_odometry(stamp, np.array([a, b, a * 1e-3]))
        else:
            rng = np.random.default_rng(a)
            ranges = _ranges((b, 0.5 * b, 3.0 * b), seed=a)
            ranges[rng.random(ranges.size) < b] = rng.choice([np.nan, np.inf, -1.0, 0.0])
            before = sum(pipe.skipped.values())
            processed = pipe.scans_processed
            result = pipe.process_scan(_scan(stamp, ranges))
            n_scans += 1
            if result is None:
                # Skipped; held until control reaches its stamp; waiting for a jump back of
                # the clock to be decided; or taken again at once, as a restart's first.
                assert (sum(pipe.skipped.values()) == before + 1 or pipe.held_scans > 0
                        or pipe.waiting_samples > 0 or pipe.scans_processed > processed)
        results.extend(pipe.take_results())     # held scans released by this call come first
        if kind == 'scan' and result is not None:
            results.append(result)
        if not math.isfinite(stamp):
            stamp = 10.0
        assert_state_sane(pipe)
        assert np.all(np.isfinite(pipe.map_to_odom()))
    pipe.flush()
    results.extend(pipe.take_results())
    # Every scan was processed exactly once or skipped with a reason; none was lost in a hold.
    assert len(results) == pipe.scans_processed
    assert pipe.scans_processed + sum(pipe.skipped.values()) == n_scans
    assert_state_sane(pipe)
    for warning in pipe.drain_warnings():
        assert warning.kind and warning.message


@settings(max_examples=80, deadline=None)
@given(ranges=st.lists(st.one_of(st.floats(0.0, 10.0), _ANY_FLOAT), min_size=0, max_size=300),
       angle_min=_ANY_FLOAT, increment=_ANY_FLOAT, range_min=_ANY_FLOAT, range_max=_ANY_FLOAT,
       angle_max=st.one_of(st.none(), _ANY_FLOAT), stamp=_ANY_FLOAT)
def test_any_scan_message_is_used_or_skipped_with_a_reason(ranges, angle_min, increment,
                                                           range_min, range_max, angle_max,
                                                           stamp):
    """A scan with arbitrary fields: processed, or skipped with a counted reason, never raises."""
    pipe = _mapped_pipeline()
    x, P = pipe.filter.x.copy(), pipe.filter.P.copy()
    scan = ScanInput(stamp=stamp, ranges=np.array(ranges, dtype=float), angle_min=angle_min,
                     angle_increment=increment, range_min=range_min, range_max=range_max,
                     frame_id='laser', angle_max=angle_max)
    result = pipe.process_scan(scan)
    assert_state_sane(pipe)
    if result is None:
        assert sum(pipe.skipped.values()) == 1
        kinds = {w.kind for w in pipe.drain_warnings()}
        assert set(pipe.skipped) <= kinds
        if 'clock_jump_back' not in kinds:
            np.testing.assert_array_equal(pipe.filter.x, x)
            np.testing.assert_array_equal(pipe.filter.P, P)
    else:
        assert np.all(np.isfinite(result.pose)) and np.all(np.isfinite(result.pose_cov))


@settings(max_examples=80, deadline=None)
@given(alpha=st.lists(_ANY_FLOAT, min_size=1, max_size=4), r=_ANY_FLOAT,
       cov=st.tuples(_ANY_FLOAT, st.floats(-1.0, 1.0), _ANY_FLOAT))
def test_any_lines_into_the_filter_update_or_are_refused(alpha, r, cov):
    """Filter input: lines with any numbers either update a sane state or change nothing."""
    pipe = _mapped_pipeline()
    filt = pipe.filter
    x, P = filt.x.copy(), filt.P.copy()
    k = len(alpha)
    cov_matrix = np.array([[cov[0], cov[1]], [cov[1], cov[2]]])
    alpha_arr = np.array(alpha, dtype=float)
    r_arr = np.full(k, r)
    normal = np.column_stack([np.cos(np.nan_to_num(alpha_arr)),
                              np.sin(np.nan_to_num(alpha_arr))])
    foot = np.nan_to_num(r_arr)[:, None] * normal
    along = np.column_stack([-normal[:, 1], normal[:, 0]])
    endpoints = np.stack([foot - along, foot + along], axis=1)
    lines = Lines(alpha=alpha_arr, r=r_arr, cov=np.repeat(cov_matrix[None], k, axis=0),
                  endpoints=endpoints, n_points=np.full(k, 20))
    try:
        filt.update(lines)
    except ValueError:
        np.testing.assert_array_equal(filt.x, x)
        np.testing.assert_array_equal(filt.P, P)
    assert_state_sane(pipe)


# --- Files: nothing from outside is ever evaluated ---------------------------------------------

_FORBIDDEN_MODULES = {'pickle', 'cPickle', 'dill', 'marshal', 'shelve', 'cloudpickle', 'joblib'}
_SAFE_LOADERS = {'SafeLoader', 'CSafeLoader', 'BaseLoader', 'CBaseLoader'}


def _safe_loader_names(tree: ast.Module) -> set[str]:
    """Module-level names bound only to safe YAML loaders (e.g. ``_LOADER = getattr(...)``)."""
    names = set()
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and \
                isinstance(node.targets[0], ast.Name):
            mentioned = {n.attr for n in ast.walk(node.value) if isinstance(n, ast.Attribute)}
            mentioned |= {n.value for n in ast.walk(node.value)
                          if isinstance(n, ast.Constant) and isinstance(n.value, str)}
            loaders = {m for m in mentioned if m.endswith('Loader')}
            if loaders and loaders <= _SAFE_LOADERS:
                names.add(node.targets[0].id)
        # A loader class derived from safe loaders only (its own constructors are the
        # module's code, which this check reads too).
        if isinstance(node, ast.ClassDef) and node.bases:
            bases = {b.attr if isinstance(b, ast.Attribute) else getattr(b, 'id', '')
                     for b in node.bases}
            if bases <= _SAFE_LOADERS | names:
                names.add(node.name)
    return names


def _unsafe_calls(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding='utf-8'), filename=str(path))
    safe_names = _safe_loader_names(tree)
    found = []
    for node in ast.walk(tree):
        where = f'{path.relative_to(PACKAGE.parent)}:{getattr(node, "lineno", 0)}'
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            modules = [a.name for a in node.names] if isinstance(node, ast.Import) \
                else [node.module or '']
            for module in modules:
                if module.split('.')[0] in _FORBIDDEN_MODULES:
                    found.append(f'{where}: imports {module}')
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        name = func.id if isinstance(func, ast.Name) else \
            func.attr if isinstance(func, ast.Attribute) else ''
        owner = func.value.id if isinstance(func, ast.Attribute) and \
            isinstance(func.value, ast.Name) else ''
        keywords = {k.arg: k.value for k in node.keywords}
        if isinstance(func, ast.Name) and name in ('eval', 'exec', 'compile', '__import__'):
            found.append(f'{where}: {name}()')
        if owner == 'yaml' and name in ('unsafe_load', 'unsafe_load_all', 'full_load',
                                        'full_load_all'):
            found.append(f'{where}: yaml.{name}()')
        if owner == 'yaml' and name in ('load', 'load_all'):
            loader = keywords.get('Loader', node.args[1] if len(node.args) > 1 else None)
            loader_name = loader.attr if isinstance(loader, ast.Attribute) else \
                loader.id if isinstance(loader, ast.Name) else ''
            if loader_name not in _SAFE_LOADERS | safe_names:
                found.append(f'{where}: yaml.{name}() without a safe Loader')
        if name == 'load' and owner in ('np', 'numpy'):
            allow = keywords.get('allow_pickle')
            if isinstance(allow, ast.Constant) and allow.value:
                found.append(f'{where}: np.load(allow_pickle=True)')
    return found


def test_no_eval_exec_pickle_or_unsafe_yaml_in_the_package():
    """Static check: no input can run code (eval/exec, pickle, yaml.load without SafeLoader)."""
    files = sorted(PACKAGE.rglob('*.py'))
    assert len(files) > 10
    problems = [p for f in files for p in _unsafe_calls(f)]
    assert problems == []
    text = '\n'.join(f.read_text(encoding='utf-8') for f in files)
    assert 'yaml.load(' in text or 'safe_load(' in text   # the check looked at real loads


def test_the_static_check_catches_what_it_should(tmp_path):
    """The checker itself flags each forbidden construct (so the test above can fail)."""
    bad = tmp_path / 'ekf_slam_ros' / 'bad.py'
    bad.parent.mkdir()
    bad.write_text('import pickle\nimport yaml\nimport numpy as np\n'
                   'eval("1")\nexec("x = 1")\nyaml.load(s)\nyaml.load(s, Loader=yaml.Loader)\n'
                   'yaml.unsafe_load(s)\nnp.load(f, allow_pickle=True)\n'
                   'yaml.load(s, Loader=yaml.SafeLoader)\n'
                   'class Own(yaml.SafeLoader):\n    pass\n\n\n'
                   'class Unsafe(yaml.Loader):\n    pass\n\n\n'
                   'yaml.load(s, Loader=Own)\nyaml.load(s, Loader=Unsafe)\n')
    global PACKAGE
    saved, PACKAGE = PACKAGE, bad.parent
    try:
        problems = _unsafe_calls(bad)
    finally:
        PACKAGE = saved
    assert len(problems) == 8, problems            # Unsafe too, Own not


# --- Bags: what test_replay.py does not cover ------------------------------------------------


def _replay_bag(tmp_path: Path, messages, *extra: str) -> tuple[int, dict, Path]:
    import json

    from ekf_slam_ros.replay import main
    from test_replay import SIM_PARAMS, write_bag
    bag = tmp_path / 'bag'
    write_bag(bag, messages)
    out = tmp_path / 'out'
    code = main([str(bag), '--out', str(out), '--no-progress', *SIM_PARAMS, *extra])
    return code, json.loads((out / 'report.json').read_text()), out


def test_replay_of_a_bag_recorded_in_a_loop(tmp_path, caplog):
    """A bag holding the same run twice (clock jumps back): reset once, both halves used."""
    from test_replay import _sim_messages, _simulate
    run = _simulate(4.0)
    first = list(_sim_messages(run, truth=False))
    span = first[-1][2] - first[0][2] + 1_000_000
    second = [(topic, kind, ns + span, msg) for topic, kind, ns, msg in first]
    code, report, out = _replay_bag(tmp_path, first + second)
    assert code == 0
    n = len(run.scan_index)
    assert report['scans_processed'] == 2 * n and report['scans_skipped'] == {}
    assert report['warnings']['clock_jump_back'] == 1
    assert 'the filter was reset' in caplog.text
    rows = [line.split() for line in (out / 'trajectory.tum').read_text().splitlines()
            if line and not line.startswith('#')]
    poses = np.array([[float(v) for v in row[1:3]] for row in rows])
    assert np.all(np.isfinite(poses))
    np.testing.assert_allclose(poses[n:], poses[:n], atol=1e-9)   # the same run again
    assert report['landmarks'] > 0
    # output.mcap starts again with the second run, as the node's topics do.
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    jump_ns = second[0][2]
    after, pose_stamps, path, delete_all = Counter(), [], None, 0
    with Reader(out / 'output.mcap') as reader:
        for conn, ns, raw in reader.messages():
            name = conn.topic.rsplit('/', 1)[-1]
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if ns >= jump_ns:
                after[name] += 1
            if name == 'pose':
                pose_stamps.append((msg.header.stamp.sec, msg.header.stamp.nanosec))
            elif name == 'path':
                path = [(p.header.stamp.sec, p.header.stamp.nanosec) for p in msg.poses]
            elif name == 'landmarks':
                delete_all += any(m.action == m.DELETEALL for m in msg.markers)
    assert delete_all == 1
    # The periodic topics go on on the new clock (before: only the final message of each).
    assert after['landmarks'] > 2 and after['state'] > 2, after
    assert path == pose_stamps[n:]              # the second run only, its stamps exactly


@pytest.mark.parametrize('stale', ['/joint_states', '/scan'])
def test_replay_of_one_stale_message_keeps_the_map(tmp_path, stale):
    """One message 2 s older than the rest, mid-run (a second publisher): no reset, no loss."""
    import copy

    from test_replay import _sim_messages, _simulate
    run = _simulate(4.0)
    messages = list(_sim_messages(run, truth=False))
    code, clean, clean_out = _replay_bag(tmp_path / 'clean', messages)
    assert code == 0
    of_topic = [i for i, m in enumerate(messages) if m[0] == stale]
    k = of_topic[len(of_topic) // 2]
    topic, kind, ns, msg = messages[k]
    old = copy.deepcopy(msg)
    old.header.stamp.sec -= 2
    code, report, out = _replay_bag(tmp_path / 'stale', messages[:k + 1] + [
        (topic, kind, ns + 1, old)] + [(t, y, n + 2, m) for t, y, n, m in messages[k + 1:]])
    assert code == 0
    assert 'clock_jump_back' not in report['warnings']
    assert report['warnings']['stamp_outlier'] == 1
    assert report['landmarks'] == clean['landmarks']
    assert report['scans_processed'] == clean['scans_processed']
    assert report['scans_skipped'] == ({'scan_stamp_outlier': 1} if stale == '/scan' else {})
    assert (out / 'trajectory.tum').read_text() == (clean_out / 'trajectory.tum').read_text()


@pytest.mark.parametrize('mount', [(0.0, 0.0), (-0.032, 0.0)])
def test_replay_warns_when_tf_static_places_the_laser_elsewhere(tmp_path, mount):
    """A robot description saying the laser sits 3.2 cm back: the parameters are told."""
    from rosbags.typesys import get_typestore, Stores

    from test_replay import _sim_messages, _simulate
    types = get_typestore(Stores.ROS2_JAZZY).types
    run = _simulate(1.0)
    messages = list(_sim_messages(run, truth=False))
    transform = types['geometry_msgs/msg/TransformStamped'](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=1, nanosec=0), frame_id='base_link'),
        child_frame_id='laser', transform=types['geometry_msgs/msg/Transform'](
            translation=types['geometry_msgs/msg/Vector3'](x=mount[0], y=mount[1], z=0.2),
            rotation=types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)))
    static = ('/tf_static', 'tf2_msgs/msg/TFMessage', messages[0][2] - 1,
              types['tf2_msgs/msg/TFMessage'](transforms=[transform]))
    code, report, _ = _replay_bag(tmp_path, [static] + messages)
    assert code == 0 and report['scans_processed'] > 0
    assert report['warnings'].get('laser_mount_mismatch', 0) == (1 if mount[0] else 0)


def test_replay_path_carries_wall_clock_stamps_exactly(tmp_path):
    """output.mcap's ~/path is stamped with the scans' own stamps, to the ns, like ~/pose."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import get_typestore, Stores

    from test_replay import _sim_messages, _simulate
    run = _simulate(2.0)
    messages = list(_sim_messages(run, truth=False))
    shift = 1_760_000_000 * 10 ** 9 + 123               # a wall clock; a float holds 240 ns
    scan_stamps = []
    for topic, _, _, msg in messages:
        ns = msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec + shift
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10 ** 9)
        if topic == '/scan':
            scan_stamps.append(divmod(ns, 10 ** 9))
    code, report, out = _replay_bag(tmp_path, messages)
    assert code == 0 and report['scans_processed'] == len(scan_stamps)
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(out / 'output.mcap') as reader:
        (conn,) = [c for c in reader.connections if c.topic.endswith('/path')]
        (path,) = [store.deserialize_cdr(raw, conn.msgtype)
                   for _, _, raw in reader.messages(connections=[conn])]
    assert [(p.header.stamp.sec, p.header.stamp.nanosec) for p in path.poses] == scan_stamps
    assert (path.header.stamp.sec, path.header.stamp.nanosec) == scan_stamps[-1]


def test_replay_control_topic_of_wrong_or_unknown_type(tmp_path, caplog):
    """Joint states recorded as another type, plus a type no typestore knows: scans go on."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import get_typestore, Stores

    from test_replay import _sim_messages, _simulate
    store = get_typestore(Stores.ROS2_JAZZY)
    run = _simulate(3.0)
    bag = tmp_path / 'odd_types'
    string = store.types['std_msgs/msg/String']
    with Writer(bag, version=8) as writer:
        scan = writer.add_connection('/scan', 'sensor_msgs/msg/LaserScan', typestore=store)
        joints = writer.add_connection('/joint_states', 'std_msgs/msg/String',
                                       typestore=store)
        custom = writer.add_connection('/acme/blob', 'acme_msgs/msg/Blob', msgdef='int32 x',
                                       rihs01='RIHS01_' + '0' * 64)
        for topic, kind, ns, msg in _sim_messages(run, truth=False):
            if topic == '/scan':
                writer.write(scan, ns, store.serialize_cdr(msg, kind))
            else:
                writer.write(joints, ns, store.serialize_cdr(string(data='x'),
                                                             'std_msgs/msg/String'))
                writer.write(custom, ns, b'\x00\x01\x00\x00\x07\x00\x00\x00')
    from ekf_slam_ros.replay import main
    out = tmp_path / 'out'
    assert main([str(bag), '--out', str(out), '--no-progress']) == 0
    assert "'std_msgs/msg/String'" in caplog.text
    assert "'sensor_msgs/msg/JointState'; topic ignored" in caplog.text
    import json
    report = json.loads((out / 'report.json').read_text())
    assert report['scans_processed'] == len(run.scan_index)
    assert report['topics']['control'] is None


def test_replay_scan_topic_of_an_unknown_type(tmp_path, capsys):
    """/scan recorded with a type outside the typestore: a clear message, exit 1, a report."""
    import json

    from ekf_slam_ros.replay import main
    from rosbags.rosbag2 import Writer
    bag = tmp_path / 'custom_scan'
    with Writer(bag, version=8) as writer:
        conn = writer.add_connection('/scan', 'acme_msgs/msg/Scan', msgdef='float32[] r',
                                     rihs01='RIHS01_' + '0' * 64)
        for k in range(3):
            writer.write(conn, 1_000_000_000 * (k + 1), b'\x00\x01\x00\x00\x00\x00\x00\x00')
    out = tmp_path / 'out'
    assert main([str(bag), '--out', str(out), '--no-progress']) == 1
    err = capsys.readouterr().err
    assert "'acme_msgs/msg/Scan'" in err and "'sensor_msgs/msg/LaserScan'" in err
    assert json.loads((out / 'report.json').read_text())['scans_processed'] == 0
