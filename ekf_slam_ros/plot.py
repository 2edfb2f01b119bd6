# Copyright 2026 The ekf_slam_ros authors
# SPDX-License-Identifier: Apache-2.0
"""
The replay's picture: the line map, the estimated and dead-reckoning paths, the ground truth.

Drawn with matplotlib's Agg backend (no display needed) into a PNG, in the map frame, equal
axes, with the bag's name and the key numbers of the replay report in the title.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

MAP_COLOR = '#222222'
CROSSING_COLOR = '#d62728'
PATH_COLOR = '#1f5fbf'
ODOM_COLOR = '#e07b00'
TRUTH_COLOR = '#2ca02c'


def segments_from_extents(landmarks: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """
    Return the segments of line landmarks over their observed extents.

    Parameters
    ----------
    landmarks : (m, 2) ndarray
        Lines [α rad, r m] in the map frame (normal angle and distance from the origin).
    extents : (m, 2) ndarray
        [t_min m, t_max m] along each line's direction (−sin α, cos α), measured from the
        foot of the normal r·(cos α, sin α).

    Returns
    -------
    (k, 2, 2) ndarray
        Segment ends [[x0, y0], [x1, y1]] (m) in the map frame, for the k ≤ m landmarks with
        a finite, ordered extent.

    """
    landmarks = np.asarray(landmarks, dtype=float).reshape(-1, 2)
    extents = np.asarray(extents, dtype=float).reshape(-1, 2)
    if landmarks.shape[0] != extents.shape[0]:
        raise ValueError(f'{landmarks.shape[0]} landmarks but {extents.shape[0]} extents')
    ok = np.all(np.isfinite(extents), axis=1) & (extents[:, 1] >= extents[:, 0])
    ok &= np.all(np.isfinite(landmarks), axis=1)
    landmarks, extents = landmarks[ok], extents[ok]
    ca, sa = np.cos(landmarks[:, 0]), np.sin(landmarks[:, 0])
    foot = landmarks[:, 1:2] * np.column_stack([ca, sa])
    direction = np.column_stack([-sa, ca])
    return foot[:, None, :] + extents[:, :, None] * direction[:, None, :]


def _title_numbers(report: Mapping[str, Any]) -> str:
    """Return the key numbers of a replay report as one short line."""
    parts = ['over DDS'] if report.get('mode') == 'over_dds' else []
    parts += [f'{report.get("scans_processed", 0)} scans',
              f'{report.get("landmarks", 0)} landmarks']
    rtf = report.get('realtime_factor')
    if rtf:
        parts.append(f'{rtf:.0f}× real time' if rtf >= 10 else f'{rtf:.1f}× real time')
    if report.get('ate_m') is not None:
        text = f'ATE {report["ate_m"]:.3f} m'
        if report.get('ate_odometry_m') is not None:
            text += f' (odom {report["ate_odometry_m"]:.2f} m)'
        parts.append(text)
    rel = report.get('relations')
    if rel and rel.get('estimate', {}).get('count'):
        est, odo = rel['estimate'], rel['odometry']
        text = (f'relations {est["translation_mean_m"]:.3f} m / '
                f'{est["rotation_mean_deg"]:.2f}°')
        if odo.get('translation_mean_m') is not None:
            text += f' (odom {odo["translation_mean_m"]:.2f} m / {odo["rotation_mean_deg"]:.1f}°)'
        parts.append(text)
    crossing = (report.get('map_check') or {}).get('crossing_walls')
    if crossing:
        parts.append(f'{crossing} crossing wall pair' + ('s' if crossing > 1 else ''))
    if report.get('errors'):
        parts.append(f'{len(report["errors"])} error(s)')
    return ' · '.join(parts)


def plot_replay(path: str | Path, *, title: str, segments: np.ndarray, path_xy: np.ndarray,
                odometry: np.ndarray | None = None, ground_truth: np.ndarray | None = None,
                report: Mapping[str, Any] | None = None,
                crossing: np.ndarray | None = None, dpi: int = 110) -> None:
    """
    Draw the map and trajectories of a replay into a PNG.

    Parameters
    ----------
    path : str or Path
        Output PNG file.
    title : str
        First title line (the bag's name).
    segments : (k, 2, 2) ndarray
        Landmark segments [[x0, y0], [x1, y1]] (m), map frame.
    path_xy : (n, 2+) ndarray
        Estimated robot positions [x m, y m, ...] in the map frame.
    odometry : (n, 2+) ndarray, optional
        Dead-reckoning positions (odom frame, which starts on the map frame).
    ground_truth : (k, 2+) ndarray, optional
        True positions, already expressed in the map frame.
    report : mapping, optional
        The replay report; its key numbers go into the title.
    crossing : (c,) ndarray of int, optional
        Indices into ``segments`` of walls that cross another at a shallow angle (one wall
        drawn twice, :mod:`ekf_slam_ros.core.mapcheck`): drawn in red over the map.
    dpi : int
        Resolution of the PNG.

    """
    import matplotlib
    matplotlib.use('Agg', force=True)
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    segments = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
    est = np.asarray(path_xy, dtype=float).reshape(len(path_xy), -1)[:, :2] \
        if len(path_xy) else np.zeros((0, 2))

    def xy(values: np.ndarray | None) -> np.ndarray:
        if values is None or len(values) == 0:
            return np.zeros((0, 2))
        arr = np.asarray(values, dtype=float)
        return arr.reshape(arr.shape[0], -1)[:, :2]

    odo, truth = xy(odometry), xy(ground_truth)

    fig = Figure(figsize=(10.0, 8.0), dpi=dpi, layout='constrained')
    ax = fig.add_subplot()
    if segments.shape[0]:
        # Thinner walls for a dense map, so that neighbouring segments stay apart.
        width = 2.2 if segments.shape[0] < 60 else 1.5 if segments.shape[0] < 250 else 1.0
        ax.add_collection(LineCollection(segments, colors=MAP_COLOR, linewidths=width,
                                         capstyle='round', zorder=3,
                                         label=f'line map ({segments.shape[0]} segments)'))
        marked = np.asarray([] if crossing is None else crossing, dtype=int).reshape(-1)
        if marked.size:
            ax.add_collection(LineCollection(segments[marked], colors=CROSSING_COLOR,
                                             linewidths=width + 0.6, capstyle='round',
                                             zorder=3.5,
                                             label=f'walls drawn twice ({marked.size} '
                                                   'segments crossing another)'))
    if truth.shape[0]:
        ax.plot(truth[:, 0], truth[:, 1], color=TRUTH_COLOR, lw=2.4, alpha=0.55, zorder=2,
                label='ground truth (anchored at the first scan)')
    if odo.shape[0]:
        ax.plot(odo[:, 0], odo[:, 1], color=ODOM_COLOR, lw=1.2, ls='--', zorder=4,
                label='odometry (dead reckoning)')
    if est.shape[0]:
        ax.plot(est[:, 0], est[:, 1], color=PATH_COLOR, lw=1.6, zorder=5,
                label='EKF-SLAM estimate')
        ax.plot(est[0, 0], est[0, 1], 'o', ms=8, mfc='white', mec=PATH_COLOR, mew=2,
                zorder=6, label='start')
        ax.plot(est[-1, 0], est[-1, 1], 's', ms=7, color=PATH_COLOR, zorder=6, label='end')
        if odo.shape[0]:
            ax.plot(odo[-1, 0], odo[-1, 1], 's', ms=6, color=ODOM_COLOR, zorder=6)

    everything = [a for a in (segments.reshape(-1, 2), est, odo, truth) if a.shape[0]]
    if everything:
        pts = np.concatenate(everything)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if pts.shape[0]:
            # The collection does not autoscale by itself; pad a little around everything.
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            pad = max(0.04 * float(np.max(hi - lo)), 0.5)
            ax.update_datalim(np.array([lo - pad, hi + pad]))
            ax.autoscale_view()
    else:
        ax.text(0.5, 0.5, 'nothing was processed', transform=ax.transAxes, ha='center',
                va='center', fontsize=14, color='#aa0000')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('x (m), map frame')
    ax.set_ylabel('y (m), map frame')
    ax.grid(True, color='#dddddd', lw=0.6, zorder=0)
    ax.set_axisbelow(True)
    heading = title if report is None else f'{title}\n{_title_numbers(report)}'
    ax.set_title(heading, fontsize=11)
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        # Below the axes: a dense map leaves no empty corner to put it in.
        ax.legend(loc='upper center', bbox_to_anchor=(0.5, -0.07), ncol=min(len(handles), 4),
                  fontsize=9, frameon=False)
    path = Path(path)
    tmp = path.with_name(path.name + '.tmp.png')
    fig.savefig(tmp, dpi=dpi)
    tmp.replace(path)
