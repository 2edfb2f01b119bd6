# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""The parameter table, config/ekf_slam.yaml and the README agree; bad values are refused."""

from __future__ import annotations

from dataclasses import fields
import math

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
        # Under a namespace (a robot's launch in /robot1) the node gets the same values.
        assert params.load_params_file(path, namespace='/robot1') == values, path
        assert params.foreign_params_file(path, full_name='/robot1/ekf_slam') is None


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
    ('diagnostics_period', 1e10, 'diagnostics_period'),
    ('ekf.initial_capacity', 10_000_000, 'ekf.initial_capacity'),
    ('map_frame', '', 'map_frame'),
    ('scan_topic', '', 'scan_topic'),
    ('lines.range_std', 0.0, 'lines.range_std'),
    ('lines.merge_confidence', 1.0, 'lines.merge_confidence'),
    ('laser_yaw', 7.0, 'laser_yaw'),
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
    # A namespaced section is the node's too; a file with no section for it is refused.
    path.write_text(yaml.safe_dump({'/robot1/ekf_slam': {'ros__parameters': {'mode':
                                                                             'localization'}}}))
    assert params.load_params_file(path) == {'mode': 'localization'}
    path.write_text(yaml.safe_dump({'other_node': {'ros__parameters': {'wheel_radius': 0.05}}}))
    with pytest.raises(params.ParameterError, match=r"no section for node 'ekf_slam'.*other_node"):
        params.load_params_file(path)


# Which namespaces each section applies in, as rclpy 7.1 (Jazzy) gives it to the node's fully
# qualified name: a plain name is the root namespace's only; '/*' is one name, '/**' any.
SECTIONS_APPLY_IN = [
    ('/**', ['/', '/robot1', '/a/b']),
    ('ekf_slam', ['/']),
    ('/ekf_slam', ['/']),
    ('/robot1/ekf_slam', ['/robot1']),
    ('robot1/ekf_slam', ['/robot1']),
    ('/a/b/ekf_slam', ['/a/b']),
    ('/robot2/ekf_slam', []),
    ('/**/ekf_slam', ['/', '/robot1', '/a/b']),
    ('/*/ekf_slam', ['/robot1']),
    ('/robot1/*', ['/robot1']),
    ('/robot1/**', ['/robot1']),
    ('/**/b/ekf_slam', ['/a/b']),
    ('other_node', []),
]
NAMESPACES = ('/', '/robot1', '/a/b')


@pytest.mark.parametrize('key, applies_in', SECTIONS_APPLY_IN)
def test_sections_apply_in_the_namespaces_rcl_gives_them(tmp_path, key, applies_in):
    """A section is read in a namespace exactly when it names the node's full name there."""
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({key: {'ros__parameters': {'wheel_radius': 0.05}}}))
    for namespace in NAMESPACES:
        if namespace in applies_in:
            assert params.load_params_file(path, namespace=namespace) == {'wheel_radius': 0.05}
        else:
            with pytest.raises(params.ParameterError, match="no section for node 'ekf_slam'"):
                params.load_params_file(path, namespace=namespace)


