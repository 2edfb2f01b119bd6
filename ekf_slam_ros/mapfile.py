# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Line maps on disk: a versioned YAML file, written atomically.

The file holds ``version`` (:data:`MAP_FORMAT_VERSION`), ``format`` (:data:`MAP_FORMAT`) and
``map``, the dict of the filter's ``to_map_dict()``, which ``load_map_dict()`` takes back. The
map's ``frame`` is the ``map_frame`` it was built in; a map is loaded only into that frame
(version 1 files wrote ``map`` whatever the frame, so theirs is not checked). A save
writes a temporary file in the target's folder and renames it over the target, so a reader (or a
crash) never sees half a map.
"""

from __future__ import annotations

from collections.abc import Mapping
import itertools
import math
import os
from pathlib import Path
import tempfile
from typing import Any

import numpy as np
import yaml

# libyaml's safe loader and dumper when present (30x faster on large maps), else pure Python.
_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)

FULL_COVARIANCE_MAX_LANDMARKS = 200
"""Above this many landmarks a map file keeps each landmark's 2×2 covariance, not the full
block (1000 landmarks would be 4 million numbers)."""

MAP_FORMAT = 'ekf_slam_ros line map'
"""Value of the ``format`` key."""

MAP_FORMAT_VERSION = 2
"""Version written by :func:`save_map`: 2 records the real map frame."""

READABLE_VERSIONS = (1, 2)
"""Versions :func:`load_map` reads (1: the same content, its ``frame`` always 'map')."""


def _plain(value: Any) -> Any:
    """Convert numpy arrays and scalars (recursively) to plain lists, floats and ints."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _float_text(value: float) -> str:
    """
    YAML text of a finite float that a YAML 1.1 loader reads back as the same float.

    ``repr`` gives the shortest text that round-trips; YAML 1.1 takes ``1e-07`` for a string
    (its floats need a dot), so a mantissa without one gets ``.0``, as PyYAML writes it.
    """
    text = repr(value)
    if '.' not in text and 'e' in text:
        text = text.replace('e', '.0e')
    return text


def _float_rows(value: Any) -> list[list[float]] | None:
    """
    Return the rows of ``value`` if it is a matrix of finite floats, else None.

    A non-empty 2-D float ndarray, or a non-empty list (or tuple) of lists (or tuples) of
    floats, all finite; anything else (integers, bools, strings, .inf, masked or object
    arrays, an empty matrix) gives None and is left to the YAML dumper.
    """
    if type(value) is np.ndarray:
        if value.dtype.kind != 'f' or value.ndim != 2 or not value.size:
            return None
        rows = value.tolist()
    elif (isinstance(value, (list, tuple)) and value
          and all(type(row) in (list, tuple) for row in value)):
        rows = list(value)
    else:
        return None
    # Two passes over all the numbers, each in C (map, set, all): 160 000 at 200 landmarks.
    if not set(map(type, itertools.chain.from_iterable(rows))) <= {float}:
        return None
    return rows if all(map(math.isfinite, itertools.chain.from_iterable(rows))) else None


def _matrix_text(rows: list[list[float]], indent: str) -> str:
    """Write a matrix as a YAML block sequence of flow rows (``- [a, b, ...]``) at ``indent``."""
    return ''.join([f'{indent}- [{", ".join(map(_float_text, row))}]\n' for row in rows])


def dump_map(map_dict: Mapping[str, Any]) -> str:
    """
    Render a map dict as the YAML text of a map file.

    The full landmark covariance (2m × 2m, up to 160 000 numbers at 200 landmarks) is written
    row by row as text, after the rest, which goes through the YAML dumper: number by number,
    that dumper took 1 s for it, while the node's executor waited. The text is what the
    dumper writes, except for the line breaks within a row (and the covariance comes last in
    ``map``), and loads back to the same floats.

    Parameters
    ----------
    map_dict : Mapping
        The filter's ``to_map_dict()``; numpy arrays are written as nested lists.

    Returns
    -------
    str
        The YAML text.

    """
    content = dict(map_dict)
    rows = _float_rows(content.get('covariance'))
    if rows is not None:
        del content['covariance']
    content = _plain(content)
    # The text continues ``map`` (the document's last key) only if the dumper writes it as a
    # block mapping: a mapping of scalars alone it writes in flow style, {a: 1}.
    if rows is not None and not any(isinstance(v, (list, dict)) for v in content.values()):
        content['covariance'] = rows
        rows = None
    document = {'version': MAP_FORMAT_VERSION, 'format': MAP_FORMAT, 'map': content}
    text = yaml.dump(document, Dumper=_DUMPER, sort_keys=False, default_flow_style=None,
                     allow_unicode=True)
    if rows is None:
        return text
    return f'{text}  covariance:\n{_matrix_text(rows, "  ")}'


