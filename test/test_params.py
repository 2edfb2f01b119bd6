# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""The parameter table, config/ekf_slam.yaml and the README agree; bad values are refused."""

from __future__ import annotations

from dataclasses import fields

from ekf_slam_ros import params
from ekf_slam_ros.core.ekf import EkfConfig
from ekf_slam_ros.core.lines import LineExtractionConfig
import pytest
import yaml


def test_every_parameter_is_documented():
    """Each parameter has a description and a unique name; numbers say their unit."""
    names = [p.name for p in params.PARAMETERS]
    assert len(names) == len(set(names))
    for p in params.PARAMETERS:
        assert p.description, p.name
        p.check(p.default)


def test_every_config_field_is_a_parameter():
    """No filter or extraction option is unreachable from ROS."""
    targets = {p.target for p in params.PARAMETERS}
    for f in fields(LineExtractionConfig):
        assert f'lines.{f.name}' in targets
    for f in fields(EkfConfig):
        assert f'ekf.{f.name}' in targets or f.name in ('laser_mount', 'mode'), f.name


def test_defaults_file_lists_every_parameter_with_its_default(project_root):
    """config/ekf_slam.yaml is the rendered table: all keys, default values, a comment each."""
    text = (project_root / 'config' / 'ekf_slam.yaml').read_text()
    assert text.endswith(params.render_yaml())
    loaded = params.load_params_file(project_root / 'config' / 'ekf_slam.yaml')
    assert loaded == params.defaults()
    body = text.splitlines()
    for p in params.PARAMETERS:
        i = body.index(next(line for line in body if line.strip().startswith(f'{p.name}:')))
        assert body[i - 1].strip().startswith('#'), p.name


def test_readme_table_matches_the_parameter_table(project_root):
    """The README's parameter table is the rendered table."""
    readme = (project_root / 'README.md').read_text()
    block = readme.split('<!-- params:begin -->\n')[1].split('<!-- params:end -->')[0]
    assert block == params.render_markdown()


def test_dataset_configs_load_and_build(project_root):
    """Every shipped params file loads and builds a valid configuration."""
    for path in sorted((project_root / 'config').glob('*.yaml')):
        values = params.load_params_file(path)
        params.build_config(values)


@pytest.mark.parametrize('name, value, words', [
    ('wheel_radius', -1.0, 'wheel_radius'),
    ('wheel_separation', 0.0, 'wheel_separation'),
    ('mode', 'explore', 'mode'),
    ('control_source', 'imu', 'control_source'),
    ('lines.min_line_points', 1, 'lines.min_line_points'),
    ('ekf.gate_confidence', 1.5, 'ekf.gate_confidence'),
    ('motion_noise_k', float('nan'), 'motion_noise_k'),
    ('publish_tf', 'yes', 'publish_tf'),
    ('path_max_length', 2.5, 'path_max_length'),
    ('scan_time_offset', 1.5, 'scan_time_offset'),
    ('scan_time_offset', float('nan'), 'scan_time_offset'),
    ('no_such_parameter', 1, 'no_such_parameter'),
])
def test_invalid_values_name_the_parameter(name, value, words):
    """Each invalid value raises ParameterError whose message names the parameter."""
    with pytest.raises(params.ParameterError, match=words.replace('.', r'\.')):
        params.build_config({name: value})


def test_params_file_sections_and_overrides(tmp_path):
    """'/**' and the node's own section merge (node wins); overrides parse as YAML."""
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({
        '/**': {'ros__parameters': {'wheel_radius': 0.05, 'scan_topic': '/a'}},
        'ekf_slam': {'ros__parameters': {'scan_topic': '/b', 'lines': {'min_line_points': 9}}},
    }))
    values = params.load_params_file(path)
    assert values == {'wheel_radius': 0.05, 'scan_topic': '/b', 'lines.min_line_points': 9}
    cfg = params.build_config(values)
    assert cfg.slam.wheel_radius == 0.05 and cfg.scan_topic == '/b'
    assert cfg.slam.lines.min_line_points == 9
    assert params.parse_override('laser_yaw:=0.5') == ('laser_yaw', 0.5)
    assert params.parse_override('mode:=localization') == ('mode', 'localization')
    with pytest.raises(params.ParameterError):
        params.parse_override('wheel_radius=1')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('ekf_slam: [1, 2')
    with pytest.raises(params.ParameterError, match='bad.yaml'):
        params.load_params_file(bad)