@pytest.mark.ros
def test_sections_apply_as_rclpy_applies_them(tmp_path):
    """The table above is what rclpy itself reads from the same file for the node."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.context import Context
    path = tmp_path / 'p.yaml'
    for key, applies_in in SECTIONS_APPLY_IN:
        path.write_text(yaml.safe_dump({key: {'ros__parameters': {'wheel_radius': 0.05}}}))
        for namespace in NAMESPACES:
            context = Context()
            rclpy.init(context=context, args=['--ros-args', '--params-file', str(path)])
            try:
                node = rclpy.create_node(params.NODE_NAME, namespace=namespace, context=context,
                                         automatically_declare_parameters_from_overrides=True)
                got = (node.get_parameter('wheel_radius').value
                       if node.has_parameter('wheel_radius') else None)
                node.destroy_node()
            finally:
                rclpy.try_shutdown(context=context)
            assert got == (0.05 if namespace in applies_in else None), (key, namespace)


def test_sections_read_in_a_namespace_and_their_order(tmp_path):
    """The sections that apply, in the file's order, the later winning (as rcl); others never."""
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({
        '/robot1/ekf_slam': {'ros__parameters': {'wheel_radius': 0.07}},
        '/**/ekf_slam': {'ros__parameters': {'wheel_radius': 0.06, 'mode': 'localization'}},
        '/**': {'ros__parameters': {'wheel_radius': 0.05, 'laser_x': 0.1, 'mode': 'mapping'}},
        '/robot2/ekf_slam': {'ros__parameters': {'wheel_radius': 0.08, 'laser_y': 0.2}},
    }, sort_keys=False))
    assert params.load_params_file(path, namespace='/robot1') == {
        'wheel_radius': 0.05, 'mode': 'mapping', 'laser_x': 0.1}
    assert params.load_params_file(path, namespace='robot2/') == {
        'wheel_radius': 0.08, 'mode': 'mapping', 'laser_x': 0.1, 'laser_y': 0.2}
    assert params.load_params_file(path, namespace='/') == {
        'wheel_radius': 0.05, 'mode': 'mapping', 'laser_x': 0.1}
    # Written for two namespaces: which one must be said.
    assert params.params_file_namespaces(path) == {'/robot1': ['/robot1/ekf_slam'],
                                                   '/robot2': ['/robot2/ekf_slam']}
    with pytest.raises(params.ParameterError,
                       match=r'several namespaces \(/robot1: /robot1/ekf_slam; /robot2: '):
        params.load_params_file(path)
    # Without the shared sections, another namespace has none: the message says what would.
    path.write_text(yaml.safe_dump({'/robot1/ekf_slam': {'ros__parameters': {}}}))
    with pytest.raises(params.ParameterError, match="no section for node 'ekf_slam' in "
                       r"namespace '/robot3'.*expected /robot3/ekf_slam: or /\*\*:"):
        params.load_params_file(path, namespace='/robot3')


@pytest.mark.ros
def test_section_order_is_the_order_rclpy_applies(tmp_path):
    """Either order of a node's own section and '/**': the replay takes what rclpy takes."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.context import Context
    own = ('ekf_slam', {'ros__parameters': {'wheel_radius': 0.07}})
    shared = ('/**', {'ros__parameters': {'wheel_radius': 0.05}})
    path = tmp_path / 'p.yaml'
    for sections in ((own, shared), (shared, own)):
        path.write_text(yaml.safe_dump(dict(sections), sort_keys=False))
        context = Context()
        rclpy.init(context=context, args=['--ros-args', '--params-file', str(path)])
        try:
            node = rclpy.create_node(params.NODE_NAME, context=context,
                                     automatically_declare_parameters_from_overrides=True)
            got = node.get_parameter('wheel_radius').value
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
        last = sections[-1][1]['ros__parameters']['wheel_radius']
        assert params.load_params_file(path)['wheel_radius'] == got == last


def test_default_namespace_of_a_params_file(tmp_path):
    """The only namespace a file's own sections name; the root when they name none."""
    path = tmp_path / 'p.yaml'
    cases = [({'/**': {}, '/robot1/ekf_slam': {}}, '/robot1'),
             ({'/**': {}, '/**/ekf_slam': {}, 'other_node': {}}, '/'),
             ({'ekf_slam': {}}, '/'),
             ({'/a/b/ekf_slam': {}, 'a/b/ekf_slam': {}}, '/a/b')]
    for sections, namespace in cases:
        path.write_text(yaml.safe_dump(sections))
        assert params.default_namespace(path) == namespace, sections
    # A plain section is the root namespace's: with a namespaced one, that is two.
    path.write_text(yaml.safe_dump({'ekf_slam': {}, '/robot1/ekf_slam': {}}))
    with pytest.raises(params.ParameterError,
                       match=r'\(/: ekf_slam; /robot1: /robot1/ekf_slam\)'):
        params.default_namespace(path)


