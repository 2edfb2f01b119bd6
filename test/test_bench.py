# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Smoke tests of the benchmark CLI: it runs and reports the documented keys (nothing timed)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
import subprocess
import sys

from ekf_slam_ros import bench
import numpy as np
import pytest


def test_step_quick_json_has_the_curve_and_exponents(tmp_path: Path) -> None:
    out = tmp_path / 'bench.json'
    proc = subprocess.run([sys.executable, '-m', 'ekf_slam_ros.bench', 'step', '--quick',
                           '--json', str(out)], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    # With a file the table is printed and the JSON written.
    assert 'step' in proc.stdout and 'cores' in proc.stdout
    result = json.loads(out.read_text())
    step = result['step']
    assert [row['landmarks'] for row in step['curve']] == list(bench.STEP_QUICK_LANDMARKS)
    for row in step['curve']:
        for key in ('p50_ms', 'p99_ms', 'predict_p50_ms', 'update_p50_ms', 'extract_p50_ms',
                    'update_per_observation_p50_ms', 'matched_per_scan'):
            assert row[key] is not None and row[key] >= 0.0, key
        assert row['p99_ms'] >= row['p50_ms']
        assert row['matched_per_scan'] >= 3.0       # the scans really observe the map
        assert row['landmarks_end'] >= row['landmarks']
    for key in ('exponent_predict_vs_n', 'exponent_update_per_observation_vs_n',
                'exponent_step_vs_n'):
        assert isinstance(step[key], float)
    assert set(step['targets']) == {'p50_le_1ms_up_to_200', 'p99_le_5ms_up_to_200',
                                    'p50_le_20ms_at_1000'}
    assert Path(step['plot']).is_file() and Path(step['plot']).stat().st_size > 1000
    assert Path(step['plot']).parent == tmp_path / 'bench_out'
    machine = result['machine']
    assert machine['cores'] >= 1 and 'pinning' in machine
    # The fixed reference workloads, before and after, for comparing runs of other days.
    for when in ('before', 'after'):
        reference = machine[f'reference_{when}']
        assert set(reference) == {'numpy_call_us', 'python_float_us', 'joseph_200_ms'}
        assert all(value > 0.0 for value in reference.values()), reference
    assert 'machine reference before: numpy call' in proc.stdout


def test_reference_timings_scale_with_the_work() -> None:
    """The reference figures are per call and per pass: not scaled by the repeats' count."""
    few = bench.reference_timings(repeats=3)
    more = bench.reference_timings(repeats=9)
    for key in few:
        assert 0.0 < few[key] < 50.0 * more[key] and 0.0 < more[key] < 50.0 * few[key], key
    # A numpy call costs more than a pass of plain-float arithmetic; the 403 × 403 × 28
    # product (about 9 Mflop) more than either.
    assert few['numpy_call_us'] > few['python_float_us']
    assert 1e3 * few['joseph_200_ms'] > few['numpy_call_us']


def test_json_without_file_prints_json() -> None:
    proc = subprocess.run([sys.executable, '-m', 'ekf_slam_ros.bench', 'lines', '--repeats',
                           '1', '--max-scans', '20', '--sim-scans', '20', '--json'],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result['lines']['sim_360']['scans'] == 20


def test_every_benchmark_is_registered_and_has_options() -> None:
    assert {'lines', 'step', 'replay', 'node', 'soak'} <= set(bench.BENCHMARKS)
    args = bench.build_parser().parse_args(['all', '--duration', '5', '--soak-duration', '7'])
    assert args.duration == 5.0 and args.soak_duration == 7.0
    assert bench.build_parser().parse_args(['soak']).soak_duration == 600.0


def test_map_dict_holds_the_walls_lines_and_extents() -> None:
    local, far = bench.step_world()
    walls = np.concatenate([local, far])[:40]
    d = bench._map_dict(walls)
    from ekf_slam_ros.core.ekf import EkfSlam
    filt = EkfSlam()
    filt.load_map_dict(d)
    assert filt.num_landmarks == 40
    # The extents reproduce the segments' end points.
    seg = filt.segments()
    for j, wall in enumerate(walls):
        ends = {tuple(np.round(p, 6)) for p in seg[j]}
        assert ends == {tuple(np.round(p, 6)) for p in wall}


def test_fit_exponent_recovers_a_power_law() -> None:
    sizes = [100.0, 400.0, 1600.0]
    assert bench._fit_exponent(sizes, [3e-6 * s ** 2 for s in sizes]) == pytest.approx(2.0)
    assert bench._fit_exponent([1.0], [1.0]) is None


def test_accuracy_row_of_the_bundled_intel_cut(tmp_path: Path, bags_dir: Path) -> None:
    """Without the shared log the accuracy bench scores the bundled cut, and prints its row."""
    args = argparse.Namespace(datasets=str(tmp_path / 'no_datasets'), bags=str(bags_dir))
    logger = logging.getLogger('ekf_slam_replay')
    level = logger.level
    out = bench.run_accuracy(args)
    # The run quiets the replay's warnings for itself only: later replays still log them.
    assert logger.level == level
    assert 'skipped' in out['intel_1088s']
    cut = out['intel_cut']
    assert cut['estimate']['count'] == 333 and cut['landmarks'] > 50
    machine = {'cores': 2, 'pinning': 'none', 'load_average_1_5_15_before': None,
               'load_average_1_5_15_after': None}
    row = [line for line in bench._summary({'accuracy': out, 'machine': machine}).splitlines()
           if 'intel_cut' in line][0]
    assert '333 relations' in row and f'{cut["crossing_walls"]} crossing wall pairs' in row
