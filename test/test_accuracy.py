# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Accuracy on real data: the Intel Lab cut (Kümmerle et al. relations) and Mines exp2.

Also the innovations' whiteness: on the simulated loop, and on Mines exp2's real walls.
"""

from __future__ import annotations

from pathlib import Path

from ekf_slam_ros import evaluation, params, replay
from ekf_slam_ros.core.ekf import InnovationWhiteness
from ekf_slam_ros.core.mapcheck import crossing_walls
from ekf_slam_ros.core.motion import wrap_angle
from ekf_slam_ros.datasets import read_relations
import numpy as np
import pytest

# Achieved with config/radish.yaml on bags/intel_cut (333 relations, raw odometry 1.513 m /
# 18.56°): the final-map trajectory (trajectory.tum) 0.060 m / 0.89°, the online poses
# 0.113 m / 0.88°. The bounds are those × 1.25: a change that loses loop closures or adds
# doubled walls fails here.
FINAL_TRANSLATION_BOUND_M = 0.075
FINAL_ROTATION_BOUND_DEG = 1.12
ONLINE_TRANSLATION_BOUND_M = 0.142
ONLINE_ROTATION_BOUND_DEG = 1.10


@pytest.fixture(scope='module')
def intel_cut_run(project_root: Path, bags_dir: Path):
    """Replay bags/intel_cut in-process with config/radish.yaml, unchanged, both passes."""
    values = replay.load_values(project_root / 'config' / 'radish.yaml', {})
    config = params.build_config(values)
    run, pipeline = replay.replay_in_process(bags_dir / 'intel_cut', config, progress=False)
    final = replay.refine_in_process(bags_dir / 'intel_cut', config,
                                     pipeline.filter.to_map_dict())
    relations = read_relations(bags_dir / 'intel_cut.relations')

    def score(r):
        return evaluation.relation_errors(np.asarray(r.stamps),
                                          np.asarray(r.poses).reshape(-1, 3), relations)
    odometry = evaluation.relation_errors(np.asarray(run.odom_stamps),
                                          np.asarray(run.odom_poses).reshape(-1, 3), relations)
    return run, pipeline, {'final': score(final), 'online': score(run)}, odometry


@pytest.mark.parametrize('which, t_bound, r_bound', [
    ('final', FINAL_TRANSLATION_BOUND_M, FINAL_ROTATION_BOUND_DEG),
    ('online', ONLINE_TRANSLATION_BOUND_M, ONLINE_ROTATION_BOUND_DEG)])
def test_intel_cut_relation_error_within_bound(intel_cut_run, which, t_bound, r_bound):
    """All 333 relations are scored and the estimate stays within the accuracy bounds."""
    run, _, scores, odometry = intel_cut_run
    score = scores[which]
    assert not run.errors
    assert score.n_scored == 333
    assert score.translation_mean <= t_bound, score.translation_mean
    assert score.rotation_mean_deg <= r_bound, score.rotation_mean_deg
    # And far better than dead reckoning on the same relations.
    assert score.translation_mean < 0.2 * odometry.translation_mean
    assert score.rotation_mean_deg < 0.2 * odometry.rotation_mean_deg


def test_final_map_pass_beats_the_online_poses_on_loop_closures(intel_cut_run):
    """The final-map pass exists for the relations across loops: it must improve those."""
    _, _, scores, _ = intel_cut_run
    relations = read_relations(Path(__file__).resolve().parents[1] / 'bags'
                               / 'intel_cut.relations').subset(scores['final'].scored)
    long = (relations.t2 - relations.t1) > 10.0
    final, online = scores['final'], scores['online']
    assert final.translation_errors[long].mean() < 0.5 * online.translation_errors[long].mean()
    assert final.translation_mean < online.translation_mean


@pytest.mark.parametrize('which, short_bounds, long_bounds', [
    ('final', (0.026, 0.56), (0.34, 4.1)),
    ('online', (0.024, 0.46), (0.79, 4.7))])
def test_intel_cut_local_and_loop_closing_relations_within_bounds(
        intel_cut_run, which, short_bounds, long_bounds):
    """
    Relations under 2 s (local accuracy) and over 10 s (loop closures) each stay in bounds.

    Achieved (265 short, 50 long): final map 0.021 m / 0.44° and 0.27 m / 3.28°; online
    0.019 m / 0.37° and 0.63 m / 3.73° (online, the first return to the top corridor at
    ~390 s is closed only after ~50 s). Bounds are those × 1.25.
    """
    _, _, scores, _ = intel_cut_run
    score = scores[which]
    relations = read_relations(Path(__file__).resolve().parents[1] / 'bags'
                               / 'intel_cut.relations').subset(score.scored)
    dt = relations.t2 - relations.t1
    short, long = dt < 2.0, dt > 10.0
    assert np.count_nonzero(short) == 265 and np.count_nonzero(long) == 50
    assert score.translation_errors[short].mean() <= short_bounds[0]
    assert score.rotation_errors_deg[short].mean() <= short_bounds[1]
    assert score.translation_errors[long].mean() <= long_bounds[0]
    assert score.rotation_errors_deg[long].mean() <= long_bounds[1]


def _segment_frames(lines: np.ndarray, extents: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return unit normals (m, 2), directions (−sin α, cos α) (m, 2) and ends (m, 2, 2) m."""
    normal = np.column_stack([np.cos(lines[:, 0]), np.sin(lines[:, 0])])
    along = np.column_stack([-normal[:, 1], normal[:, 0]])
    ends = lines[:, 1, None, None] * normal[:, None, :] + extents[:, :, None] * along[:, None, :]
    return normal, along, ends


