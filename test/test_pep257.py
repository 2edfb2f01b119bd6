# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Docstring conventions as ament_pep257 checks them."""

from ament_pep257.main import main
import pytest


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(project_root):
    """Report pep257 errors over the package and tests."""
    paths = [str(project_root / p) for p in ('ekf_slam_ros', 'test', 'launch')]
    rc = main(argv=paths)
    assert rc == 0, 'Found code style errors / warnings'
