"""Data association, per particle, vectorised over particles (issue 3; ALGORITHM §4 step 3).

- Known (simulation): an observation with id ≥ 0 belongs to the particle's slot holding that id;
  a new id creates a landmark; id < 0 is ignored.
- Unknown: per-particle maximum likelihood with Mahalanobis gates on d² = νᵀ S⁻¹ ν, where S is the
  full predicted innovation covariance (pose + landmark + sensor, computed by the filter's own
  moment method): associate when d² < ``gate_reject``, create a new landmark when the best d² of
  every landmark is ≥ ``gate_augment``, ignore in between. Mutual exclusion: one observation to one
  landmark per particle per scan, assigned greedily by increasing d².
  Only same-kind pairs associate. Lines must also overlap the landmark's known extent (within
  ``line_extent_gap_m``): (ρ, α) alone cannot separate collinear walls of different rooms or a
  tunnel rib seen 40 m further on. Lines passing within ``line_min_rho_sigmas`` std of the robot
  are not associated (h is discontinuous at ρ' = 0).

Drift-tolerant gate (issue 5, optional: ``drift_m_per_m`` / ``drift_rad_per_m``, default 0 = off).
A particle's pose is sampled at every update, so the S above holds only the pose uncertainty
since the last update. Relative to a landmark last associated d metres of travel ago the
particle's pose has drifted by an amount FastSLAM does not represent per particle; on a revisit
the old landmark then falls outside the gate and the particle maps the wall a second time, beside
the first (the doubled walls of the mine, ``benchmarks/floorplan/FINDINGS.md``). The gate (not
the update) adds an isotropic position drift σ_p = min(``drift_m_per_m``·d, ``drift_max_m``)
and a heading drift σ_θ = min(``drift_rad_per_m``·d, ``drift_max_rad``) to S (a drift beyond
the caps is the loop closer's to find): lines var ρ' += σ_p², var α' += σ_θ² (ρ' is the distance
along the line's unit normal, α' = α − θ); points var r += σ_p², var b += σ_θ² + σ_p²/r²; the
line extent check allows 2σ_p more gap; and a line is only matched from the side it was first
seen from (a line landmark stays on the branch of its first sighting, where ρ' > 0: seen from the
other side it is the far face of a thin wall, 15 cm off in the office, which the wider gate would
otherwise take for the near one). Travel, not time: a parked robot does not drift, and the
robots differ in speed (Intel ≈ 0.2 m/s, the simulated mine 1 m/s). This module keeps the
particle's odometer (``LandmarkSet.odometer``: the distance between the predicted positions of
successive association calls, summed) and ``LandmarkSet.last_seen`` (the odometer at each
slot's last association; a slot first met active — created by the previous step — is stamped
then; an inactive slot is cleared).

Codes in the (P, M) result: slot index ≥ 0, ``NEW`` (−1) or ``IGNORE`` (−2).

``filter.kernels = 'numba'`` (``associate_unknown(..., kernels='numba')``) evaluates the same
association with the compiled loops of ``association_kernels.py`` around the same call of the
filter's ``innovation`` hook; this numpy code is the reference they are tested against
(identical codes and d², tests/filters/test_association_kernels.py).
"""
from __future__ import annotations

import threading
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.filters.sigma_points import inv2
from stsoslam_offline.geometry import transform_points
from stsoslam_offline.models.observation import LineModel, line_coordinate
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, LandmarkSet

F64 = NDArray[np.float64]
NEW = -1
IGNORE = -2
_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 1.0 / _TWO_PI

# innovation(xbar (..., 3), U (..., 3, 3), mu (..., 2), Sigma (..., 2, 2), model)
#   -> (z_hat (..., 2), Pzz_x (..., 2, 2), Pzz_m (..., 2, 2))
InnovationFn = Callable[..., tuple[F64, F64, F64]]


def known_slots(lm: LandmarkSet, obs: LandmarkObservations) -> NDArray[np.intp]:
    """(P, M) slot of each observation's known id per particle, ``NEW`` if absent, ``IGNORE`` if id < 0."""
    ids = obs.ids
    match = (lm.ids[:, :, None] == ids[None, None, :]) & lm.active[:, :, None] \
        & (lm.kind[:, :, None] == obs.kind[None, None, :])           # (P, L, M)
    has = match.any(axis=1)
    slot = match.argmax(axis=1)
    out = np.where(has, slot, NEW)
    out[:, ids < 0] = IGNORE
    return out.astype(np.intp)


