"""Compiled kernels of the unknown association and the landmark life cycle (``filter.kernels =
'numba'``; issue 6). The numpy code in ``association.py`` and ``framework.ParticleFilter`` stays
the reference: these loops over particles compute the same values in the same floating-point
order, so the association codes, d² and life-cycle counters are identical (tests/filters/
test_association_kernels.py; the whole Intel replay, benchmarks/filters/SECTION.md).

The association is split around the filter's ``innovation`` hook, which stays the filter's own
(a DD / EKF moment method, possibly compiled by the filter):

1. ``preselect``: per (particle, observation) of one kind the ``K`` same-kind landmarks with the
   smallest R-normalised innovation at the mean pose (ties: lower slot first, NaN scores first,
   as ``_k_smallest``'s rounds of ``argmin``), laid out as the numpy code lays them out (slots
   ascending, −1 pads first); then the candidate pairs in ``np.nonzero`` order, the drift
   terms and the line extent check;
2. the caller gathers the pairs' landmarks and calls ``innovation`` on them;
3. ``pair_d2``: S = Pzx + Pzm + R (+ the drift terms), d² = νᵀ S⁻¹ ν, the too-close and branch
   checks of lines, scattered into the (P, M, K) candidate table;
4. ``greedy``: ``association.greedy_assign_candidates`` (gates, ambiguity, mutual exclusion by
   increasing d², first minimum in (observation, candidate) order).

``life_cycle``: ``ParticleFilter._life_cycle``'s expected-in-view test, missed counters and
pruning, in place; ``life_cycle_occlusion``: its occlusion-aware variant (the scan's beams decide
whether a landmark expected in view but not associated was missed; ``beam_evidence``).

Trigonometry of the landmark directions (lines) and of the particle headings is computed by
the caller with numpy (the filter's ``TrigCache``) and passed in, so the kernels use exactly the
values the numpy code uses; the kernels' own ``atan2`` / ``hypot`` (points) are libm's, as
numpy's (checked bitwise by the tests on this machine's inputs).
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.jit import njit

F64 = NDArray[np.float64]
_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 1.0 / _TWO_PI
_PI = np.pi


@njit
def _wrap(a: float) -> float:
    """(a + π) % 2π − π exactly as numpy's remainder (and Python's float %, the same: fmod,
    then + 2π for a negative remainder, +0 for a zero one), without fmod where it need not be
    called (it costs tens of ns): for y = a + π in [0, 2π) fmod gives y, in [2π, 4π) it gives
    y − 2π, which the subtraction gives exactly (Sterbenz), and in [−2π, 0) the remainder is
    the rounded y + 2π."""
    y = a + _PI
    if y >= 0.0:
        if y < _TWO_PI:
            r = y
        elif y < 2.0 * _TWO_PI:
            r = y - _TWO_PI
        else:
            r = y % _TWO_PI
    elif y >= -_TWO_PI:
        r = y + _TWO_PI
    else:
        r = y % _TWO_PI                 # also NaN
    return r - _PI


@njit
def _wrap_fast(a: float) -> float:
    """``_wrap`` without branches in the usual range (y = a + π in [−2π, 4π)): the same
    values (the same three cases as selects: y, y − 2π exact, y + 2π rounded)."""
    y = a + _PI
    if -_TWO_PI <= y < 2.0 * _TWO_PI:
        return (y - _TWO_PI * (y >= _TWO_PI) + _TWO_PI * (y < 0.0)) - _PI
    return y % _TWO_PI - _PI


@njit
def _nanmin(a: float, b: float) -> float:
    """np.minimum: NaN if either is NaN."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@njit
