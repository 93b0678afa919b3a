"""Edges of the pose graph: odometry between consecutive keyframes, loops at revisits.

Both kinds are scan-to-submap registrations with the project's point-to-line ICP
(``frontend.scanmatch.icp_point_to_line``): a keyframe's decimated scan is matched against a
``GridMap`` built from a few keyframes drawn in an anchor keyframe's frame at their current
estimates, starting from the current estimate of the relative pose.

- Odometry edge k-1 → k: the submap is keyframes k-``submap_keyframes`` .. k-1 in the frame of
  k-1; guess the filter path's relative pose. Where that registration fails (the filter path
  jumps at an accepted loop correction: the guess is then off by the correction), the raw
  odometry's relative pose is tried as a second guess (with ``raw_first_m`` set, first where
  the two differ by more than that: along a corridor's axis the ICP stays in the minimum it
  starts in — simulated corridor seed 3: an edge 0.26 m wrong, 8 mm from the wheels — but it
  made the simulated mine, where wheels slip, worse: off by default). A registration that ends
  more than ``odom_max_correction_m`` from both guesses slid along a corridor (seed 4: 0.61 m)
  and is not used. If both fail the
  edge is the raw odometry's relative pose (``fallback_guess``; 'path': the filter's) with the
  fallback (weak) information: the path's relative pose across a jump carries the filter's
  error into the graph (corridor seed 1: the path stuck for 0.9 m at the start, the fallback
  edges 0.89 m wrong, the wheels 4 mm).
- Loop edge j → k: for a query keyframe k, earlier keyframes j that lie within
  ``loop_search_radius_m`` of it (current estimates) but at least ``loop_min_travel_m`` of
  travel before it; per earlier visit (a run of such j) the nearest one, at most
  ``loop_max_candidates`` per query. The submap is the keyframes of that visit within
  ±``submap_keyframes`` of j, in j's frame. Accepted when the match converged with at least
  ``loop_min_inlier_fraction`` of the scan's points within the final gate, an RMS residual
  under ``loop_max_rmse_m``, no degenerate direction (a corridor matched along its axis says
  nothing there, and aliasing ribs in a mine tunnel would make it lie), and a correction from
  the guess within the search radius. In a round with too few loops (``refine.loop_thin_below``)
  each pair is also registered from starts shifted along the first registration's weakest
  direction and the start with the most inliers is kept (``loop_edge(shifts=...)``; a scene that
  matches equally well at two places along the axis is rejected as 'ambiguous').

Information: the registration's data information (``IcpResult.information``, residual σ 3 cm)
scaled by ``information_points / inliers`` — the points of a scan are not independent, so a
180-point match is worth about as much as ``information_points`` independent ones — plus a
small isotropic floor that keeps it SPD.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.config import RefineConfig
from stsoslam_offline.frontend.scanmatch import GridMap, IcpResult, icp_point_to_line
from stsoslam_offline.geometry import between, transform_points
from stsoslam_offline.posegraph.keyframes import KeyframeScans
from stsoslam_offline.posegraph.verify import accept_loop

F64 = NDArray[np.float64]

_SUBMAP_CACHE = 32      # loop submaps kept per search round (oldest dropped first)


# The registrations read their settings straight from ``RefineConfig`` (same field names); the
# alias keeps the functions' signatures readable.
MatchSettings = RefineConfig


@dataclass
class EdgeStats:
    odometry_icp: int = 0
    odometry_icp_second_guess: int = 0
    odometry_fallback: int = 0
    loop_candidates: int = 0
    loop_accepted: int = 0
    loop_shifted_starts: int = 0
    loop_rejected: dict = field(default_factory=dict)

    def reject(self, why: str) -> None:
        self.loop_rejected[why] = self.loop_rejected.get(why, 0) + 1

    def merge(self, other: 'EdgeStats') -> None:
        """Add ``other``'s counts (the stats of a part of the same search) to these."""
        self.odometry_icp += other.odometry_icp
        self.odometry_icp_second_guess += other.odometry_icp_second_guess
        self.odometry_fallback += other.odometry_fallback
        self.loop_candidates += other.loop_candidates
        self.loop_accepted += other.loop_accepted
        self.loop_shifted_starts += other.loop_shifted_starts
        for why, n in other.loop_rejected.items():
            self.loop_rejected[why] = self.loop_rejected.get(why, 0) + n


