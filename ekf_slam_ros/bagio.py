# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Small rosbag2 helpers on top of rosbags: a writer with monotonic record times, message builders.

No rclpy and no DDS: bags are written and read with the pure-Python ``rosbags`` library and its
ROS 2 Jazzy typestore, so the importers, the replay and the tests work without a ROS install.

:func:`open_bag` is the one way bags are opened (the replay, :func:`read_messages` and
``ekf_slam_eval`` use it): a folder with ``metadata.yaml``, a folder without it, or a bare
``.mcap`` / ``.db3`` file, and a damaged bag through :class:`SalvageReader`. Messages of a bag
recorded with ``--compression-mode message`` (each payload a zstd frame) are given decompressed
whichever way the bag is read.

Two clocks are kept apart:

- the **header stamp** of a message is the sensor's own clock, written exactly as recorded
  (a log whose stamps go backwards keeps them backwards);
- the **record (log) time** of a message in the bag must not decrease, or players and readers
  reorder the messages. :class:`BagWriter` gives each message
  ``max(header stamp, previous record time + 1 ns)``: equal to the header stamp while the log
  runs forward, just after the previous message when the log jumps back, and strictly
  increasing, so the bag's order is the log's line order under any sort.
"""

from __future__ import annotations

from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass
import logging
import math
import os
from pathlib import Path
import shutil
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from rosbags.interfaces import (Connection, ConnectionExtRosbag2, MessageDefinition,
                                MessageDefinitionFormat)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from rosbags.typesys.store import Typestore

LOG = logging.getLogger('ekf_slam_ros.bagio')

STORAGES = ('mcap', 'sqlite3')
"""Storage plugins a bag can be written with."""

BAG_FILE_SUFFIXES = ('.mcap', '.db3')
"""Suffixes of the storage files of a bag (mcap, sqlite3): a bag can be given as one of them."""

BAG_COMPRESSED_SUFFIXES = ('.mcap.zstd', '.db3.zstd')
"""Suffixes of storage files that ``--compression-mode file`` compressed whole."""

BAG_VERSION = 8
"""rosbag2 metadata version written (8: read by ROS 2 Jazzy and later, and by rosbags)."""

_TYPESTORE: Typestore | None = None


class BagError(RuntimeError):
    """A bag cannot be opened at all (missing, no storage file, nothing readable)."""


def typestore() -> Typestore:
    """Return the ROS 2 Jazzy message type store, built on first use."""
    global _TYPESTORE
    if _TYPESTORE is None:
        store = getattr(Stores, 'ROS2_JAZZY', None) or Stores.ROS2_HUMBLE
        _TYPESTORE = get_typestore(store)
    return _TYPESTORE


def stamp_to_ns(stamp: float, *, resolution_ns: int = 1) -> int:
    """
    Convert a stamp in seconds to integer nanoseconds, rounded to ``resolution_ns``.

    Parameters
    ----------
    stamp : float
        Stamp (s); must be finite and non-negative (a ROS Time is unsigned).
    resolution_ns : int, keyword-only
        Resolution (ns) of the source clock; 1000 for the µs stamps of the logs, which removes
        the float64 noise below a microsecond of epoch stamps.

    Returns
    -------
    int
        The stamp (ns).

    """
    if not math.isfinite(stamp) or stamp < 0.0:
        raise ValueError(f'a stamp must be finite and >= 0 s, got {stamp!r}')
    return int(round(stamp * (1e9 / resolution_ns))) * resolution_ns


def ns_to_sec(ns: int) -> float:
    """Return a nanosecond stamp in seconds."""
    return ns * 1e-9


def header(stamp_ns: int, frame_id: str) -> Any:
    """Return a ``std_msgs/msg/Header`` with the stamp (ns) and frame."""
    types = typestore().types
    time = types['builtin_interfaces/msg/Time'](sec=stamp_ns // 1_000_000_000,
                                                nanosec=stamp_ns % 1_000_000_000)
    return types['std_msgs/msg/Header'](stamp=time, frame_id=frame_id)


def header_ns(msg: Any) -> int:
    """Return the header stamp (ns) of a message."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


@dataclass(frozen=True)
class ScanGeometry:
    """
    The fixed geometry of a laser's scans.

    Parameters
    ----------
    angle_min : float
        Angle (rad) of the first beam in the laser frame, counter-clockwise from x forward.
    angle_increment : float
        Angle (rad) between beams.
    n_beams : int
        Number of beams.
    range_min, range_max : float
        Valid range interval (m); REP-117: a range above ``range_max`` (+inf) is no return.
    scan_time : float
        Time (s) between scans.
    time_increment : float
        Time (s) between beams within a scan.

    """

    angle_min: float
    angle_increment: float
    n_beams: int
    range_min: float
    range_max: float
    scan_time: float
    time_increment: float

    @property
    def angle_max(self) -> float:
        """Return the angle (rad) of the last beam."""
        return self.angle_min + (self.n_beams - 1) * self.angle_increment