def _nanmax(a: float, b: float) -> float:
    """np.maximum: NaN if either is NaN."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@njit
def preselect(x, cth, sth, means, active, lkind, ca, sa, kind, is_line, J, z, invR0, invR1,
              Kmax, extents, endpoints, extent_gap, drift, now, last, drift_m, drift_rad,
              drift_max_m, drift_max_rad, slots):
    """Candidates of the observations ``J`` of one kind, their pairs and the extent check.

    Args:
        x: (P, 3) predicted pose means; cth, sth: (P,) cos θ, sin θ of them.
        means: (P, L, 2); active: (P, L) bool; lkind: (P, L) int8 landmark kinds.
        ca, sa: (P, L) cos α, sin α of ``means[..., 1]`` (lines; ignored for points).
        kind: the observations' kind; is_line: 1 for ``LineModel`` (h, extents), 0 for points.
        J: (Mk,) the observations' indices; z: (M, 2); invR0, invR1: (M,) 1 / R₀₀, 1 / R₁₁.
        Kmax: candidate places per observation (≤ L).
        extents: (P, L, 2); endpoints: (M, 2, 2) robot frame; extent_gap: [m].
        drift: 1 when the drift gate is on (then ``now`` (P,), ``last`` (P, L) and the four
            drift parameters are used).
        slots: (P, M, Kmax) int64, −1 on entry; the rows of ``J`` are filled.
    Returns:
        (n, pp, jj, kk, sl, sig_p2, sig_t2): the first ``n`` entries of the (P·Mk·Kmax,)
        arrays are the pairs that pass the extent check, in ``np.nonzero`` order — particle,
        local observation index (into ``J``), candidate place, slot and drift variances.
    """
    P, L = active.shape
    Mk = J.shape[0]
    # the columns some particle holds of the kind (the numpy code's ``cols``), ascending
    cols = np.empty(L, np.int64)
    C = 0
    for l in range(L):
        for p in range(P):
            if active[p, l] and lkind[p, l] == kind:
                cols[C] = l
                C += 1
                break
    cap = P * Mk * Kmax
    pp = np.empty(cap, np.int64)
    jj = np.empty(cap, np.int64)
    kk = np.empty(cap, np.int64)
    sl = np.empty(cap, np.int64)
    sp2 = np.zeros(cap)
    st2 = np.zeros(cap)
    if C == 0:
        return 0, pp, jj, kk, sl, sp2, st2
    K = min(Kmax, C)
    zh0 = np.empty(C)
    zh1 = np.empty(C)
    pen = np.empty(C)
    score = np.empty(C)
    bv = np.empty(K)
    bi = np.empty(K, np.int64)
    row = np.empty(K, np.int64)
    n = 0
    for p in range(P):
        xp, yp, tp = x[p, 0], x[p, 1], x[p, 2]
        for c in range(C):
            l = cols[c]
            # not a candidate: + inf (NaN stays NaN, as in the numpy code)
            pen[c] = 0.0 if active[p, l] and lkind[p, l] == kind else np.inf
            if is_line:
                rho = means[p, l, 0] - (xp * ca[p, l] + yp * sa[p, l])
                al = means[p, l, 1] - tp
                zh0[c] = abs(rho)
                zh1[c] = _wrap_fast(al + _PI * (rho < 0.0))
            else:
                dx = means[p, l, 0] - xp
                dy = means[p, l, 1] - yp
                zh0[c] = math.hypot(dx, dy)
                zh1[c] = _wrap(math.atan2(dy, dx) - tp)
        for jl in range(Mk):
            j = J[jl]
            z0, z1, r0, r1 = z[j, 0], z[j, 1], invR0[j], invR1[j]
            # the scores first (a branch-free loop the compiler vectorises), in the numpy code's
            # operation order (association.associate_unknown)
            for c in range(C):
                b0 = z0 - zh0[c]
                b0 = b0 * b0
                b0 = b0 * r0
                b1 = z1 - zh1[c]
                b2 = np.rint(b1 * _INV_TWO_PI) * _TWO_PI
                b1 = b1 - b2
                b1 = b1 * b1
                b1 = b1 * r1
                score[c] = (b0 + b1) + pen[c]
            nb = 0
            thr = np.inf                # the K-th best so far (inf until K are kept)
            for c in range(C):
                s = score[c]
                # keep the K first in the order of repeated argmin: NaN first (by column),
                # then by value, ties by column (columns come in ascending order); inf scores
                # are never candidates and rank after every finite one: never kept
                if s >= thr:
                    continue            # the usual case: one comparison (False for NaN)
                if s == s:
                    if nb < K:
                        q = nb
                        nb += 1
                    else:
                        q = K - 1
                    while q > 0 and s < bv[q - 1]:
                        bv[q] = bv[q - 1]
                        bi[q] = bi[q - 1]
                        q -= 1
                else:
                    q = 0
                    while q < nb and bv[q] != bv[q]:
                        q += 1
                    if q >= K:
                        continue
                    if nb < K:
                        nb += 1
                    for r in range(nb - 1, q, -1):
                        bv[r] = bv[r - 1]
                        bi[r] = bi[r - 1]
                bv[q] = s
                bi[q] = cols[c]
                if nb == K:
                    # K NaN kept: nothing else can enter (-inf: every number is skipped)
                    thr = bv[K - 1] if bv[K - 1] == bv[K - 1] else -np.inf
            # finite picks as slots, ascending, −1 pads first (``top.sort``)
            nf = 0
            for q in range(nb):
                if np.isfinite(bv[q]):
                    row[nf] = bi[q]
                    nf += 1
            row[:nf].sort()
            for q in range(K):
                slots[p, j, q] = -1 if q < K - nf else row[q - (K - nf)]
            for q in range(K - nf, K):
                l = slots[p, j, q]
                g2p = 0.0
                g2t = 0.0
                if drift:
                    travel = _nanmax(now[p] - last[p, l], 0.0)
                    g2p = _nanmin(drift_m * travel, drift_max_m)
                    g2p = g2p * g2p
                    g2t = _nanmin(drift_rad * travel, drift_max_rad)
                    g2t = g2t * g2t
                if is_line:
                    gap = extent_gap + 2.0 * math.sqrt(g2p) if drift else extent_gap
                    # association._extent_ok_pairs: segment ends to the world, then along the line
                    c, s_ = cth[p], sth[p]
                    lo = hi = 0.0
                    for e in range(2):
                        e0, e1 = endpoints[j, e, 0], endpoints[j, e, 1]
                        wx = xp + c * e0 - s_ * e1
                        wy = yp + s_ * e0 + c * e1
                        t = -wx * sa[p, l] + wy * ca[p, l]
                        if e == 0:
                            lo = t
                            hi = t
                        else:
                            lo = _nanmin(lo, t)
                            hi = _nanmax(hi, t)
                    tmin = extents[p, l, 0]
                    tmax = extents[p, l, 1]
                    ok = (hi >= tmin - gap) and (lo <= tmax + gap)
                    if not (ok or lo != lo or tmin != tmin or tmax != tmax):
                        continue
                pp[n] = p
                jj[n] = jl
                kk[n] = q
                sl[n] = l
                sp2[n] = g2p
                st2[n] = g2t
                n += 1
    return n, pp, jj, kk, sl, sp2, st2


@njit
def pair_d2(n, pp, jj, kk, J, sl, zh, Pzx, Pzm, z, R, x, means, ca, sa, is_line, drift, sp2, st2,
            min_rho_sigmas, d2c):
    """d² of the candidate pairs from the filter's innovation moments, into ``d2c`` (P, M, K).

    Args:
        n, pp, jj, kk, sl, sp2, st2: the pairs from ``preselect`` (first ``n`` entries).
        J: (Mk,) the kind's observation indices.
        zh: (n, 2), Pzx, Pzm: (n, 2, 2): ``innovation`` of the pairs.
        z: (M, 2), R: (M, 2, 2) the observations.
        x: (P, 3) predicted poses; means: (P, L, 2); ca, sa: (P, L) cos α, sin α (lines).
        is_line, drift: flags as ``preselect``; min_rho_sigmas: ``LineModel.too_close``'s k.
    """
    for i in range(n):
        p = pp[i]
        j = J[jj[i]]
        l = sl[i]
        S00 = Pzx[i, 0, 0] + Pzm[i, 0, 0] + R[j, 0, 0]
        S01 = Pzx[i, 0, 1] + Pzm[i, 0, 1] + R[j, 0, 1]
        S10 = Pzx[i, 1, 0] + Pzm[i, 1, 0] + R[j, 1, 0]
        S11 = Pzx[i, 1, 1] + Pzm[i, 1, 1] + R[j, 1, 1]
        S00_gate = S00
        if drift:
            # the gate only: S of the update itself is unchanged
            S00_gate = S00 + sp2[i]
            if is_line:
                S11 = S11 + st2[i]
            else:
                r = _nanmax(zh[i, 0], 0.5)
                S11 = S11 + st2[i] + sp2[i] / (r * r)
        n0 = z[j, 0] - zh[i, 0]
        n1 = _wrap(z[j, 1] - zh[i, 1])
        det = S00_gate * S11 - S01 * S10
        dd = (S11 * n0 * n0 - (S01 + S10) * n0 * n1 + S00_gate * n1 * n1) / det
        if is_line:
            rho = means[p, l, 0] - (x[p, 0] * ca[p, l] + x[p, 1] * sa[p, l])   # signed ρ'
            v = S00 if S00 >= 0.0 or S00 != S00 else 0.0
            if abs(rho) < min_rho_sigmas * math.sqrt(v):
                dd = np.inf
            elif drift and not rho > 0:
                dd = np.inf            # seen from the other side: another face
        d2c[p, j, kk[i]] = dd


@njit
def greedy(slots, d2, gate_reject, gate_augment, rounds, margin):
    """``association.greedy_assign_candidates`` (same codes, same tie-breaks).

    Args:
        slots: (P, M, K) candidate slots (−1 pads); d2: (P, M, K) (inf: impossible).
        rounds: at most this many assignments per particle; margin: ambiguity margin (≤ 0: off).
    Returns:
        (P, M) int64 slot, −1 (NEW) or −2 (IGNORE).
    """
    P, M, K = d2.shape
    assoc = np.full((P, M), -2, np.int64)
    D = np.empty((M, K))
    for p in range(P):
        any_ok = False
        for j in range(M):
            best = np.inf
            nan = False
            for k in range(K):
                v = d2[p, j, k]
                if v != v:
                    nan = True
                elif v < best:
                    best = v
            if not nan and best >= gate_augment:
                assoc[p, j] = -1
            amb = False
            if margin > 0 and K >= 2:
                # the two smallest, NaN last (np.partition)
                a = np.inf
                b = np.inf
                na = 0
                for k in range(K):
                    v = d2[p, j, k]
                    if v != v:
                        continue
                    na += 1
                    if v < a:
                        b = a
                        a = v
                    elif v < b:
                        b = v
                if na < 2:
                    b = np.nan
                if na < 1:
                    a = np.nan
                amb = (b < gate_reject) and (b < a + margin)
            for k in range(K):
                v = d2[p, j, k]
                if v < gate_reject and not amb:
                    D[j, k] = v
                    any_ok = True
                else:
                    D[j, k] = np.inf
        if not any_ok:
            continue
        for _ in range(rounds):
            bj = -1
            bk = -1
            bv = np.inf
            for j in range(M):
                for k in range(K):
                    if D[j, k] < bv:
                        bv = D[j, k]
                        bj = j
                        bk = k
            if bj < 0:
                break
            l = slots[p, bj, bk]
            assoc[p, bj] = l
            for k in range(K):
                D[bj, k] = np.inf
            for j in range(M):
                for k in range(K):
                    if slots[p, j, k] == l:
                        D[j, k] = np.inf
    return assoc


@njit
def _mark_hits(has, slot, p, hit):
    """``hit[l]`` = particle p associated slot l this step (``hit`` (L,) bool, reset here)."""
    hit[:] = False
    for j in range(has.shape[1]):
        if has[p, j]:
            hit[slot[p, j]] = True


@njit
def _view_point(means, extents, ca, sa, p, l, is_line):
    """The world point of slot l that the in-view test looks at: a point landmark itself, a
    line the midpoint of its known extent (NaN extent: never in view)."""
    if is_line:
        t = 0.5 * (extents[p, l, 0] + extents[p, l, 1])
        return (means[p, l, 0] * ca[p, l] - t * sa[p, l],
                means[p, l, 0] * sa[p, l] + t * ca[p, l])
    return means[p, l, 0], means[p, l, 1]


@njit
def _in_view(dx, dy, c, s, mr2, fov_test, cos_half_fov):
    """Whether the offset (dx, dy) from the robot lies within range (squared ``mr2``) and, with
    ``fov_test``, within the field of view of a robot heading (c, s) = (cos θ, sin θ)."""
    d2 = dx * dx + dy * dy
    ev = d2 < mr2
    if ev and fov_test:
        ev = dx * c + dy * s >= cos_half_fov * math.sqrt(d2)
    return ev


@njit
def life_cycle(active, lkind, means, extents, ca, sa, x, cth, sth, has, slot, seen, missed, C,
               point_kind, line_kind, max_range, fov_test, cos_half_fov, prune_missed,
               prune_confirmed, min_seen):
    """``ParticleFilter._life_cycle`` on the slots [0, C): misses and pruning, in place.

    Args:
        active: (P, L) bool; lkind: (P, L) int8; means, extents: (P, L, 2).
        ca, sa: (P, L) cos α, sin α of the line directions; x: (P, 3) poses, cth, sth: (P,)
            cos θ, sin θ.
        has: (P, M) associated; slot: (P, M) their slots.
        seen, missed: (P, L) int32 (``missed`` updated in place).
        point_kind, line_kind: the kinds the filter has a model for (−1: none).
        max_range: [m]; fov_test: 1 when half the field of view < π, then the bearing test
            against ``cos_half_fov``.
        prune_missed, prune_confirmed, min_seen: the life-cycle rule (framework docstring).
    """
    P = active.shape[0]
    mr2 = max_range * max_range
    hit = np.zeros(active.shape[1], np.bool_)
    for p in range(P):
        _mark_hits(has, slot, p, hit)
        xp, yp = x[p, 0], x[p, 1]
        for l in range(C):
            if not active[p, l]:
                continue
            k = lkind[p, l]
            if k == line_kind or k == point_kind:
                qx, qy = _view_point(means, extents, ca, sa, p, l, k == line_kind)
                if (not hit[l] and _in_view(qx - xp, qy - yp, cth[p], sth[p], mr2, fov_test,
                                            cos_half_fov)):
                    missed[p, l] += 1
            if missed[p, l] - seen[p, l] >= prune_missed:
                if prune_confirmed or seen[p, l] < min_seen:
                    active[p, l] = False


@njit
def beam_evidence(px, py, xs, ys, ts, ranges, amin, inc, rmin, rmax, margin):
    """``beam_lookup``'s evidence code alone."""
    return beam_lookup(px, py, xs, ys, ts, ranges, amin, inc, rmin, rmax, margin)[0]


