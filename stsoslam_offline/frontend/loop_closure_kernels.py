"""Compiled kernels of the loop closer (``frontend/loop_closure.py``, ``frontend.loop_kernels``).

Each kernel is a loop over the closer's (observation × landmark) or (hypothesis × candidate
pair) work that the numpy reference in ``loop_closure.py`` writes as broadcast arrays: the same
expressions in the same order, element by element, so the results are bit for bit those of the
reference (tests/frontend/test_loop_closure_kernels.py). Transcendental functions (cos, sin) are
evaluated by numpy in the callers and passed in, so the kernels use only IEEE +, −, ×, ÷, the
floored modulo of ``wrap_angle`` (numba's float ``%`` is Python's, numpy's ``remainder`` the
same algorithm) and comparisons — no libm call whose result could differ from numpy's SIMD one
on another CPU. ``math.hypot`` (``_in_reach_kernel``) is the C library's in both numpy and numba.

Signatures are kept few (float64 / int64 / bool contiguous arrays, float scalars): each
compiles once per machine into numba's cache.
"""
from __future__ import annotations

import math

import numpy as np

from stsoslam_offline.jit import njit

_PI = np.pi
_TWO_PI = 2.0 * np.pi
_HALF_PI = 0.5 * np.pi


@njit
def _wrap(a):
    return (a + _PI) % _TWO_PI - _PI


@njit
def _wrap_half(a):
    # bit for bit (a + π/2) % π − π/2: in [0, π) the floored modulo returns its argument
    # exactly, so the costly fmod runs only outside (as loop_closure._wrap_half does)
    x = a + _HALF_PI
    if x >= 0.0 and x < _PI:
        return x - _HALF_PI
    return x % _PI - _HALF_PI


@njit
def candidate_pairs_kernel(x, y, a_obs, z_rho, lm_rho, lm_alpha, c0, s0, c1, s1,
                           window_m, window_rad):
    """Candidate (observation, landmark) pairs of ``register_lines`` step 1.

    Args:
        x, y: predicted position [m].
        a_obs: (M,) observed line normals in the world frame (wrapped) [rad].
        z_rho: (M,) observed ρ' [m].
        lm_rho, lm_alpha: (K,) map lines (ρ [m], α [rad]).
        c0, s0: (K,) cos, sin of α; c1, s1: of α − π (the flipped landmark).
        window_m, window_rad: the search window.
    Returns:
        (ii, jj, pa, pca, psa, pb): pair indices (row-major order, as ``np.nonzero``), the
        direction difference, cos / sin of the (flipped) landmark normal and the needed shift.
    """
    M, K = a_obs.shape[0], lm_rho.shape[0]
    n = M * K
    ii = np.empty(n, np.int64)
    jj = np.empty(n, np.int64)
    pa = np.empty(n)
    pca = np.empty(n)
    psa = np.empty(n)
    pb = np.empty(n)
    C = 0
    for i in range(M):
        for j in range(K):
            d_raw = _wrap(lm_alpha[j] - a_obs[i])
            if abs(d_raw) > _HALF_PI:
                ca, sa, r = c1[j], s1[j], -lm_rho[j]
            else:
                ca, sa, r = c0[j], s0[j], lm_rho[j]
            d_a = _wrap_half(d_raw)
            b = r - z_rho[i] - x * ca - y * sa
            if abs(d_a) <= window_rad and abs(b) <= window_m:
                ii[C] = i
                jj[C] = j
                pa[C] = d_a
                pca[C] = ca
                psa[C] = sa
                pb[C] = b
                C += 1
    return ii[:C], jj[:C], pa[:C], pca[:C], psa[:C], pb[:C]


