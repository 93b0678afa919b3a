"""Keyframes: which scans become graph nodes, and their decimated points kept for matching.

Keyframes are chosen along the filter's best path by travelled distance and turn (like
Cartographer's motion filter). Their points are collected while streaming the log a second
time (``collect_keyframe_scans``), decimated to at most ``max_points`` per scan and stored as
float32 in the robot frame with their scan-order normals, so memory grows ~2.4 kB per keyframe
(a few MB for Intel), not with the scans' full size.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import Interrupted
from stsoslam_offline.frontend.scanmatch import scan_normals, scan_points
from stsoslam_offline.types import Scan

F64 = NDArray[np.float64]


def select_keyframes(poses: F64, distance_m: float, angle_deg: float,
                     max_gap: int | None = None) -> NDArray[np.int64]:
    """Indices of keyframe scans along a path (T, 3): the first, then each scan that moved
    ``distance_m`` or turned ``angle_deg`` from the last keyframe (or, with ``max_gap``, lies
    that many scans after it). Sequential by nature (each test depends on the last keyframe).
    """
    T = poses.shape[0]
    if T == 0:
        return np.zeros(0, np.int64)
    thr = np.deg2rad(angle_deg)
    out = [0]
    xs, ys, ts = poses[:, 0].tolist(), poses[:, 1].tolist(), poses[:, 2].tolist()
    lx, ly, lt = xs[0], ys[0], ts[0]
    d2 = distance_m * distance_m
    for k in range(1, T):
        dx, dy = xs[k] - lx, ys[k] - ly
        dth = abs((ts[k] - lt + np.pi) % (2 * np.pi) - np.pi)
        if dx * dx + dy * dy >= d2 or dth >= thr or (max_gap is not None and k - out[-1] >= max_gap):
            out.append(k)
            lx, ly, lt = xs[k], ys[k], ts[k]
    return np.asarray(out, np.int64)


@dataclass
class KeyframeScans:
    """Decimated points of the keyframe scans, robot frame.

    Attributes:
        index: (K,) scan indices of the keyframes (into the run's trajectory).
        points: K arrays (M_k, 2) float32 [m], scan order.
        normals: K arrays (M_k, 2) float32 unit normals (facing the sensor).
        good: K arrays (M_k,) bool: the normal is usable (line-like neighbourhood).
    """
    index: NDArray[np.int64]
    points: list
    normals: list
    good: list

    @property
    def nbytes(self) -> int:
        return int(sum(p.nbytes + n.nbytes + g.nbytes
                       for p, n, g in zip(self.points, self.normals, self.good)))


def keyframe_points(scan: Scan, max_range_m: float, max_points: int) -> tuple[F64, F64, NDArray[np.bool_]]:
    """(M, 2) robot-frame points of one scan, their normals and usability, decimated to at
    most ``max_points`` by keeping every k-th point in scan order (normals estimated first,
    on the full scan)."""
    pts = scan_points(scan, max_range_m)
    nrm, good = scan_normals(pts, viewpoint=scan.sensor_pose[:2])
    n = pts.shape[0]
    if n > max_points:
        step = int(np.ceil(n / max_points))
        pts, nrm, good = pts[::step], nrm[::step], good[::step]
    return pts, nrm, good


def collect_keyframe_scans(pairs: Iterable[tuple[Scan, object]], index: NDArray[np.int64],
                           max_range_m: float, max_points: int,
                           should_stop: Callable[[], bool] | None = None) -> KeyframeScans:
    """Keep the decimated points of the scans whose position in ``pairs`` is in ``index``.

    Args:
        pairs: the run's (scan, odometry pose) stream, in the order of the trajectory.
        index: (K,) increasing scan indices.
    Raises:
        Interrupted: ``should_stop`` returned True.
    """
    want = np.asarray(index, np.int64)
    pts_l, nrm_l, good_l = [], [], []
    k = 0
    K = want.shape[0]
    # a stream that can hand out the wanted positions alone (``pipeline.ScanStore.replay()``:
    # the same pairs, without building the others) is asked for them
    select = getattr(pairs, 'select', None)
    stream = (select(want) if select is not None
              else ((i, scan, pose) for i, (scan, pose) in enumerate(pairs)))
    for n_seen, (i, scan, _pose) in enumerate(stream):
        if k >= K:
            break
        if should_stop is not None and (n_seen & 63) == 0 and should_stop():
            raise Interrupted('interrupted while collecting keyframe scans')
        if i != want[k]:
            continue
        p, n, g = keyframe_points(scan, max_range_m, max_points)
        pts_l.append(p.astype(np.float32))
        nrm_l.append(n.astype(np.float32))
        good_l.append(g)
        k += 1
    if k < K:       # the stream was shorter than the trajectory: keep what exists
        want = want[:k]
    return KeyframeScans(want, pts_l, nrm_l, good_l)


def path_travel(poses: F64) -> F64:
    """(T,) cumulative travelled distance along a path [m]."""
    if poses.shape[0] == 0:
        return np.zeros(0)
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    return np.concatenate(([0.0], np.cumsum(step)))


__all__ = ['select_keyframes', 'KeyframeScans', 'keyframe_points', 'collect_keyframe_scans',
           'path_travel']
