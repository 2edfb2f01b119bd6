# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Long runs: the covariance stays symmetric PSD, nothing turns NaN and memory stays bounded.

Real data: the bundled Intel Lab cut (2277 scans, in the normal suite) and the whole Intel log
(5505 scans, 265 backwards stamps; imported from ../shared with ekf_slam_import, slow).
Simulated: 1000 scans in the normal suite and 20 000 scans (200 000 encoder steps) slow. The
node's own long run over DDS (resident memory, dropped scans) is the soak in
test_robustness_node.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import subprocess
import sys
import time
import tracemalloc

from ekf_slam_ros import params, replay
from ekf_slam_ros.core.ekf import EkfConfig
from ekf_slam_ros.core.motion import wrap_angle
from ekf_slam_ros.core.pipeline import MAX_BUFFERED_CONTROL, ScanInput, SlamConfig, SlamPipeline
from ekf_slam_ros.core.sim import SimConfig, simulate
import numpy as np
import pytest

PSD_TOLERANCE = 1e-9
"""Smallest accepted eigenvalue of P, as a fraction of −trace(P)."""

CHECK_EVERY = 25
"""Scans between two full eigenvalue checks of P."""


@dataclass
class Monitor:
    """Checks the filter after every scan and keeps the worst figures of a run."""

    pipeline: SlamPipeline
    scans: int = 0
    worst_eig_ratio: float = np.inf
    worst_asymmetry: float = 0.0
    max_candidates: int = 0
    max_buffered: int = 0
    landmarks: list[int] = field(default_factory=list)

    def __call__(self, result) -> None:
        filt = self.pipeline.filter
        self.scans += 1
        assert np.all(np.isfinite(result.pose)) and np.all(np.isfinite(result.pose_cov))
        self.max_candidates = max(self.max_candidates, len(filt.candidates))
        self.max_buffered = max(self.max_buffered, len(self.pipeline._track.samples))
        max_age = filt.config.candidate_max_age
        assert all(filt.scan_index - c.first_scan <= max_age for c in filt.candidates)
        if self.scans % CHECK_EVERY:
            return
        x, P = filt.x, filt.P
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P)), f'NaN at scan {self.scans}'
        scale = float(np.max(np.abs(np.diag(P)))) or 1.0
        self.worst_asymmetry = max(self.worst_asymmetry,
                                   float(np.max(np.abs(P - P.T))) / scale)
        eig = np.linalg.eigvalsh(0.5 * (P + P.T))
        self.worst_eig_ratio = min(self.worst_eig_ratio, float(eig[0] / np.trace(P)))
        self.landmarks.append(filt.num_landmarks)

    def check(self) -> None:
        assert self.worst_asymmetry <= 1e-12, self.worst_asymmetry
        assert self.worst_eig_ratio >= -PSD_TOLERANCE, self.worst_eig_ratio
        assert self.max_buffered < MAX_BUFFERED_CONTROL

    def summary(self) -> str:
        return (f'{self.scans} scans: min eig(P)/trace(P) = {self.worst_eig_ratio:.3e}, '
                f'max |P − Pᵀ| / max diag = {self.worst_asymmetry:.1e}, candidates ≤ '
                f'{self.max_candidates}, buffered control ≤ {self.max_buffered}, '
                f'landmarks {self.landmarks[-1] if self.landmarks else 0}')


def _replay(bag: Path, params_file: Path) -> tuple[replay.ReplayRun, Monitor]:
    config = params.build_config(params.load_params_file(params_file))
    monitors: list[Monitor] = []

    class Watched(SlamPipeline):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            monitors.append(Monitor(self))

    original = replay.SlamPipeline
    replay.SlamPipeline = Watched
    try:
        run, pipeline = replay.replay_in_process(bag, config, progress=False,
                                                 on_result=lambda r: monitors[0](r))
    finally:
        replay.SlamPipeline = original
    assert monitors and monitors[0].pipeline is pipeline
    return run, monitors[0]


def _check_intel(run: replay.ReplayRun, monitor: Monitor, n_scans: int) -> None:
    monitor.check()
    assert run.errors == []
    assert run.scans_read == n_scans
    assert run.scans_processed == n_scans               # backwards stamps are absorbed
    assert 'clock_jump_back' not in run.warnings
    assert run.warnings['scan_stamp_backwards'] > 0
    poses = np.asarray(run.poses)
    assert np.all(np.isfinite(poses))
    # Candidates expire: never more pending than a few scans' worth of lines.
    assert monitor.max_candidates <= 30
    print(monitor.summary())


