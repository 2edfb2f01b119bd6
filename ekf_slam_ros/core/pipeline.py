# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
The one code path from raw inputs to filter steps, shared by the node and the replay.

Control samples (cumulative wheel angles, wheel velocities or odometry poses) are buffered and
integrated up to each scan's stamp, interpolating inside the last interval, so that a scan sees
the pose at its own time. A scan is then turned into lines and fed to the filter.

While control is flowing but has not yet reached a scan's stamp (a ROS executor may deliver a
scan before joint states recorded earlier), the scan is held, for at most :data:`SCAN_HOLD` s of
data time and :data:`MAX_HELD_SCANS` scans, and processed when control at or after its stamp
arrives. :meth:`SlamPipeline.process_scan` then returns None, and the result comes later from
:meth:`SlamPipeline.take_results`, which callers read after every ``add_*``, ``process_scan``
and :meth:`SlamPipeline.flush` call, before the value ``process_scan`` returned.

A sample stamped far before its stream's newest waits the same way until it is clear whether
the clock restarted (a bag loop: the filter is reset and the waiting samples are taken again as
the new run's first) or the sample was stale (dropped); see ``SlamPipeline._check_clock``.

Bad input never raises out of this module's ``add_*`` and :meth:`SlamPipeline.process_scan`
methods: it is skipped, counted, and a :class:`PipelineWarning` is queued for the caller (the
node logs through rclpy, the replay through :mod:`logging`).
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
import math
import time
from typing import Any

from ekf_slam_ros.core.ekf import EkfConfig, EkfSlam, UpdateReport
from ekf_slam_ros.core.lines import extract_lines, LineExtractionConfig, Lines
from ekf_slam_ros.core.motion import (compose_motion, compose_pose, dead_reckon,
                                      relative_pose, sweep_motion, wheel_travel_from_pose_delta)
import numpy as np

CONTROL_SOURCES = ('joint_states', 'odom')
"""Accepted values of :attr:`SlamConfig.control_source`."""


MAX_SCAN_TIME_OFFSET = 1.0
"""Largest |scan_time_offset| (s): beyond, the scan and control clocks disagree, not a latency."""

MAX_SWEEP_TIME = 1.0
"""Longest plausible sweep (s), (beams − 1) · time_increment; beyond, the scan is not corrected."""


@dataclass(frozen=True)
class SlamConfig:
    """
    Everything the pipeline needs besides the ROS wiring.

    Attributes
    ----------
    ekf : EkfConfig
        Filter configuration (wheel separation, noise, gates, laser mount, mode).
    lines : LineExtractionConfig
        Split-and-merge configuration.
    control_source : str
        'joint_states' (wheel angles or velocities) or 'odom' (pose increments).
    wheel_radius : float
        Wheel radius (m), used for wheel angles and velocities.
    max_wheel_speed : float
        Largest plausible wheel rim speed (m/s); a faster jump is an encoder reset, a wrap or
        a teleport and is skipped with a warning instead of moving the robot.
    max_turn_rate : float
        Largest plausible rotation rate (rad/s) of odometry input: a faster heading change
        (an IMU-fused odometry snapping its yaw) is a jump, skipped with a warning. On a narrow
        base a 90° snap is less wheel travel than ``max_wheel_speed`` lets through.
    max_stamp_regression : float
        A scan or control stamp at most this far (s) before the newest one is accepted with a
        warning and processed at the newest time; an older one means the clock jumped back (a
        bag played in a loop) and resets the filter, unless the newest stamp was itself an
        isolated jump forward and the new one continues from the stamp before it: then the
        newest was an outlier, which is dropped with a ``stamp_outlier`` warning.
    laser_frame : str
        Expected frame_id of the scans; '' accepts any. Another frame gives a warning.
    scan_time_offset : float
        When a scan was taken (s) relative to its header stamp; negative: before it. The
        scan is processed, and its pose stamped, at stamp + offset. A driver that stamps a
        scan when it has been read out, not when it was taken, needs it: the odometry at the
        stamp then has the robot further on, by its rotation rate times the lag. |offset| ≤
        MAX_SCAN_TIME_OFFSET.
    deskew : bool
        Correct every beam for the robot's motion during the sweep: beam i is taken at
        stamp + offset + i·time_increment (the LaserScan convention: the stamp is the first
        beam's time), from the pose the control input gives at that time. A scan with
        time_increment 0 is taken from one pose.
    laser_upside_down : bool
        The laser is mounted upside down (rolled π about its x axis) and reports its scans as
        seen from below: beam bearings are mirrored, a → −a, into the laser frame the mount
        (x_l, y_l, φ_l) is given in.

    """

    ekf: EkfConfig = field(default_factory=EkfConfig)
    lines: LineExtractionConfig = field(default_factory=LineExtractionConfig)
    control_source: str = 'joint_states'
    wheel_radius: float = 0.033
    max_wheel_speed: float = 5.0
    max_turn_rate: float = 2.0 * math.pi
    max_stamp_regression: float = 1.0
    laser_frame: str = ''
    scan_time_offset: float = 0.0
    deskew: bool = True
    laser_upside_down: bool = False

    def __post_init__(self) -> None:
        """Validate the values, naming the bad one."""
        if self.control_source not in CONTROL_SOURCES:
            raise ValueError(f'control_source must be one of {CONTROL_SOURCES}, '
                             f'got {self.control_source!r}')
        if not (math.isfinite(self.scan_time_offset)
                and abs(self.scan_time_offset) <= MAX_SCAN_TIME_OFFSET):
            raise ValueError(f'scan_time_offset must be a finite number within '
                             f'±{MAX_SCAN_TIME_OFFSET} s, got {self.scan_time_offset!r}')
        for name in ('wheel_radius', 'max_wheel_speed', 'max_turn_rate', 'max_stamp_regression'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a finite number > 0, got {value!r}')


@dataclass(frozen=True)
class ScanInput:
    """
    One laser scan as the pipeline consumes it (raw values, not yet validated).

    Attributes
    ----------
    stamp : float
        Header stamp (s); the scan was taken at stamp + ``SlamConfig.scan_time_offset``.
    ranges : (n,) ndarray
        Ranges (m) in beam order; NaN, ±inf and out-of-limit values are no returns.
    angle_min : float
        Angle (rad) of the first beam in the laser frame.
    angle_increment : float
        Angle step (rad) between beams; negative for an upside-down laser.
    range_min, range_max : float
        Valid range limits (m); ``range_max`` may be +inf.
    frame_id : str
        The scan's frame.
    angle_max : float or None
        The message's angle (rad) of the last beam, only checked: the beams are placed by
        ``angle_min`` and ``angle_increment``, and a value that disagrees by more than one
        increment gives a warning. None: not checked.
    time_increment : float
        Time (s) between two beams; 0: unknown, the scan is taken from one pose.
    stamp_ns : int or None
        The same header stamp in integer ns, exactly (a float holds a wall-clock stamp only to
        about 240 ns): the outputs are stamped from it. None: from ``stamp``.

    """

    stamp: float
    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    frame_id: str = ''
    angle_max: float | None = None
    time_increment: float = 0.0
    stamp_ns: int | None = None


@dataclass(frozen=True)
class PipelineWarning:
    """A problem with an input: a stable ``kind`` key and a message for people."""

    kind: str
    message: str


@dataclass(frozen=True)
class ScanResult:
    """
    What one processed scan produced.

    Attributes
    ----------
    stamp : float
        The time (s) the pose is at: the scan's stamp plus ``SlamConfig.scan_time_offset``
        (the stamp as received when the offset is 0).
    pose : (3,) ndarray
        Robot [x m, y m, θ rad] in the map frame after the update.
    pose_cov : (3, 3) ndarray
        Its covariance.
    odom_pose : (3,) ndarray
        Control-only dead reckoning [x m, y m, θ rad] in the odom frame at the same time.
    lines : Lines
        Lines extracted from this scan (laser frame).
    report : UpdateReport
        What the update did (matches, new landmarks, candidates, drops).
    extract_ms : float
        Line-extraction wall time (ms).
    step_ms : float
        Whole-scan wall time (ms): integration, extraction, association and update.
    frame_id : str
        The scan's frame.
    input_odom_pose : (3,) ndarray or None
        With odometry input: the robot [x m, y m, θ rad] in the odometry's own frame at the
        same time. It differs from ``odom_pose`` after a jump of the odometry (a reset, a
        teleport): the dead reckoning goes on from where it was, the odometry does not (its
        odom → base TF neither). None: ``odom_pose``.
    stamp_ns : int or None
        ``stamp`` in integer ns, exactly: the scan's ``stamp_ns`` plus the offset. None when
        the scan had none.
    restarts : int
        Clock restarts (``clock_jump_back`` resets) before this scan: a consumer's outputs of
        an earlier count belong to the run before (the results of one call can span one).

    """

    stamp: float
    pose: np.ndarray
    pose_cov: np.ndarray
    odom_pose: np.ndarray
    lines: Lines
    report: UpdateReport
    extract_ms: float
    step_ms: float
    frame_id: str = ''
    input_odom_pose: np.ndarray | None = None
    stamp_ns: int | None = None
    restarts: int = 0


class _ControlTrack:
    """
    Buffered control samples: stamps and a cumulative control value, in arrival order.

    The value is the pair of cumulative wheel travels (m) for wheel inputs, or the odometry pose
    (x m, y m, θ rad) for odometry input. Stamps are kept non-decreasing (a small regression is
    clamped by the caller), so interpolation is well defined.

    A clamped stamp says only that the sample came after the newest one, not when: such a
    sample, and every sample that arrived before it, belongs to the next scan whatever the
    scan's time (``take_until(..., consume_unordered=True)``). Otherwise a scan taken earlier
    than its stamp (a negative ``scan_time_offset``) would leave them after itself, and the
    dead reckoning would stand still for as long as the stamps stay behind.
    """

    def __init__(self) -> None:
        self.samples: deque[tuple[float, np.ndarray]] = deque()
        self.unordered = 0
        """How many leading samples the next scan consumes whatever their stamps."""

    def clear(self) -> None:
        self.samples.clear()
        self.unordered = 0

    @property
    def last(self) -> tuple[float, np.ndarray] | None:
        return self.samples[-1] if self.samples else None

    def append(self, stamp: float, value: np.ndarray, *, clamped: bool = False) -> None:
        """Buffer a sample; ``clamped``: its stamp went back and was raised to the newest."""
        self.samples.append((stamp, value))
        if clamped:
            self.unordered = len(self.samples)

    def take_until(self, stamp: float, interpolate, *,
                   consume_unordered: bool = False) -> list[tuple[float, np.ndarray]]:
        """
        Pop the samples up to ``stamp`` and return them with a final sample at ``stamp``.

        The first retained sample is the state consumed by the previous scan; the return value
        starts with it. Samples after ``stamp`` stay buffered, and the interpolated sample at
        ``stamp`` becomes the new head. ``consume_unordered`` (a scan's integration): the
        samples up to the last clamped one are taken too, at ``stamp`` if they were later.
        """
        if not self.samples:
            return []
        if consume_unordered:
            for i in range(min(self.unordered, len(self.samples))):
                t, value = self.samples[i]
                if t > stamp:
                    self.samples[i] = (stamp, value)
        out = [self.samples.popleft()]
        while self.samples and self.samples[0][0] <= stamp:
            out.append(self.samples.popleft())
        # The samples still waiting moved forward by the popped ones (the head is pushed back).
        self.unordered = self.unordered - len(out) + 1 if self.unordered > len(out) else 0
        if self.samples and out[-1][0] < stamp:
            t0, v0 = out[-1]
            t1, v1 = self.samples[0]
            weight = (stamp - t0) / (t1 - t0)
            out.append((stamp, interpolate(v0, v1, weight)))
        self.samples.appendleft(out[-1])
        return out

    def peek_until(self, stamp: float, interpolate) -> list[tuple[float, np.ndarray]]:
        """
        Return, without popping, the samples before ``stamp`` and one interpolated at it.

        Samples of one stamp count once (the newest value). Without a sample at or after
        ``stamp`` the list ends with the newest sample.
        """
        out: list[tuple[float, np.ndarray]] = []
        for t, value in self.samples:
            if out and t <= out[-1][0]:
                out[-1] = (out[-1][0], value)       # the same stamp again: the newer value
                continue
            if out and t >= stamp:
                t0, v0 = out[-1]
                out.append((stamp, interpolate(v0, value, (stamp - t0) / (t - t0))))
                break
            out.append((t, value))
            if t >= stamp:
                break
        return out


_NOMINAL_JUMP_DT = 0.1
"""Shortest interval (s) assumed between two control samples when checking for jumps."""

MAX_BUFFERED_CONTROL = 10_000
"""Control samples kept waiting for a scan; beyond, the older half is integrated at once."""

OUTLIER_MAX_RUN = 3
"""Samples on a clock that jumped forward after which the jump is taken as real, not an outlier."""

SCAN_HOLD = 0.5
"""Longest data time (s) a scan waits for control at or after its stamp."""

MAX_HELD_SCANS = 3
"""Most scans held at once waiting for control; a further one releases the oldest."""

CONTROL_FLOWING = 0.5
"""A scan is held only if the newest control sample is at most this much (s) older."""

CONTROL_LEAD_WINDOW = 20
"""Scans over which the control's lead at each scan's arrival is taken (median)."""

CONTROL_LAG_LIMIT = 0.1
"""Median lag (s) of control behind the scans, at their arrival, beyond the control's own
interval (the median of the latest ones), that is reported: slow control on the scans'
clock lags a scan by up to one interval."""

CONTROL_LEAD_LIMIT = 0.5
"""Median lead (s) of control over the scans, at their arrival, that is reported."""

_TWO_PI = 2.0 * math.pi
WHEEL_AT_REST = 0.5
"""Wheel rate (rad/s) below which a wheel counts as at rest when angles are unwrapped."""

_WRAP_SLACK = 1e-6
_WRAP_LIMIT = math.pi + _WRAP_SLACK
"""Largest |wheel angle| (rad) of a driver reporting angles modulo one turn in (−π, π]."""

MIN_ANGLE_INCREMENT = 1e-5
"""Smallest plausible |angle_increment| (rad) of a scan: 628 000 beams per turn."""


@dataclass
class _ForwardJump:
    """The clock of one input stream jumped forward: what it was before, to go back to."""

    base: float
    """The newest stamp (s, as used) before the jump."""
    raw_base: float
    """The same sample's own stamp (s)."""
    velocity: tuple[float, np.ndarray] | None
    """The wheel-velocity integration state before the jump."""
    run: int = 0
    """Samples received on the new clock so far."""


def _lerp(v0: np.ndarray, v1: np.ndarray, weight: float) -> np.ndarray:
    return v0 + weight * (v1 - v0)


def _lerp_pose(v0: np.ndarray, v1: np.ndarray, weight: float) -> np.ndarray:
    return compose_pose(v0, weight * relative_pose(v0, v1))


class SlamPipeline:
    """Raw inputs in, filter steps out: the single path of the node and the replay."""

    def __init__(self, config: SlamConfig, *, scan_hold: float = SCAN_HOLD) -> None:
        """
        Create the pipeline and its filter from ``config``.

        Parameters
        ----------
        config : SlamConfig
            The configuration.
        scan_hold : float
            Longest data time (s) a scan waits for control at or after its stamp; 0 processes
            every scan at once with the control there is.

        """
        self.config = config
        self.scan_hold = float(scan_hold)
        self._held: deque[ScanInput] = deque()
        self._results: list[ScanResult] = []
        self.filter = EkfSlam(config.ekf)
        self.skipped: Counter[str] = Counter()
        self.warning_counts: Counter[str] = Counter()
        self.scans_processed = 0
        self.control_samples_used = 0
        self.scans_deskewed = 0
        self.scans_not_deskewed = 0
        self._leads: deque[float] = deque(maxlen=CONTROL_LEAD_WINDOW)
        self._control_intervals: deque[float] = deque(maxlen=CONTROL_LEAD_WINDOW)
        self._leads_since_check = 0
        self._control_since_scan = False
        self._warnings: list[PipelineWarning] = []
        self._track = _ControlTrack()
        self._velocity: tuple[float, np.ndarray] | None = None
        self._odom_pose = np.zeros(3)
        self._wheel_offset = (0.0, 0.0)
        self._last_wheel_angles: tuple[float, float] | None = None
        self._last_wheel_directions = (0, 0)
        self._odom_offset = np.zeros(3)
        # (stamp, offset) of each change of the offset, the offset in effect from that sample on:
        # a scan processed after a later jump takes the offset of its own time.
        self._odom_offsets: deque[tuple[float, np.ndarray]] = deque([(-math.inf, np.zeros(3))])
        self._last_scan_stamp: float | None = None
        self._last_control_stamp: float | None = None
        self._last_raw_control_stamp = 0.0
        self._jump_dt = _NOMINAL_JUMP_DT
        self._raw_control_dt = 0.0
        self._forward: dict[str, _ForwardJump] = {}
        # Per stream whose clock jumped back: its newest stamp (s, as used) before the jump.
        self._backward: dict[str, float] = {}
        self._deferred_now = False
        self.restarts = 0
        # (stream, call, arguments) of the samples that wait for a jump back to be decided.
        self._deferred: list[tuple[str, Callable[..., Any], tuple]] = []

    # -- bookkeeping -------------------------------------------------------------------------

    def reset(self, *, keep_map: bool = False) -> None:
        """Forget the pose, all buffered control and (unless ``keep_map``) the map."""
        self.filter.reset(keep_map=keep_map)
        self._track.clear()
        self._velocity = None
        self._odom_pose = np.zeros(3)
        self._wheel_offset = (0.0, 0.0)
        self._last_wheel_angles = None
        self._odom_offset = np.zeros(3)
        self._odom_offsets = deque([(-math.inf, np.zeros(3))])
        self._last_scan_stamp = None
        self._last_control_stamp = None
        self._forward.clear()
        self._backward.clear()
        self._deferred.clear()
        self._held.clear()

    def take_results(self) -> list[ScanResult]:
        """
        Return and forget the results of held scans processed since the last call.

        Returns
        -------
        list of ScanResult
            In processing (stamp) order; they precede the value of the ``process_scan`` call
            that produced them, if any.

        """
        out, self._results = self._results, []
        return out

    def flush(self) -> None:
        """
        Process the held scans now with the control there is (end of input).

        Samples still waiting for a jump back of their clock to be decided (nothing came
        after them) are dropped as stale, with a warning (``stamp_outlier``).
        """
        for stream in list(self._backward):
            self._drop_deferred(stream, 'no', math.nan)
        self._flush_held()

    def _flush_held(self) -> None:
        while self._held:
            self._process_held()

    @property
    def waiting_samples(self) -> int:
        """Return how many samples wait for a jump back of their clock to be decided."""
        return len(self._deferred)

    def release_expired(self, now: float) -> None:
        """
        Process the held scans that have waited longer than the hold.

        Parameters
        ----------
        now : float
            The data clock (s): the newest stamp, or the node's clock when control stopped.

        """
        while self._held and now - self._held[0].stamp > self.scan_hold:
            self._process_held()

    @property
    def held_scans(self) -> int:
        """Return how many scans wait for control."""
        return len(self._held)

    @property
    def newest_stamp(self) -> float | None:
        """Return the newest stamp (s) taken so far, of a scan (held or processed) or control."""
        stamps = [t for t in (self._last_scan_stamp, self._last_control_stamp,
                              self._held[-1].stamp if self._held else None) if t is not None]
        return max(stamps) if stamps else None

    def _process_deferred_scan(self, scan: ScanInput) -> None:
        """Take a scan again after a restart: held, or processed (see :meth:`take_results`)."""
        result = self._take_scan(scan)
        if result is not None:
            self._results.append(result)

    def _process_held(self) -> None:
        result = self._process_now(self._held.popleft())
        if result is not None:
            self._results.append(result)

    def _release_held(self) -> None:
        """Process the held scans that the newest control sample has reached."""
        newest = self._last_control_stamp
        while self._held and newest is not None and self._sweep_end(self._held[0]) <= newest:
            self._process_held()

    def _sweep_end(self, scan: ScanInput) -> float:
        """Time (s) of the last beam the scan is corrected for (its stamp without deskew)."""
        if self.config.deskew and scan.time_increment > 0.0:
            return scan.stamp + (np.size(scan.ranges) - 1) * scan.time_increment
        return scan.stamp

    @property
    def control_lead(self) -> float | None:
        """
        Median (s) over the latest scans of the newest control stamp minus the scan's.

        Taken as each scan arrives after new control, against the time it needs control up
        to (its stamp plus ``scan_time_offset``, and its sweep with deskew). With one clock it
        is the laser driver's latency, a few tens of ms to a few hundred; negative, control
        arrives later than the scans it should precede. None before any control or scan.
        """
        return float(np.median(self._leads)) if self._leads else None

    def _note_control_lead(self, scan: ScanInput) -> None:
        """Record the control's lead at this scan's arrival; report a lasting clock offset."""
        newest = self._last_control_stamp
        if newest is None or not self._control_since_scan:
            # No control since the last scan (it stopped, or comes slower than the scans):
            # its stamp says nothing of the clocks, and a stopped driver is not an offset.
            return
        self._control_since_scan = False
        self._leads.append(newest - self._sweep_end(scan))
        self._leads_since_check += 1
        if self._leads_since_check < CONTROL_LEAD_WINDOW:
            return
        # Once a window: a lasting offset is said every CONTROL_LEAD_WINDOW scans.
        self._leads_since_check = 0
        lead = self.control_lead
        # The newest control may be up to one of its intervals older than a scan on one clock.
        interval = float(np.median(self._control_intervals)) if self._control_intervals else 0.0
        if lead < -(CONTROL_LAG_LIMIT + interval):
            message = (f'control arrives {-lead:.3f} s behind the scans (median of the last '
                       f"{CONTROL_LEAD_WINDOW}): its clock lags the laser's, or it is delayed. "
                       'Each scan waits for it and is taken with the pose of that much later: '
                       'synchronise the clocks (NTP/chrony) of the computers involved')
        elif lead > CONTROL_LEAD_LIMIT:
            message = (f'control is {lead:.3f} s ahead of each scan as it arrives (median of '
                       f'the last {CONTROL_LEAD_WINDOW}): the laser driver is that slow, or '
                       "its clock lags the control's, and the poses lag the scans by that "
                       'much: synchronise the clocks (NTP/chrony) of the computers involved')
        else:
            return
        self._warn('control_clock_offset', message)

    def _should_hold(self, stamp: float, until: float) -> bool:
        newest = self._last_control_stamp
        if self.scan_hold <= 0.0 or newest is None or newest >= until:
            return False
        if stamp - newest > CONTROL_FLOWING:
            return False            # no control lately (or another clock): nothing to wait for
        # Only in order: a scan older than one processed or held is not reordered.
        latest = self._held[-1].stamp if self._held else self._last_scan_stamp
        return latest is None or stamp >= latest

    def drain_warnings(self) -> list[PipelineWarning]:
        """Return and forget the warnings queued since the last call."""
        out, self._warnings = self._warnings, []
        return out

    def _warn(self, kind: str, message: str) -> None:
        self.warning_counts[kind] += 1
        self._warnings.append(PipelineWarning(kind, message))

    def _skip_scan(self, kind: str, message: str) -> None:
        self.skipped[kind] += 1
        self._warn(kind, message)

    def _check_clock(self, stamp: float, last: float | None, what: str,
                     call: tuple[Callable[..., Any], tuple] | None = None) -> float | None:
        """
        Return the stamp to use, clamping a small regression; None after a reset or a deferral.

        A stamp more than ``max_stamp_regression`` older than its stream's newest is either
        one stale sample (a second publisher, a device stamping from its own boot) or a clock
        that restarted (a bag played in a loop, a simulator restarted). The sample waits, with
        ``call`` to take it again, until that is decided: the stream's next sample on the
        clock from before makes it an outlier, dropped (``stamp_outlier``); the other stream
        jumping back too, or more than :data:`OUTLIER_MAX_RUN` samples on the older clock, a
        restart: the filter is reset (``clock_jump_back``) and the waiting samples are taken
        again in their order, then this one. ``self._deferred_now`` tells a caller that its
        sample is waiting (None was returned without a reset).
        """
        self._deferred_now = False
        stream = 'scan' if what == 'scan' else 'control'
        limit = self.config.max_stamp_regression
        jump = self._forward.get(stream)
        if last is None or stamp >= last - limit:
            if stream in self._backward:
                self._drop_deferred(stream, what, stamp)
        if last is None or stamp >= last:
            if jump is not None:
                jump.run += 1
                if jump.run > OUTLIER_MAX_RUN:
                    del self._forward[stream]        # the new clock goes on: a real jump
            if last is not None and stamp - last > limit:
                self._forward[stream] = _ForwardJump(
                    base=last, raw_base=self._last_raw_control_stamp,
                    velocity=self._velocity)
            return stamp
        back = last - stamp
        if back <= limit:
            self._warn(f'{what}_stamp_backwards',
                       f'{what} stamp {stamp:.6f} s is {back:.3f} s older than the newest '
                       f'({last:.6f} s); processed as if at the newest time')
            return last
        if jump is not None and stamp >= jump.base - limit:
            # The newest stamp jumped ahead and this one continues the clock from before it
            # (as a stamp after it, or one regressing by less than the limit, clamped): the
            # jump was one bad stamp (logs have them), not a restart.
            del self._forward[stream]
            self._warn('stamp_outlier',
                       f'{what} stamp {last:.6f} s was {last - jump.base:.3f} s ahead of the '
                       f'one before ({jump.base:.6f} s) and {stamp:.6f} s continues from that: '
                       'an outlier stamp, dropped; the filter goes on')
            used = max(stamp, jump.base)
            if stream == 'control':
                self._drop_control_after(jump, used)
            return used
        if call is not None and self._waits(stream):
            self._defer(stream, last, call)
            return None
        # The held scans belong to the run before the restart. Taking them may show the
        # other stream's waiting samples to be stale: then this one waits as well.
        self._flush_held()
        if call is not None and self._waits(stream):
            self._defer(stream, last, call)
            return None
        # In localization the map is given and fixed: a restart relocalises in it.
        keep_map = self.config.ekf.mode == 'localization'
        self._warn('clock_jump_back',
                   f'{what} stamp {stamp:.6f} s jumped back {back:.3f} s (more than '
                   f'max_stamp_regression = {limit} s): the clock '
                   'restarted (bag loop?); the filter was reset'
                   + (' (the fixed map is kept)' if keep_map else ''))
        waiting = self._deferred + ([(stream, call[0], call[1])] if call is not None else [])
        self.reset(keep_map=keep_map)
        self.restarts += 1
        if call is None:
            return None
        # The samples that waited are the new run's first, in the order they came, then this
        # one: each taken again from the start, as if the run had begun with it.
        for _, method, args in waiting:
            method(*args)
        self._deferred_now = True
        return None

    def _waiting_of(self, stream: str) -> int:
        return sum(1 for s, _, _ in self._deferred if s == stream)

    def _waits(self, stream: str) -> bool:
        """Whether a sample of ``stream`` far back waits (rather than making a restart)."""
        other = 'control' if stream == 'scan' else 'scan'
        return other not in self._backward and self._waiting_of(stream) < OUTLIER_MAX_RUN

    def _defer(self, stream: str, last: float,
               call: tuple[Callable[..., Any], tuple]) -> None:
        self._backward.setdefault(stream, last)
        self._deferred.append((stream, call[0], call[1]))
        self._deferred_now = True

    def _drop_deferred(self, stream: str, what: str, stamp: float) -> None:
        """Drop a stream's waiting samples: its clock went on from before its jump back."""
        newest = self._backward.pop(stream)
        dropped = self._waiting_of(stream)
        self._deferred = [item for item in self._deferred if item[0] != stream]
        if stream == 'scan':
            self.skipped['scan_stamp_outlier'] += dropped
        after = (f'were followed by {what} stamp {stamp:.6f} s, which continues the clock'
                 if math.isfinite(stamp) else 'were the last input')
        self._warn('stamp_outlier',
                   f'{dropped} {stream} sample(s) stamped more than max_stamp_regression '
                   f'before the newest ({newest:.6f} s) {after}: stale samples, '
                   'dropped; the filter goes on')

    def _drop_control_after(self, jump: _ForwardJump, stamp: float) -> None:
        """Forget the buffered control samples of an outlier clock, newer than ``stamp``."""
        samples = self._track.samples
        # The head is the state the last scan consumed: it stays, at most moved back in time.
        while len(samples) > 1 and samples[-1][0] > stamp:
            samples.pop()
        if samples and samples[-1][0] > stamp:
            samples[-1] = (stamp, samples[-1][1])
        self._track.unordered = min(self._track.unordered, len(samples))
        # Integrate wheel velocities on from the newest kept sample (a scan may have
        # interpolated one after the jump), at the speed last measured before the outlier.
        if jump.velocity is not None and samples:
            self._velocity = (samples[-1][0], jump.velocity[1])
        self._last_raw_control_stamp = jump.raw_base

    def _accept_control(self, stamp: float, what: str,
                        call: tuple[Callable[..., Any], tuple] | None = None) -> float | None:
        if not math.isfinite(stamp) or stamp <= 0.0:
            self._warn(f'{what}_bad_stamp', f'{what} stamp {stamp!r} is not a positive time; '
                       'sample skipped')
            return None
        previous = self._last_control_stamp
        used = self._check_clock(stamp, previous, what, call)
        if used is None:
            if self._deferred_now:
                return None                    # waits: a stale sample, or a restart's first
            used = stamp
        # The motion allowed before a sample counts as a jump is measured on the samples' own
        # stamps, never less than a nominal interval: real logs have stamps 1 ms apart for
        # samples 0.2 s apart, and a clamped stamp says nothing of the time that passed.
        raw_dt = stamp - self._last_raw_control_stamp if previous is not None else 0.0
        self._raw_control_dt = raw_dt
        self._jump_dt = max(raw_dt, _NOMINAL_JUMP_DT)
        if raw_dt > 0.0:
            self._control_intervals.append(raw_dt)
        self._last_control_stamp = used
        self._last_raw_control_stamp = stamp
        self._control_since_scan = True
        samples = self._track.samples
        if len(samples) >= MAX_BUFFERED_CONTROL:
            # No scan for long (laser down): predict through the older half now, exactly as
            # the next scan would, so that memory stays bounded.
            self._integrate_to(samples[len(samples) // 2][0])
        self.control_samples_used += 1
        return used

    # -- control inputs ----------------------------------------------------------------------

    def add_wheel_positions(self, stamp: float, left: float, right: float) -> None:
        """Buffer cumulative wheel angles (rad) measured at ``stamp`` (s)."""
        if self.config.control_source != 'joint_states':
            return
        if not (math.isfinite(left) and math.isfinite(right)):
            self._warn('wheel_nan', f'wheel positions ({left!r}, {right!r}) are not finite; '
                       'sample skipped')
            return
        used = self._accept_control(stamp, 'wheel', (self.add_wheel_positions,
                                                     (stamp, left, right)))
        if used is None:
            return
        # Plain floats: a few operations per sample, at the encoders' rate.
        radius = self.config.wheel_radius
        left, right = float(left), float(right)
        self._unwrap_wheels(left, right)
        travel_l = radius * left
        travel_r = radius * right
        offset_l, offset_r = self._wheel_offset
        last = self._track.last
        if last is not None:
            dt = self._jump_dt
            last_l, last_r = last[1].tolist()
            jump = max(abs(travel_l + offset_l - last_l), abs(travel_r + offset_r - last_r))
            if jump > self.config.max_wheel_speed * dt + 0.05:
                # An encoder reset or wrap: continue from the last reading without moving.
                self._warn('wheel_jump',
                           f'wheel travel jumped {jump:.3f} m in {dt:.3f} s (more than '
                           f'max_wheel_speed = {self.config.max_wheel_speed} m/s): encoder '
                           'reset or wrap; the jump is ignored')
                offset_l, offset_r = last_l - travel_l, last_r - travel_r
                self._wheel_offset = (offset_l, offset_r)
        self._track.append(used, np.array([travel_l + offset_l, travel_r + offset_r]),
                           clamped=used > stamp)
        # A later velocity sample (a message whose positions are NaN) integrates from here,
        # not from a velocity sample before these positions.
        self._velocity = None
        self._release_held()

    def _unwrap_wheels(self, left: float, right: float) -> None:
        """
        Take a wheel angle that went once round (±2π) as the turn it is, not a jump back.

        Some drivers report each wheel's angle modulo one turn, in (−π, π] or in [0, 2π).
        Between two readings of one of those ranges the change is read as one of change − 2π,
        change and change + 2π: the smallest that does not reverse the wheel's last direction
        (at rest, the smallest of the three: a change of more than π in one sample, 10 cm for
        a 3.3 cm wheel, is the wrap). A wrap of a turning wheel reads as a turn backwards; a
        gap in the readings (a dropout) as the motion it is, also in the first turn of a
        cumulative encoder that starts at 0. Angles out of those ranges are cumulative and
        never unwrapped.
        """
        previous = self._last_wheel_angles
        directions = self._last_wheel_directions
        self._last_wheel_angles = (left, right)
        if previous is None:
            self._last_wheel_directions = (0, 0)
            return
        offsets = list(self._wheel_offset)
        new_directions = list(directions)
        dt = self._raw_control_dt                          # since the last reading (s)
        for side, (before, now) in enumerate(zip(previous, (left, right))):
            change = now - before
            wrapping = (abs(before) <= _WRAP_LIMIT and abs(now) <= _WRAP_LIMIT) or (
                -_WRAP_SLACK <= min(before, now) and max(before, now) <= _TWO_PI + _WRAP_SLACK)
            if wrapping:
                going = directions[side]
                turns = min((k for k in (0, -1, 1) if (change + k * _TWO_PI) * going >= 0.0),
                            key=lambda k: abs(change + k * _TWO_PI))
                change += turns * _TWO_PI
                offsets[side] += turns * _TWO_PI * self.config.wheel_radius
            # The direction the wheel turns in, from a change the wheels can make; none at rest
            # or after an encoder reset (warned about as a wheel jump).
            plausible = (self.config.wheel_radius * abs(change)
                         <= self.config.max_wheel_speed * self._jump_dt + 0.05)
            turning = abs(change) >= WHEEL_AT_REST * max(dt, 1e-3)
            new_directions[side] = (1 if change > 0.0 else -1) if plausible and turning else 0
        self._wheel_offset = (offsets[0], offsets[1])
        self._last_wheel_directions = (new_directions[0], new_directions[1])

    def add_wheel_velocities(self, stamp: float, left: float, right: float) -> None:
        """Integrate wheel angular velocities (rad/s) measured at ``stamp`` (s)."""
        if self.config.control_source != 'joint_states':
            return
        if not (math.isfinite(left) and math.isfinite(right)):
            self._warn('wheel_nan', f'wheel velocities ({left!r}, {right!r}) are not finite; '
                       'sample skipped')
            return
        # Every check that can reject the sample comes before the clock sees its stamp.
        speed = self.config.wheel_radius * np.array([left, right], dtype=float)
        if float(np.max(np.abs(speed))) > self.config.max_wheel_speed:
            self._warn('wheel_jump', f'wheel speeds {speed.tolist()} m/s exceed '
                       f'max_wheel_speed = {self.config.max_wheel_speed} m/s; sample skipped')
            return
        used = self._accept_control(stamp, 'wheel', (self.add_wheel_velocities,
                                                     (stamp, left, right)))
        if used is None:
            return
        last = self._track.last
        if last is None or self._velocity is None:
            travel = np.zeros(2) if last is None else last[1]
        else:
            # Trapezoidal integration between the two velocity samples.
            t0, v0 = self._velocity
            travel = last[1] + 0.5 * (used - t0) * (v0 + speed)
        self._velocity = (used, speed)
        self._track.append(used, travel, clamped=used > stamp)
        # The wheels turned since the last angles: a change across the velocity samples is
        # not a wrap to undo.
        self._last_wheel_angles = None
        self._release_held()

    def add_odometry(self, stamp: float, pose: np.ndarray) -> None:
        """Buffer an odometry pose [x m, y m, θ rad] (odom frame) measured at ``stamp`` (s)."""
        if self.config.control_source != 'odom':
            return
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (3,) or not all(map(math.isfinite, pose.tolist())):
            self._warn('odom_nan', f'odometry pose {pose.tolist()!r} is not a finite (x, y, θ); '
                       'sample skipped')
            return
        used = self._accept_control(stamp, 'odom', (self.add_odometry, (stamp, pose)))
        if used is None:
            return
        pose = compose_pose(self._odom_offset, pose)
        last = self._track.last
        if last is not None:
            dt = self._jump_dt
            delta = relative_pose(last[1], pose)
            dx, dy, dth = delta.tolist()
            step = max(math.hypot(dx, dy), abs(dth) * 0.5 * self.config.ekf.wheel_separation)
            cfg = self.config
            if step > cfg.max_wheel_speed * dt + 0.05 or abs(dth) > cfg.max_turn_rate * dt + 0.1:
                self._warn('odom_jump',
                           f'odometry moved {math.hypot(delta[0], delta[1]):.3f} m / '
                           f'{math.degrees(delta[2]):.1f} deg in {dt:.3f} s (faster than '
                           f'max_wheel_speed = {cfg.max_wheel_speed} m/s or max_turn_rate = '
                           f'{cfg.max_turn_rate:.3g} rad/s): teleport; the jump is ignored')
                # Continue from the last pose: offset ⊕ new raw pose = last pose.
                self._odom_offset = compose_pose(last[1], relative_pose(pose, self._odom_offset))
                self._odom_offsets.append((used, self._odom_offset.copy()))
                pose = last[1].copy()
        self._track.append(used, pose, clamped=used > stamp)
        self._release_held()

    # -- scans -------------------------------------------------------------------------------

    def _wheel_steps(self, values: list[np.ndarray]) -> list[tuple[float, float]]:
        """(Δs_l, Δs_r) (m) between consecutive control values, odometry poses included."""
        if self.config.control_source == 'odom':
            b = self.config.ekf.wheel_separation
            return [wheel_travel_from_pose_delta(relative_pose(v0, v1), b)
                    for v0, v1 in zip(values[:-1], values[1:])]
        return [(float(v1[0] - v0[0]), float(v1[1] - v0[1]))
                for v0, v1 in zip(values[:-1], values[1:])]

    def _interpolate(self) -> Callable[[np.ndarray, np.ndarray, float], np.ndarray]:
        """Return how control values are interpolated: poses on SE(2), wheel travels linearly."""
        return _lerp_pose if self.config.control_source == 'odom' else _lerp

    def _integrate_to(self, stamp: float, *, scan: bool = False) -> None:
        """
        Predict the filter through the buffered control up to ``stamp``.

        ``scan``: for a scan at ``stamp``, which also takes the samples that came before it with
        clamped stamps (see :class:`_ControlTrack`).
        """
        odom = self.config.control_source == 'odom'
        samples = self._track.take_until(stamp, self._interpolate(), consume_unordered=scan)
        b = self.config.ekf.wheel_separation
        steps = [step for step in self._wheel_steps([v for _, v in samples])
                 if step[0] != 0.0 or step[1] != 0.0]
        if steps:
            self.filter.predict_travels(steps)
            if not odom:
                # Dead reckoning: the same steps, the pose alone (no noise).
                self._odom_pose = compose_motion(self._odom_pose, steps, b, 0.0)[0]
        if odom and samples:
            # The robot's own odom frame: the (interpolated) odometry pose itself.
            self._odom_pose = samples[-1][1].copy()

    def _validate_scan(self, scan: ScanInput) -> str | None:
        """Return why a scan cannot be used, or None."""
        # range_max may be +inf (some drivers and simulators); NaN fails the order test.
        values = (scan.angle_min, scan.angle_increment, scan.range_min)
        if not all(math.isfinite(v) for v in values):
            return f'non-finite scan geometry {values!r}'
        if scan.angle_increment == 0.0:
            return 'angle_increment is 0'
        if abs(scan.angle_increment) < MIN_ANGLE_INCREMENT:
            # All beams along one ray: the points of any range profile look like a line
            # through the laser itself, which would enter the map as a landmark.
            return (f'angle_increment {scan.angle_increment!r} rad is below '
                    f'{MIN_ANGLE_INCREMENT:g} rad in magnitude')
        ranges = np.asarray(scan.ranges)
        if ranges.ndim != 1 or ranges.size < 2:
            return f'{ranges.size} ranges (need at least 2)'
        span = abs(scan.angle_increment) * (ranges.size - 1)
        if span > 2.0 * math.pi + abs(scan.angle_increment) + 1e-6:
            return (f'{ranges.size} beams of {scan.angle_increment!r} rad span '
                    f'{math.degrees(span):.1f} deg, more than a full turn')
        if abs(scan.angle_min) > 2.0 * math.pi:
            return f'angle_min {scan.angle_min!r} rad is outside [-2π, 2π]'
        if not (0.0 <= scan.range_min < scan.range_max):
            return f'range limits [{scan.range_min!r}, {scan.range_max!r}] m are not ordered'
        return None

    def process_scan(self, scan: ScanInput) -> ScanResult | None:
        """
        Integrate control to the scan's stamp, extract its lines and update the filter.

        Held scans this one releases are processed first (see :meth:`take_results`).

        Parameters
        ----------
        scan : ScanInput
            The scan, raw.

        Returns
        -------
        ScanResult or None
            None when the scan was skipped (the reason is in :attr:`skipped` and a warning)
            or, without a warning, held until control reaches its stamp.

        """
        stamp = float(scan.stamp)
        if not math.isfinite(stamp) or stamp <= 0.0:
            self._skip_scan('scan_bad_stamp', f'scan stamp {stamp!r} is not a positive time; '
                            'scan skipped')
            return None
        if self.config.scan_time_offset:
            # From here on the scan is at the time it was taken.
            stamp += self.config.scan_time_offset
            scan = replace(scan, stamp=stamp, stamp_ns=None if scan.stamp_ns is None else
                           scan.stamp_ns + round(self.config.scan_time_offset * 1e9))
        problem = self._validate_scan(scan)
        if problem is not None:
            self._skip_scan('scan_malformed', f'scan skipped: {problem}')
            return None
        if self.config.laser_frame and scan.frame_id != self.config.laser_frame:
            self._warn('scan_frame', f'scan frame_id {scan.frame_id!r} is not the expected '
                       f'{self.config.laser_frame!r}; used with the configured laser mount')
        if scan.angle_max is not None:
            last_beam = scan.angle_min + (np.size(scan.ranges) - 1) * scan.angle_increment
            # One increment of slack: drivers differ on whether angle_max is the last beam.
            if not abs(scan.angle_max - last_beam) <= abs(scan.angle_increment) + 1e-6:
                self._warn('scan_angle_max',
                           f'scan angle_max {scan.angle_max!r} rad disagrees with angle_min + '
                           f'(n - 1)·angle_increment = {last_beam:.6f} rad for '
                           f'{np.size(scan.ranges)} ranges; beams placed by angle_increment')
        if self.config.deskew and scan.time_increment:
            sweep = (np.size(scan.ranges) - 1) * scan.time_increment
            if not (scan.time_increment > 0.0 and sweep <= MAX_SWEEP_TIME):
                self._warn('scan_time_increment',
                           f'scan time_increment {scan.time_increment!r} s makes a sweep of '
                           f'{sweep:.3g} s over {np.size(scan.ranges)} beams, not within '
                           f'(0, {MAX_SWEEP_TIME:g}] s: the scan is taken from one pose')
                scan = replace(scan, time_increment=0.0)
        self._note_control_lead(scan)
        return self._take_scan(scan)

    def _take_scan(self, scan: ScanInput) -> ScanResult | None:
        """Hold a validated scan until control reaches it, or process it now."""
        stamp = float(scan.stamp)
        if self._should_hold(stamp, self._sweep_end(scan)):
            while len(self._held) >= MAX_HELD_SCANS:
                self._process_held()
            self.release_expired(stamp)
            self._held.append(scan)
            return None
        self._flush_held()
        return self._process_now(scan)

    def _process_now(self, scan: ScanInput) -> ScanResult | None:
        """Process a validated scan: integrate, extract, update."""
        start = time.perf_counter()
        stamp = float(scan.stamp)
        used = self._check_clock(stamp, self._last_scan_stamp, 'scan',
                                 (self._process_deferred_scan, (scan,)))
        if used is None:
            if self._deferred_now:
                return None                    # waits: a stale scan, or a restart's first
            used = stamp
        self._last_scan_stamp = used
        self._integrate_to(used, scan=True)
        if self._track.samples and self._track.samples[0][0] - used > \
                self.config.max_stamp_regression:
            # Nothing at or before the scan: control and scans run on different clocks.
            self._warn('control_ahead_of_scan',
                       f'all buffered control is {self._track.samples[0][0] - used:.3f} s '
                       f'newer than scan stamp {used:.6f} s: control and scans are on '
                       'different clocks (use_sim_time?); the robot is taken as standing')
        t0 = time.perf_counter()
        motion = self._sweep_motion(scan, used)
        if motion is not None:
            self.scans_deskewed += 1
        angle_min, increment = scan.angle_min, scan.angle_increment
        if self.config.laser_upside_down:
            # Seen from below, the bearings turn the other way.
            angle_min, increment = -angle_min, -increment
        lines = extract_lines(np.asarray(scan.ranges, dtype=float), angle_min, increment,
                              scan.range_min, scan.range_max, config=self.config.lines,
                              motion=motion)
        extract_ms = 1e3 * (time.perf_counter() - t0)
        try:
            report = self.filter.update(lines)
        except ValueError as err:
            self._skip_scan('scan_bad_lines', f'scan skipped: {err}')
            return None
        self.scans_processed += 1
        return ScanResult(stamp=stamp, pose=self.filter.pose.copy(),
                          pose_cov=self.filter.pose_cov.copy(),
                          odom_pose=self._odom_pose.copy(), lines=lines, report=report,
                          input_odom_pose=self._input_odom_pose(),
                          extract_ms=extract_ms,
                          step_ms=1e3 * (time.perf_counter() - start), frame_id=scan.frame_id,
                          stamp_ns=scan.stamp_ns, restarts=self.restarts)

    def _sweep_motion(self, scan: ScanInput, start: float) -> np.ndarray | None:
        """
        Return the laser's pose at each beam of ``scan`` taken from ``start`` (s).

        From the control samples still buffered after the integration to ``start`` (the
        first is at ``start``), up to the sweep's end, interpolated there. None without
        deskew, without a time_increment, or without control after ``start``.
        """
        dt = scan.time_increment
        if not (self.config.deskew and dt > 0.0):
            return None
        n = int(np.size(scan.ranges))
        knots = self._track.peek_until(start + (n - 1) * dt, self._interpolate())
        if len(knots) < 2:
            return None                     # no control after the scan's time
        steps = np.array(self._wheel_steps([v for _, v in knots]))
        if not steps.any():
            return None                     # standing still: nothing to correct
        times = np.array([t for t, _ in knots])
        if not (np.abs(steps).max(axis=1) <= self.config.max_wheel_speed * np.diff(times)).all():
            # Control samples bunched in time (stamps clamped after going backwards) carry the
            # motion of a longer interval: faster than the wheels go, it is not the sweep's.
            self.scans_not_deskewed += 1
            return None
        # The motion the filter itself takes from these samples, step by step.
        poses = dead_reckon(steps, self.config.ekf.wheel_separation)
        beams = start + dt * np.arange(n)
        return sweep_motion(times, poses, beams, np.asarray(self.config.ekf.laser_mount))

    def _input_odom_pose(self) -> np.ndarray | None:
        """Return the dead reckoning in the odometry input's own frame (odom control), or None."""
        if self.config.control_source != 'odom':
            return None
        # The samples are offset ⊕ raw (the offset keeps the dead reckoning going over jumps),
        # with the offset in effect at the scan's time: a jump after it changed the offset
        # of the samples after it only.
        offsets = self._odom_offsets
        while len(offsets) >= 2 and offsets[1][0] <= self._last_scan_stamp:
            offsets.popleft()               # no older scan is processed any more
        return relative_pose(offsets[0][1], self._odom_pose)

    def map_to_odom(self) -> np.ndarray:
        """
        Transform map→odom (REP-105) implied by the estimate and the dead reckoning.

        Returns
        -------
        (3,) ndarray
            [x m, y m, θ rad] of the odom frame in the map frame, so that
            map→odom ⊕ odom→base = map→base.

        """
        base_in_map = self.filter.pose
        inv_odom = relative_pose(self._odom_pose, np.zeros(3))
        return compose_pose(base_in_map, inv_odom)
