"""Entry point: refine a finished run's best path with a pose graph (``refine.posegraph``).

``refine_result(result, pairs, cfg, max_range_m)``:

1. keyframes along ``result.best_trajectory`` every ``keyframe_distance_m`` /
   ``keyframe_angle_deg`` (``keyframes.select_keyframes``);
2. their scans, decimated, from a second pass over the log (``pairs``: the same stream the run
   read). Why a second pass rather than keeping points during the run: the run keeps no scans
   (its memory is flat on long logs) and the pass is cheap next to the SLAM pass (reading and
   pairing Intel's 13,631 scans: a few seconds); the kept keyframe points are bounded by
   ``max_points`` each (float32);
3. odometry edges between consecutive keyframes and loop edges at revisits
   (``constraints``), in ``loop_rounds`` rounds: each round searches loops around the current
   estimate (so a revisit the filter left too far away for the first round can come within
   reach of the next), then optimises (``optimize``: sparse LM, Cauchy kernel on loops, pruning
   of inconsistent loops — pruned loops are not proposed again). A round after which the
   graph would hold fewer than ``loop_thin_below`` loops registers its pairs again, each also
   from its guess shifted by ± ``loop_shifts_m`` along the first registration's weakest direction
   (``constraints.loop_edge(shifts=...)``): with so few loops the robust kernel has no majority
   to check one against, and a loop that kept its guess's error along a corridor holds the
   graph — and the next round's guesses — there (simulated corridor sample, seeds 4 / 11 / 13 /
   24 before session 9: the only loop of round 1 0.6–1.0 m wrong, refined ATE 0.17–0.29 m);
4. every scan's pose from its keyframe: scan i after keyframe k (and before k+1) gets
   x'_k ⊕ (x_k⁻¹ ⊕ x_i), the filter's relative pose to its keyframe carried over;
5. the landmark map moved with the path: each landmark by the correction x'_k ⊕ x_k⁻¹ of one
   keyframe k within ``landmark_radius_m`` of it — of the (up to 24, spread over time) keyframes
   in reach, the one whose correction puts the landmark (its point, or its segment sampled every
   10 cm) on the most refined keyframe-scan points within 5 cm (``landmark_refit``; off: simply
   the latest keyframe in reach). The run does not record which update last observed which
   landmark, so this re-fit picks the pass of the map the landmark belongs to. Lines' (ρ, α),
   segments and covariances are transformed exactly. Measured (segment samples within 10 cm of
   an occupied grid cell): simulated mine seed 1 0.596 (latest keyframe) → 0.761 (re-fit; the
   filter's own map on its own grid 0.715), office seed 1 0.660 → 0.996 (filter 0.905).

Deterministic: no random draws (ICP and the solver are deterministic).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.geometry import between, compose, inverse, transform_points, wrap_angle
from stsoslam_offline.posegraph.constraints import (
    EdgeStats, MatchSettings, loop_candidates, loop_edge, odometry_edges,
)
from stsoslam_offline.posegraph.graph import LOOP, ODOMETRY, PATH, PoseGraph
from stsoslam_offline.posegraph.keyframes import (
    KeyframeScans, collect_keyframe_scans, path_travel, select_keyframes,
)
from stsoslam_offline.posegraph.optimize import optimize_windowed
from stsoslam_offline.types import LandmarkKind, MapLandmarks, SlamResult, Trajectory

F64 = NDArray[np.float64]


@dataclass
class RefineOutput:
    """What ``refine_result`` returns.

    Attributes:
        trajectory: the refined best path, one pose per scan (same stamps as the input).
        landmarks: the landmark map moved with the path.
        keyframe_index: (K,) scan indices of the graph's nodes.
        keyframe_poses: (K, 3) their optimised poses; ``keyframe_poses_before`` on the filter path.
        stats: run.json material (nodes, edges, loops proposed / accepted / rejected by reason /
            pruned, optimiser iterations, CPU and wall seconds per stage).
    """
    trajectory: Trajectory
    landmarks: MapLandmarks | None
    keyframe_index: NDArray[np.int64]
    keyframe_poses: F64
    keyframe_poses_before: F64
    stats: dict = field(default_factory=dict)
    # ``refine_result(landmarks_later=True)``: the landmark re-fit not done yet, its inputs
    # (``move_landmarks``' arguments); ``landmarks`` is None until ``finish_landmarks``
    landmarks_inputs: tuple | None = None

    def finish_landmarks(self, computed: tuple | None = None) -> MapLandmarks:
        """The moved landmark map: ``computed`` ((landmarks, moved, CPU s) from
        ``moved_landmarks(self.landmarks_inputs)`` run elsewhere, e.g. in a helper process),
        or the re-fit run here now; ``stats`` gets ``landmarks_moved``."""
        if self.landmarks_inputs is not None:
            inputs, self.landmarks_inputs = self.landmarks_inputs, None
            here = computed is None
            if here:
                computed = moved_landmarks(inputs)
            self.landmarks, moved, cpu = computed
            self.stats['landmarks_moved'] = moved
            tm = self.stats.setdefault('timings_s', {})
            tm['landmarks_later_cpu_s' if here else 'landmarks_helper_cpu_s'] = cpu
        return self.landmarks


def settings_from_config(cfg) -> MatchSettings:
    """The registration settings of a ``RefineConfig`` (``MatchSettings`` is that class)."""
    return cfg


def propagate_to_scans(path: F64, kf_index: NDArray[np.int64], kf_before: F64, kf_after: F64,
                       raw: F64 | None = None, jumps: NDArray[np.bool_] | None = None) -> F64:
    """(T, 3): each scan follows the last keyframe at or before it by its path-relative pose.

    Scans before the first keyframe follow the first keyframe. With ``raw`` (T, 3) and
    ``jumps`` (K - 1,) (``path_jumps``), the scans between keyframes k and k + 1 where the
    filter path jumps follow keyframe k by the raw odometry's relative pose instead (the
    path's is the jump; corridor seed 1: the 8 scans where the path stuck were up to 0.9 m off).
    """
    T = path.shape[0]
    owner = np.searchsorted(kf_index, np.arange(T), side='right') - 1
    owner = np.maximum(owner, 0)
    rel = between(kf_before[owner], path)
    if raw is not None and jumps is not None and jumps.any():
        sel = (np.arange(T) >= kf_index[0]) & (owner < jumps.size)
        sel[sel] = jumps[owner[sel]]
        rel[sel] = between(raw[kf_index[owner[sel]]], raw[sel])
    return compose(kf_after[owner], rel)


def _landmark_samples(lm: MapLandmarks) -> list:
    """Per landmark, (S, 2) world points standing for it: a point, or its segment sampled
    every 10 cm (a line without a finite segment: the foot of its normal)."""
    out = []
    for k in range(len(lm)):
        if lm.kind[k] == LandmarkKind.LINE:
            a, b = lm.segments[k]
            if np.all(np.isfinite(a)) and np.all(np.isfinite(b)):
                n = int(min(max(np.hypot(*(b - a)) / 0.1, 1), 100)) + 1
                f = np.linspace(0.0, 1.0, n)[:, None]
                out.append(a + f * (b - a))
                continue
            rho, al = lm.means[k]
            out.append(np.array([[rho * np.cos(al), rho * np.sin(al)]]))
        else:
            out.append(lm.means[k][None, :].astype(float))
    return out


def _spatial_order(xy: F64, cell_m: float) -> NDArray[np.int64]:
    """Indices ordering points (N, 2) tile by tile (``cell_m`` square tiles, row-major), so
    that consecutive runs of them cover compact areas."""
    if xy.shape[0] == 0:
        return np.zeros(0, np.int64)
    t = np.floor((xy - xy.min(axis=0)) / cell_m).astype(np.int64)
    return np.lexsort((t[:, 0], t[:, 1]))


def landmark_owners(lm: MapLandmarks, kf_before: F64, kf_after: F64, radius_m: float,
                    kfs: KeyframeScans | None = None, candidates: int = 24,
                    tol_m: float = 0.05, batch: int | None = None) -> NDArray[np.int64]:
    """(L,) the keyframe whose correction each landmark follows (-1: none within ``radius_m``).

    Without ``kfs``: the latest keyframe within ``radius_m`` of the landmark (its point or
    segment midpoint). With ``kfs`` (the keyframe scans): among up to ``candidates`` keyframes
    within reach (spread over time), the one whose correction puts the landmark's samples on
    the most refined scan points (within ``tol_m``; ties to the latest) — a re-fit of which
    pass of the map the landmark belongs to, since the run does not record which update last
    observed which landmark.

    Memory: the landmarks are taken ``batch`` at a time in tile order; per batch only the
    candidate keyframes (the keyframes in reach, 32 landmarks at a time) and the refined scan
    points inside the batch's samples' box (+ ``tol_m``) are held (a tree over all refined points and every landmark's list of
    keyframes in reach cost ~250 MiB at Intel ×10: 2.8 M points, 7,730 landmarks with up to
    thousands of keyframes each). The same owners as one tree over all points: every point
    within ``tol_m`` of a sample lies in that box.
    """
    from scipy.spatial import cKDTree
    L = len(lm)
    if batch is None:            # one batch up to 1024 landmarks (Intel x1: 661), else 256
        batch = L if L <= 1024 else 256
    batch = max(int(batch), 1)
    owner = np.full(L, -1, np.int64)
    if L == 0:
        return owner
    samples = _landmark_samples(lm)
    where = np.array([s.mean(axis=0) for s in samples])
    kf_tree = cKDTree(kf_before[:, :2])
    K = len(kfs.index) if kfs is not None else 0
    boxes = None
    if kfs is not None:
        has_pts = np.array([bool(g.any()) for g in kfs.good], bool)
        if L > batch:
            # more than one batch: each keyframe's refined usable points' world box (K, 4)
            boxes = np.full((K, 4), np.nan)
            for k in np.flatnonzero(has_pts):
                w = transform_points(kf_after[k], kfs.points[k][kfs.good[k]].astype(float))
                boxes[k, :2], boxes[k, 2:] = w.min(axis=0), w.max(axis=0)
        C_all = compose(kf_after, inverse(kf_before))        # (K, 3) world-frame corrections
    order = _spatial_order(where, 2.0 * radius_m)
    for b0 in range(0, L, batch):
        ids = order[b0:b0 + batch]
        sel: list = []
        for h0 in range(0, ids.size, 32):
            # keyframes in reach, 32 landmarks at a time (Python lists of up to thousands of
            # indices each at Intel x10), reduced at once to the latest and the candidates
            for l, h in zip(ids[h0:h0 + 32], kf_tree.query_ball_point(where[ids[h0:h0 + 32]],
                                                                      r=radius_m)):
                if not h:
                    sel.append(None)
                    continue
                owner[l] = max(h)
                if kfs is None:
                    continue
                h = np.sort(np.asarray(h))
                if h.size > candidates:
                    h = h[np.linspace(0, h.size - 1, candidates).round().astype(int)]
                sel.append(h)
        if kfs is None or not has_pts.any():
            continue
        # the candidate-corrected samples of the batch
        queries: list = []
        for l, h in zip(ids, sel):
            if h is None:
                queries.append(None)
                continue
            C = C_all[h]                                     # (H, 3)
            sm = samples[l]
            c, s_ = np.cos(C[:, 2]), np.sin(C[:, 2])
            x = C[:, None, 0] + c[:, None] * sm[None, :, 0] - s_[:, None] * sm[None, :, 1]
            y = C[:, None, 1] + s_[:, None] * sm[None, :, 0] + c[:, None] * sm[None, :, 1]
            queries.append(np.stack((x, y), -1).reshape(-1, 2))
        live = [q for q in queries if q is not None]
        if not live:
            continue
        lo = np.min([q.min(axis=0) for q in live], axis=0) - 2.0 * tol_m
        hi = np.max([q.max(axis=0) for q in live], axis=0) + 2.0 * tol_m
        near = np.flatnonzero(has_pts if boxes is None else (
            has_pts & (boxes[:, 0] <= hi[0]) & (boxes[:, 2] >= lo[0])
            & (boxes[:, 1] <= hi[1]) & (boxes[:, 3] >= lo[1])))
        pts = []
        for k in near:
            w = transform_points(kf_after[k], kfs.points[k][kfs.good[k]].astype(float))
            w = w[np.all((w >= lo) & (w <= hi), axis=1)]
            if w.shape[0]:
                pts.append(w)
        tree = None
        if pts:
            flat = np.concatenate(pts)
            del pts
            tree = cKDTree(flat, copy_data=False)        # no third copy of the points
        for l, h, q in zip(ids, sel, queries):
            if q is None:
                continue
            if tree is None:
                score = np.zeros(h.size, np.int64)
            else:
                d, _ = tree.query(q, distance_upper_bound=tol_m)
                score = (d <= tol_m).reshape(h.size, -1).sum(axis=1)
            best = np.flatnonzero(score == score.max())[-1]      # ties: the latest keyframe
            owner[l] = int(h[best])
    return owner


def move_landmarks(lm: MapLandmarks, kf_before: F64, kf_after: F64, radius_m: float,
                   kfs: KeyframeScans | None = None) -> tuple[MapLandmarks, int]:
    """The landmarks moved by the correction of their keyframe (``landmark_owners``);
    landmarks with no keyframe in reach keep their place.

    Returns:
        (moved landmarks, how many were moved).
    """
    L = len(lm)
    if L == 0 or kf_before.shape[0] == 0:
        return lm, 0
    is_line = lm.kind == LandmarkKind.LINE
    owner = landmark_owners(lm, kf_before, kf_after, radius_m, kfs)
    sel = owner >= 0
    if not sel.any():
        return lm, 0
    # correction C = x' ⊕ x⁻¹ (world frame): p ↦ R_C p + t_C
    C = compose(kf_after[owner[sel]], inverse(kf_before[owner[sel]]))
    c, s = np.cos(C[:, 2]), np.sin(C[:, 2])
    Rm = np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)    # (S, 2, 2)
    means, covs, segs = lm.means.copy(), lm.covs.copy(), lm.segments.copy()
    idx = np.flatnonzero(sel)
    pt = ~is_line[idx]
    ip, il = idx[pt], idx[~pt]
    if ip.size:
        Rp, tp = Rm[pt], C[pt, :2]
        means[ip] = np.einsum('kij,kj->ki', Rp, lm.means[ip]) + tp
        covs[ip] = Rp @ lm.covs[ip] @ Rp.transpose(0, 2, 1)
    if il.size:
        Cl, Rl = C[~pt], Rm[~pt]
        rho, al = lm.means[il, 0], lm.means[il, 1]
        al2 = al + Cl[:, 2]
        n2 = np.column_stack((np.cos(al2), np.sin(al2)))
        rho2 = rho + (n2 * Cl[:, :2]).sum(1)
        # d(rho2)/d(alpha) through the rotated normal: t . (-sin, cos)
        J = np.zeros((il.size, 2, 2))
        J[:, 0, 0] = 1.0
        J[:, 0, 1] = -np.sin(al2) * Cl[:, 0] + np.cos(al2) * Cl[:, 1]
        J[:, 1, 1] = 1.0
        cv = J @ lm.covs[il] @ J.transpose(0, 2, 1)
        neg = rho2 < 0                       # keep rho >= 0 (best_particle_landmarks' form)
        rho2 = np.where(neg, -rho2, rho2)
        al2 = np.where(neg, al2 + np.pi, al2)
        cv[neg, 0, 1] *= -1.0
        cv[neg, 1, 0] *= -1.0
        means[il, 0] = rho2
        means[il, 1] = wrap_angle(al2)
        covs[il] = cv
        segs[il] = np.einsum('kij,kpj->kpi', Rl, lm.segments[il]) + Cl[:, None, :2]
    covs = 0.5 * (covs + covs.transpose(0, 2, 1))
    return MapLandmarks(kind=lm.kind, means=means, covs=covs, seen=lm.seen, segments=segs,
                        ids=lm.ids), int(sel.sum())


def path_jumps(path_nodes: F64, odo: list, jump_m: float, jump_deg: float,
               raw_nodes: F64 | None = None) -> NDArray[np.bool_]:
    """(K - 1,) True where the odometry edge k → k+1 disagrees with the filter path's relative
    pose by more than ``jump_m`` or ``jump_deg``: the filter path jumps there (its own loop
    correction, or a stretch where it stuck while the wheels and scans moved on). With
    ``raw_nodes`` (K, 3) only where the edge also agrees with the raw odometry to half those
    bounds: when scans and wheels disagree (wheel slip, a bad registration) nobody can say the
    path is the one that is wrong."""
    K = path_nodes.shape[0]
    out = np.zeros(max(K - 1, 0), bool)
    if K < 2:
        return out
    rel = between(path_nodes[:-1], path_nodes[1:])
    wheels = None if raw_nodes is None else between(raw_nodes[:-1], raw_nodes[1:])
    for i, j, z, _om in odo:
        if j != i + 1:
            continue
        d = between(rel[i], z)
        out[i] = np.hypot(d[0], d[1]) > jump_m or abs(wrap_angle(d[2])) > np.deg2rad(jump_deg)
        if out[i] and wheels is not None:
            w = between(wheels[i], z)
            out[i] = (np.hypot(w[0], w[1]) <= 0.5 * jump_m
                      and abs(wrap_angle(w[2])) <= np.deg2rad(0.5 * jump_deg))
    return out


def path_edges(path_nodes: F64, cfg, jumps: NDArray[np.bool_] | None = None) -> list:
    """Edges (k, k + s, z, Ω) holding the filter path's shape over ``path_edge_span`` keyframes
    (σ ``path_sigma_m`` / ``path_sigma_deg``); robust. Spans holding a jump of the path
    (``jumps``, from ``path_jumps``) get no edge: the jump is the filter's error (measured on
    the simulated corridor seed 1: five path edges across the filter's 0.66 m loop-correction
    jump bent the ring, the odometry edges being weak along the corridor axis)."""
    s = int(cfg.path_edge_span)
    K = path_nodes.shape[0]
    if s <= 0 or K <= s:
        return []
    om = np.diag([1.0 / cfg.path_sigma_m ** 2, 1.0 / cfg.path_sigma_m ** 2,
                  1.0 / np.deg2rad(cfg.path_sigma_deg) ** 2])
    z = between(path_nodes[:-s], path_nodes[s:])
    if jumps is None or not jumps.any():
        return [(k, k + s, z[k], om) for k in range(K - s)]
    c = np.concatenate(([0], np.cumsum(jumps)))          # jumps in [k, k + s): c[k+s] - c[k]
    return [(k, k + s, z[k], om) for k in range(K - s) if c[k + s] == c[k]]


def _edge_arrays(edges: list) -> tuple:
    """(i (E,), j (E,), z (E, 3), Ω (E, 3, 3)) of a list of (i, j, z, Ω) edges."""
    if not edges:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
    return (np.fromiter((e[0] for e in edges), np.int64, len(edges)),
            np.fromiter((e[1] for e in edges), np.int64, len(edges)),
            np.stack([e[2] for e in edges]), np.stack([e[3] for e in edges]))


def _graph(nodes: F64, odo: list, loops: list, active: list, extra: list = ()) -> PoseGraph:
    g = PoseGraph(nodes)
    g.add_edges(*_edge_arrays(odo), ODOMETRY)
    g.add_edges(*_edge_arrays(list(extra)), PATH)
    g.add_edges(*_edge_arrays([e for e, a in zip(loops, active) if a]), LOOP)
    return g


# parts smaller than this stay in this process (a fork and a pipe cost a few ms)
_HELPER_MIN_ITEMS = 64
_WAIT = [0.0]          # seconds this process waited for its helpers (run.json: helper_wait_s)


def _odometry_part(kfs, path_nodes, raw_nodes, st, k_range):
    """Helper-process side of ``_odometry_edges_split``: the edges, their counts and its CPU."""
    c0 = time.process_time()
    stats = EdgeStats()
    out = odometry_edges(kfs, path_nodes, raw_nodes, st, stats, k_range)
    return out, stats, time.process_time() - c0


def _helper_result(helper, should_stop):
    """The forked helper's return value; the time waited for it goes to ``_WAIT``."""
    w = time.perf_counter()
    value = helper.result(should_stop)
    _WAIT[0] += time.perf_counter() - w
    return value


