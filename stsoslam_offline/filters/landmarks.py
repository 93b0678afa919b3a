"""Per-particle landmark storage helpers: copy-on-write, capacity growth, insertion, export.

``types.LandmarkSet`` holds (P, L, ...) arrays with a shared capacity L. A filter step that
changes landmarks first takes a private copy (``mutable_copy``), so states handed out earlier
never change; predict-only steps share the set untouched.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.models.observation import line_point
from stsoslam_offline.types import FilterState, LandmarkKind, LandmarkSet, MapLandmarks

F64 = NDArray[np.float64]


def mutable_copy(lm: LandmarkSet) -> LandmarkSet:
    """A deep copy whose arrays the caller may modify in place."""
    return LandmarkSet(lm.means.copy(), lm.covs.copy(), lm.active.copy(), lm.kind.copy(),
                       lm.ids.copy(), lm.seen.copy(), lm.missed.copy(), lm.extents.copy(),
                       None if lm.last_seen is None else lm.last_seen.copy(),
                       None if lm.odometer is None else lm.odometer.copy())


def grow(lm: LandmarkSet, capacity: int) -> LandmarkSet:
    """The set with at least ``capacity`` slots (doubling); existing slots keep their index."""
    L = lm.capacity
    if capacity <= L:
        return lm
    new_L = max(L, 1)
    while new_L < capacity:
        new_L *= 2
    P = lm.means.shape[0]
    out = LandmarkSet.empty(P, new_L)
    for name in ('means', 'covs', 'active', 'kind', 'ids', 'seen', 'missed', 'extents'):
        getattr(out, name)[:, :L] = getattr(lm, name)
    if lm.last_seen is None or lm.odometer is None:
        return dataclasses.replace(out, last_seen=None, odometer=None)
    out.last_seen[:, :L] = lm.last_seen
    out.odometer[:] = lm.odometer
    return out


def ensure_free(lm: LandmarkSet, num_new: int) -> LandmarkSet:
    """Grow so that every particle has at least ``num_new`` free slots."""
    used = int(lm.active.sum(axis=1).max()) if lm.active.size else 0
    return grow(lm, used + num_new)


def allocate_slots(active: NDArray[np.bool_], new_mask: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Distinct free slots for the new landmarks of each particle.

    Args:
        active: (P, L) occupied slots.
        new_mask: (P, M) observations that create a landmark in each particle.
    Returns:
        (P, M) slot index per new observation (0 where ``new_mask`` is False). The caller must
        have ensured enough free slots (``ensure_free``).
    """
    order = np.argsort(active, axis=1, kind='stable')            # free slots first, in order
    rank = np.cumsum(new_mask, axis=1) - 1
    rank = np.where(new_mask, rank, 0)
    return np.take_along_axis(order, rank, axis=1)


def line_segments(means: F64, extents: F64) -> F64:
    """(..., 2, 2) world segment ends of lines from their (ρ, α) and extents [t_min, t_max]."""
    return np.stack((line_point(means, extents[..., 0]), line_point(means, extents[..., 1])), axis=-2)


def best_particle_landmarks(state: FilterState) -> MapLandmarks:
    """The highest-weight particle's active landmarks, lines with ρ ≥ 0 and segments from extents.

    Lines are stored internally on either branch of the double cover (ρ, α) ≡ (−ρ, α + π)
    (observation.py); here they are normalised to ρ ≥ 0, flipping the extent coordinates.
    """
    lm = state.landmarks
    b = int(np.argmax(state.log_weights))
    sel = np.flatnonzero(lm.active[b])
    kind = lm.kind[b, sel].copy()
    means = lm.means[b, sel].copy()
    covs = lm.covs[b, sel].copy()
    ext = lm.extents[b, sel].copy()
    flip = (kind == LandmarkKind.LINE) & (means[:, 0] < 0)
    if flip.any():
        means[flip, 0] = -means[flip, 0]
        means[flip, 1] = (means[flip, 1] + 2 * np.pi) % (2 * np.pi) - np.pi  # α + π, wrapped
        covs[flip, 0, 1] = -covs[flip, 0, 1]
        covs[flip, 1, 0] = -covs[flip, 1, 0]
        ext[flip] = -ext[flip][:, ::-1]
    is_line = kind == LandmarkKind.LINE
    segments = np.full((sel.size, 2, 2), np.nan)
    if is_line.any():
        segments[is_line] = line_segments(means[is_line], ext[is_line])
    ids = lm.ids[b, sel]
    ids = np.where(ids >= 0, ids, sel).astype(np.int64)
    return MapLandmarks(kind=kind, means=means, covs=covs, seen=lm.seen[b, sel].copy(),
                        segments=segments, ids=ids)