def laser_scan(stamp_ns: int, frame_id: str, geometry: ScanGeometry,
               ranges: np.ndarray) -> Any:
    """
    Build a ``sensor_msgs/msg/LaserScan``.

    Parameters
    ----------
    stamp_ns : int
        Header stamp (ns): the time of the first beam.
    frame_id : str
        Laser frame.
    geometry : ScanGeometry
        Angles, range limits and timing.
    ranges : (n_beams,) ndarray
        Ranges (m); +inf for no return.

    """
    ranges = np.asarray(ranges, dtype=np.float32).reshape(-1)
    if ranges.shape[0] != geometry.n_beams:
        raise ValueError(f'expected {geometry.n_beams} ranges, got {ranges.shape[0]}')
    return typestore().types['sensor_msgs/msg/LaserScan'](
        header=header(stamp_ns, frame_id), angle_min=float(geometry.angle_min),
        angle_max=float(geometry.angle_max), angle_increment=float(geometry.angle_increment),
        time_increment=float(geometry.time_increment), scan_time=float(geometry.scan_time),
        range_min=float(geometry.range_min), range_max=float(geometry.range_max),
        ranges=ranges, intensities=np.zeros(0, dtype=np.float32))


def odometry(stamp_ns: int, frame_id: str, child_frame_id: str, pose: np.ndarray, *,
             twist: np.ndarray | None = None) -> Any:
    """
    Build a planar ``nav_msgs/msg/Odometry``.

    Covariances are left zero: the logs carry none, and the filter applies its own motion
    noise rather than trusting a message's covariance.

    Parameters
    ----------
    stamp_ns : int
        Header stamp (ns).
    frame_id, child_frame_id : str
        Fixed frame of the pose and the robot's body frame.
    pose : (3,) array_like
        [x m, y m, θ rad] of the body in ``frame_id``.
    twist : (3,) array_like, optional
        [v_x m/s, v_y m/s, ω rad/s] in the body frame; zero when omitted.

    """
    types = typestore().types
    x, y, theta = (float(v) for v in pose)
    vx, vy, wz = (0.0, 0.0, 0.0) if twist is None else (float(v) for v in twist)
    position = types['geometry_msgs/msg/Point'](x=x, y=y, z=0.0)
    orientation = types['geometry_msgs/msg/Quaternion'](
        x=0.0, y=0.0, z=math.sin(0.5 * theta), w=math.cos(0.5 * theta))
    vector = types['geometry_msgs/msg/Vector3']
    return types['nav_msgs/msg/Odometry'](
        header=header(stamp_ns, frame_id), child_frame_id=child_frame_id,
        pose=types['geometry_msgs/msg/PoseWithCovariance'](
            pose=types['geometry_msgs/msg/Pose'](position=position, orientation=orientation),
            covariance=np.zeros(36)),
        twist=types['geometry_msgs/msg/TwistWithCovariance'](
            twist=types['geometry_msgs/msg/Twist'](linear=vector(x=vx, y=vy, z=0.0),
                                                   angular=vector(x=0.0, y=0.0, z=wz)),
            covariance=np.zeros(36)))


def joint_state(stamp_ns: int, names: Sequence[str], positions: np.ndarray) -> Any:
    """
    Build a ``sensor_msgs/msg/JointState`` with positions only.

    Parameters
    ----------
    stamp_ns : int
        Header stamp (ns).
    names : sequence of str
        Joint names.
    positions : (len(names),) array_like
        Joint positions (rad), cumulative wheel angles here.

    """
    positions = np.asarray(positions, dtype=np.float64).reshape(-1)
    if positions.shape[0] != len(names):
        raise ValueError(f'{len(names)} joint names but {positions.shape[0]} positions')
    return typestore().types['sensor_msgs/msg/JointState'](
        header=header(stamp_ns, ''), name=list(names), position=positions,
        velocity=np.zeros(0), effort=np.zeros(0))


def pose_from_odometry(msg: Any) -> np.ndarray:
    """Return [x m, y m, θ rad] of a (planar) ``nav_msgs/msg/Odometry`` or pose message."""
    pose = msg.pose.pose
    q = pose.orientation
    yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), q.w * q.w + q.x * q.x - q.y * q.y - q.z * q.z)
    return np.array([pose.position.x, pose.position.y, yaw])