def _odometry_edges_split(kfs, path_nodes, raw_nodes, st, stats, use_helper, should_stop):
    """``odometry_edges`` over all keyframes, the second half in a forked helper when
    ``use_helper`` and a second CPU is free (``helper.Forked``); returns (edges, the helper's
    CPU seconds or None when it ran here alone)."""
    K = len(kfs.index)
    helper = None
    if use_helper and K - 1 >= 2 * _HELPER_MIN_ITEMS:
        from stsoslam_offline.helper import Forked
        mid = 1 + (K - 1) // 2
        helper = Forked.start(_odometry_part, kfs, path_nodes, raw_nodes, st, (mid, K),
                              name='stsoslam-refine')
    if helper is None:
        return odometry_edges(kfs, path_nodes, raw_nodes, st, stats), None
    try:
        first = odometry_edges(kfs, path_nodes, raw_nodes, st, stats, (1, mid))
        second, st2, cpu = _helper_result(helper, should_stop)
    finally:
        helper.close()
    stats.merge(st2)
    return first + second, cpu


def _loop_part(kfs, nodes, travel, pairs, st, shifts=()):
    """Register the (j, k) ``pairs`` in order (one submap cache; ``shifts``: ``loop_edge``'s);
    (edges or None per pair, their counts, CPU seconds)."""
    c0 = time.process_time()
    stats = EdgeStats()
    submaps: dict = {}
    out = [loop_edge(kfs, nodes, travel, j, k, st, stats, submaps, shifts) for j, k in pairs]
    return out, stats, time.process_time() - c0


