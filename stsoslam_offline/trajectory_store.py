"""Compact, append-only storage for what a SLAM run keeps per scan and per filter update.

``pipeline.run_slam`` needs, at the end of the log, every scan's stamp and odometry and
every update's particle poses and resampling parents (to trace the best particle's path
back). Held as Python lists of small numpy arrays these cost ~140 bytes of object
overhead per 24-byte pose — on a long log (Intel ×10: 136k scans, 33k updates) tens of
MB that grow with the log. ``GrowableArray`` keeps the rows in one contiguous numpy
buffer that doubles when full (amortised O(1) append, at most 2× the rows' bytes), and
``SlamTrace`` groups the per-scan and per-update columns ``run_slam`` records.

Memory per scan: 8 (stamp) + 24 (odometry used) + 24 (raw odometry) + 8 (update index)
= 64 bytes; per update with P particles: 8 + 24 + 24 + 24·P + 4·P + 1 + 3·8 + 1 bytes.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray


class GrowableArray:
    """Append-only (N, *row_shape) array in one contiguous, doubling buffer.

    Args:
        row_shape: shape of one row (``()`` for scalars, ``(3,)`` for a pose, ``(P, 3)``).
        dtype: element type.
        capacity: initial rows reserved.

    Example::

        poses = GrowableArray((3,))
        poses.append([0.0, 1.0, 0.5])
        poses.view()          # (1, 3) float64, no copy
    """

    def __init__(self, row_shape: Sequence[int] = (), dtype: DTypeLike = np.float64,
                 capacity: int = 1024) -> None:
        self.row_shape = tuple(int(v) for v in row_shape)
        self._data = np.empty((max(int(capacity), 1), *self.row_shape), dtype=dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Bytes reserved (capacity, not just the rows in use)."""
        return int(self._data.nbytes)

    def _grow(self, need: int) -> None:
        cap = self._data.shape[0]
        if need <= cap:
            return
        new = np.empty((max(need, 2 * cap), *self.row_shape), dtype=self._data.dtype)
        new[:self._n] = self._data[:self._n]
        self._data = new

    def append(self, row: ArrayLike) -> None:
        """Append one row (broadcast to ``row_shape``; a scalar for ``row_shape == ()``)."""
        if self._n == self._data.shape[0]:
            self._grow(self._n + 1)
        self._data[self._n] = row
        self._n += 1

    def extend(self, rows: ArrayLike) -> None:
        """Append (K, *row_shape) rows at once."""
        rows = np.asarray(rows, dtype=self._data.dtype).reshape(-1, *self.row_shape)
        self._grow(self._n + rows.shape[0])
        self._data[self._n:self._n + rows.shape[0]] = rows
        self._n += rows.shape[0]

    def view(self) -> NDArray:
        """(N, *row_shape) the rows appended so far, without a copy (valid until the next
        append that grows the buffer)."""
        return self._data[:self._n]

    def to_array(self) -> NDArray:
        """(N, *row_shape) copy of the rows, trimmed to size."""
        return self._data[:self._n].copy()

    def __getitem__(self, k):
        return self.view()[k]


class SlamTrace:
    """The per-scan and per-update record of one ``run_slam`` pass, in flat arrays.

    Args:
        num_particles: P (fixed for the run).

    Per scan (``add_scan``): stamp [s], odometry used for control (3,), raw odometry (3,),
    index of the latest update at or before the scan. Per update (``add_update``): stamp,
    odometry (3,), weighted-mean pose (3,), particle poses (P, 3) after the step, the
    resampling parents (P,) (or None: no resampling, identity), ESS, mean fading factor,
    particle position std [m], degenerate flag.
    """

    def __init__(self, num_particles: int) -> None:
        p = int(num_particles)
        self.num_particles = p
        self.scan_stamps = GrowableArray(())
        self.scan_odom = GrowableArray((3,))
        self.raw_odom = GrowableArray((3,))
        self.scan_update = GrowableArray((), np.int64)
        self.upd_stamps = GrowableArray((), capacity=256)
        self.upd_odom = GrowableArray((3,), capacity=256)
        self.upd_mean = GrowableArray((3,), capacity=256)
        self.upd_poses = GrowableArray((p, 3), capacity=256)
        self.upd_parents = GrowableArray((p,), np.int32, capacity=256)
        self.upd_resampled = GrowableArray((), np.bool_, capacity=256)
        self.ess = GrowableArray((), capacity=256)
        self.fading = GrowableArray((), capacity=256)
        self.pose_std = GrowableArray((), capacity=256)
        self.degenerate = GrowableArray((), np.bool_, capacity=256)

    @property
    def num_scans(self) -> int:
        return len(self.scan_stamps)

    @property
    def num_updates(self) -> int:
        return len(self.upd_stamps)

    def add_scan(self, stamp: float, odom: ArrayLike, raw_odom: ArrayLike) -> None:
        """Record one scan; its update index is set by ``close_scan`` (after any update)."""
        self.scan_stamps.append(stamp)
        self.scan_odom.append(odom)
        self.raw_odom.append(raw_odom)

    def close_scan(self) -> None:
        """The scan just added belongs to the latest update so far (call once per scan)."""
        self.scan_update.append(self.num_updates - 1)

    def add_update(self, stamp: float, odom: ArrayLike, mean: ArrayLike, poses: ArrayLike,
                   parents: ArrayLike | None, ess: float, fading: float, pose_std: float,
                   degenerate: bool) -> None:
        """Record one filter update (poses (P, 3) are copied)."""
        self.upd_stamps.append(stamp)
        self.upd_odom.append(odom)
        self.upd_mean.append(mean)
        self.upd_poses.append(poses)
        if parents is None:
            self.upd_parents.append(np.arange(self.num_particles, dtype=np.int32))
            self.upd_resampled.append(False)
        else:
            self.upd_parents.append(np.asarray(parents))
            self.upd_resampled.append(True)
        self.ess.append(ess)
        self.fading.append(fading)
        self.pose_std.append(pose_std)
        self.degenerate.append(bool(degenerate))

    def nbytes(self) -> int:
        """Bytes reserved by all columns."""
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, GrowableArray))

    def trace_ancestry(self, last: int) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        """The path of particle ``last`` (index after the final update) back through the
        updates, following the resampling parents — ``pipeline._trace_ancestry`` on the
        flat arrays.

        Returns:
            (U, 3) its pose after each update, and (U,) its index *before* each update's
            step (``parents[k][j]``; unchanged where no resampling happened).
        """
        poses, parents = self.upd_poses.view(), self.upd_parents.view()
        u = poses.shape[0]
        out = np.empty((u, 3))
        lineage = np.empty(u, np.intp)
        j = int(last)
        for k in range(u - 1, -1, -1):
            out[k] = poses[k, j]
            j = int(parents[k, j])
            lineage[k] = j
        return out, lineage


__all__ = ['GrowableArray', 'SlamTrace']
