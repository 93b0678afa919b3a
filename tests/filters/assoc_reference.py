"""The association as it was before the speed work (commit 200c00d), kept as the reference the
fast ``association.associate_unknown`` must agree with (tests only)."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.filters.association import greedy_assign, line_extent_ok_candidates
from stsoslam_offline.filters.sigma_points import inv2
from stsoslam_offline.models.observation import LineModel
from stsoslam_offline.types import LandmarkKind

_TWO_PI = 2.0 * np.pi


# the dense greedy assignment is unchanged since 200c00d: the library's is the reference
greedy_assign_dense = greedy_assign


def mahalanobis2(nu: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(νᵀ S⁻¹ ν, det S) for (..., 2) innovations and (..., 2, 2) covariances (closed form)."""
    Sinv, det = inv2(S)
    d2 = np.einsum('...i,...ij,...j->...', nu, Sinv, nu)
    return d2, det


def associate_unknown_reference(xbar: np.ndarray, U: np.ndarray, lm: LandmarkSet, obs: LandmarkObservations,
                      models: dict, innovation: object, gate_reject: float,
                      gate_augment: float, num_candidates: int = 3, extent_gap: float = 1.0,
                      min_rho_sigmas: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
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
    return greedy_assign_dense(d2, gate_reject, gate_augment), d2
