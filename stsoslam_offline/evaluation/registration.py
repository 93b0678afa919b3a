"""Rigid 2-D registration of a map's wall evidence to a floor plan's wall segments.

Used by the floor-plan checks (FLOORPLAN.md: "the map is first brought into the plan's frame").

* Global initialisation (no start pose): a correlative search in the spirit of Olson's
  real-time correlative scan matching — the plan's walls become a likelihood field
  ``exp(-d² / 2σ²)`` on a coarse grid (``scipy.ndimage.distance_transform_edt``); for each of a set
  of rotations the rotated evidence is rasterised and cross-correlated with the field by FFT,
  which scores every translation at once. The best few (rotation, translation) peaks are refined.
* Refinement: point-to-segment ICP, Gauss–Newton on the exact point-to-segment distance with a
  Cauchy robust kernel (iteratively reweighted) and a correspondence gate that shrinks over the
  iterations, so clutter, rubble and unmapped parts of the plan do not pull the fit.

A transform is the (3,) pose ``T = (x, y, theta)`` of the map frame in the plan frame:
``p_plan = transform_points(T, p_map)``.
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.geometry import transform_points, wrap_angle

F64 = NDArray[np.float64]


def sample_segments(segs: F64, step_m: float) -> F64:
    """(M, 2) points every ``step_m`` along each of the (K, 2, 2) segments (ends included)."""
    segs = np.asarray(segs, float).reshape(-1, 2, 2)
    if segs.shape[0] == 0:
        return np.zeros((0, 2))
    out = []
    for a, b in segs:
        n = max(2, int(math.ceil(np.hypot(*(b - a)) / step_m)) + 1)
        f = np.linspace(0.0, 1.0, n)[:, None]
        out.append(a + f * (b - a))
    return np.vstack(out)


def voxel_downsample(points: F64, cell_m: float, max_points: int = 4000) -> F64:
    """One point (the mean) per ``cell_m`` square, then a deterministic stride to ``max_points``."""
    pts = np.asarray(points, float).reshape(-1, 2)
    if pts.shape[0] == 0:
        return pts
    keys = np.floor(pts / cell_m).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = int(inv.max()) + 1
    sums = np.zeros((n, 2))
    np.add.at(sums, inv, pts)
    cnt = np.bincount(inv, minlength=n)[:, None]
    out = sums / cnt
    if out.shape[0] > max_points:
        out = out[:: int(math.ceil(out.shape[0] / max_points))]
    return out


def _closest_on(points: F64, segs: F64, cand: NDArray[np.intp]) -> tuple[F64, F64, NDArray[np.intp]]:
    """Closest point among candidate segments ``cand`` (N, C) for each point."""
    a = segs[cand, 0]                                # (N, C, 2)
    d = segs[cand, 1] - a
    dd = np.maximum(np.einsum('nkj,nkj->nk', d, d), 1e-18)
    w = points[:, None, :] - a
    t = np.clip(np.einsum('nkj,nkj->nk', w, d) / dd, 0.0, 1.0)
    q = a + t[..., None] * d
    r2 = np.sum((points[:, None, :] - q) ** 2, axis=-1)
    j = np.argmin(r2, axis=1)
    rows = np.arange(points.shape[0])
    return np.sqrt(r2[rows, j]), q[rows, j], cand[rows, j]


class SegmentIndex:
    """Nearest-segment queries against a fixed set of (K, 2, 2) segments.

    Small sets are searched exhaustively; larger ones through a k-d tree of points sampled along
    the segments (``step_m`` apart): the exact closest point is then taken over the segments of the
    ``k`` nearest samples, which contains the true nearest segment except in pathological layouts.
    """

    def __init__(self, segs: F64, step_m: float = 0.1, k: int = 6) -> None:
        from scipy.spatial import cKDTree
        self.segs = np.asarray(segs, float).reshape(-1, 2, 2)
        self.k = k
        self.tree = None
        if self.segs.shape[0] > 48:
            pts, ids = [], []
            for i, (a, b) in enumerate(self.segs):
                n = max(2, int(math.ceil(np.hypot(*(b - a)) / step_m)) + 1)
                f = np.linspace(0.0, 1.0, n)[:, None]
                pts.append(a + f * (b - a))
                ids.append(np.full(n, i, np.intp))
            self.tree = cKDTree(np.vstack(pts))
            self.sample_seg = np.concatenate(ids)

    def closest(self, points: F64, chunk: int = 4096) -> tuple[F64, F64, NDArray[np.intp]]:
        """``(dist (N,), closest (N, 2), seg_index (N,))`` for (N, 2) points."""
        N = points.shape[0]
        dist = np.empty(N)
        closest = np.empty((N, 2))
        idx = np.empty(N, np.intp)
        K = self.segs.shape[0]
        for s in range(0, N, chunk):
            p = points[s:s + chunk]
            if self.tree is None:
                cand = np.broadcast_to(np.arange(K), (p.shape[0], K))
            else:
                _, nn = self.tree.query(p, k=self.k)
                cand = self.sample_seg[nn]
            d, q, j = _closest_on(p, self.segs, cand)
            dist[s:s + chunk], closest[s:s + chunk], idx[s:s + chunk] = d, q, j
        return dist, closest, idx


def point_segment_closest(points: F64, segs: F64) -> tuple[F64, F64, NDArray[np.intp]]:
    """Closest point on any of the (K, 2, 2) segments for each of the (N, 2) points (exhaustive).

    Returns:
        ``(dist (N,), closest (N, 2), seg_index (N,))``.
    """
    segs = np.asarray(segs, float).reshape(-1, 2, 2)
    out_d, out_q, out_i = [], [], []
    for s in range(0, points.shape[0], 1024):
        p = points[s:s + 1024]
        d, q, j = _closest_on(p, segs, np.broadcast_to(np.arange(segs.shape[0]), (p.shape[0], segs.shape[0])))
        out_d.append(d), out_q.append(q), out_i.append(j)
    if not out_d:
        return np.zeros(0), np.zeros((0, 2)), np.zeros(0, np.intp)
    return np.concatenate(out_d), np.concatenate(out_q), np.concatenate(out_i)


def icp_point_to_segment(points: F64, segs: F64 | SegmentIndex, init: F64, *, gate_m: float = 2.0,
                         final_gate_m: float = 0.3, kernel_m: float = 0.1, iterations: int = 40
                         ) -> tuple[F64, dict]:
    """Robust point-to-segment ICP (Gauss–Newton, Cauchy weights, shrinking gate).

    Args:
        points: (N, 2) map evidence in the map frame [m].
        segs: (K, 2, 2) plan walls [m].
        init: (3,) initial map-in-plan pose.
        gate_m, final_gate_m: correspondence gate at the first / last iteration [m].
        kernel_m: Cauchy kernel width c: weight = 1 / (1 + (d / c)²).
    Returns:
        ``(T (3,), info)`` with ``rmse_m`` (inliers within 0.2 m), ``inlier_fraction``, ``score``.
    """
    index = segs if isinstance(segs, SegmentIndex) else SegmentIndex(segs)
    segs = index.segs
    T = np.asarray(init, float).copy()
    for it in range(iterations):
        f = it / max(1, iterations - 1)
        gate = gate_m * (final_gate_m / gate_m) ** min(1.0, 2.0 * f)
        c, s = math.cos(T[2]), math.sin(T[2])
        q = transform_points(T, points)
        dist, closest, idx = index.closest(q)
        use = dist < gate
        if np.count_nonzero(use) < 3:
            break
        # gradient direction of the distance: (q - closest)/d, or the segment normal when d ~ 0
        diff = q - closest
        dvec = segs[idx, 1] - segs[idx, 0]
        normal = np.column_stack((-dvec[:, 1], dvec[:, 0]))
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        small = dist < 1e-9
        g = np.where(small[:, None], normal, diff / np.maximum(dist, 1e-12)[:, None])
        r = np.where(small, 0.0, dist)
        # d q / d theta = dR/dtheta p
        dq_dth = np.column_stack((-s * points[:, 0] - c * points[:, 1], c * points[:, 0] - s * points[:, 1]))
        J = np.column_stack((g[:, 0], g[:, 1], np.einsum('nj,nj->n', g, dq_dth)))
        w = np.where(use, 1.0 / (1.0 + (r / kernel_m) ** 2), 0.0)
        H = (J * w[:, None]).T @ J + np.diag([1e-9, 1e-9, 1e-9])
        b = (J * w[:, None]).T @ r
        try:
            delta = -np.linalg.solve(H, b)
        except np.linalg.LinAlgError:
            break
        T = T + delta
        T[2] = float(wrap_angle(T[2]))
        if np.hypot(delta[0], delta[1]) < 1e-6 and abs(delta[2]) < 1e-7 and f > 0.5:
            break
    q = transform_points(T, points)
    dist, _, _ = index.closest(q)
    inl = dist < 0.2
    info = {'iterations': it + 1,
            'rmse_m': float(np.sqrt(np.mean(dist[inl] ** 2))) if np.any(inl) else None,
            'inlier_fraction': float(np.mean(inl)) if dist.size else 0.0,
            'score': float(np.mean(np.exp(-0.5 * (dist / 0.1) ** 2))) if dist.size else 0.0}
    return T, info


def _likelihood_field(segs: F64, cell: float, sigma: float, margin: float) -> tuple[F64, F64]:
    from scipy.ndimage import distance_transform_edt
    lo = segs.reshape(-1, 2).min(axis=0) - margin
    hi = segs.reshape(-1, 2).max(axis=0) + margin
    W = int(math.ceil((hi[0] - lo[0]) / cell)) + 1
    H = int(math.ceil((hi[1] - lo[1]) / cell)) + 1
    occ = np.zeros((H, W), bool)
    pts = sample_segments(segs, cell * 0.5)
    ij = np.floor((pts - lo) / cell).astype(int)
    occ[ij[:, 1], ij[:, 0]] = True
    d = distance_transform_edt(~occ) * cell
    return np.exp(-0.5 * (d / sigma) ** 2), lo


def global_search(points: F64, segs: F64, *, angle_step_deg: float = 2.0, cell_m: float = 0.25,
                  sigma_m: float = 0.35, candidates: int = 6) -> list[tuple[float, F64]]:
    """Correlative search over rotation and translation; the best ``candidates`` peaks.

    Returns:
        list of ``(score, T (3,))``, best first, with distinct rotations (> 10°) or positions (> 2 m).
    """
    span = float(np.max(np.ptp(segs.reshape(-1, 2), axis=0)))
    cell_m = max(cell_m, span / 160.0)        # bound the FFT size on large plans (a mine panel)
    sigma_m = max(sigma_m, 1.5 * cell_m)
    L, lo = _likelihood_field(segs, cell_m, sigma_m, margin=3.0)
    HL, WL = L.shape
    centre = points.mean(axis=0)
    p0 = points - centre
    ext = float(np.max(np.linalg.norm(p0, axis=1))) if p0.size else 1.0
    hA = wA = int(math.ceil(2 * ext / cell_m)) + 2
    shape = (HL + hA, WL + wA)
    FL = np.fft.rfft2(L, s=shape)
    peaks: list[tuple[float, F64]] = []
    for th in np.deg2rad(np.arange(0.0, 360.0, angle_step_deg)):
        c, s = math.cos(th), math.sin(th)
        q = p0 @ np.array([[c, s], [-s, c]])
        qmin = -ext
        ij = np.floor((q - qmin) / cell_m).astype(int)
        A = np.zeros((hA, wA))
        np.add.at(A, (ij[:, 1], ij[:, 0]), 1.0)
        C = np.fft.irfft2(FL * np.conj(np.fft.rfft2(A, s=shape)), s=shape)
        # Keep a few local maxima per rotation (coarse non-maximum suppression by stride).
        flat = np.argsort(C, axis=None)[-3:][::-1]
        for k in flat:
            kr, kc = np.unravel_index(k, C.shape)
            sr = kr if kr < HL else kr - shape[0]
            sc = kc if kc < WL else kc - shape[1]
            t = lo + np.array([sc, sr], float) * cell_m - qmin
            # T maps map points p to c R p + t' with p0 = p - centre: t' = t - R centre
            Rc = np.array([c * centre[0] - s * centre[1], s * centre[0] + c * centre[1]])
            peaks.append((float(C[kr, kc]) / max(1, points.shape[0]),
                          np.array([t[0] - Rc[0], t[1] - Rc[1], float(wrap_angle(th))])))
    peaks.sort(key=lambda x: -x[0])
    chosen: list[tuple[float, F64]] = []
    for sc, T in peaks:
        if all(abs(float(wrap_angle(T[2] - U[2]))) > math.radians(10) or np.hypot(*(T[:2] - U[:2])) > 2.0
               for _, U in chosen):
            chosen.append((sc, T))
        if len(chosen) >= candidates:
            break
    return chosen


def register_map_to_plan(evidence: F64, plan_walls: F64, init: F64 | None = None
                         ) -> tuple[F64, dict]:
    """Pose of the map frame in the plan frame.

    Args:
        evidence: (N, 2) map wall evidence (occupied cell centres, sampled line landmarks) [m].
        plan_walls: (K, 2, 2) plan wall segments [m].
        init: (3,) initial pose (from the plan's start pose) or None for a global search.
    Returns:
        ``(T (3,), info)``; ``info`` has ``method``, ``rmse_m``, ``inlier_fraction`` and ``score``.
    Raises:
        EvaluationError: no evidence.
    """
    pts = voxel_downsample(evidence, 0.1, 3000)
    if pts.shape[0] < 3:
        raise EvaluationError('the map has fewer than 3 wall points; cannot register it to the plan')
    segs = np.asarray(plan_walls, float)
    index = SegmentIndex(segs)
    if init is not None:
        T, info = icp_point_to_segment(pts, index, np.asarray(init, float), gate_m=2.0)
        info['method'] = 'start pose + point-to-segment ICP (Cauchy)'
        # A poor fit from the start pose (large drift at the first scan is impossible, but a
        # wrong start heading in the plan is not): fall back to the global search.
        if info['inlier_fraction'] >= 0.5:
            info['initial'] = [float(v) for v in init]
            return T, info
    best: tuple[F64, dict] | None = None
    coarse = voxel_downsample(pts, 0.25, 800)
    for _, T0 in global_search(coarse, segs):
        T, info = icp_point_to_segment(coarse, index, T0, gate_m=1.5, iterations=25)
        if best is None or info['score'] > best[1]['score']:
            best = (T, info)
    assert best is not None   # global_search returns at least one candidate
    T, info = icp_point_to_segment(pts, index, best[0], gate_m=0.6, final_gate_m=0.3, iterations=30)
    info['method'] = ('global correlative search + point-to-segment ICP (Cauchy)' if init is None else
                      'start pose rejected (poor fit); global correlative search + ICP')
    return T, info
