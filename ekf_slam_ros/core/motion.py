# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Differential-drive motion model (seed section 1): prediction, Jacobians and noise.

State layout: ``x = [x, y, θ, α_1, r_1, ..., α_m, r_m]`` in the map frame, with the robot pose in
the first :data:`POSE_DIM` entries. Control ``u = (Δs_l, Δs_r)``: the distances (m) travelled by
the left and right wheels since the last prediction.

:func:`predict_pose`, :func:`motion_jacobians`, :func:`motion_noise` and
:func:`propagate_covariance` are the model of one step; the filter applies the steps up to a
scan at once with :func:`compose_motion` and :func:`propagate_composed`, which the tests check
against them step by step.
"""

from __future__ import annotations

import math

import numpy as np

POSE_DIM = 3
"""Number of robot pose entries at the head of the state vector."""

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle):
    """
    Wrap an angle (or an array of angles) to (−π, π].

    Parameters
    ----------
    angle : float or ndarray
        Angle(s) in rad.

    Returns
    -------
    float or ndarray
        The same angle(s) in (−π, π] rad.

    """
    if isinstance(angle, float):
        # Python's float % is numpy's np.mod (the sign of the divisor), bit for bit, at a
        # fraction of the cost: the filter wraps scalars (numpy's float64 scalars among them,
        # a float subclass) many times per scan.
        return math.pi - (math.pi - float(angle)) % _TWO_PI
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2.0 * np.pi)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


def predict_pose(pose: np.ndarray, ds_l: float, ds_r: float,
                 wheel_separation: float) -> np.ndarray:
    """
    Move a pose by one differential-drive step (seed §1, midpoint integration).

    ``x += Δs cos(θ + Δθ/2)``, ``y += Δs sin(θ + Δθ/2)``, ``θ += Δθ`` with
    ``Δs = (Δs_l + Δs_r)/2`` and ``Δθ = (Δs_r − Δs_l)/b``.

    Parameters
    ----------
    pose : (3,) ndarray
        [x m, y m, θ rad] in the map (or odom) frame.
    ds_l, ds_r : float
        Left and right wheel travel (m) over the step.
    wheel_separation : float
        Distance b (m) between the wheel contact points.

    Returns
    -------
    (3,) ndarray
        The new pose, θ wrapped to (−π, π].

    """
    ds = 0.5 * (ds_l + ds_r)
    dth = (ds_r - ds_l) / wheel_separation
    heading = pose[2] + 0.5 * dth
    return np.array([pose[0] + ds * math.cos(heading),
                     pose[1] + ds * math.sin(heading),
                     wrap_angle(pose[2] + dth)])


def motion_jacobians(pose: np.ndarray, ds_l: float, ds_r: float,
                     wheel_separation: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Jacobians of :func:`predict_pose` with respect to the pose and the control.

    Parameters
    ----------
    pose : (3,) ndarray
        [x m, y m, θ rad] before the step.
    ds_l, ds_r : float
        Left and right wheel travel (m).
    wheel_separation : float
        b (m).

    Returns
    -------
    F_x : (3, 3) ndarray
        ∂pose'/∂pose.
    F_u : (3, 2) ndarray
        ∂pose'/∂(Δs_l, Δs_r), in m/m and rad/m.

    """
    b = wheel_separation
    ds = 0.5 * (ds_l + ds_r)
    dth = (ds_r - ds_l) / b
    heading = pose[2] + 0.5 * dth
    c, s = math.cos(heading), math.sin(heading)
    F_x = np.array([[1.0, 0.0, -ds * s],
                    [0.0, 1.0, ds * c],
                    [0.0, 0.0, 1.0]])
    F_u = np.array([[0.5 * c + ds * s / (2.0 * b), 0.5 * c - ds * s / (2.0 * b)],
                    [0.5 * s - ds * c / (2.0 * b), 0.5 * s + ds * c / (2.0 * b)],
                    [-1.0 / b, 1.0 / b]])
    return F_x, F_u


def motion_noise(ds_l: float, ds_r: float, k: float) -> np.ndarray:
    """
    Control noise Q = diag(k|Δs_l|, k|Δs_r|) of seed §1.

    Parameters
    ----------
    ds_l, ds_r : float
        Left and right wheel travel (m).
    k : float
        Noise growth (m): the variance (m²) of a wheel's travel per metre travelled.

    Returns
    -------
    (2, 2) ndarray
        Q in m².

    """
    return np.diag([k * abs(ds_l), k * abs(ds_r)])


