"""Stirling-interpolation sigma points: DD1 / DD2 moments and square-root updates (ALGORITHM §2).

Nørgaard, Poulsen & Ravn (2000), "New developments in state estimation for nonlinear systems",
Automatica 36(11) — the DD1/DD2 filters — as used by Dai et al. (2019), eqs. 1–3 and 13–17, 21.
This module is the only place the point sets and their moments are formed; it serves the motion
proposal, the landmark update and landmark initialisation of CDFastSLAM and STSOSLAM.

Symbols: x̄ mean (..., n), S a square-root factor (..., n, N) with P = S Sᵀ (zero columns allowed),
h the Stirling step (h² = 3), points χ₀ = x̄, χᵢ = x̄ + h Sᵢ, χᵢ₊N = x̄ − h Sᵢ (eq. 13).
For pushed points 𝒴 (..., 2N+1, m):

- Y₁ = √wᶜ¹ [𝒴ᵢ − 𝒴ᵢ₊N] (m × N), Y₂ = √wᶜ² [𝒴ᵢ + 𝒴ᵢ₊N − 2𝒴₀] (m × N),
  P_yy = Y₁Y₁ᵀ + Y₂Y₂ᵀ (eq. 16; DD1 keeps Y₁ only), P_xy = S Y₁ᵀ (eq. 21 with Sᵢ, not χᵢ − x̄),
- mean ȳ = 𝒴₀ + wᵢᵐ Σᵢ (dᵢ + dᵢ₊N) (eq. 15, using w₀ᵐ + 2N wᵢᵐ = 1); DD1: ȳ = 𝒴₀.

Angular outputs are differenced relative to the centre point, dᵢ = wrap(𝒴ᵢ − 𝒴₀), so no raw angle
is ever summed. All functions are batched over leading axes; 2×2 algebra is closed form.
"""
from __future__ import annotations

from functools import lru_cache
from math import sqrt as _sqrt

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
_TWO_PI = 2.0 * np.pi


def _wrap(a: F64) -> F64:
    return (a + np.pi) % _TWO_PI - np.pi


@lru_cache(maxsize=256)
def _angle_idx(mask: tuple[bool, ...]) -> tuple[int, ...]:
    return tuple(i for i, a in enumerate(mask) if a)


@lru_cache(maxsize=1024)
def dd_weights(N: int, h: float) -> tuple[float, float, float, float]:
    """(w₀ᵐ, wᵢᵐ, wᶜ¹, wᶜ²) of eq. 17 for N perturbed directions and step h."""
    h2 = h * h
    return (h2 - N) / h2, 1.0 / (2.0 * h2), 1.0 / (4.0 * h2), (h2 - 1.0) / (4.0 * h2 * h2)


def sigma_points(mean: F64, S: F64, h: float) -> F64:
    """Eq. 13: the 2N+1 points of (mean, S).

    Args:
        mean: (..., n).
        S: (..., n, N) square-root factor (columns are the perturbation directions).
        h: Stirling step.
    Returns:
        (..., 2N+1, n) points [χ₀, χ₁..χ_N, χ_N+1..χ_2N]. Angles are not wrapped here: the
        functions the points are pushed through wrap their outputs.
    """
    hS = h * S.mT                        # (..., N, n)
    c = mean[..., None, :]
    return np.concatenate((c, c + hS, c - hS), axis=-2)


