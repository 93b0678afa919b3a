"""Compiled kernels of FastSLAM 2.0 / 1.0's EKF steps (``filter.kernels = 'numba'``, issue 3).

The same equations as the numpy reference in ``filters/fastslam2.py`` (``_rb_proposal``,
``_rb_landmark_update``, ``shear_predict``, ``composed_shear_cov``, ``FastSLAM2._landmark_init``,
``_sample``, ``_rb_stacked_info`` + ``sigma_points.stacked_solve``, ``association.known_slots``,
``landmarks.allocate_slots``), written as plain loops over the
particles (or (particle, observation) pairs) with explicit 2×2 / 3×3 arithmetic in the numpy
code's order of operations, so results agree with the reference to round-off (the libm of the
compiled code may differ from numpy's by an ulp in ``hypot``/``atan2``/``log``; tested to 1e-12
relative). Paper numbering (Montemerlo et al. 2003 / Dai et al. 2019, ALGORITHM §4): prediction
eqs. 14–16, proposal eqs. 27–29, weight eq. 36, landmark update eqs. 30–35, initialisation
Σ = G_z R G_zᵀ.

``observe_known_rb`` fuses the whole known-association observation step for range-bearing point
observations (simulation, PythonRobotics' toy): association by id, the proposal (either fold),
sampling with pre-drawn normals, the landmark updates, new landmarks and the weight factors —
one call per step instead of some hundred numpy calls on arrays of a few tens of elements.

All arrays are float64 (ids int64, kinds int8, counts int32, masks bool) and C-contiguous; the
callers convert at the boundary (``np.ascontiguousarray``) so that each kernel has one compiled
signature. Random numbers are drawn by the caller from the run's ``np.random.Generator``.
"""
from __future__ import annotations

import math

import numpy as np

from stsoslam_offline.jit import njit

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_LOG_2PI = math.log(2.0 * math.pi)
_TINY = 1e-300          # as sigma_points._TINY (psd_sqrt3's guard)
NEW = -1                # as association.NEW / IGNORE
IGNORE = -2

__all__ = ['rb_proposal', 'rb_landmark_update', 'rb_landmark_init', 'shear_predict', 'composed_shear_cov',
           'sample_psd', 'observe_known_rb', 'normalise_ess']


# --------------------------------------------------------------------------- scalar helpers

@njit
def _wrap(a):
    """(a + π) mod 2π − π (Python / numpy ``%`` semantics: the result has the divisor's sign)."""
    return (a + _PI) % _TWO_PI - _PI