def _ambiguous(d2: F64, gate_reject: float, margin: float) -> NDArray[np.bool_]:
    """(P, M) observations whose best and runner-up candidates are both inside ``gate_reject``
    and less than ``margin`` apart in d² (``d2`` (P, M, K); ``margin`` ≤ 0: never)."""
    if margin <= 0 or d2.shape[-1] < 2:
        return np.zeros(d2.shape[:2], bool)
    two = np.partition(d2, 1, axis=-1)[..., :2]
    # both inside the gate (so both finite): the difference is defined
    return (two[..., 1] < gate_reject) & (two[..., 1] < two[..., 0] + margin)


def greedy_assign(d2: F64, gate_reject: float, gate_augment: float,
                  ambiguity_margin: float = 0.0) -> NDArray[np.intp]:
    """Gated, mutually exclusive assignment per particle.

    Args:
        d2: (P, M, L) squared Mahalanobis distances, inf for impossible pairs.
        gate_reject: associate below this d².
        gate_augment: a new landmark when every d² of the observation is at or above this.
        ambiguity_margin: an observation whose two nearest landmarks are both below
            ``gate_reject`` and closer than this in d² is ignored (issue 5: look-alike ribs and
            pieces of one jagged rib; 0: off).
    Returns:
        (P, M) slot, ``NEW`` or ``IGNORE``.
    """
    P, M, L = d2.shape
    assoc = np.full((P, M), IGNORE, np.intp)
    best = d2.min(axis=-1) if L else np.full((P, M), np.inf)
    assoc[best >= gate_augment] = NEW
    if L == 0 or M == 0:
        return assoc
    D = np.where(d2 < gate_reject, d2, np.inf)
    amb = _ambiguous(d2, gate_reject, ambiguity_margin)
    if amb.any():
        D[amb] = np.inf
    flat = D.reshape(P, M * L)
    ar = np.arange(P)
    # Greedy by distance: at most min(M, L) rounds, each assigning one pair in every particle.
    for _ in range(min(M, L)):
        k = flat.argmin(axis=1)
        ok = np.isfinite(flat[ar, k])
        if not ok.any():
            break
        p = ar[ok]
        j, l = np.divmod(k[ok], L)
        assoc[p, j] = l
        D[p, j, :] = np.inf
        D[p, :, l] = np.inf
    return assoc


def line_extent_ok(poses: F64, endpoints: F64, lm_means: F64, lm_extents: F64, gap: float
                   ) -> NDArray[np.bool_]:
    """Does each observed segment overlap (within ``gap``) each landmark line's known extent?

    Args:
        poses: (P, 3) particle poses.
        endpoints: (M, 2, 2) observed segment ends in the robot frame [m] (NaN: unknown, passes).
        lm_means: (P, L, 2) world lines (ρ, α).
        lm_extents: (P, L, 2) [t_min, t_max] along (−sin α, cos α) (NaN: unknown, passes).
        gap: allowed gap between the projected segment and the extent [m].
    Returns:
        (P, M, L) bool.
    """
    world = transform_points(poses[:, None, :], endpoints.reshape(1, -1, 2)
                             ).reshape(poses.shape[0], -1, 1, 2, 2)          # (P, M, 1, 2, 2)
    t = line_coordinate(lm_means[:, None, :, None, :], world)                  # (P, M, L, 2)
    lo = t.min(axis=-1)
    hi = t.max(axis=-1)
    tmin = lm_extents[:, None, :, 0]
    tmax = lm_extents[:, None, :, 1]
    with np.errstate(invalid='ignore'):
        ok = (hi >= tmin - gap) & (lo <= tmax + gap)
    unknown = np.isnan(lo) | np.isnan(tmin) | np.isnan(tmax)
    return ok | unknown


def mahalanobis2(nu: F64, S: F64) -> tuple[F64, F64]:
    """(νᵀ S⁻¹ ν, det S) for (..., 2) innovations and (..., 2, 2) covariances (closed form)."""
    Sinv, det = inv2(S)
    d2 = np.einsum('...i,...ij,...j->...', nu, Sinv, nu)
    return d2, det