class BagWriter:
    """
    A rosbag2 writer with strictly increasing record times (see the module docstring).

    Use as a context manager; topics are declared on first write.

    Parameters
    ----------
    path : str or Path
        Bag folder to create; it must not exist unless ``overwrite``.
    storage : str, keyword-only
        ``'mcap'`` (default) or ``'sqlite3'``.
    overwrite : bool, keyword-only
        Replace an existing bag folder (only a folder holding ``metadata.yaml``, or an empty one).
    compress : bool, keyword-only
        mcap only: zstd-compress the chunks (the storage-level compression that rosbag2's mcap
        plugin reads transparently). Default True.
    custom_data : mapping of str to str, keyword-only
        Key/value pairs for the ``custom_data`` of ``metadata.yaml`` (provenance, robot
        geometry).

    """

    def __init__(self, path: str | Path, *, storage: str = 'mcap', overwrite: bool = False,
                 compress: bool = True, custom_data: Mapping[str, str] | None = None) -> None:
        """Prepare the writer; nothing is created before entering the context."""
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {STORAGES}, got {storage!r}')
        self.path = Path(path)
        if self.path.exists():
            is_bag = (self.path / 'metadata.yaml').is_file()
            is_empty = self.path.is_dir() and not any(self.path.iterdir())
            if overwrite and not (is_bag or is_empty):
                raise FileExistsError(f'{self.path} exists and is not a rosbag2 folder; '
                                      'not overwriting it')
            if not overwrite:
                raise FileExistsError(f'output {self.path} exists; remove it or overwrite it')
        # The bag is written under a staging folder and moved to ``path`` when complete: an
        # import that fails leaves no bag that looks whole, and an overwritten one is kept.
        self._stage = self.path.parent / f'.{self.path.name}.partial'
        if self._stage.exists():
            shutil.rmtree(self._stage)
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self._writer = Writer(self._stage / self.path.name, version=BAG_VERSION,
                              storage_plugin=plugin)
        if compress and storage == 'mcap':
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(str(key), str(value))
        self._connections: dict[str, Any] = {}
        self._last_ns = -1
        self.counts: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        """Open the bag."""
        self._stage.mkdir(parents=True)
        self._writer.open()
        return self

    def __exit__(self, exc_type: Any, *exc: object) -> None:
        """Close the bag (writes metadata.yaml) and move it in place, or drop it on an error."""
        try:
            self._writer.close()
            if exc_type is None:
                if self.path.exists():
                    shutil.rmtree(self.path)
                os.replace(self._stage / self.path.name, self.path)
        finally:
            shutil.rmtree(self._stage, ignore_errors=True)

    def write(self, topic: str, msg: Any, stamp_ns: int | None = None) -> int:
        """
        Serialise and write a message; return its record time (ns).

        Parameters
        ----------
        topic : str
            Topic name.
        msg : rosbags message
            The message; its type names the connection.
        stamp_ns : int, optional
            Wanted record time (ns); the header stamp when omitted. Raised to the previous
            record time + 1 ns when smaller.

        """
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(
                topic, msg.__msgtype__, typestore=typestore())
            self.counts[topic] = 0
        wanted = header_ns(msg) if stamp_ns is None else int(stamp_ns)
        record_ns = max(wanted, self._last_ns + 1)
        self._writer.write(self._connections[topic], record_ns,
                           typestore().serialize_cdr(msg, msg.__msgtype__))
        self._last_ns = record_ns
        self.counts[topic] += 1
        return record_ns


def open_bag(path: str | Path, *, shown_as: str | Path | None = None,
             without_metadata: str | None = None) -> tuple[Any, str | None]:
    """
    Open a rosbag2 bag (folder with ``metadata.yaml``, or a bare ``.mcap`` / ``.db3`` file).

    A folder without ``metadata.yaml`` (a recording cut off before it was written) is read
    through its storage files. A bag the regular reader cannot open is read with
    :class:`SalvageReader`, which recovers the messages before the damage.

    Parameters
    ----------
    path : str or Path
        The bag.
    shown_as : str or Path, optional
        The bag to name in messages (the recording, when ``path`` is a temporary copy of it).
    without_metadata : str, optional
        Why the copy ``path`` has no ``metadata.yaml`` where the recording has one (already
        said): named in the damage message instead of "no metadata.yaml".

    Returns
    -------
    reader : Reader or SalvageReader
        The open reader (a storage file read alone: a Reader wrapped to decompress the payloads
        of per-message compression).
    damage : str or None
        What was wrong with the bag when it had to be salvaged, else None.

    Raises
    ------
    BagError
        When the bag does not exist or nothing at all can be read from it, with the reason.

    """
    path = Path(path)
    name = path if shown_as is None else shown_as
    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    files = _storage_files(path)
    compressed = _compressed_files(path)
    unlisted = _unlisted_files(path, files + compressed)
    if compressed and (unlisted or path.is_file() or not (path / 'metadata.yaml').exists()) \
            or (unlisted and shown_as is None):
        return _open_without_metadata(path, files, compressed, unlisted)
    logs = [f for f in files if _wal_of(f) is not None]
    if logs:
        return _open_with_wal(path, logs)
    target: Path | None = path
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        if not files:
            raise BagError(f'bag folder {name} has no metadata.yaml and no storage file '
                           '(.mcap/.db3)')
        if without_metadata is None:
            LOG.warning('bag folder %s has no metadata.yaml; reading %s directly', name,
                        ', '.join(f.name for f in files))
        target = files[0] if len(files) == 1 else None
    error: Exception | None = None
    if target is not None:
        try:
            reader = Reader(target)
            reader.open()
        except Exception as err:  # noqa: B902 - any storage failure means "cannot open"
            error = err
        else:
            # rosbags decompresses compression_mode message itself when metadata.yaml says so;
            # a storage file read alone does not say it.
            return (reader if target.is_dir() else _DecompressingReader(reader)), None
    reason = f'{type(error).__name__}: {error}' if error is not None else (
        without_metadata or 'no metadata.yaml')
    if not files:
        raise BagError(f'cannot open bag {name}: {reason}')
    salvage = SalvageReader(files, message_compression=_message_compression(path))
    if not salvage.connections:
        raise BagError(f'cannot open bag {name}: {reason}'
                       + (f' ({"; ".join(salvage.problems)})' if salvage.problems else ''))
    if error is None and not salvage.problems:
        return salvage, None
    return salvage, (f'bag {name} is damaged ({reason}); recovered {salvage.message_count} '
                     'messages recorded before the damage'
                     + (f': {"; ".join(salvage.problems)}' if salvage.problems else ''))


