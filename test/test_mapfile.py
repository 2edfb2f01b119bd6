# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""Tests of the map file: round trip, atomic replacement, refusal of corrupt or foreign files."""

from __future__ import annotations

import os

from ekf_slam_ros import mapfile
import numpy as np
import pytest
import yaml


def sample_map() -> dict:
    return {
        'landmarks': np.array([[0.1, 2.0], [1.6, 3.5]]),
        'covariance': np.eye(4) * 0.01,
        'ids': np.array([3, 8]),
        'next_id': np.int64(9),
        'extents': [(-1.0, 2.0), (0.5, 1.5)],
        'mode': 'mapping',
    }


def test_round_trip_plain_values(tmp_path):
    path = tmp_path / 'maps' / 'room.yaml'
    written = mapfile.save_map(path, sample_map())
    assert written == path and path.is_file()
    document = yaml.safe_load(path.read_text())
    assert document['version'] == mapfile.MAP_FORMAT_VERSION
    back = mapfile.load_map(path)
    assert back['landmarks'] == [[0.1, 2.0], [1.6, 3.5]]
    np.testing.assert_allclose(back['covariance'], np.eye(4) * 0.01)
    assert back['ids'] == [3, 8] and back['next_id'] == 9 and isinstance(back['next_id'], int)
    assert back['extents'] == [[-1.0, 2.0], [0.5, 1.5]]
    assert back['mode'] == 'mapping'
    assert [p.name for p in path.parent.iterdir()] == ['room.yaml']


def test_failed_replace_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / 'map.yaml'
    mapfile.save_map(path, {'landmarks': [[0.0, 1.0]]})
    before = path.read_text()

    def broken_replace(src, dst):
        raise OSError('disk full')

    monkeypatch.setattr(os, 'replace', broken_replace)
    with pytest.raises(OSError, match='disk full'):
        mapfile.save_map(path, {'landmarks': [[0.5, 2.0]]})
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ['map.yaml']


def test_saved_file_is_world_readable_per_umask(tmp_path):
    path = mapfile.save_map(tmp_path / 'm.yaml', {'a': 1})
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~umask)


@pytest.mark.parametrize('text, words', [
    ('version: 1\nmap: [unclosed\n', 'not valid YAML'),
    ('- just\n- a list\n', 'not an ekf_slam_ros map'),
    ('landmarks: []\n', 'version key'),
    ('version: 9\nformat: ekf_slam_ros line map\nmap: {}\n', 'format version 9'),
    ('version: 1\nformat: something else\nmap: {}\n', "expected 'ekf_slam_ros line map'"),
    ('version: 1\nformat: ekf_slam_ros line map\nmap: 3\n', 'no map mapping'),
])
def test_refuses_bad_files(tmp_path, text, words):
    path = tmp_path / 'bad.yaml'
    path.write_text(text)
    with pytest.raises(ValueError, match=words) as info:
        mapfile.load_map(path)
    assert str(path) in str(info.value)


def test_missing_file():
    with pytest.raises(FileNotFoundError):
        mapfile.load_map('/nonexistent/dir/map.yaml')


def test_the_map_frame_is_written_and_checked_on_loading(tmp_path):
    """A map says the map_frame it was built in; loading it into another frame is refused."""
    ekf = pytest.importorskip('ekf_slam_ros.core.ekf')
    filt = ekf.EkfSlam(ekf.EkfConfig())
    assert mapfile.filter_map_dict(filt)['frame'] == 'map'
    path = mapfile.save_map(tmp_path / 'world.yaml',
                            mapfile.filter_map_dict(filt, frame='world'))
    assert yaml.safe_load(path.read_text())['map']['frame'] == 'world'
    assert mapfile.load_map(path, frame='world')['frame'] == 'world'
    assert mapfile.load_map(path)['frame'] == 'world'        # no frame given: not checked
    with pytest.raises(ValueError, match="in frame 'world', expected 'map'") as info:
        mapfile.load_map(path, frame='map')
    assert str(path) in str(info.value)
    # A map without a frame key (written by hand) fits any frame.
    mapfile.save_map(path, {'version': 1, 'landmarks': []})
    assert mapfile.load_map(path, frame='map') == {'version': 1, 'landmarks': []}
    # Version 1 files said frame 'map' whatever the map_frame: theirs is not held against them.
    document = yaml.safe_load(path.read_text())
    document.update(version=1, map={'version': 1, 'frame': 'map', 'landmarks': []})
    path.write_text(yaml.safe_dump(document))
    assert mapfile.load_map(path, frame='world')['frame'] == 'map'
    document['version'] = 3
    path.write_text(yaml.safe_dump(document))
    with pytest.raises(ValueError, match='format version 3; this ekf_slam_ros reads versions 1'):
        mapfile.load_map(path)