def build_submap(kfs: KeyframeScans, members: NDArray[np.int64], anchor: int, nodes: F64,
                 cell_m: float) -> GridMap:
    """GridMap of the usable points of keyframes ``members`` drawn in keyframe ``anchor``'s frame."""
    rel = between(nodes[anchor], nodes[members])                 # (S, 3)
    pts, nrm = [], []
    for r, m in zip(rel, members):
        g = kfs.good[m]
        p = kfs.points[m][g].astype(float)
        n = kfs.normals[m][g].astype(float)
        c, s = np.cos(r[2]), np.sin(r[2])
        pts.append(transform_points(r, p))
        nrm.append(n @ np.array([[c, s], [-s, c]]))
    gm = GridMap(1, cell_m, oriented=False)
    gm.add(np.concatenate(pts) if pts else np.zeros((0, 2)),
           np.concatenate(nrm) if nrm else np.zeros((0, 2)))
    return gm


def edge_information(res: IcpResult, st: MatchSettings, floor: F64 | None = None) -> F64:
    """(3, 3) SPD information of a registration (see the module docstring); ``floor``
    (3, 3) SPD is added (default: the isotropic ``floor_sigma_m`` / ``floor_sigma_deg``)."""
    if floor is None:
        floor = np.diag([1.0 / st.floor_sigma_m ** 2, 1.0 / st.floor_sigma_m ** 2,
                         1.0 / np.deg2rad(st.floor_sigma_deg) ** 2])
    if res.information is None or res.inliers <= 0:
        return floor
    info = 0.5 * (res.information + res.information.T) * (st.information_points / res.inliers)
    # clip tiny negative eigenvalues (round-off) before adding the floor
    w, V = np.linalg.eigh(info)
    info = (V * np.maximum(w, 0.0)) @ V.T
    return info + floor


def fallback_information(st: MatchSettings) -> F64:
    return np.diag([1.0 / st.fallback_sigma_m ** 2, 1.0 / st.fallback_sigma_m ** 2,
                    1.0 / np.deg2rad(st.fallback_sigma_deg) ** 2])


def _register(kfs: KeyframeScans, k: int, gm: GridMap, guess: F64, st: MatchSettings,
              min_information: float | None, prior: F64 | None = None) -> IcpResult:
    src = kfs.points[k].astype(float)
    return icp_point_to_line(src, gm, guess, st.max_iterations, st.max_correspondence_m,
                             prior=prior, min_information=min_information)


def odometry_edges(kfs: KeyframeScans, path_nodes: F64, raw_nodes: F64, st: MatchSettings,
                   stats: EdgeStats, k_range: tuple[int, int] | None = None
                   ) -> list[tuple[int, int, F64, F64]]:
    """Edges (k-1, k, z, Ω) between consecutive keyframes (see the module docstring).

    Args:
        path_nodes: (K, 3) the keyframes' poses on the filter's best path.
        raw_nodes: (K, 3) the keyframes' raw odometry poses (second guess).
        k_range: (start, stop): only the edges into keyframes start .. stop-1 (default
            (1, K): all). Each edge depends on the inputs alone, so the edges of a split range
            are those of the whole, in order (``refine`` hands one half to a helper process).
    """
    out = []
    K = len(kfs.index)
    fallback = fallback_information(st)
    min_info = 1.0 / st.loop_degenerate_sigma_m ** 2
    prior_i = 1 if st.odom_prior == 'raw' else 0
    k_start, k_stop = (1, K) if k_range is None else (max(1, k_range[0]), min(K, k_range[1]))
    for k in range(k_start, k_stop):
        lo = max(0, k - st.submap_keyframes)
        members = np.arange(lo, k)
        gm = build_submap(kfs, members, k - 1, path_nodes, st.cell_m)
        guesses = [between(path_nodes[k - 1], path_nodes[k]), between(raw_nodes[k - 1], raw_nodes[k])]
        order = (0, 1)
        if st.raw_first_m is not None:
            d = between(guesses[0], guesses[1])
            if np.hypot(d[0], d[1]) > st.raw_first_m or abs(d[2]) > np.deg2rad(st.raw_first_deg):
                order = (1, 0)          # the path jumps here: the wheels are the better start
        n_src = kfs.points[k].shape[0]
        done = False
        for n_try, gi in enumerate(order):
            guess = guesses[gi]
            if n_try == 1 and np.allclose(guess, guesses[order[0]], atol=1e-3):
                break
            # directions the scans cannot fix (a corridor's axis) keep the wheel odometry
            res = _register(kfs, k, gm, guess, st, min_info, prior=guesses[prior_i])
            if (res.converged and n_src > 0 and res.inliers >= st.odom_min_inlier_fraction * n_src
                    and res.rmse_m <= st.odom_max_rmse_m
                    and (st.odom_max_correction_m is None or min(
                        float(np.hypot(*(res.pose[:2] - g[:2]))) for g in guesses)
                        <= st.odom_max_correction_m)):
                out.append((k - 1, k, res.pose.copy(), edge_information(res, st, fallback)))
                if gi == 0:
                    stats.odometry_icp += 1
                else:
                    stats.odometry_icp_second_guess += 1
                done = True
                break
        if not done:
            fb = guesses[1] if st.fallback_guess == 'raw' else guesses[0]
            out.append((k - 1, k, fb, fallback))
            stats.odometry_fallback += 1
    return out