# ---------------------------------------------------------------------- duplicate merging

def merge_duplicate_lines(lm: LandmarkSet, poses: F64, *, reach_m: float, max_offset_m: float,
                          max_angle_rad: float, max_gap_m: float, min_seen: int,
                          touched: NDArray[np.bool_] | None = None,
                          use_kernel: bool = True) -> NDArray[np.int64]:
    """Merge each particle's duplicate line landmarks near its pose (in place).

    A revisit whose pose has drifted (or that the loop closer moved back onto the old map only
    after a few scans) maps walls it had mapped before as new landmarks: the association gate is
    sized by the landmark's and the pose's covariances, which are small, so an offset of a few
    decimetres already makes a new landmark. Here two confirmed lines (``seen >= min_seen``) of
    one particle are taken for one wall when, on the same branch of the double cover
    (ρ, α) ≡ (−ρ, α + π),

    - their directions differ by at most ``max_angle_rad``,
    - their known extents overlap or leave a gap of at most ``max_gap_m`` along the line, and
    - line j passes within ``max_offset_m`` of line i at both ends of their common stretch
      (the middle of the gap when they do not overlap): a perpendicular distance, which does not
      suffer the ρ–α coupling of comparing (ρ, α) far from the origin.

    Only lines whose segment passes within ``reach_m`` of the particle's pose are compared (what
    the robot sees now: every place is checked when visited, and the cost follows the local map,
    not the whole one), and with ``touched`` only pairs of which one landmark is touched (the
    filter passes the slots associated or created in the step: a duplicate arises, or comes back
    into view, when one of its two copies is seen). The survivor is the slot seen more often (the
    older map, which the loop closer registers to); the pair is fused by covariance intersection
    with the weight ω = seen_k / (seen_k + seen_r) of the survivor: Σ⁻¹ = ω Σ_k⁻¹ + (1 − ω) Σ_r⁻¹
    and μ = Σ (ω Σ_k⁻¹ μ_k + (1 − ω) Σ_r⁻¹ μ_r) — consistent whatever the two estimates'
    correlation (both came from one particle's path), and SPD as a convex combination of SPD
    information matrices. The survivor's extent becomes the union of both segments projected on
    the fused line, ``seen`` the sum, ``missed`` the smaller count, ``last_seen`` the later
    odometer; the other slot is freed (``active`` False). Pairs are taken greedily in slot
    order, so chains of duplicates collapse into one within a call.

    Args:
        lm: the set to change (a ``mutable_copy``); (P, L) arrays.
        poses: (P, 3) particle poses [m, m, rad].
        reach_m: compare lines passing within this of the pose [m].
        max_offset_m: perpendicular distance between the two lines over their common stretch [m].
        max_angle_rad: direction difference [rad] (< π/2).
        max_gap_m: gap between the extents along the line [m] (negative: they must overlap
            by that much).
        min_seen: both landmarks must have been associated at least this often.
        touched: (P, L) pairs need one touched landmark (None: all pairs in reach).
        use_kernel: the compiled loop (``_merge_lines_kernel``); False: the same loop in Python
            (the reference for the tests; slow).
    Returns:
        (P,) number of landmarks freed per particle.
    """
    P = lm.means.shape[0]
    out = np.zeros(P, np.int64)
    if P == 0 or lm.capacity == 0:
        return out
    used = np.flatnonzero(lm.active.any(axis=0))
    if used.size < 2:
        return out
    C = int(used[-1]) + 1
    last_seen = lm.last_seen if lm.last_seen is not None else np.full(lm.active.shape, np.nan)
    tch = np.ones(lm.active.shape, np.bool_) if touched is None else np.array(touched, np.bool_)
    fn = _merge_lines_kernel_jit() if use_kernel else _merge_lines_kernel
    fn(lm.active, lm.kind, lm.means, lm.covs, lm.seen, lm.missed, lm.extents, last_seen, tch,
       np.ascontiguousarray(poses, dtype=np.float64), int(C), float(reach_m),
       float(max_offset_m), float(max_angle_rad), float(max_gap_m), int(min_seen),
       int(LandmarkKind.LINE), out)
    return out


