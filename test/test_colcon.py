# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
The package builds with colcon and its node runs the way ``ros2 run`` finds it.

The package is copied into ``tmp/src``, built with ``colcon build`` (colcon-ros, ament_python
build type), and ``ekf_slam_node`` is resolved through ament_index_python from
``AMENT_PREFIX_PATH`` as ``ros2 run ekf_slam_ros ekf_slam_node`` does (``<prefix>/lib/<package>``).
The started node must publish ``/ekf_slam/state`` and ``/diagnostics`` and stop cleanly on SIGINT.
"""

from __future__ import annotations

import ast
import os
from pathlib import Path
import py_compile
import shutil
import signal
import subprocess
import sys
import time

from ament_index_python.packages import get_package_prefix, get_package_share_directory
from diagnostic_msgs.msg import DiagnosticArray
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray

PACKAGE = 'ekf_slam_ros'
PACKAGE_FILES = ('package.xml', 'setup.py', 'setup.cfg', 'resource', 'ekf_slam_ros', 'config',
                 'launch')


def test_launch_file_compiles(project_root, tmp_path):
    launch_file = project_root / 'launch' / 'ekf_slam.launch.py'
    py_compile.compile(str(launch_file), cfile=str(tmp_path / 'launch.pyc'), doraise=True)
    tree = ast.parse(launch_file.read_text())
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    text = launch_file.read_text()
    for needle in ("'ekf_slam_node'", "'ekf_slam.yaml'", "'use_sim_time'"):
        assert needle in text


@pytest.fixture(scope='module')
def workspace(project_root, tmp_path_factory) -> Path:
    """Build the package with colcon in a fresh workspace; return the workspace."""
    colcon = Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        pytest.skip('colcon is not installed in this environment')
    ws = tmp_path_factory.mktemp('colcon_ws')
    dest = ws / 'src' / PACKAGE
    dest.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in PACKAGE_FILES:
        src = project_root / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        elif src.exists():
            shutil.copy2(src, dest / name)
    env = dict(os.environ)
    env['PATH'] = f'{Path(sys.executable).parent}{os.pathsep}{env.get("PATH", "")}'
    proc = subprocess.run([str(colcon), 'build', '--base-paths', 'src'], cwd=ws, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return ws


def installed_env(ws: Path) -> dict[str, str]:
    """Return the environment of a sourced workspace (what install/setup.sh would set)."""
    prefix = ws / 'install' / PACKAGE
    site = prefix / 'lib' / f'python{sys.version_info[0]}.{sys.version_info[1]}' / \
        'site-packages'
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        p for p in (str(prefix), env.get('AMENT_PREFIX_PATH', '')) if p)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(site), env.get('PYTHONPATH', '')) if p)
    return env


def test_build_installs_the_ament_layout(workspace):
    prefix = workspace / 'install' / PACKAGE
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).exists()
    assert (prefix / 'share' / PACKAGE / 'package.xml').exists()
    assert (prefix / 'share' / PACKAGE / 'launch' / 'ekf_slam.launch.py').exists()
    for script in ('ekf_slam_node', 'ekf_slam_echo'):
        assert os.access(prefix / 'lib' / PACKAGE / script, os.X_OK)


def test_ros2_run_resolution_starts_a_publishing_node(workspace, monkeypatch):
    env = installed_env(workspace)
    monkeypatch.setenv('AMENT_PREFIX_PATH', env['AMENT_PREFIX_PATH'])
    prefix = Path(get_package_prefix(PACKAGE))
    assert prefix == workspace / 'install' / PACKAGE
    assert Path(get_package_share_directory(PACKAGE)) == prefix / 'share' / PACKAGE
    # ros2 run looks for an executable of that name in <prefix>/lib/<package>.
    executable = prefix / 'lib' / PACKAGE / 'ekf_slam_node'
    assert executable.is_file() and os.access(executable, os.X_OK)

    # The workspace's copy is the one imported, not the development tree.
    where = subprocess.run([sys.executable, '-c', 'import ekf_slam_ros; print(ekf_slam_ros.'
                            '__file__)'], env=env, cwd=workspace, capture_output=True, text=True,
                           timeout=30)
    assert str(workspace / 'install') in where.stdout

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('colcon_test_listener', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    got: dict[str, list] = {'state': [], 'diagnostics': []}
    node.create_subscription(Float64MultiArray, '/ekf_slam/state', got['state'].append, 10)
    node.create_subscription(DiagnosticArray, '/diagnostics', got['diagnostics'].append, 10)
    proc = subprocess.Popen([str(executable), '--ros-args', '-p', 'state_publish_period:=0.2',
                             '-p', 'diagnostics_period:=0.2'],
                            env=env, cwd=workspace, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and proc.poll() is None and not (
                got['state'] and any(d.status and d.status[0].hardware_id == '/ekf_slam'
                                     for d in got['diagnostics'])):
            executor.spin_once(timeout_sec=0.05)
        running = proc.poll() is None
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert running, err
    assert got['state'], f'no /ekf_slam/state received; node stderr:\n{err}'
    dims = [d.label for d in got['state'][-1].layout.dim]
    assert dims == ['state', 'covariance', 'landmark_ids']
    assert any(d.status[0].hardware_id == '/ekf_slam' for d in got['diagnostics'])
    assert proc.returncode == 0, err
    assert 'Traceback' not in err