def greedy_assign_candidates(slots: NDArray[np.intp], d2: F64, gate_reject: float,
                             gate_augment: float, rounds: int | None = None,
                             ambiguity_margin: float = 0.0) -> NDArray[np.intp]:
    """``greedy_assign`` on per-observation candidate lists instead of the dense (P, M, L) table.

    Identical result to ``greedy_assign`` on the dense table holding ``d2`` at ``slots`` and inf
    elsewhere, provided each row's candidates are sorted by slot (then the first minimum in
    (observation, candidate) order is the first in (observation, slot) order, the dense tie-break).

    Args:
        slots: (P, M, K) candidate landmark slots, ascending within a row; −1 pads (d2 = inf there).
        d2: (P, M, K) squared Mahalanobis distances of the candidates (inf: impossible).
        gate_reject, gate_augment: as ``greedy_assign``.
        rounds: at most this many greedy rounds (default min(M, K·M), the dense loop's bound
            min(M, L) is never smaller than the number of assignable pairs).
        ambiguity_margin: as ``greedy_assign`` (over the candidates).
    Returns:
        (P, M) slot, ``NEW`` or ``IGNORE``.
    """
    P, M, K = d2.shape
    assoc = np.full((P, M), IGNORE, np.intp)
    best = d2.min(axis=-1) if K else np.full((P, M), np.inf)
    assoc[best >= gate_augment] = NEW
    if K == 0 or M == 0:
        return assoc
    ok_pair = d2 < gate_reject
    amb = _ambiguous(d2, gate_reject, ambiguity_margin)
    if amb.any():
        ok_pair &= ~amb[..., None]
    if not ok_pair.any():
        return assoc
    D = np.where(ok_pair, d2, np.inf)
    flat = D.reshape(P, M * K)
    n_rounds = M if rounds is None else rounds
    # only particles with a pair inside the gate take part; each round assigns one pair in each
    live = np.flatnonzero(ok_pair.reshape(P, -1).any(axis=1))
    for _ in range(n_rounds):
        sub = flat[live]
        k = sub.argmin(axis=1)
        ok = np.isfinite(sub[np.arange(live.size), k])
        if not ok.any():
            break
        p = live[ok]
        j, c = np.divmod(k[ok], K)
        l = slots[p, j, c]
        assoc[p, j] = l
        D[p, j, :] = np.inf
        D[p] = np.where(slots[p] == l[:, None, None], np.inf, D[p])
        live = p
    return assoc


_SCRATCH = threading.local()


def _scratch(shape: tuple[int, ...]) -> tuple[F64, F64, F64]:
    """Three float work arrays of ``shape``, reused between calls (per thread)."""
    n = int(np.prod(shape))
    buf = getattr(_SCRATCH, 'buf', None)
    if buf is None or buf.shape[1] < n:
        buf = np.empty((3, max(n, 2 * (0 if buf is None else buf.shape[1]))))
        _SCRATCH.buf = buf
    return tuple(buf[i, :n].reshape(shape) for i in range(3))


def _k_smallest(score: F64, K: int) -> NDArray[np.intp]:
    """(..., K) indices of the K smallest entries along the last axis and their values (any
    order; inf entries may fill rows with fewer than K finite values, possibly repeated); values
    None when K covers the whole row (then the indices are simply 0..C−1).

    For the few candidates the association keeps, K rounds of argmin are several times cheaper
    than ``argpartition`` over the whole row. ``score`` is modified (the picks set to inf).
    """
    C = score.shape[-1]
    if K >= C:
        return np.broadcast_to(np.arange(C), score.shape[:-1] + (C,)).copy(), None
    flat = score.reshape(-1, C)
    rows = np.arange(flat.shape[0])
    picks = np.empty((flat.shape[0], K), np.intp)
    vals = np.empty((flat.shape[0], K))
    for k in range(K):
        i = flat.argmin(axis=1)
        picks[:, k] = i
        vals[:, k] = flat[rows, i]
        flat[rows, i] = np.inf
    return picks.reshape(score.shape[:-1] + (K,)), vals.reshape(score.shape[:-1] + (K,))