def _merge_lines_kernel(active, kind, means, covs, seen, missed, extents, last_seen, touched,
                        poses, C, reach, max_off, max_ang, max_gap, min_seen, line_kind, out):
    """The loop of ``merge_duplicate_lines`` over particles and candidate pairs (in place).

    Per particle the candidates in reach are listed once with their line on the branch whose
    direction lies in [0, π) (``fa``; ρ and the extent flipped with it), so the pair loop's first
    tests (direction, extent gap) are a few subtractions; the offset test and the fusion follow
    for the pairs that pass.
    """
    P = active.shape[0]
    pi = np.pi
    cand = np.empty(C, np.int64)
    fa = np.empty(C)                       # direction folded to [0, pi)
    fr = np.empty(C)                       # rho on that branch
    flo = np.empty(C)                      # extent on that branch
    fhi = np.empty(C)
    for p in range(P):
        x, y = poses[p, 0], poses[p, 1]
        n = 0
        any_touched = False
        for l in range(C):
            if not active[p, l] or kind[p, l] != line_kind or seen[p, l] < min_seen:
                continue
            t0, t1 = extents[p, l, 0], extents[p, l, 1]
            if not (t0 <= t1):                        # NaN or empty extent: not compared
                continue
            r, a = means[p, l, 0], means[p, l, 1]
            ca, sa = np.cos(a), np.sin(a)
            d = x * ca + y * sa - r                   # signed distance of the pose to the line
            t = -x * sa + y * ca                      # pose's coordinate along it
            along = max(max(t0 - t, t - t1), 0.0)
            if d * d + along * along <= reach * reach:
                cand[n] = l
                f = a % pi
                if abs(f - a) > 0.5 * pi:             # folding flipped the branch
                    fr[n], flo[n], fhi[n] = -r, -t1, -t0
                else:
                    fr[n], flo[n], fhi[n] = r, t0, t1
                fa[n] = f
                any_touched = any_touched or touched[p, l]
                n += 1
        if not any_touched:
            continue
        for ii in range(n):
            i = cand[ii]
            if not active[p, i]:
                continue
            for jj in range(ii + 1, n):
                j = cand[jj]
                if not active[p, j] or not (touched[p, i] or touched[p, j]):
                    continue
                dd = fa[jj] - fa[ii]
                if dd > 0.5 * pi:
                    dd -= pi
                elif dd < -0.5 * pi:
                    dd += pi
                if abs(dd) > max_ang:
                    continue
                # near 0 / pi the folded branches of i and j differ: j's branch is flipped
                sgn = 1.0
                ri, ai = fr[ii], fa[ii]
                rj, aj = fr[jj], fa[jj]
                lo_i, hi_i = flo[ii], fhi[ii]
                lo_j, hi_j = flo[jj], fhi[jj]
                if abs(aj - ai) > 0.5 * pi:
                    aj = aj - pi if aj > ai else aj + pi
                    rj = -rj
                    lo_j, hi_j = -hi_j, -lo_j
                if max(lo_i - hi_j, lo_j - hi_i) > max_gap:
                    continue
                ta, tb = max(lo_i, lo_j), min(hi_i, hi_j)
                if ta > tb:
                    ta = tb = 0.5 * (ta + tb)
                cai, sai = np.cos(ai), np.sin(ai)
                caj, saj = np.cos(aj), np.sin(aj)
                ok = True
                for tt in (ta, tb):
                    px = ri * cai - tt * sai          # the point of line i at coordinate tt
                    py = ri * sai + tt * cai
                    if abs(px * caj + py * saj - rj) > max_off:
                        ok = False
                if not ok:
                    continue
                # the covariances on the branches used here: flipping negates the cross term
                si = 1.0 if abs(((ai - means[p, i, 1] + pi) % (2.0 * pi)) - pi) < 0.5 * pi else -1.0
                sj = 1.0 if abs(((aj - means[p, j, 1] + pi) % (2.0 * pi)) - pi) < 0.5 * pi else -1.0
                # survivor k (more sightings; i on a tie), removed r; both on i's folded branch
                mk0, mk1 = ri, ai
                mr0, mr1 = rj, aj
                ck00, ck01, ck11 = covs[p, i, 0, 0], si * covs[p, i, 0, 1], covs[p, i, 1, 1]
                cr00, cr01, cr11 = covs[p, j, 0, 0], sj * covs[p, j, 0, 1], covs[p, j, 1, 1]
                sk, sr = seen[p, i], seen[p, j]
                keep, drop = i, j
                kk = ii
                if sr > sk:
                    mk0, mk1, mr0, mr1 = mr0, mr1, mk0, mk1
                    ck00, ck01, ck11, cr00, cr01, cr11 = cr00, cr01, cr11, ck00, ck01, ck11
                    sk, sr = sr, sk
                    keep, drop = j, i
                    kk = jj
                w = sk / (sk + sr)
                dk = ck00 * ck11 - ck01 * ck01
                dr = cr00 * cr11 - cr01 * cr01
                if not (dk > 0.0 and dr > 0.0 and ck00 > 0.0 and cr00 > 0.0):
                    continue                          # not SPD: leave the pair alone
                ik00, ik01, ik11 = ck11 / dk, -ck01 / dk, ck00 / dk
                ir00, ir01, ir11 = cr11 / dr, -cr01 / dr, cr00 / dr
                f00 = w * ik00 + (1.0 - w) * ir00
                f01 = w * ik01 + (1.0 - w) * ir01
                f11 = w * ik11 + (1.0 - w) * ir11
                b0 = w * (ik00 * mk0 + ik01 * mk1) + (1.0 - w) * (ir00 * mr0 + ir01 * mr1)
                b1 = w * (ik01 * mk0 + ik11 * mk1) + (1.0 - w) * (ir01 * mr0 + ir11 * mr1)
                df = f00 * f11 - f01 * f01
                c00, c01, c11 = f11 / df, -f01 / df, f00 / df
                m0 = c00 * b0 + c01 * b1
                m1 = c01 * b0 + c11 * b1
                # the union of both segments, projected on the fused line
                cm, sm = np.cos(m1), np.sin(m1)
                lo, hi = np.inf, -np.inf
                for (rr, aa, t_lo, t_hi) in ((ri, ai, lo_i, hi_i), (rj, aj, lo_j, hi_j)):
                    ca_, sa_ = np.cos(aa), np.sin(aa)
                    for tt in (t_lo, t_hi):
                        px = rr * ca_ - tt * sa_
                        py = rr * sa_ + tt * ca_
                        tm = -px * sm + py * cm
                        lo = min(lo, tm)
                        hi = max(hi, tm)
                m1w = (m1 + pi) % (2.0 * pi) - pi
                means[p, keep, 0] = m0
                means[p, keep, 1] = m1w
                covs[p, keep, 0, 0] = c00
                covs[p, keep, 0, 1] = c01
                covs[p, keep, 1, 0] = c01
                covs[p, keep, 1, 1] = c11
                extents[p, keep, 0] = lo
                extents[p, keep, 1] = hi
                seen[p, keep] = seen[p, i] + seen[p, j]
                missed[p, keep] = min(missed[p, i], missed[p, j])
                li, lj = last_seen[p, i], last_seen[p, j]
                last_seen[p, keep] = lj if (li != li or lj > li) else li
                active[p, drop] = False
                touched[p, keep] = True
                out[p] += 1
                # the survivor's folded entry follows its new line
                f = m1w % pi
                if abs(f - m1w) > 0.5 * pi:
                    fr[kk], flo[kk], fhi[kk] = -m0, -hi, -lo
                else:
                    fr[kk], flo[kk], fhi[kk] = m0, lo, hi
                fa[kk] = f
                if drop == i:
                    break                             # i is gone: next i