@njit
def beam_lookup(px, py, xs, ys, ts, ranges, amin, inc, rmin, rmax, margin):
    """What the beam towards the world point (px, py) says about a landmark there.

    Args:
        px, py: the point [m]; xs, ys, ts: the sensor's world pose [m, m, rad].
        ranges: (N,) the scan's ranges [m]; amin, inc: beam i at amin + i·inc [rad];
        rmin, rmax: valid returns lie in [rmin, rmax) [m]; margin: [m].
    Returns:
        (code, beam): code 0: no evidence (no beam that way, an invalid beam, or a return
        shorter than the distance d − margin: occluded); 1: a return within ±margin of d
        (something is there); 2: the beam passed beyond d + margin, or no return while
        d + margin < rmax (free space). beam: the beam's index (−1: none that way).
    """
    dx = px - xs
    dy = py - ys
    d = math.sqrt(dx * dx + dy * dy)
    if not d == d:
        return 0, -1
    rel = _wrap(math.atan2(dy, dx) - ts)
    kf = math.floor((rel - amin) / inc + 0.5)
    if not (kf >= 0.0 and kf < ranges.shape[0]):
        return 0, -1
    kb = int(kf)
    r = ranges[kb]
    if not r >= rmin:                        # NaN or below the minimum: says nothing
        return 0, kb
    if r >= rmax:                            # no return (incl. +inf)
        return (2 if d + margin < rmax else 0), kb
    if r < d - margin:
        return 0, kb
    if r <= d + margin:
        return 1, kb
    return 2, kb