def augmented_points(means: list[F64], factors: list[F64], h: float,
                     total_dims: int | None = None) -> list[F64]:
    """Eq. 13 for a block-diagonal augmented variable [x₁; x₂; …] ~ N(x̄, blkdiag(S₁S₁ᵀ, …)).

    The joint set is formed block by block, so each block keeps its own leading shape (e.g. the
    pose per particle, a control noise shared by all particles) and no block-diagonal matrix is
    built. Point i perturbs direction i of the joint set; block b is perturbed only in its own
    n_b directions, elsewhere it sits at its mean.

    Args:
        means: per block (..., n_b) means (may broadcast against each other).
        factors: per block (..., n_b, n_b) square-root factors.
        h: Stirling step.
        total_dims: N of the whole set when the given blocks are only its first directions
            (the rest, e.g. control noises, made by ``noise_points``); default Σ n_b.
    Returns:
        per block (..., 2N+1, n_b) points, ordered as ``sigma_points``.
    """
    N = sum(m.shape[-1] for m in means) if total_dims is None else total_dims
    out = []
    o = 0
    for m, S in zip(means, factors):
        n = m.shape[-1]
        lead = m.shape[:-1] if m.shape[:-1] == S.shape[:-2] else np.broadcast_shapes(m.shape[:-1],
                                                                                     S.shape[:-2])
        X = np.empty(lead + (2 * N + 1, n))
        X[...] = m[..., None, :]
        hS = h * S.mT
        X[..., 1 + o:1 + o + n, :] += hS
        X[..., 1 + N + o:1 + N + o + n, :] -= hS
        out.append(X)
        o += n
    return out


def joint_points(x: F64, S: F64, m: F64, Sm: F64, h: float) -> tuple[F64, F64]:
    """``augmented_points([x, m], [S, Sm], h)`` for two blocks of the same leading shape — the
    pose ⊕ landmark set of the proposal (N = n_x + n_m) — by one concatenation per block; the
    same values bit for bit (tested).

    Args:
        x: (..., n_x) first block's mean; S: (..., n_x, n_x) its factor.
        m: (..., n_m) second block's mean; Sm: (..., n_m, n_m) its factor.
        h: Stirling step.
    Returns:
        (..., 2N+1, n_x), (..., 2N+1, n_m) points, ordered as ``sigma_points``.
    """
    c = x[..., None, :]
    hS = h * S.mT
    cm = m[..., None, :]
    hSm = h * Sm.mT
    nm = m.shape[-1]
    nx = x.shape[-1]
    Xp = np.concatenate((c, c + hS) + (c,) * nm + (c - hS,) + (c,) * nm, axis=-2)
    Xm = np.concatenate((cm,) * (nx + 1) + (cm + hSm,) + (cm,) * nx + (cm - hSm,), axis=-2)
    return Xp, Xm


def noise_points(factors: list[F64], h: float, total_dims: int, offset: int) -> F64:
    """Zero-mean blocks of an augmented set (control noises v₁ … v_k), as one array.

    Args:
        factors: k (r, r) square-root factors (chol Q of each step).
        h: Stirling step.
        total_dims: N of the whole set.
        offset: index of the first noise direction (the state's dimension).
    Returns:
        (k, 2N+1, r): block i is ±h chol Qᵢ in its own r directions and 0 elsewhere.
    """
    k = len(factors)
    r = factors[0].shape[0]
    N = total_dims
    V = np.zeros((k, 2 * N + 1, r))
    for i, F in enumerate(factors):
        a = 1 + offset + r * i
        V[i, a:a + r] = h * F.T
        V[i, N + a:N + a + r] = -h * F.T
    return V