def doubled_wall_pairs(lines: np.ndarray, extents: np.ndarray) -> int:
    """
    Count landmark pairs that look like one wall mapped twice.

    Pairs facing the same way within 5°, whose segments overlap by more than 0.2 m and lie
    5-30 cm apart there (measured where the segments are: the map-frame ends of b projected on
    a), from (m, 2) lines [α rad, r m] and (m, 2) extents along (−sin α, cos α).
    """
    normal, along, ends = _segment_frames(lines, extents)
    count = 0
    for a in range(len(lines)):
        for b in range(len(lines)):
            if a == b or abs(wrap_angle(lines[b, 0] - lines[a, 0])) >= np.radians(5.0):
                continue
            t = ends[b] @ along[a]                                 # b's ends along a
            lo, hi = max(extents[a, 0], t.min()), min(extents[a, 1], t.max())
            if hi - lo <= 0.2:
                continue
            # b's distance from line a at both ends of the overlap (linear in t).
            dist = ends[b] @ normal[a] - lines[a, 1]
            at = np.interp([lo, hi], np.sort(t), dist[np.argsort(t)])
            if 0.05 < np.abs(at).max() < 0.3 and (a < b):
                count += 1
    return count


def walls_mapped_twice(lines: np.ndarray, extents: np.ndarray, ids: np.ndarray,
                       seen_in: dict[int, set[int]], *, max_angle_deg: float = 15.0,
                       min_together: int = 3) -> int:
    """
    Count landmark pairs that are one wall mapped twice, not two surfaces seen together.

    Pairs facing the same way within max_angle_deg whose segments overlap by more than 0.2 m
    and come within 0.5 m of each other there, apart by more than 5 cm somewhere or crossing
    (a fan of one wall drawn at several headings), and that fewer than min_together scans
    matched together: two lines one scan sees at once are two surfaces (a wall and a cabinet
    in front of it). ``ids`` (m,) are the landmark ids of the (m, 2) lines and extents, and
    ``seen_in`` maps a landmark id to the scans that matched it.
    """
    normal, along, ends = _segment_frames(lines, extents)
    count = 0
    for a in range(len(lines)):
        for b in range(a + 1, len(lines)):
            if abs(wrap_angle(lines[b, 0] - lines[a, 0])) >= np.radians(max_angle_deg):
                continue
            t = ends[b] @ along[a]
            lo, hi = max(extents[a, 0], t.min()), min(extents[a, 1], t.max())
            if hi - lo <= 0.2:
                continue
            dist = ends[b] @ normal[a] - lines[a, 1]
            at = np.interp([lo, hi], np.sort(t), dist[np.argsort(t)])
            crossing = np.sign(at[0]) != np.sign(at[1])
            if crossing or (np.abs(at).min() < 0.5 and np.abs(at).max() > 0.05):
                together = seen_in.get(int(ids[a]), set()) & seen_in.get(int(ids[b]), set())
                count += len(together) < min_together
    return count