@njit
def _explained(p, rx, ry, has, slot, lkind, means, extents, ca, sa, line_kind, point_kind, margin):
    """Whether the world point (rx, ry) lies within ``margin`` of a landmark particle ``p``
    associated (or created) this step: a line (perpendicular offset, along its extent ±
    margin) or a point."""
    for j in range(has.shape[1]):
        if not has[p, j]:
            continue
        s = slot[p, j]
        k = lkind[p, s]
        if k == line_kind:
            off = means[p, s, 0] - (rx * ca[p, s] + ry * sa[p, s])
            tt = ry * ca[p, s] - rx * sa[p, s]
            if (abs(off) <= margin and tt >= extents[p, s, 0] - margin
                    and tt <= extents[p, s, 1] + margin):
                return True
        elif k == point_kind:
            ddx = rx - means[p, s, 0]
            ddy = ry - means[p, s, 1]
            if ddx * ddx + ddy * ddy <= margin * margin:
                return True
    return False


@njit
def life_cycle_occlusion(active, lkind, means, extents, ca, sa, x, cth, sth, has, slot, missed, C,
                         point_kind, line_kind, max_range, fov_test, cos_half_fov, prune_missed,
                         ranges, amin, inc, rmin, rmax, spose, margin, cap, free_w, hit_w,
                         surf_w, sin_min_inc, explain, cts, sts, bc, bs):
    """``ParticleFilter._life_cycle_occlusion`` on the slots [0, C): the occlusion-aware net
    miss score in ``missed`` and pruning, in place.

    Args:
        active, lkind, means, extents, ca, sa, x, cth, sth, has, slot, point_kind, line_kind,
            max_range, fov_test, cos_half_fov: as ``life_cycle`` (``has`` / ``slot`` include
            the landmarks this step created).
        missed: (P, L) int32 net miss score (updated in place).
        prune_missed: prune at a score ≥ this.
        ranges, amin, inc, rmin, rmax: the scan (``beam_evidence``); spose: (3,) sensor pose in
            the robot frame; margin [m]; cap: the score's floor is −cap; free_w: misses a
            free-space violation counts; hit_w: the score's drop per association; surf_w:
            misses a return at the landmark counts; sin_min_inc: lines the beam meets at an angle
            whose sine is below this give no evidence.
        explain: 1: a miss counts only when the beam's return lies within the margin of a
            landmark the particle associated (or created) this step (``_explained``: a twin
            won); no-returns then give none. cts, sts: (P,) cos, sin of the sensors' world
            headings; bc, bs: (N,) cos, sin of the beam angles in the sensor frame (used
            with ``explain``).
    """
    P = active.shape[0]
    mr2 = max_range * max_range
    hit = np.zeros(active.shape[1], np.bool_)
    for p in range(P):
        _mark_hits(has, slot, p, hit)
        xp, yp = x[p, 0], x[p, 1]
        xs = xp + (cth[p] * spose[0] - sth[p] * spose[1])
        ys = yp + (sth[p] * spose[0] + cth[p] * spose[1])
        ts = x[p, 2] + spose[2]
        for l in range(C):
            if not active[p, l]:
                continue
            if hit[l]:
                m = missed[p, l] - hit_w
                missed[p, l] = m if m > -cap else -cap
            else:
                k = lkind[p, l]
                if k == line_kind or k == point_kind:
                    qx, qy = _view_point(means, extents, ca, sa, p, l, k == line_kind)
                    ev = _in_view(qx - xp, qy - yp, cth[p], sth[p], mr2, fov_test, cos_half_fov)
                    if ev and k == line_kind and sin_min_inc > 0.0:
                        dxs = qx - xs
                        dys = qy - ys
                        ev = (abs(dxs * ca[p, l] + dys * sa[p, l])
                              >= sin_min_inc * math.sqrt(dxs * dxs + dys * dys))
                    if ev:
                        e, kb = beam_lookup(qx, qy, xs, ys, ts, ranges, amin, inc, rmin, rmax,
                                            margin)
                        if e != 0 and explain:
                            r = ranges[kb]
                            if r >= rmax:
                                e = 0
                            else:
                                rx = xs + r * (cts[p] * bc[kb] - sts[p] * bs[kb])
                                ry = ys + r * (sts[p] * bc[kb] + cts[p] * bs[kb])
                                if not _explained(p, rx, ry, has, slot, lkind, means, extents,
                                                  ca, sa, line_kind, point_kind, margin):
                                    e = 0
                        if e == 1:
                            missed[p, l] += surf_w
                        elif e == 2:
                            missed[p, l] += free_w
            if missed[p, l] >= prune_missed:
                active[p, l] = False


