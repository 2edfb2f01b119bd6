# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Benchmarks of ekf_slam_ros (the ``ekf_slam_bench`` console script).

``ekf_slam_bench lines --json [FILE]`` times the line extractor on simulated 360-beam room scans
and on the real Intel Lab (180 beams) and Mines ParisTech (682 beams) scans, and prints the
result as JSON (also written to FILE when given). ``ekf_slam_bench all`` runs every benchmark and
merges the results, one key per benchmark, plus a ``machine`` section.

Each benchmark is a subcommand registered in :data:`BENCHMARKS`: a function that adds its
options to an argparse parser and a function that runs it and returns a JSON-ready dict. Add
``step``, ``replay`` or ``node`` by registering them there; ``all`` picks them up.

Timing: the process is pinned to one core when the OS allows it (``os.sched_setaffinity``), each
case runs ``--repeats`` times over all its scans after a warm-up, and the reported rates are
medians over the repeats. Wall-clock per-scan latencies give p50 and p99; the CPU-time rate is
given too, since on a shared machine other processes inflate wall-clock time.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import json
import math
import os
from pathlib import Path
import platform
import statistics
import sys
import time
from typing import Any, Callable

from ekf_slam_ros.core.lines import extract_lines, LineExtractionConfig
import numpy as np

PROJECT_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASETS = PROJECT_ROOT.parent / 'shared' / 'datasets'
DEFAULT_BAGS = PROJECT_ROOT / 'bags'


@dataclass(frozen=True)
class ScanSet:
    """
    Scans of one laser for a benchmark case.

    Attributes
    ----------
    ranges : (k, n) ndarray
        Ranges (m) of k scans of n beams; no return is +inf.
    angle_min : float
        Bearing of the first beam (rad), laser frame.
    angle_increment : float
        Bearing step (rad).
    range_min, range_max : float
        Valid range interval (m).
    source : str
        Where the scans come from.

    """

    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    source: str


# --- scan sources -----------------------------------------------------------------------------


def _room_scans(n_scans: int, seed: int) -> ScanSet:
    """
    360-beam scans (1 cm noise) of a room with a pillar, from random poses, ray-cast here.

    Used when ekf_slam_ros.core.sim is unavailable.
    """
    walls = np.array([[[0.0, 0.0], [5.0, 0.0]], [[5.0, 0.0], [5.0, 4.0]],
                      [[5.0, 4.0], [0.0, 4.0]], [[0.0, 4.0], [0.0, 0.0]],
                      [[2.0, 1.5], [2.6, 1.5]], [[2.6, 1.5], [2.6, 2.1]],
                      [[2.6, 2.1], [2.0, 2.1]], [[2.0, 2.1], [2.0, 1.5]]])
    rng = np.random.default_rng(seed)
    n = 360
    inc = 2.0 * math.pi / n
    out = np.empty((n_scans, n))
    a = walls[:, 0]
    e = walls[:, 1] - a
    for k in range(n_scans):
        pose = (rng.uniform(0.4, 1.6), rng.uniform(0.4, 3.6), rng.uniform(-math.pi, math.pi))
        theta = pose[2] + inc * np.arange(n)
        d = np.column_stack([np.cos(theta), np.sin(theta)])
        w = a - np.array(pose[:2])
        den = d[:, :1] * e[None, :, 1] - d[:, 1:] * e[None, :, 0]
        safe = np.where(np.abs(den) > 1e-12, den, np.nan)
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0])[None, :] / safe
        u = (w[None, :, 0] * d[:, 1:] - w[None, :, 1] * d[:, :1]) / safe
        t = np.where((t > 0.0) & (u >= 0.0) & (u <= 1.0), t, np.inf)
        out[k] = t.min(axis=1) + rng.normal(0.0, 0.01, n)
    return ScanSet(out, 0.0, inc, 0.12, 8.0, f'room ray-cast in bench.py, seed {seed}')


def sim_scans(n_scans: int, seed: int = 1) -> ScanSet:
    """Return simulated 360-beam TurtleBot-LDS scans (ekf_slam_ros.core.sim), default world."""
    try:
        from ekf_slam_ros.core import sim
    except ImportError:
        return _room_scans(n_scans, seed)
    config = sim.SimConfig()
    duration = n_scans / config.scan_rate
    run = sim.simulate(sim.SimConfig(duration=duration), seed=seed)
    return ScanSet(np.asarray(run.ranges), run.angle_min, run.angle_increment,
                   run.range_min, run.range_max,
                   f'ekf_slam_ros.core.sim default world, seed {seed}, {duration:g} s')