def test_intel_cut_stays_consistent(bags_dir, project_root):
    """The bundled Intel cut (2277 scans, 280 backwards stamps): P sane all along."""
    bag = bags_dir / 'intel_cut'
    if not bag.exists():
        pytest.skip(f'{bag} not bundled')
    run, monitor = _replay(bag, project_root / 'config' / 'radish.yaml')
    _check_intel(run, monitor, 2277)


@pytest.mark.slow
def test_whole_intel_log_stays_consistent(shared_datasets, project_root, tmp_path):
    """All 5505 scans of the Intel log, imported here from the CARMEN file."""
    clf = shared_datasets / 'intel_lab' / 'intel-1088s.clf'
    if not clf.is_file():
        pytest.skip(f'{clf} missing')
    script = Path(sys.executable).with_name('ekf_slam_import')
    cmd = [str(script)] if script.exists() else [sys.executable, '-m',
                                                 'ekf_slam_ros.importers']
    bag = tmp_path / 'intel_full'
    proc = subprocess.run(cmd + ['carmen', str(clf), str(bag)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert '265 backwards stamps' in proc.stdout + proc.stderr
    run, monitor = _replay(bag, project_root / 'config' / 'radish.yaml')
    _check_intel(run, monitor, 5505)


def _sim_run(n_scans: int, *, seed: int, trace_memory: bool = False
             ) -> tuple[Monitor, list[tuple[int, int]], float]:
    """Run the pipeline over a looping simulated tour; return the monitor, memory and error."""
    sim = simulate(SimConfig(duration=n_scans / 5.0, start_time=1.0), seed=seed)
    robot = sim.config.robot
    pipe = SlamPipeline(SlamConfig(ekf=EkfConfig(wheel_separation=robot.wheel_separation,
                                                 motion_noise_k=sim.config.encoder.k),
                                   wheel_radius=robot.wheel_radius))
    monitor = Monitor(pipe)
    memory: list[tuple[int, int]] = []
    worst_error = 0.0
    if trace_memory:
        tracemalloc.start()
    try:
        j = 0
        for step in sim.steps():
            pipe.add_wheel_positions(step.stamp, float(step.wheel_angles[0]),
                                     float(step.wheel_angles[1]))
            if step.ranges is None:
                continue
            result = pipe.process_scan(ScanInput(
                stamp=step.stamp, ranges=step.ranges, angle_min=sim.angle_min,
                angle_increment=sim.angle_increment, range_min=sim.range_min,
                range_max=sim.range_max))
            assert result is not None
            assert pipe.drain_warnings() == []
            monitor(result)
            error = result.pose - sim.scan_poses[j]
            worst_error = max(worst_error, float(np.hypot(error[0], error[1])),
                              abs(wrap_angle(error[2])))
            j += 1
            if trace_memory and j % 1000 == 0:
                memory.append((j, tracemalloc.get_traced_memory()[0]))
    finally:
        if trace_memory:
            tracemalloc.stop()
    assert monitor.scans == len(sim.scan_stamps) >= n_scans
    return monitor, memory, worst_error


def test_sim_1000_scans_stay_consistent():
    """1000 scans (200 s, 10 000 encoder steps) of the looping tour."""
    monitor, _, worst_error = _sim_run(1000, seed=5)
    monitor.check()
    assert worst_error < 0.3
    assert max(monitor.landmarks) <= 20       # the world has 12 distinct walls
    print(monitor.summary(), f'worst pose error {worst_error:.3f}')


@pytest.mark.slow
def test_sim_20000_scans_stay_consistent_with_bounded_memory():
    """20 000 scans (4000 s, 200 000 encoder steps): P sane, memory flat after the map."""
    start = time.perf_counter()
    monitor, memory, worst_error = _sim_run(20_000, seed=6, trace_memory=True)
    monitor.check()
    assert worst_error < 0.5
    assert max(monitor.landmarks) <= 20
    assert monitor.landmarks[-1] == monitor.landmarks[len(monitor.landmarks) // 2]
    # Python-level memory after the map is built: flat (no history kept anywhere).
    settled = [b for j, b in memory if j >= 2000]
    growth = max(settled) - settled[0]
    assert growth < 1_000_000, memory
    print(monitor.summary(), f'worst pose error {worst_error:.3f}, traced memory '
          f'{settled[0] / 1e6:.2f} → {settled[-1] / 1e6:.2f} MB (max growth '
          f'{growth / 1e3:.0f} kB), {time.perf_counter() - start:.0f} s')