def associate_unknown(xbar: F64, U: F64, lm: LandmarkSet, obs: LandmarkObservations,
                      models: dict, innovation: InnovationFn, gate_reject: float,
                      gate_augment: float, num_candidates: int = 3, extent_gap: float = 1.0,
                      min_rho_sigmas: float = 3.0, return_d2: bool = True,
                      line_trig: Callable[[], tuple[F64, F64]] | None = None,
                      ambiguity_margin: float = 0.0, drift_m_per_m: float = 0.0,
                      drift_rad_per_m: float = 0.0, drift_max_m: float = np.inf,
                      drift_max_rad: float = np.inf, kernels: str = 'numpy'
                      ) -> tuple[NDArray[np.intp], F64 | None]:
    """Maximum-likelihood association for all particles.

    Candidates per (particle, observation) are the ``num_candidates`` same-kind landmarks with the
    smallest R-normalised innovation at the mean pose (a cheap pre-selection over all L
    landmarks); only these get the extent check (lines) and the full Mahalanobis test with the
    filter's own innovation covariance. A collinear wall elsewhere may take a candidate place, so
    keep ``num_candidates`` ≥ 2 where lines repeat.

    Cost: the pre-selection runs over the landmark slots some particle holds of the kind (not the
    whole capacity); the filter's innovation is evaluated only for candidates that pass the
    cheap checks; the greedy assignment works on the (P, M, K) candidate lists.

    Args:
        xbar: (P, 3) predicted pose means.
        U: (P, 3, 3) the filter's pose uncertainty representation (factor or covariance) —
            passed through to ``innovation`` untouched.
        lm: landmarks.
        obs: observations (M rows).
        models: {LandmarkKind: observation model}.
        innovation: the filter's predicted-observation function.
        return_d2: also build the dense (P, M, L) table (tests, diagnostics); the filter
            passes False.
        line_trig: returns (cos α, sin α) (P, L) of ``lm.means[..., 1]`` (the filter's
            ``TrigCache``), so line predictions need no trigonometry of unchanged landmarks.
        ambiguity_margin: ignore an observation whose best and runner-up candidates are both
            inside ``gate_reject`` and less than this apart in d² (``greedy_assign``; 0: off).
        drift_m_per_m, drift_rad_per_m: drift-tolerant gate: position [m] and heading [rad]
            drift std per metre travelled since the landmark's last association (module
            docstring; 0: off). When either is > 0 and ``lm`` keeps ``last_seen`` and
            ``odometer``, both are updated in place (the filter passes its private copy).
        drift_max_m, drift_max_rad: caps on the drift std σ_p, σ_θ of the gate.
        kernels: ``filter.kernels``: 'numpy' (this code, the reference) or 'numba'
            (``_associate_unknown_numba``: the compiled kernels of ``association_kernels.py``,
            the same results).
    Returns:
        assoc (P, M) and d2 (P, M, L) (inf where not a candidate or failing a check), or None
        for d2 when ``return_d2`` is False.
    """
    if kernels == 'numba':
        return _associate_unknown_numba(xbar, U, lm, obs, models, innovation, gate_reject,
                                        gate_augment, num_candidates, extent_gap, min_rho_sigmas,
                                        return_d2, line_trig, ambiguity_margin, drift_m_per_m,
                                        drift_rad_per_m, drift_max_m, drift_max_rad)
    P, L = lm.active.shape
    M = obs.count
    Kmax = min(int(num_candidates), L)
    drift = ((drift_m_per_m > 0 or drift_rad_per_m > 0) and lm.last_seen is not None
             and lm.odometer is not None)
    if drift:
        now, last = _drift_start(xbar, lm)
    slots = np.full((P, M, Kmax), -1, np.intp)
    d2c = np.full((P, M, Kmax), np.inf)
    kinds = obs.kind
    for kind in np.unique(kinds):
        model = models[LandmarkKind(int(kind))]
        J = np.flatnonzero(kinds == kind)
        cand = lm.active & (lm.kind == kind)                                   # (P, L)
        cols = np.flatnonzero(cand.any(axis=0))
        if cols.size == 0:
            continue
        z = obs.z[J]                                                           # (Mk, 2)
        R = obs.R[J]
        full = cols.size == L
        means_c = lm.means if full else lm.means[:, cols]                      # (P, C, 2)
        cand_c = cand if full else cand[:, cols]
        if line_trig is not None and isinstance(model, LineModel):
            ca, sa = line_trig()
            trig = (ca, sa) if full else (ca[:, cols], sa[:, cols])
            zh0 = model.h(xbar[:, None, :], means_c, trig)                     # (P, C, 2)
        else:
            zh0 = model.h(xbar[:, None, :], means_c)
        # R-normalised squared innovation at the mean pose, (P, Mk, C); the bearing difference
        # wrapped by rounding (cheaper than the remainder; the score only ranks candidates).
        # In reused scratch buffers: fresh (P, Mk, C) arrays cost page faults every step.
        shape = (P, J.size, cols.size)
        B0, B1, B2 = _scratch(shape)
        np.subtract(z[None, :, None, 0], np.ascontiguousarray(zh0[..., 0])[:, None, :], out=B0)
        np.multiply(B0, B0, out=B0)
        np.multiply(B0, (1.0 / R[:, 0, 0])[None, :, None], out=B0)
        np.subtract(z[None, :, None, 1], np.ascontiguousarray(zh0[..., 1])[:, None, :], out=B1)
        np.multiply(B1, _INV_TWO_PI, out=B2)
        np.rint(B2, out=B2)
        np.multiply(B2, _TWO_PI, out=B2)
        np.subtract(B1, B2, out=B1)
        np.multiply(B1, B1, out=B1)
        np.multiply(B1, (1.0 / R[:, 1, 1])[None, :, None], out=B1)
        score = np.add(B0, B1, out=B0)
        if not cand_c.all():
            np.add(score, np.where(cand_c, 0.0, np.inf)[:, None, :], out=score)  # not a candidate
        C = cols.size
        K = min(Kmax, C)
        top, vals = _k_smallest(score, K)                                      # (P, Mk, K)
        finite = np.isfinite(np.take_along_axis(score, top, axis=-1) if vals is None else vals)
        # slots, −1 where no candidate; ascending within each row: the dense table's tie-break
        # in greedy_assign
        top = np.where(finite, cols[top], -1)
        top.sort(axis=-1)
        finite = top >= 0
        pp, jj, kk = np.nonzero(finite)
        sig_p2 = sig_t2 = None
        if drift and pp.size:
            travel = np.maximum(now[pp] - last[pp, top[pp, jj, kk]], 0.0)        # (n,) [m]
            sig_p2 = np.minimum(drift_m_per_m * travel, drift_max_m) ** 2
            sig_t2 = np.minimum(drift_rad_per_m * travel, drift_max_rad) ** 2
        if pp.size and model.kind == LandmarkKind.LINE:
            sl = top[pp, jj, kk]
            gap = extent_gap if sig_p2 is None else extent_gap + 2.0 * np.sqrt(sig_p2)
            ok = _extent_ok_pairs(xbar[pp], obs.endpoints[J][jj], lm.means[pp, sl],
                                  lm.extents[pp, sl], gap)
            pp, jj, kk = pp[ok], jj[ok], kk[ok]
            if sig_p2 is not None:
                sig_p2, sig_t2 = sig_p2[ok], sig_t2[ok]
        ks = np.arange(K)
        slots[:, J[:, None], ks[None, :]] = top
        if pp.size == 0:
            continue
        sl = top[pp, jj, kk]
        mu = lm.means[pp, sl]                                                  # (n, 2)
        zh, Pzx, Pzm = innovation(xbar[pp], U[pp], mu, lm.covs[pp, sl], model)
        Rn = R[jj]
        zn = z[jj]
        S00 = Pzx[:, 0, 0] + Pzm[:, 0, 0] + Rn[:, 0, 0]
        S01 = Pzx[:, 0, 1] + Pzm[:, 0, 1] + Rn[:, 0, 1]
        S10 = Pzx[:, 1, 0] + Pzm[:, 1, 0] + Rn[:, 1, 0]
        S11 = Pzx[:, 1, 1] + Pzm[:, 1, 1] + Rn[:, 1, 1]
        if sig_p2 is not None:
            # the gate only: S of the update itself is unchanged
            too_close_S00 = S00
            S00 = S00 + sig_p2
            if isinstance(model, LineModel):
                S11 = S11 + sig_t2
            else:
                S11 = S11 + sig_t2 + sig_p2 / np.maximum(zh[:, 0], 0.5) ** 2
        else:
            too_close_S00 = S00
        n0 = zn[:, 0] - zh[:, 0]
        n1 = (zn[:, 1] - zh[:, 1] + np.pi) % _TWO_PI - np.pi
        det = S00 * S11 - S01 * S10
        dd = (S11 * n0 * n0 - (S01 + S10) * n0 * n1 + S00 * n1 * n1) / det
        if isinstance(model, LineModel):
            dd = np.where(model.too_close(xbar[pp], mu, too_close_S00, min_rho_sigmas), np.inf, dd)
            if sig_p2 is not None:
                # the face seen from the other side is another face (a thin wall's far side):
                # lines are kept on the branch they were first seen from (ρ' > 0 there)
                dd = np.where(model.signed_rho(xbar[pp], mu) > 0, dd, np.inf)
        d2c[pp, J[jj], kk] = dd
    assoc = greedy_assign_candidates(slots, d2c, gate_reject, gate_augment, rounds=min(M, L),
                                     ambiguity_margin=ambiguity_margin)
    if drift:
        pa, ja = np.nonzero(assoc >= 0)
        last[pa, assoc[pa, ja]] = now[pa]
    if not return_d2:
        return assoc, None
    return assoc, _dense_d2(slots, d2c, L)