def dd_moments(Y: F64, h: float, order: int, angle_mask: tuple[bool, ...] | None = None
               ) -> tuple[F64, F64, F64 | None]:
    """DD1/DD2 mean and covariance factors of pushed points (eqs. 15–16).

    Args:
        Y: (..., 2N+1, m) points pushed through the function, ordered as ``sigma_points``.
        h: Stirling step used to make the points.
        order: 1 (DD1: mean 𝒴₀, Y₁ only) or 2 (DD2).
        angle_mask: which of the m output components are angles (differenced with wrapping).
    Returns:
        mean (..., m) (angles wrapped), Y1 (..., m, N), Y2 (..., m, N) or None for DD1;
        P_yy = Y1 Y1ᵀ (+ Y2 Y2ᵀ).
    """
    N = (Y.shape[-2] - 1) // 2
    d = Y[..., 1:, :] - Y[..., :1, :]                       # (..., 2N, m) deviations from 𝒴₀
    idx = () if angle_mask is None else _angle_idx(angle_mask)
    for i in idx:
        d[..., i] = (d[..., i] + np.pi) % _TWO_PI - np.pi
    dp = d[..., :N, :]
    dm = d[..., N:, :]
    _, wim, wc1, wc2 = dd_weights(N, h)
    Y1 = (_sqrt(wc1) * (dp - dm)).mT                        # (..., m, N)
    if order == 1:
        return Y[..., 0, :].copy(), Y1, None
    s = dp + dm
    mean = Y[..., 0, :] + wim * s.sum(axis=-2)              # eq. 15 with w₀ᵐ + 2N wᵢᵐ = 1
    for i in idx:
        mean[..., i] = (mean[..., i] + np.pi) % _TWO_PI - np.pi
    Y2 = (_sqrt(wc2) * s).mT
    return mean, Y1, Y2


def factor_cov(*factors: F64 | None) -> F64:
    """Σ F Fᵀ over the given (..., m, k) factors (None entries skipped)."""
    out = None
    for F in factors:
        if F is None:
            continue
        c = F @ F.mT
        out = c if out is None else out + c
    return out


def triag(A: F64) -> F64:
    """Lower-triangular S (..., n, n) with S Sᵀ = A Aᵀ (Nørgaard's triag).

    For the 2×2 and 3×3 factors of this filter the factor is the closed-form semi-definite
    Cholesky of the Gram matrix A Aᵀ: for batches of tiny matrices this is several times
    faster than LAPACK's QR (``triag_qr``), and the result is a valid factor by construction
    (negative round-off pivots clamp to zero, a rank-2 covariance gives a zero column; S Sᵀ is
    positive semi-definite whatever the input). What it gives up is accuracy in a null direction
    at the √eps level of the factor (eps of the covariance), which no quantity here depends on.
    Other sizes use the QR.

    Args:
        A: (..., n, k) compound factor, any k.
    Returns:
        (..., n, n) lower-triangular factor with a non-negative diagonal.
    """
    n = A.shape[-2]
    if n == 3:
        return psd_sqrt3(A @ A.mT)
    if n == 2:
        return chol2(A @ A.mT)
    return triag_qr(A)


def triag_qr(A: F64) -> F64:
    """Reference triag: S from one QR of Aᵀ (any n), non-negative diagonal."""
    n, k = A.shape[-2], A.shape[-1]
    if k < n:
        pad = np.zeros(A.shape[:-1] + (n - k,))
        A = np.concatenate((A, pad), axis=-1)
    R = np.linalg.qr(A.mT, mode='r')     # (..., n, n) upper
    S = np.swapaxes(R[..., :n, :], -1, -2)
    d = np.diagonal(S, axis1=-2, axis2=-1)
    sgn = np.where(d < 0, -1.0, 1.0)
    return S * sgn[..., None, :]


# --------------------------------------------------------------------------- closed-form small algebra

def det2(C: F64) -> F64:
    """(...,) determinant of (..., 2, 2)."""
    return C[..., 0, 0] * C[..., 1, 1] - C[..., 0, 1] * C[..., 1, 0]


def inv2(C: F64) -> tuple[F64, F64]:
    """Closed-form inverse of (..., 2, 2) matrices; returns (inverse, determinant)."""
    d = det2(C)
    inv = np.empty_like(C)
    inv[..., 0, 0] = C[..., 1, 1] / d
    inv[..., 1, 1] = C[..., 0, 0] / d
    inv[..., 0, 1] = -C[..., 0, 1] / d
    inv[..., 1, 0] = -C[..., 1, 0] / d
    return inv, d


_TINY = 1e-300   # added under square roots of pivots so a zero pivot with a zero column gives 0, not NaN
_FAST_PIVOT = 1e-250   # pivots above this: x + _TINY == x exactly and √x > 1e-140 (the fast branches)


