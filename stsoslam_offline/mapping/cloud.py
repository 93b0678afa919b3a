"""Streaming collection of all scan points in the map frame, for ``cloud.ply``.

Memory stays bounded by the cap, not the log's length: points are kept on a regular
lattice of the global point index (every ``stride``-th point); when more than twice the
cap is held, every other kept point is dropped and the stride doubles. The result is
spread evenly over the whole log and is deterministic (no random draw), and
``points()`` returns exactly ``min(total, max_points)`` of them.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stsoslam_offline.types import Scan

F64 = NDArray[np.float64]


class PointCloudAccumulator:
    """``add(scan, robot_pose)`` per scan, then ``points()`` → (K, 2) world points [m].

    Args:
        max_points: cap on K (``cfg.map.cloud_max_points``).
    """

    def __init__(self, max_points: int) -> None:
        if max_points < 1:
            raise ValueError(f'max_points must be >= 1, got {max_points}')
        self.max_points = int(max_points)
        self.stride = 1
        self.total = 0                      # valid returns seen
        self._parts: list[F64] = []
        self._held = 0

    def add(self, scan: Scan, robot_pose: ArrayLike) -> None:
        """Add the valid returns of ``scan`` taken at ``robot_pose`` (3,) [m, m, rad]."""
        pts = scan.points('robot')                                  # (N, 2) robot frame
        n = pts.shape[0]
        if n == 0:
            return
        # keep global indices i with i % stride == 0
        first = (-self.total) % self.stride
        pts = pts[first::self.stride]
        self.total += n
        if pts.shape[0] == 0:
            return
        x, y, th = (float(v) for v in np.asarray(robot_pose, float).reshape(3))
        c, s = np.cos(th), np.sin(th)
        world = np.column_stack((x + c * pts[:, 0] - s * pts[:, 1],
                                 y + s * pts[:, 0] + c * pts[:, 1]))
        self._parts.append(world)
        self._held += world.shape[0]
        if self._held > 2 * self.max_points:
            kept = np.concatenate(self._parts)[::2]
            self._parts, self._held = [kept], kept.shape[0]
            self.stride *= 2

    def points(self) -> F64:
        """(K, 2) points, K = min(total, max_points), evenly spread over the log."""
        allp = np.concatenate(self._parts) if self._parts else np.zeros((0, 2))
        if allp.shape[0] > self.max_points:
            allp = allp[np.linspace(0, allp.shape[0] - 1, self.max_points).round().astype(np.int64)]
        return allp