def test_filter_map_round_trip(tmp_path):
    ekf = pytest.importorskip('ekf_slam_ros.core.ekf')
    source = ekf.EkfSlam(ekf.EkfConfig())
    cov = [[1e-4, 2e-5], [2e-5, 4e-4]]
    source.load_map_dict({
        'version': 1, 'frame': 'map', 'next_id': 12,
        'landmarks': [{'id': 4, 'alpha': 0.1, 'r': 2.0, 'extent': [-1.0, 2.5], 'cov': cov},
                      {'id': 11, 'alpha': -1.5, 'r': 1.5, 'extent': [0.0, 3.0], 'cov': cov}]})
    original = source.to_map_dict()
    path = mapfile.save_map(tmp_path / 'f.yaml', original)
    restored = ekf.EkfSlam(ekf.EkfConfig())
    restored.load_map_dict(mapfile.load_map(path))
    assert restored.landmark_ids.tolist() == [4, 11]
    np.testing.assert_allclose(restored.landmarks, source.landmarks)
    np.testing.assert_allclose(restored.extents, source.extents)
    again = restored.to_map_dict()
    assert again['next_id'] == original['next_id'] == 12
    np.testing.assert_allclose(again['covariance'], original['covariance'])


def _dumper_text(map_dict: dict, *, wrap: bool = False) -> str:
    """Render the map file as the YAML dumper alone writes it (number by number)."""
    document = {'version': mapfile.MAP_FORMAT_VERSION, 'format': mapfile.MAP_FORMAT,
                'map': mapfile._plain(map_dict)}
    return yaml.dump(document, Dumper=mapfile._DUMPER, sort_keys=False,
                     default_flow_style=None, allow_unicode=True,
                     width=None if wrap else 10 ** 9)


# Floats whose shortest text has no dot (1e-07 is a string to YAML 1.1), subnormals, the
# extremes, a negative zero, integers and values that print with 17 digits.
AWKWARD = [1e-07, -1e+16, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e+308, -0.0,
           0.0, 3.0, -12345678901234567.0, 0.1 + 0.2, 1 / 3, 1e22, 123456789.0, 1e-5]


@pytest.mark.parametrize('loader', [getattr(yaml, 'CSafeLoader', yaml.SafeLoader),
                                    yaml.SafeLoader])
def test_the_covariance_text_is_the_dumpers_and_loads_to_the_same_floats(loader):
    rng = np.random.default_rng(5)
    m = 7
    X = rng.normal(size=(2 * m, 2 * m)) * np.logspace(-9, 3, 2 * m)
    covariance = X @ X.T
    covariance.flat[:len(AWKWARD)] = AWKWARD
    d = {'version': 1, 'frame': 'map', 'next_id': m,
         'landmarks': [{'id': j, 'alpha': 0.1 * j, 'r': 1.0 + j, 'extent': [-1.0, 1.0],
                        'cov': [[1e-4, 0.0], [0.0, 1e-4]]} for j in range(m)],
         'covariance': covariance}
    text = mapfile.dump_map(d)
    # The dumper's own text, but for its line breaks inside the long rows.
    assert text == _dumper_text(d)
    back = yaml.load(text, Loader=loader)['map']
    np.testing.assert_array_equal(np.array(back['covariance']), covariance)
    assert np.signbit(back['covariance'][0][5])                  # -0.0 stays negative
    assert all(type(v) is float for row in back['covariance'] for v in row)
    assert back['landmarks'] == mapfile._plain(d['landmarks'])


@pytest.mark.parametrize('covariance', [
    [[float('inf'), 0.0], [0.0, 1.0]],          # not finite: .inf is the dumper's to write
    [],                                          # empty
    None,                                        # written as null, as before
    [[1.0, 2.0], [3.0]],                         # ragged, and not all rows floats below
    [[1, 2], [2, 5]],                            # integers stay integers
    [[1.0, 2], [2, 5.0]],
    [[True, 0.0], [0.0, 1.0]],                   # a bool stays a bool
    [['1.0', 0.0], [0.0, 1.0]],                  # a string stays a string
    [[10 ** 400, 0.0], [0.0, 1.0]],              # an int no float can hold
    np.array([[1, 2], [2, 5]]),                  # an integer array
    np.ma.masked_array([[1.0, 2.0], [2.0, 5.0]], mask=[[0, 1], [1, 0]]),
])
def test_a_covariance_the_text_cannot_write_goes_through_the_dumper(covariance):
    d = {'next_id': 1, 'landmarks': [{'id': 0}], 'covariance': covariance}
    if isinstance(covariance, np.ma.MaskedArray):
        # The dumper writes the masked entries as null (``_plain`` takes tolist()).
        assert mapfile.dump_map(d) == _dumper_text({**d, 'covariance': covariance.tolist()},
                                                   wrap=True)
    else:
        # The dumper's text itself, its long lines wrapped as it wraps them.
        assert mapfile.dump_map(d) == _dumper_text(d, wrap=True)


def test_a_ragged_list_of_floats_is_written_as_the_dumper_writes_it():
    d = {'next_id': 1, 'landmarks': [{'id': 0}], 'covariance': [[1.0, 2.5], [3.0], []]}
    text = mapfile.dump_map(d)
    assert text == _dumper_text(d)
    assert yaml.safe_load(text)['map']['covariance'] == [[1.0, 2.5], [3.0], []]


def test_a_covariance_after_a_flow_mapping_goes_through_the_dumper():
    # Alone with scalars the map is dumped as {next_id: 1}: no line can continue it.
    d = {'next_id': 1, 'covariance': [[1.0, 0.5], [0.5, 2.0]]}
    assert yaml.safe_load(mapfile.dump_map(d))['map'] == d
