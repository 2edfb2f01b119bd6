# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Line measurement model (seed section 2) and its inverse for landmark initialisation.

A landmark is an infinite line m = (α_w, r_w) in Hessian normal form in the map frame: the points
p with p·(cos α_w, sin α_w) = r_w, r_w ≥ 0. The laser sits at ``mount = (x_l m, y_l m, φ_l rad)``
in the robot (base) frame; with a zero mount the model is exactly the seed's
ẑ = (α_w − θ, r_w − x cos α_w − y sin α_w).
"""

from __future__ import annotations

import math

from ekf_slam_ros.core.motion import wrap_angle
import numpy as np

ZERO_MOUNT = np.zeros(3)
"""Laser at the robot's origin, facing forward."""


def laser_pose(pose: np.ndarray, mount: np.ndarray) -> tuple[float, float, float, float, float]:
    """
    Laser position in the map frame and its derivative with respect to θ.

    Parameters
    ----------
    pose : (3,) ndarray
        Robot [x m, y m, θ rad] in the map frame.
    mount : (3,) ndarray
        Laser [x_l m, y_l m, φ_l rad] in the robot frame.

    Returns
    -------
    tuple of float
        (x_s, y_s, ∂x_s/∂θ, ∂y_s/∂θ, θ + φ_l): laser position (m), its θ-derivative (m/rad)
        and the laser heading (rad).

    """
    # Python floats: called several times a scan, where numpy's scalar operations cost more.
    x, y, theta = float(pose[0]), float(pose[1]), float(pose[2])
    xl, yl, phi = float(mount[0]), float(mount[1]), float(mount[2])
    c, s = math.cos(theta), math.sin(theta)
    return (x + xl * c - yl * s, y + xl * s + yl * c, -xl * s - yl * c, xl * c - yl * s,
            theta + phi)