def chol2(C: F64) -> F64:
    """Closed-form lower Cholesky factor of symmetric PSD (..., 2, 2) (semi-definite allowed)."""
    c00 = C[..., 0, 0]
    if (c00 > _FAST_PIVOT).all():
        # every first pivot well above the guards: the values of the general branch, fewer steps
        # (c00 + _TINY == c00 and the zero-pivot test passes everywhere)
        a = np.sqrt(c00)
        b = C[..., 1, 0] / a
        L = np.zeros(C.shape)
        L[..., 0, 0] = a
        L[..., 1, 0] = b
        L[..., 1, 1] = np.sqrt(np.maximum(C[..., 1, 1] - b * b, 0.0))
        return L
    a = np.sqrt(np.maximum(C[..., 0, 0], 0.0) + _TINY)
    b = C[..., 1, 0] / a
    L = np.zeros(C.shape)
    L[..., 0, 0] = np.where(a > 1e-140, a, 0.0)
    L[..., 1, 0] = b
    L[..., 1, 1] = np.sqrt(np.maximum(C[..., 1, 1] - b * b, 0.0))
    return L


def _lower3(shape: tuple, l00, l10, l20, l11, l21, l22) -> F64:
    """(..., 3, 3) lower-triangular matrix from its six entries (each (...,))."""
    L = np.zeros(shape)
    L[..., 0, 0] = l00
    L[..., 1, 0] = l10
    L[..., 2, 0] = l20
    L[..., 1, 1] = l11
    L[..., 2, 1] = l21
    L[..., 2, 2] = l22
    return L


def psd_sqrt3(C: F64) -> F64:
    """Closed-form lower semi-definite Cholesky of symmetric PSD (..., 3, 3).

    Negative pivots from round-off are clamped to zero (a rank-deficient P gives a zero column),
    so L Lᵀ = C up to round-off and never NaN.
    """
    c00 = C[..., 0, 0]
    if (c00 > _FAST_PIVOT).all():
        # the first pivot well above the guards everywhere: the general branch's values with
        # fewer steps; its second-pivot test decides whether this branch may finish
        l00 = np.sqrt(c00)
        l10 = C[..., 1, 0] / l00
        l20 = C[..., 2, 0] / l00
        c11 = C[..., 1, 1]
        l11 = np.sqrt(np.maximum(c11 - l10 * l10, 0.0))
        if (l11 > 1e-12 * np.sqrt(np.abs(c11) + _TINY)).all():
            l21 = (C[..., 2, 1] - l20 * l10) / l11
            l22 = np.sqrt(np.maximum(C[..., 2, 2] - l20 * l20 - l21 * l21, 0.0))
            return _lower3(C.shape, l00, l10, l20, l11, l21, l22)
    l00 = np.sqrt(np.maximum(C[..., 0, 0], 0.0) + _TINY)
    ok0 = l00 > 1e-140                  # a zero first pivot: its column must be zero too
    l10 = np.where(ok0, C[..., 1, 0] / l00, 0.0)
    l20 = np.where(ok0, C[..., 2, 0] / l00, 0.0)
    p11 = C[..., 1, 1] - l10 * l10
    l11 = np.sqrt(np.maximum(p11, 0.0))
    # a (numerically) zero second pivot: the third row has nothing left to project on it
    ok = l11 > 1e-12 * np.sqrt(np.abs(C[..., 1, 1]) + _TINY)
    l21 = np.where(ok, (C[..., 2, 1] - l20 * l10) / np.where(ok, l11, 1.0), 0.0)
    l22 = np.sqrt(np.maximum(C[..., 2, 2] - l20 * l20 - l21 * l21, 0.0))
    return _lower3(C.shape, np.where(ok0, l00, 0.0), l10, l20, l11, l21, l22)


def sym(C: F64) -> F64:
    """(C + Cᵀ) / 2."""
    return 0.5 * (C + C.mT)