def propagate_covariance(P: np.ndarray, F_x: np.ndarray, F_u: np.ndarray,
                         Q: np.ndarray) -> None:
    """
    Apply P ← F P Fᵀ + F_u Q F_uᵀ in place, touching only the robot rows and columns.

    With F = blockdiag(F_x, I) the landmark block is unchanged, the robot/landmark block
    becomes F_x P_rm and the robot block F_x P_rr F_xᵀ + F_u Q F_uᵀ: O(n), not O(n³).

    Parameters
    ----------
    P : (3 + 2m, 3 + 2m) ndarray
        State covariance in the map frame (modified in place, kept symmetric).
    F_x : (3, 3) ndarray
        Pose Jacobian.
    F_u : (3, 2) ndarray
        Control Jacobian.
    Q : (2, 2) ndarray
        Control noise (m²).

    """
    p = POSE_DIM
    P_rr = F_x @ P[:p, :p] @ F_x.T + F_u @ Q @ F_u.T
    P[:p, :p] = 0.5 * (P_rr + P_rr.T)
    if P.shape[0] > p:
        P_rm = F_x @ P[:p, p:]
        P[:p, p:] = P_rm
        P[p:, :p] = P_rm.T


def wheel_travel_from_pose_delta(delta: np.ndarray,
                                 wheel_separation: float) -> tuple[float, float]:
    """
    Wheel travel (Δs_l, Δs_r) that explains a pose increment given in the start frame.

    Inverts the seed's midpoint model: Δθ is the heading change, and Δs the signed chord
    length (negative when the robot moved backwards). A lateral slip cannot be expressed by a
    differential drive and is absorbed into the chord.

    Parameters
    ----------
    delta : (3,) ndarray
        [dx m, dy m, dθ rad]: the end pose expressed in the start pose's frame.
    wheel_separation : float
        b (m).

    Returns
    -------
    tuple of float
        (Δs_l, Δs_r) in m.

    """
    dx, dy, dth = float(delta[0]), float(delta[1]), float(wrap_angle(delta[2]))
    chord = math.hypot(dx, dy)
    # Forward when the chord points within ±90° of the mid-step heading.
    if chord > 0.0 and math.cos(math.atan2(dy, dx) - 0.5 * dth) < 0.0:
        chord = -chord
    half = 0.5 * wheel_separation * dth
    return chord - half, chord + half


def twist_between(pose_a: np.ndarray, pose_b: np.ndarray, dt: float, wheel_separation: float,
                  k: float) -> tuple[np.ndarray, np.ndarray]:
    """
    Body-frame velocity between two dead-reckoning poses and its covariance (seed §1 noise).

    Parameters
    ----------
    pose_a, pose_b : (3,) ndarray
        [x m, y m, θ rad] at the start and the end (odom frame).
    dt : float
        Time between them (s), > 0.
    wheel_separation : float
        b (m).
    k : float
        Noise growth (m), as in :func:`motion_noise`.

    Returns
    -------
    twist : (3,) ndarray
        [v_x m/s, v_y m/s, ω rad/s] in the body frame at ``pose_a``.
    cov : (3, 3) ndarray
        F_u Q F_uᵀ / dt² of the net wheel travel that gives the motion (Q = diag(k|Δs_l|,
        k|Δs_r|)), in (m/s)², m·rad/s², (rad/s)².

    """
    delta = relative_pose(pose_a, pose_b)
    ds_l, ds_r = wheel_travel_from_pose_delta(delta, wheel_separation)
    # F_u Q F_uᵀ of motion_jacobians at heading 0 and motion_noise, entry by entry: this runs
    # at every scan, where 3 × 3 numpy products cost more than the arithmetic.
    b = wheel_separation
    ds = 0.5 * (ds_l + ds_r)
    heading = 0.5 * (ds_r - ds_l) / b
    c, s = math.cos(heading), math.sin(heading)
    f = ds / (2.0 * b)
    columns = ((0.5 * c + f * s, 0.5 * s - f * c, -1.0 / b),       # ∂/∂Δs_l
               (0.5 * c - f * s, 0.5 * s + f * c, 1.0 / b))        # ∂/∂Δs_r
    q = (k * abs(ds_l), k * abs(ds_r))
    scale = 1.0 / (dt * dt)
    cov = np.empty((3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[i, j] = cov[j, i] = scale * (columns[0][i] * q[0] * columns[0][j]
                                             + columns[1][i] * q[1] * columns[1][j])
    return delta / dt, cov


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """
    Pose b expressed in the frame of pose a (a⁻¹ ⊕ b).

    Parameters
    ----------
    a, b : (3,) ndarray
        [x m, y m, θ rad] in a common frame.

    Returns
    -------
    (3,) ndarray
        [dx m, dy m, dθ rad] in a's frame.

    """
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[2] - a[2])])


