"""Streaming collection of the scan points in the map frame, for ``cloud.ply``.

The points are voxel-filtered as they arrive (the PCL ``VoxelGrid`` filter, in 2-D): the
plane is cut into square voxels of side ``voxel_m`` and every voxel hit by at least one
return keeps one point, the centroid of the returns in it. Memory and output therefore
grow with the area the scans cover (the map), not with the number of scans: driving the
same corridor ten times touches the same voxels and leaves the cloud as it was.

Bound: at most ``max_points`` voxels are held (28 bytes each: key, x/y sums, count),
plus a buffer of at most ``min(_MIN_BUFFER, max_points)`` not yet merged points and of at
most ``min(_SCAN_BATCH_BEAMS, max_points)`` beams of queued scans (+ one scan each); when
the voxels would exceed ``max_points`` the voxel side doubles (2×2 voxels merged into
one, their centroids combined exactly) until they fit, so ``points()`` returns at most
``max_points`` points, spread over the whole map. Deterministic (no random draw); the
points come out sorted by voxel (row by row).

Cost: each merge sorts only the buffer (``np.unique``) and finds its voxels among the K
held ones by binary search; arrays are copied only when new voxels appear (``np.insert``),
so a log that drives the same place again costs O(R log B) for R returns.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stsoslam_offline.types import Scan

F64 = NDArray[np.float64]

_MIN_BUFFER = 262_144             # points buffered between merges
_SCAN_BATCH_BEAMS = 50_000        # beams of queued scans turned into points at once
_BIAS = 1 << 30                   # voxel index offset: |index| < 2**30 voxels per axis
_SHIFT = np.int64(31)             # key = (ix + bias) << 31 | (iy + bias)


def _reduce(keys: NDArray[np.int64], sums: F64, cnt: NDArray[np.float32]
            ) -> tuple[NDArray[np.int64], F64, NDArray[np.float32]]:
    """Group rows by key: (sorted unique keys, summed (x, y), summed counts)."""
    uniq, inv = np.unique(keys, return_inverse=True)
    k = uniq.shape[0]
    out = np.empty((k, 2))
    out[:, 0] = np.bincount(inv, weights=sums[:, 0], minlength=k)
    out[:, 1] = np.bincount(inv, weights=sums[:, 1], minlength=k)
    return uniq, out, np.bincount(inv, weights=cnt, minlength=k).astype(np.float32)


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
        self._cnt = np.zeros(0, np.float32)          # (K,) returns per voxel (exact below 2**24)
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
        if self._buffered >= min(_MIN_BUFFER, self.max_points):
            self._merge()

    def _merge(self) -> None:
        """Fold the buffered points into the sorted voxel arrays: the buffer is reduced to
        its own voxels, then added to the voxels already held (``searchsorted``) and the
        new ones inserted — O(B log B + K), no re-sort of the K voxels held."""
        self._points_from_scans()
        if not self._buf:
            return
        pts = np.concatenate(self._buf)
        self._buf, self._buffered = [], 0
        ix = np.floor(pts[:, 0] / self.voxel_m).astype(np.int64)
        iy = np.floor(pts[:, 1] / self.voxel_m).astype(np.int64)
        if ix.size and (np.abs(ix).max() >= _BIAS or np.abs(iy).max() >= _BIAS):
            raise ValueError('cloud: a point lies too far from the origin for the voxel grid')
        uk, bsum, bcnt = _reduce(_encode(ix, iy), pts, np.ones(pts.shape[0], np.float32))
        del pts, ix, iy
        self._add_sorted(uk, bsum, bcnt)
        while self._keys.shape[0] > self.max_points:
            self._coarsen()

    def _add_sorted(self, uk: NDArray[np.int64], bsum: F64, bcnt: NDArray[np.float32]) -> None:
        """Add voxels (sorted unique keys ``uk``, sums, counts) to the held ones."""
        k = self._keys.shape[0]
        pos = np.searchsorted(self._keys, uk)
        hit = pos < k
        hit[hit] = self._keys[pos[hit]] == uk[hit]
        at = pos[hit]                                   # unique: uk has no duplicates
        self._sum[at] += bsum[hit]
        self._cnt[at] += bcnt[hit]
        new = ~hit
        if new.any():
            where = pos[new]
            self._keys = np.insert(self._keys, where, uk[new])
            self._sum = np.insert(self._sum, where, bsum[new], axis=0)
            self._cnt = np.insert(self._cnt, where, bcnt[new])

    def _coarsen(self) -> None:
        """Double the voxel side: 2×2 voxels become one (sums and counts add up exactly)."""
        ix, iy = _decode(self._keys)
        self.voxel_m *= 2.0
        self._keys, self._sum, self._cnt = _reduce(_encode(ix >> 1, iy >> 1), self._sum, self._cnt)

    def points(self) -> F64:
        """(K, 2) voxel centroids [m], K ≤ ``max_points``, sorted by voxel."""
        self._merge()
        return self._sum / self._cnt[:, None] if self._cnt.size else np.zeros((0, 2))

    def counts(self) -> NDArray[np.float64]:
        """(K,) returns behind each of ``points()``'s centroids, in the same order (the voxel
        counts; with them the centroids keep the returns' density, e.g. for
        ``evaluation.floorplan``'s wall-surface estimate)."""
        self._merge()
        return self._cnt.astype(np.float64)

    def summary(self) -> dict:
        """What ``run.json`` records about the cloud: returns seen, points kept, voxel side."""
        self._merge()
        return {'returns': int(self.total), 'points': int(self._keys.shape[0]),
                'voxel_m': self.voxel_m, 'requested_voxel_m': self.requested_voxel_m,
                'max_points': self.max_points,
                'decimation': 'voxel grid: one point (the centroid of its returns) per '
                              f'{self.voxel_m:g} m voxel'}