def _loop_edges_split(kfs, nodes, travel, pairs, st, stats, use_helper, should_stop, shifts=()):
    """``loop_edge`` for every (j, k) of ``pairs`` (one per pair, in order; ``shifts``:
    ``loop_edge``'s), the second half in a forked helper when ``use_helper`` and a second CPU
    is free; returns (results, the helper's CPU seconds or None)."""
    helper = None
    if use_helper and len(pairs) >= 2 * _HELPER_MIN_ITEMS:
        from stsoslam_offline.helper import Forked
        mid = len(pairs) // 2
        helper = Forked.start(_loop_part, kfs, nodes, travel, pairs[mid:], st, shifts,
                              name='stsoslam-refine')
    if helper is None:
        out, st1, _ = _loop_part(kfs, nodes, travel, pairs, st, shifts)
        stats.merge(st1)
        return out, None
    try:
        first, st1, _ = _loop_part(kfs, nodes, travel, pairs[:mid], st, shifts)
        second, st2, cpu = _helper_result(helper, should_stop)
    finally:
        helper.close()
    stats.merge(st1)
    stats.merge(st2)
    return first + second, cpu


def refine_keyframes(kfs: KeyframeScans, path_nodes: F64, raw_nodes: F64, travel: F64, cfg,
                     should_stop: Callable[[], bool] | None = None,
                     edges_out: dict | None = None,
                     on_phase: Callable[[str], None] | None = None) -> tuple[F64, dict]:
    """Build and optimise the graph over the keyframes; (K, 3) optimised poses and stats.

    ``edges_out``, if given, receives ``odometry`` and ``loops`` (lists of (i, j, z, Ω)) and
    ``loops_active`` (list of bool) for diagnostics and tests. ``on_phase(name)``, if given,
    is called as each phase starts (``odometry_edges``, ``loop_search_<round>``,
    ``optimize_<round>``): the memory benchmark's marks (``bench.longlog``).
    """
    from scipy.spatial import cKDTree

    from stsoslam_offline.errors import Interrupted
    mark = on_phase if on_phase is not None else (lambda name: None)
    st = settings_from_config(cfg)
    stats = EdgeStats()
    timings: dict = {}
    K = len(kfs.index)
    use_helper = bool(cfg.helper_process)
    _WAIT[0] = 0.0
    helper_cpus: list = []        # CPU of each helper process (not in this process's time)
    w0, c0 = time.perf_counter(), time.process_time()
    mark('odometry_edges')
    odo, h_cpu = _odometry_edges_split(kfs, path_nodes, raw_nodes, st, stats, use_helper,
                                       should_stop)
    if h_cpu is not None:
        helper_cpus.append(h_cpu)
    timings['odometry_edges_s'] = time.perf_counter() - w0
    timings['odometry_edges_cpu_s'] = time.process_time() - c0
    nodes = path_nodes.copy()
    jumps = (path_jumps(path_nodes, odo, cfg.path_jump_m, cfg.path_jump_deg,
                        raw_nodes if cfg.path_jump_wheels else None)
             if cfg.path_jump_m is not None else None)
    shape = path_edges(path_nodes, cfg, jumps)
    near_jump = None
    if jumps is not None and jumps.any() and cfg.loop_defer_near_jumps:
        # the filter path is inconsistent around its jumps: a submap or guess drawn there
        # is wrong by the jump, so those keyframes wait for the first optimisation
        near_jump = np.zeros(K, bool)
        for i in np.flatnonzero(jumps):
            near_jump[max(0, i - st.submap_keyframes):i + 2 + st.submap_keyframes] = True
    loops: list = []
    active: list = []
    tried: dict = {}
    pruned = 0
    iterations = 0
    t_match = c_match = t_opt = c_opt = 0.0
    per_round = []
    for rnd in range(max(cfg.loop_rounds, 1)):
        if should_stop is not None and should_stop():
            raise Interrupted('interrupted while refining the pose graph')
        mark(f'loop_search_{rnd}')
        w1, c1 = time.perf_counter(), time.process_time()
        new = 0
        tree = cKDTree(nodes[:, :2])
        # the pairs to register this round, in (k, j) order; each registration depends only
        # on the pair and the (fixed) nodes, and a pair comes up at most once per round, so
        # the pairs can be registered in two parts (one in a helper process) and the results
        # taken in this order: the same loops as one pass
        pending = []
        for k in range(0, K, max(cfg.loop_stride, 1)):
            if rnd == 0 and near_jump is not None and near_jump[k]:
                continue
            for j in loop_candidates(nodes, travel, k, st, tree):
                if rnd == 0 and near_jump is not None and near_jump[j]:
                    continue
                guess = between(nodes[j], nodes[k])
                prev = tried.get((j, k))
                if prev is not None and (prev is True or (
                        np.hypot(*(prev[:2] - guess[:2])) < cfg.retry_shift_m
                        and abs(wrap_angle(prev[2] - guess[2])) < np.deg2rad(cfg.retry_shift_deg))):
                    continue
                pending.append((j, k, guess))
        pair_list = [(j, k) for j, k, _ in pending]
        round_stats = EdgeStats()
        found, h_cpu = _loop_edges_split(kfs, nodes, travel, pair_list, st, round_stats,
                                         use_helper, should_stop)
        if h_cpu is not None:
            helper_cpus.append(h_cpu)
        # the graph's loops after this round: the active ones so far and the new ones
        thin = (bool(pending) and bool(cfg.loop_shifts_m)
                and int(sum(active)) + sum(e is not None for e in found) < cfg.loop_thin_below)
        if thin:
            # too few loops to check one another (the robust kernel needs a majority): a
            # single loop that kept its guess's error along a corridor would hold the graph
            # there, and the next round's guesses with it. Every pair of the round again, from
            # shifted starts too; the first pass's counts are dropped (each pair counted once).
            # Only while the whole graph has fewer than loop_thin_below loops, so the extra
            # registrations stay off logs whose graph has loops to spare (Intel: 686 in round 1)
            round_stats = EdgeStats()
            found, h_cpu = _loop_edges_split(kfs, nodes, travel, pair_list, st, round_stats,
                                             use_helper, should_stop, tuple(cfg.loop_shifts_m))
            if h_cpu is not None:
                helper_cpus.append(h_cpu)
        stats.merge(round_stats)
        for (j, k, guess), e in zip(pending, found):
            if e is None:
                tried[(j, k)] = guess
            else:
                tried[(j, k)] = True
                loops.append(e)
                active.append(True)
                new += 1
        t_match += time.perf_counter() - w1
        c_match += time.process_time() - c1
        mark(f'optimize_{rnd}')
        w2, c2 = time.perf_counter(), time.process_time()
        g = _graph(nodes, odo, loops, active, shape)
        rep = optimize_windowed(g, cfg.optimize_window, cauchy_c=cfg.cauchy_c,
                                prune_chi2=cfg.prune_chi2, max_iterations=cfg.max_iterations_lm,
                                tol=cfg.lm_step_tol, rel_tol=cfg.lm_cost_tol,
                                solver=getattr(cfg, 'lm_solver', 'superlu'))
        iterations += rep.iterations
        # edges of this graph: odometry first, then the active loops in order
        act_idx = [n for n, a in enumerate(active) if a]
        for n, on in zip(act_idx, rep.active[len(odo) + len(shape):]):
            if not on:
                active[n] = False
                pruned += 1
        nodes = g.nodes
        t_opt += time.perf_counter() - w2
        c_opt += time.process_time() - c2
        per_round.append({'new_loops': new, 'active_loops': int(sum(active)),
                          'iterations': rep.iterations, 'pruned': rep.loop_edges_pruned})
        if thin:
            per_round[-1]['shifted_starts'] = True
        if new == 0 and rnd > 0:
            break
    if edges_out is not None:
        edges_out.update(odometry=odo, loops=loops, loops_active=active)
    timings.update({'loop_search_s': t_match, 'loop_search_cpu_s': c_match,
                    'optimize_s': t_opt, 'optimize_cpu_s': c_opt})
    if helper_cpus:
        timings['helper_cpu_s'] = sum(helper_cpus)
        timings['helper_parts'] = len(helper_cpus)
        timings['helper_wait_s'] = _WAIT[0]
    out = {
        'nodes': K, 'odometry_edges': len(odo),
        'odometry_edges_icp': stats.odometry_icp,
        'odometry_edges_second_guess': stats.odometry_icp_second_guess,
        'odometry_edges_fallback': stats.odometry_fallback,
        'loop_edges_proposed': stats.loop_candidates,
        'loop_edges_accepted': stats.loop_accepted,
        'loop_edges_rejected': dict(sorted(stats.loop_rejected.items())),
        'loop_edges_pruned': pruned, 'loop_edges_kept': int(sum(active)),
        'loop_shifted_rounds': sum('shifted_starts' in r for r in per_round), 'loop_shifted_starts': stats.loop_shifted_starts,
        'optimizer_iterations': iterations, 'rounds': per_round, 'timings_s': timings,
    }
    return nodes, out