def predict_lines(pose: np.ndarray, landmarks: np.ndarray,
                  mount: np.ndarray = ZERO_MOUNT
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Predicted observations of map lines in the laser frame, with their Jacobians (seed §2).

    When the predicted r is negative the line is seen from its other side: α̂ += π, r̂ = −r̂ and
    the r-row of H changes sign. α̂ is wrapped to (−π, π].

    Parameters
    ----------
    pose : (3,) ndarray
        Robot [x m, y m, θ rad] in the map frame.
    landmarks : (m, 2) ndarray
        Lines [α_w rad, r_w m] in the map frame.
    mount : (3,) ndarray
        Laser [x_l m, y_l m, φ_l rad] in the robot frame.

    Returns
    -------
    z_hat : (m, 2) ndarray
        Predicted [α rad, r m ≥ 0] in the laser frame.
    H_pose : (m, 2, 3) ndarray
        ∂ẑ/∂(x, y, θ).
    H_landmark : (m, 2, 2) ndarray
        ∂ẑ/∂(α_w, r_w).

    """
    landmarks = np.asarray(landmarks, dtype=float).reshape(-1, 2)
    laser = laser_pose(pose, mount)
    ca, sa = np.cos(landmarks[:, 0]), np.sin(landmarks[:, 0])
    z_hat, flip = predict_observations(laser, landmarks, ca, sa)
    H_pose, H_landmark = line_jacobians(laser, ca, sa, flip)
    return z_hat, H_pose, H_landmark


def predict_observations(laser: tuple[float, float, float, float, float], landmarks: np.ndarray,
                         cos_a: np.ndarray, sin_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Predicted observations of map lines from a laser pose (seed §2), without Jacobians.

    Parameters
    ----------
    laser : tuple of float
        (x_s m, y_s m, ∂x_s/∂θ, ∂y_s/∂θ, heading rad) from :func:`laser_pose`, map frame.
    landmarks : (m, 2) ndarray
        Lines [α_w rad, r_w m] in the map frame.
    cos_a, sin_a : (m,) ndarray
        cos α_w and sin α_w of the lines.

    Returns
    -------
    z_hat : (m, 2) ndarray
        Predicted [α rad in (−π, π], r m ≥ 0] in the laser frame.
    flip : (m,) ndarray of bool
        Lines seen from their other side (α̂ += π, r̂ = −r̂ applied).

    """
    xs, ys, _, _, heading = laser
    alpha = landmarks[:, 0] - heading
    z_hat = np.empty((landmarks.shape[0], 2))
    r = z_hat[:, 1]
    np.subtract(landmarks[:, 1], xs * cos_a, out=r)
    r -= ys * sin_a
    flip = r < 0.0
    if flip.any():
        alpha[flip] += np.pi
        np.abs(r, out=r)
    z_hat[:, 0] = wrap_angle(alpha)
    return z_hat, flip


def line_jacobians(laser: tuple[float, float, float, float, float], cos_a: np.ndarray,
                   sin_a: np.ndarray, flip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Jacobians of the predicted observations of map lines (seed §2).

    Parameters
    ----------
    laser : tuple of float
        (x_s m, y_s m, ∂x_s/∂θ m/rad, ∂y_s/∂θ m/rad, heading rad) from :func:`laser_pose`.
    cos_a, sin_a : (m,) ndarray
        cos α_w and sin α_w of the lines at which the Jacobians are evaluated.
    flip : (m,) ndarray of bool
        Lines seen from their other side (r̂ < 0 before normalisation): their r-rows change
        sign.

    Returns
    -------
    H_pose : (m, 2, 3) ndarray
        ∂ẑ/∂(x, y, θ).
    H_landmark : (m, 2, 2) ndarray
        ∂ẑ/∂(α_w, r_w).

    """
    xs, ys, dxs, dys, _ = laser
    n = cos_a.shape[0]
    H_pose = np.zeros((n, 2, 3))
    H_landmark = np.zeros((n, 2, 2))
    H_pose[:, 0, 2] = -1.0
    H_landmark[:, 0, 0] = 1.0
    # The r-rows, with the sign of the side the line is seen from.
    sign = np.where(flip, 1.0, -1.0)                       # −1 on the usual side
    r_pose = H_pose[:, 1, :]
    np.multiply(cos_a, sign, out=r_pose[:, 0])
    np.multiply(sin_a, sign, out=r_pose[:, 1])
    np.multiply(dxs * cos_a + dys * sin_a, sign, out=r_pose[:, 2])
    r_landmark = H_landmark[:, 1, :]
    np.negative(sign, out=r_landmark[:, 1])
    np.multiply(xs * sin_a - ys * cos_a, r_landmark[:, 1], out=r_landmark[:, 0])
    return H_pose, H_landmark


def line_to_map(pose: np.ndarray, z: np.ndarray, mount: np.ndarray = ZERO_MOUNT
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Transform an observed line from the laser frame to the map frame (inverse of §2).

    α_w = α + θ + φ_l, r_w = r + x_s cos α_w + y_s sin α_w; when r_w < 0 the line is normalised
    (α_w += π, r_w = −r_w) and the r-row of both Jacobians changes sign.

    Parameters
    ----------
    pose : (3,) ndarray
        Robot [x m, y m, θ rad] in the map frame.
    z : (2,) ndarray
        Observed [α rad, r m] in the laser frame.
    mount : (3,) ndarray
        Laser [x_l m, y_l m, φ_l rad] in the robot frame.

    Returns
    -------
    m : (2,) ndarray
        [α_w rad, r_w m ≥ 0] in the map frame.
    J_pose : (2, 3) ndarray
        ∂m/∂(x, y, θ) (the seed's J_Tlw J_T).
    J_z : (2, 2) ndarray
        ∂m/∂(α, r) (the seed's J_z).

    """
    xs, ys, dxs, dys, heading = laser_pose(pose, mount)
    alpha_w = z[0] + heading
    ca, sa = np.cos(alpha_w), np.sin(alpha_w)
    r_w = z[1] + xs * ca + ys * sa
    dr_dalpha = -xs * sa + ys * ca
    J_pose = np.array([[0.0, 0.0, 1.0],
                       [ca, sa, dxs * ca + dys * sa + dr_dalpha]])
    J_z = np.array([[1.0, 0.0],
                    [dr_dalpha, 1.0]])
    if r_w < 0.0:
        alpha_w += np.pi
        r_w = -r_w
        J_pose[1] *= -1.0
        J_z[1] *= -1.0
    return np.array([wrap_angle(alpha_w), r_w]), J_pose, J_z