@njit
def _proposal_row(x, P, m0, m1, s00, s01, s11, z0, z1, R00, R01, R11, xo, Po):
    """Eqs. 27–29 and 36 for one particle and one range-bearing observation (``_rb_proposal``).

    Args:
        x: (3,) proposal mean; P: (3, 3) its covariance; (m0, m1) landmark mean; s00, s01, s11
        its covariance; (z0, z1) the observation (range [m], bearing [rad]); R00, R01, R11 the
        observation noise; xo (3,), Po (3, 3): outputs (may alias x, P).
    Returns:
        log N(ν; 0, S) before the update (eq. 36).
    """
    x0, x1, x2 = x[0], x[1], x[2]
    dx = m0 - x0
    dy = m1 - x1
    r = math.hypot(dx, dy)
    c = dx / r
    s = dy / r
    sr = s / r
    cr = c / r
    t0 = c * s00 + s * s01
    t1 = c * s01 + s * s11
    u0 = cr * s01 - sr * s00
    u1 = cr * s11 - sr * s01
    g0 = -(c * P[0, 0] + s * P[1, 0])
    g1 = -(c * P[0, 1] + s * P[1, 1])
    g2 = -(c * P[0, 2] + s * P[1, 2])
    k0 = sr * P[0, 0] - cr * P[1, 0] - P[2, 0]
    k1 = sr * P[0, 1] - cr * P[1, 1] - P[2, 1]
    k2 = sr * P[0, 2] - cr * P[1, 2] - P[2, 2]
    S00 = (t0 * c + t1 * s + R00) - (c * g0 + s * g1)
    S01 = (cr * t1 - sr * t0 + R01) - (c * k0 + s * k1)
    S11 = (cr * u1 - sr * u0 + R11) + (sr * k0 - cr * k1 - k2)
    det = S00 * S11 - S01 * S01
    l00 = math.sqrt(S11 / det)
    l11 = 1.0 / math.sqrt(S11)
    l10 = -S01 * l11 / math.sqrt(det)
    nu0 = z0 - r
    nu1 = _wrap(z1 - math.atan2(dy, dx) + x2)
    e0 = l00 * nu0 + l10 * nu1
    e1 = l11 * nu1
    a0 = g0 * l00 + k0 * l10
    a1 = g1 * l00 + k1 * l10
    a2 = g2 * l00 + k2 * l10
    b0 = k0 * l11
    b1 = k1 * l11
    b2 = k2 * l11
    xo[0] = x0 + a0 * e0 + b0 * e1
    xo[1] = x1 + a1 * e0 + b1 * e1
    xo[2] = _wrap(x2 + a2 * e0 + b2 * e1)
    P00, P01, P02 = P[0, 0], P[0, 1], P[0, 2]
    P10, P11, P12 = P[1, 0], P[1, 1], P[1, 2]
    P20, P21, P22 = P[2, 0], P[2, 1], P[2, 2]
    Po[0, 0] = P00 - (a0 * a0 + b0 * b0)
    Po[0, 1] = P01 - (a0 * a1 + b0 * b1)
    Po[0, 2] = P02 - (a0 * a2 + b0 * b2)
    Po[1, 0] = P10 - (a1 * a0 + b1 * b0)
    Po[1, 1] = P11 - (a1 * a1 + b1 * b1)
    Po[1, 2] = P12 - (a1 * a2 + b1 * b2)
    Po[2, 0] = P20 - (a2 * a0 + b2 * b0)
    Po[2, 1] = P21 - (a2 * a1 + b2 * b1)
    Po[2, 2] = P22 - (a2 * a2 + b2 * b2)
    return -0.5 * (e0 * e0 + e1 * e1) - _LOG_2PI - 0.5 * math.log(det)


@njit
def _landmark_row(p0, p1, p2, mu, Sig, z0, z1, R00, R01, R11, mo, So):
    """Eqs. 30–35 (EKF, Joseph form) for one range-bearing pair (``_rb_landmark_update``).

    Args:
        (p0, p1, p2) the sampled pose; mu (2,), Sig (2, 2) the landmark; (z0, z1) the
        observation; R00, R01, R11 its noise; mo (2,), So (2, 2) outputs (may alias mu, Sig).
    Returns:
        log N(ν; 0, S) before the update.
    """
    m0, m1 = mu[0], mu[1]
    dx = m0 - p0
    dy = m1 - p1
    r = math.hypot(dx, dy)
    c = dx / r
    s = dy / r
    sr = s / r
    cr = c / r
    s00, s01, s11 = Sig[0, 0], Sig[0, 1], Sig[1, 1]
    a0 = s00 * c + s01 * s
    a1 = s01 * c + s11 * s
    b0 = s01 * cr - s00 * sr
    b1 = s11 * cr - s01 * sr
    S00 = c * a0 + s * a1 + R00
    S01 = c * b0 + s * b1 + R01
    S11 = cr * b1 - sr * b0 + R11
    det = S00 * S11 - S01 * S01
    i00 = S11 / det
    i01 = -S01 / det
    i11 = S00 / det
    K00 = a0 * i00 + b0 * i01
    K01 = a0 * i01 + b0 * i11
    K10 = a1 * i00 + b1 * i01
    K11 = a1 * i01 + b1 * i11
    nu0 = z0 - r
    nu1 = _wrap(z1 - math.atan2(dy, dx) + p2)
    mo[0] = m0 + (K00 * nu0 + K01 * nu1)
    mo[1] = m1 + (K10 * nu0 + K11 * nu1)
    L00 = 1.0 - (K00 * c - K01 * sr)
    L01 = -(K00 * s + K01 * cr)
    L10 = -(K10 * c - K11 * sr)
    L11 = 1.0 - (K10 * s + K11 * cr)
    m00 = L00 * s00 + L01 * s01
    m01 = L00 * s01 + L01 * s11
    m10 = L10 * s00 + L11 * s01
    m11 = L10 * s01 + L11 * s11
    e0 = K00 * R00 + K01 * R01
    e1 = K00 * R01 + K01 * R11
    f0 = K10 * R00 + K11 * R01
    f1 = K10 * R01 + K11 * R11
    So[0, 0] = (m00 * L00 + m01 * L01) + (e0 * K00 + e1 * K01)
    So[1, 1] = (m10 * L10 + m11 * L11) + (f0 * K10 + f1 * K11)
    o = 0.5 * ((m00 * L10 + m01 * L11) + (m10 * L00 + m11 * L01)
               + (e0 * K10 + e1 * K11) + (f0 * K00 + f1 * K01))
    So[0, 1] = o
    So[1, 0] = o
    q = i00 * nu0 * nu0 + 2.0 * i01 * nu0 * nu1 + i11 * nu1 * nu1
    if det > 0.0:
        return -0.5 * q - _LOG_2PI - 0.5 * math.log(det)
    if det == 0.0:
        return -0.5 * q - _LOG_2PI + math.inf
    return math.nan