def axis_aligned_share(lines: np.ndarray, extents: np.ndarray, *, min_length: float = 1.0,
                       tolerance_deg: float = 3.0) -> float:
    """
    Share of the mapped wall length within tolerance_deg of a building's two right-angled axes.

    From (m, 2) lines [α rad, r m] and (m, 2) extents; only lines longer than min_length (m)
    count, and the axes are the pair (θ, θ + 90°) that collects the most length. A map turned
    in one part (a corridor drawn at an angle) scores low even without doubled walls.
    """
    length = extents[:, 1] - extents[:, 0]
    keep = length > min_length
    alpha, length = np.mod(lines[keep, 0], np.pi / 2), length[keep]
    tolerance = np.radians(tolerance_deg)
    best = 0.0
    for axis in np.radians(np.arange(0.0, 90.0, 0.5)):
        off = np.abs(np.mod(alpha - axis + np.pi / 4, np.pi / 2) - np.pi / 4)
        best = max(best, float(length[off < tolerance].sum()))
    return best / float(length.sum())


def test_intel_cut_map_has_few_doubled_walls(intel_cut_run):
    """Few landmark pairs are one wall mapped twice (near-parallel, near-coincident, overlap)."""
    _, pipeline, _, _ = intel_cut_run
    filt = pipeline.filter
    lines = np.asarray(filt.landmarks).reshape(-1, 2)
    extents = np.asarray(filt.extents).reshape(-1, 2)
    pairs = doubled_wall_pairs(lines, extents)
    # Achieved: 136 landmarks, 20 doubled pairs (148 and 22 without the fusion of same-facing
    # overlapping lines within duplicate_alpha / duplicate_r); bounds × 1.25.
    assert len(lines) < 170
    assert pairs <= 25, pairs


def _mines_exp2(project_root: Path, bags_dir: Path, **overrides):
    """Replay the bundled Mines exp2 bag with config/mines.yaml; (run, pipeline, results)."""
    values = replay.load_values(project_root / 'config' / 'mines.yaml', overrides)
    config = params.build_config(values)
    results = []
    run, pipeline = replay.replay_in_process(bags_dir / 'mines_exp2', config, progress=False,
                                             on_result=results.append)
    assert not run.errors
    return config, run, pipeline, results


@pytest.fixture(scope='module')
def mines_exp2_run(project_root: Path, bags_dir: Path):
    """Replay the bundled Mines exp2 bag with config/mines.yaml, unchanged."""
    return _mines_exp2(project_root, bags_dir)


def test_mines_exp2_map_and_final_map_pass(bags_dir: Path, mines_exp2_run):
    """
    The bundled Mines exp2 bag (real wheel ticks, 682-beam laser) with config/mines.yaml.

    There is no ground truth: the guards are that the final-map pass keeps track (it would be
    dropped below REFINE_MIN_MATCHED_RATIO), the map size, the doubled-wall count and how much
    of the walls lie along the building's two right-angled axes.
    """
    config, run, pipeline, results = mines_exp2_run
    final = replay.refine_in_process(bags_dir / 'mines_exp2', config,
                                     pipeline.filter.to_map_dict())
    ratio = final.associations['matched'] / run.associations['matched']
    assert ratio >= replay.REFINE_MIN_MATCHED_RATIO, ratio
    filt = pipeline.filter
    lines = np.asarray(filt.landmarks).reshape(-1, 2)
    extents = np.asarray(filt.extents).reshape(-1, 2)
    pairs = doubled_wall_pairs(lines, extents)
    share = axis_aligned_share(lines, extents)
    # Achieved: 54 landmarks, 0 pairs, final-map ratio 1.14, and 0.64 of the length of walls
    # over 1 m within 3° of the building's axes (without ekf.line_roughness, with a 0.06 rad
    # floor: 63 landmarks, 0 pairs, 0.55; with the Radish file's line-noise floor: 113
    # landmarks, 5 pairs, 0.46; 0.21-0.27 in runs whose corridors came out turned); bounds
    # × 1.25 and / 1.2, and at most one pair.
    assert len(lines) <= 67, len(lines)
    assert pairs <= 1, pairs
    assert share >= 0.53, share
    # Near-parallel pairs never matched together (a fan of one wall counts too): achieved 2
    # (2 without ekf.line_roughness), against 32 with the Radish file's line-noise floor.
    seen_in: dict[int, set[int]] = {}
    for result in results:
        for _, landmark in result.report.matched:
            seen_in.setdefault(landmark, set()).add(result.report.scan_index)
    twice = walls_mapped_twice(lines, extents, np.asarray(filt.landmark_ids), seen_in)
    assert twice <= 3, twice
    # No wall drawn at two headings (segments crossing at a shallow angle): achieved 0 in all
    # six neighbouring settings of the README (exp1 keeps one, its lower-left wall).
    crossing = crossing_walls(filt.segments())
    assert len(crossing) == 0, crossing


