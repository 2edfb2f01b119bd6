# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Replay the bundled bags and show what the filter makes of them (``make demo``).

``python -m ekf_slam_ros.demo --out DIR`` replays ``bags/mines_exp2`` (a real corridor run with
wheel encoders) and ``bags/sim_loop`` (a simulated loop with ground truth) in-process, prints
each replay's summary and where its picture is. A bag that is not there is skipped with a
message saying how to make it.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
import logging
from pathlib import Path
import sys

PROJECT_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Demo:
    """
    One bundled bag and how to replay it.

    Attributes
    ----------
    bag : str
        Folder under ``bags/``.
    params_files : tuple of str
        Params files under ``config/`` to use, the first one that exists.
    overrides : tuple of str
        ``NAME:=VALUE`` applied when none of the params files exists (the robot's geometry).
    description : str
        One line for the listing.
    how_to_make : str
        The command that writes the bag.

    """

    bag: str
    params_files: tuple[str, ...]
    overrides: tuple[str, ...]
    description: str
    how_to_make: str


def _demos() -> tuple[Demo, ...]:
    from ekf_slam_ros import datasets
    from ekf_slam_ros.core import sim
    robot = sim.RobotConfig()
    return (
        Demo(bag='mines_exp2', params_files=('mines.yaml', 'mines_paristech.yaml'),
             overrides=(f'wheel_radius:={datasets.MINES_WHEEL_RADIUS}',
                        f'wheel_separation:={datasets.MINES_WHEEL_SEPARATION}'),
             description='Mines ParisTech corridor run exp2 (real wheel encoders + Hokuyo)',
             how_to_make='ekf_slam_import mines ../shared/datasets/mines_paristech/exp2.dat '
                         'bags/mines_exp2'),
        Demo(bag='sim_loop', params_files=('sim.yaml', 'sim_loop.yaml'),
             overrides=(f'wheel_radius:={robot.wheel_radius}',
                        f'wheel_separation:={robot.wheel_separation}'),
             description='simulated loop with ground truth',
             how_to_make='ekf_slam_import sim bags/sim_loop'),
    )


def run_demo(demo: Demo, *, bags_dir: Path, config_dir: Path, out_dir: Path,
             progress: bool | None = None) -> dict | None:
    """
    Replay one demo bag into ``out_dir / demo.bag``; return its report (None if skipped).

    Parameters
    ----------
    demo : Demo
        The bag and its parameters.
    bags_dir, config_dir : Path
        Where the bundled bags and params files are.
    out_dir : Path
        Parent of the output folders.
    progress : bool, optional
        Force the progress bar on or off.

    Returns
    -------
    dict or None
        The replay report, or None when the bag is missing.

    """
    from ekf_slam_ros import replay
    bag = bags_dir / demo.bag
    if not bag.exists():
        print(f'[{demo.bag}] skipped: bag {bag} is missing (make it with: {demo.how_to_make})')
        return None
    params_file = next((config_dir / name for name in demo.params_files
                        if (config_dir / name).is_file()), None)
    overrides = {} if params_file is not None else replay.parse_overrides(demo.overrides)
    values = replay.load_values(params_file, overrides)
    target = out_dir / demo.bag
    print(f'[{demo.bag}] {demo.description}: replaying {bag}'
          + (f' with {params_file}' if params_file else f' with {" ".join(demo.overrides)}'))
    report = replay.replay(bag, target, values=values, progress=progress)
    print(f'[{demo.bag}] {replay.summary_text(report)}')
    print(f'[{demo.bag}] picture: {target / "replay.png"}  (report: {target / "report.json"})')
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; return 0 when every present bag was replayed, 1 otherwise."""
    parser = argparse.ArgumentParser(prog='python -m ekf_slam_ros.demo',
                                     description='Replay the bundled bags.')
    parser.add_argument('--out', type=Path, default=Path('out/demo'),
                        help='output folder (default %(default)s)')
    parser.add_argument('--bags', type=Path, default=PROJECT_ROOT / 'bags',
                        help='folder of the bundled bags (default %(default)s)')
    parser.add_argument('--config', type=Path, default=PROJECT_ROOT / 'config',
                        help='folder of the params files (default %(default)s)')
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format='%(levelname)s %(name)s: %(message)s')
    failed = 0
    ran = 0
    for demo in _demos():
        report = run_demo(demo, bags_dir=args.bags, config_dir=args.config, out_dir=args.out)
        if report is None:
            continue
        ran += 1
        if report['scans_processed'] == 0:
            failed += 1
    if ran == 0:
        print('no bundled bag found: nothing replayed')
    else:
        pictures = [args.out / d.bag / 'replay.png' for d in _demos()]
        print('pictures: ' + ', '.join(str(p) for p in pictures if p.exists()))
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