@njit
def _init_row(p0, p1, p2, z0, z1, R, mo, So):
    """μ = g(x, z), Σ = sym(G_z R G_zᵀ) for one range-bearing observation (``_landmark_init``)."""
    a = p2 + z1
    ca = math.cos(a)
    sa = math.sin(a)
    mo[0] = p0 + z0 * ca
    mo[1] = p1 + z0 * sa
    G00, G01, G10, G11 = ca, -z0 * sa, sa, z0 * ca
    T00 = G00 * R[0, 0] + G01 * R[1, 0]
    T01 = G00 * R[0, 1] + G01 * R[1, 1]
    T10 = G10 * R[0, 0] + G11 * R[1, 0]
    T11 = G10 * R[0, 1] + G11 * R[1, 1]
    C00 = T00 * G00 + T01 * G01
    C01 = T00 * G10 + T01 * G11
    C10 = T10 * G00 + T11 * G01
    C11 = T10 * G10 + T11 * G11
    So[0, 0] = 0.5 * (C00 + C00)
    So[0, 1] = 0.5 * (C01 + C10)
    So[1, 0] = 0.5 * (C10 + C01)
    So[1, 1] = 0.5 * (C11 + C11)


@njit
def _sample_row(x, C, xi, xo):
    """x⁺ = x̄ + F ξ with F the clamped lower semi-definite Cholesky of C (``psd_sqrt3``'s
    general branch, which equals its fast branch wherever that applies), heading wrapped."""
    l00 = math.sqrt(max(C[0, 0], 0.0) + _TINY)
    ok0 = l00 > 1e-140
    if ok0:
        l10 = C[1, 0] / l00
        l20 = C[2, 0] / l00
    else:
        l10 = 0.0
        l20 = 0.0
        l00 = 0.0
    l11 = math.sqrt(max(C[1, 1] - l10 * l10, 0.0))
    if l11 > 1e-12 * math.sqrt(abs(C[1, 1]) + _TINY):
        l21 = (C[2, 1] - l20 * l10) / l11
    else:
        l21 = 0.0
    l22 = math.sqrt(max(C[2, 2] - l20 * l20 - l21 * l21, 0.0))
    xo[0] = x[0] + ((l00 * xi[0] + 0.0 * xi[1]) + 0.0 * xi[2])
    xo[1] = x[1] + ((l10 * xi[0] + l11 * xi[1]) + 0.0 * xi[2])
    xo[2] = _wrap(x[2] + ((l20 * xi[0] + l21 * xi[1]) + l22 * xi[2]))


# --------------------------------------------------------------------------- array kernels (hooks)

@njit
def rb_proposal(xbar, P, mu, Sig, z, R):
    """``fastslam2._rb_proposal`` row by row: eqs. 27–29 and 36 for one observation of every particle.

    Args:
        xbar: (M, 3) proposal means; P: (M, 3, 3) covariances; mu: (M, 2), Sig: (M, 2, 2)
        landmarks; z: (2,) observation; R: (2, 2) its noise.
    Returns:
        x⁺ (M, 3), P⁺ (M, 3, 3), log-likelihood (M,) before the update.
    """
    M = xbar.shape[0]
    xo = np.empty((M, 3))
    Po = np.empty((M, 3, 3))
    ll = np.empty(M)
    for p in range(M):
        ll[p] = _proposal_row(xbar[p], P[p], mu[p, 0], mu[p, 1], Sig[p, 0, 0], Sig[p, 0, 1],
                              Sig[p, 1, 1], z[0], z[1], R[0, 0], R[0, 1], R[1, 1], xo[p], Po[p])
    return xo, Po, ll