def loop_candidates(nodes: F64, travel: F64, k: int, st: MatchSettings,
                    tree=None) -> list[int]:
    """Earlier keyframes worth registering keyframe ``k`` against (nearest per earlier visit).

    ``tree``: a ``scipy.spatial.cKDTree`` over ``nodes[:, :2]`` (built once per search round;
    the nodes do not move during one): the keyframes near ``k`` come from it instead of a scan
    of all earlier keyframes (O(K) per query, O(K²) per round: Intel ×10, 18,660 keyframes).
    The same candidates either way: the tree only pre-selects (radius widened by 1e-9
    relative), the distance test below decides.
    """
    m = min(int(np.searchsorted(travel, travel[k] - st.loop_min_travel_m, side='right')), k + 1)
    if m == 0:
        return []
    if tree is None:
        far = np.arange(m)
    else:
        r = st.loop_search_radius_m
        near_idx = tree.query_ball_point(nodes[k, :2], r * (1.0 + 1e-9) + 1e-12)
        far = np.sort(np.asarray(near_idx, np.int64))
        far = far[far < m]
        if far.size == 0:
            return []
    d = np.hypot(nodes[far, 0] - nodes[k, 0], nodes[far, 1] - nodes[k, 1])
    near = d <= st.loop_search_radius_m
    if not near.any():
        return []
    cand, dc = far[near], d[near]
    # visits: runs of candidates whose travel is contiguous (gaps > 2 search radii split them)
    split = np.flatnonzero(np.diff(travel[cand]) > 2 * st.loop_search_radius_m) + 1
    best = [int(c[np.argmin(dd)]) for c, dd in zip(np.split(cand, split), np.split(dc, split))]
    best.sort(key=lambda j: float(np.hypot(*(nodes[j, :2] - nodes[k, :2]))))
    return best[:st.loop_max_candidates]


def shift_axis(res: IcpResult, guess: F64) -> F64:
    """(2,) unit direction [j's frame] along which a loop registration's guess is shifted
    (``loop_edge(shifts=...)``): the weakest translational eigen-direction of the first
    registration's data information (a corridor's axis), or the query keyframe's heading
    (``guess[2]``) when that registration has no information."""
    if res.information is not None and res.inliers > 0:
        w, V = np.linalg.eigh(0.5 * (res.information[:2, :2] + res.information[:2, :2].T))
        u = V[:, 0]
        # a fixed sign, so that the shifted starts do not depend on eigh's sign choice
        return -u if (u[0] < 0 or (u[0] == 0 and u[1] < 0)) else u
    return np.array([np.cos(guess[2]), np.sin(guess[2])])