def _bag_scans(bag: Path) -> ScanSet | None:
    """Return the /scan scans of a bundled rosbag2 bag, or None when it is absent."""
    if not (bag / 'metadata.yaml').is_file():
        return None
    from ekf_slam_ros.bagio import read_messages
    rows = []
    first = None
    for _, _, msg in read_messages(bag, ['/scan']):
        first = first or msg
        rows.append(np.asarray(msg.ranges, dtype=float))
    if first is None:
        return None
    return ScanSet(np.array(rows), float(first.angle_min), float(first.angle_increment),
                   float(first.range_min), float(first.range_max), f'bag {bag}')


def intel_scans(datasets: Path, bags: Path) -> ScanSet | None:
    """Return the Intel Lab scans: the shared CARMEN log, else the bundled bag, else None."""
    log_path = datasets / 'intel_lab' / 'intel-1088s.clf'
    if log_path.is_file():
        from ekf_slam_ros.datasets import read_carmen_log
        log = read_carmen_log(log_path)
        return ScanSet(np.asarray(log.ranges), log.angle_min, log.angle_increment,
                       log.range_min, log.range_max, str(log_path))
    return _bag_scans(bags / 'intel_cut')


def mines_scans(datasets: Path, bags: Path) -> ScanSet | None:
    """Return the Mines ParisTech scans: both shared runs, else the bundled bag, else None."""
    paths = [datasets / 'mines_paristech' / f'exp{i}.dat' for i in (1, 2)]
    paths = [p for p in paths if p.is_file()]
    if paths:
        from ekf_slam_ros.datasets import read_mines_log
        logs = [read_mines_log(p) for p in paths]
        log = logs[0]
        return ScanSet(np.concatenate([np.asarray(g.ranges) for g in logs]), log.angle_min,
                       log.angle_increment, log.range_min, log.range_max,
                       ', '.join(str(p) for p in paths))
    return _bag_scans(bags / 'mines_exp2')


# --- timing -----------------------------------------------------------------------------------


def pin_to_one_core(cpu: int | None) -> tuple[int | None, str]:
    """Pin this process to one CPU; return (cpu or None, how)."""
    if not hasattr(os, 'sched_setaffinity'):
        return None, 'not pinned: os.sched_setaffinity unavailable'
    allowed = sorted(os.sched_getaffinity(0))
    target = allowed[-1] if cpu is None else cpu
    try:
        os.sched_setaffinity(0, {target})
    except OSError as err:
        return None, f'not pinned: {err}'
    return target, f'pinned to cpu {target} with os.sched_setaffinity'


def time_lines(scans: ScanSet, config: LineExtractionConfig, *, repeats: int,
               max_scans: int | None) -> dict[str, Any]:
    """Time extract_lines over a scan set; medians over repeats, percentiles over all scans."""
    ranges = scans.ranges if max_scans is None else scans.ranges[:max_scans]
    args = (scans.angle_min, scans.angle_increment, scans.range_min, scans.range_max)
    rows = [np.ascontiguousarray(r) for r in ranges]
    for row in rows[:50]:
        extract_lines(row, *args, config=config)
    latencies = []
    rates = []
    cpu_rates = []
    n_lines = 0
    for _ in range(repeats):
        lat = np.empty(len(rows))
        n_lines = 0
        cpu0 = time.thread_time()
        wall0 = time.perf_counter()
        for j, row in enumerate(rows):
            t0 = time.perf_counter()
            n_lines += len(extract_lines(row, *args, config=config))
            lat[j] = time.perf_counter() - t0
        wall = time.perf_counter() - wall0
        cpu = time.thread_time() - cpu0
        rates.append(len(rows) / wall)
        cpu_rates.append(len(rows) / cpu if cpu > 0.0 else math.inf)
        latencies.append(lat)
    lat_ms = 1e3 * np.concatenate(latencies)
    return {
        'scans_per_s': round(statistics.median(rates), 1),
        'p50_ms': round(float(np.percentile(lat_ms, 50)), 4),
        'p99_ms': round(float(np.percentile(lat_ms, 99)), 4),
        'lines_per_scan': round(n_lines / len(rows), 3),
        'scans_per_s_cpu': round(statistics.median(cpu_rates), 1),
        'scans_per_s_runs': [round(r, 1) for r in rates],
        'beams': int(ranges.shape[1]),
        'scans': len(rows),
        'repeats': repeats,
        'source': scans.source,
    }


# --- subcommands ------------------------------------------------------------------------------


def _lines_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--repeats', type=int, default=5,
                        help='timed passes over each scan set (default 5)')
    parser.add_argument('--max-scans', type=int, default=None,
                        help='use at most this many scans per set (default all)')
    parser.add_argument('--sim-scans', type=int, default=1000,
                        help='number of simulated 360-beam scans (default 1000)')