@contextmanager
def _temporary_copy(path: Path, doing: str, prefix: str) -> Iterator[Path]:
    """
    Give a new temporary folder for a copy of bag ``path``; remove it if the work fails.

    On success the folder stays (a :class:`_TemporaryCopyReader` removes it when closed). An
    ``OSError`` (no room, no permission) becomes a :class:`BagError` that names the folder.
    """
    import tempfile
    try:
        folder = Path(tempfile.mkdtemp(prefix=prefix))
    except OSError as err:
        raise BagError(f'cannot {doing} bag {path} in a temporary copy: {err}') from err
    try:
        yield folder
    except OSError as err:
        shutil.rmtree(folder, ignore_errors=True)
        raise BagError(f'cannot {doing} bag {path} in a temporary copy in {folder.parent}: '
                       f'{err}') from err
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def _compressed_files(path: Path) -> list[Path]:
    """
    Return a bag's storage files compressed whole (``--compression-mode file``: ``.zstd``).

    A ``.zstd`` beside its plain file is left out: the recorder compresses a closed split
    before it removes the plain one, so the pair is a compression cut short.
    """
    if path.is_file():
        return [path] if path.name.endswith(BAG_COMPRESSED_SUFFIXES) else []
    return sorted(f for suffix in BAG_COMPRESSED_SUFFIXES for f in path.glob(f'*{suffix}')
                  if not f.with_name(f.name[:-len('.zstd')]).exists())


def _unlisted_files(path: Path, files: Sequence[Path]) -> list[Path]:
    """Return the storage files of a bag folder that its readable ``metadata.yaml`` omits."""
    import yaml
    metadata = path / 'metadata.yaml'
    if not path.is_dir() or not metadata.is_file():
        return []
    try:
        info = yaml.safe_load(metadata.read_text(encoding='utf-8'))
        listed = {Path(str(name)).name
                  for name in info['rosbag2_bagfile_information']['relative_file_paths']}
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError):
        return []                    # damaged metadata: the regular reader says what is wrong
    return [f for f in files if f.name not in listed]


def _open_without_metadata(path: Path, files: Sequence[Path], compressed: Sequence[Path],
                           unlisted: Sequence[Path]) -> tuple[Any, str | None]:
    """
    Open a bag from all its storage files (decompressed where compressed whole), not its metadata.

    A recording with ``--compression-mode file`` compresses each split when it is closed
    (``bag_0.mcap.zstd``); the split being written when the recorder died is a plain file,
    and ``metadata.yaml`` is missing or lists the splits of an earlier moment. The bag is read
    from a temporary folder holding every split (decompressed, or linked to), without the
    metadata, as a bag whose metadata is missing.
    """
    with _temporary_copy(path, 'read', 'ekf_slam_files_') as folder:
        copy = folder / (path.name if path.is_dir() else path.name.split('.')[0])
        copy.mkdir()
        if unlisted:
            LOG.warning('bag %s: metadata.yaml does not list %s (written before the recording '
                        'ended): the bag is read from all its storage files', path,
                        ', '.join(f.name for f in unlisted))
        if compressed:
            LOG.warning('bag %s: %d storage file(s) compressed whole (--compression-mode '
                        'file) are read from a temporary decompressed copy', path,
                        len(compressed))
        zstd = _zstd()
        for file in compressed:
            target = copy / file.name[:-len('.zstd')]
            try:
                with open(file, 'rb') as source, open(target, 'wb') as out:
                    shutil.copyfileobj(zstd.ZstdFile(source), out, 1 << 20)
            except (OSError, EOFError, zstd.ZstdError) as err:
                LOG.warning('bag %s: %s does not decompress whole (%s); what does is read',
                            path, file.name, err)
        for file in files:
            if file in compressed:
                continue
            wal = _wal_of(file)
            if wal is not None:
                # Merged into a copy by the open below: the log is read too.
                shutil.copy2(file, copy / file.name)
                shutil.copy2(wal, copy / wal.name)
            else:
                (copy / file.name).symlink_to(file.resolve())
        reader, damage = open_bag(copy, shown_as=path, without_metadata=(
            'its metadata.yaml does not list every storage file' if unlisted else None))
    return _TemporaryCopyReader(reader, folder), damage


