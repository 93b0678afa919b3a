"""Streaming collection of the scan points in the map frame, for ``cloud.ply``.

The points are voxel-filtered as they arrive (the PCL ``VoxelGrid`` filter, in 2-D): the
plane is cut into square voxels of side ``voxel_m`` and every voxel hit by at least one
return keeps one point, the centroid of the returns in it. Memory and output therefore
grow with the area the scans cover (the map), not with the number of scans: driving the
same corridor ten times touches the same voxels and leaves the cloud as it was.

Bound: at most ``max_points`` voxels are held, plus a buffer of at most
``min(max(_MIN_BUFFER, held voxels), max_points)`` not yet merged points and of at most
``min(_SCAN_BATCH_BEAMS, max_points)`` beams of queued scans (+ one scan each); when
the voxels would exceed ``max_points`` the voxel side doubles (2×2 voxels merged into
one, their centroids combined exactly) until they fit, so ``points()`` returns at most
``max_points`` points, spread over the whole map. Deterministic (no random draw); the
points come out sorted by voxel (row by row).

Cost: each merge sorts the held voxels plus the buffer (``np.unique``); since the buffer
is at least as large as the held set, the total work is O(R log K) for R returns and K
voxels, independent of the order of the scans.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stsoslam_offline.types import Scan

F64 = NDArray[np.float64]

_MIN_BUFFER = 262_144             # points buffered before the first merge
_SCAN_BATCH_BEAMS = 50_000        # beams of queued scans turned into points at once
_BIAS = 1 << 30                   # voxel index offset: |index| < 2**30 voxels per axis
_SHIFT = np.int64(31)             # key = (ix + bias) << 31 | (iy + bias)


def _encode(ix: NDArray[np.int64], iy: NDArray[np.int64]) -> NDArray[np.int64]:
    return ((ix + _BIAS) << _SHIFT) | (iy + _BIAS)


def _decode(key: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    return (key >> _SHIFT) - _BIAS, (key & ((1 << 31) - 1)) - _BIAS


class PointCloudAccumulator:
    """``add(scan, robot_pose)`` per scan, then ``points()`` → (K, 2) world points [m].

    Args:
        max_points: cap on K, the number of voxels kept (``cfg.map.cloud_max_points``).
        voxel_m: side of the voxel filter [m] (``cfg.map.cloud_voxel_m``); doubled as often
            as needed to keep K ≤ ``max_points`` (the final side is ``self.voxel_m``).

    Attributes:
        total: valid returns seen.
        voxel_m: the voxel side in use [m].
    """

    def __init__(self, max_points: int, voxel_m: float = 0.02) -> None:
        if max_points < 1:
            raise ValueError(f'max_points must be >= 1, got {max_points}')
        if not voxel_m > 0:
            raise ValueError(f'voxel_m must be > 0, got {voxel_m}')
        self.max_points = int(max_points)
        self.voxel_m = float(voxel_m)
        self.requested_voxel_m = float(voxel_m)
        self.total = 0
        self._keys = np.zeros(0, np.int64)           # (K,) sorted voxel keys
        self._sum = np.zeros((0, 2))                 # (K, 2) sum of x, y in each voxel [m]
        self._cnt = np.zeros(0, np.float64)          # (K,) returns in each voxel
        self._buf: list[F64] = []                     # world points not merged yet
        self._buffered = 0
        self._scans: list[tuple] = []                 # scans queued: origin, angles, ranges
        self._scan_beams = 0

    @property
    def held(self) -> int:
        """Voxels held plus points and beams buffered (what memory scales with)."""
        return int(self._keys.shape[0]) + self._buffered + self._scan_beams

    def add(self, scan: Scan, robot_pose: ArrayLike) -> None:
        """Add the valid returns of ``scan`` taken at ``robot_pose`` (3,) [m, m, rad].

        Only the scan's scalars and its ranges are queued; the points are computed for a
        whole batch of scans at once (vectorised) when the buffer is merged.
        """
        r = scan.ranges
        if r.shape[0] == 0:
            return
        x, y, th = robot_pose
        sx, sy, sth = scan.sensor_pose
        c, s = math.cos(th), math.sin(th)
        self._scans.append((x + c * sx - s * sy, y + s * sx + c * sy,
                            th + sth + scan.angle_min, scan.angle_increment,
                            scan.range_min, scan.range_max, r))
        self._scan_beams += r.shape[0]
        if self._scan_beams >= min(_SCAN_BATCH_BEAMS, self.max_points):
            self._points_from_scans()

    def _points_from_scans(self) -> None:
        """The queued scans' valid returns as world points, into the point buffer."""
        if not self._scans:
            return
        ox, oy, a0, inc, rmin, rmax, rs = zip(*self._scans)
        self._scans, self._scan_beams = [], 0
        counts = np.fromiter((r.shape[0] for r in rs), np.int64, len(rs))
        r = np.concatenate(rs).astype(float, copy=False)
        rep = lambda v: np.repeat(np.asarray(v, dtype=float), counts)   # noqa: E731
        first = np.repeat(np.cumsum(counts) - counts, counts)
        ang = rep(a0) + rep(inc) * (np.arange(r.shape[0]) - first)
        with np.errstate(invalid='ignore'):
            ok = np.isfinite(r) & (r >= rep(rmin)) & (r < rep(rmax))
        r, ang = r[ok], ang[ok]
        world = np.empty((r.shape[0], 2))
        world[:, 0] = rep(ox)[ok] + r * np.cos(ang)
        world[:, 1] = rep(oy)[ok] + r * np.sin(ang)
        self._push(world)

    def add_points_robot(self, pts: F64, robot_pose: ArrayLike) -> None:
        """Add (N, 2) points given in the robot frame of ``robot_pose`` (3,)."""
        n = pts.shape[0]
        if n == 0:
            return
        x, y, th = (float(v) for v in np.asarray(robot_pose, float).reshape(3))
        c, s = np.cos(th), np.sin(th)
        world = np.empty((n, 2))
        world[:, 0] = x + c * pts[:, 0] - s * pts[:, 1]
        world[:, 1] = y + s * pts[:, 0] + c * pts[:, 1]
        self._push(world)

    def _push(self, world: F64) -> None:
        n = world.shape[0]
        if n == 0:
            return
        self.total += n
        self._buf.append(world)
        self._buffered += n
        if self._buffered >= min(max(_MIN_BUFFER, self._keys.shape[0]), self.max_points):
            self._merge()

    def _merge(self) -> None:
        self._points_from_scans()
        if not self._buf:
            return
        pts = np.concatenate(self._buf)
        self._buf, self._buffered = [], 0
        ix = np.floor(pts[:, 0] / self.voxel_m).astype(np.int64)
        iy = np.floor(pts[:, 1] / self.voxel_m).astype(np.int64)
        if ix.size and (np.abs(ix).max() >= _BIAS or np.abs(iy).max() >= _BIAS):
            raise ValueError('cloud: a point lies too far from the origin for the voxel grid')
        keys = np.concatenate((self._keys, _encode(ix, iy)))
        sums = np.concatenate((self._sum, pts))
        cnt = np.concatenate((self._cnt, np.ones(pts.shape[0])))
        self._reduce(keys, sums, cnt)
        while self._keys.shape[0] > self.max_points:
            self._coarsen()

    def _reduce(self, keys: NDArray[np.int64], sums: F64, cnt: NDArray[np.float64]) -> None:
        uniq, inv = np.unique(keys, return_inverse=True)
        k = uniq.shape[0]
        out = np.empty((k, 2))
        out[:, 0] = np.bincount(inv, weights=sums[:, 0], minlength=k)
        out[:, 1] = np.bincount(inv, weights=sums[:, 1], minlength=k)
        self._keys, self._sum = uniq, out
        self._cnt = np.bincount(inv, weights=cnt, minlength=k)

    def _coarsen(self) -> None:
        """Double the voxel side: 2×2 voxels become one (sums and counts add up exactly)."""
        ix, iy = _decode(self._keys)
        self.voxel_m *= 2.0
        self._reduce(_encode(ix >> 1, iy >> 1), self._sum, self._cnt)

    def points(self) -> F64:
        """(K, 2) voxel centroids [m], K ≤ ``max_points``, sorted by voxel."""
        self._merge()
        return self._sum / self._cnt[:, None] if self._cnt.size else np.zeros((0, 2))

    def summary(self) -> dict:
        """What ``run.json`` records about the cloud: returns seen, points kept, voxel side."""
        self._merge()
        return {'returns': int(self.total), 'points': int(self._keys.shape[0]),
                'voxel_m': self.voxel_m, 'requested_voxel_m': self.requested_voxel_m,
                'max_points': self.max_points,
                'decimation': 'voxel grid: one point (the centroid of its returns) per '
                              f'{self.voxel_m:g} m voxel'}