@njit
def wrap_array(a):
    """(2, n) ``_wrap`` and ``_wrap_fast`` of (n,) angles (tests: both must equal numpy's
    (a + π) % 2π − π bitwise)."""
    out = np.empty((2, a.shape[0]))
    for i in range(a.shape[0]):
        out[0, i] = _wrap(a[i])
        out[1, i] = _wrap_fast(a[i])
    return out


# ------------------------------------------------------------------ the observation step's bookkeeping

@njit
def _segment_t(x, y, c, s, e, ca, sa):
    """(t_min, t_max) along the line (cos α, sin α) = (ca, sa) of the segment ends ``e`` (2, 2)
    seen from the pose (x, y) with (cos θ, sin θ) = (c, s): ``framework._segment_coords``
    (``geometry.transform_points`` then ``line_coordinate``), reduced as np.min / np.max
    (NaN propagates)."""
    t0 = -(x + c * e[0, 0] - s * e[0, 1]) * sa + (y + s * e[0, 0] + c * e[0, 1]) * ca
    t1 = -(x + c * e[1, 0] - s * e[1, 1]) * sa + (y + s * e[1, 0] + c * e[1, 1]) * ca
    return _nanmin(t0, t1), _nanmax(t0, t1)


@njit
def _fmin(a, b):
    """np.fmin: the other where one is NaN."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a <= b else b


@njit
def _fmax(a, b):
    """np.fmax: the other where one is NaN."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a >= b else b