def test_mines_exp2_updates_are_consistent(mines_exp2_run):
    """
    config/mines.yaml's line noise makes the updates' NIS average its degrees of freedom.

    The NIS of a consistent filter averages its dof (χ² mean); an observation noise too small
    for the lines of these furnished rooms shows as a larger mean, the filter trusting each
    line too much.
    """
    _, _, _, results = mines_exp2_run
    nis = sum(result.report.nis for result in results)
    dof = sum(result.report.dof for result in results)
    assert dof > 2000, dof
    # Achieved: 1.02 (1.71 with the 0.01 rad / 0.03 m floor of config/radish.yaml and no
    # roughness).
    assert 0.8 <= nis / dof <= 1.2, nis / dof


def _lag1(results) -> tuple[float, float, int]:
    """Lag-1 correlation of the runs' normalised innovations (α, r) and its pair count."""
    white = InnovationWhiteness()
    for result in results:
        white.add(result.report.innovations)
    return (*white.correlation(), white.pairs)


def test_sim_loop_innovations_are_white(project_root: Path, bags_dir: Path):
    """
    On the bundled simulated loop each landmark's innovations are white.

    The simulation draws every scan's range noise anew, as the filter assumes: a landmark's
    normalised innovation is then uncorrelated with its own at the next scan.
    """
    values = replay.load_values(project_root / 'config' / 'sim.yaml', {})
    results = []
    run, _ = replay.replay_in_process(bags_dir / 'sim_loop', params.build_config(values),
                                      progress=False, on_result=results.append)
    assert not run.errors
    alpha, r, pairs = _lag1(results)
    # Achieved: −0.03 in α, 0.02 in r over 3766 pairs (±0.016 for white noise).
    assert pairs > 3000, pairs
    assert abs(alpha) < 0.08 and abs(r) < 0.08, (alpha, r)


def test_mines_exp2_line_errors_repeat_from_scan_to_scan(mines_exp2_run):
    """
    On real walls the innovations' lag-1 correlation sees what the NIS does not.

    The NIS per dof of the bundled Mines exp2 run is 1.02, but a line's error repeats with the
    wall's bends seen again from nearly the same place: each landmark's innovations are
    correlated from one scan to the next (see README, Mines). A change that makes them whiter
    is welcome; lower these bounds with it.
    """
    _, _, _, results = mines_exp2_run
    alpha, r, pairs = _lag1(results)
    # Achieved: 0.46 in α and 0.65 in r over 1490 pairs.
    assert pairs > 1000, pairs
    assert alpha > 0.3 and r > 0.45, (alpha, r)


def turn_nis_per_dof(results, min_rate: float = 0.6) -> float:
    """
    NIS per degree of freedom of the updates of scans turning faster than min_rate (rad/s).

    The rate comes from the dead reckoning. A scan processed at the wrong time is seen rotated
    by the rate times the lag: its lines then fit the prediction worse in every fast turn.
    """
    stamps = np.array([r.stamp for r in results])
    rate = np.gradient(np.unwrap([r.odom_pose[2] for r in results]), stamps)
    fast = [r.report for r, w in zip(results, rate) if abs(w) >= min_rate]
    dof = sum(report.dof for report in fast)
    assert dof > 300, dof
    return sum(report.nis for report in fast) / dof