def _dense_d2(slots: NDArray[np.intp], d2c: F64, L: int) -> F64:
    """(P, M, L) table holding the candidates' d² ``d2c`` (P, M, K) at ``slots``, inf elsewhere."""
    P, M, _ = slots.shape
    d2 = np.full((P, M, L), np.inf)
    pp, jj, kk = np.nonzero(slots >= 0)
    d2[pp, jj, slots[pp, jj, kk]] = d2c[pp, jj, kk]
    return d2


def _drift_start(xbar: F64, lm: LandmarkSet) -> tuple[F64, F64]:
    """Advance each particle's odometer to ``xbar`` and stamp the slots first met active
    (module docstring); returns (now (P,), last_seen (P, L)), views into ``lm``."""
    odo = lm.odometer
    step = np.hypot(xbar[:, 0] - odo[:, 1], xbar[:, 1] - odo[:, 2])
    odo[:, 0] = np.where(np.isnan(odo[:, 0]), 0.0, odo[:, 0] + np.nan_to_num(step))
    odo[:, 1:] = xbar[:, :2]
    now = odo[:, 0]                                        # (P,) [m]
    last = lm.last_seen
    last[~lm.active] = np.nan
    fresh = lm.active & np.isnan(last)                     # created since the last association
    last[fresh] = np.broadcast_to(now[:, None], last.shape)[fresh]
    return now, last


