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

Codes in the (P, M) result: slot index ≥ 0, ``NEW`` (−1) or ``IGNORE`` (−2).
"""
from __future__ import annotations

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


def greedy_assign(d2: F64, gate_reject: float, gate_augment: float) -> NDArray[np.intp]:
    """Gated, mutually exclusive assignment per particle.

    Args:
        d2: (P, M, L) squared Mahalanobis distances, inf for impossible pairs.
        gate_reject: associate below this d².
        gate_augment: a new landmark when every d² of the observation is at or above this.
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


def associate_unknown(xbar: F64, U: F64, lm: LandmarkSet, obs: LandmarkObservations,
                      models: dict, innovation: InnovationFn, gate_reject: float,
                      gate_augment: float, num_candidates: int = 3, extent_gap: float = 1.0,
                      min_rho_sigmas: float = 3.0) -> tuple[NDArray[np.intp], F64]:
    """Maximum-likelihood association for all particles.

    Candidates per (particle, observation) are the ``num_candidates`` same-kind landmarks with the
    smallest R-normalised innovation at the mean pose (a cheap pre-selection over all L
    landmarks); only these get the extent check (lines) and the full Mahalanobis test with the
    filter's own innovation covariance. A collinear wall elsewhere may take a candidate place, so
    keep ``num_candidates`` ≥ 2 where lines repeat.

    Args:
        xbar: (P, 3) predicted pose means.
        U: (P, 3, 3) the filter's pose uncertainty representation (factor or covariance) —
            passed through to ``innovation`` untouched.
        lm: landmarks.
        obs: observations (M rows).
        models: {LandmarkKind: observation model}.
        innovation: the filter's predicted-observation function.
    Returns:
        assoc (P, M) and d2 (P, M, L) (inf where not a candidate or failing a check).
    """
    P, L = lm.active.shape
    M = obs.count
    d2 = np.full((P, M, L), np.inf)
    pidx = np.arange(P)[:, None, None]
    for kind in np.unique(obs.kind):
        model = models[LandmarkKind(int(kind))]
        J = np.flatnonzero(obs.kind == kind)
        cand = lm.active & (lm.kind == kind)                                   # (P, L)
        if not cand.any():
            continue
        z = obs.z[J]                                                           # (Mk, 2)
        R = obs.R[J]
        zh0 = model.h(xbar[:, None, :], lm.means)                              # (P, L, 2)
        nu0 = z[None, :, None, :] - zh0[:, None, :, :]                         # (P, Mk, L, 2)
        nu0[..., 1] = (nu0[..., 1] + np.pi) % _TWO_PI - np.pi
        w = 1.0 / np.stack((R[:, 0, 0], R[:, 1, 1]), axis=-1)[None, :, None, :]  # (1, Mk, 1, 2)
        score = np.einsum('pmlk,pmlk,xmyk->pml', nu0, nu0, w)
        score[~np.broadcast_to(cand[:, None, :], score.shape)] = np.inf
        K = min(num_candidates, L)
        if K < L:
            top = np.argpartition(score, K - 1, axis=-1)[..., :K]             # (P, Mk, K)
        else:
            top = np.broadcast_to(np.arange(L), score.shape[:-1] + (L,))
        finite = np.isfinite(np.take_along_axis(score, top, axis=-1))
        mu = lm.means[pidx, top]                                               # (P, Mk, K, 2)
        Sig = lm.covs[pidx, top]
        if model.kind == LandmarkKind.LINE:
            finite &= line_extent_ok_candidates(xbar, obs.endpoints[J], mu, lm.extents[pidx, top],
                                                extent_gap)
        # Harmless stand-ins where there is no candidate, so no NaN is formed.
        safe_mu = np.where(finite[..., None], mu, model.g(xbar[:, None, None, :],
                                                          z[None, :, None, :], normalise=False))
        zh, Pzx, Pzm = innovation(xbar[:, None, None, :], U[:, None, None, :, :], safe_mu,
                                  np.where(finite[..., None, None], Sig, np.eye(2)), model)
        S = Pzx + Pzm + R[None, :, None]
        nu = z[None, :, None, :] - zh
        nu[..., 1] = (nu[..., 1] + np.pi) % _TWO_PI - np.pi
        dd, _ = mahalanobis2(nu, S)
        if isinstance(model, LineModel):
            finite &= ~model.too_close(xbar[:, None, None, :], safe_mu, S[..., 0, 0], min_rho_sigmas)
        dd = np.where(finite, dd, np.inf)
        sub = np.full((P, J.size, L), np.inf)
        np.put_along_axis(sub, top, dd, axis=-1)
        d2[:, J, :] = sub
    return greedy_assign(d2, gate_reject, gate_augment), d2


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
