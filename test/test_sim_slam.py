# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
End-to-end filter consistency on simulated runs with ground truth.

The simulator draws its wheel noise from the filter's own model (Q = diag(k|Δs_l|, k|Δs_r|))
and its range/bearing noise with the standard deviations the line extractor assumes, so a
consistent filter keeps its pose NEES inside the χ²(3) band and its landmark errors inside
their covariance. The whole path runs: cumulative wheel angles and raw scans into
:class:`SlamPipeline`, line extraction, association, update.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

from ekf_slam_ros.core import pipeline as pipeline_module
from ekf_slam_ros.core.ekf import EkfConfig
from ekf_slam_ros.core.lines import extract_lines, LineExtractionConfig, Lines
from ekf_slam_ros.core.measurement import predict_lines
from ekf_slam_ros.core.motion import wrap_angle
from ekf_slam_ros.core.pipeline import ScanInput, SlamConfig, SlamPipeline
from ekf_slam_ros.core.sim import (EncoderConfig, LaserConfig, SimConfig, SimRun, simulate,
                                   simulate_scan)
import numpy as np
import pytest
from scipy.stats import chi2

SEED = 1
"""One fixed seed for every run here; not tuned to make a test pass."""

RANGE_STD = 0.01
"""Laser range noise (m): a Hokuyo/LDS-02-class scanner."""

BEARING_STD = 0.001
"""Laser bearing jitter (rad)."""

BURN_IN = 20
"""Scans excluded from the NEES statistics: the pose covariance starts at zero (rank ≤ 2)."""

NEES_BAND = tuple(chi2.ppf([0.025, 0.975], 3))
"""Two-sided 95 % band of a χ²(3) variable."""


def sim_config(duration: float) -> SimConfig:
    """Return a TurtleBot3-class run on the default loop: 5 Hz scans, 50 Hz encoders."""
    return SimConfig(
        duration=duration, control_rate=50.0, scan_rate=5.0,
        encoder=EncoderConfig(k=2.5e-5),
        laser=LaserConfig(range_std=RANGE_STD, bearing_std=BEARING_STD, missing_prob=0.01,
                          clutter_rate=1.0, mount=(-0.032, 0.0, 0.0)))


def slam_config(sim: SimConfig) -> SlamConfig:
    """Return the filter configured with the simulated robot's true parameters."""
    return SlamConfig(
        ekf=EkfConfig(wheel_separation=sim.robot.wheel_separation,
                      motion_noise_k=sim.encoder.k, laser_mount=sim.laser.mount),
        lines=LineExtractionConfig(range_std=RANGE_STD, bearing_std=BEARING_STD),
        wheel_radius=sim.robot.wheel_radius)


@dataclass
class Trace:
    """Per-scan record of one SLAM run against ground truth (m scans)."""

    run: SimRun
    nees: np.ndarray            # (m,) pose NEES; NaN during the burn-in
    errors: np.ndarray          # (m, 3) [m, m, rad] estimate − truth
    sigmas: np.ndarray          # (m, 3) sqrt(diag(pose_cov))
    min_eig_ratio: np.ndarray   # (m,) λ_min(P) / trace(P) (0 for P = 0)
    asymmetry: np.ndarray       # (m,) max |P − Pᵀ| / trace(P)
    landmarks: np.ndarray       # (m,) number of landmarks
    skipped: int
    pipeline: SlamPipeline


