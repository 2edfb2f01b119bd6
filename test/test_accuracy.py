# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Accuracy on real data: the Intel Lab cut scored with the Kümmerle et al. relation metric."""

from __future__ import annotations

from pathlib import Path

from ekf_slam_ros import evaluation, params, replay
from ekf_slam_ros.core.motion import wrap_angle
from ekf_slam_ros.datasets import read_relations
import numpy as np
import pytest

# Achieved with config/radish.yaml on bags/intel_cut (333 relations): 0.121 m / 0.92° (raw
# odometry 1.513 m / 18.56°). The bounds are those × 1.25: a change that loses loop closures
# or adds doubled walls fails here.
TRANSLATION_BOUND_M = 0.151
ROTATION_BOUND_DEG = 1.15


@pytest.fixture(scope='module')
def intel_cut_run(project_root: Path, bags_dir: Path):
    """Replay bags/intel_cut in-process with config/radish.yaml, unchanged."""
    values = replay.load_values(project_root / 'config' / 'radish.yaml', {})
    config = params.build_config(values)
    run, pipeline = replay.replay_in_process(bags_dir / 'intel_cut', config, progress=False)
    relations = read_relations(bags_dir / 'intel_cut.relations')
    score = evaluation.relation_errors(np.asarray(run.stamps),
                                       np.asarray(run.poses).reshape(-1, 3), relations)
    odometry = evaluation.relation_errors(np.asarray(run.odom_stamps),
                                          np.asarray(run.odom_poses).reshape(-1, 3), relations)
    return run, pipeline, score, odometry


def test_intel_cut_relation_error_within_bound(intel_cut_run):
    """All 333 relations are scored and the estimate stays within the accuracy bounds."""
    run, _, score, odometry = intel_cut_run
    assert not run.errors
    assert score.n_scored == 333
    assert score.translation_mean <= TRANSLATION_BOUND_M, score.translation_mean
    assert score.rotation_mean_deg <= ROTATION_BOUND_DEG, score.rotation_mean_deg
    # And far better than dead reckoning on the same relations.
    assert score.translation_mean < 0.2 * odometry.translation_mean
    assert score.rotation_mean_deg < 0.2 * odometry.rotation_mean_deg


def test_intel_cut_local_and_loop_closing_relations_within_bounds(intel_cut_run):
    """
    Relations under 2 s (local accuracy) and over 10 s (loop closures) each stay in bounds.

    Achieved: 265 short ones 0.018 m / 0.37°, 50 long ones 0.69 m / 3.98° (the first return
    to the top corridor at ~390 s is closed only after ~50 s); bounds are those × 1.25.
    """
    _, _, score, _ = intel_cut_run
    relations = read_relations(Path(__file__).resolve().parents[1] / 'bags'
                               / 'intel_cut.relations').subset(score.scored)
    dt = relations.t2 - relations.t1
    short, long = dt < 2.0, dt > 10.0
    assert np.count_nonzero(short) == 265 and np.count_nonzero(long) == 50
    assert score.translation_errors[short].mean() <= 0.023
    assert score.rotation_errors_deg[short].mean() <= 0.46
    assert score.translation_errors[long].mean() <= 0.86
    assert score.rotation_errors_deg[long].mean() <= 5.0


def test_intel_cut_map_has_few_doubled_walls(intel_cut_run):
    """Few landmark pairs are one wall mapped twice (near-parallel, near-coincident, overlap)."""
    _, pipeline, _, _ = intel_cut_run
    filt = pipeline.filter
    lines = np.asarray(filt.landmarks).reshape(-1, 2)
    extents = np.asarray(filt.extents).reshape(-1, 2)
    d_alpha = np.abs(wrap_angle(lines[:, None, 0] - lines[None, :, 0]))
    d_r = np.abs(lines[:, None, 1] - lines[None, :, 1])
    overlap = (np.minimum(extents[:, None, 1], extents[None, :, 1])
               - np.maximum(extents[:, None, 0], extents[None, :, 0]))
    doubled = ((d_alpha < np.radians(5.0)) & (d_r > 0.05) & (d_r < 0.3) & (overlap > 0.2))
    pairs = int(np.count_nonzero(np.triu(doubled, 1)))
    assert len(lines) < 250
    assert pairs <= 20, pairs
