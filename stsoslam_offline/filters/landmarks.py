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
    not the whole one). The survivor is the slot seen more often (the older map, which the loop
    closer registers to); the pair is fused by covariance intersection with the weight
    ω = seen_k / (seen_k + seen_r) of the survivor: Σ⁻¹ = ω Σ_k⁻¹ + (1 − ω) Σ_r⁻¹ and
    μ = Σ (ω Σ_k⁻¹ μ_k + (1 − ω) Σ_r⁻¹ μ_r) — consistent whatever the two estimates' correlation
    (both came from one particle's path), and SPD as a convex combination of SPD information
    matrices. The survivor's extent becomes the union of both segments projected on the fused
    line, ``seen`` the sum, ``missed`` the smaller count, ``last_seen`` the later odometer; the
    other slot is freed (``active`` False). Pairs are taken greedily in slot order, so chains
    of duplicates collapse into one within a call.

    Args:
        lm: the set to change (a ``mutable_copy``); (P, L) arrays.
        poses: (P, 3) particle poses [m, m, rad].
        reach_m: compare lines passing within this of the pose [m].
        max_offset_m: perpendicular distance between the two lines over their common stretch [m].
        max_angle_rad: direction difference [rad].
        max_gap_m: gap between the extents along the line [m] (negative: they must overlap
            by that much).
        min_seen: both landmarks must have been associated at least this often.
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
    fn = _merge_lines_kernel_jit() if use_kernel else _merge_lines_kernel
    fn(lm.active, lm.kind, lm.means, lm.covs, lm.seen, lm.missed, lm.extents, last_seen,
       np.ascontiguousarray(poses, dtype=np.float64), int(C), float(reach_m),
       float(max_offset_m), float(max_angle_rad), float(max_gap_m), int(min_seen),
       int(LandmarkKind.LINE), out)
    return out


def _merge_lines_kernel(active, kind, means, covs, seen, missed, extents, last_seen, poses,
                        C, reach, max_off, max_ang, max_gap, min_seen, line_kind, out):
    """The loop of ``merge_duplicate_lines`` over particles and candidate pairs (in place)."""
    P = active.shape[0]
    pi = np.pi
    cand = np.empty(C, np.int64)
    for p in range(P):
        x, y = poses[p, 0], poses[p, 1]
        n = 0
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
                n += 1
        for ii in range(n):
            i = cand[ii]
            if not active[p, i]:
                continue
            for jj in range(ii + 1, n):
                j = cand[jj]
                if not active[p, j]:
                    continue
                ri, ai = means[p, i, 0], means[p, i, 1]
                rj, aj = means[p, j, 0], means[p, j, 1]
                lo_j, hi_j = extents[p, j, 0], extents[p, j, 1]
                sgn = 1.0
                dd = (aj - ai + pi) % (2.0 * pi) - pi
                if abs(dd) > 0.5 * pi:                # j on the other branch: flip it onto i's
                    sgn = -1.0
                    rj = -rj
                    aj = (aj + 2.0 * pi) % (2.0 * pi) - pi
                    lo_j, hi_j = -hi_j, -lo_j
                    dd = (aj - ai + pi) % (2.0 * pi) - pi
                if abs(dd) > max_ang:
                    continue
                lo_i, hi_i = extents[p, i, 0], extents[p, i, 1]
                # j's extent is along j's direction; at |dd| <= max_ang it is i's up to cos(dd)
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
                # survivor k (more sightings; i on a tie), removed r; both on i's branch
                mk0, mk1 = ri, ai
                mr0, mr1 = rj, aj
                ck00, ck01, ck11 = covs[p, i, 0, 0], covs[p, i, 0, 1], covs[p, i, 1, 1]
                cr00, cr01, cr11 = covs[p, j, 0, 0], sgn * covs[p, j, 0, 1], covs[p, j, 1, 1]
                sk, sr = seen[p, i], seen[p, j]
                keep, drop = i, j
                if sr > sk:
                    mk0, mk1, mr0, mr1 = mr0, mr1, mk0, mk1
                    ck00, ck01, ck11, cr00, cr01, cr11 = cr00, cr01, cr11, ck00, ck01, ck11
                    sk, sr = sr, sk
                    keep, drop = j, i
                w = sk / (sk + sr)
                # information matrices (2x2 inverses) and their convex combination
                dk = ck00 * ck11 - ck01 * ck01
                dr = cr00 * cr11 - cr01 * cr01
                if not (dk > 0.0 and dr > 0.0 and ck00 > 0.0 and cr00 > 0.0):
                    continue                          # not SPD: leave the pair alone
                ik00, ik01, ik11 = ck11 / dk, -ck01 / dk, ck00 / dk
                ir00, ir01, ir11 = cr11 / dr, -cr01 / dr, cr00 / dr
                mr1 = mk1 + (mr1 - mk1 + pi) % (2.0 * pi) - pi     # α of r next to α of k
                f00 = w * ik00 + (1.0 - w) * ir00
                f01 = w * ik01 + (1.0 - w) * ir01
                f11 = w * ik11 + (1.0 - w) * ir11
                b0 = w * (ik00 * mk0 + ik01 * mk1) + (1.0 - w) * (ir00 * mr0 + ir01 * mr1)
                b1 = w * (ik01 * mk0 + ik11 * mk1) + (1.0 - w) * (ir01 * mr0 + ir11 * mr1)
                df = f00 * f11 - f01 * f01
                c00, c01, c11 = f11 / df, -f01 / df, f00 / df
                m0 = c00 * b0 + c01 * b1
                m1 = c01 * b0 + c11 * b1
                m1 = (m1 + pi) % (2.0 * pi) - pi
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
                means[p, keep, 0] = m0
                means[p, keep, 1] = m1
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
                out[p] += 1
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
