# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""The core imports no ROS: it runs where rclpy and rosbags are unavailable."""

from __future__ import annotations

import ast
import subprocess
import sys

CORE_ALLOWED = {'numpy', 'scipy', 'cv2', 'ekf_slam_ros', '__future__'}


def test_core_imports_without_rclpy_or_rosbags(project_root):
    """Every core module imports with rclpy, rosbags and the message packages blocked."""
    modules = sorted(p.stem for p in (project_root / 'ekf_slam_ros' / 'core').glob('*.py')
                     if p.stem != '__init__')
    assert {'motion', 'measurement', 'lines', 'ekf', 'association', 'pipeline',
            'sim'} <= set(modules)
    blocked = ['rclpy', 'rosbags', 'sensor_msgs', 'nav_msgs', 'geometry_msgs', 'yaml']
    code = '; '.join(
        ['import sys']
        + [f'sys.modules[{name!r}] = None' for name in blocked]
        + [f'import ekf_slam_ros.core.{m}' for m in modules]
        + ["print('ok')"])
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=project_root, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == 'ok'


def test_core_sources_import_only_numeric_packages(project_root):
    """Static check: core modules import only the standard library and numpy/scipy/cv2."""
    stdlib = set(sys.stdlib_module_names)
    for path in (project_root / 'ekf_slam_ros' / 'core').glob('*.py'):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split('.')[0]
                assert top in stdlib or top in CORE_ALLOWED, f'{path.name} imports {name}'