@njit
def rb_landmark_update(pose, mu, Sig, z, R):
    """``fastslam2._rb_landmark_update`` pair by pair (eqs. 30–35, Joseph form).

    Args:
        pose: (K, 3); mu: (K, 2); Sig: (K, 2, 2); z: (K, 2); R: (K, 2, 2).
    Returns:
        μ⁺ (K, 2), Σ⁺ (K, 2, 2) (exactly symmetric), log-likelihood (K,) before the update.
    """
    K = pose.shape[0]
    mo = np.empty((K, 2))
    So = np.empty((K, 2, 2))
    ll = np.empty(K)
    for k in range(K):
        ll[k] = _landmark_row(pose[k, 0], pose[k, 1], pose[k, 2], mu[k], Sig[k], z[k, 0], z[k, 1],
                              R[k, 0, 0], R[k, 0, 1], R[k, 1, 1], mo[k], So[k])
    return mo, So, ll


@njit
def rb_landmark_init(pose, z, R):
    """``FastSLAM2._landmark_init`` for range-bearing: μ = g(x, z), Σ = sym(G_z R G_zᵀ).

    Args:
        pose: (K, 3); z: (K, 2); R: (K, 2, 2).
    Returns:
        μ (K, 2), Σ (K, 2, 2).
    """
    K = pose.shape[0]
    mo = np.empty((K, 2))
    So = np.empty((K, 2, 2))
    for k in range(K):
        _init_row(pose[k, 0], pose[k, 1], pose[k, 2], z[k, 0], z[k, 1], R[k], mo[k], So[k])
    return mo, So


@njit
def shear_predict(P, w, Fq):
    """``fastslam2.shear_predict`` row by row: eq. 16 for F_x = I + w e₂ᵀ, F_v Q F_vᵀ = Fq Fqᵀ.

    Args:
        P: (M, 3, 3) symmetric covariances; w: (M, 3) heading columns (w₂ = 0); Fq: (M, 3, r).
    Returns:
        (M, 3, 3) predicted covariances (a zero P gives Fq Fqᵀ exactly, as the reference's shortcut).
    """
    M = P.shape[0]
    r = Fq.shape[2]
    out = np.empty((M, 3, 3))
    for m in range(M):
        for i in range(3):
            for j in range(3):
                g = 0.0
                for k in range(r):
                    g += Fq[m, i, k] * Fq[m, j, k]
                X = w[m, i] * P[m, j, 2]
                Xt = w[m, j] * P[m, i, 2]
                out[m, i, j] = P[m, i, j] + ((X + Xt) + P[m, 2, 2] * (w[m, i] * w[m, j])) + g
    return out


@njit
def composed_shear_cov(W, Fq):
    """``fastslam2.composed_shear_cov`` row by row: eq. 16 over k steps from a zero covariance,
    P_k = Σ_j A_j G_j A_jᵀ with A_j = I + (Σ_{i>j} w_i) e₂ᵀ and G_j = Fq_j Fq_jᵀ (the suffix sums
    and the sum over the steps in the reference's order).

    Args:
        W: (k, M, 3) heading columns w_j (w₂ = 0); Fq: (k, M, 3, r) F_v diag(√q) of each step.
    Returns:
        (M, 3, 3) P_k.
    """
    k, M = W.shape[0], W.shape[1]
    r = Fq.shape[3]
    out = np.zeros((M, 3, 3))
    suf = np.empty(3)
    G = np.empty((3, 3))
    for m in range(M):
        for j in range(k):
            # Σ_{i>j} w_i accumulated from the last step down (the reference's reversed cumsum)
            for a in range(3):
                acc = 0.0
                first = True
                for i in range(k - 1, j, -1):
                    if first:
                        acc = W[i, m, a]
                        first = False
                    else:
                        acc = acc + W[i, m, a]
                suf[a] = acc
            for a in range(3):
                for b in range(3):
                    g = 0.0
                    for q in range(r):
                        g += Fq[j, m, a, q] * Fq[j, m, b, q]
                    G[a, b] = g
            for a in range(3):
                for b in range(3):
                    X = suf[a] * G[b, 2]
                    Xt = suf[b] * G[a, 2]
                    t = G[a, b] + ((X + Xt) + G[2, 2] * (suf[a] * suf[b]))
                    if j == 0:
                        out[m, a, b] = t
                    else:
                        out[m, a, b] = out[m, a, b] + t
    return out