_EMPTY_F = np.zeros(0)
_EMPTY_PL = np.zeros((0, 0))


def _associate_unknown_numba(xbar: F64, U: F64, lm: LandmarkSet, obs: LandmarkObservations,
                             models: dict, innovation: InnovationFn, gate_reject: float,
                             gate_augment: float, num_candidates: int, extent_gap: float,
                             min_rho_sigmas: float, return_d2: bool,
                             line_trig: Callable[[], tuple[F64, F64]] | None,
                             ambiguity_margin: float, drift_m_per_m: float, drift_rad_per_m: float,
                             drift_max_m: float, drift_max_rad: float
                             ) -> tuple[NDArray[np.intp], F64 | None]:
    """``associate_unknown`` by the compiled kernels (``association_kernels.py``): the
    pre-selection, extent / drift checks, d² with the too-close and branch checks and the greedy
    assignment are loops over particles; the filter's ``innovation`` is called once per kind on
    the flattened candidate pairs, as in the numpy code (the same pairs in the same order)."""
    from stsoslam_offline.filters import association_kernels as ak
    P, L = lm.active.shape
    M = obs.count
    Kmax = min(int(num_candidates), L)
    drift = ((drift_m_per_m > 0 or drift_rad_per_m > 0) and lm.last_seen is not None
             and lm.odometer is not None)
    now, last = _drift_start(xbar, lm) if drift else (_EMPTY_F, _EMPTY_PL)
    slots = np.full((P, M, Kmax), -1, np.int64)
    d2c = np.full((P, M, Kmax), np.inf)
    if M == 0 or Kmax == 0:
        return greedy_assign_candidates(slots.astype(np.intp), d2c, gate_reject, gate_augment,
                                        rounds=min(M, L)), (np.full((P, M, L), np.inf)
                                                            if return_d2 else None)
    # contiguous float64 / int64 / bool arguments: one compiled signature per kernel
    c64 = np.ascontiguousarray
    x = c64(xbar, dtype=np.float64)
    cth = np.cos(x[:, 2])
    sth = np.sin(x[:, 2])
    means = c64(lm.means, dtype=np.float64)
    active = c64(lm.active, dtype=np.bool_)
    lkind = c64(lm.kind, dtype=np.int8)
    extents = c64(lm.extents, dtype=np.float64)
    z = c64(obs.z, dtype=np.float64)
    R = c64(obs.R, dtype=np.float64)
    invR0 = 1.0 / R[:, 0, 0]
    invR1 = 1.0 / R[:, 1, 1]
    endpoints = c64(obs.endpoints, dtype=np.float64)
    now_c = c64(now, dtype=np.float64)
    for kind, J in _groups(obs.kind):
        model = models[LandmarkKind(kind)]
        is_line = isinstance(model, LineModel)
        if is_line:
            ca, sa = line_trig() if line_trig is not None else (np.cos(means[..., 1]),
                                                                np.sin(means[..., 1]))
            ca, sa = c64(ca, dtype=np.float64), c64(sa, dtype=np.float64)
        else:
            ca = sa = _EMPTY_PL
        n, pp, jj, kk, sl, sp2, st2 = ak.preselect(
            x, cth, sth, means, active, lkind, ca, sa, int(kind), bool(is_line), J, z, invR0,
            invR1, Kmax, extents, endpoints, float(extent_gap), bool(drift), now_c, last,
            float(drift_m_per_m), float(drift_rad_per_m), float(drift_max_m), float(drift_max_rad),
            slots)
        if n == 0:
            continue
        pp, jj, kk, sl = pp[:n], jj[:n], kk[:n], sl[:n]
        mu = means[pp, sl]                                                     # (n, 2)
        zh, Pzx, Pzm = innovation(x[pp], U[pp], mu, lm.covs[pp, sl], model)
        ak.pair_d2(n, pp, jj, kk, J, sl, c64(zh, dtype=np.float64), c64(Pzx, dtype=np.float64),
                   c64(Pzm, dtype=np.float64), z, R, x, means, ca, sa, bool(is_line), bool(drift),
                   sp2, st2, float(min_rho_sigmas), d2c)
    assoc = ak.greedy(slots, d2c, float(gate_reject), float(gate_augment), min(M, L),
                      float(ambiguity_margin)).astype(np.intp)
    if drift:
        pa, ja = np.nonzero(assoc >= 0)
        last[pa, assoc[pa, ja]] = now[pa]
    if not return_d2:
        return assoc, None
    return assoc, _dense_d2(slots, d2c, L)