_MERGE_JIT = None


def _merge_lines_kernel_jit():
    """``_merge_lines_kernel`` compiled (once per process; cached on disk by ``jit.njit``)."""
    global _MERGE_JIT
    if _MERGE_JIT is None:
        from stsoslam_offline.jit import njit
        _MERGE_JIT = njit(_merge_lines_kernel)
    return _MERGE_JIT


# ---------------------------------------------------------------------- new-landmark veto

def duplicate_of_confirmed(lm: LandmarkSet, pp: NDArray[np.intp], kinds: NDArray[np.int8],
                           world: F64, world_ends: F64, *, max_offset_m: float,
                           max_angle_rad: float, max_gap_m: float, min_seen: int,
                           candidates: NDArray[np.bool_] | None = None,
                           use_kernel: bool = True) -> NDArray[np.bool_]:
    """Which would-be new landmarks repeat a confirmed landmark of their particle geometrically.

    The association gate is statistical: on a revisit whose pose is a few decimetres (or a degree)
    off, a wall the particle has seen a hundred times has a tiny covariance, so its observation
    falls beyond ``gate_augment`` and would be mapped a second time beside the first. Here a line
    observation counts as the same wall as a confirmed line landmark (``seen >= min_seen``) when,
    on the same branch of the double cover, the directions differ by at most ``max_angle_rad``,
    the observed segment overlaps the landmark's extent within ``max_gap_m`` and both its ends lie
    within ``max_offset_m`` of the landmark line; a point observation when it lies within
    ``max_offset_m`` of a confirmed point. The caller then ignores the observation instead of
    creating a landmark (``filter.landmark_new_veto``): the old landmark is not updated from an
    observation the gate refused, and the map keeps one landmark per wall.

    Args:
        lm: the particles' landmarks (P, L).
        pp: (n,) particle of each would-be new landmark.
        kinds: (n,) its ``LandmarkKind``.
        world: (n, 2) its world mean (line (ρ, α) on any branch, or point (x, y)).
        world_ends: (n, 2, 2) the observed segment's ends in the world [m] (NaN for points).
        max_offset_m, max_angle_rad, max_gap_m, min_seen: the test above.
        candidates: (P, L) the landmarks that may be repeated (None: every active one).
        use_kernel: the compiled loop; False: the same loop in Python (the tests' reference).
    Returns:
        (n,) True where the observation repeats a confirmed landmark.
    """
    n = int(pp.shape[0])
    out = np.zeros(n, np.bool_)
    if n == 0:
        return out
    used = np.flatnonzero(lm.active.any(axis=0))
    if used.size == 0:
        return out
    C = int(used[-1]) + 1
    fn = _duplicate_kernel_jit() if use_kernel else _duplicate_kernel
    act = lm.active if candidates is None else np.ascontiguousarray(lm.active & candidates)
    fn(act, lm.kind, lm.means, lm.extents, lm.seen, np.ascontiguousarray(pp, np.int64),
       np.ascontiguousarray(kinds, np.int8), np.ascontiguousarray(world, np.float64),
       np.ascontiguousarray(world_ends, np.float64), int(C), float(max_offset_m),
       float(max_angle_rad), float(max_gap_m), int(min_seen), int(LandmarkKind.LINE), out)
    return out