# --------------------------------------------------------------------------- square-root updates

def sr_measurement_update(S: F64, Z1x: F64, Zo: F64) -> tuple[F64, F64, F64, F64]:
    """Square-root Kalman update of the state factor with a sigma-point observation (ALGORITHM §2).

    The observation factor columns are split into those of the state's own directions (Z₁ˣ, first
    order) and all others, ``Zo = [Z₁ᵐ, Z₂ˣ, Z₂ᵐ, chol R]`` (landmark or noise directions, the
    second-order columns, the sensor noise factor; their order does not matter). Implements
    eqs. 26–29 in factor form:

        S_zz = Z₁ˣZ₁ˣᵀ + Zo Zoᵀ,   P_xz = S Z₁ˣᵀ (eq. 21),   K = P_xz S_zz⁻¹ (eq. 27),
        S⁺ = triag([S − K Z₁ˣ, K Zo])  ( = P − K S_zz Kᵀ, eq. 29 ).

    Args:
        S: (..., n, n) state factor.
        Z1x: (..., 2, n) first-order factor of the state directions.
        Zo: (..., 2, q) every other column.
    Returns:
        K (..., n, 2), innovation covariance Szz (..., 2, 2), its inverse (..., 2, 2), S⁺ (..., n, n).
    """
    Szz = Z1x @ Z1x.mT + Zo @ Zo.mT
    Pxz = S @ Z1x.mT
    Sinv, _ = inv2(Szz)
    K = Pxz @ Sinv
    A = np.concatenate((S - K @ Z1x, K @ Zo), axis=-1)
    return K, Szz, Sinv, triag(A)


def other_columns(Z1: F64, Z2: F64 | None, n: int, R_sqrt: F64) -> F64:
    """``Zo`` of ``sr_measurement_update``: [Z₁ᵐ, Z₂ (all), chol R] for a set whose first n
    directions are the state's (R_sqrt broadcast to the batch)."""
    a = Z1.shape[-1] - n                                 # landmark columns of Z₁
    b = a + (0 if Z2 is None else Z2.shape[-1])
    out = np.empty(Z1.shape[:-1] + (b + 2,))
    if a:
        out[..., :a] = Z1[..., n:]
    if Z2 is not None:
        out[..., a:b] = Z2
    out[..., b:] = R_sqrt                                # broadcast over the batch
    return out


# --------------------------------------------------------------------------- stacked proposal update

def inv_lower3(C: F64) -> F64:
    """Closed-form inverse of lower-triangular (..., 3, 3) matrices with a non-zero diagonal."""
    a, d, f = C[..., 0, 0], C[..., 1, 1], C[..., 2, 2]
    b, c, e = C[..., 1, 0], C[..., 2, 0], C[..., 2, 1]
    ia, id_, if_ = 1.0 / a, 1.0 / d, 1.0 / f
    i10 = -b * ia * id_
    i21 = -e * id_ * if_
    i20 = -(c * ia + e * i10) * if_
    return _lower3(C.shape, ia, i10, i20, id_, i21, if_)


_LOG_2PI = float(np.log(2.0 * np.pi))


