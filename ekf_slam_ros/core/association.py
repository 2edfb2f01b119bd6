# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Data association of observed lines with map lines (seed section 3).

Pure functions over the filter state. The pipeline for one scan is

1. predicted lines ẑ_j and Jacobians for every landmark j (seed §2, O(m));
2. the predicted innovation covariance H_j P H_jᵀ of every landmark from the sparse blocks
   (pose columns and the landmark's two columns) — never a dense 2 × (3 + 2m) H;
3. the individual-compatibility matrix d²_ij = v_ijᵀ S_ij⁻¹ v_ij over all (observation,
   landmark) pairs with S_ij = H_j P H_jᵀ + R_i, gated at χ²₂(gate_confidence). A cheap exact
   bound (vᵀS⁻¹v ≥ v_a² / S_aa for SPD S) discards most pairs before any 2 × 2 solve;
4. the segment-extent test, on the pairs the bound of step 3 lets through (it decides nothing
   elsewhere): the observed segment, in the map frame, projected on the landmark's direction
   must overlap the landmark's known extent or come within ``extent_gap``; this keeps a
   collinear wall in another room from being matched;
5. a unique, jointly compatible assignment. Joint Compatibility Branch and Bound (JCBB, Neira &
   Tardós 2001) when the number of compatible pairs is at most ``jcbb_max_pairs``: it maximises
   the number of pairings; observations with the fewest options are expanded first and each
   observation's options in order of increasing d², so among hypotheses of equal size the first
   found is the nearest-first one. The joint d² is grown incrementally with the Cholesky factor
   of the hypothesis' S (O(h²) per node). When no observation has a rival, the full hypothesis
   is tested once (with ``prepare_update``, from the stacked update's own P Hᵀ, S and its
   Cholesky solve, which the update then reuses: :func:`gain_parts`). The search is capped
   at ``jcbb_max_nodes`` nodes; when the cap is hit, the better of the best hypothesis found
   so far and the assignment below is kept (both jointly compatible). Above
   ``jcbb_max_pairs`` the optimal assignment on d² (Hungarian,
   ``scipy.optimize.linear_sum_assignment``) is followed by a joint test that drops the pair
   with the largest individual d² until the rest is jointly compatible.

Observations are then classified: matched; ambiguous (compatible with some landmark but left
unassigned — dropped, never mapped); near (outside every individual gate but inside a wider
exclusion gate of an extent-compatible landmark — dropped, since a true observation of a known
line falls outside a 99 % gate once in a hundred times and must not start a duplicate);
unmatched (none of these — a new-landmark candidate). A pair is compatible when it is inside
the χ² gate and passes the extent test.

Innovations compare the observation in whichever of its two equivalent forms (α, r) and
(α + π, −r) is nearer the prediction, so a line seen edge-on (laser within noise of the line)
does not jump by π between scans.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
import math

from ekf_slam_ros.core.measurement import laser_pose, line_jacobians, predict_observations
from ekf_slam_ros.core.motion import POSE_DIM, wrap_angle
import numpy as np
from scipy.linalg.blas import dtrsm
from scipy.linalg.lapack import dposv, dpotrf, dpotrs, dtrtrs
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

_BIG_COST = 1e12
"""Assignment cost of an incompatible pair (finite, so the Hungarian solver always succeeds)."""

_SCREEN_MIN_LANDMARKS = 128
"""From this many landmarks on, :func:`reachable_landmarks` runs before the exact H P Hᵀ
(below it, the exact products of all landmarks cost less than the screen)."""


@lru_cache(maxsize=256)
def chi2_threshold(confidence: float, dof: int) -> float:
    """
    χ² quantile used as a gate.

    Parameters
    ----------
    confidence : float
        Probability mass inside the gate, in (0, 1).
    dof : int
        Degrees of freedom (2 per line pairing).

    Returns
    -------
    float
        chi2.ppf(confidence, dof).

    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f'confidence must be in (0, 1), got {confidence!r}')
    if dof < 1:
        raise ValueError(f'dof must be >= 1, got {dof!r}')
    return float(chi2.ppf(confidence, dof))


def innovations(z: np.ndarray, z_hat: np.ndarray) -> np.ndarray:
    """
    All innovations v_ij = z_i − ẑ_j with α wrapped to (−π, π].

    Parameters
    ----------
    z : (k, 2) ndarray
        Observed [α rad, r m] in the laser frame.
    z_hat : (m, 2) ndarray
        Predicted [α rad, r m] in the laser frame.

    Returns
    -------
    (k, m, 2) ndarray
        [v_α rad, v_r m].

    """
    v = z[:, None, :] - z_hat[None, :, :]
    v[..., 0] = wrap_angle(v[..., 0])
    return v


def innovations_nearest(z: np.ndarray, z_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Innovations against the nearer of an observation's two (α, r) forms.

    (α, r) and (α + π, −r) are the same line. Near r = 0 (the laser close to the line) noise
    can put the observation and the prediction on opposite sides, making their α differ by
    about π although the lines agree; the measurement model is smooth in the unnormalised form,
    so the observation is written as (α + π, −r) whenever that brings its α closer to α̂. Far
    from r = 0 the flipped form has a large r innovation and fails the gate as it should.

    Parameters
    ----------
    z : (k, 2) ndarray
        Observed [α rad, r m ≥ 0] in the laser frame.
    z_hat : (m, 2) ndarray
        Predicted [α rad, r m ≥ 0] in the laser frame.

    Returns
    -------
    v : (k, m, 2) ndarray
        [v_α rad in [−π/2, π/2], v_r m].
    flipped : (k, m) ndarray of bool
        Pairs where the (α + π, −r) form was used; its covariance has the α/r term negated.

    """
    d = z[:, None, 0] - z_hat[None, :, 0]
    turns = np.round(d * (1.0 / np.pi))
    flipped = (turns.astype(np.int64) & 1).astype(bool)
    v = np.empty(d.shape + (2,))
    v[..., 0] = d - turns * np.pi
    v[..., 1] = np.where(flipped, -z[:, None, 1], z[:, None, 1]) - z_hat[None, :, 1]
    return v, flipped


def _pair_covariance(R: np.ndarray, pairs: np.ndarray, flipped: np.ndarray) -> np.ndarray:
    """Observation covariance (n, 2, 2) of each (observation, landmark) pair's form."""
    R_pairs = R[pairs[:, 0]].copy()
    sign = np.where(flipped[pairs[:, 0], pairs[:, 1]], -1.0, 1.0)
    R_pairs[:, 0, 1] *= sign
    R_pairs[:, 1, 0] *= sign
    return R_pairs


def landmark_blocks(P: np.ndarray, m: int, which: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Blocks of P needed by the sparse measurement Jacobians.

    Parameters
    ----------
    P : (3 + 2m, 3 + 2m) ndarray
        State covariance in the map frame.
    m : int
        Number of landmarks.
    which : (w,) ndarray of int, optional
        Landmark indices to return the blocks of, in this order; None: all m.

    Returns
    -------
    P_rr : (3, 3) ndarray
        Robot block.
    P_rl : (w, 3, 2) ndarray
        Robot/landmark cross blocks, one per landmark.
    P_ll : (w, 2, 2) ndarray
        Diagonal landmark blocks.

    """
    p = POSE_DIM
    n = p + 2 * m
    P_rr = P[:p, :p]
    P_rl = P[:p, p:n].reshape(p, m, 2).transpose(1, 0, 2)
    diag = np.diagonal(P)[p:n].reshape(m, 2)
    off = np.diagonal(P, offset=1)[p:n:2]
    if which is not None and which.shape[0] < m:
        P_rl, diag, off = P_rl[which], diag[which], off[which]
    m = off.shape[0]
    diag = diag.ravel()
    P_ll = np.empty((m, 2, 2))
    P_ll[:, 0, 0] = diag[0::2]
    P_ll[:, 1, 1] = diag[1::2]
    P_ll[:, 0, 1] = off
    P_ll[:, 1, 0] = off
    return P_rr, P_rl, P_ll


def reachable_landmarks(z: np.ndarray, R: np.ndarray, z_hat: np.ndarray, H_pose: np.ndarray,
                        H_landmark: np.ndarray, P: np.ndarray, gate: float) -> np.ndarray:
    """
    Landmarks some observation may be inside the χ² gate of, from a bound on the r-innovation.

    A pair can only be inside the gate if v_r² ≤ gate (S_rr + R_rr). The bound uses
    √S_rr ≤ Σ_i |h_i| σ_i (the r-row h of H at the five entries it touches and their standard
    deviations: |cov(a, b)| ≤ σ_a σ_b), and |v_r| ≥ ||r| − r̂| in either form of the
    observation. It needs only the diagonal of P, so it costs O(m) while the exact S_rr costs a
    5 × 5 product per landmark. Every landmark it leaves out fails the exact gate too.

    Parameters
    ----------
    z : (k, 2) ndarray
        Observed [α rad, r m] in the laser frame.
    R : (k, 2, 2) ndarray
        Observation covariances (rad², rad·m, m²).
    z_hat : (m, 2) ndarray
        Predicted [α rad, r m ≥ 0] in the laser frame.
    H_pose, H_landmark : ndarray
        (m, 2, 3) ∂ẑ/∂(x, y, θ) and (m, 2, 2) ∂ẑ/∂(α_w, r_w) of every landmark.
    P : (3 + 2m, 3 + 2m) ndarray
        State covariance.
    gate : float
        χ²₂ threshold.

    Returns
    -------
    (w,) ndarray of int
        Increasing landmark indices that pass.

    """
    p = POSE_DIM
    m = z_hat.shape[0]
    sd = np.sqrt(np.maximum(np.diagonal(P)[:p + 2 * m], 0.0))
    bound = (np.abs(H_pose[:, 1, :]) @ sd[:p]
             + (np.abs(H_landmark[:, 1, :]) * sd[p:].reshape(m, 2)).sum(axis=1))
    # A relative slack covers the rounding of the exact S_rr against this bound.
    limit = gate * (1.0 + 1e-9) * ((bound * bound)[None, :] + R[:, None, 1, 1])
    gap = np.abs(z[:, None, 1]) - z_hat[None, :, 1]
    return np.flatnonzero((gap * gap <= limit).any(axis=0))


def _on_all_landmarks(values: np.ndarray, reach: np.ndarray, m: int) -> np.ndarray:
    """Spread (k, w, ...) values of the landmarks ``reach`` to (k, m, ...), zero elsewhere."""
    if reach.shape[0] == m:
        return values
    out = np.zeros((values.shape[0], m) + values.shape[2:], dtype=values.dtype)
    out[:, reach] = values
    return out


def predicted_covariance(H_pose: np.ndarray, H_landmark: np.ndarray, P_rr: np.ndarray,
                         P_rl: np.ndarray, P_ll: np.ndarray) -> np.ndarray:
    """
    H_j P H_jᵀ of every landmark from the sparse blocks (seed §3), O(m).

    H_j P H_jᵀ = [H_p H_l] [[P_rr, P_rl], [P_lr, P_ll]] [H_p H_l]ᵀ with the 5 × 5 block of P
    that H_j touches, as two batched products over all landmarks (no Python loop).

    Parameters
    ----------
    H_pose : (m, 2, 3) ndarray
        ∂ẑ_j/∂(x, y, θ).
    H_landmark : (m, 2, 2) ndarray
        ∂ẑ_j/∂(α_j, r_j).
    P_rr, P_rl, P_ll : ndarray
        Blocks of P, see :func:`landmark_blocks`.

    Returns
    -------
    (m, 2, 2) ndarray
        Predicted measurement covariance (rad², rad·m, m²) without the observation noise,
        exactly symmetric.

    """
    m = H_pose.shape[0]
    p = H_pose.shape[2]
    J = np.concatenate([H_pose, H_landmark], axis=2)                    # (m, 2, p + 2)
    P_j = np.empty((m, p + 2, p + 2))
    P_j[:, :p, :p] = P_rr
    P_j[:, :p, p:] = P_rl
    P_j[:, p:, :p] = P_rl.transpose(0, 2, 1)
    P_j[:, p:, p:] = P_ll
    S = (J @ P_j) @ J.transpose(0, 2, 1)
    S[:, 1, 0] = S[:, 0, 1]
    return S


def _predict_at(pose: np.ndarray, landmarks: np.ndarray, linearisation: np.ndarray | None,
                mount: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float, float],
                           np.ndarray, np.ndarray]:
    """
    ẑ at the estimate and the Jacobians at the linearisation point, on the estimate's side.

    ẑ comes from :func:`~ekf_slam_ros.core.measurement.predict_observations`, as in
    ``predict_lines``, and the Jacobians only once, at the linearisation point. Also returns
    the laser (x_s m, y_s m, heading rad) and cos α_w, sin α_w of the estimate, reused by the
    extent test.
    """
    laser = laser_pose(pose, mount)
    ca, sa = np.cos(landmarks[:, 0]), np.sin(landmarks[:, 0])
    z_hat, seen_behind = predict_observations(laser, landmarks, ca, sa)
    if linearisation is None:
        H_pose, H_landmark = line_jacobians(laser, ca, sa, seen_behind)
    else:
        # At the linearisation point, with the r-rows signed by the side the estimate is
        # seen from (the innovation uses the estimate's side).
        H_pose, H_landmark = line_jacobians(laser, np.cos(linearisation[:, 0]),
                                            np.sin(linearisation[:, 0]), seen_behind)
    return z_hat, H_pose, H_landmark, (laser[0], laser[1], laser[4]), ca, sa


def segments_to_map(pose: np.ndarray, endpoints: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """
    Observed segment endpoints from the laser frame to the map frame.

    Parameters
    ----------
    pose : (3,) ndarray
        Robot [x m, y m, θ rad] in the map frame.
    endpoints : (k, 2, 2) ndarray
        Segment ends [[x0, y0], [x1, y1]] (m) in the laser frame.
    mount : (3,) ndarray
        Laser [x_l m, y_l m, φ_l rad] in the robot frame.

    Returns
    -------
    (k, 2, 2) ndarray
        The same ends (m) in the map frame.

    """
    xs, ys, _, _, heading = laser_pose(pose, mount)
    return _segments_from_laser(endpoints, xs, ys, heading)


def _segments_from_laser(endpoints: np.ndarray, xs: float, ys: float,
                         heading: float) -> np.ndarray:
    """Segment ends (k, 2, 2) from the laser frame to the map, laser at (xs, ys, heading)."""
    c, s = math.cos(heading), math.sin(heading)
    return endpoints @ np.array([[c, s], [-s, c]]) + np.array([xs, ys])


def extent_compatibility(segments_map: np.ndarray, landmarks: np.ndarray, extents: np.ndarray,
                         gap: float) -> np.ndarray:
    """
    Segment-extent test of every (observation, landmark) pair.

    Parameters
    ----------
    segments_map : (k, 2, 2) ndarray
        Observed segment ends (m) in the map frame.
    landmarks : (m, 2) ndarray
        [α_w rad, r_w m] in the map frame.
    extents : (m, 2) ndarray
        Known [t_min m, t_max m] of each landmark along its direction (−sin α_w, cos α_w).
    gap : float
        Largest gap (m) between the projected segment and the extent still accepted.

    Returns
    -------
    (k, m) ndarray of bool
        True where the projected segment overlaps [t_min − gap, t_max + gap].

    """
    k, m = segments_map.shape[0], landmarks.shape[0]
    obs, lm = np.divmod(np.arange(k * m), m)                      # every pair, row by row
    return _extent_overlap_pairs(segments_map[obs], -np.sin(landmarks[lm, 0]),
                                 np.cos(landmarks[lm, 0]), extents[lm], gap).reshape(k, m)


def _extent_overlap_pairs(segments_map: np.ndarray, dir_x: np.ndarray, dir_y: np.ndarray,
                          extents: np.ndarray, gap: float) -> np.ndarray:
    """
    Test the segment extents of p given (observation, landmark) pairs.

    segments_map (p, 2, 2) m, each pair's observed segment in the map frame; dir_x, dir_y (p,)
    its landmark's direction (−sin α_w, cos α_w); extents (p, 2) m its landmark's extent.
    Returns (p,) bool.
    """
    t = segments_map[:, :, 0] * dir_x[:, None] + segments_map[:, :, 1] * dir_y[:, None]
    t_lo = np.minimum(t[:, 0], t[:, 1])
    t_hi = np.maximum(t[:, 0], t[:, 1])
    return (t_hi >= extents[:, 0] - gap) & (t_lo <= extents[:, 1] + gap)


def stacked_jacobian(lm: np.ndarray, H_pose: np.ndarray, H_landmark: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """
    State indices and stacked measurement Jacobian of q matched landmarks (seed §4).

    Parameters
    ----------
    lm : (q,) ndarray of int
        Landmark indices (state order) of the matches.
    H_pose : (m, 2, 3) ndarray
        ∂ẑ_j/∂(x, y, θ) of every landmark.
    H_landmark : (m, 2, 2) ndarray
        ∂ẑ_j/∂(α_j, r_j) of every landmark.

    Returns
    -------
    idx : (3 + 2q,) ndarray of int
        The state entries H touches: the pose, then each match's (α, r).
    H : (2q, 3 + 2q) ndarray
        The stacked Jacobian on those entries; columns 3 + 2i + (0, 1) are match i's
        landmark block.

    """
    p = POSE_DIM
    q = lm.shape[0]
    idx = np.concatenate([np.arange(p), (p + 2 * lm[:, None] + np.arange(2)).ravel()])
    H = np.zeros((q, 2, p + 2 * q))
    H[:, :, :p] = H_pose[lm]
    rows = np.arange(q)
    H[:, :, p:].reshape(q, 2, q, 2)[rows, :, rows, :] = H_landmark[lm]
    return idx, H.reshape(2 * q, p + 2 * q)


def solve_spd(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """
    S⁻¹ B for a symmetric positive definite S (d, d) and B (d, ...), by Cholesky (LAPACK posv).

    Falls back to the LU solve when the factorisation fails (S not numerically positive
    definite), which raises numpy.linalg.LinAlgError for a singular S.
    """
    _, sol, info = dposv(S, B)
    if info != 0:
        return np.linalg.solve(S, B)
    return sol


@dataclass(frozen=True)
class GainParts:
    """
    The stacked update's products for a set of matches, shared by the joint test and the update.

    The n-long arrays are Fortran-ordered (n, 2q), i.e. their transposes are C-contiguous rows
    of the state: that is the layout in which BLAS takes them without a copy.

    Attributes
    ----------
    idx : (3 + 2q,) ndarray of int
        State entries the stacked H touches (see :func:`stacked_jacobian`).
    H : (2q, 3 + 2q) ndarray
        Stacked Jacobian on those entries.
    PHt : (n, 2q) ndarray
        P Hᵀ over the whole state.
    S : (2q, 2q) ndarray
        H P Hᵀ + R, exactly symmetric.
    K : (n, 2q) ndarray
        The gain P Hᵀ S⁻¹.
    weighted : (2q,) ndarray
        S⁻¹ v.
    nis : float
        vᵀ S⁻¹ v, the joint squared Mahalanobis distance.

    """

    idx: np.ndarray
    H: np.ndarray
    PHt: np.ndarray
    S: np.ndarray
    K: np.ndarray
    weighted: np.ndarray
    nis: float


def stacked_innovation(matches: np.ndarray, R: np.ndarray, P: np.ndarray,
                       H_pose: np.ndarray, H_landmark: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Stacked H, P Hᵀ and S = H P Hᵀ + R of q matches (seed §4), on the touched columns of P.

    Parameters
    ----------
    matches : (q, 2) ndarray of int
        [observation, landmark] pairs.
    R : (q, 2, 2) ndarray
        Their observation covariances, in the innovations' form.
    P : (n, n) ndarray
        State covariance.
    H_pose, H_landmark : ndarray
        Per-landmark Jacobians, as for :func:`stacked_jacobian`.

    Returns
    -------
    idx : (3 + 2q,) ndarray of int
        State entries H touches.
    H : (2q, 3 + 2q) ndarray
        Stacked Jacobian on those entries.
    PHt : (n, 2q) ndarray
        P Hᵀ over the whole state, Fortran-ordered (its transpose H P is C-contiguous).
    S : (2q, 2q) ndarray
        H P Hᵀ + R, exactly symmetric.

    """
    q = matches.shape[0]
    rows = np.arange(q)
    idx, H = stacked_jacobian(matches[:, 1], H_pose, H_landmark)
    # P is symmetric: its touched rows are contiguous where its touched columns are strided,
    # and H P = (P Hᵀ)ᵀ is formed in the layout BLAS reads without a copy.
    PHt = (H @ P[idx]).T
    S = H @ PHt[idx]
    S.reshape(q, 2, q, 2)[rows, :, rows, :] += R
    return idx, H, PHt, 0.5 * (S + S.T)


def gain_parts(matches: np.ndarray, v: np.ndarray, R: np.ndarray, P: np.ndarray,
               H_pose: np.ndarray, H_landmark: np.ndarray) -> GainParts:
    """
    Stacked P Hᵀ, S = H P Hᵀ + R, the gain K = P Hᵀ S⁻¹ and S⁻¹ v of q matches (seed §4).

    O(n q²). K comes from the Cholesky factor S = UᵀU by two triangular solves on P Hᵀ as it
    lies in memory (BLAS trsm, no transposed copy of the n × 2q block).

    Parameters
    ----------
    matches, R, P, H_pose, H_landmark
        As for :func:`stacked_innovation`.
    v : (q, 2) ndarray
        The matches' innovations [rad, m].

    Returns
    -------
    GainParts
        The products; raises numpy.linalg.LinAlgError when S is singular.

    """
    idx, H, PHt, S = stacked_innovation(matches, R, P, H_pose, H_landmark)
    v = v.ravel()
    K, weighted = spd_gain(S, PHt, v)
    return GainParts(idx=idx, H=H, PHt=PHt, S=S, K=K, weighted=weighted,
                     nis=float(v @ weighted))


def spd_gain(S: np.ndarray, PHt: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    K = P Hᵀ S⁻¹ and S⁻¹ v for a symmetric positive definite S (d, d).

    Falls back to the LU solve when the Cholesky factorisation fails (S not numerically
    positive definite), which raises numpy.linalg.LinAlgError for a singular S.

    Parameters
    ----------
    S : (d, d) ndarray
        Innovation covariance.
    PHt : (n, d) ndarray
        P Hᵀ; Fortran-ordered avoids a copy.
    v : (d,) ndarray
        Stacked innovation.

    Returns
    -------
    K : (n, d) ndarray
        The gain, Fortran-ordered.
    weighted : (d,) ndarray
        S⁻¹ v.

    """
    U, info = dpotrf(S, lower=0)
    if info != 0:
        sol = np.linalg.solve(S, np.column_stack([PHt.T, v]))
        return np.asfortranarray(sol[:, :-1].T), sol[:, -1]
    # K UᵀU = P Hᵀ: Y U = P Hᵀ, then K Uᵀ = Y (right-side triangular solves).
    Y = dtrsm(1.0, U, PHt, side=1, lower=0, trans_a=0)
    K = dtrsm(1.0, U, Y, side=1, lower=0, trans_a=1, overwrite_b=1)
    weighted, _ = dpotrs(U, v, lower=0)
    return K, weighted


def mahalanobis_2x2(S: np.ndarray, d: np.ndarray) -> np.ndarray:
    """
    dᵀ S⁻¹ d of many 2-vectors at once, from the closed-form inverse of each 2 × 2 S.

    Parameters
    ----------
    S : (..., 2, 2) ndarray
        Covariances (for lines: rad², rad·m, m²).
    d : (..., 2) ndarray
        Differences in the same units (rad, m).

    Returns
    -------
    (...,) ndarray
        The squared Mahalanobis distances; inf where S is singular (det S = 0) and NaN where
        S is not finite.

    """
    a = S[..., 0, 0]
    e = S[..., 1, 1]
    off = S[..., 0, 1] + S[..., 1, 0]
    det = a * e - S[..., 0, 1] * S[..., 1, 0]
    d0 = d[..., 0]
    d1 = d[..., 1]
    num = e * d0 * d0 - off * d0 * d1 + a * d1 * d1
    if (det > 0.0).all():
        return num / det
    with np.errstate(divide='ignore', invalid='ignore'):
        return np.where(det == 0.0, np.inf, num / det)


def mahalanobis_2x2_float(s00: float, s01: float, s10: float, s11: float, d0: float,
                          d1: float) -> float:
    """
    :func:`mahalanobis_2x2` of one 2-vector d = (d0, d1) under S = [[s00, s01], [s10, s11]].

    In plain floats, for loops over a few pairs where numpy's per-call overhead dominates; the
    same operations in the same order, so the same result bit for bit (inf when det S = 0).
    """
    det = s00 * s11 - s01 * s10
    if det == 0.0:
        return math.inf
    return (s11 * d0 * d0 - (s01 + s10) * d0 * d1 + s00 * d1 * d1) / det


def joint_mahalanobis(v: np.ndarray, S: np.ndarray) -> float:
    """
    Squared Mahalanobis distance vᵀ S⁻¹ v by a Cholesky solve (LU if S is not positive definite).

    Parameters
    ----------
    v : (d,) ndarray
        Stacked innovation.
    S : (d, d) ndarray
        Its covariance.

    Returns
    -------
    float
        vᵀ S⁻¹ v (inf when S is singular).

    """
    if v.shape[0] == 0:
        return 0.0
    # Cholesky first (S is a covariance); LU when it is not numerically positive definite.
    try:
        return float(v @ solve_spd(S, v))
    except np.linalg.LinAlgError:
        return float('inf')


@dataclass(frozen=True)
class Association:
    """
    Result of :func:`associate` for one scan.

    Attributes
    ----------
    matches : (n, 2) ndarray of int
        [observation index, landmark index] pairs; the landmark index is the position in the
        state (0..m−1), not a landmark id. Each observation and each landmark at most once.
    ambiguous : (a,) ndarray of int
        Observations compatible with some landmark but not assigned (to be dropped).
    unmatched : (u,) ndarray of int
        Observations compatible with no landmark and not near one (new-landmark candidates).
    near : (q,) ndarray of int
        Observations outside every individual gate but inside the exclusion gate of an
        extent-compatible landmark (to be dropped: too close to a known line to be a new one).
    d2 : (k, m) ndarray
        Individual d²; inf where a cheap exact bound already places the pair outside the gate.
    gated : (k, m) ndarray of bool
        Pairs inside the individual χ² gate.
    compatible : (k, m) ndarray of bool
        Pairs inside the gate that also pass the extent test.
    flipped : (k, m) ndarray of bool
        Pairs compared with the observation written as (α + π, −r), see
        :func:`innovations_nearest` (False for landmarks :func:`reachable_landmarks` left out).
    rejected_extent : int
        Pairs inside the gate rejected by the extent test.
    nis : float
        Joint d² of the accepted pairs (their normalised innovation squared).
    dof : int
        2 × number of matches.
    method : str
        'none', 'jcbb', 'jcbb_budget' (node budget hit; the better of the partial search and
        the assignment kept) or 'assignment'.
    matched_v : (n, 2) ndarray
        Innovations [rad, m] of the matches, in the observation form used for gating.
    matched_R : (n, 2, 2) ndarray
        Observation covariances of the matches in that same form.
    z_hat : (m, 2) ndarray
        Predicted [α rad, r m] of every landmark in the laser frame.
    H_pose : (m, 2, 3) ndarray
        ∂ẑ/∂(x, y, θ) of every landmark.
    H_landmark : (m, 2, 2) ndarray
        ∂ẑ/∂(α_w, r_w) of every landmark.
    gain : GainParts or None
        The stacked update's products for ``matches`` when :func:`associate` formed them for
        its joint test (``prepare_update``), else None.

    """

    matches: np.ndarray
    ambiguous: np.ndarray
    unmatched: np.ndarray
    near: np.ndarray
    d2: np.ndarray
    gated: np.ndarray
    compatible: np.ndarray
    flipped: np.ndarray
    rejected_extent: int
    nis: float
    dof: int
    method: str
    matched_v: np.ndarray
    matched_R: np.ndarray
    z_hat: np.ndarray
    H_pose: np.ndarray
    H_landmark: np.ndarray
    gain: GainParts | None = None


class _Budget(Exception):
    """JCBB node budget exhausted."""


class _JointModel:
    """
    Joint innovation covariance over a set of candidate pairs.

    The full joint S over all candidate pairs is formed once on the robot and involved landmark
    columns; a hypothesis' S is then a principal sub-matrix of it.
    """

    def __init__(self, pairs: np.ndarray, v: np.ndarray, R_pairs: np.ndarray, P: np.ndarray,
                 H_pose: np.ndarray, H_landmark: np.ndarray) -> None:
        p = POSE_DIM
        # The involved landmarks in increasing order and each pair's position among them (what
        # np.unique(..., return_inverse=True) gives, without its overhead on a few pairs).
        pair_lm = pairs[:, 1].tolist()
        order = sorted(set(pair_lm))
        position = {j: i for i, j in enumerate(order)}
        landmarks = np.array(order, dtype=np.intp)
        local = np.array([position[j] for j in pair_lm], dtype=np.intp)
        cols = np.concatenate([np.arange(p), (p + 2 * landmarks[:, None]
                                              + np.arange(2)[None, :]).ravel()])
        n_pairs = pairs.shape[0]
        H = np.zeros((n_pairs, 2, cols.shape[0]))
        H[:, :, :p] = H_pose[pairs[:, 1]]
        rows = np.arange(n_pairs)
        # Pair i's landmark block: H[i, :, p + 2 local_i + (0, 1)] = H_landmark of its landmark.
        H[:, :, p:].reshape(n_pairs, 2, -1, 2)[rows, :, local, :] = H_landmark[pairs[:, 1]]
        H = H.reshape(2 * n_pairs, -1)
        S = H @ P[cols[:, None], cols[None, :]] @ H.T
        S.reshape(n_pairs, 2, n_pairs, 2)[rows, :, rows, :] += R_pairs
        self.S = 0.5 * (S + S.T)
        self.v = v[pairs[:, 0], pairs[:, 1]].reshape(-1)

        n = 2 * n_pairs
        # Depth-first search state: the Cholesky factor L of the current hypothesis' S and
        # y = L⁻¹ v, grown two rows at a time so extending costs O(h²), not O(h³).
        self._L = np.zeros((n, n))
        self._y = np.zeros(n)
        self._rows = np.zeros(n, dtype=np.intp)
        self._d2 = np.zeros(n_pairs + 1)

    def d2(self, hypothesis: list[int]) -> float:
        idx = (2 * np.asarray(hypothesis)[:, None] + np.arange(2)[None, :]).ravel()
        return joint_mahalanobis(self.v[idx], self.S[np.ix_(idx, idx)])

    def extend(self, h: int, hypothesis: list[int], a: int) -> float:
        """
        Joint d² of the first h pairs of ``hypothesis`` plus pair a.

        The factor rows of the first h pairs must be those written by the calls that built
        the hypothesis (depth-first order); this call writes the rows of position h.
        """
        ra = slice(2 * a, 2 * a + 2)
        k = 2 * h
        if h:
            # L_h M = S_Ha by forward substitution (LAPACK dtrtrs: no Python-level overhead of a
            # general solve; L_h has a positive diagonal by construction).
            M, info = dtrtrs(self._L[:k, :k], self.S[self._rows[:k], ra], lower=1)
            if info != 0:
                return float('inf')
            (s00, s01), (s10, s11) = (self.S[ra, ra] - M.T @ M).tolist()
            r0, r1 = (self.v[ra] - M.T @ self._y[:k]).tolist()
        else:
            M = None
            (s00, s01), (s10, s11) = self.S[ra, ra].tolist()
            r0, r1 = self.v[ra].tolist()
        # The 2 × 2 Cholesky step of the Schur complement, in plain floats.
        if not s00 > 0.0:
            return float('inf')
        l11 = math.sqrt(s00)
        l21 = s10 / l11
        a22 = s11 - l21 * l21
        if not a22 > 0.0:
            return float('inf')
        l22 = math.sqrt(a22)
        y1 = r0 / l11
        y2 = (r1 - l21 * y1) / l22
        self._rows[k] = 2 * a
        self._rows[k + 1] = 2 * a + 1
        L = self._L
        if M is not None:
            L[k:k + 2, :k] = M.T
        L[k, k] = l11
        L[k + 1, k] = l21
        L[k + 1, k + 1] = l22
        self._y[k] = y1
        self._y[k + 1] = y2
        d2 = self._d2[h] + y1 * y1 + y2 * y2
        self._d2[h + 1] = d2
        return float(d2)


def _no_conflict(pair_obs: np.ndarray, pair_lm: np.ndarray) -> bool:
    """Whether every observation and every landmark appears in at most one candidate pair."""
    n_pairs = pair_obs.shape[0]
    return len(set(pair_obs.tolist())) == n_pairs and len(set(pair_lm.tolist())) == n_pairs


def _jcbb(pair_obs: np.ndarray, pair_lm: np.ndarray, pair_d2: np.ndarray, model: _JointModel,
          joint_confidence: float, max_nodes: int) -> tuple[list[int], float, bool]:
    """
    Joint Compatibility Branch and Bound over candidate pairs.

    Returns the best hypothesis (pair indices), its joint d² and whether the search finished.
    """
    n_pairs = pair_obs.shape[0]
    # No conflicts (one option per observation, distinct landmarks): the full hypothesis is the
    # only one of maximal size, so when it is jointly compatible it is JCBB's answer.
    if _no_conflict(pair_obs, pair_lm):
        d2 = joint_mahalanobis(model.v, model.S)
        if d2 <= chi2_threshold(joint_confidence, 2 * n_pairs):
            return list(range(n_pairs)), d2, True
    # Each observation's options (pair indices) in order of increasing d² (ties: pair order),
    # the observations in increasing order, then those with few options first: they
    # constrain the search most (a stable sort keeps the observation order among equals).
    d2_of = pair_d2.tolist()
    by_obs: dict[int, list[int]] = {}
    for a, obs in enumerate(pair_obs.tolist()):
        by_obs.setdefault(obs, []).append(a)
    options = [sorted(by_obs[obs], key=d2_of.__getitem__) for obs in sorted(by_obs)]
    options.sort(key=len)
    lm_of = pair_lm.tolist()
    levels = len(options)
    best: list[int] = []
    best_d2 = float('inf')
    nodes = 0
    used: set[int] = set()

    def recurse(level: int, hyp: list[int], hyp_d2: float) -> None:
        nonlocal best, best_d2, nodes
        nodes += 1
        if nodes > max_nodes:
            raise _Budget
        if level == levels:
            if len(hyp) > len(best) or (len(hyp) == len(best) and hyp_d2 < best_d2):
                best, best_d2 = list(hyp), hyp_d2
            return
        for a in options[level]:
            lm = lm_of[a]
            if lm in used:
                continue
            d2 = model.extend(len(hyp), hyp, a)
            hyp.append(a)
            if d2 <= chi2_threshold(joint_confidence, 2 * len(hyp)):
                used.add(lm)
                recurse(level + 1, hyp, d2)
                used.discard(lm)
            hyp.pop()
        # Leave this observation unpaired only if that can still beat the best size.
        if len(hyp) + levels - level - 1 > len(best):
            recurse(level + 1, hyp, hyp_d2)

    try:
        recurse(0, [], 0.0)
    except _Budget:
        return best, (best_d2 if best else 0.0), False
    return best, (best_d2 if best else 0.0), True


def _assignment(pairs: np.ndarray, pair_d2: np.ndarray) -> np.ndarray:
    """
    Optimal unique assignment minimising the summed d² over candidate pairs.

    Returns the chosen pairs (rows of ``pairs``) sorted by increasing individual d².
    """
    obs_u, obs_i = np.unique(pairs[:, 0], return_inverse=True)
    lm_u, lm_i = np.unique(pairs[:, 1], return_inverse=True)
    cost = np.full((obs_u.shape[0], lm_u.shape[0]), _BIG_COST)
    pair_of = np.full(cost.shape, -1, dtype=int)
    cost[obs_i, lm_i] = pair_d2
    pair_of[obs_i, lm_i] = np.arange(pairs.shape[0])
    rows, cols = linear_sum_assignment(cost)
    chosen = pair_of[rows, cols]
    chosen = chosen[chosen >= 0]
    return pairs[chosen[np.argsort(pair_d2[chosen], kind='stable')]]


def _prune_to_joint(model: _JointModel, n: int,
                    joint_confidence: float) -> tuple[list[int], float]:
    """Drop the pairs of largest individual d² until the rest is jointly compatible."""
    chosen = list(range(n))
    while chosen:
        d2 = model.d2(chosen)
        if d2 <= chi2_threshold(joint_confidence, 2 * len(chosen)):
            return chosen, d2
        chosen.pop()
    return [], 0.0


def associate(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray,
              endpoints: np.ndarray, extents: np.ndarray, *, mount: np.ndarray,
              linearisation: np.ndarray | None = None,
              gate_confidence: float = 0.99, joint_confidence: float = 0.99,
              extent_gap: float = 1.0, exclusion_confidence: float | None = None,
              jcbb_max_pairs: int = 40, jcbb_max_nodes: int = 500,
              prepare_update: bool = False) -> Association:
    """
    Associate one scan's lines with the map (seed §3).

    Parameters
    ----------
    x : (3 + 2m,) ndarray
        State [x m, y m, θ rad, α_1 rad, r_1 m, ...] in the map frame.
    P : (3 + 2m, 3 + 2m) ndarray
        State covariance.
    z : (k, 2) ndarray
        Observed [α rad, r m] in the laser frame.
    R : (k, 2, 2) ndarray
        Observation covariances (rad², rad·m, m²).
    endpoints : (k, 2, 2) ndarray
        Observed segment ends (m) in the laser frame.
    extents : (m, 2) ndarray
        Landmark extents [t_min m, t_max m] along each line's direction (−sin α_w, cos α_w).
    mount : (3,) ndarray
        Laser [x_l m, y_l m, φ_l rad] in the robot frame.
    linearisation : (m, 2) ndarray, optional
        Landmark values [α_w rad, r_w m] at which to evaluate the Jacobians (first estimates,
        FEJ); ẑ always comes from x. None: the Jacobians at x.
    gate_confidence : float
        Individual χ²₂ gate probability.
    joint_confidence : float
        Joint χ²₂ₙ gate probability.
    extent_gap : float
        Largest gap (m) between an observed segment and a landmark's extent.
    exclusion_confidence : float or None
        Probability of a wider χ²₂ gate: an observation outside every individual gate but
        inside this one of an extent-compatible landmark is "near" (dropped, not a new-landmark
        candidate). None: no such zone.
    jcbb_max_pairs : int
        Above this many compatible pairs, use assignment + joint test instead of JCBB.
    jcbb_max_nodes : int
        Node budget of the JCBB search.
    prepare_update : bool
        When no observation and no landmark has two candidate pairs, form the joint test from
        the stacked update's products (:func:`gain_parts`) and return them for the update.

    Returns
    -------
    Association
        Matches, ambiguous and unmatched observations, and diagnostics.

    """
    p = POSE_DIM
    m = (x.shape[0] - p) // 2
    k = z.shape[0]
    pose = x[:p]
    landmarks = x[p:p + 2 * m].reshape(m, 2)
    z_hat, H_pose, H_landmark, laser, cos_a, sin_a = _predict_at(
        pose, landmarks, linearisation if m else None, mount)
    empty = np.zeros(0, dtype=int)
    d2 = np.full((k, m), np.inf)
    gated = np.zeros((k, m), dtype=bool)
    if k == 0 or m == 0:
        return Association(matches=np.zeros((0, 2), dtype=int), ambiguous=empty,
                           unmatched=np.arange(k), near=empty, d2=d2, gated=gated,
                           compatible=gated.copy(), flipped=gated.copy(), rejected_extent=0,
                           nis=0.0, dof=0, method='none', matched_v=np.zeros((0, 2)),
                           matched_R=np.zeros((0, 2, 2)), z_hat=z_hat, H_pose=H_pose,
                           H_landmark=H_landmark)

    gate = chi2_threshold(gate_confidence, 2)
    outer = gate if exclusion_confidence is None else max(
        gate, chi2_threshold(exclusion_confidence, 2))
    # Only the landmarks some observation could be inside the outer gate of get the exact
    # H P Hᵀ, innovations and extent test: in a large map most lines are out of reach.
    reach = (reachable_landmarks(z, R, z_hat, H_pose, H_landmark, P, outer)
             if m >= _SCREEN_MIN_LANDMARKS else np.arange(m))
    sub = reach if reach.size < m else slice(None)
    HPH = predicted_covariance(H_pose[sub], H_landmark[sub], *landmark_blocks(P, m, reach))
    v_sub, flipped_sub = innovations_nearest(z, z_hat[sub])
    # vᵀS⁻¹v ≥ v_a²/S_aa for SPD S: pairs failing either bound are outside the outer gate.
    maybe = ((v_sub[..., 0] ** 2 <= outer * (HPH[None, :, 0, 0] + R[:, None, 0, 0]))
             & (v_sub[..., 1] ** 2 <= outer * (HPH[None, :, 1, 1] + R[:, None, 1, 1])))
    v = _on_all_landmarks(v_sub, reach, m)
    flipped = _on_all_landmarks(flipped_sub, reach, m)
    ii, jj_sub = np.nonzero(maybe)
    jj = reach[jj_sub]
    # The extent test only where the gate can pass: it decides nothing elsewhere.
    extent_ok = _extent_overlap_pairs(_segments_from_laser(endpoints, *laser)[ii],
                                      -sin_a[jj], cos_a[jj], extents[jj], extent_gap)
    if ii.size:
        S = HPH[jj_sub] + _pair_covariance(R, np.column_stack([ii, jj]), flipped)
        d2_pairs = mahalanobis_2x2(S, v[ii, jj])
        d2[ii, jj] = d2_pairs
    else:
        d2_pairs = np.zeros(0)
    gated = d2 <= gate
    gated_pairs = d2_pairs <= gate
    compatible = np.zeros((k, m), dtype=bool)
    compatible[ii, jj] = gated_pairs & extent_ok
    rejected_extent = int(np.count_nonzero(gated_pairs & ~extent_ok))

    pair_obs, pair_lm = np.nonzero(compatible)
    pairs = np.zeros((0, 2), dtype=int)
    chosen: list[int] = []
    nis = 0.0
    method = 'none'
    gain: GainParts | None = None
    if pair_obs.size:
        pair_d2 = d2[pair_obs, pair_lm]
        pairs = np.column_stack([pair_obs, pair_lm])
        if prepare_update and pair_obs.size <= jcbb_max_pairs and _no_conflict(pair_obs,
                                                                               pair_lm):
            # JCBB's answer is then the full hypothesis if it is jointly compatible. Its joint
            # d² is the update's NIS: the update's products decide it, and are kept for it.
            try:
                gain = gain_parts(pairs, v[pair_obs, pair_lm],
                                  _pair_covariance(R, pairs, flipped), P, H_pose, H_landmark)
            except np.linalg.LinAlgError:
                gain = None
            if gain is not None and gain.nis > chi2_threshold(joint_confidence,
                                                              2 * pair_obs.size):
                gain = None
            if gain is not None:
                chosen, nis, method = list(range(pair_obs.size)), gain.nis, 'jcbb'
        if gain is not None:
            pass                                        # decided above
        elif pair_obs.size <= jcbb_max_pairs:
            model = _JointModel(pairs, v, _pair_covariance(R, pairs, flipped), P, H_pose,
                                H_landmark)
            chosen, nis, finished = _jcbb(pair_obs, pair_lm, pair_d2, model, joint_confidence,
                                          jcbb_max_nodes)
            method = 'jcbb'
            if not finished:
                # Budget hit: keep the better of the partial search and assignment + joint test.
                method = 'jcbb_budget'
                alt_pairs = _assignment(pairs, pair_d2)
                alt_model = _JointModel(alt_pairs, v, _pair_covariance(R, alt_pairs, flipped),
                                        P, H_pose, H_landmark)
                alt, alt_nis = _prune_to_joint(alt_model, alt_pairs.shape[0], joint_confidence)
                if len(alt) > len(chosen) or (len(alt) == len(chosen) and alt_nis < nis):
                    pairs, chosen, nis = alt_pairs, alt, alt_nis
        else:
            # The joint model only needs the pairs the assignment picked.
            pairs = _assignment(pairs, pair_d2)
            model = _JointModel(pairs, v, _pair_covariance(R, pairs, flipped), P, H_pose,
                                H_landmark)
            chosen, nis = _prune_to_joint(model, pairs.shape[0], joint_confidence)
            method = 'assignment'
    matches = pairs[np.asarray(chosen, dtype=int)] if chosen else np.zeros((0, 2), dtype=int)
    matches = matches[np.argsort(matches[:, 0], kind='stable')]
    has_pair = compatible.any(axis=1)
    near = np.zeros(k, dtype=bool)
    near[ii[(d2_pairs <= outer) & extent_ok]] = True
    near &= ~has_pair
    is_matched = np.zeros(k, dtype=bool)
    is_matched[matches[:, 0]] = True
    return Association(matches=matches,
                       ambiguous=np.flatnonzero(has_pair & ~is_matched),
                       unmatched=np.flatnonzero(~has_pair & ~near),
                       near=np.flatnonzero(near),
                       d2=d2, gated=gated, compatible=compatible, flipped=flipped,
                       rejected_extent=rejected_extent, nis=float(nis),
                       dof=2 * int(matches.shape[0]), method=method,
                       matched_v=v[matches[:, 0], matches[:, 1]],
                       matched_R=_pair_covariance(R, matches, flipped),
                       z_hat=z_hat, H_pose=H_pose, H_landmark=H_landmark, gain=gain)
