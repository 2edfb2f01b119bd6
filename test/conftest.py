# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Shared pytest fixtures: DDS kept on this machine, one domain per test run, data paths."""

from __future__ import annotations

import os
from pathlib import Path
import random

import pytest

# Set before anything imports rclpy: discovery stays on localhost and a run gets its own
# domain so parallel runs (and the network) never hear each other.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 100)))

PROJECT_ROOT = Path(__file__).resolve().parents[1]
BAGS_DIR = PROJECT_ROOT / 'bags'
SHARED_DATASETS = PROJECT_ROOT.parent / 'shared' / 'datasets'


@pytest.fixture(scope='session')
def project_root() -> Path:
    """Return the project's root folder."""
    return PROJECT_ROOT


@pytest.fixture(scope='session')
def bags_dir() -> Path:
    """Return the folder of the bundled bags."""
    return BAGS_DIR


@pytest.fixture(scope='session')
def shared_datasets() -> Path:
    """Return the shared real datasets folder, skipping when this clone has none."""
    if not SHARED_DATASETS.is_dir():
        pytest.skip(f'real datasets not present at {SHARED_DATASETS} (fresh clone)')
    return SHARED_DATASETS