@njit
def hypotheses_kernel(cm, all_pairs, u1, u2, ii, jj, pa, pca, psa, pb, sqrt_spread,
                      max_dir_diff, max_hypotheses, window_m):
    """Two-pair hypotheses of ``register_lines`` step 2 (δx, δy by Cramer's rule, δθ the mean
    direction difference).

    Args:
        cm: (N,) candidate pairs in the rotation modes.
        all_pairs: every combination of two of them (``np.triu_indices`` order), else the
            drawn ones ``(cm[u1], cm[u2])`` (u1, u2: (D,) indices into cm).
        ii, jj, pa, pca, psa, pb: (C,) the candidate pairs.
        sqrt_spread: least |sin| of the angle between the two walls.
        max_dir_diff: largest |direction difference| between the two pairs [rad].
        max_hypotheses: the first this many good combinations are used.
        window_m: hypotheses with a translation beyond this are dropped.
    Returns:
        (number of good combinations, (1 + H, 3) hypotheses with the identity first).
    """
    N = cm.shape[0]
    D = N * (N - 1) // 2 if all_pairs else u1.shape[0]
    out = np.zeros((min(D, max_hypotheses) + 1, 3))
    n_good = 0
    H = 1
    a = 0
    b = 1
    for d in range(D):
        if all_pairs:
            c1, c2 = cm[a], cm[b]
            b += 1
            if b == N:
                a += 1
                b = a + 1
        else:
            c1, c2 = cm[u1[d]], cm[u2[d]]
        det = pca[c1] * psa[c2] - psa[c1] * pca[c2]                 # sin of the angle
        if not (ii[c1] != ii[c2] and jj[c1] != jj[c2] and abs(det) >= sqrt_spread
                and abs(_wrap_half(pa[c1] - pa[c2])) <= max_dir_diff):
            continue
        n_good += 1
        dth = pa[c1] + 0.5 * _wrap_half(pa[c2] - pa[c1])
        dx = (pb[c1] * psa[c2] - psa[c1] * pb[c2]) / det
        dy = (pca[c1] * pb[c2] - pb[c1] * pca[c2]) / det
        if math.hypot(dx, dy) <= window_m:
            out[H, 0] = dx
            out[H, 1] = dy
            out[H, 2] = dth
            H += 1
        if n_good == max_hypotheses:
            break
    return n_good, out[:H]


@njit
def residual_counts_kernel(hyp, starts, pa, pca, psa, pb, inlier_m, inlier_rad):
    """(H,) observations with an inlier pair under each hypothesis, residuals only
    (``_obs_counts(_residual_ok(...))``).

    Args:
        hyp: (H, 3) corrections (δx, δy, δθ).
        starts: (R,) first pair of each observation's run (pairs sorted by observation).
        pa, pca, psa, pb: (C,) the candidate pairs (``candidate_pairs_kernel``).
    """
    H, C, R = hyp.shape[0], pa.shape[0], starts.shape[0]
    out = np.zeros(H, np.int64)
    for h in range(H):
        hx, hy, ht = hyp[h, 0], hyp[h, 1], hyp[h, 2]
        n = 0
        for r in range(R):
            end = starts[r + 1] if r + 1 < R else C
            for c in range(starts[r], end):
                if (abs(pb[c] - (pca[c] * hx + psa[c] * hy)) <= inlier_m
                        and abs(_wrap_half(pa[c] - ht)) <= inlier_rad):
                    n += 1
                    break
        out[h] = n
    return out


@njit
def inliers_kernel(hyp, cp_x, cp_y, cp_c, cp_s, ii, jj, pa, pca, psa, pb, ends, m_c, m_s,
                   tmin, tmax, inlier_m, inlier_rad, extent_gap_m):
    """(H, C) inlier flags with the extent check (``loop_closure._inliers``).

    Args:
        hyp: (H, 3) corrections; cp_x, cp_y, cp_c, cp_s: (H,) the corrected poses' position and
            cos / sin of their heading.
        ii, jj, pa, pca, psa, pb: (C,) the candidate pairs.
        ends: (M, 2, 2) observed segment ends, robot frame [m].
        m_c, m_s: (K,) cos, sin of the stored landmark normals α (not flipped).
        tmin, tmax: (K,) the landmarks' extents along (−sin α, cos α) [m] (NaN: unknown).
    """
    H, C = hyp.shape[0], pa.shape[0]
    out = np.zeros((H, C), np.bool_)
    for h in range(H):
        hx, hy, ht = hyp[h, 0], hyp[h, 1], hyp[h, 2]
        px, py, c, s = cp_x[h], cp_y[h], cp_c[h], cp_s[h]
        for k in range(C):
            if not (abs(pb[k] - (pca[k] * hx + psa[k] * hy)) <= inlier_m
                    and abs(_wrap_half(pa[k] - ht)) <= inlier_rad):
                continue
            i, j = ii[k], jj[k]
            lo_e, hi_e = tmin[j], tmax[j]
            t0 = t1 = 0.0
            for e in range(2):
                qx, qy = ends[i, e, 0], ends[i, e, 1]
                wx = px + c * qx - s * qy
                wy = py + s * qx + c * qy
                t = -wx * m_s[j] + wy * m_c[j]
                if e == 0:
                    t0 = t
                else:
                    t1 = t
            if math.isnan(t0) or math.isnan(t1) or math.isnan(lo_e) or math.isnan(hi_e):
                out[h, k] = True
                continue
            lo, hi = min(t0, t1), max(t0, t1)
            out[h, k] = hi >= lo_e - extent_gap_m and lo <= hi_e + extent_gap_m
    return out


