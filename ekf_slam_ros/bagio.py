# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
Small rosbag2 helpers on top of rosbags: a writer with monotonic record times, message builders.

No rclpy and no DDS: bags are written and read with the pure-Python ``rosbags`` library and its
ROS 2 Jazzy typestore, so the importers, the replay and the tests work without a ROS install.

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

from dataclasses import dataclass
import math
import os
from pathlib import Path
import shutil
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
from rosbags.typesys.store import Typestore

STORAGES = ('mcap', 'sqlite3')
"""Storage plugins a bag can be written with."""

BAG_VERSION = 8
"""rosbag2 metadata version written (8: read by ROS 2 Jazzy and later, and by rosbags)."""

_TYPESTORE: Typestore | None = None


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


def read_messages(path: str | Path, topics: Sequence[str] | None = None
                  ) -> Iterator[tuple[str, int, Any]]:
    """
    Yield ``(topic, record time ns, message)`` of a rosbag2 bag in record-time order.

    Parameters
    ----------
    path : str or Path
        Bag folder (mcap or sqlite3).
    topics : sequence of str, optional
        Only these topics; all when omitted.

    """
    path = Path(path)
    if not (path / 'metadata.yaml').is_file():
        raise FileNotFoundError(f'no rosbag2 bag at {path} (metadata.yaml missing)')
    store = typestore()
    with Reader(path) as reader:
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        if not connections:
            # rosbags reads every connection when given none: an unknown topic yields nothing.
            return
        for connection, record_ns, raw in reader.messages(connections=connections):
            yield connection.topic, record_ns, store.deserialize_cdr(raw, connection.msgtype)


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