def _wal_of(file: Path) -> Path | None:
    """Return the non-empty SQLite write-ahead log beside a ``.db3`` file, or None."""
    if file.suffix != '.db3':
        return None
    wal = file.with_name(file.name + '-wal')
    return wal if wal.is_file() and wal.stat().st_size > 0 else None


class _TemporaryCopyReader:
    """A reader of a temporary copy of a bag, which it removes when closed."""

    def __init__(self, reader: Any, folder: Path) -> None:
        """Wrap the open ``reader`` of the copy in ``folder``."""
        self._reader = reader
        self._folder = folder

    def __getattr__(self, name: str) -> Any:
        """Give the wrapped reader's attribute."""
        return getattr(self._reader, name)

    def close(self) -> None:
        """Close the wrapped reader and remove the copy."""
        try:
            self._reader.close()
        finally:
            shutil.rmtree(self._folder, ignore_errors=True)


def _open_with_wal(path: Path, logs: Sequence[Path]) -> tuple[Any, str | None]:
    """
    Open a sqlite3 bag whose newest messages are still in SQLite write-ahead logs.

    rosbag2's ``resilient`` storage preset writes in SQLite's WAL mode: until the recorder
    closes the file cleanly, the messages since the last checkpoint are only in the
    ``<file>-wal`` beside it, which a reader of the ``.db3`` alone (rosbags opens it
    immutable) does not see. The bag is copied, with its logs, into a temporary folder, each
    log merged into its copy there (the recording is left as it is) and the copy read.
    """
    import sqlite3
    with _temporary_copy(path, 'merge the write-ahead logs of', 'ekf_slam_wal_') as folder:
        copy = folder / path.name
        if path.is_dir():
            copy.mkdir()
            copied = {f.name for f in logs} | {f.name + '-wal' for f in logs}
            for item in path.iterdir():
                # Not the shared-memory index of a log (-shm): SQLite rebuilds it from the log.
                if not item.is_file() or item.name.endswith('-shm'):
                    continue
                if item.name in copied or item.name == 'metadata.yaml':
                    shutil.copy2(item, copy / item.name)
                else:
                    (copy / item.name).symlink_to(item.resolve())
            copies = [copy / f.name for f in logs]
        else:
            shutil.copy2(path, copy)
            shutil.copy2(_wal_of(path), copy.with_name(copy.name + '-wal'))
            copies = [copy]
        merged = []
        for db in copies:
            try:
                con = sqlite3.connect(str(db))
                try:
                    con.execute('PRAGMA wal_checkpoint(TRUNCATE)')
                finally:
                    con.close()
                merged.append(db.name)
            except sqlite3.DatabaseError as err:
                LOG.warning('bag %s: the write-ahead log of %s could not be merged (%s); '
                            'its messages may be missing', path, db.name, err)
        if merged:
            LOG.warning('bag %s: %s had unmerged SQLite write-ahead logs (a recording with '
                        "the 'resilient' storage preset that was not closed cleanly): read "
                        'with them, from a temporary copy', path, ', '.join(merged))
        reader, damage = open_bag(copy, shown_as=path)
    return _TemporaryCopyReader(reader, folder), damage


MCAP_MAGIC = b'\x89MCAP0\r\n'
SQLITE_MAGIC = b'SQLite format 3\x00'
ZSTD_MAGIC = b'\x28\xb5\x2f\xfd'
"""First bytes of a zstd frame. A CDR payload never starts so: its encapsulation starts with 0."""


def _zstd() -> Any:
    """Return the zstd module rosbags itself uses (built in from Python 3.14)."""
    try:
        from backports import zstd
    except ImportError:  # pragma: no cover - Python 3.14 has it built in
        from compression import zstd
    return zstd