@njit
def scatter_updates(means, covs, seen, extents, pp, sl, mu, Sig, is_line, poses, cth, sth, ends, Jj,
                    ca_mu, sa_mu):
    """Write the landmark updates of the associated pairs back (``ParticleFilter._observe``):
    means, covariances, seen + 1 and (lines) the extents widened by the observed segment.

    Args:
        means (P, L, 2), covs (P, L, 2, 2), seen (P, L), extents (P, L, 2): in place.
        pp, sl: (n,) particle and slot of each pair; mu (n, 2), Sig (n, 2, 2) their posteriors.
        poses: (P, 3) sampled poses, cth, sth (P,) their cos θ, sin θ.
        ends: (M, 2, 2) observed segment ends (robot frame); Jj (n,) each pair's observation.
        ca_mu, sa_mu: (n,) cos, sin of ``mu[:, 1]`` (lines).
    """
    for i in range(pp.shape[0]):
        p = pp[i]
        l = sl[i]
        means[p, l, 0] = mu[i, 0]
        means[p, l, 1] = mu[i, 1]
        for a in range(2):
            for b in range(2):
                covs[p, l, a, b] = Sig[i, a, b]
        seen[p, l] += 1
        if is_line:
            lo, hi = _segment_t(poses[p, 0], poses[p, 1], cth[p], sth[p], ends[Jj[i]], ca_mu[i],
                                sa_mu[i])
            extents[p, l, 0] = _fmin(extents[p, l, 0], lo)
            extents[p, l, 1] = _fmax(extents[p, l, 1], hi)


@njit
def allocate_slots(active, new_mask):
    """``landmarks.allocate_slots``: the free slots of each particle, lowest first, given in
    observation order to its new landmarks ((P, M) int64, 0 where not new)."""
    P, L = active.shape
    M = new_mask.shape[1]
    out = np.zeros((P, M), np.int64)
    for p in range(P):
        l = 0
        for j in range(M):
            if new_mask[p, j]:
                while l < L and active[p, l]:
                    l += 1
                out[p, j] = l if l < L else 0
                l += 1
    return out
