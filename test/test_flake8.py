# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""flake8 in the ament configuration (99 columns, google import order, quotes)."""

from ament_flake8.main import main_with_errors
import pytest


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(project_root):
    """Report flake8 errors over the package, tests and launch files."""
    paths = [str(project_root / p) for p in ('ekf_slam_ros', 'test', 'launch', 'setup.py')]
    rc, errors = main_with_errors(argv=paths)
    assert rc == 0, 'Found %d code style errors / warnings:\n' % len(errors) + '\n'.join(errors)
