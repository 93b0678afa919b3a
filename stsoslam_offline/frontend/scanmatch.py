"""Odometry refinement by scan-to-local-map ICP (``--odometry icp``).

Point-to-line ICP (the 2-D case of point-to-plane: Chen & Medioni 1992; Censi's PLICP,
ICRA 2008, uses the same residual), against a bounded local map made of the last
``icp_local_map_keyframes`` keyframe scans (KISS-ICP's idea of registering to a local map
rather than to the previous scan: Vizzo et al., RA-L 2023). The map (``GridMap``) is a grid of
``icp_cell_m`` cells, each a small line element: the centroid of its points and their mean
normal (normals from a PCA over 5 neighbours in scan order). The residual of a scan point p
(map frame, pose x) and the element q with normal n near it is r = n . (p - q), with the
Jacobian dr/d(t_x, t_y, theta) = (n_x, n_y, n . perp(R s)). Gauss-Newton steps use Huber
weights and a weak prior on the odometry guess; afterwards, eigen-directions of the data
information weaker than 1 / ``icp_degenerate_sigma_m``^2 are reset to the guess (a corridor's
axis stays with odometry instead of sliding). A scan becomes a keyframe after
``icp_keyframe_distance_m`` / ``icp_keyframe_angle_deg`` of refined motion, and only when it
matched with an RMS residual under 2 cm (unless the map would fall out of sight), so that a
bad match does not corrupt the map for the following scans.

Budget (measured on Intel on a 2-core machine shared with other jobs): ~0.25 ms CPU per scan,
~3.3 s CPU to match all 13,631 scans (session 6: numba loops for a GridMap's correspondences,
its cells and its dilation, and the scan's points — ``ICP_KERNEL``; 7.9 s with the numpy
reference, 11.3 s before session 5's table gather; the poses are bitwise-identical either way:
benchmarks/profile/frontend_render_s6.csv). The two matrix products of an iteration (R s and
J^T W J) stay numpy's: its BLAS sums in its own order (fused multiply-adds), and the kernels
leave those sums to it so that nothing changes by a bit. Mean 3.9 iterations (the gate
schedule needs 3). Matching every scan is
the default because Intel's scan stamps come in bursts (34 % of consecutive gaps < 20 ms): the
odometry at a late stamp is wrong while turning, and only a match recovers the scan's pose.
``icp_min_distance_m`` / ``icp_min_angle_deg`` > 0 skip scans after little odometry motion (their
pose follows odometry from the last refined pose; a scan stamped within ``icp_burst_gap_s`` of
the previous one is always matched): 0.1 m / 3 deg saves ~30 % of the time at a cost in accuracy.
Why not open3d's registration: its point-to-plane estimator is 3-D, and a planar scan leaves
z / roll / pitch unconstrained (rank-deficient normal equations); its point-to-point ICP is about
as fast as this matcher on 180-point scans (0.60 vs 0.54 ms per scan pair) but point-to-point
converges worse along walls and has no degeneracy handling. scipy's cKDTree local map
(``icp_map: kdtree``, k-NN normals) is kept for comparison; the grid map is twice as fast and
was more accurate on Intel (same benchmark).

A match is rejected (the pose falls back to the odometry guess) when it has fewer than
``icp_min_inliers`` correspondences within the final gate, or when it moves the guess by more
than ``icp_max_correction_m`` / ``icp_max_correction_deg``.

Fast in-place turns (session 8, issue 6; both off by default). At Intel's stamp bursts the raw
odometry at a late stamp lags and then catches up, so the guess (last refined pose ⊕ odometry
increment) can be 13-20 deg off and, with a slightly different local map, ICP lands in a wrong
minimum (the repeated log's lap 2 at 1,527 s: 54 inliers, RMSE 0.064 m, where lap 1 found 168 and
0.019 m), which then becomes a keyframe and holds the error. ``icp_turn_search``: a *poor* match
(RMS residual above ``icp_poor_rmse_m`` or fewer than ``icp_poor_inliers`` inliers, or beyond the
correction limits) is checked by a coarse correlative rotation search around the guess
(``pose_scores``, Olson ICRA 2009; Cartographer's real-time matcher searches likewise before its
optimisation), and ICP runs again from a rotation that scores clearly better. ``icp_catchup_guess``:
after a match that corrected its guess's rotation by ``icp_catchup_min_deg`` or more, the next
poor or too large match is measured against (and, ``icp_catchup_retry``, run from) the guess
without that correction, the pose the odometry's catch-up implies. ``IcpOdometry.last_quality``
(``IcpQuality``) is the per-scan signal (matched, inliers, RMSE, poor, which of these fired);
``IcpStats.poor`` counts poor updates. Measured: ``bench.icp_quality``,
benchmarks/frontend/SECTION.md (session 8).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend.icp_gate import IcpGate
from stsoslam_offline.geometry import transform_points
from stsoslam_offline.jit import njit
from stsoslam_offline.types import Scan

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

F64 = NDArray[np.float64]

_NORMAL_NEIGHBOURS = 6
_HUBER_M = 0.05            # Huber threshold of the point-to-line residual [m]
_PRIOR_SIGMA_M = 0.5       # weak prior on the odometry guess (only matters in degenerate scenes)
_PRIOR_SIGMA_RAD = np.deg2rad(10.0)
_RESIDUAL_SIGMA_M = 0.03   # scale of the residuals against the prior
# an eigen-direction of the data information below this is "unconstrained" (1/(5 cm)^2 with the
# residual sigma of 3 cm, i.e. the scan locates the robot worse than 5 cm along it)
_MIN_INFORMATION = 1.0 / 0.05 ** 2
# oriented maps: an element whose normal points away from the scanner by more than
# acos(0.3) ~ 73 deg from the grazing plane ... i.e. n . (q - sensor) / |q - sensor| >= 0.3, is
# the far face of a wall and is not matched
_FACING_COS = 0.3
_KEYFRAME_MAX_RMSE_M = 0.02   # a scan becomes a keyframe only if it matched at least this well
_STOP_M = 5e-4             # converged when a step moves less than this ...
_STOP_RAD = np.deg2rad(0.03)   # ... and turns less than this
_SENTINEL_M = 1e300        # GridMap.table's "no element" row: farther than any gate


def _solve_spd3(a11: float, a12: float, a13: float, a22: float, a23: float, a33: float,
                b1: float, b2: float, b3: float) -> tuple[float, float, float] | None:
    """Solve a symmetric positive-definite 3x3 system by Cholesky; None if not SPD."""
    if a11 <= 0:
        return None
    l11 = math.sqrt(a11)
    l21 = a12 / l11
    l31 = a13 / l11
    d2 = a22 - l21 * l21
    if d2 <= 0:
        return None
    l22 = math.sqrt(d2)
    l32 = (a23 - l31 * l21) / l22
    d3 = a33 - l31 * l31 - l32 * l32
    if d3 <= 0:
        return None
    l33 = math.sqrt(d3)
    y1 = b1 / l11
    y2 = (b2 - l21 * y1) / l22
    y3 = (b3 - l31 * y1 - l32 * y2) / l33
    x3 = y3 / l33
    x2 = (y2 - l32 * x3) / l22
    x1 = (y1 - l21 * x2 - l31 * x3) / l11
    return x1, x2, x3


# How icp_point_to_line finds a GridMap's correspondences: 'numba' (the compiled loop, the
# default) or 'numpy' (the reference the kernel is tested against; the same poses bit for bit)
ICP_KERNEL = 'numba'


def _resolve_kernel(kernel: str | None) -> str:
    k = ICP_KERNEL if kernel is None else str(kernel)
    if k not in ('numba', 'numpy'):
        raise ValueError(f"icp kernel must be 'numba' or 'numpy', got {k!r}")
    return k


def _grid_correspond_numpy(rot: F64, xy: F64, table: F64, cells: NDArray[np.int64], origin: F64,
                           shape: tuple[int, int], inv_cell: float, gate: float, reach: float,
                           oriented: bool, c: float, s: float, sensor: tuple[float, float],
                           w_res: float) -> tuple[F64, F64]:
    """One ICP iteration's correspondences against a ``GridMap`` (numpy reference).

    Args:
        rot: (K, 2) the scan points rotated by the pose's heading (R s) [m].
        xy: (2,) the pose's translation [m]; c, s: cos / sin of its heading.
        table, cells, origin, shape, inv_cell: the map's element table (E + 1, 4), cell -> element
            (-1: none), grid origin (2,) [m], (H, W) and 1 / cell size [1/m].
        gate: gate on |r| [m]; ``gate + reach`` gates the distance to the element's centroid.
        oriented, sensor: match only elements facing the scanner at ``sensor`` (robot frame).
        w_res: information of one residual [1/m^2] (the Huber weight's ceiling).
    Returns:
        A (I, 4): the inlier rows (n_x, n_y, n . perp(R s), -r) in scan order, and
        Aw (I, 3): their first three columns times the Huber weight of r.
    """
    q = rot + xy
    # GridMap.query inlined: the same cell, element and distances, fewer numpy calls
    ij = ((q - origin) * inv_cell).astype(np.int64)
    # the cell, clamped to the grid per axis (GridMap.query's maximum / minimum), flat
    flat = np.ravel_multi_index((ij[:, 0], ij[:, 1]), shape, mode='clip')
    # (K, 4): p_x, p_y, n_x, n_y (take: a third of fancy indexing's cost on rows)
    P = table.take(cells.take(flat), axis=0)
    n = P[:, 2:]
    dq = P[:, :2] - q                              # element - point
    d = np.hypot(dq[:, 0], dq[:, 1])
    e = n * dq
    J = np.empty((q.shape[0], 4))
    # J[:, 3] = n . (element - point) = -r exactly (IEEE negation commutes with * and +);
    # |r|, the Huber weights and r . r are unchanged and the caller negates M[:, 3] back
    np.add(e[:, 0], e[:, 1], out=J[:, 3])
    J[:, 0:2] = n
    f = rot * P[:, 3:1:-1]                         # (rot_x n_y, rot_y n_x)
    np.subtract(f[:, 0], f[:, 1], out=J[:, 2])
    use = (d <= gate + reach) & (np.abs(J[:, 3]) <= gate)
    if oriented:
        # the element must not face away from the scanner: a wall's far face is not what
        # the beam hit (grazing elements, whose sign is uncertain, are let through)
        sx = xy[0] + c * sensor[0] - s * sensor[1]
        sy = xy[1] + s * sensor[0] + c * sensor[1]
        vx, vy = q[:, 0] - sx, q[:, 1] - sy
        use &= (n[:, 0] * vx + n[:, 1] * vy) < _FACING_COS * np.hypot(vx, vy)
    A = J.compress(use, axis=0)                    # J[use], faster on rows
    w = np.minimum(w_res, (w_res * _HUBER_M) / np.maximum(np.abs(A[:, 3]), 1e-12))   # Huber
    return A, A[:, :3] * w[:, None]


@njit
def _grid_element(qx, qy, ox, oy, inv_cell, H, W, cells, last):
    """The map element of the grid cell holding (qx, qy) (clamped to the grid; ``last``, the far
    sentinel, for an empty cell): the lookup the ICP kernels share."""
    i = np.int64((qx - ox) * inv_cell)       # truncation toward zero, as astype(int64)
    j = np.int64((qy - oy) * inv_cell)
    if i < 0:
        i = 0
    elif i > H - 1:
        i = H - 1
    if j < 0:
        j = 0
    elif j > W - 1:
        j = W - 1
    e = cells[i * W + j]
    return last if e < 0 else e


@njit
def _grid_correspond_kernel(rot, x, y, table, cells, ox, oy, H, W, inv_cell, gate, dist_gate,
                            oriented, sx, sy, w_res, huber_num, A, Aw):
    """``_grid_correspond_numpy`` as one loop over the scan points: the same cells, elements,
    gates and arithmetic (element by element, in the same order of operations), written into
    the first I rows of ``A`` (K, 4) and ``Aw`` (K, 3); returns I.

    ``dist_gate`` = gate + reach [m]; (sx, sy): the scanner in the map frame [m]; ``huber_num``
    = w_res * Huber threshold. ``cells`` (H * W,) int64, ``table`` (E + 1, 4) with the far
    sentinel last (what index -1 takes in the reference).
    """
    K = rot.shape[0]
    last = table.shape[0] - 1
    dist_gate2_lo = dist_gate * dist_gate * (1.0 - 1e-9)
    dist_gate2_hi = dist_gate * dist_gate * (1.0 + 1e-9)
    n = 0
    for k in range(K):
        rx = rot[k, 0]
        ry = rot[k, 1]
        qx = rx + x
        qy = ry + y
        e = _grid_element(qx, qy, ox, oy, inv_cell, H, W, cells, last)
        nx = table[e, 2]
        ny = table[e, 3]
        dqx = table[e, 0] - qx
        dqy = table[e, 1] - qy
        rr = nx * dqx + ny * dqy                    # -r
        if not abs(rr) <= gate:
            continue
        # hypot(dqx, dqy) <= dist_gate, decided on the squared distance when it is clear by far
        # more than its rounding (a few ulp), else by hypot itself: the reference's decisions
        d2 = dqx * dqx + dqy * dqy
        if d2 > dist_gate2_hi:
            continue
        if d2 >= dist_gate2_lo and not math.hypot(dqx, dqy) <= dist_gate:
            continue
        if oriented:
            vx = qx - sx
            vy = qy - sy
            if not (nx * vx + ny * vy < _FACING_COS * math.hypot(vx, vy)):
                continue
        A[n, 0] = nx
        A[n, 1] = ny
        A[n, 2] = rx * ny - ry * nx
        A[n, 3] = rr
        a = abs(rr)
        if a < 1e-12:                               # np.maximum(|r|, 1e-12)
            a = 1e-12
        w = huber_num / a                           # Huber: np.minimum(w_res, w) (no NaN here)
        if w > w_res:
            w = w_res
        Aw[n, 0] = nx * w
        Aw[n, 1] = ny * w
        Aw[n, 2] = A[n, 2] * w
        n += 1
    return n


@njit
def _points_kernel(dirs, r, rmin, hi, hi_is_range_max, sx, sy, out):
    """``IcpOdometry._points``'s numpy path as one loop: the returns with ``rmin <= r`` and
    ``r < hi`` (``hi_is_range_max``: the scan's own range_max, exclusive) or ``r <= hi``
    (max_range_m, inclusive), NaN failing both, as ``dirs[i] * r[i]`` plus the sensor's
    offset (sx, sy) when it is not zero; written into the first K rows of ``out`` (N, 2),
    returns K."""
    n = 0
    shift = sx != 0.0 or sy != 0.0
    for i in range(r.shape[0]):
        v = r[i]
        if not v >= rmin:
            continue
        if hi_is_range_max:
            if not v < hi:
                continue
        elif not v <= hi:
            continue
        px = dirs[i, 0] * v
        py = dirs[i, 1] * v
        if shift:
            px += sx
            py += sy
        out[n, 0] = px
        out[n, 1] = py
        n += 1
    return n


def _pose_scores_numpy(pts: F64, cos_t: F64, sin_t: F64, xy: F64, table: F64,
                       cells: NDArray[np.int64], origin: F64, shape: tuple[int, int],
                       inv_cell: float, gate: float, dist_gate: float, oriented: bool,
                       sensor: tuple[float, float]) -> NDArray[np.int64]:
    """How many points of ``pts`` fit a ``GridMap`` at each of P candidate poses (numpy reference
    of ``_pose_scores_kernel``).

    A point q = R(θ_p) s + t_p fits when the element its cell points to lies within ``dist_gate``
    of it (squared distances compared) and its point-to-line residual |n . (element - q)| is at
    most ``gate``; with ``oriented`` the element must also face the scanner (``sensor``, robot
    frame), as in ``_grid_correspond_numpy``.

    Args:
        pts: (K, 2) robot-frame points [m].
        cos_t, sin_t: (P,) cos / sin of the candidates' headings; xy: (P, 2) their translations [m].
        table, cells, origin, shape, inv_cell: the map's element table (E + 1, 4), cell ->
            element (H W,), grid origin (2,) [m], (H, W) and 1 / cell size [1/m].
        gate: residual gate [m]; dist_gate: gate on the distance to the element's centroid [m].
    Returns:
        (P,) int64 counts of fitting points.
    """
    out = np.zeros(cos_t.shape[0], np.int64)
    dg2 = dist_gate * dist_gate
    for p in range(cos_t.shape[0]):
        c, s = cos_t[p], sin_t[p]
        x, y = xy[p, 0], xy[p, 1]
        qx = c * pts[:, 0] - s * pts[:, 1] + x
        qy = s * pts[:, 0] + c * pts[:, 1] + y
        i = np.clip(((qx - origin[0]) * inv_cell).astype(np.int64), 0, shape[0] - 1)
        j = np.clip(((qy - origin[1]) * inv_cell).astype(np.int64), 0, shape[1] - 1)
        P = table.take(cells.take(i * shape[1] + j), axis=0)
        dqx = P[:, 0] - qx
        dqy = P[:, 1] - qy
        rr = P[:, 2] * dqx + P[:, 3] * dqy
        with np.errstate(over='ignore'):            # the far sentinel squares to inf
            use = (np.abs(rr) <= gate) & (dqx * dqx + dqy * dqy <= dg2)
        if oriented:
            sx = x + c * sensor[0] - s * sensor[1]
            sy = y + s * sensor[0] + c * sensor[1]
            vx, vy = qx - sx, qy - sy
            use &= (P[:, 2] * vx + P[:, 3] * vy) < _FACING_COS * np.hypot(vx, vy)
        out[p] = np.count_nonzero(use)
    return out


@njit
def _pose_scores_kernel(pts, cos_t, sin_t, xy, table, cells, ox, oy, H, W, inv_cell, gate,
                        dist_gate, oriented, sensx, sensy, out):
    """``_pose_scores_numpy`` as loops: the same cells, elements, gates and arithmetic (element
    by element, in the same order of operations); the counts go to ``out`` (P,) int64."""
    K = pts.shape[0]
    last = table.shape[0] - 1
    dg2 = dist_gate * dist_gate
    for p in range(cos_t.shape[0]):
        c = cos_t[p]
        s = sin_t[p]
        x = xy[p, 0]
        y = xy[p, 1]
        sx = x + c * sensx - s * sensy
        sy = y + s * sensx + c * sensy
        n = 0
        for k in range(K):
            qx = c * pts[k, 0] - s * pts[k, 1] + x
            qy = s * pts[k, 0] + c * pts[k, 1] + y
            e = _grid_element(qx, qy, ox, oy, inv_cell, H, W, cells, last)
            dqx = table[e, 0] - qx
            dqy = table[e, 1] - qy
            rr = table[e, 2] * dqx + table[e, 3] * dqy
            if not abs(rr) <= gate:
                continue
            if not dqx * dqx + dqy * dqy <= dg2:
                continue
            if oriented:
                vx = qx - sx
                vy = qy - sy
                if not (table[e, 2] * vx + table[e, 3] * vy < _FACING_COS * math.hypot(vx, vy)):
                    continue
            n += 1
        out[p] = n


def pose_scores(pts: F64, local_map: 'GridMap', poses: ArrayLike, gate_m: float,
                sensor_xy: ArrayLike | None = None, kernel: str | None = None) -> NDArray[np.int64]:
    """Correlative score of candidate poses: how many of ``pts`` fit the map at each.

    The scoring of a correlative scan matcher (Olson, "Real-time correlative scan matching",
    ICRA 2009, whose exhaustive search Cartographer's real-time matcher runs before its
    optimisation), with a hit being a point within ``gate_m`` of a map line element (the
    point-to-line residual of ``icp_point_to_line``) and within ``gate_m`` + 1.5 cells of its
    centroid.

    Args:
        pts: (K, 2) robot-frame points [m].
        local_map: a ``GridMap`` with at least one element.
        poses: (P, 3) candidate poses (x [m], y [m], θ [rad]) in the map frame.
        gate_m: residual gate [m].
        sensor_xy: (2,) scanner in the robot frame (oriented maps only; default the origin).
        kernel: 'numba' | 'numpy' (None: ``ICP_KERNEL``); the same counts either way.
    Returns:
        (P,) int64 counts.
    """
    poses = np.asarray(poses, float).reshape(-1, 3)
    # cos / sin once, in Python's libm, for both paths
    cos_t = np.array([math.cos(t) for t in poses[:, 2].tolist()])
    sin_t = np.array([math.sin(t) for t in poses[:, 2].tolist()])
    xy = np.ascontiguousarray(poses[:, :2])
    sensor = (0.0, 0.0) if sensor_xy is None else (float(sensor_xy[0]), float(sensor_xy[1]))
    dist_gate = gate_m + local_map.cell * 1.5
    inv_cell = 1.0 / local_map.cell
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    if _resolve_kernel(kernel) == 'numba':
        out = np.zeros(poses.shape[0], np.int64)
        _pose_scores_kernel(pts, cos_t, sin_t, xy, local_map.table, local_map._grid,
                            float(local_map._origin[0]), float(local_map._origin[1]),
                            local_map._shape[0], local_map._shape[1], inv_cell, float(gate_m),
                            dist_gate, local_map.oriented, sensor[0], sensor[1], out)
        return out
    return _pose_scores_numpy(pts, cos_t, sin_t, xy, local_map.table, local_map._grid,
                              local_map._origin, local_map._shape, inv_cell, float(gate_m),
                              dist_gate, local_map.oriented, sensor)


def turn_candidates(guess: tuple, found: tuple, half_width_deg: float,
                    step_deg: float) -> F64:
    """Candidate poses of the coarse rotation search: row 0 the match ``found`` itself, then the
    guess's translation with its heading turned by k ``step_deg``, |k ``step_deg``| <=
    ``half_width_deg`` (k = -N..N in order).

    Returns:
        (2 N + 2, 3) poses [m, m, rad] (headings wrapped).
    """
    n = int(math.floor(half_width_deg / step_deg + 1e-9))
    k = np.arange(-n, n + 1, dtype=float)
    out = np.empty((2 * n + 2, 3))
    out[0] = found
    out[1:, 0] = guess[0]
    out[1:, 1] = guess[1]
    out[1:, 2] = (guess[2] + np.radians(k * step_deg) + math.pi) % (2 * math.pi) - math.pi
    return out


@dataclass(frozen=True, slots=True)
class IcpResult:
    """One ICP registration."""
    pose: F64               # (3,) estimated pose of the scan in the map frame
    inliers: int            # correspondences inside the final gate
    rmse_m: float           # RMS point-to-line residual of the inliers [m]
    iterations: int
    converged: bool
    information: F64 | None = None   # (3, 3) data-only Gauss-Newton information at the end
                                     # [1/m^2, 1/(m rad), 1/rad^2] (residual sigma 3 cm)
    weak_directions: int = 0         # eigen-directions left with the guess (degenerate scene)


@dataclass(frozen=True, slots=True)
class IcpQuality:
    """How one ``IcpOdometry.update`` went (``IcpOdometry.last_quality``): the per-scan signal
    for whoever uses the refined increment (e.g. a filter inflating the control noise of a scan
    whose match is poor).

    ``matched``: the refined pose is the match (False: it follows the odometry guess: skipped,
    no map yet, or the match was rejected). ``inliers`` / ``rmse_m``: of the kept match (0 / NaN
    without one). ``poor``: ``matched`` is False or the match is below the poor thresholds
    (``icp_poor_rmse_m``, ``icp_poor_inliers``), judged on the match kept. ``searched`` /
    ``retried`` / ``fired``: the coarse rotation search ran / ICP ran again from a better rotation
    / that second match was kept. ``catchup``: the match was measured against the catch-up guess
    (``icp_catchup_guess``). ``correction_deg``: the kept pose's turn against the guess it was
    measured against [deg].
    """
    matched: bool
    inliers: int
    rmse_m: float
    poor: bool
    searched: bool = False
    retried: bool = False
    fired: bool = False
    correction_deg: float = 0.0
    catchup: bool = False


@dataclass
class IcpStats:
    """Counters of an ``IcpOdometry`` run (for run.json)."""
    scans: int = 0
    matched: int = 0
    rejected_inliers: int = 0
    rejected_correction: int = 0
    skipped_small_motion: int = 0
    keyframes: int = 0
    rmse_m: list = field(default_factory=list)
    poor: int = 0                # updates without a good match (not matched, or below icp_poor_*)
    turn_searched: int = 0       # poor matches checked by the coarse rotation search
    turn_retried: int = 0        # ... where a rotation scored better and ICP ran again from it
    turn_fired: int = 0          # ... where the new match replaced the first (it may still be refused)
    catchup_retried: int = 0     # poor or too large matches after a large correction: ICP ran from the catch-up guess
    catchup_accepted: int = 0    # matches measured against the catch-up guess (they may still be refused)
    extended: bool = False       # as_dict() lists the counters above (a session-8 option is on)

    def as_dict(self) -> dict:
        r = np.asarray(self.rmse_m) if self.rmse_m else np.zeros(0)
        return {'scans': self.scans, 'matched': self.matched,
                'rejected_inliers': self.rejected_inliers,
                'rejected_correction': self.rejected_correction,
                'skipped_small_motion': self.skipped_small_motion, 'keyframes': self.keyframes,
                'median_rmse_m': float(np.median(r)) if r.size else None} | (
                    {'poor': self.poor, 'turn_searched': self.turn_searched,
                     'turn_retried': self.turn_retried, 'turn_fired': self.turn_fired,
                     'catchup_retried': self.catchup_retried,
                     'catchup_accepted': self.catchup_accepted}
                    if self.extended else {})


def scan_points(scan: Scan, max_range_m: float) -> F64:
    """(K, 2) robot-frame returns of ``scan`` closer than ``max_range_m``."""
    with np.errstate(invalid='ignore'):
        ok = scan.valid & (scan.ranges <= max_range_m)
    a = scan.angles[ok] + scan.sensor_pose[2]
    r = scan.ranges[ok]
    return np.column_stack((scan.sensor_pose[0] + r * np.cos(a), scan.sensor_pose[1] + r * np.sin(a)))


def estimate_normals(pts: F64, tree: 'cKDTree', k: int = _NORMAL_NEIGHBOURS) -> tuple[F64, NDArray[np.bool_]]:
    """Unit normals (M, 2) of map points by PCA of their k nearest neighbours, and which are usable.

    A normal is usable when the neighbourhood is line-like: the smaller eigenvalue of the local
    scatter is below a tenth of the larger one.
    """
    m = pts.shape[0]
    if m < 3:
        return np.zeros((m, 2)), np.zeros(m, bool)
    k = min(k, m)
    _, nb = tree.query(pts, k=k)
    q = pts[nb]                                     # (M, k, 2)
    d = q - q.mean(1, keepdims=True)
    sxx = (d[..., 0] ** 2).sum(1)
    syy = (d[..., 1] ** 2).sum(1)
    sxy = (d[..., 0] * d[..., 1]).sum(1)
    # normal = eigenvector of the smaller eigenvalue of [[sxx, sxy], [sxy, syy]]
    ang = 0.5 * np.arctan2(-2.0 * sxy, syy - sxx)
    nrm = np.column_stack((np.cos(ang), np.sin(ang)))
    tr = sxx + syy
    disc = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy ** 2, 0.0))
    lmin = 0.5 * tr - disc
    lmax = 0.5 * tr + disc
    good = (lmax > 1e-12) & (lmin <= 0.1 * lmax)
    return nrm, good


def scan_normals(pts: F64, half_window: int = 2, max_step_m: float = 0.3,
                 viewpoint: ArrayLike | None = None) -> tuple[F64, NDArray[np.bool_]]:
    """Normals of scan-ordered points (K, 2) by PCA over ±``half_window`` neighbours in scan order.

    A window that spans a jump larger than ``max_step_m`` between consecutive points, or that is
    not line-like (smaller scatter eigenvalue above a tenth of the larger), gives no normal.
    With ``viewpoint`` (2,) (the sensor, same frame as ``pts``) every normal is flipped to face
    it, so that the two faces of a thin wall get opposite normals; otherwise the sign is arbitrary.
    """
    K = pts.shape[0]
    w = 2 * half_window + 1
    if K < w:
        return np.zeros((K, 2)), np.zeros(K, bool)
    step = np.hypot(*np.diff(pts, axis=0).T)
    seg = np.concatenate(([0], np.cumsum(step > max_step_m)))
    x, y = pts[:, 0], pts[:, 1]
    # windowed sums by cumulative sums (centred at the window's first point to limit cancellation)
    cs = np.zeros((K + 1, 5))
    cs[1:] = np.cumsum(np.column_stack((x, y, x * x, y * y, x * y)), axis=0)
    S = cs[w:] - cs[:-w]                                   # (K - w + 1, 5) windows [i, i + w)
    mx, my = S[:, 0] / w, S[:, 1] / w
    sxx = S[:, 2] - w * mx * mx
    syy = S[:, 3] - w * my * my
    sxy = S[:, 4] - w * mx * my
    ang = 0.5 * np.arctan2(-2.0 * sxy, syy - sxx)
    disc = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy ** 2)
    lmin = 0.5 * (sxx + syy) - disc
    lmax = 0.5 * (sxx + syy) + disc
    ok_w = (seg[:K - w + 1] == seg[w - 1:]) & (lmax > 1e-12) & (lmin <= 0.1 * lmax)
    nrm = np.zeros((K, 2))
    good = np.zeros(K, bool)
    c = slice(half_window, K - half_window)
    nrm[c, 0] = np.cos(ang)
    nrm[c, 1] = np.sin(ang)
    good[c] = ok_w
    if viewpoint is not None:
        v = np.asarray(viewpoint, float)[:2] - pts
        flip = (nrm[:, 0] * v[:, 0] + nrm[:, 1] * v[:, 1]) < 0
        nrm[flip] *= -1.0
    return nrm, good


class GridMap:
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
        # (E + 1, 4) rows (p_x, p_y, n_x, n_y) of the elements and a last sentinel row (far away,
        # zero normal) that grid cells without an element (-1) index: one gather per ICP iteration
        self.table = np.zeros((0, 4))

    def _cells_numpy(self, pts: F64, g: float) -> tuple:
        """The occupied cells of ``pts`` (N, 2) [m] on a ``g`` grid (numpy reference of
        ``_cells_kernel``; sets ``_origin``): sorted flat cell keys (C,), each point's cell
        (N,), points per cell (C,), the cells' centroids x, y (C,) [m], and (H, W)."""
        # two empty cells of border: every 3x3 neighbourhood of a clamped query is inside
        # column minima (pts.min(0) on an (N, 2) array costs ~6x more; min is exact either way)
        self._origin = np.array((pts[:, 0].min(), pts[:, 1].min())) - 2 * g
        ij = np.floor((pts - self._origin) / g).astype(np.int64)
        H, W = int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3
        key = ij[:, 0] * W + ij[:, 1]
        if H * W <= 64 * key.shape[0]:
            # np.unique(key, return_inverse=True, return_counts=True) without sorting: the
            # same sorted cells, inverse and counts from a dense count over the grid
            cnt_all = np.bincount(key, minlength=H * W)
            ukey = np.flatnonzero(cnt_all)
            lut = np.empty(H * W, np.int64)
            lut[ukey] = np.arange(ukey.shape[0])
            inv = lut[key]
            cnt = cnt_all[ukey]
        else:
            ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        cx = np.bincount(inv, pts[:, 0]) / cnt
        cy = np.bincount(inv, pts[:, 1]) / cnt
        return ukey, inv, cnt, cx, cy, H, W

    def add(self, pts_world: F64, normals_world: F64) -> None:
        """Add one keyframe (its usable points and their normals, map frame) and rebuild."""
        self.frames.append((pts_world, normals_world))
        pts = np.concatenate([f[0] for f in self.frames])
        nrm = np.concatenate([f[1] for f in self.frames])
        self.points = np.zeros((0, 2))
        self.table = np.zeros((0, 4))
        if pts.shape[0] == 0:
            return
        g = self.cell
        if ICP_KERNEL == 'numba':
            pts = np.ascontiguousarray(pts, dtype=np.float64)
            ox, oy, H, W, ukey, inv, cnt, cx, cy = _cells_kernel(pts, g)
            self._origin = np.array((ox, oy))
            if ukey.shape[0] == 0:                  # a sparse extent: np.unique's sort
                ukey, inv, cnt, cx, cy, H, W = self._cells_numpy(pts, g)
        else:
            ukey, inv, cnt, cx, cy, H, W = self._cells_numpy(pts, g)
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
        E = int(np.count_nonzero(keep))
        table = np.empty((E + 1, 4))
        table[:E, 0] = cx[keep]
        table[:E, 1] = cy[keep]
        table[:E, 2] = np.cos(phi)
        table[:E, 3] = np.sin(phi)
        table[E] = (_SENTINEL_M, _SENTINEL_M, 0.0, 0.0)
        self.table = table
        self.points = table[:E, :2]
        self.normals = table[:E, 2:]
        ukey = ukey[keep]
        # Dilate: every cell in the 3x3 neighbourhood of an element points to the element whose
        # centroid is nearest to the cell centre, so that a query is one gather.
        if ICP_KERNEL == 'numba':
            grid = _dilate_kernel(ukey, np.ascontiguousarray(self.points), int(W), int(H * W), g,
                                  float(self._origin[0]), float(self._origin[1]),
                                  _OFF[:, 0] * W + _OFF[:, 1])
        else:
            grid = _dilate_numpy(ukey, self.points, W, H * W, g, self._origin)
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


def _dilate_numpy(ukey: NDArray[np.int64], points: F64, W: int, HW: int, g: float,
                  origin: F64) -> NDArray[np.int64]:
    """GridMap's cell -> element table (numpy reference of ``_dilate_kernel``).

    Every cell in the 3x3 neighbourhood of an element's cell (``ukey`` (E,), flat over ``W``
    columns) points to the element whose centroid (``points`` (E, 2) [m]) is nearest to the
    cell centre (grid of ``g`` [m] cells from ``origin`` (2,)), ties to the first in (element,
    offset) order; other cells hold -1.

    Returns:
        (HW,) int64 element index per cell.
    """
    target = (ukey[:, None] + (_OFF[:, 0] * W + _OFF[:, 1])).ravel()          # (E*9,)
    src = np.repeat(np.arange(ukey.shape[0]), _OFF.shape[0])
    tc_i, tc_j = np.divmod(target, W)
    d2 = ((tc_i + 0.5) * g + origin[0] - points[src, 0]) ** 2 \
        + ((tc_j + 0.5) * g + origin[1] - points[src, 1]) ** 2
    # per target cell the element of least d2, ties to the first in (element, offset) order
    # (what np.lexsort((d2, target)) and taking each target's first gives), by ranking d2
    # once and a scatter-min of the ranks, without the second sort
    nt = target.shape[0]
    o = np.argsort(d2, kind='stable')
    rank = np.empty(nt, np.int64)
    rank[o] = np.arange(nt)
    best = np.full(HW, nt, np.int64)
    np.minimum.at(best, target, rank)
    grid = np.full(HW, -1, np.int64)
    grid[target] = src[o[best[target]]]        # every write to a cell writes the same value
    return grid


@njit
def _cells_kernel(pts, g):
    """``GridMap._cells_numpy``'s dense path in loops: the same origin (column minima less two
    cells), cells (floor of (p - origin) / g), sorted unique keys, inverse, counts and
    centroids (each cell's x and y summed in point order, as ``np.bincount`` does, then divided
    by the count). ``pts`` (N >= 1, 2).

    Returns:
        (origin x, origin y, H, W, keys (C,), inverse (N,), counts (C,), cx (C,), cy (C,));
        keys empty when the grid is sparse (H W > 64 N), where the caller's np.unique sorts.
    """
    n = pts.shape[0]
    mx = pts[0, 0]
    my = pts[0, 1]
    for i in range(1, n):                     # np.min: NaN would win there; none here
        if pts[i, 0] < mx:
            mx = pts[i, 0]
        if pts[i, 1] < my:
            my = pts[i, 1]
    ox = mx - 2 * g
    oy = my - 2 * g
    ii = np.empty(n, np.int64)
    jj = np.empty(n, np.int64)
    imax = 0
    jmax = 0
    for i in range(n):
        a = np.int64(math.floor((pts[i, 0] - ox) / g))
        b = np.int64(math.floor((pts[i, 1] - oy) / g))
        ii[i] = a
        jj[i] = b
        if i == 0 or a > imax:
            imax = a
        if i == 0 or b > jmax:
            jmax = b
    H = imax + 3
    W = jmax + 3
    empty = np.zeros(0, np.int64)
    if H * W > 64 * n:                        # sparse: the caller sorts (np.unique) instead
        return ox, oy, H, W, empty, empty, empty, np.zeros(0), np.zeros(0)
    # a dense count over the grid: the sorted cells, inverse and counts of np.unique
    lut = np.full(H * W, -1, np.int64)
    key = ii * W + jj
    for i in range(n):
        lut[key[i]] = 0
    C = 0
    for c in range(H * W):
        if lut[c] == 0:
            lut[c] = C
            C += 1
    ukey = np.empty(C, np.int64)
    for c in range(H * W):
        if lut[c] >= 0:
            ukey[lut[c]] = c
    inv = np.empty(n, np.int64)
    cnt = np.zeros(C, np.int64)
    sx = np.zeros(C)
    sy = np.zeros(C)
    for i in range(n):
        k = lut[key[i]]
        inv[i] = k
        cnt[k] += 1
        sx[k] += pts[i, 0]
        sy[k] += pts[i, 1]
    cx = np.empty(C)
    cy = np.empty(C)
    for k in range(C):
        cx[k] = sx[k] / cnt[k]
        cy[k] = sy[k] / cnt[k]
    return ox, oy, H, W, ukey, inv, cnt, cx, cy


@njit
def _dilate_kernel(ukey, points, W, HW, g, ox, oy, off):
    """``_dilate_numpy`` as one loop over (element, offset) pairs in order, keeping per cell
    the least squared distance seen so far (strictly less replaces: ties stay with the first,
    as the reference's stable ranking does; a NaN distance loses to any number, as NaN sorts
    last). ``off`` (9,): the flat offsets of the 3x3 neighbourhood in ``_OFF`` order."""
    grid = np.full(HW, -1, np.int64)
    best = np.empty(HW)
    for e in range(ukey.shape[0]):
        px = points[e, 0]
        py = points[e, 1]
        for o in range(off.shape[0]):
            tgt = ukey[e] + off[o]
            ti = tgt // W
            tj = tgt - ti * W
            ax = (np.float64(ti) + 0.5) * g + ox - px
            ay = (np.float64(tj) + 0.5) * g + oy - py
            d2 = ax * ax + ay * ay
            cur = grid[tgt]
            if cur < 0 or d2 < best[tgt] or (best[tgt] != best[tgt] and d2 == d2):
                grid[tgt] = e
                best[tgt] = d2
    return grid


class LocalMap:
    """Points of the last N keyframes (map frame) with a KD-tree and k-NN normals (reference
    implementation; ``GridMap`` is the one ``IcpOdometry`` uses)."""

    def __init__(self, max_keyframes: int) -> None:
        self.frames: deque[F64] = deque(maxlen=max_keyframes)
        self.points = np.zeros((0, 2))
        self.normals = np.zeros((0, 2))
        self.tree = None              # scipy.spatial.cKDTree (imported here only: ~0.1 s)

    def add(self, pts_world: F64, normals_world: F64 | None = None) -> None:
        from scipy.spatial import cKDTree

        self.frames.append(pts_world)
        pts = np.concatenate(list(self.frames))
        tree = cKDTree(pts)
        nrm, good = estimate_normals(pts, tree)
        self.points = pts[good]
        self.normals = nrm[good]
        self.tree = cKDTree(self.points) if self.points.shape[0] else None

    def query(self, q: F64, gate: float) -> tuple[F64, NDArray[np.int64]]:
        if self.tree is None:
            return np.full(q.shape[0], np.inf), np.zeros(q.shape[0], np.int64)
        d, j = self.tree.query(q, distance_upper_bound=gate)
        return d, np.where(d < np.inf, j, 0)             # misses come back as index len(points)

    def __len__(self) -> int:
        return int(self.points.shape[0])


def icp_point_to_line(src: F64, local_map: 'GridMap | LocalMap', init: ArrayLike, max_iterations: int = 15,
                      max_correspondence_m: float = 0.5, prior: ArrayLike | None = None,
                      min_correspondence_m: float | None = None,
                      min_information: float | None = _MIN_INFORMATION,
                      sensor_xy: ArrayLike | None = None, kernel: str | None = None) -> IcpResult:
    """Register robot-frame points ``src`` (K, 2) to ``local_map`` starting from pose ``init`` (3,).

    The correspondence gate on the point-to-line residual shrinks from ``max_correspondence_m``
    to ``min_correspondence_m`` (default a third of it) over the first three iterations.
    ``prior`` (3,) is the pose the weak prior pulls toward (default: ``init``). Eigen-directions
    of the final data information below ``min_information`` are reset to the prior (None: never).
    ``sensor_xy`` (2,) is the scanner's position in the robot frame (default the origin); with an
    oriented map (``GridMap(oriented=True)``) only elements facing it are matched.
    ``kernel`` ('numba' | 'numpy'; None: ``ICP_KERNEL``) picks how a ``GridMap``'s
    correspondences are found each iteration: the compiled loop (``_grid_correspond_kernel``)
    or the numpy reference (``_grid_correspond_numpy``); the results are the same bit for bit.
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
    grid = isinstance(local_map, GridMap)
    numba_kernel = grid and _resolve_kernel(kernel) == 'numba'
    if grid:
        # one gather from the (E + 1, 4) element table per iteration; cells without an element
        # (-1) index its far sentinel row, which the Euclidean gate rejects
        table, cells, origin, shape = local_map.table, local_map._grid, local_map._origin, local_map._shape
        inv_cell = 1.0 / local_map.cell
        if numba_kernel:
            # the kernel writes the inlier rows of J and of the Huber-weighted J here
            A_buf = np.empty((K, 4))
            Aw_buf = np.empty((K, 3))
    else:
        J = np.empty((K, 4))          # columns: n_x, n_y, n . perp(R s), r
    huber_num = w_res * _HUBER_M
    R = np.empty((2, 2))
    xy = np.empty(2)
    x, y, t = x0, y0, t0
    converged = False
    it = 0
    inl = 0
    r = None
    M = np.zeros((3, 4))
    prev1 = prev2 = None
    for it in range(1, max_iterations + 1):
        frac = min((it - 1) / 2.0, 1.0)
        gate = max_correspondence_m + frac * (gate_final - max_correspondence_m)
        c, s = math.cos(t), math.sin(t)
        R[0, 0] = c
        R[0, 1] = s
        R[1, 0] = -s
        R[1, 1] = c
        # (K, 2) R s: numpy's matmul (BLAS, fused multiply-adds on most CPUs) in both paths, so
        # the kernel sees the very rotated points the numpy reference does
        rot = src @ R
        xy[0] = x
        xy[1] = y
        if grid:
            if numba_kernel:
                inl = _grid_correspond_kernel(
                    rot, x, y, table, cells, origin[0], origin[1], shape[0], shape[1], inv_cell,
                    gate, gate + reach, oriented, x + c * sensor[0] - s * sensor[1],
                    y + s * sensor[0] + c * sensor[1], w_res, huber_num, A_buf, Aw_buf)
                A, Aw = A_buf[:inl], Aw_buf[:inl]
            else:
                A, Aw = _grid_correspond_numpy(rot, xy, table, cells, origin, shape, inv_cell,
                                               gate, reach, oriented, c, s, sensor, w_res)
                inl = A.shape[0]
        else:
            q = rot + xy
            d, j = local_map.query(q, gate + reach)
            n = mn[j]
            diff = q - mp[j]
            J[:, 0:2] = n
            np.subtract(rot[:, 0] * n[:, 1], rot[:, 1] * n[:, 0], out=J[:, 2])
            np.add(n[:, 0] * diff[:, 0], n[:, 1] * diff[:, 1], out=J[:, 3])
            use = (d < np.inf) & (np.abs(J[:, 3]) <= gate)
            if oriented:
                sx = x + c * sensor[0] - s * sensor[1]
                sy = y + s * sensor[0] + c * sensor[1]
                vx, vy = q[:, 0] - sx, q[:, 1] - sy
                use &= (n[:, 0] * vx + n[:, 1] * vy) < _FACING_COS * np.hypot(vx, vy)
            A = J.compress(use, axis=0)                    # J[use], faster on rows
            inl = A.shape[0]
            w = np.minimum(w_res, huber_num / np.maximum(np.abs(A[:, 3]), 1e-12))   # Huber
            Aw = A[:, :3] * w[:, None]
        if inl < 3:
            return IcpResult(np.array([x, y, t]), inl, float('nan'), it, False)
        r = A[:, 3]
        # (3, 4): [H | g] of the data; numpy's matmul in both paths (its BLAS sums in its own
        # order: the kernel leaves the reduction to it, so the poses are bit for bit the same)
        M = Aw.T @ A
        # on Python floats from here (numpy scalars cost more than the arithmetic)
        (h11, h12, h13, g1), (_, h22, h23, g2), (_, _, h33, g3) = M.tolist()
        if grid:
            g1, g2, g3 = -g1, -g2, -g3
        dth = (t - tp + math.pi) % (2 * math.pi) - math.pi
        step = _solve_spd3(h11 + info_t, h12, h13, h22 + info_t, h23, h33 + info_r,
                           -(g1 + info_t * (x - xp)), -(g2 + info_t * (y - yp)), -(g3 + info_r * dth))
        if step is None:
            return IcpResult(np.array([x, y, t]), inl, float('nan'), it, False)
        prev2, prev1 = prev1, (x, y, t)
        x += step[0]
        y += step[1]
        t = (t + step[2] + math.pi) % (2 * math.pi) - math.pi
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
    rmse = float(math.sqrt((r @ r) / inl))                 # of the last iteration's inliers
    info = M[:, :3].copy()
    pose = np.array([x, y, t])
    weak = 0
    if min_information is not None:
        # Solution remapping (Zhang, Kaess & Singh, "On degeneracy of optimization-based state
        # estimation problems", ICRA 2016): along eigen-directions the scan does not constrain,
        # keep the prior (odometry) instead of whatever the correspondences drifted to.
        # eigh only when needed: all eigenvalues exceed the threshold iff info - thr I is SPD
        t_ = min_information
        if _solve_spd3(h11 - t_, h12, h13, h22 - t_, h23, h33 - t_, 0.0, 0.0, 0.0) is not None:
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


class IcpOdometry:
    """Stateful odometry refinement: feed scans in order with their raw-odometry poses.

    ``update(scan, odom_pose)`` returns the refined pose (3,) in the odometry frame (the first
    refined pose equals the first odometry pose). The control input for the filter is the
    increment ``geometry.between(previous_refined, refined)``.
    """

    def __init__(self, cfg: FrontendConfig) -> None:
        self.cfg = cfg
        self.map = (GridMap(cfg.icp_local_map_keyframes, cfg.icp_cell_m, cfg.icp_oriented_normals)
                    if cfg.icp_map == 'grid'
                    else LocalMap(cfg.icp_local_map_keyframes))
        self.stats = IcpStats()
        self._last_odom: tuple | None = None
        self._last_stamp = -np.inf
        self._last_refined: tuple | None = None
        self._last_match_odom: tuple | None = None
        self._last_keyframe: tuple | None = None
        self._last_corr_rad = 0.0            # rotation the last kept match applied to its guess
        self._dirs: dict = {}
        self._sensor = np.zeros(2)           # scanner position in the robot frame (from the scans)
        self.last_result: IcpResult | None = None
        self.last_quality: IcpQuality | None = None
        self.stats.extended = bool(cfg.icp_turn_search or cfg.icp_catchup_guess)
        # local-map quality gate (frontend.icp_gate; on by default)
        self.gate = (IcpGate(cfg.icp_gate_window, cfg.icp_gate_rmse_m, cfg.icp_gate_max_turn_deg)
                     if cfg.icp_gate else None)

    def _add_keyframe(self, pose: F64, pts: F64) -> None:
        nrm, good = scan_normals(pts, viewpoint=self._sensor)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        nw = nrm[good] @ np.array([[c, s], [-s, c]])
        self.map.add(transform_points(pose, pts[good]), nw)
        self._last_keyframe = tuple(float(v) for v in pose)
        self.stats.keyframes += 1

    def _points(self, scan: Scan) -> F64:
        """Robot-frame returns, with the beam directions cached per scanner geometry."""
        key = (scan.ranges.shape[0], scan.angle_min, scan.angle_increment, *scan.sensor_pose.tolist())
        dirs = self._dirs.get(key)
        if dirs is None:
            a = scan.angles + scan.sensor_pose[2]
            dirs = np.column_stack((np.cos(a), np.sin(a)))
            self._dirs = {key: dirs}          # one scanner per log; keep the cache at one entry
        r = scan.ranges
        # range_min <= r < range_max and r <= max_range_m (NaN fails both): the tighter upper
        # bound alone decides
        hi = self.cfg.max_range_m
        if ICP_KERNEL == 'numba':
            out = np.empty((r.shape[0], 2))
            n = _points_kernel(dirs, np.ascontiguousarray(r, dtype=np.float64),
                               float(scan.range_min), float(min(hi, scan.range_max)),
                               not hi < scan.range_max, float(scan.sensor_pose[0]),
                               float(scan.sensor_pose[1]), out)
            return out[:n]
        with np.errstate(invalid='ignore'):
            if hi < scan.range_max:
                ok = (r >= scan.range_min) & (r <= hi)
            else:
                ok = (r >= scan.range_min) & (r < scan.range_max)
        pts = dirs.compress(ok, axis=0)
        pts *= r[ok][:, None]
        if scan.sensor_pose[0] or scan.sensor_pose[1]:
            pts += scan.sensor_pose[:2]
        return pts

    def update(self, scan: Scan, odom_pose: ArrayLike) -> F64:
        """Refined pose of the robot at ``scan`` (3,) given its raw-odometry pose (3,).

        Afterwards ``last_result`` is the match (None when the scan was not matched),
        ``last_quality`` how it went and ``last_poor`` whether it was poor.
        """
        cfg = self.cfg
        odom = tuple(np.asarray(odom_pose, float).tolist())
        self._sensor = scan.sensor_pose[:2]
        self.stats.scans += 1
        self.last_result = None
        self.last_quality = _NOT_MATCHED
        if self._last_odom is None:
            self._last_stamp = scan.stamp
            self._last_odom = odom
            self._last_refined = odom
            self._last_match_odom = odom
            pts = self._points(scan)
            if pts.shape[0] >= cfg.icp_min_inliers:
                self._add_keyframe(np.array(odom), pts)
            return np.array(odom)
        guess = _compose3(self._last_refined, _between3(self._last_odom, odom))
        self._last_odom = odom
        moved = _between3(self._last_match_odom, odom)
        gap = scan.stamp - self._last_stamp
        self._last_stamp = scan.stamp
        # A scan stamped within icp_burst_gap_s of the previous one belongs to a burst of late
        # stamps: odometry at its stamp says "no motion" while the robot did move, so it is
        # always matched.
        if (gap >= cfg.icp_burst_gap_s
                and math.hypot(moved[0], moved[1]) < cfg.icp_min_distance_m
                and abs(moved[2]) < math.radians(cfg.icp_min_angle_deg)):
            self.stats.skipped_small_motion += 1
            self._last_refined = guess
            return np.array(guess)
        self._last_match_odom = odom
        pts = self._points(scan)
        if len(self.map) == 0:
            if pts.shape[0] >= cfg.icp_min_inliers:
                self._add_keyframe(np.array(guess), pts)
            self._last_refined = guess
            return np.array(guess)
        min_info = 1.0 / cfg.icp_degenerate_sigma_m ** 2
        res = icp_point_to_line(pts, self.map, guess, cfg.icp_max_iterations,
                                cfg.icp_max_correspondence_m, min_information=min_info,
                                sensor_xy=self._sensor)
        ref = guess                  # the guess the match's correction is measured against
        if (cfg.icp_catchup_guess and abs(self._last_corr_rad) >= math.radians(cfg.icp_catchup_min_deg)
                and (self._is_poor(res) or self._too_far(guess, res))):
            # the odometry may have caught up with a lag the previous match corrected (a burst
            # of late stamps): the guess then counts that correction twice, the catch-up guess once
            res, ref = self._catchup_match(pts, guess, res, min_info)
        searched = retried = fired = False
        if (cfg.icp_turn_search and isinstance(self.map, GridMap)
                and (self._is_poor(res) or self._too_far(ref, res))):
            searched = True
            res, retried, fired = self._turn_search(pts, ref, res, min_info)
        self.last_result = res
        found = (float(res.pose[0]), float(res.pose[1]), float(res.pose[2]))
        corr = _between3(ref, found)
        if res.inliers < cfg.icp_min_inliers:
            self.stats.rejected_inliers += 1
            refined = guess
        elif (math.hypot(corr[0], corr[1]) > cfg.icp_max_correction_m
              or abs(corr[2]) > math.radians(cfg.icp_max_correction_deg)):
            self.stats.rejected_correction += 1
            refined = guess
        elif self.gate is not None and not self.gate.admit(res.rmse_m, corr[2], scan.stamp):
            refined = guess                     # refused by the local-map quality gate
        else:
            self.stats.matched += 1
            self.stats.rmse_m.append(res.rmse_m)
            refined = found
        self._last_refined = refined
        matched = refined is found
        self._last_corr_rad = corr[2] if matched else 0.0
        poor = not matched or self._is_poor(res)
        self.stats.poor += poor
        self.stats.turn_searched += searched
        self.stats.turn_retried += retried
        self.stats.turn_fired += fired
        self.last_quality = IcpQuality(matched, res.inliers if matched else 0,
                                       res.rmse_m if matched else float('nan'), poor, searched,
                                       retried, fired and matched,
                                       math.degrees(corr[2]) if matched else 0.0,
                                       ref is not guess and matched)
        kf = _between3(self._last_keyframe, refined) if self._last_keyframe is not None else None
        far = kf is None or (math.hypot(kf[0], kf[1]) >= cfg.icp_keyframe_distance_m
                             or abs(kf[2]) >= math.radians(cfg.icp_keyframe_angle_deg))
        # A poorly fitting scan (people walking by, a wrong match) would corrupt the local map
        # for the next N keyframes: wait for a good one unless the map is getting out of sight.
        good = matched and res.rmse_m <= _KEYFRAME_MAX_RMSE_M
        very_far = kf is None or (math.hypot(kf[0], kf[1]) >= 2 * cfg.icp_keyframe_distance_m
                                  or abs(kf[2]) >= 2 * math.radians(cfg.icp_keyframe_angle_deg))
        if far and (good or very_far) and pts.shape[0] >= cfg.icp_min_inliers:
            self._add_keyframe(np.array(refined), pts)
        return np.array(refined)

    @property
    def last_poor(self) -> bool:
        """Whether the last update ran a match and it was poor (``IcpQuality.poor``: refused,
        or below ``icp_poor_rmse_m`` / ``icp_poor_inliers``): its increment may carry a heading
        error of degrees (a wrong minimum while turning fast in a stamp burst has been seen at
        54 inliers, 0.064 m). Scans not matched at all (the first, skipped ones) are not poor.
        The loop closer's drift bound counts these (``loop_drift_deg_per_poor_match``)."""
        return self.last_result is not None and self.last_quality.poor

    def _too_far(self, guess: tuple, res: IcpResult) -> bool:
        """Whether the match moves ``guess`` beyond ``icp_max_correction_m`` / ``_deg``."""
        c = _between3(guess, (float(res.pose[0]), float(res.pose[1]), float(res.pose[2])))
        return (math.hypot(c[0], c[1]) > self.cfg.icp_max_correction_m
                or abs(c[2]) > math.radians(self.cfg.icp_max_correction_deg))

    def _catchup(self, guess: tuple) -> tuple[float, float, float]:
        """The guess without the last kept match's rotation correction (``icp_catchup_guess``):
        where the pose would be had the odometry been right at the previous scan and has now
        caught up."""
        return (guess[0], guess[1], _wrap(guess[2] - self._last_corr_rad))

    def _better(self, a: IcpResult, b: IcpResult) -> bool:
        """Whether match ``a`` beats ``b``: more inliers at an RMS residual no worse than b's (or
        than ``icp_poor_rmse_m``)."""
        return a.inliers > b.inliers and (a.rmse_m <= max(self.cfg.icp_poor_rmse_m, b.rmse_m)
                                          or not b.rmse_m == b.rmse_m)

    def _catchup_match(self, pts: F64, guess: tuple, res: IcpResult,
                       min_info: float) -> tuple[IcpResult, tuple]:
        """A poor or too large match after a large correction, checked against the catch-up
        guess h (``_catchup``; ``icp_catchup_guess``).

        A match beyond the correction limits of ``guess`` but within them of h is kept, measured
        against h. Otherwise (with ``icp_catchup_retry``) ICP runs from h (prior h); its match
        replaces ``res`` when it is within the limits of h and the first one is too large or
        worse (``_better``).

        Returns:
            (the match, the guess its correction is measured against).
        """
        cfg = self.cfg
        h = self._catchup(guess)
        if self._too_far(guess, res) and not self._too_far(h, res):
            self.stats.catchup_accepted += 1
            return res, h
        if not cfg.icp_catchup_retry:
            return res, guess
        self.stats.catchup_retried += 1
        res_h = icp_point_to_line(pts, self.map, h, cfg.icp_max_iterations,
                                  cfg.icp_max_correspondence_m, min_information=min_info,
                                  sensor_xy=self._sensor)
        if not self._too_far(h, res_h) and (self._too_far(guess, res) or self._better(res_h, res)):
            self.stats.catchup_accepted += 1
            return res_h, h
        return res, guess

    def _is_poor(self, res: IcpResult) -> bool:
        """A match below the poor-match thresholds (RMS residual above ``icp_poor_rmse_m``, NaN
        included, or fewer than ``icp_poor_inliers`` inliers)."""
        return not (res.rmse_m <= self.cfg.icp_poor_rmse_m and res.inliers >= self.cfg.icp_poor_inliers)

    def _turn_search(self, pts: F64, guess: tuple, res: IcpResult,
                     min_info: float) -> tuple[IcpResult, bool, bool]:
        """Check a poor match against a coarse rotation search around the guess.

        The candidates (``turn_candidates``: the match itself, then the guess turned by
        ±``icp_turn_search_deg`` in ``icp_turn_search_step_deg`` steps) are scored on every
        ``icp_turn_search_stride``-th point (``pose_scores``). When the best rotation scores at
        least ``icp_turn_search_gain`` times the match's own score and lies more than 1.5 steps
        from the match's heading, ICP runs again from it (same prior: the guess); the second
        match is kept when it has more inliers and a smaller RMS residual.

        Args:
            pts: (K, 2) the scan's robot-frame points [m]; guess: the odometry guess (3,);
            res: the first match; min_info: the degeneracy threshold of the match.
        Returns:
            (the match to use, whether ICP ran again, whether the second match was kept).
        """
        cfg = self.cfg
        found = (float(res.pose[0]), float(res.pose[1]), float(res.pose[2]))
        cand = turn_candidates(guess, found, cfg.icp_turn_search_deg, cfg.icp_turn_search_step_deg)
        sc = pose_scores(pts[::cfg.icp_turn_search_stride], self.map, cand,
                         cfg.icp_turn_search_gate_m, sensor_xy=self._sensor)
        j = 1 + int(np.argmax(sc[1:]))                 # the first of equal best scores
        if not (sc[j] >= cfg.icp_turn_search_gain * sc[0] and sc[j] > sc[0]):
            return res, False, False
        if abs(_wrap(float(cand[j, 2]) - found[2])) <= math.radians(1.5 * cfg.icp_turn_search_step_deg):
            return res, False, False
        res2 = icp_point_to_line(pts, self.map, cand[j], cfg.icp_max_iterations,
                                 cfg.icp_max_correspondence_m, prior=guess,
                                 min_information=min_info, sensor_xy=self._sensor)
        return (res2, True, True) if self._better(res2, res) else (res, True, False)


_NOT_MATCHED = IcpQuality(False, 0, float('nan'), True)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _compose3(a: tuple, b: tuple) -> tuple[float, float, float]:
    """a ⊕ b on Python floats (geometry.compose without numpy's per-call cost)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], _wrap(a[2] + b[2]))


def _between3(a: tuple, b: tuple) -> tuple[float, float, float]:
    """⊖a ⊕ b on Python floats (geometry.between)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, _wrap(b[2] - a[2]))


def refine_odometry(scans, odom_poses: F64, cfg: FrontendConfig) -> tuple[F64, dict]:
    """Run ``IcpOdometry`` over a whole log.

    Args:
        scans: iterable of ``Scan`` in time order.
        odom_poses: (T, 3) raw odometry at each scan's stamp.
        cfg: front-end config.
    Returns:
        (T, 3) refined poses and the run's statistics dict.
    """
    icp = IcpOdometry(cfg)
    out = np.empty_like(np.asarray(odom_poses, float))
    for k, scan in enumerate(scans):
        out[k] = icp.update(scan, odom_poses[k])
    return out, icp.stats.as_dict()