def test_mines_scan_time_offset_fits_the_lines_of_fast_turns(project_root: Path,
                                                             bags_dir: Path, mines_exp2_run):
    """
    The Mines logs stamp a scan after it was taken: config/mines.yaml's offset corrects that.

    At offset 0 the lines of fast turns are seen rotated with the turn, and fit the map's
    prediction worse than with the offset.
    """
    config, _, _, results = mines_exp2_run
    assert config.slam.scan_time_offset < 0.0
    _, _, _, results0 = _mines_exp2(project_root, bags_dir, scan_time_offset=0.0)
    late = turn_nis_per_dof(results0)
    on_time = turn_nis_per_dof(results)
    # Achieved: 1.49 at offset 0, 1.34 with mines.yaml's -0.067 s (exp1: 1.74 and 1.45).
    assert on_time < 0.95 * late, (on_time, late)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason='known defect (README, Mines): exp1 draws its lower-left '
                   'wall twice, as two lines 5.3° apart that cross halfway along it')
def test_mines_exp1_map_has_no_crossing_walls(shared_datasets, project_root, tmp_path):
    """
    Mines exp1 (imported here from ../shared) with config/mines.yaml: no wall drawn twice.

    Strict: when a change maps that wall once, this test fails as XPASS and the README's
    account of exp1 (and this marker) must be brought up to date.
    """
    from ekf_slam_ros.importers import import_mines
    log = shared_datasets / 'mines_paristech' / 'exp1.dat'
    if not log.is_file():
        pytest.skip(f'{log} missing')
    bag = tmp_path / 'mines_exp1'
    import_mines(log, bag)
    config = params.build_config(replay.load_values(project_root / 'config' / 'mines.yaml', {}))
    _, pipeline = replay.replay_in_process(bag, config, progress=False, loud=False)
    crossing = crossing_walls(pipeline.filter.segments())
    assert len(crossing) == 0, [pipeline.filter.landmark_ids[i] for i in crossing.pairs.ravel()]


# Achieved with config/radish.yaml: the Intel log started at 75, 150, ..., 750 s (and at 0),
# final-map trajectory 0.031 m mean over the ten starts, 0.039 m the worst (without
# ekf.duplicate_max_sigma: 0.100 m mean, 0.580 m from 300 s). Bounds × 1.3.
GENERALISATION_STARTS_S = (0.0, 75.0, 150.0, 225.0, 300.0, 375.0, 450.0, 525.0, 600.0, 750.0)
GENERALISATION_MEAN_BOUND_M = 0.041
GENERALISATION_MAX_BOUND_M = 0.051


@pytest.mark.slow
def test_intel_log_started_anywhere_is_mapped_as_well(shared_datasets, project_root, tmp_path):
    """
    The Radish file, unchanged, on the Intel log started at ten different times.

    Each start is another run through the same building: the map is started from another
    place and heading, and the loops close in another order. It stands in for the other
    Radish logs the file must also do well on, which the project does not have.
    """
    from ekf_slam_ros.importers import import_carmen
    lab = shared_datasets / 'intel_lab'
    if not (lab / 'intel-1088s.clf').is_file():
        pytest.skip(f'{lab / "intel-1088s.clf"} missing')
    config = params.build_config(replay.load_values(project_root / 'config' / 'radish.yaml', {}))
    errors = {}
    for start in GENERALISATION_STARTS_S:
        bag, rel = tmp_path / f'intel_{start:g}', tmp_path / f'intel_{start:g}.relations'
        import_carmen(lab / 'intel-1088s.clf', bag, start=start,
                      relations=lab / 'intel.relations', relations_out=rel)
        run, pipeline = replay.replay_in_process(bag, config, progress=False, loud=False)
        final = replay.refine_in_process(bag, config, pipeline.filter.to_map_dict())
        score = evaluation.relation_errors(np.asarray(final.stamps),
                                           np.asarray(final.poses).reshape(-1, 3),
                                           read_relations(rel))
        assert score.n_scored > 150, (start, score.n_scored)
        errors[start] = round(score.translation_mean, 4)
    assert np.mean(list(errors.values())) <= GENERALISATION_MEAN_BOUND_M, errors
    assert max(errors.values()) <= GENERALISATION_MAX_BOUND_M, errors