@njit
def sample_psd(xbar, C, xi):
    """``FastSLAM2._sample``: x = x̄ + F ξ, F the semi-definite Cholesky of C (``psd_sqrt3``).

    Args:
        xbar: (M, 3); C: (M, 3, 3) symmetric PSD; xi: (M, 3) standard normals (the caller's rng).
    Returns:
        (M, 3) samples, heading wrapped.
    """
    M = xbar.shape[0]
    out = np.empty((M, 3))
    for p in range(M):
        _sample_row(xbar[p], C[p], xi[p], out[p])
    return out


@njit
def normalise_ess(log_w):
    """Log weights shifted to logsumexp = 0 and N_eff = 1 / Σ w² (``resampling``'s two steps);
    non-finite entries become −∞ first. Returns (log_w, N_eff, ok); ok False: every weight vanished."""
    P = log_w.shape[0]
    out = np.empty(P)
    mx = -math.inf
    for p in range(P):
        v = log_w[p]
        if not math.isfinite(v):
            v = -math.inf
        out[p] = v
        if v > mx:
            mx = v
    if not math.isfinite(mx):
        return out, 0.0, False
    acc = 0.0
    for p in range(P):
        acc += math.exp(out[p] - mx)
    lse = mx + math.log(acc)
    ss = 0.0
    for p in range(P):
        out[p] = out[p] - lse
        w = math.exp(out[p])
        ss += w * w
    return out, 1.0 / ss, True


# --------------------------------------------------------------------------- the fused step

@njit
def _chol3_row(C, L):
    """``psd_sqrt3`` for one (3, 3) C into L (lower; the general branch's values, as ``_sample_row``)."""
    l00 = math.sqrt(max(C[0, 0], 0.0) + _TINY)
    if l00 > 1e-140:
        l10 = C[1, 0] / l00
        l20 = C[2, 0] / l00
    else:
        l10 = 0.0
        l20 = 0.0
        l00 = 0.0
    l11 = math.sqrt(max(C[1, 1] - l10 * l10, 0.0))
    if l11 > 1e-12 * math.sqrt(abs(C[1, 1]) + _TINY):
        l21 = (C[2, 1] - l20 * l10) / l11
    else:
        l21 = 0.0
    l22 = math.sqrt(max(C[2, 2] - l20 * l20 - l21 * l21, 0.0))
    L[0, 0], L[0, 1], L[0, 2] = l00, 0.0, 0.0
    L[1, 0], L[1, 1], L[1, 2] = l10, l11, 0.0
    L[2, 0], L[2, 1], L[2, 2] = l20, l21, l22


@njit
def _sample_factor_row(x, F, xi, xo):
    """x⁺ = x̄ + F ξ with a given lower factor F (the stacked fold's), heading wrapped."""
    xo[0] = x[0] + ((F[0, 0] * xi[0] + F[0, 1] * xi[1]) + F[0, 2] * xi[2])
    xo[1] = x[1] + ((F[1, 0] * xi[0] + F[1, 1] * xi[1]) + F[1, 2] * xi[2])
    xo[2] = _wrap(x[2] + ((F[2, 0] * xi[0] + F[2, 1] * xi[1]) + F[2, 2] * xi[2]))