@pytest.mark.parametrize('text, namespace', [
    ('', '/'), ('/', '/'), ('robot1', '/robot1'), ('/robot1/', '/robot1'), ('/a/b', '/a/b'),
    ('/1robot', None), ('/ro bot', None), ('/a//b', None), ('~', None), ('/robot-1', None),
])
def test_namespaces_are_normalised_or_refused(text, namespace):
    """A namespace is made absolute without a trailing slash; an invalid one is refused."""
    if namespace is None:
        with pytest.raises(params.ParameterError, match='is not a ROS namespace'):
            params.normalize_namespace(text)
    else:
        assert params.normalize_namespace(text) == namespace
        assert params.fully_qualified_name(text) == namespace.rstrip('/') + '/ekf_slam'


def test_unknown_names_and_ros_own_parameters():
    """use_sim_time and qos_overrides.* are ROS's own; other unknown names refused or ignored."""
    values = {'use_sim_time': True, 'qos_overrides./scan.subscription.reliability': 'best_effort',
              'wheel_radius': 0.05, 'robot_description': '<robot/>', 'wheel_radus': 0.05}
    assert params.unknown_names(values) == ['robot_description', 'wheel_radus']
    assert params.unknown_names(['use_sim_time', 'qos_overrides./odom.subscription.depth']) == []
    with pytest.raises(params.ParameterError, match=r"\['robot_description', 'wheel_radus'\]"):
        params.build_config(values)
    assert params.build_config(values, strict=False).slam.wheel_radius == 0.05
    ros_own = {k: v for k, v in values.items() if k not in ('robot_description', 'wheel_radus')}
    assert params.build_config(ros_own).slam.wheel_radius == 0.05
    # Ignoring unknown names never lets an invalid value of a known one through.
    with pytest.raises(params.ParameterError, match='wheel_radius'):
        params.build_config({**values, 'wheel_radius': -1.0}, strict=False)


def test_open_bounds_are_refused_and_shown_as_open():
    """A bound the code excludes is excluded by the check and written ( or ) in the table."""
    by_name = {p.name: p for p in params.PARAMETERS}
    with pytest.raises(params.ParameterError, match=r"'lines\.range_std' must be > 0"):
        by_name['lines.range_std'].check(0.0)
    assert by_name['lines.range_std'].check(1e-6) == 1e-6
    assert by_name['lines.range_std'].range_text() == '(0, ]'
    assert by_name['lines.merge_confidence'].range_text() == '(0, 1)'
    assert by_name['map_frame'].range_text() == 'not empty'
    # Every bound the table shows is one the configuration accepts or refuses as shown (the
    # new-landmark confidence must also stay >= the gate's: not a bound of its own).
    for param in params.PARAMETERS:
        if param.value_type is not float or param.name == 'ekf.new_landmark_confidence':
            continue
        for bound, is_open in ((param.minimum, param.minimum_open),
                               (param.maximum, param.maximum_open)):
            if bound is None:
                continue
            values = {param.name: bound}
            if param.name == 'ekf.gate_confidence':
                values['ekf.new_landmark_confidence'] = 0.999999999
            if is_open:
                with pytest.raises(params.ParameterError):
                    params.build_config(values)
            else:
                params.build_config(values)


def test_unreachable_candidate_confirmations_are_refused():
    """12 confirmations with the default 10-scan candidate age would never map a line."""
    with pytest.raises(params.ParameterError, match=r'candidate_confirmations must be <= '
                       r'candidate_max_age \+ 1 \(11\)'):
        params.build_config({'ekf.candidate_confirmations': 12})
    config = params.build_config({'ekf.candidate_confirmations': 12, 'ekf.candidate_max_age': 11})
    assert config.slam.ekf.candidate_confirmations == 12