def moved_landmarks(inputs: tuple) -> tuple:
    """``move_landmarks(*inputs)`` (``RefineOutput.landmarks_inputs``): (landmarks, moved,
    its CPU seconds)."""
    c0 = time.process_time()
    landmarks, moved = move_landmarks(*inputs)
    return landmarks, moved, time.process_time() - c0


def refine_result(result: SlamResult, pairs: Iterable, cfg, max_range_m: float,
                  should_stop: Callable[[], bool] | None = None,
                  on_phase: Callable[[str], None] | None = None,
                  landmarks_later: bool = False) -> RefineOutput:
    """Refine ``result.best_trajectory`` with a pose graph (module docstring).

    Args:
        result: the filter's run.
        pairs: the log's (scan, odometry pose) stream again, in the run's order (index i is
            trajectory pose i), e.g. ``mapjob.paired_scans(log, cfg)``.
        cfg: the ``RefineConfig`` section.
        max_range_m: beams beyond this are not used (``frontend.max_range_m``).
        should_stop: polled while streaming and between rounds.
        on_phase: called with each phase's name as it starts (``keyframes``, then those of
            ``refine_keyframes``, ``propagate``, ``landmarks``; ``end`` last).
        landmarks_later: leave step 5 (the landmark re-fit) to the caller:
            ``landmarks`` is then None and ``landmarks_inputs`` holds its inputs until
            ``RefineOutput.finish_landmarks()`` (``mapjob`` has its helper process run it
            while it renders the grid; the same landmarks bit for bit).
    Returns:
        RefineOutput; ``stats['timings_s']`` has wall and CPU seconds per stage.
    Raises:
        Interrupted: ``should_stop`` returned True.
    """
    mark = on_phase if on_phase is not None else (lambda name: None)
    w0, c0 = time.perf_counter(), time.process_time()
    mark('keyframes')
    path = result.best_trajectory.poses
    raw = result.odometry.poses
    kf_index = select_keyframes(path, cfg.keyframe_distance_m, cfg.keyframe_angle_deg)
    kfs = collect_keyframe_scans(pairs, kf_index, max_range_m, cfg.max_points, should_stop)
    t_collect, c_collect = time.perf_counter() - w0, time.process_time() - c0
    kf_index = kfs.index
    before = path[kf_index]
    # travel by the raw odometry (a filter path jumps at loop corrections; wheels do not)
    travel = path_travel(raw)[kf_index]
    edges: dict = {}
    if len(kf_index) >= 2:
        after, stats = refine_keyframes(kfs, before, raw[kf_index], travel, cfg, should_stop, edges,
                                        on_phase)
    else:
        after, stats = before.copy(), {'nodes': len(kf_index), 'timings_s': {}}
    mark('propagate')
    w1, c1 = time.perf_counter(), time.process_time()
    jumps = None
    if cfg.path_jump_m is not None and edges.get('odometry'):
        jumps = path_jumps(before, edges['odometry'], cfg.path_jump_m, cfg.path_jump_deg,
                           raw[kf_index] if cfg.path_jump_wheels else None)
        stats['path_jumps'] = int(jumps.sum())
    poses = propagate_to_scans(path, kf_index, before, after, raw, jumps)
    mark('landmarks')
    inputs = (result.landmarks, before, after, cfg.landmark_radius_m,
              kfs if cfg.landmark_refit else None)
    if landmarks_later:
        landmarks = None
    else:
        landmarks, moved = move_landmarks(*inputs)
        stats['landmarks_moved'] = moved
    stats['keyframe_points_bytes'] = kfs.nbytes
    corr = between(before, after)
    stats['keyframe_correction_m'] = {'mean': float(np.hypot(corr[:, 0], corr[:, 1]).mean()),
                                      'max': float(np.hypot(corr[:, 0], corr[:, 1]).max())}
    tm = stats.setdefault('timings_s', {})
    tm['collect_s'] = t_collect
    tm['collect_cpu_s'] = c_collect
    tm['propagate_s'] = time.perf_counter() - w1          # scan poses and the landmark re-fit
    tm['propagate_cpu_s'] = time.process_time() - c1
    tm['total_s'] = time.perf_counter() - w0
    tm['total_cpu_s'] = time.process_time() - c0
    mark('end')
    return RefineOutput(Trajectory(result.best_trajectory.stamps.copy(), poses), landmarks,
                        kf_index, after, before, stats, inputs if landmarks_later else None)