def _best_of_shifted(kfs: KeyframeScans, k: int, gm: GridMap, guess: F64, first: IcpResult,
                     shifts: tuple, st: MatchSettings, min_info: float,
                     stats: EdgeStats) -> IcpResult | None:
    """The registration from ``guess`` (``first``) or from ``guess`` shifted by ±s along
    ``shift_axis`` for s in ``shifts`` [m] with the most inliers among the converged ones (ties:
    the lower RMS residual, then the earlier start); ``first`` when none converged. None when
    another converged result at least ``loop_ambiguous_m`` away has at least
    ``loop_ambiguous_fraction`` of the best one's inliers: the scene repeats along the axis
    and no start can be trusted."""
    u = shift_axis(first, guess)
    results = [first]
    for s in shifts:
        for sign in (1.0, -1.0):
            start = guess.copy()
            start[:2] += sign * float(s) * u
            results.append(_register(kfs, k, gm, start, st, min_info))
    stats.loop_shifted_starts += len(results) - 1
    conv = [r for r in results if r.converged]
    if not conv:
        return first
    best = conv[0]
    for r in conv[1:]:
        if r.inliers > best.inliers or (r.inliers == best.inliers and r.rmse_m < best.rmse_m):
            best = r
    frac = st.loop_ambiguous_fraction
    if frac is not None:
        for r in conv:
            if (np.hypot(*(r.pose[:2] - best.pose[:2])) >= st.loop_ambiguous_m
                    and r.inliers >= frac * best.inliers):
                return None
    return best


def loop_edge(kfs: KeyframeScans, nodes: F64, travel: F64, j: int, k: int, st: MatchSettings,
              stats: EdgeStats, cache: dict | None = None,
              shifts: tuple = ()) -> tuple[int, int, F64, F64] | None:
    """Register keyframe k against the submap around j; the edge (j, k, z, Ω) or None
    (also None when ``verify.accept_loop`` refuses it: ``refine.verify_max_sigma_m``).

    ``cache`` (a dict kept while ``nodes`` do not change) reuses the submaps already built.
    ``shifts`` (m, e.g. (0.5, 1.0)): the registration is also started from the guess shifted
    by ± each along the first registration's weakest direction (``_best_of_shifted``): a guess
    about a metre off along a corridor stays in the wrong minimum the point-to-line ICP starts
    in (simulated corridor seed 4: a loop 1.0 m wrong with 60 of 90 points inside the gate and
    σ 0.045 m; from +1.0 m, 79 inliers, σ 0.031 m, 5 cm off). A result that another start at
    least ``loop_ambiguous_m`` away matches nearly as well is rejected as 'ambiguous'.
    """
    stats.loop_candidates += 1
    K = len(kfs.index)
    lo, hi = max(0, j - st.submap_keyframes), min(K, j + st.submap_keyframes + 1)
    members = np.arange(lo, hi)
    # only keyframes of the same visit (well before k in travel)
    members = members[travel[members] <= travel[k] - 0.5 * st.loop_min_travel_m]
    key = (j, int(members[0]) if members.size else -1, int(members.size))
    gm = None if cache is None else cache.get(key)
    if gm is None:
        gm = build_submap(kfs, members, j, nodes, st.cell_m)
        if cache is not None:
            # bounded (a submap's grid is ~100 kB): consecutive queries revisit the same few
            if len(cache) >= _SUBMAP_CACHE:
                cache.pop(next(iter(cache)))
            cache[key] = gm
    if len(gm) == 0:
        stats.reject('empty submap')
        return None
    guess = between(nodes[j], nodes[k])
    min_info = 1.0 / st.loop_degenerate_sigma_m ** 2
    res = _register(kfs, k, gm, guess, st, min_info)
    n_src = kfs.points[k].shape[0]
    if shifts:
        res = _best_of_shifted(kfs, k, gm, guess, res, shifts, st, min_info, stats)
        if res is None:
            stats.reject('ambiguous')
            return None
    if not res.converged:
        stats.reject('not converged')
        return None
    if res.inliers < st.loop_min_inlier_fraction * n_src:
        stats.reject('too few inliers')
        return None
    if not res.rmse_m <= st.loop_max_rmse_m:
        stats.reject('residual')
        return None
    if res.weak_directions:
        stats.reject('degenerate')
        return None
    corr = between(guess, res.pose)
    if np.hypot(corr[0], corr[1]) > st.loop_search_radius_m:
        stats.reject('correction too large')
        return None
    edge = (j, k, res.pose.copy(), edge_information(res, st))
    if not accept_loop(edge, st.verify_max_sigma_m):
        stats.reject('weak (verify)')
        return None
    stats.loop_accepted += 1
    return edge


__all__ = ['MatchSettings', 'EdgeStats', 'build_submap', 'odometry_edges', 'loop_candidates',
           'loop_edge', 'edge_information', 'fallback_information']