def _message_compression(path: Path) -> str | None:
    """
    Return the per-message compression format that a bag's ``metadata.yaml`` names.

    Parameters
    ----------
    path : Path
        The bag (a folder, or a storage file, which has no metadata).

    Returns
    -------
    str or None
        The ``compression_format`` (``'zstd'``) when ``compression_mode`` is ``message``; None
        when the bag says another mode, has no readable ``metadata.yaml``, or is a bare file.

    """
    import yaml
    metadata = path / 'metadata.yaml'
    if not metadata.is_file():
        return None
    try:
        info = yaml.safe_load(metadata.read_text(encoding='utf-8'))
        info = info['rosbag2_bagfile_information']
        if str(info.get('compression_mode') or '').lower() != 'message':
            return None
        return str(info.get('compression_format') or '').lower()
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None  # damaged metadata: the payloads then tell by their magic number


def _decompress(raw: bytes) -> bytes:
    """Return a payload that is a zstd frame decompressed, any other unchanged."""
    if not raw.startswith(ZSTD_MAGIC):
        return raw
    zstd = _zstd()
    try:
        return zstd.decompress(raw)
    except zstd.ZstdError:  # left as it is: the message is then reported unreadable
        return raw


class _DecompressingReader:
    """A :class:`rosbags.rosbag2.Reader` of a storage file whose payloads may be zstd frames."""

    def __init__(self, reader: Reader) -> None:
        """Wrap the open ``reader``."""
        self._reader = reader

    def __getattr__(self, name: str) -> Any:
        """Give the wrapped reader's attribute."""
        return getattr(self._reader, name)

    def messages(self, *args: Any, **kwargs: Any) -> Iterator[tuple[Connection, int, bytes]]:
        """Yield the wrapped reader's messages, a zstd-compressed payload decompressed."""
        for connection, record_ns, raw in self._reader.messages(*args, **kwargs):
            yield connection, record_ns, _decompress(raw)


class SalvageReader:
    """
    A stand-in for :class:`rosbags.rosbag2.Reader` over what is left of damaged storage files.

    A recording cut off mid-write (a full disk, a crash, a copy that stopped) cannot be opened
    by the regular readers: an MCAP file has no footer and summary, a SQLite file is shorter
    than its header says. Their beginnings are intact, though, and hold the messages recorded
    up to the damage. They are read here, in full, when the bag is opened: MCAP record by
    record (chunks decompressed, an incomplete last chunk as far as it goes), SQLite by padding
    a private copy to its announced size and reading the ``messages`` table in insertion
    order until the first missing page. Messages are then given in record-time order.

    A bag recorded with ``--compression-mode message`` holds each payload as a zstd frame; as
    rosbags' reader does for an intact bag, they are decompressed (here when the bag is opened).
    When the metadata does not say so (a bare file, a folder without ``metadata.yaml``), a
    payload is taken as compressed when it starts with the zstd magic number.

    Parameters
    ----------
    files : sequence of Path
        The storage files (``.mcap`` or ``.db3``) of the bag, in file order.
    message_compression : str or None, keyword-only
        The bag's per-message compression format from its ``metadata.yaml`` (``'zstd'``, the
        only one rosbag2 writes); None when unknown or none.

    """

    def __init__(self, files: Sequence[Path], *,
                 message_compression: str | None = None) -> None:
        """Read every message that can be recovered from ``files``."""
        self.connections: list[Connection] = []
        self.problems: list[str] = []
        self._messages: list[tuple[int, int, bytes]] = []
        by_key: dict[tuple[str, str], int] = {}
        for path in files:
            reader = _salvage_mcap if path.suffix == '.mcap' else _salvage_sqlite
            try:
                topics, rows, problem = reader(path)
            except Exception as err:  # noqa: B902 - salvage is best effort, never fatal
                topics, rows, problem = {}, [], f'unreadable ({type(err).__name__}: {err})'
            if problem:
                self.problems.append(f'{path.name}: {problem}')
            local: dict[int, int] = {}
            for key, (name, msgtype, msgdef) in topics.items():
                conn_id = by_key.setdefault((name, msgtype), len(by_key) + 1)
                local[key] = conn_id
                if conn_id > len(self.connections):
                    self.connections.append(Connection(
                        id=conn_id, topic=name, msgtype=msgtype,
                        msgdef=MessageDefinition(MessageDefinitionFormat.MSG, msgdef),
                        digest='', msgcount=0,
                        ext=ConnectionExtRosbag2(serialization_format='cdr',
                                                 offered_qos_profiles=[]),
                        owner=self))
            self._messages.extend((local[key], ns, raw) for key, ns, raw in rows
                                  if key in local)
        self._decompress_payloads(message_compression)
        self._messages.sort(key=lambda m: m[1])
        counts = Counter(m[0] for m in self._messages)
        self.connections = [c._replace(msgcount=counts.get(c.id, 0)) for c in self.connections]

    def _decompress_payloads(self, message_compression: str | None) -> None:
        """Decompress the payloads of per-message compression; note those that fail."""
        if message_compression not in (None, 'zstd'):
            self.problems.append(f'messages compressed one by one with {message_compression!r} '
                                 '(metadata.yaml); only zstd can be decompressed')
            return
        zstd = _zstd()
        failed: list[str] = []
        for k, (conn_id, record_ns, raw) in enumerate(self._messages):
            if message_compression is None and not raw.startswith(ZSTD_MAGIC):
                continue
            try:
                self._messages[k] = (conn_id, record_ns, zstd.decompress(raw))
            except zstd.ZstdError as err:  # kept as is: the message is then unreadable
                failed.append(str(err))
        if failed:
            self.problems.append(f'{len(failed)} message(s) could not be decompressed (zstd: '
                                 f'{failed[0]})')

    @property
    def duration(self) -> int:
        """Return the record-time span (ns) of the recovered messages."""
        if not self._messages:
            return 0
        return self._messages[-1][1] - self._messages[0][1]

    @property
    def message_count(self) -> int:
        """Return the number of recovered messages."""
        return len(self._messages)

    def messages(self, connections: Sequence[Connection] = ()) -> Any:
        """Yield (connection, record time ns, raw CDR) of ``connections``, in record order."""
        wanted = {c.id for c in connections} or {c.id for c in self.connections}
        by_id = {c.id: c for c in self.connections}
        for conn_id, record_ns, raw in self._messages:
            if conn_id in wanted:
                yield by_id[conn_id], record_ns, raw

    def close(self) -> None:
        """Forget the recovered messages."""
        self._messages = []