@njit
def _stacked_row(x, C, means_p, covs_p, slots, z, R, xo, F):
    """The stacked proposal of one particle (``filter.proposal_fold = 'stacked'``): every
    associated range-bearing observation linearised about the prior (x̄, P = T Tᵀ), the 3 × 3
    information A = Tᵀ (Σ_k H_xᵀ D⁻¹ H_x) T, b = Tᵀ Σ_k H_xᵀ D⁻¹ ν with D = H_m Σ H_mᵀ + R
    (``fastslam2._rb_stacked_info``) and the closed-form update through M = I + A = G Gᵀ
    (``sigma_points.stacked_solve``, eqs. 27–29, 36 for the stacked vector).

    Args:
        x: (3,) prior mean; C: (3, 3) prior covariance; means_p (L, 2), covs_p (L, 2, 2): the
        particle's landmarks; slots: (M,) slot per observation (< 0: not associated); z: (M, 2);
        R: (M, 2, 2); xo: (3,) output mean; F: (3, 3) output lower factor of P⁺ = F Fᵀ.
    Returns:
        log N(ν; 0, S) of the stacked innovation (0 without associated observations).
    """
    T = np.empty((3, 3))
    _chol3_row(C, T)
    x0, x1, x2 = x[0], x[1], x[2]
    a00 = a01 = a02 = m11 = a12 = a22 = 0.0
    b0 = mb1 = mb2 = quad0 = 0.0
    logdetD = 0.0
    n_obs = 0.0
    for j in range(slots.shape[0]):
        sl = slots[j]
        if sl < 0:
            continue
        dx = means_p[sl, 0] - x0
        dy = means_p[sl, 1] - x1
        r = math.hypot(dx, dy)
        c = dx / r
        s = dy / r
        sr = s / r
        cr = c / r
        s00, s01, s11 = covs_p[sl, 0, 0], covs_p[sl, 0, 1], covs_p[sl, 1, 1]
        t0 = c * s00 + s * s01
        t1 = c * s01 + s * s11
        u0 = cr * s01 - sr * s00
        u1 = cr * s11 - sr * s01
        D00 = t0 * c + t1 * s + R[j, 0, 0]
        D01 = cr * t1 - sr * t0 + R[j, 0, 1]
        D11 = cr * u1 - sr * u0 + R[j, 1, 1]
        det = D00 * D11 - D01 * D01
        idet = 1.0 / det
        logdetD += math.log(det)
        n_obs += 1.0
        i00 = D11 * idet
        i01 = -D01 * idet
        i11 = D00 * idet
        nu0 = z[j, 0] - r
        nu1 = _wrap(z[j, 1] - math.atan2(dy, dx) + x2)
        g00 = i01 * sr - i00 * c
        g01 = -(i00 * s + i01 * cr)
        g10 = i11 * sr - i01 * c
        g11 = -(i01 * s + i11 * cr)
        e0 = i00 * nu0 + i01 * nu1
        e1 = i01 * nu0 + i11 * nu1
        a00 += sr * g10 - c * g00
        a01 += sr * g11 - c * g01
        a02 += c * i01 - sr * i11
        m11 += s * g01 + cr * g11
        a12 += s * i01 + cr * i11
        a22 += i11
        b0 += sr * e1 - c * e0
        mb1 += s * e0 + cr * e1
        mb2 += e1
        quad0 += nu0 * e0 + nu1 * e1
    Ap = np.empty((3, 3))
    Ap[0, 0] = a00
    Ap[0, 1] = Ap[1, 0] = a01
    Ap[0, 2] = Ap[2, 0] = a02
    Ap[1, 1] = -m11
    Ap[1, 2] = Ap[2, 1] = a12
    Ap[2, 2] = a22
    bp0, bp1, bp2 = b0, -mb1, -mb2
    Tm = np.empty((3, 3))                      # Tᵀ Ap
    for i in range(3):
        for l in range(3):
            Tm[i, l] = (T[0, i] * Ap[0, l] + T[1, i] * Ap[1, l]) + T[2, i] * Ap[2, l]
    A = np.empty((3, 3))                       # Tᵀ Ap T
    for i in range(3):
        for k in range(3):
            A[i, k] = (Tm[i, 0] * T[0, k] + Tm[i, 1] * T[1, k]) + Tm[i, 2] * T[2, k]
    bv0 = (T[0, 0] * bp0 + T[1, 0] * bp1) + T[2, 0] * bp2
    bv1 = (T[0, 1] * bp0 + T[1, 1] * bp1) + T[2, 1] * bp2
    bv2 = (T[0, 2] * bp0 + T[1, 2] * bp1) + T[2, 2] * bp2
    # M = I + A = G Gᵀ, G upper (stacked_solve's closed form, q = 3)
    f = math.sqrt(A[2, 2] + 1.0)
    e = A[1, 2] / f
    cc = A[0, 2] / f
    d = math.sqrt((A[1, 1] + 1.0) - e * e)
    bb = (A[0, 1] - cc * e) / d
    a = math.sqrt((A[0, 0] + 1.0) - cc * cc - bb * bb)
    ia, id_, if_ = 1.0 / a, 1.0 / d, 1.0 / f
    y2 = bv2 * if_
    y1 = (bv1 - e * y2) * id_
    y0 = (bv0 - bb * y1 - cc * y2) * ia
    g00, g10, g20 = ia, -bb * ia * id_, (bb * e - cc * d) * ia * id_ * if_
    g11, g21, g22 = id_, -e * id_ * if_, if_
    for i in range(3):                         # F = T (G⁻¹)ᵀ, lower
        F[i, 0] = (T[i, 0] * g00 + T[i, 1] * g10) + T[i, 2] * g20
        F[i, 1] = (T[i, 0] * 0.0 + T[i, 1] * g11) + T[i, 2] * g21
        F[i, 2] = (T[i, 0] * 0.0 + T[i, 1] * 0.0) + T[i, 2] * g22
    logdetM = 2.0 * math.log(a * d * f)
    xo[0] = x0 + ((F[0, 0] * y0 + F[0, 1] * y1) + F[0, 2] * y2)
    xo[1] = x1 + ((F[1, 0] * y0 + F[1, 1] * y1) + F[1, 2] * y2)
    xo[2] = _wrap(x2 + ((F[2, 0] * y0 + F[2, 1] * y1) + F[2, 2] * y2))
    quad = quad0 - ((y0 * y0 + y1 * y1) + y2 * y2)
    return -0.5 * quad - n_obs * _LOG_2PI - 0.5 * (logdetD + logdetM)