def run_lines(args: argparse.Namespace) -> dict[str, Any]:
    """Benchmark extract_lines on sim_360, intel_180 and mines_682."""
    config = LineExtractionConfig()
    datasets = Path(args.datasets)
    bags = Path(args.bags)
    cases: dict[str, Callable[[], ScanSet | None]] = {
        'sim_360': lambda: sim_scans(args.sim_scans),
        'intel_180': lambda: intel_scans(datasets, bags),
        'mines_682': lambda: mines_scans(datasets, bags),
    }
    out: dict[str, Any] = {}
    for name, load in cases.items():
        scans = load()
        if scans is None:
            out[name] = {'skipped': f'no data: neither {datasets} nor a bundled bag in {bags}'}
            continue
        out[name] = time_lines(scans, config, repeats=args.repeats, max_scans=args.max_scans)
    return out


BENCHMARKS: dict[str, tuple[Callable[[argparse.ArgumentParser], None],
                            Callable[[argparse.Namespace], dict[str, Any]], str]] = {
    'lines': (_lines_arguments, run_lines, 'line extraction scans/s, p50/p99 latency'),
}
"""name → (add its options, run it, help). ``all`` runs every entry."""


def _load_average() -> list[float] | None:
    return [round(v, 2) for v in os.getloadavg()] if hasattr(os, 'getloadavg') else None


def machine_info(pinned: tuple[int | None, str], load_before: list[float] | None
                 ) -> dict[str, Any]:
    """Describe the machine and the timing conditions."""
    import cv2
    model = ''
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                model = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    return {
        'cores': os.cpu_count(),
        'cpu_model': model,
        'pinned_cpu': pinned[0],
        'pinning': pinned[1],
        'load_average_1_5_15_before': load_before,
        'load_average_1_5_15_after': _load_average(),
        'python': platform.python_version(),
        'numpy': np.__version__,
        'opencv': cv2.__version__,
        'platform': platform.platform(),
        'timer': 'time.perf_counter per scan (wall); time.thread_time per pass (cpu)',
    }


def build_parser() -> argparse.ArgumentParser:
    """Return the argparse parser with one subcommand per benchmark and ``all``."""
    parser = argparse.ArgumentParser(prog='ekf_slam_bench', description=__doc__.split('\n')[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('--json', nargs='?', const='-', default=None, metavar='FILE',
                        help='print the result as JSON, and write it to FILE when given')
    common.add_argument('--datasets', default=str(DEFAULT_DATASETS),
                        help=f'shared real datasets folder (default {DEFAULT_DATASETS})')
    common.add_argument('--bags', default=str(DEFAULT_BAGS),
                        help=f'bundled bags, used when a dataset is absent '
                        f'(default {DEFAULT_BAGS})')
    common.add_argument('--cpu', type=int, default=None,
                        help='pin to this CPU (default: the last one allowed)')
    common.add_argument('--no-pin', action='store_true', help='do not pin to one CPU')
    sub = parser.add_subparsers(dest='command', required=True)
    # Benchmarks may share option names (e.g. --repeats): under 'all' the last one wins.
    everything = sub.add_parser('all', parents=[common], help='run every benchmark',
                                conflict_handler='resolve')
    for name, (add_arguments, _, help_text) in BENCHMARKS.items():
        add_arguments(sub.add_parser(name, parents=[common], help=help_text))
        add_arguments(everything)
    return parser


def _summary(result: dict[str, Any]) -> str:
    """Plain-text table of a result."""
    rows = []
    for bench, cases in result.items():
        if bench == 'machine':
            continue
        for case, values in cases.items():
            if 'skipped' in values:
                rows.append(f'{bench:6s} {case:10s} skipped: {values["skipped"]}')
                continue
            rows.append(f'{bench:6s} {case:10s} {values["scans_per_s"]:9.1f} scans/s  '
                        f'p50 {values["p50_ms"]:.3f} ms  p99 {values["p99_ms"]:.3f} ms  '
                        f'{values["lines_per_scan"]:.2f} lines/scan  '
                        f'(cpu {values["scans_per_s_cpu"]:.1f} scans/s)')
    machine = result['machine']
    rows.append(f'{machine["cores"]} cores, {machine["pinning"]}, load average before '
                f'{machine["load_average_1_5_15_before"]}')
    return '\n'.join(rows)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark named on the command line; return the exit status."""
    args = build_parser().parse_args(argv)
    load_before = _load_average()
    original = os.sched_getaffinity(0) if hasattr(os, 'sched_getaffinity') else None
    pinned = (None, 'not pinned: --no-pin') if args.no_pin else pin_to_one_core(args.cpu)
    try:
        names = list(BENCHMARKS) if args.command == 'all' else [args.command]
        result: dict[str, Any] = {name: BENCHMARKS[name][1](args) for name in names}
    finally:
        if original is not None and pinned[0] is not None:
            os.sched_setaffinity(0, original)
    result['machine'] = machine_info(pinned, load_before)
    if args.json is None:
        print(_summary(result))
        return 0
    text = json.dumps(result, indent=2)
    print(text)
    if args.json != '-':
        Path(args.json).write_text(text + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