def _duplicate_kernel(active, kind, means, extents, seen, pp, kinds, world, ends, C, max_off,
                      max_ang, max_gap, min_seen, line_kind, out):
    """The loop of ``duplicate_of_confirmed`` (writes ``out``)."""
    pi = np.pi
    for k in range(pp.shape[0]):
        p = pp[k]
        is_line = kinds[k] == line_kind
        aw = world[k, 1]
        for l in range(C):
            if not active[p, l] or kind[p, l] != kinds[k] or seen[p, l] < min_seen:
                continue
            if not is_line:
                dx = means[p, l, 0] - world[k, 0]
                dy = means[p, l, 1] - world[k, 1]
                if dx * dx + dy * dy <= max_off * max_off:
                    out[k] = True
                    break
                continue
            t0, t1 = extents[p, l, 0], extents[p, l, 1]
            if not (t0 <= t1):
                continue
            r, a = means[p, l, 0], means[p, l, 1]
            d = (aw - a + pi) % (2.0 * pi) - pi
            if abs(d) > 0.5 * pi:                     # the other branch: lines are undirected
                d = (d + 2.0 * pi) % (2.0 * pi) - pi
            if abs(d) > max_ang:
                continue
            ca, sa = np.cos(a), np.sin(a)
            ok = True
            lo, hi = np.inf, -np.inf
            for e in range(2):
                x, y = ends[k, e, 0], ends[k, e, 1]
                if abs(x * ca + y * sa - r) > max_off:
                    ok = False
                t = -x * sa + y * ca
                lo = min(lo, t)
                hi = max(hi, t)
            if ok and lo <= t1 + max_gap and hi >= t0 - max_gap:
                out[k] = True
                break


_DUP_JIT = None


def _duplicate_kernel_jit():
    """``_duplicate_kernel`` compiled (once per process; cached on disk by ``jit.njit``)."""
    global _DUP_JIT
    if _DUP_JIT is None:
        from stsoslam_offline.jit import njit
        _DUP_JIT = njit(_duplicate_kernel)
    return _DUP_JIT