def _mcap_string(buf: memoryview, pos: int) -> tuple[str, int]:
    size = int.from_bytes(buf[pos:pos + 4], 'little')
    return bytes(buf[pos + 4:pos + 4 + size]).decode('utf-8'), pos + 4 + size


def _mcap_walk(buf: memoryview, topics: dict, rows: list, schemas: dict) -> str | None:
    """Parse MCAP records in ``buf`` until its end; return what stopped it early, if anything."""
    pos = 0
    end = len(buf)
    while pos < end:
        if pos + 9 > end:
            return f'cut off inside a record header at byte {pos}'
        opcode = buf[pos]
        size = int.from_bytes(buf[pos + 1:pos + 9], 'little')
        body = buf[pos + 9:pos + 9 + size]
        complete = pos + 9 + size <= end
        pos += 9 + size
        if opcode == 0x06:  # chunk: its records, decompressed
            problem = _mcap_chunk(body, complete, topics, rows, schemas)
            if problem or not complete:
                return problem or 'cut off inside a chunk'
            continue
        if not complete:
            return f'cut off inside a record (opcode 0x{opcode:02x})'
        if opcode == 0x03:  # schema
            key = int.from_bytes(body[0:2], 'little')
            name, at = _mcap_string(body, 2)
            _, at = _mcap_string(body, at)
            data_size = int.from_bytes(body[at:at + 4], 'little')
            schemas[key] = (name, bytes(body[at + 4:at + 4 + data_size]).decode('utf-8',
                                                                                'replace'))
        elif opcode == 0x04:  # channel
            key = int.from_bytes(body[0:2], 'little')
            schema = schemas.get(int.from_bytes(body[2:4], 'little'), ('', ''))
            topic, _ = _mcap_string(body, 4)
            topics[key] = (topic, schema[0], schema[1])
        elif opcode == 0x05:  # message
            key = int.from_bytes(body[0:2], 'little')
            log_time = int.from_bytes(body[6:14], 'little')
            rows.append((key, log_time, bytes(body[22:])))
        elif opcode in (0x02, 0x0F):  # footer, data end: the data section is over
            return None
    return None


def _mcap_chunk(body: memoryview, complete: bool, topics: dict, rows: list,
                schemas: dict) -> str | None:
    if len(body) < 32:
        return 'cut off inside a chunk header'
    compression, at = _mcap_string(body, 28)
    records_size = int.from_bytes(body[at:at + 8], 'little')
    records = bytes(body[at + 8:at + 8 + records_size])
    if compression == 'zstd':
        try:
            # A streaming decompressor gives everything before the cut of a partial frame.
            records = _zstd().ZstdDecompressor().decompress(records)
        except Exception as err:  # noqa: B902 - a damaged frame ends the salvage
            return f'chunk not decompressible ({err})'
    elif compression == 'lz4':
        if not complete:
            return 'cut off inside an lz4 chunk'
        from lz4.frame import decompress
        records = decompress(records)
    elif compression:
        return f'unknown chunk compression {compression!r}'
    inner = _mcap_walk(memoryview(records), topics, rows, schemas)
    return inner if complete else None