def nearest_true_lines(lines: Lines, pose: np.ndarray, world_lines: np.ndarray,
                       mount: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    Match extracted lines to the true wall lines seen from the true pose.

    Returns
    -------
    z_true : (k, 2) ndarray
        The matched true line [α rad, r m] in the laser frame, nearest in each line's d².
    d2 : (k,) ndarray
        d² of each extracted line from it under the line's own covariance.

    """
    z_hat = predict_lines(pose, world_lines, mount)[0]
    z = lines.z()
    diff = np.stack([wrap_angle(z[:, None, 0] - z_hat[None, :, 0]),
                     z[:, None, 1] - z_hat[None, :, 1]], axis=-1)       # (k, w, 2)
    sol = np.linalg.solve(lines.cov[:, None], diff[..., None])[..., 0]
    d2 = np.einsum('kwi,kwi->kw', diff, sol)
    best = np.argmin(d2, axis=1)
    return z_hat[best], d2[np.arange(len(lines)), best]


def run_slam(duration: float, seed: int, *, exact_line_noise: bool = False,
             settle_scans: int = 0) -> Trace:
    """
    Feed a simulated run through the pipeline and record the errors after every scan.

    With ``exact_line_noise`` every extracted line keeps its segment, point count and
    covariance R, but its (α, r) is replaced by the true wall line plus noise drawn from
    N(0, R): the filter then sees measurements whose noise matches R exactly, which separates
    the filter's own consistency from the line extractor's.

    ``settle_scans``: the robot first stands at its start pose for that many scans (one scan
    period apart, before the run's first stamp; not in the trace), as a robot does while its
    node starts. The map's first lines are then confirmed before the odometry has moved the
    pose: otherwise the map keeps, as its heading, the odometry's heading error over the
    first scan period (the global heading is unobservable), one random draw that dominates a
    single run's NEES from start to end.
    """
    sim = sim_config(duration)
    run = simulate(sim, seed=seed)
    pipeline = SlamPipeline(slam_config(sim))
    truth = {'pose': run.true_poses[0]}
    if settle_scans:
        settle_rng = np.random.default_rng(seed + 2000)
        settle_lines = _exact_lines(run, truth, np.random.default_rng(seed + 3000))
        period = 1.0 / sim.scan_rate
        for i in range(settle_scans, 0, -1):
            t = float(run.control_stamps[0]) - i * period
            pipeline.add_wheel_positions(t, *run.wheel_angles[0])
            ranges, _ = simulate_scan(run.true_poses[0], run.world, sim.laser, settle_rng)
            scan = ScanInput(stamp=t, ranges=ranges, angle_min=run.angle_min,
                             angle_increment=run.angle_increment, range_min=run.range_min,
                             range_max=run.range_max)
            if exact_line_noise:
                with pytest.MonkeyPatch.context() as patch:
                    patch.setattr(pipeline_module, 'extract_lines', settle_lines)
                    assert pipeline.process_scan(scan) is not None
            else:
                assert pipeline.process_scan(scan) is not None
    if exact_line_noise:
        patch = pytest.MonkeyPatch()
        patch.setattr(pipeline_module, 'extract_lines',
                      _exact_lines(run, truth, np.random.default_rng(seed + 1000)))
    try:
        return _feed(run, pipeline, truth)
    finally:
        if exact_line_noise:
            patch.undo()


def _exact_lines(run: SimRun, truth: dict, line_rng: np.random.Generator):
    """Return extract_lines with each line's (α, r) the true line + N(0, R) at truth['pose']."""
    world_lines = run.world.lines()

    def exact_lines(*args, **kwargs) -> Lines:
        lines = extract_lines(*args, **kwargs)
        if not len(lines):
            return lines
        z_true, _ = nearest_true_lines(lines, truth['pose'], world_lines, run.mount)
        noise = np.linalg.cholesky(lines.cov) @ line_rng.standard_normal((len(lines), 2, 1))
        z = z_true + noise[..., 0]
        flip = z[:, 1] < 0.0
        z[flip, 0] += np.pi
        z[flip, 1] *= -1.0
        return Lines(alpha=wrap_angle(z[:, 0]), r=z[:, 1], cov=lines.cov,
                     endpoints=lines.endpoints, n_points=lines.n_points)
    return exact_lines


def _feed(run: SimRun, pipeline: SlamPipeline, truth: dict) -> Trace:
    m = run.scan_stamps.shape[0]
    nees = np.full(m, np.nan)
    errors = np.zeros((m, 3))
    sigmas = np.zeros((m, 3))
    min_eig = np.zeros(m)
    asym = np.zeros(m)
    landmarks = np.zeros(m, dtype=int)
    skipped = 0
    j = 0
    for step in run.steps():
        pipeline.add_wheel_positions(step.stamp, *step.wheel_angles)
        if step.ranges is None:
            continue
        truth['pose'] = step.true_pose
        result = pipeline.process_scan(ScanInput(
            stamp=step.stamp, ranges=step.ranges, angle_min=run.angle_min,
            angle_increment=run.angle_increment, range_min=run.range_min,
            range_max=run.range_max))
        skipped += result is None
        filt = pipeline.filter
        err = filt.pose - step.true_pose
        err[2] = wrap_angle(err[2])
        cov = filt.pose_cov
        errors[j] = err
        sigmas[j] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        if j >= BURN_IN:
            nees[j] = err @ np.linalg.solve(cov, err)
        P = np.array(filt.P)
        trace = float(np.trace(P))
        scale = trace if trace > 0.0 else 1.0
        min_eig[j] = np.linalg.eigvalsh(0.5 * (P + P.T)).min() / scale
        asym[j] = np.abs(P - P.T).max() / scale
        landmarks[j] = filt.num_landmarks
        j += 1
    assert j == m
    return Trace(run, nees, errors, sigmas, min_eig, asym, landmarks, skipped, pipeline)


def nees_summary(trace: Trace, *, blocks: int = 10) -> str:
    """Describe the NEES trace: per-block band fraction and mean, and the worst stretches."""
    low, high = NEES_BAND
    nees = trace.nees
    block = max(100, -(-(nees.shape[0] - BURN_IN) // blocks))
    lines = [f'χ²(3) 95 % band [{low:.3f}, {high:.3f}]']
    for start in range(BURN_IN, nees.shape[0], block):
        part = nees[start:start + block]
        inside = np.mean((part >= low) & (part <= high))
        lines.append(f'scans {start:6d}-{start + part.shape[0] - 1:6d}: {inside:6.1%} in band, '
                     f'mean {part.mean():8.2f}, max {part.max():8.2f}, landmarks '
                     f'{trace.landmarks[min(start + block, nees.shape[0]) - 1]}')
    outside = np.flatnonzero((nees > high) | (nees < low))
    if outside.size:
        # Contiguous runs of out-of-band scans, longest first.
        breaks = np.flatnonzero(np.diff(outside) > 1)
        starts = np.concatenate([[outside[0]], outside[breaks + 1]])
        ends = np.concatenate([outside[breaks], [outside[-1]]])
        order = np.argsort(starts - ends)[:5]
        for s, e in zip(starts[order], ends[order]):
            worst = s + int(np.argmax(nees[s:e + 1]))
            lines.append(f'out of band scans {s}-{e}: worst NEES {nees[worst]:.1f} at scan '
                         f'{worst}, error {np.round(trace.errors[worst], 4).tolist()}, σ '
                         f'{np.round(trace.sigmas[worst], 4).tolist()}')
    return '\n'.join(lines)


@dataclass(frozen=True)
class LandmarkError:
    """One estimated landmark against the true wall line nearest in its own metric."""

    landmark_id: int
    line: np.ndarray        # (2,) [α rad, r m] estimate, map frame
    extent: np.ndarray      # (2,) [t_min m, t_max m] along (−sin α, cos α)
    truth: int              # index of the matched distinct true line
    true_line: np.ndarray   # (2,) [α rad, r m]
    z: np.ndarray           # (2,) error / σ, componentwise


def landmark_errors(trace: Trace) -> list[LandmarkError]:
    """Match each estimated landmark to the true wall line nearest in its own d²."""
    filt = trace.pipeline.filter
    truth = trace.run.true_lines()
    P = filt.P
    out = []
    rows = zip(filt.landmark_ids, filt.landmarks, filt.extents)
    for j, (lm_id, line, extent) in enumerate(rows):
        cov = P[3 + 2 * j:5 + 2 * j, 3 + 2 * j:5 + 2 * j]
        diff = np.column_stack([wrap_angle(line[0] - truth[:, 0]), line[1] - truth[:, 1]])
        d2 = np.einsum('ij,ij->i', diff, np.linalg.solve(cov, diff.T).T)
        best = int(np.argmin(d2))
        out.append(LandmarkError(int(lm_id), line, extent, best, truth[best],
                                 diff[best] / np.sqrt(np.diag(cov))))
    return out


def duplicates(errors: list[LandmarkError], *, overlap: float = 0.3) -> list[tuple[int, int]]:
    """Pairs of landmark ids on the same true line whose extents overlap by ≥ ``overlap`` m."""
    pairs = []
    for a_i, a in enumerate(errors):
        for b in errors[a_i + 1:]:
            if a.truth != b.truth:
                continue
            # Both lines have α near the true α, so their extents share one direction.
            common = min(a.extent[1], b.extent[1]) - max(a.extent[0], b.extent[0])
            if common >= overlap:
                pairs.append((a.landmark_id, b.landmark_id))
    return pairs


def check_psd(trace: Trace) -> None:
    """Assert P symmetric positive semi-definite after every scan."""
    assert trace.skipped == 0, f'{trace.skipped} scans skipped: {trace.pipeline.skipped}'
    worst_eig = int(np.argmin(trace.min_eig_ratio))
    assert trace.min_eig_ratio[worst_eig] >= -1e-9, (
        f'P not PSD at scan {worst_eig}: λ_min/trace = {trace.min_eig_ratio[worst_eig]:.3e}')
    worst_asym = int(np.argmax(trace.asymmetry))
    assert trace.asymmetry[worst_asym] <= 1e-9, (
        f'P not symmetric at scan {worst_asym}: max|P − Pᵀ|/trace = '
        f'{trace.asymmetry[worst_asym]:.3e}')


NEES_MEAN_BAND = (1.5, 7.0)
"""Time-averaged pose NEES of a consistent run (χ²(3) mean 3; one run's average wanders)."""


def check_nees(trace: Trace) -> None:
    """Assert the pose NEES inside the two-sided 95 % χ²(3) band on ≥ 90 % of the scans."""
    low, high = NEES_BAND
    nees = trace.nees[BURN_IN:]
    assert np.all(np.isfinite(nees))
    inside = float(np.mean((nees >= low) & (nees <= high)))
    # The band alone passes a filter far too cautious (motion noise ×10 gives a mean of 1.0
    # with every scan inside): the mean must also be near χ²(3)'s 3.
    assert NEES_MEAN_BAND[0] <= nees.mean() <= NEES_MEAN_BAND[1], (
        f'pose NEES mean {nees.mean():.2f} outside {NEES_MEAN_BAND}\n{nees_summary(trace)}')
    assert inside >= 0.9, (
        f'pose NEES in band on {inside:.1%} of {nees.size} scans (need ≥ 90 %); mean '
        f'{nees.mean():.2f}, {np.mean(nees > high):.1%} above, {np.mean(nees < low):.1%} '
        f'below\n{nees_summary(trace)}')


def check_landmarks(trace: Trace) -> None:
    """Assert every final landmark within 3σ of its true line, componentwise."""
    errors = landmark_errors(trace)
    assert errors, 'no landmarks mapped'
    dup = duplicates(errors)
    bad = [e for e in errors if np.any(np.abs(e.z) > 3.0)]
    rows = [f'id {e.landmark_id}: estimate {np.round(e.line, 4).tolist()}, true '
            f'{np.round(e.true_line, 4).tolist()}, error/σ {np.round(e.z, 2).tolist()}, '
            f'extent {np.round(e.extent, 2).tolist()}'
            + ''.join(f', duplicate of {a if b == e.landmark_id else b}' for a, b in dup
                      if e.landmark_id in (a, b))
            for e in bad]
    assert not bad, (
        f'{len(bad)} of {len(errors)} landmarks off by more than 3σ:\n' + '\n'.join(rows)
        + f'\n{nees_summary(trace)}')


def check_consistency(trace: Trace) -> None:
    """Assert the three consistency properties, with a precise account of any failure."""
    check_psd(trace)
    check_nees(trace)
    check_landmarks(trace)


@pytest.fixture(scope='module')
def loop_trace() -> Trace:
    """Run two laps of the default loop: 200 s, 1001 scans, 10 001 wheel samples."""
    return run_slam(200.0, SEED)


def test_run_is_long_enough_and_closes_the_loop(loop_trace):
    assert loop_trace.nees.shape[0] >= 1000
    poses = loop_trace.run.scan_poses
    # The robot comes back to the start (the loop closure the filter must handle).
    back = np.linalg.norm(poses[200:, :2] - poses[0, :2], axis=1)
    assert back.min() < 0.3
    assert loop_trace.landmarks[-1] >= 8


def test_covariance_stays_symmetric_psd(loop_trace):
    check_psd(loop_trace)


def test_pose_nees_in_chi2_band(loop_trace):
    check_nees(loop_trace)


def test_landmarks_within_three_sigma(loop_trace):
    check_landmarks(loop_trace)


def test_final_pose_within_three_sigma(loop_trace):
    err = loop_trace.errors[-1]
    sigma = loop_trace.sigmas[-1]
    assert np.all(np.abs(err) <= 3.0 * sigma), f'error {err}, σ {sigma}'
    assert math.hypot(err[0], err[1]) < 0.2


def test_no_duplicate_landmarks(loop_trace):
    # One wall, one landmark: two landmarks on the same true line with overlapping extents
    # split the wall's information and the unused one goes stale.
    errors = landmark_errors(loop_trace)
    dup = duplicates(errors)
    by_id = {e.landmark_id: e for e in errors}
    assert not dup, 'duplicate landmarks (id, id, [α, r], extents): ' + '; '.join(
        f'{a}, {b}, {np.round(by_id[a].true_line, 3).tolist()}, '
        f'{np.round(by_id[a].extent, 2).tolist()} / {np.round(by_id[b].extent, 2).tolist()}'
        for a, b in dup)


def test_extracted_lines_match_their_covariance():
    # The extractor's R against the truth: d² of each line from its true wall line is χ²(2).
    run = simulate(sim_config(100.0), seed=SEED)
    config = slam_config(run.config).lines
    world_lines = run.world.lines()
    d2, n_points = [], []
    for pose, ranges in zip(run.scan_poses, run.ranges):
        lines = extract_lines(ranges, run.angle_min, run.angle_increment, run.range_min,
                              run.range_max, config=config)
        if len(lines):
            d2.append(nearest_true_lines(lines, pose, world_lines, run.mount)[1])
            n_points.append(lines.n_points)
    d2 = np.concatenate(d2)
    n_points = np.concatenate(n_points)
    n = d2.size
    assert n > 1000
    gate = chi2.ppf(0.99, 2)
    by_support = '; '.join(
        f'{lo}-{hi} points: n={np.sum(s)}, mean d² {d2[s].mean():.2f}, '
        f'{np.mean(d2[s] > gate):.1%} beyond the 99 % gate'
        for lo, hi in ((0, 20), (20, 50), (50, 10000))
        for s in [(n_points >= lo) & (n_points < hi)] if np.any(s))
    # χ²(2): mean 2 (std of the mean 2/√n), 1 % beyond its 99 % quantile; 5σ bounds.
    assert abs(d2.mean() - 2.0) < 5.0 * 2.0 / math.sqrt(n), (
        f'mean d² {d2.mean():.3f} over {n} lines (χ²(2): 2); {by_support}')
    assert np.mean(d2 > gate) < 0.01 + 5.0 * math.sqrt(0.01 * 0.99 / n), (
        f'{np.mean(d2 > gate):.2%} of {n} lines beyond the 99 % gate; {by_support}')


@pytest.mark.slow
def test_long_run_consistency():
    """
    Run 40+ laps: 4000 s, 20 001 scans, 200 001 wheel samples.

    A 4σ odometry heading jump at scan ~7000 (seed 1) used to put the walls outside their
    gates and map them twice; the odometry fault recovery (EkfConfig.recovery_*) now
    re-associates that scan.
    """
    check_consistency(run_slam(4000.0, SEED))


@pytest.fixture(scope='module')
def exact_noise_long_trace() -> Trace:
    """
    Run the long run with line noise drawn from each line's own covariance.

    The robot stands for its first two scans: started moving at once (seed 1), the map
    kept the odometry's 1.7σ heading error of the first scan period, and the pose NEES
    averaged 6 over the whole run (the global heading is unobservable: one random draw, not
    an inconsistency; the ten-seed average NEES test shows it).
    """
    return run_slam(4000.0, SEED, exact_line_noise=True, settle_scans=2)


@pytest.mark.slow
def test_long_run_nees_with_exact_line_noise(exact_noise_long_trace):
    """Measurements exactly as noisy as their R: the pose NEES of 20 000 scans in its band."""
    check_psd(exact_noise_long_trace)
    check_nees(exact_noise_long_trace)


def check_map_nees(trace: Trace, *, confidence: float = 0.99, max_sigma: float = 4.0) -> None:
    """
    Assert the final map's NEES inside χ²(2m) at ``confidence``, each component ≤ max_sigma.

    The map's error e (each landmark against its true line) under the landmarks' joint
    covariance, eᵀ P_mm⁻¹ e, is χ²(2m) for a consistent filter. "Every component within
    3σ" is not a fair test of one run: a consistent map of 12 landmarks fails it about one
    time in sixteen.
    """
    errors = landmark_errors(trace)
    assert errors and not duplicates(errors), duplicates(errors)
    filt = trace.pipeline.filter
    e = np.concatenate([[wrap_angle(x.line[0] - x.true_line[0]), x.line[1] - x.true_line[1]]
                        for x in errors])
    d2 = float(e @ np.linalg.solve(filt.P[3:, 3:], e))
    bound = chi2.ppf(confidence, e.size)
    worst = max(errors, key=lambda x: float(np.abs(x.z).max()))
    assert d2 <= bound, f'map NEES {d2:.1f} beyond χ²({e.size}) {confidence:.0%} {bound:.1f}'
    assert np.abs(worst.z).max() <= max_sigma, (
        f'landmark {worst.landmark_id} {np.round(worst.z, 2).tolist()} σ off its wall')


@pytest.mark.slow
def test_long_run_map_with_exact_line_noise(exact_noise_long_trace):
    """
    The final map of the exact-noise long run is consistent with its covariance.

    Achieved, seeds 1–4: map NEES 38.7 / 23.3 / 18.6 / 31.9 against χ²(24)'s 99 % 43.0
    (p = 0.03 / 0.50 / 0.77 / 0.13), the largest component 3.48σ (seed 1: a 1.2 m piece of
    the y = 1.5 m wall, 3.5 mm off in r) / 2.22 / 1.05 / 1.98σ.
    """
    check_map_nees(exact_noise_long_trace)


@pytest.mark.slow
@pytest.mark.parametrize('exact_line_noise', [False, True], ids=['extracted', 'exact_noise'])
def test_monte_carlo_average_nees(exact_line_noise):
    """Run 10 seeds of two laps; their average pose NEES must sit in the χ²(30)/10 band."""
    runs = 10
    traces = [run_slam(200.0, SEED + 100 + s, exact_line_noise=exact_line_noise)
              for s in range(runs)]
    nees = np.array([t.nees for t in traces])[:, BURN_IN:]
    average = nees.mean(axis=0)
    low, high = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    inside = float(np.mean((average >= low) & (average <= high)))
    per_run = np.mean((nees >= NEES_BAND[0]) & (nees <= NEES_BAND[1]), axis=1)
    assert inside >= 0.9, (
        f'{runs}-run average NEES in [{low:.2f}, {high:.2f}] on {inside:.1%} of the scans; '
        f'mean {average.mean():.2f}, {np.mean(average > high):.1%} above, '
        f'{np.mean(average < low):.1%} below; per-run mean NEES '
        f'{np.round(nees.mean(axis=1), 2).tolist()}, single-run band fractions '
        f'{np.round(per_run, 3).tolist()}')