def stacked_information(nu: F64, W: F64, D: F64, mask: NDArray[np.bool_] | None = None
                        ) -> tuple[F64, F64, F64, F64, F64]:
    """The sums over observations that ``stacked_solve`` needs (additive over observations, so
    groups of observations — e.g. points and lines — are summed).

    Args:
        nu: (P, K, 2) innovations wrap(z − ẑ) (finite everywhere, also where masked).
        W: (P, K, 2, q) latent columns of each observation (finite everywhere).
        D: (P, K, 2, 2) per-observation noise not through the latent directions (landmark +
            sensor), SPD where ``mask`` is True (any finite values elsewhere).
        mask: (P, K) which observations enter (None: all); the others get D⁻¹ = 0.
    Returns:
        A = Wᵀ D⁻¹ W (P, q, q), b = Wᵀ D⁻¹ ν (P, q), νᵀ D⁻¹ ν (P,), Σₖ log|Dₖ| (P,),
        number of observations entering (P,) (float).
    """
    P, K = nu.shape[:2]
    Dinv, detD = inv2(D)
    if mask is not None:
        Dinv = Dinv * mask[..., None, None]
        logdetD = np.where(mask, np.log(np.where(mask, detD, 1.0)), 0.0).sum(axis=1)
        n_obs = mask.sum(axis=1).astype(float)
    else:
        logdetD = np.log(detD).sum(axis=1)
        n_obs = np.full(P, float(K))
    DW = Dinv @ W                                                   # (P, K, 2, q)
    A = np.einsum('pkiq,pkir->pqr', W, DW)
    b = np.einsum('pkiq,pki->pq', DW, nu)
    quad0 = np.einsum('pki,pkij,pkj->p', nu, Dinv, nu)
    return A, b, quad0, logdetD, n_obs


def chol3_spd(M: F64) -> F64:
    """Closed-form lower Cholesky factor of (..., 3, 3) matrices known to be positive definite
    with pivots bounded away from zero (e.g. M ⪰ I): no guards."""
    l00 = np.sqrt(M[..., 0, 0])
    l10 = M[..., 1, 0] / l00
    l20 = M[..., 2, 0] / l00
    l11 = np.sqrt(M[..., 1, 1] - l10 * l10)
    l21 = (M[..., 2, 1] - l20 * l10) / l11
    l22 = np.sqrt(M[..., 2, 2] - l20 * l20 - l21 * l21)
    return _lower3(M.shape, l00, l10, l20, l11, l21, l22)