def _groups(kind: NDArray[np.int8]) -> list[tuple[int, NDArray[np.int64]]]:
    """[(kind, int64 indices of the observations of that kind)] in increasing kind."""
    k0 = int(kind[0])
    if not (kind != k0).any():
        return [(k0, np.arange(kind.shape[0], dtype=np.int64))]
    return [(int(k), np.flatnonzero(kind == k).astype(np.int64)) for k in np.unique(kind)]


def _extent_ok_pairs(poses: F64, endpoints: F64, means: F64, extents: F64, gap: float
                     ) -> NDArray[np.bool_]:
    """``line_extent_ok`` for (n,) paired poses (n, 3), segments (n, 2, 2), lines and extents (n, 2)."""
    world = transform_points(poses, endpoints)                                # (n, 2, 2)
    t = line_coordinate(means[:, None, :], world)                              # (n, 2)
    lo = np.minimum(t[:, 0], t[:, 1])
    hi = np.maximum(t[:, 0], t[:, 1])
    tmin = extents[:, 0]
    tmax = extents[:, 1]
    with np.errstate(invalid='ignore'):
        ok = (hi >= tmin - gap) & (lo <= tmax + gap)
    return ok | np.isnan(lo) | np.isnan(tmin) | np.isnan(tmax)


def line_extent_ok_candidates(poses: F64, endpoints: F64, cand_means: F64, cand_extents: F64,
                              gap: float) -> NDArray[np.bool_]:
    """``line_extent_ok`` for per-observation candidate lines.

    Args:
        poses: (P, 3); endpoints: (M, 2, 2) robot frame; cand_means, cand_extents: (P, M, K, 2).
    Returns:
        (P, M, K) bool (NaN endpoints or extents pass).
    """
    world = transform_points(poses[:, None, :], endpoints.reshape(1, -1, 2)
                             ).reshape(poses.shape[0], -1, 1, 2, 2)          # (P, M, 1, 2, 2)
    t = line_coordinate(cand_means[..., None, :], world)                       # (P, M, K, 2)
    lo = t.min(axis=-1)
    hi = t.max(axis=-1)
    tmin = cand_extents[..., 0]
    tmax = cand_extents[..., 1]
    with np.errstate(invalid='ignore'):
        ok = (hi >= tmin - gap) & (lo <= tmax + gap)
    return ok | np.isnan(lo) | np.isnan(tmin) | np.isnan(tmax)