@njit
def worth_trying_kernel(xbar, z_rho, z_alpha, means, cos_a, sin_a, near, cols, window_m,
                        window_rad, inlier_m, inlier_rad, min_inliers, margin):
    """(P,) particles where a registration could be accepted (``LoopCloser._worth_trying``).

    Args:
        xbar: (P, 3) predicted poses.
        z_rho, z_alpha: (M,) observed lines.
        means: (P, L, 2) the landmark slots (ρ, α); cos_a, sin_a: (P, L) cos, sin of α (read
            only where ``near``).
        near: (P, L) old and in reach.
        cols: (R,) the slots to look at (the others are not in reach of any particle).
    """
    P, M, R = xbar.shape[0], z_rho.shape[0], cols.shape[0]
    out = np.zeros(P, np.bool_)
    got_c = np.zeros(M, np.bool_)
    got_i = np.zeros(M, np.bool_)
    a_obs = np.empty(M)
    for p in range(P):
        x, y, th = xbar[p, 0], xbar[p, 1], xbar[p, 2]
        for m in range(M):
            a_obs[m] = th + z_alpha[m]
            got_c[m] = False
            got_i[m] = False
        for r in range(R):
            l = cols[r]
            if not near[p, l]:
                continue
            # the predicted ρ of the slot, once for all observations
            rho_pred = abs(means[p, l, 0] - x * cos_a[p, l] - y * sin_a[p, l])
            for m in range(M):
                if got_c[m] and got_i[m]:
                    continue
                b = abs(rho_pred - z_rho[m])
                if b > window_m and b > inlier_m:
                    continue                    # the direction cannot matter
                d_a = abs(_wrap_half(means[p, l, 1] - a_obs[m]))
                if d_a <= window_rad and b <= window_m:
                    got_c[m] = True
                if d_a <= inlier_rad and b <= inlier_m:
                    got_i[m] = True
        cand = 0
        ident = 0
        for m in range(M):
            cand += got_c[m]
            ident += got_i[m]
        out[p] = cand >= min_inliers and cand >= ident + margin
    return out


@njit
def in_reach_kernel(xbar, means, extents, pi, li, cos_o, sin_o, reach):
    """(P, L): slots (pi[k], li[k]) whose line's known extent passes within ``reach`` of the
    particle's pose (``LoopCloser._in_reach``); every other slot False.

    Args:
        xbar: (P, 3) predicted poses; means, extents: (P, L, 2).
        pi, li: (N,) the slots to test; cos_o, sin_o: (N,) cos, sin of their α.
    """
    P, L = means.shape[0], means.shape[1]
    out = np.zeros((P, L), np.bool_)
    for k in range(pi.shape[0]):
        p, l = pi[k], li[k]
        x, y = xbar[p, 0], xbar[p, 1]
        ca, sa = cos_o[k], sin_o[k]
        d = means[p, l, 0] - (x * ca + y * sa)
        t = -x * sa + y * ca
        lo, hi = extents[p, l, 0], extents[p, l, 1]
        if math.isnan(lo):
            along = 0.0
        else:
            # np.maximum propagates NaN (hi may be NaN alone)
            a1, a2 = lo - t, t - hi
            if math.isnan(a1) or math.isnan(a2):
                along = math.nan
            else:
                along = max(max(a1, a2), 0.0)
        # hypot(d, ±0) is |d| exactly (IEEE 754); the library call only otherwise
        out[p, l] = (abs(d) if along == 0.0 else math.hypot(d, along)) <= reach
    return out


@njit
def cluster_rows_kernel(tries, cols, near, means, extents):
    """(W, 4 R) the cluster keys' values of ``LoopCloser.correct``: per tried particle, the
    means (R, 2) then the extents (R, 2) of the slots ``cols``, 0.0 where not ``near`` — the
    values (and bytes) of ``np.where(near, means[np.ix_(tries, cols)], 0.0)`` and likewise the
    extents, side by side.

    Args:
        tries: (W,) particles; cols: (R,) slots; near: (P, L) bool; means, extents: (P, L, 2).
    """
    W, R = tries.shape[0], cols.shape[0]
    out = np.zeros((W, 4 * R))
    for w in range(W):
        p = tries[w]
        for r in range(R):
            l = cols[r]
            if near[p, l]:
                out[w, 2 * r] = means[p, l, 0]
                out[w, 2 * r + 1] = means[p, l, 1]
                out[w, 2 * R + 2 * r] = extents[p, l, 0]
                out[w, 2 * R + 2 * r + 1] = extents[p, l, 1]
    return out


__all__ = ['cluster_rows_kernel', 'candidate_pairs_kernel', 'hypotheses_kernel', 'residual_counts_kernel', 'inliers_kernel',
           'worth_trying_kernel', 'in_reach_kernel']