def compose_pose(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """
    Pose a ⊕ d: the increment d (in a's frame) applied to a.

    Parameters
    ----------
    a : (3,) ndarray
        [x m, y m, θ rad].
    d : (3,) ndarray
        [dx m, dy m, dθ rad] in a's frame.

    Returns
    -------
    (3,) ndarray
        The composed pose in a's parent frame.

    """
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * d[0] - s * d[1], a[1] + s * d[0] + c * d[1],
                     wrap_angle(a[2] + d[2])])


def yaw_from_quaternion(qx, qy, qz, qw):
    """
    Return the yaw (rad) of quaternions: the rotation about z of the ZYX Euler angles.

    Parameters
    ----------
    qx, qy, qz, qw : float or ndarray
        Quaternion components, same shape; need not be normalised.

    Returns
    -------
    float or ndarray
        Yaw (rad) in (−π, π].

    """
    # w² + x² − y² − z² instead of 1 − 2(y² + z²): the same for unit quaternions, and scale-free.
    return np.arctan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)


def compose_motion(pose: np.ndarray, travels: np.ndarray, wheel_separation: float, k: float,
                   *, first_correction: tuple[float, float] = (0.0, 0.0)
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Several consecutive steps of :func:`predict_pose` as one: pose, Jacobian and noise.

    The steps' pose Jacobians F_i = I + a_i e_x e_θᵀ + b_i e_y e_θᵀ multiply to
    F = I + (Σa_i) e_x e_θᵀ + (Σb_i) e_y e_θᵀ, and the noise accumulates as
    Q_c ← F_i Q_c F_iᵀ + F_u,i Q_i F_u,iᵀ, so P_rr ← F P_rr Fᵀ + Q_c and P_rm ← F P_rm give
    the same covariance as applying the steps one by one (seed §1), while the O(n)
    robot/landmark block is touched once. Evaluated in plain floats (the 3 × 3 algebra of a
    step costs less than one numpy call).

    Parameters
    ----------
    pose : (3,) ndarray
        [x m, y m, θ rad] before the first step, map frame.
    travels : (k, 2) array_like
        Left and right wheel travel (m) of each step, in order.
    wheel_separation : float
        b (m).
    k : float
        Noise growth (m), as in :func:`motion_noise`.
    first_correction : tuple of float
        (δx, δy) (m) added to the first step's position/heading Jacobian column as
        (−δy, δx): the first-estimates correction of the last update (zero without FEJ).

    Returns
    -------
    pose : (3,) ndarray
        The pose after the last step, θ wrapped to (−π, π].
    F : (3, 3) ndarray
        ∂pose_k/∂pose_0.
    Q : (3, 3) ndarray
        Accumulated control noise (m², m·rad, rad²) in the frame of the last step.

    """
    b = float(wheel_separation)
    two_b = 2.0 * b
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    sum_a = sum_b = 0.0
    q00 = q01 = q02 = q11 = q12 = q22 = 0.0
    cx, cy = float(first_correction[0]), float(first_correction[1])
    for ds_l, ds_r in np.asarray(travels, dtype=float).reshape(-1, 2).tolist():
        ds = 0.5 * (ds_l + ds_r)
        dth = (ds_r - ds_l) / b
        heading = th + 0.5 * dth
        c, s = math.cos(heading), math.sin(heading)
        a = -ds * s - cy
        bb = ds * c + cx
        cx = cy = 0.0
        # Q_c ← F_i Q_c F_iᵀ, F_i = I + a e_x e_θᵀ + bb e_y e_θᵀ.
        q00 += 2.0 * a * q02 + a * a * q22
        q01 += a * q12 + bb * q02 + a * bb * q22
        q11 += 2.0 * bb * q12 + bb * bb * q22
        q02 += a * q22
        q12 += bb * q22
        # + F_u Q_i F_uᵀ with Q_i = diag(k|Δs_l|, k|Δs_r|).
        u00 = 0.5 * c + ds * s / two_b
        u01 = 0.5 * c - ds * s / two_b
        u10 = 0.5 * s - ds * c / two_b
        u11 = 0.5 * s + ds * c / two_b
        u20 = -1.0 / b
        u21 = 1.0 / b
        ql = k * abs(ds_l)
        qr = k * abs(ds_r)
        q00 += u00 * u00 * ql + u01 * u01 * qr
        q01 += u00 * u10 * ql + u01 * u11 * qr
        q02 += u00 * u20 * ql + u01 * u21 * qr
        q11 += u10 * u10 * ql + u11 * u11 * qr
        q12 += u10 * u20 * ql + u11 * u21 * qr
        q22 += u20 * u20 * ql + u21 * u21 * qr
        sum_a += a
        sum_b += bb
        x += ds * c
        y += ds * s
        th = wrap_angle(th + dth)
    F = np.array([[1.0, 0.0, sum_a], [0.0, 1.0, sum_b], [0.0, 0.0, 1.0]])
    Q = np.array([[q00, q01, q02], [q01, q11, q12], [q02, q12, q22]])
    return np.array([x, y, th]), F, Q


def dead_reckon(travels: np.ndarray, wheel_separation: float) -> np.ndarray:
    """
    Poses along consecutive wheel travels from the origin (seed §1, no noise).

    Parameters
    ----------
    travels : (k, 2) array_like
        Left and right wheel travel (m) of each step, in order.
    wheel_separation : float
        b (m).

    Returns
    -------
    (k + 1, 3) ndarray
        [x m, y m, θ rad] before the first step (zeros) and after each step, in the frame of
        the first pose; θ is not wrapped, so it stays continuous along the steps.

    """
    b = float(wheel_separation)
    x = y = th = 0.0
    out = [(0.0, 0.0, 0.0)]
    for ds_l, ds_r in np.asarray(travels, dtype=float).reshape(-1, 2).tolist():
        ds = 0.5 * (ds_l + ds_r)
        dth = (ds_r - ds_l) / b
        heading = th + 0.5 * dth
        x += ds * math.cos(heading)
        y += ds * math.sin(heading)
        th += dth
        out.append((x, y, th))
    return np.array(out)


def sweep_motion(knot_times: np.ndarray, knot_poses: np.ndarray, beam_times: np.ndarray,
                 mount: np.ndarray) -> np.ndarray:
    """
    Return the laser's pose at each beam's time, in the laser frame at the reference time.

    A laser that sweeps its beams one after the other while the robot moves sees each beam
    from another pose; with these poses every point is put where the laser was at the
    reference time: p ← R(θ_i) p + (x_i, y_i). The robot's motion is interpolated linearly
    between the knots (the control samples of the sweep) and held at the last knot beyond it.

    Parameters
    ----------
    knot_times : (k,) ndarray
        Increasing times (s), the first the scan's reference time.
    knot_poses : (k, 3) ndarray
        Robot [x m, y m, θ rad] at those times in the robot frame at the reference time (the
        first is zeros); θ continuous (not wrapped).
    beam_times : (n,) ndarray
        Time (s) of each beam.
    mount : (3,) ndarray
        Laser [x_l m, y_l m, φ_l rad] in the robot frame.

    Returns
    -------
    (n, 3) ndarray
        [x m, y m, θ rad] of the laser at each beam's time, in the laser frame at the
        reference time: M⁻¹ ⊕ δ_i ⊕ M with δ_i the robot's motion and M the mount.

    """
    knot_poses = np.asarray(knot_poses, dtype=float).reshape(-1, 3)
    dx = np.interp(beam_times, knot_times, knot_poses[:, 0])
    dy = np.interp(beam_times, knot_times, knot_poses[:, 1])
    dth = np.interp(beam_times, knot_times, knot_poses[:, 2])
    xl, yl, phi = float(mount[0]), float(mount[1]), float(mount[2])
    c, s = np.cos(dth), np.sin(dth)
    # δ ⊕ M, then seen from M: the laser at the beam's time in the reference laser frame.
    qx = dx + c * xl - s * yl - xl
    qy = dy + s * xl + c * yl - yl
    cp, sp = math.cos(phi), math.sin(phi)
    return np.column_stack([cp * qx + sp * qy, -sp * qx + cp * qy, dth])


def propagate_composed(P: np.ndarray, F: np.ndarray, Q: np.ndarray) -> None:
    """
    Apply P ← F P Fᵀ + Q in place to the robot rows and columns (F, Q from compose_motion).

    Parameters
    ----------
    P : (3 + 2m, 3 + 2m) ndarray
        State covariance in the map frame (modified in place, kept symmetric).
    F : (3, 3) ndarray
        Pose Jacobian of the composed motion.
    Q : (3, 3) ndarray
        Its accumulated noise (symmetric).

    """
    p = POSE_DIM
    P_rr = F @ P[:p, :p] @ F.T + Q
    P[:p, :p] = 0.5 * (P_rr + P_rr.T)
    if P.shape[0] > p:
        P_rm = F @ P[:p, p:]
        P[:p, p:] = P_rm
        P[p:, :p] = P_rm.T