def save_map(path: str | os.PathLike, map_dict: Mapping[str, Any]) -> Path:
    """
    Write a map file atomically (temporary file in the same folder, then ``os.replace``).

    Parameters
    ----------
    path : str or PathLike
        Target file; its folder is created when missing.
    map_dict : Mapping
        The filter's ``to_map_dict()``.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    OSError
        The folder cannot be created or written; the target is left untouched.

    """
    target = Path(path).expanduser()
    text = dump_map(map_dict)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f'.{target.name}.', suffix='.tmp',
                                    dir=str(target.parent))
    try:
        with os.fdopen(fd, 'w', encoding='utf-8') as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)
        os.replace(tmp_name, target)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    return target


def load_map(path: str | os.PathLike, *, frame: str | None = None) -> dict[str, Any]:
    """
    Read a map file written by :func:`save_map`.

    Parameters
    ----------
    path : str or PathLike
        The file.
    frame : str, optional
        The map frame it is loaded into (``map_frame``): a map of another frame is refused. A
        map without a ``frame`` key, or of version 1, fits any frame. None: not checked.

    Returns
    -------
    dict
        The map dict, for the filter's ``load_map_dict()``.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        The file is not valid YAML, is not a map file, has another format version or is in
        another frame than ``frame``; the message names the file and what was expected.

    """
    source = Path(path).expanduser()
    text = source.read_text(encoding='utf-8')
    try:
        document = yaml.load(text, Loader=_LOADER)  # safe loader: plain data only
    except yaml.YAMLError as err:
        raise ValueError(f'map file {str(source)!r} is not valid YAML: {err}') from err
    if not isinstance(document, dict) or 'version' not in document:
        raise ValueError(f'map file {str(source)!r} is not an ekf_slam_ros map (expected a '
                         f'mapping with a version key, version {MAP_FORMAT_VERSION})')
    version = document['version']
    if version not in READABLE_VERSIONS:
        raise ValueError(f'map file {str(source)!r} has format version {version!r}; this '
                         f'ekf_slam_ros reads versions {", ".join(map(str, READABLE_VERSIONS))}')
    if document.get('format', MAP_FORMAT) != MAP_FORMAT:
        raise ValueError(f'map file {str(source)!r} has format {document.get("format")!r}, '
                         f'expected {MAP_FORMAT!r}')
    content = document.get('map')
    if not isinstance(content, dict):
        raise ValueError(f'map file {str(source)!r} has no map mapping (got '
                         f'{type(content).__name__})')
    found = content.get('frame')
    if version == 1:
        found = None                        # written as 'map' whatever the map frame was
    if frame is not None and found is not None and found != frame:
        raise ValueError(f'map file {str(source)!r} is a map in frame {found!r}, expected '
                         f'{frame!r} (the map_frame it is loaded into)')
    return content


def filter_map_dict(filt: Any, *, frame: str = 'map') -> dict[str, Any]:
    """
    Return the map dict of a filter as it goes into a map file.

    Parameters
    ----------
    filt : EkfSlam
        The filter.
    frame : str
        The map frame of its estimate (``map_frame``), written as the map's ``frame``.

    Returns
    -------
    dict
        ``filt.to_map_dict()``, with the full landmark covariance only up to
        :data:`FULL_COVARIANCE_MAX_LANDMARKS` landmarks.

    """
    return filt.to_map_dict(
        full_covariance=filt.num_landmarks <= FULL_COVARIANCE_MAX_LANDMARKS, frame=frame)