def stacked_solve(xbar: F64, T: F64, A: F64, b: F64, quad0: F64, logdetD: F64, n_obs: F64
                  ) -> tuple[F64, F64, F64]:
    """One Kalman update of the pose with all K observations of a step stacked into one vector.

    The linearised (or sigma-point) stacked observation model, in a latent parametrisation:
    x = x̄ + T ζ₁:₃, z = ẑ + W ζ + ε, ζ ~ N(0, I_q), ε ~ N(0, blkdiag D₁ … D_K). The first three
    latent directions are the pose's (T is a lower square-root factor of the pose covariance
    P = T Tᵀ); any further ones (q > 3: DD2's second-order columns Z₂ˣ) move z only. Hence
    S = W Wᵀ + blkdiag D (2K × 2K, full: the pose couples the observations) and
    P_xz = T W₁:₃ᵀ — FastSLAM 2.0's S = H P Hᵀ + blkdiag(H_m Σ H_mᵀ + R), P_xz = P Hᵀ with
    W = H T, and the DD filters' stacked S_zz, P_xz of eqs. 18–21 with W = [Z₁ˣ, Z₂ˣ].
    The gain K = P_xz S⁻¹ (eq. 27), x⁺ = x̄ + K ν (eq. 28), P⁺ = P − K S Kᵀ (eq. 29) and the
    weight log N(ν; 0, S) (eq. 36, before the update) are evaluated through the q × q matrix
    M = I + Wᵀ D⁻¹ W (Woodbury and the determinant lemma; no 2K × 2K matrix and no P⁻¹ — P may
    be singular). With the UPPER triangular factor M = G Gᵀ, y = G⁻¹ Wᵀ D⁻¹ ν and
    F = T (G⁻¹)₁:₃,₁:₃ᵀ (lower triangular: G⁻ᵀ is lower, so only its leading 3 × 3 block reaches
    the pose),

        x⁺ = x̄ + F y₁:₃,   P⁺ = F Fᵀ,   νᵀ S⁻¹ ν = νᵀ D⁻¹ ν − ‖y‖²,
        log|S| = Σₖ log|Dₖ| + 2 Σ log diag G.

    M ⪰ I, so its factor never fails, and P⁺ = F Fᵀ is positive semi-definite by construction;
    F is P⁺'s lower Cholesky factor (non-negative diagonal when T's is), the one the sequential
    fold samples with. For a linear model this equals folding the observations in one after
    another (each factor of eq. 36 with the posterior of the earlier ones): the product of those
    factors is the joint density of the stacked vector.

    Args:
        xbar: (P, 3) prior pose means (heading [rad]).
        T: (P, 3, 3) lower square-root factors of the prior pose covariances (zero columns allowed).
        A, b, quad0, logdetD, n_obs: ``stacked_information`` (summed over groups).
    Returns:
        x⁺ (P, 3) (heading wrapped), F (P, 3, 3) lower triangular with P⁺ = F Fᵀ,
        log N(ν; 0, S) (P,) (0 for a particle without observations).
    """
    q = A.shape[-1]
    if q == 3:
        # closed form: M = G Gᵀ, G upper = the Cholesky factor of M with the index order reversed
        f = np.sqrt(A[:, 2, 2] + 1.0)                                   # G₂₂
        e = A[:, 1, 2] / f                                              # G₁₂
        c = A[:, 0, 2] / f                                              # G₀₂
        d = np.sqrt((A[:, 1, 1] + 1.0) - e * e)                         # G₁₁
        bb = (A[:, 0, 1] - c * e) / d                                   # G₀₁
        a = np.sqrt((A[:, 0, 0] + 1.0) - c * c - bb * bb)               # G₀₀
        ia, id_, if_ = 1.0 / a, 1.0 / d, 1.0 / f
        y = np.empty((A.shape[0], 3, 1))                                # y = G⁻¹ b (back substitution)
        y2 = b[:, 2] * if_
        y1 = (b[:, 1] - e * y2) * id_
        y[:, 2, 0] = y2
        y[:, 1, 0] = y1
        y[:, 0, 0] = (b[:, 0] - bb * y1 - c * y2) * ia
        # (G⁻¹)ᵀ: lower, entries of the upper inverse [[1/a, −b/(ad), (be − cd)/(adf)], [0, 1/d, −e/(df)], [0, 0, 1/f]]
        Git = _lower3(A.shape, ia, -bb * ia * id_, (bb * e - c * d) * ia * id_ * if_, id_, -e * id_ * if_, if_)
        F = T @ Git
        logdetM = 2.0 * np.log(a * d * f)
    else:
        M = A.copy()
        M[:, range(q), range(q)] += 1.0                             # I + Wᵀ D⁻¹ W
        G = np.linalg.cholesky(M[:, ::-1, ::-1])[:, ::-1, ::-1]       # upper, M = G Gᵀ
        Gi = np.linalg.inv(G)                                       # upper
        logdetM = 2.0 * np.log(np.diagonal(G, axis1=-2, axis2=-1)).sum(axis=-1)
        y = Gi @ b[..., None]
        F = T @ Gi[:, :3, :3].mT                                     # (P, 3, 3) lower
    x = xbar + (F @ y[:, :3])[..., 0]                               # eq. 28
    x[:, 2] = _wrap(x[:, 2])
    quad = quad0 - (y * y).sum(axis=(1, 2))
    ll = -0.5 * quad - n_obs * _LOG_2PI - 0.5 * (logdetD + logdetM)  # eq. 36 (stacked)
    return x, F, ll


def stacked_update(xbar: F64, T: F64, nu: F64, W: F64, D: F64, mask: NDArray[np.bool_] | None = None
                   ) -> tuple[F64, F64, F64]:
    """``stacked_solve`` of ``stacked_information``: the stacked proposal update of one group of
    observations (shapes there). Returns x⁺ (P, 3), F (P, 3, 3) lower with P⁺ = F Fᵀ, log N(ν; 0, S) (P,)."""
    return stacked_solve(xbar, T, *stacked_information(nu, W, D, mask))