def test_laser_yaw_is_wrapped():
    """3.1416 (a backwards laser, rounded up past π) is taken, as yaw 3.1416 − 2π."""
    config = params.build_config({'laser_yaw': 3.1416})
    assert config.slam.ekf.laser_mount[2] == pytest.approx(3.1416 - 2.0 * math.pi)
    assert params.build_config({'laser_yaw': -math.pi}).slam.ekf.laser_mount[2] \
        == pytest.approx(math.pi)


# Plain values whose type YAML and rcl disagree on (rcl: strtol, then strtod, its own bools),
# with some they agree on; quoted ones stay strings in both.
RCL_SCALARS = ['2e-3', '1E5', '3e2', '-.5', '+.5e1', '5.', '0x1p3', 'inf', '-inf', 'Infinity',
               'NaN', '.inf', '-.inf', '.nan', '1e400', '1e-400', '1e-310', '0.000e-500',
               '99999999999999999999', '010', '08', '0x10', '-0x10', '0b11', '0o17', '1_000',
               '+3', '-0', 'y', 'n', 'on', 'Off', 'NO', 'True', 'tRue', '1e', '12abc', '1,5',
               '"2e-3"', "'7'", '[1.5, 2e-3]', '[true, n]', '[1, 2]']


def _same_value(a, b) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return type(a) is type(b) and a == b


@pytest.mark.ros
def test_values_are_typed_as_rclpy_types_them(tmp_path):
    """A params file and -p values read as the node reads them: '2e-3' is a double, not text."""
    rclpy = pytest.importorskip('rclpy')
    from rclpy.context import Context
    path = tmp_path / 'p.yaml'
    path.write_text('ekf_slam:\n  ros__parameters:\n' + ''.join(
        f'    v{i}: {text}\n' for i, text in enumerate(RCL_SCALARS)))
    overrides = [f'w{i}:={text.strip(chr(34))}' for i, text in enumerate(RCL_SCALARS)]
    context = Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file', str(path)]
               + [arg for item in overrides for arg in ('-p', item)])
    try:
        node = rclpy.create_node(params.NODE_NAME, context=context,
                                 automatically_declare_parameters_from_overrides=True)
        from_file = {f'v{i}': node.get_parameter(f'v{i}').value
                     for i in range(len(RCL_SCALARS))}
        names = [item.partition(':=')[0] for item in overrides]
        from_overrides = {name: node.get_parameter(name).value for name in names}
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    read = params.load_params_file(path)
    for i, text in enumerate(RCL_SCALARS):
        assert _same_value(read[f'v{i}'], from_file[f'v{i}']), (text, read[f'v{i}'])
    for item in overrides:
        name, value = params.parse_override(item)
        assert _same_value(value, from_overrides[name]), (item, value)


def test_a_number_in_exponent_form_is_a_number(tmp_path):
    """The replay takes motion_noise_k: 2e-3 and -p ekf.line_noise_r:=3E-2 as the node does."""
    from ekf_slam_ros import replay
    path = tmp_path / 'p.yaml'
    path.write_text('ekf_slam:\n  ros__parameters:\n    motion_noise_k: 2e-3\n'
                    "    scan_topic: '1e3'\n")
    values = replay.load_values(path, replay.parse_overrides(['ekf.line_noise_r:=3E-2']))
    cfg = params.build_config(values)
    assert cfg.slam.ekf.motion_noise_k == 0.002
    assert cfg.slam.ekf.line_noise_r == 0.03
    assert cfg.scan_topic == '1e3'
    assert params.rcl_scalar('1_000') == '1_000'            # YAML: 1000; rcl: a string
    with pytest.raises(params.ParameterError, match='wheel_radius'):
        params.build_config({**values, 'wheel_radius': params.rcl_scalar('1e400')})