def _salvage_mcap(path: Path) -> tuple[dict, list, str | None]:
    data = path.read_bytes()
    if not data.startswith(MCAP_MAGIC):
        return {}, [], 'not an MCAP file (bad magic)'
    topics: dict[int, tuple[str, str, str]] = {}
    rows: list[tuple[int, int, bytes]] = []
    problem = _mcap_walk(memoryview(data)[len(MCAP_MAGIC):], topics, rows, {})
    return topics, rows, problem


def _salvage_sqlite(path: Path) -> tuple[dict, list, str | None]:
    import sqlite3
    import tempfile
    data = path.read_bytes()
    if not data.startswith(SQLITE_MAGIC) or len(data) < 100:
        return {}, [], 'not a SQLite file (bad header)'
    page_size = int.from_bytes(data[16:18], 'big')
    page_size = 65536 if page_size == 1 else page_size
    announced = page_size * int.from_bytes(data[28:32], 'big')
    topics: dict[int, tuple[str, str, str]] = {}
    rows: list[tuple[int, int, bytes]] = []
    problem = None
    with tempfile.TemporaryDirectory(prefix='ekf_slam_salvage_') as tmp:
        copy = Path(tmp) / path.name
        # Missing pages read as zeros: SQLite then stops at the first one it needs.
        copy.write_bytes(data + b'\0' * max(0, announced - len(data)))
        con = sqlite3.connect(f'file:{copy}?mode=ro', uri=True)
        try:
            for key, name, msgtype in con.execute('SELECT id, name, type FROM topics'):
                topics[int(key)] = (str(name), str(msgtype), '')
            for key, stamp, raw in con.execute(
                    'SELECT topic_id, timestamp, data FROM messages ORDER BY id'):
                if key is None or stamp is None or raw is None:
                    problem = f'damaged row after {len(rows)} messages'
                    break
                rows.append((int(key), int(stamp), bytes(raw)))
        except sqlite3.DatabaseError as err:
            problem = f'{err} after {len(rows)} messages'
        finally:
            con.close()
    return topics, rows, problem


def _storage_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(file for suffix in BAG_FILE_SUFFIXES for file in path.glob(f'*{suffix}'))


def read_messages(path: str | Path, topics: Sequence[str] | None = None, *,
                  msgtype: str | None = None) -> Iterator[tuple[str, int, Any]]:
    """
    Yield ``(topic, record time ns, message)`` of a rosbag2 bag in record-time order.

    The bag is opened by :func:`open_bag`, as the replay opens it: a folder with or without
    ``metadata.yaml``, or a bare ``.mcap`` / ``.db3`` file; of a damaged bag the messages before
    the damage are given, with a warning.

    Parameters
    ----------
    path : str or Path
        The bag (mcap or sqlite3).
    topics : sequence of str, optional
        Only these topics; all when omitted.
    msgtype : str, optional, keyword-only
        The message type the topics must have (``'nav_msgs/msg/Odometry'``); any when omitted.

    Raises
    ------
    BagError
        When nothing can be read from ``path`` (on the first iteration).
    ValueError
        When a topic read has another type than ``msgtype``, naming the topic and both types
        (on the first iteration, before any message is read), or a message cannot be
        deserialised (naming its topic and record time).

    """
    reader, damage = open_bag(path)
    if damage:
        LOG.warning('%s', damage)
    store = typestore()
    try:
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        if not connections:
            # rosbags reads every connection when given none: an unknown topic yields nothing.
            return
        wrong = [c for c in connections if msgtype is not None and c.msgtype != msgtype]
        if wrong:
            raise ValueError(f'topic {wrong[0].topic} of bag {path} has message type '
                             f'{wrong[0].msgtype}, expected {msgtype}')
        for connection, record_ns, raw in reader.messages(connections=connections):
            try:
                msg = store.deserialize_cdr(raw, connection.msgtype)
            except Exception as err:  # noqa: B902 - rosbags' SerdeError and struct errors
                raise ValueError(f'message on {connection.topic} of bag {path} at record time '
                                 f'{record_ns * 1e-9:.6f} s cannot be read '
                                 f'({type(err).__name__}: {err})') from err
            yield connection.topic, record_ns, msg
    finally:
        reader.close()


def read_custom_data(path: str | Path) -> dict[str, str]:
    """Return the ``custom_data`` of a bag's metadata (empty when it has none)."""
    import yaml
    metadata = Path(path) / 'metadata.yaml'
    if not metadata.is_file():
        raise FileNotFoundError(f'no rosbag2 bag at {path} (metadata.yaml missing)')
    info = yaml.safe_load(metadata.read_text(encoding='utf-8')) or {}
    custom = info.get('rosbag2_bagfile_information', {}).get('custom_data') or {}
    return {str(key): str(value) for key, value in custom.items()}


def bag_size(path: str | Path) -> int:
    """Return the total size (bytes) of the files of a bag folder."""
    return sum(f.stat().st_size for f in Path(path).rglob('*') if f.is_file())
