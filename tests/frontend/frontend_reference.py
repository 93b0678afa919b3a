"""Frozen reference copies of front-end code that was later rewritten for speed.

The test oracles for "same output, bit for bit": ``icp_point_to_line`` as of 5878d36 (through
``GridMap.query`` / ``.points`` / ``.normals``, which the fast version no longer calls), the
``GridMap`` build (``GridMapReference``, sorting by ``np.unique`` and ``np.lexsort``) and the
end-point-fit split of ``lines.py`` with its helpers as of the same commit. Do not edit: a
change here would no longer test anything.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stsoslam_offline.frontend.scanmatch import (_FACING_COS, _HUBER_M, _MIN_INFORMATION,
                                                 _PRIOR_SIGMA_M, _PRIOR_SIGMA_RAD,
                                                 _RESIDUAL_SIGMA_M, _STOP_M, _STOP_RAD, IcpResult,
                                                 _solve_spd3)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


def icp_point_to_line(src: F64, local_map: object, init: ArrayLike, max_iterations: int = 15,
                      max_correspondence_m: float = 0.5, prior: ArrayLike | None = None,
                      min_correspondence_m: float | None = None,
                      min_information: float | None = _MIN_INFORMATION,
                      sensor_xy: ArrayLike | None = None) -> IcpResult:
    """Register robot-frame points ``src`` (K, 2) to ``local_map`` starting from pose ``init`` (3,).

    The correspondence gate on the point-to-line residual shrinks from ``max_correspondence_m``
    to ``min_correspondence_m`` (default a third of it) over the first three iterations.
    ``prior`` (3,) is the pose the weak prior pulls toward (default: ``init``). Eigen-directions
    of the final data information below ``min_information`` are reset to the prior (None: never).
    ``sensor_xy`` (2,) is the scanner's position in the robot frame (default the origin); with an
    oriented map (``GridMap(oriented=True)``) only elements facing it are matched.
    """
    x0, y0, t0 = (float(v) for v in init)
    xp, yp, tp = (x0, y0, t0) if prior is None else (float(v) for v in prior)
    if len(local_map) == 0 or src.shape[0] < 3:
        return IcpResult(np.array([x0, y0, t0]), 0, float('nan'), 0, False)
    info_t = 1.0 / _PRIOR_SIGMA_M ** 2
    info_r = 1.0 / _PRIOR_SIGMA_RAD ** 2
    w_res = 1.0 / _RESIDUAL_SIGMA_M ** 2
    gate_final = max_correspondence_m / 3.0 if min_correspondence_m is None else min_correspondence_m
    mp, mn = local_map.points, local_map.normals
    oriented = bool(getattr(local_map, 'oriented', False))
    sensor = (0.0, 0.0) if sensor_xy is None else (float(sensor_xy[0]), float(sensor_xy[1]))
    # Euclidean reach of the lookup: a map element may lie anywhere along the wall near the
    # point; the point-to-line residual |r| is what the gate applies to.
    reach = getattr(local_map, 'cell', 0.0) * 1.5
    K = src.shape[0]
    J = np.empty((K, 4))              # columns: n_x, n_y, n . perp(R s), r
    x, y, t = x0, y0, t0
    converged = False
    it = 0
    inl = 0
    rmse = float('nan')
    M = np.zeros((3, 4))
    prev1 = prev2 = None
    for it in range(1, max_iterations + 1):
        frac = min((it - 1) / 2.0, 1.0)
        gate = max_correspondence_m + frac * (gate_final - max_correspondence_m)
        c, s = math.cos(t), math.sin(t)
        rot = src @ np.array([[c, s], [-s, c]])            # (K, 2) R s
        q = rot + (x, y)
        d, j = local_map.query(q, gate + reach)
        n = mn[j]
        diff = q - mp[j]
        J[:, 0:2] = n
        np.subtract(rot[:, 0] * n[:, 1], rot[:, 1] * n[:, 0], out=J[:, 2])
        np.add(n[:, 0] * diff[:, 0], n[:, 1] * diff[:, 1], out=J[:, 3])
        use = (d < np.inf) & (np.abs(J[:, 3]) <= gate)
        if oriented:
            # the element must not face away from the scanner: a wall's far face is not what
            # the beam hit (grazing elements, whose sign is uncertain, are let through)
            sx = x + c * sensor[0] - s * sensor[1]
            sy = y + s * sensor[0] + c * sensor[1]
            vx, vy = q[:, 0] - sx, q[:, 1] - sy
            use &= (n[:, 0] * vx + n[:, 1] * vy) < _FACING_COS * np.hypot(vx, vy)
        inl = int(np.count_nonzero(use))
        if inl < 3:
            return IcpResult(np.array([x, y, t]), inl, float('nan'), it, False)
        A = J[use]
        r = A[:, 3]
        w = np.minimum(w_res, (w_res * _HUBER_M) / np.maximum(np.abs(r), 1e-12))   # Huber
        M = (A[:, :3] * w[:, None]).T @ A                   # (3, 4): [H | g] of the data
        dth = (t - tp + math.pi) % (2 * math.pi) - math.pi
        step = _solve_spd3(M[0, 0] + info_t, M[0, 1], M[0, 2], M[1, 1] + info_t, M[1, 2],
                           M[2, 2] + info_r, -(M[0, 3] + info_t * (x - xp)),
                           -(M[1, 3] + info_t * (y - yp)), -(M[2, 3] + info_r * dth))
        if step is None:
            return IcpResult(np.array([x, y, t]), inl, float('nan'), it, False)
        prev2, prev1 = prev1, (x, y, t)
        x += step[0]
        y += step[1]
        t = (t + step[2] + math.pi) % (2 * math.pi) - math.pi
        rmse = float(math.sqrt((r @ r) / inl))
        if frac >= 1.0 and abs(step[0]) < _STOP_M and abs(step[1]) < _STOP_M and abs(step[2]) < _STOP_RAD:
            converged = True
            break
        if (frac >= 1.0 and prev2 is not None and abs(x - prev2[0]) < _STOP_M
                and abs(y - prev2[1]) < _STOP_M and abs(t - prev2[2]) < _STOP_RAD):
            # a 2-cycle (correspondences flipping between two sets): settle between them
            x, y = 0.5 * (x + prev1[0]), 0.5 * (y + prev1[1])
            t = prev1[2] + 0.5 * ((t - prev1[2] + math.pi) % (2 * math.pi) - math.pi)
            converged = True
            break
    info = M[:, :3].copy()
    pose = np.array([x, y, t])
    weak = 0
    if min_information is not None:
        # Solution remapping (Zhang, Kaess & Singh, "On degeneracy of optimization-based state
        # estimation problems", ICRA 2016): along eigen-directions the scan does not constrain,
        # keep the prior (odometry) instead of whatever the correspondences drifted to.
        # eigh only when needed: all eigenvalues exceed the threshold iff info - thr I is SPD
        t_ = min_information
        if _solve_spd3(info[0, 0] - t_, info[0, 1], info[0, 2], info[1, 1] - t_, info[1, 2],
                       info[2, 2] - t_, 0.0, 0.0, 0.0) is not None:
            weakm = None
        else:
            w_eig, V = np.linalg.eigh(info)
            weakm = w_eig < min_information
            weak = int(weakm.sum())
        if weak:
            dlt = pose - (xp, yp, tp)
            dlt[2] = (dlt[2] + math.pi) % (2 * math.pi) - math.pi
            keep = V[:, ~weakm]
            dlt = keep @ (keep.T @ dlt)
            pose = np.array([xp + dlt[0], yp + dlt[1], (tp + dlt[2] + math.pi) % (2 * math.pi) - math.pi])
    return IcpResult(pose, inl, rmse, it, converged, info, weak)


def _segment_index(starts: I64, ends: I64) -> tuple[I64, I64, I64]:
    """Flattened point indices of segments [starts, ends), their segment id and offsets."""
    lens = ends - starts
    csum = np.cumsum(lens)
    offsets = csum - lens
    seg = np.repeat(np.arange(starts.shape[0]), lens)
    idx = np.arange(int(csum[-1])) + (starts - offsets)[seg]
    return idx, seg, offsets


def _first_per_segment(mask: NDArray[np.bool_], seg: I64) -> I64:
    """Flat position of the first True of ``mask`` in each segment (every segment has one)."""
    hit = np.flatnonzero(mask)
    hs = seg[hit]
    first = np.empty(hit.shape[0], bool)
    first[0] = True
    np.not_equal(hs[1:], hs[:-1], out=first[1:])
    return hit[first]


def split_reference(x: F64, y: F64, starts: I64, ends: I64, thr: float, min_pts: int) -> tuple[I64, I64]:
    """Iterative end-point fit over all segments at once; pieces under ``min_pts`` are not cut."""
    keep_s: list[I64] = []
    keep_e: list[I64] = []
    s, e = starts, ends
    while s.shape[0]:
        idx, seg, _ = _segment_index(s, e)
        x0, y0 = x[s], y[s]
        cx, cy = x[e - 1] - x0, y[e - 1] - y0
        norm = np.hypot(cx, cy)
        ok = norm > 1e-9
        inv = 1.0 / np.where(ok, norm, 1.0)
        nx, ny = -cy * inv, cx * inv
        rx = x[idx] - x0[seg]
        ry = y[idx] - y0[seg]
        dist = np.abs(rx * nx[seg] + ry * ny[seg])
        if not ok.all():
            # a degenerate chord (both ends on one spot): distance to that spot instead
            bad = ~ok[seg]
            dist[bad] = np.hypot(rx[bad], ry[bad])
        dmax = np.maximum.reduceat(dist, _segment_offsets(s, e))
        k = idx[_first_per_segment(dist == dmax[seg], seg)]    # (S,) farthest point per segment
        cut = dmax > thr
        if not cut.any():
            keep_s.append(s)
            keep_e.append(e)
            break
        keep_s.append(s[~cut])
        keep_e.append(e[~cut])
        # Cut at k: the farthest point starts the right piece (disjoint pieces, so that two
        # lines meeting at a corner share no point and their fits stay independent).
        sc, ec, kc = s[cut], e[cut], k[cut]
        ns = np.stack((sc, kc), 1).ravel()
        ne = np.stack((kc, ec), 1).ravel()
        # Pieces too short to be a line are not split further but kept: the merge step may
        # give their points back to a neighbouring wall (e.g. the last points before a corner).
        big = (ne - ns) >= min_pts
        keep_s.append(ns[~big])
        keep_e.append(ne[~big])
        s, e = ns[big], ne[big]
    s = np.concatenate(keep_s)
    e = np.concatenate(keep_e)
    order = np.argsort(s, kind='stable')
    return s[order], e[order]


def _segment_offsets(starts: I64, ends: I64) -> I64:
    lens = ends - starts
    return np.cumsum(lens) - lens


class GridMapReference:
    """Local map as a grid of cells, each a small line element (centroid + normal).

    Point-to-line residuals do not care where along a wall the matched point lies, so one
    representative per ``cell_m`` cell loses nothing, and a lookup in the 3x3 cells around a
    query replaces a KD-tree search (which costs ~2 us per point with scipy here). Cells
    average the normals of their points (estimated once per keyframe in scan order) with the
    doubled-angle mean, so that opposite signs agree; cells whose normals disagree (corners,
    clutter) are dropped. With ``oriented=True`` the normals given to ``add`` face the sensor
    that saw them and cells average them as vectors: the two faces of a thin wall (an office
    partition, a door jamb) stay apart, a cell holding both is dropped, and ``icp_point_to_line``
    matches a scan point only to elements facing the scanner.
    """

    def __init__(self, max_keyframes: int, cell_m: float = 0.2, oriented: bool = False) -> None:
        self.frames: deque[tuple[F64, F64]] = deque(maxlen=max_keyframes)
        self.cell = float(cell_m)
        self.oriented = bool(oriented)
        self.points = np.zeros((0, 2))
        self.normals = np.zeros((0, 2))
        self._grid = np.zeros(0, np.int64)
        self._shape = (0, 0)
        self._origin = np.zeros(2)

    def add(self, pts_world: F64, normals_world: F64) -> None:
        """Add one keyframe (its usable points and their normals, map frame) and rebuild."""
        self.frames.append((pts_world, normals_world))
        pts = np.concatenate([f[0] for f in self.frames])
        nrm = np.concatenate([f[1] for f in self.frames])
        self.points = np.zeros((0, 2))
        if pts.shape[0] == 0:
            return
        g = self.cell
        # two empty cells of border: every 3x3 neighbourhood of a clamped query is inside
        self._origin = pts.min(0) - 2 * g
        ij = np.floor((pts - self._origin) / g).astype(np.int64)
        H, W = int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3
        key = ij[:, 0] * W + ij[:, 1]
        ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        cx = np.bincount(inv, pts[:, 0]) / cnt
        cy = np.bincount(inv, pts[:, 1]) / cnt
        phi2 = 2.0 * np.arctan2(nrm[:, 1], nrm[:, 0])
        c2 = np.bincount(inv, np.cos(phi2)) / cnt
        s2 = np.bincount(inv, np.sin(phi2)) / cnt
        keep = np.hypot(c2, s2) > 0.8
        if not keep.any():
            return
        phi = 0.5 * np.arctan2(s2, c2)
        if self.oriented:
            # the axis from the doubled-angle mean, its sign from the points' normals (majority)
            side = np.bincount(inv, nrm[:, 0] * np.cos(phi)[inv] + nrm[:, 1] * np.sin(phi)[inv])
            phi = np.where(side < 0, phi + math.pi, phi)
        phi = phi[keep]
        self.points = np.column_stack((cx[keep], cy[keep]))
        self.normals = np.column_stack((np.cos(phi), np.sin(phi)))
        ukey = ukey[keep]
        # Dilate: every cell in the 3x3 neighbourhood of an element points to the element whose
        # centroid is nearest to the cell centre, so that a query is one gather.
        target = (ukey[:, None] + (_OFF[:, 0] * W + _OFF[:, 1])).ravel()          # (E*9,)
        src = np.repeat(np.arange(ukey.shape[0]), _OFF.shape[0])
        tc_i, tc_j = np.divmod(target, W)
        d2 = ((tc_i + 0.5) * g + self._origin[0] - self.points[src, 0]) ** 2 \
            + ((tc_j + 0.5) * g + self._origin[1] - self.points[src, 1]) ** 2
        o = np.lexsort((d2, target))
        first = np.ones(o.shape[0], bool)
        first[1:] = target[o][1:] != target[o][:-1]
        grid = np.full(H * W, -1, np.int64)
        grid[target[o[first]]] = src[o[first]]
        self._grid = grid
        self._shape = (H, W)
        self._hi = np.array([H - 1, W - 1], np.int64)

    def query(self, q: F64, gate: float) -> tuple[F64, NDArray[np.int64]]:
        """Map element near each query point (Q, 2): the nearest to its cell's centre.

        Returns:
            distances (Q,) to the element's centroid [m] (inf where none, or beyond ``gate``)
            and element indices (Q,) (valid indices even where the distance is inf).
        """
        if self.points.shape[0] == 0:
            return np.full(q.shape[0], np.inf), np.zeros(q.shape[0], np.int64)
        H, W = self._shape
        ij = ((q - self._origin) * (1.0 / self.cell)).astype(np.int64)
        # ufuncs rather than np.clip, whose Python-level checks cost more than the clipping
        np.maximum(ij, 0, out=ij)
        np.minimum(ij, self._hi, out=ij)
        k = self._grid[ij[:, 0] * W + ij[:, 1]]
        kk = np.maximum(k, 0)
        diff = self.points[kk] - q
        d = np.hypot(diff[:, 0], diff[:, 1])
        d[(k < 0) | (d > gate)] = np.inf
        return d, kk

    def __len__(self) -> int:
        return int(self.points.shape[0])


_OFF = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], np.int64)


_OFF = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], np.int64)
