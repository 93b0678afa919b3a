"""STSOSLAM: strong tracking, second-order central difference (square-root DD2) FastSLAM.

Dai, Li, Wang, Liang, "A novel STSOSLAM algorithm based on strong tracking second order central
difference Kalman filter", Robotics and Autonomous Systems 116 (2019) 114–125; DD2 after Nørgaard,
Poulsen & Ravn (2000), Automatica 36(11) 1627–1638; the strong tracking filter after Zhou & Frank.

Implements (paper numbering, clean forms in ALGORITHM §2–§4):
- eqs. 11–12: augmented state [x; v], S = blkdiag(S_k, chol Q) (S_k = 0 after sampling);
- eqs. 13–17: Stirling points (h = √3) and DD2 weights;
- eqs. 14–16: prediction, S_t|t−1 = triag([Y₁, Y₂]);
- eqs. 6–10, 22: strong tracking fading factor λ = clip(tr N / tr M, 1, λ_max) with
  N = V − β(R + P_zzᵐ) − δ, M = P_zzˣ, V carried per particle (per-observation scalar, eq. 10 with
  forgetting ρ), applied once per step as S_t|t−1 ← √λ S_t|t−1 before the proposal update.
  δ (``FilterConfig.stf_alpha``, default 0.01; None = the literal eq. 7) is the excess of V over
  its expectation that a matched filter reaches with probability α (:meth:`STSOSLAM._fading`):
  without it the clip of a pure-noise ratio gives λ ≈ 5 on the webmap with matched noise;
- eqs. 18–21, 23–29: proposal update with the pose ⊕ landmark set (N = 5, 11 points), P_xz from
  the pose rows of the factor (eq. 21 with Sᵢ), square-root gain and factor update;
- eq. 36: importance weight N(ν; 0, S) before each update, S the faded innovation covariance;
- ``filter.proposal_fold = 'stacked'``: eqs. 18–29 and 36 for all of the step's observations at
  once — the joint set [pose; m₁; …; m_K] about the (faded) prior, whose DD moments are the
  per-landmark N = 5 sets' (the weights of eq. 17 do not depend on N), one square-root update
  (``sigma_points.stacked_solve``) and one stacked weight; the fading (eqs. 6–10) reads the same
  stacked moments at the un-faded prior;
- eqs. 30–35: landmark update with the sampled pose (N = 2, 5 points), square-root form;
  new landmarks μ = g(x, z), Σ the DD2 covariance of g(x, z + v).
``filter.kernels = 'numba'``: the fading sums (eqs. 6–10, the δ statistics) come from one compiled
pass over the confirmed pairs (``dd_kernels.fading_sums``; not with ``stf_whiten`` or the stacked
fold's precomputed terms, which keep the numpy code), the rest of ``_fading`` is shared.
Symbols: Q control noise (paper's Q), R observation noise (paper's R), S square-root factor of
the pose covariance P, Z₁ˣ/Z₁ᵐ (Z₂ˣ/Z₂ᵐ) first- (second-) order observation factors of the pose
and landmark directions, V the residual statistic, λ the fading factor.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.special import gammaincinv

from stsoslam_offline.filters.framework import SigmaPointParticleFilter, _c64
from stsoslam_offline.filters.sigma_points import chol2
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, LandmarkSet

F64 = NDArray[np.float64]
_TWO_PI = 2.0 * np.pi


def _trace2(C: F64) -> F64:
    return C[..., 0, 0] + C[..., 1, 1]


def _frob2(C: F64) -> F64:
    """tr(C Cᵀ) = ‖C‖²_F of (..., 2, 2)."""
    return (C * C).sum(axis=(-1, -2))


def _inv_lower2(L: F64) -> F64:
    out = np.zeros_like(L)
    out[..., 0, 0] = 1.0 / L[..., 0, 0]
    out[..., 1, 1] = 1.0 / L[..., 1, 1]
    out[..., 1, 0] = -L[..., 1, 0] / (L[..., 0, 0] * L[..., 1, 1])
    return out


def sampling_excess(mean: F64, var: F64, alpha: float) -> F64:
    """δ: how far a matched filter's residual statistic V exceeds its mean with probability α.

    V is modelled as a scaled χ² with the same mean and variance (moment matching,
    V ≈ (s/ν) χ²_ν with ν = 2 s² / Var V); δ = s (χ²_ν,1−α / ν − 1) ≥ 0.

    Args:
        mean: (P,) E₀[V] = per-observation mean of tr(R + P_zzᵐ + P_zzˣ) [m² + rad²].
        var: (P,) Var₀[V] under a matched model (same units squared).
        alpha: one-sided level in (0, 1).
    Returns:
        (P,) δ ≥ 0 (0 where mean or var is not positive).
    """
    ok = (mean > 0) & (var > 0)
    nu = np.where(ok, 2.0 * mean * mean / np.where(ok, var, 1.0), 1.0)
    q = 2.0 * gammaincinv(nu / 2.0, 1.0 - alpha) / nu                  # χ²_ν,1−α / ν
    return np.where(ok, mean * np.maximum(q - 1.0, 0.0), 0.0)


class STSOSLAM(SigmaPointParticleFilter):
    """Square-root DD2 FastSLAM with strong tracking fading."""

    name = 'stsoslam'
    order = 2
    stf = True

    def _fading(self, xbar: F64, U: F64, lm: LandmarkSet, obs: LandmarkObservations,
                slot: NDArray[np.intp], confirmed: NDArray[np.bool_], stf_v: F64 | None,
                groups: list | None = None, terms: list | None = None) -> tuple[F64, F64]:
        """Per-particle fading factor λ (eqs. 6–10) from this step's confirmed residuals.

        ``terms`` (the stacked fold, ``filter.proposal_fold = 'stacked'``, without
        ``stf_whiten``): per kind group (c (P, K), ν, W, D) of ``_stacked_terms`` at the
        un-faded prior — the same moments (εⱼ = νⱼ, P_zzˣ = W Wᵀ, R + P_zzᵐ = D) without
        pushing the points through h again.

        v_t = (ρ v_{t−1} + x_t) / (1 + ρ), x_t = (1/m) Σⱼ εⱼᵀεⱼ (eq. 10, per-observation scalar,
        ``StfStatistic.PER_PARTICLE_SCALAR``; v₁ = x₁), εⱼ = wrap(zⱼ − n̂ⱼ) from the un-faded
        (x̄, P_t|t−1) (eqs. 18–20);
        tr N = v − β·mean tr(R + P_zzᵐ) − δ (eq. 7), tr M = mean tr P_zzˣ (eq. 8),
        λ = clip(tr N / tr M, 1, λ_max) (eq. 6).

        δ (``stf_alpha``; None → δ = 0, the literal eq. 7) is the excess over its mean that v
        reaches with probability α when the model is matched (:func:`sampling_excess`): under
        H₀ the εⱼ ~ N(0, Sⱼ), Sⱼ = R + P_zzᵐ + P_zzˣ, so E x = mean tr Sⱼ, Var x = (2/m²) Σⱼ
        tr Sⱼ² (observations independent), and eq. 10's weights give Var v = Var x / (1 + 2ρ)
        in the steady state (Var x at the first update). Without δ, tr M ≪ tr S (0.2 % on the
        webmap: after sampling P is one observation interval of Q) makes tr N / tr M pure noise
        (sd ≈ 400) and the clip at 1 and λ_max turns it into λ ≈ 5 with a matched model.

        Returns:
            λ (P,), updated v (P,) (unchanged, λ = 1 for particles without confirmed observations).
        """
        cfg = self.cfg
        P = xbar.shape[0]
        ar = np.arange(P)
        sum_e2 = np.zeros(P)
        sum_n = np.zeros(P)
        sum_m = np.zeros(P)
        sum_s = np.zeros(P)
        sum_s2 = np.zeros(P)
        codes = None if (terms is not None or cfg.stf_whiten) else self._kernel_codes(obs.kind)
        if codes is not None:
            # filter.kernels = 'numba': the same sums in one compiled pass over the confirmed pairs
            from stsoslam_offline.filters.dd_kernels import fading_sums
            order_g = (np.unique(codes) if groups is None
                       else np.array([int(k) for k, _ in groups], np.int64))
            sum_e2, sum_n, sum_m, sum_s, sum_s2 = fading_sums(
                codes, order_g, int(self.order), float(self.h), float(cfg.stf_softening),
                _c64(xbar), _c64(U), _c64(lm.means), _c64(lm.covs),
                np.ascontiguousarray(slot, dtype=np.int64),
                np.ascontiguousarray(confirmed, dtype=np.bool_), _c64(obs.z), _c64(obs.R))
            groups = ()
        elif terms is not None:
            for c, eps, W, D in terms:
                e2 = (eps * eps).sum(axis=-1)
                Pzx = W @ W.mT
                tr_m = _trace2(Pzx)
                sum_e2 += np.where(c, e2, 0.0).sum(axis=1)
                sum_n += np.where(c, cfg.stf_softening * _trace2(D), 0.0).sum(axis=1)
                sum_m += np.where(c, tr_m, 0.0).sum(axis=1)
                if cfg.stf_alpha is not None:
                    S_tot = D + Pzx
                    sum_s += np.where(c, _trace2(S_tot), 0.0).sum(axis=1)
                    sum_s2 += np.where(c, 2.0 * _frob2(S_tot), 0.0).sum(axis=1)
            groups = ()
        elif groups is None:
            groups = [(int(k), np.flatnonzero(obs.kind == k)) for k in np.unique(obs.kind)]
        for k, J in groups:
            c = confirmed[:, J]
            if not c.any():
                continue
            model = self.models[LandmarkKind(k)]
            z = obs.z[J][None]                                              # (1, Mk, 2)
            R = obs.R[J][None]                                              # (1, Mk, 2, 2)
            mu = lm.means[ar[:, None], slot[:, J]]
            Sig = lm.covs[ar[:, None], slot[:, J]]
            if not c.all():                          # stand-ins where nothing is confirmed
                mu = np.where(c[..., None], mu, model.g(xbar[:, None, :], z, normalise=False))
                Sig = np.where(c[..., None, None], Sig, np.eye(2))
            zh, Pzx, Pzm = self._innovation(xbar[:, None, :], U[:, None], mu, Sig, model)
            eps = z - zh
            eps[..., 1] = (eps[..., 1] + np.pi) % _TWO_PI - np.pi
            if cfg.stf_whiten:
                W = _inv_lower2(chol2(np.broadcast_to(R, Pzx.shape)))      # R^(-1/2)
                eps = np.einsum('...ij,...j->...i', W, eps)
                Wt = W.mT
                Pzm_w = W @ Pzm @ Wt
                Pzx_w = W @ Pzx @ Wt
                tr_n = 2.0 + _trace2(Pzm_w)
                tr_m = _trace2(Pzx_w)
                S_tot = np.eye(2) + Pzm_w + Pzx_w
            else:
                RPm = R + Pzm                                               # (P, Mk, 2, 2)
                tr_n = _trace2(RPm)
                tr_m = _trace2(Pzx)
                S_tot = RPm + Pzx
            e2 = (eps * eps).sum(axis=-1)
            sum_e2 += np.where(c, e2, 0.0).sum(axis=1)
            sum_n += np.where(c, cfg.stf_softening * tr_n, 0.0).sum(axis=1)
            sum_m += np.where(c, tr_m, 0.0).sum(axis=1)
            if cfg.stf_alpha is not None:
                sum_s += np.where(c, _trace2(S_tot), 0.0).sum(axis=1)
                sum_s2 += np.where(c, 2.0 * _frob2(S_tot), 0.0).sum(axis=1)
        m = confirmed.sum(axis=1)
        any_obs = m > 0
        mm = np.maximum(m, 1)
        x_t = sum_e2 / mm
        v_prev = np.full(P, np.nan) if stf_v is None else stf_v
        first = np.isnan(v_prev)
        rho = cfg.stf_forgetting
        v_new = np.where(first, x_t, (rho * np.where(first, 0.0, v_prev) + x_t) / (1.0 + rho))
        v = np.where(any_obs, v_new, v_prev)                                # eq. 10
        N = v - sum_n / mm                                                  # eq. 7
        if cfg.stf_alpha is not None:
            var_v = sum_s2 / (mm * mm) * np.where(first, 1.0, 1.0 / (1.0 + 2.0 * rho))
            N = N - sampling_excess(sum_s / mm, var_v, cfg.stf_alpha)
        Mt = sum_m / mm                                                     # eq. 8
        with np.errstate(divide='ignore', invalid='ignore'):
            lam0 = np.where(Mt > 0, N / np.where(Mt > 0, Mt, 1.0), 1.0)     # eq. 6
        lam = np.where(any_obs, np.minimum(np.maximum(lam0, 1.0), cfg.stf_lambda_max), 1.0)   # clip
        return lam, v