@njit
def observe_known_rb(xbar, Pc, means, covs, active, kind, ids, seen, missed, extents, z, R,
                     obs_ids, obs_kind, xi, log_w, proposal, point_kind, stacked):
    """The known-association observation step for range-bearing points, all particles.

    In the order of ``ParticleFilter._observe``: the slot of each observation's id per particle
    (``known_slots``); with ``proposal`` (FastSLAM 2.0) the proposal over the associated
    observations — the sequential fold (eqs. 27–29, each weight factor of eq. 36 before its own
    update, added to ``log_w[p]``), or with ``stacked`` and more than one associated observation
    column the stacked fold (``_stacked_row``; a particle without associated observations keeps
    its prior) — and the sample x = x̄ + F ξ (F the semi-definite Cholesky of the proposal
    covariance; the stacked fold's own factor when every particle was updated, as the reference's
    sampler); without ``proposal`` (FastSLAM 1.0) the pose is x̄ and the weight is the sum of the
    landmark updates' factors. Then the EKF landmark updates with the sampled pose (eqs. 30–35,
    seen += 1) and, for ids the particle has not met, new landmarks in the particle's free slots
    in increasing slot order (``allocate_slots``; μ = g(x, z), Σ = sym(G_z R G_zᵀ), seen 1,
    missed 0, extents NaN). Landmark arrays and ``log_w`` are modified in place (the caller's
    private copy); the caller has ensured M free slots per particle (``ensure_free``).

    Args:
        xbar: (P, 3) predicted means; Pc: (P, 3, 3) predicted covariances;
        means (P, L, 2), covs (P, L, 2, 2), active (P, L), kind (P, L) int8, ids (P, L) int64,
        seen (P, L) int32, missed (P, L) int32, extents (P, L, 2): the landmark set;
        z: (M, 2), R: (M, 2, 2), obs_ids: (M,) int64, obs_kind: (M,) int8: the observations;
        xi: (P, 3) standard normals for the sampler (ignored without ``proposal``);
        log_w: (P,) log weights; proposal: FastSLAM 2.0 (True) or 1.0 (False);
        point_kind: the ``LandmarkKind.POINT`` value; stacked: ``proposal_fold == 'stacked'``.
    Returns:
        poses (P, 3), associated count (P,), new-landmark count (P,); an observation id repeated
        within the step (which the reference's batched scatter resolves differently) returns at
        once with associated count[0] = −1 and nothing modified.
    """
    P, L = active.shape
    M = z.shape[0]
    poses = np.empty((P, 3))
    n_has = np.zeros(P, np.int64)
    n_new = np.zeros(P, np.int64)
    for j in range(M):                  # ids distinct within the step (mutual exclusion)
        for i in range(j):
            if obs_ids[j] >= 0 and obs_ids[i] == obs_ids[j] and obs_kind[i] == obs_kind[j]:
                n_has[0] = -1           # nothing modified: the caller takes the reference path
                return poses, n_has, n_new
    slots = np.empty((P, M), np.intp)
    col = np.zeros(M, np.bool_)
    for p in range(P):
        for j in range(M):
            if obs_ids[j] < 0:
                slots[p, j] = IGNORE
                continue
            s = NEW
            for l in range(L):
                if active[p, l] and ids[p, l] == obs_ids[j] and kind[p, l] == obs_kind[j]:
                    s = l
                    break
            slots[p, j] = s
            if s >= 0:
                col[j] = True
    if proposal:
        x = np.empty(3)
        C = np.empty((3, 3))
        ncol = 0
        for j in range(M):
            if col[j]:
                ncol += 1
        if stacked and ncol > 1:
            xs = np.empty((P, 3))
            Fs = np.empty((P, 3, 3))
            some = np.zeros(P, np.bool_)
            for p in range(P):
                for j in range(M):
                    if slots[p, j] >= 0:
                        some[p] = True
                log_w[p] += _stacked_row(xbar[p], Pc[p], means[p], covs[p], slots[p], z, R, xs[p], Fs[p])
            every = True
            for p in range(P):
                if not some[p]:
                    every = False
            for p in range(P):
                if every:
                    _sample_factor_row(xs[p], Fs[p], xi[p], poses[p])
                elif some[p]:                   # the reference samples with psd_sqrt3(F Fᵀ) then
                    for i in range(3):
                        for k in range(3):
                            C[i, k] = (Fs[p, i, 0] * Fs[p, k, 0] + Fs[p, i, 1] * Fs[p, k, 1]) \
                                + Fs[p, i, 2] * Fs[p, k, 2]
                    _sample_row(xs[p], C, xi[p], poses[p])
                else:
                    _sample_row(xbar[p], Pc[p], xi[p], poses[p])
        else:
            for p in range(P):
                for i in range(3):
                    x[i] = xbar[p, i]
                    for k in range(3):
                        C[i, k] = Pc[p, i, k]
                for j in range(M):
                    s = slots[p, j]
                    if s < 0:
                        continue
                    log_w[p] += _proposal_row(x, C, means[p, s, 0], means[p, s, 1], covs[p, s, 0, 0],
                                              covs[p, s, 0, 1], covs[p, s, 1, 1], z[j, 0], z[j, 1],
                                              R[j, 0, 0], R[j, 0, 1], R[j, 1, 1], x, C)
                _sample_row(x, C, xi[p], poses[p])
    else:
        for p in range(P):
            for i in range(3):
                poses[p, i] = xbar[p, i]
    for p in range(P):
        p0, p1, p2 = poses[p, 0], poses[p, 1], poses[p, 2]
        acc = 0.0
        free = 0
        for j in range(M):
            s = slots[p, j]
            if s >= 0:
                ll = _landmark_row(p0, p1, p2, means[p, s], covs[p, s], z[j, 0], z[j, 1],
                                   R[j, 0, 0], R[j, 0, 1], R[j, 1, 1], means[p, s], covs[p, s])
                acc += ll
                seen[p, s] += 1
                n_has[p] += 1
            elif s == NEW:
                while active[p, free]:
                    free += 1
                _init_row(p0, p1, p2, z[j, 0], z[j, 1], R[j], means[p, free], covs[p, free])
                active[p, free] = True
                kind[p, free] = point_kind
                ids[p, free] = obs_ids[j]
                seen[p, free] = 1
                missed[p, free] = 0
                extents[p, free, 0] = math.nan
                extents[p, free, 1] = math.nan
                n_new[p] += 1
        if not proposal:
            log_w[p] += acc
    return poses, n_has, n_new
