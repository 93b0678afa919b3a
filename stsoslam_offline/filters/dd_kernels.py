"""Compiled (numba) kernels of the sigma-point filters' hooks (``filter.kernels = 'numba'``).

The same equations as the numpy reference in ``framework.SigmaPointParticleFilter``,
``sigma_points`` and ``stsoslam.STSOSLAM._fading``, evaluated row by row (one row = one particle
or one (particle, observation) pair) with explicit 2×2 / 3×3 arithmetic, so that numpy's per-call
overhead on (30, ...) arrays disappears. Each step of the reference is reproduced in the same
order of operations (points, deviations, wrapping, weights, products, the semi-definite Cholesky
of the Gram matrix that ``triag`` uses), so the factors agree with the reference's, not only
their products; the remaining differences are the summation order inside numpy's matrix
products (≈ 1e-16 relative; the tests ask for 1e-12).

Kernels (h the Stirling step, ``order`` 1 = DD1, 2 = DD2; ``code`` the observation model:
``POINT`` range-bearing, ``LINE`` Hessian line, as ``models.observation``):

- ``innovation_rows``: eqs. 18–21, ẑ, P_zzˣ, P_zzᵐ of the pose ⊕ landmark set (N = 5, 11 points);
- ``proposal_rows`` / ``sequential_fold``: eqs. 18–29 and 36 (square-root gain and factor update,
  ν wrapped, the Gaussian log-likelihood before the update); the fold folds a step's confirmed
  observations in one after another (``filter.proposal_fold = 'sequential'``);
- ``landmark_update_rows``: eqs. 30–35 (landmark-only set, N = 2, 5 points);
- ``landmark_init_rows``: μ = g(x, z), Σ the DD covariance of g(x, z + v) (N = 2);
- ``fading_sums``: STSOSLAM's strong-tracking sums (eqs. 6–10: Σ εᵀε, Σ β tr(R + P_zzᵐ),
  Σ tr P_zzˣ, Σ tr S, Σ 2‖S‖²_F per particle over its confirmed observations);
- ``predict_odometry``: eqs. 11–16 for the odometry model's (composed) motion, the augmented
  set [x; v₁ … v_k] through x ⊕ (u + v) (k = 1) or ``OdometryModel.compose_steps`` (k > 1).

Every kernel takes C-contiguous float64 arrays (``np.ascontiguousarray`` at the boundary, in
``framework``), int64 codes and bool masks, so each compiles one signature. Division follows
numpy's error model (IEEE inf / NaN, no exception), as the reference does under ``errstate``.
"""
from __future__ import annotations

import math

import numpy as np

from stsoslam_offline.jit import njit

__all__ = ['POINT', 'LINE', 'innovation_rows', 'proposal_rows', 'sequential_fold',
           'landmark_update_rows', 'landmark_init_rows', 'fading_sums', 'predict_odometry']

POINT = 0       # RangeBearingModel: z = (range, bearing), m = (x, y)
LINE = 1        # LineModel: z = (ρ', α'), m = (ρ, α)

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_LOG_2PI = math.log(2.0 * math.pi)
_TINY = 1e-300          # as sigma_points._TINY

_jit = njit(error_model='numpy')


# --------------------------------------------------------------------------- scalar helpers

@_jit
def _wrap(a):
    """(a + π) mod 2π − π (numba's float ``%`` has the sign rule of Python's and numpy's)."""
    t = a + _PI
    if t >= 0.0 and t < _TWO_PI:        # fmod(t, 2π) = t exactly here: the same value, no fmod
        return t - _PI
    return t % _TWO_PI - _PI


@_jit
def _nmax0(a):
    """np.maximum(a, 0.0) for a scalar (NaN propagates)."""
    return a if (a >= 0.0 or a != a) else 0.0


@_jit
def _log(a):
    """np.log for a scalar: −inf at 0, NaN below."""
    if a > 0.0:
        return math.log(a)
    if a == 0.0:
        return -math.inf
    return math.nan


@_jit
def _h(code, px, py, pt, m0, m1):
    """Observation model h (``RangeBearingModel.h`` / ``LineModel.h``) for one pose and landmark."""
    if code == POINT:
        dx = m0 - px
        dy = m1 - py
        return math.hypot(dx, dy), _wrap(math.atan2(dy, dx) - pt)
    ca = math.cos(m1)
    sa = math.sin(m1)
    rho = m0 - (px * ca + py * sa)
    al = m1 - pt
    if rho < 0.0:
        return abs(rho), _wrap(al + _PI)
    return abs(rho), _wrap(al + 0.0)


@_jit
def _h_line_cs(px, py, pt, m0, m1, ca, sa):
    """``LineModel.h`` with cos α, sin α of the landmark at hand (the same values as ``_h``)."""
    rho = m0 - (px * ca + py * sa)
    al = m1 - pt
    if rho < 0.0:
        return abs(rho), _wrap(al + _PI)
    return abs(rho), _wrap(al + 0.0)


@_jit
def _g(code, px, py, pt, z0, z1):
    """Inverse model g (``normalise=False``) for one pose and observation."""
    if code == POINT:
        a = pt + z1
        return px + z0 * math.cos(a), py + z0 * math.sin(a)
    al = pt + z1
    rho = z0 + px * math.cos(al) + py * math.sin(al)
    return rho, _wrap(al)


@_jit
def _chol2(c00, c10, c11):
    """``sigma_points.chol2`` of one symmetric PSD 2×2: (l00, l10, l11)."""
    a = math.sqrt(_nmax0(c00) + _TINY)
    b = c10 / a
    l11 = math.sqrt(_nmax0(c11 - b * b))
    return (a if a > 1e-140 else 0.0), b, l11


@_jit
def _psd_sqrt3(C, L):
    """``sigma_points.psd_sqrt3`` of one symmetric PSD 3×3 ``C`` into ``L`` (lower part read)."""
    l00 = math.sqrt(_nmax0(C[0, 0]) + _TINY)
    ok0 = l00 > 1e-140
    l10 = C[1, 0] / l00 if ok0 else 0.0
    l20 = C[2, 0] / l00 if ok0 else 0.0
    l11 = math.sqrt(_nmax0(C[1, 1] - l10 * l10))
    ok = l11 > 1e-12 * math.sqrt(abs(C[1, 1]) + _TINY)
    l21 = (C[2, 1] - l20 * l10) / l11 if ok else 0.0
    l22 = math.sqrt(_nmax0(C[2, 2] - l20 * l20 - l21 * l21))
    L[0, 0] = l00 if ok0 else 0.0
    L[0, 1] = 0.0
    L[0, 2] = 0.0
    L[1, 0] = l10
    L[1, 1] = l11
    L[1, 2] = 0.0
    L[2, 0] = l20
    L[2, 1] = l21
    L[2, 2] = l22


@_jit
def _weights(N, h):
    """(wᵢᵐ, √wᶜ¹, √wᶜ²) of eq. 17 (``sigma_points.dd_weights``)."""
    h2 = h * h
    return 1.0 / (2.0 * h2), math.sqrt(1.0 / (4.0 * h2)), math.sqrt((h2 - 1.0) / (4.0 * h2 * h2))


@_jit
def _moments(Z, N, order, h, ang0, ang1, Y1, Y2):
    """``sigma_points.dd_moments`` of 2-D outputs ``Z`` (2N+1, 2) into Y1, Y2 (2, N); the mean.

    ``ang0`` / ``ang1``: whether output component 0 / 1 is an angle (wrapped deviations)."""
    wim, s1, s2 = _weights(N, h)
    sum0 = 0.0
    sum1 = 0.0
    for c in range(N):
        dp0 = Z[1 + c, 0] - Z[0, 0]
        dp1 = Z[1 + c, 1] - Z[0, 1]
        dm0 = Z[1 + N + c, 0] - Z[0, 0]
        dm1 = Z[1 + N + c, 1] - Z[0, 1]
        if ang0:
            dp0 = _wrap(dp0)
            dm0 = _wrap(dm0)
        if ang1:
            dp1 = _wrap(dp1)
            dm1 = _wrap(dm1)
        Y1[0, c] = s1 * (dp0 - dm0)
        Y1[1, c] = s1 * (dp1 - dm1)
        if order != 1:
            t0 = dp0 + dm0
            t1 = dp1 + dm1
            sum0 = t0 if c == 0 else sum0 + t0
            sum1 = t1 if c == 0 else sum1 + t1
            Y2[0, c] = s2 * t0
            Y2[1, c] = s2 * t1
    if order == 1:
        return Z[0, 0], Z[0, 1]
    m0 = Z[0, 0] + wim * sum0
    m1 = Z[0, 1] + wim * sum1
    if ang0:
        m0 = _wrap(m0)
    if ang1:
        m1 = _wrap(m1)
    return m0, m1


@_jit
def _joint_moments(code, order, h, x, S, m, Sig, Z, Y1, Y2):
    """DD moments of h over the pose ⊕ landmark set (N = 5, 11 points; ``joint_points``,
    eqs. 18–20): fills Y1, Y2 (2, 5) (columns: 3 pose, 2 landmark directions); returns ẑ.

    Point i: 0 the centre; 1–3 / 6–8 the pose ± h S[:, i] (the landmark at its mean); 4–5 /
    9–10 the landmark ± h chol(Σ)[:, i] (the pose at its mean)."""
    l00, l10, l11 = _chol2(Sig[0, 0], Sig[1, 0], Sig[1, 1])
    ca = math.cos(m[1])         # lines: cos α, sin α of the points with the landmark at its mean
    sa = math.sin(m[1])
    for i in range(11):
        p0 = x[0]
        p1 = x[1]
        p2 = x[2]
        q0 = m[0]
        q1 = m[1]
        if i != 0:
            j = (i - 1) % 5                      # direction
            if j < 3:
                a0 = h * S[0, j]
                a1 = h * S[1, j]
                a2 = h * S[2, j]
                if i <= 5:
                    p0 = p0 + a0
                    p1 = p1 + a1
                    p2 = p2 + a2
                else:
                    p0 = p0 - a0
                    p1 = p1 - a1
                    p2 = p2 - a2
            else:
                b0 = h * (l00 if j == 3 else 0.0)
                b1 = h * (l10 if j == 3 else l11)
                if i <= 5:
                    q0 = q0 + b0
                    q1 = q1 + b1
                else:
                    q0 = q0 - b0
                    q1 = q1 - b1
        if code == LINE and q1 == m[1]:
            Z[i, 0], Z[i, 1] = _h_line_cs(p0, p1, p2, q0, q1, ca, sa)
        else:
            Z[i, 0], Z[i, 1] = _h(code, p0, p1, p2, q0, q1)
    return _moments(Z, 5, order, h, False, True, Y1, Y2)


@_jit
def _gauss_ll(n0, n1, i00, i01, i10, i11, s00, s01, s10, s11):
    """``framework.gauss_loglik`` for one 2-D innovation (eq. 36)."""
    q = i00 * n0 * n0 + (i01 + i10) * n0 * n1 + i11 * n1 * n1
    det = s00 * s11 - s01 * s10
    return -0.5 * q - _LOG_2PI - 0.5 * _log(det)


@_jit
def _sr_update(n, Sx, X1, Zo, q, K, A, C):
    """``sigma_points.sr_measurement_update`` for one row: state factor Sx (n, n), state-direction
    columns X1 (2, n), other columns Zo (2, q). Fills K (n, 2) and the Gram matrix C = A Aᵀ
    (n, n) of A = [Sx − K X1, K Zo] (scratch A (n, n + q)); returns Szz and Szz⁻¹ entries."""
    a00 = 0.0
    a01 = 0.0
    a11 = 0.0
    for c in range(n):
        a00 += X1[0, c] * X1[0, c]
        a01 += X1[0, c] * X1[1, c]
        a11 += X1[1, c] * X1[1, c]
    b00 = 0.0
    b01 = 0.0
    b11 = 0.0
    for c in range(q):
        b00 += Zo[0, c] * Zo[0, c]
        b01 += Zo[0, c] * Zo[1, c]
        b11 += Zo[1, c] * Zo[1, c]
    s00 = a00 + b00
    s01 = a01 + b01
    s10 = s01
    s11 = a11 + b11
    d = s00 * s11 - s01 * s10
    i00 = s11 / d
    i11 = s00 / d
    i01 = -s01 / d
    i10 = -s10 / d
    for i in range(n):
        p0 = 0.0
        p1 = 0.0
        for c in range(n):
            p0 += Sx[i, c] * X1[0, c]
            p1 += Sx[i, c] * X1[1, c]
        K[i, 0] = p0 * i00 + p1 * i10
        K[i, 1] = p0 * i01 + p1 * i11
    for i in range(n):
        k0 = K[i, 0]
        k1 = K[i, 1]
        for c in range(n):
            A[i, c] = Sx[i, c] - (k0 * X1[0, c] + k1 * X1[1, c])
        for c in range(q):
            A[i, n + c] = k0 * Zo[0, c] + k1 * Zo[1, c]
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for c in range(n + q):
                acc += A[i, c] * A[j, c]
            C[i, j] = acc
            C[j, i] = acc
    return s00, s01, s10, s11, i00, i01, i10, i11


@_jit
def _other_columns(order, Y1, Y2, n, Rs, Zo):
    """``sigma_points.other_columns``: Zo = [Y1[:, n:], Y2 (all), chol R]; returns q."""
    N = 5 if n == 3 else 2
    q = 0
    for c in range(n, N):
        Zo[0, q] = Y1[0, c]
        Zo[1, q] = Y1[1, c]
        q += 1
    if order != 1:
        for c in range(N):
            Zo[0, q] = Y2[0, c]
            Zo[1, q] = Y2[1, c]
            q += 1
    for c in range(2):
        Zo[0, q] = Rs[0, c]
        Zo[1, q] = Rs[1, c]
        q += 1
    return q


@_jit
def _proposal_row(code, order, h, x, S, m, Sig, z, Rs, x_out, S_out, Z, Y1, Y2, X1, Zo, K, A, C):
    """``SigmaPointParticleFilter._proposal_update`` for one row (eqs. 18–29, 36): writes x⁺, S⁺,
    returns the log-likelihood before the update."""
    zh0, zh1 = _joint_moments(code, order, h, x, S, m, Sig, Z, Y1, Y2)
    for c in range(3):
        X1[0, c] = Y1[0, c]
        X1[1, c] = Y1[1, c]
    q = _other_columns(order, Y1, Y2, 3, Rs, Zo)
    s00, s01, s10, s11, i00, i01, i10, i11 = _sr_update(3, S, X1, Zo, q, K, A, C)
    _psd_sqrt3(C, S_out)
    n0 = z[0] - zh0
    n1 = _wrap(z[1] - zh1)
    for i in range(3):
        x_out[i] = x[i] + (K[i, 0] * n0 + K[i, 1] * n1)
    x_out[2] = _wrap(x_out[2])
    return _gauss_ll(n0, n1, i00, i01, i10, i11, s00, s01, s10, s11)


# --------------------------------------------------------------------------- public kernels

@_jit
def innovation_rows(code, order, h, xbar, S, mu, Sig):
    """``SigmaPointParticleFilter._innovation`` row by row (eqs. 18–21).

    Args:
        code: POINT or LINE; order: 1 or 2; h: Stirling step.
        xbar: (n, 3) pose means; S: (n, 3, 3) pose factors; mu: (n, 2) landmarks; Sig: (n, 2, 2).
    Returns:
        ẑ (n, 2), P_zzˣ (n, 2, 2), P_zzᵐ (n, 2, 2).
    """
    n = xbar.shape[0]
    zh = np.empty((n, 2))
    Pzx = np.empty((n, 2, 2))
    Pzm = np.empty((n, 2, 2))
    Z = np.empty((11, 2))
    Y1 = np.empty((2, 5))
    Y2 = np.zeros((2, 5))
    for r in range(n):
        zh[r, 0], zh[r, 1] = _joint_moments(code, order, h, xbar[r], S[r], mu[r], Sig[r], Z, Y1, Y2)
        for a in range(2):
            for b in range(2):
                px = 0.0
                for c in range(3):
                    px += Y1[a, c] * Y1[b, c]
                pm = 0.0
                for c in range(3, 5):
                    pm += Y1[a, c] * Y1[b, c]
                if order != 1:
                    qx = 0.0
                    for c in range(3):
                        qx += Y2[a, c] * Y2[b, c]
                    qm = 0.0
                    for c in range(3, 5):
                        qm += Y2[a, c] * Y2[b, c]
                    px = px + qx
                    pm = pm + qm
                Pzx[r, a, b] = px
                Pzm[r, a, b] = pm
    return zh, Pzx, Pzm


@_jit
def proposal_rows(code, order, h, xbar, S, mu, Sig, z, Rs):
    """``SigmaPointParticleFilter._proposal_update`` row by row (eqs. 18–29, 36).

    Args:
        xbar: (n, 3); S: (n, 3, 3); mu: (n, 2); Sig: (n, 2, 2); z: (n, 2); Rs: (n, 2, 2) chol R.
    Returns:
        x⁺ (n, 3) (heading wrapped), S⁺ (n, 3, 3) lower, log-likelihood (n,) before the update.
    """
    n = xbar.shape[0]
    x_out = np.empty((n, 3))
    S_out = np.empty((n, 3, 3))
    ll = np.empty(n)
    Z = np.empty((11, 2))
    Y1 = np.empty((2, 5))
    Y2 = np.zeros((2, 5))
    X1 = np.empty((2, 3))
    Zo = np.empty((2, 9))
    K = np.empty((3, 2))
    A = np.empty((3, 12))
    C = np.empty((3, 3))
    for r in range(n):
        ll[r] = _proposal_row(code, order, h, xbar[r], S[r], mu[r], Sig[r], z[r], Rs[r],
                              x_out[r], S_out[r], Z, Y1, Y2, X1, Zo, K, A, C)
    return x_out, S_out, ll


@_jit
def sequential_fold(codes, order, h, xbar, S, means, covs, slot, confirmed, z, Rs, log_w):
    """``ParticleFilter._sequential_proposal`` for the sigma-point hooks: each particle folds its
    confirmed observations in, in observation order, each about the posterior of the earlier
    ones, adding each factor of eq. 36 (before its own update) to ``log_w`` in place.

    Args:
        codes: (M,) int64 model code per observation; order, h as above.
        xbar: (P, 3) prior means; S: (P, 3, 3) prior factors.
        means: (P, L, 2), covs: (P, L, 2, 2) landmark tables; slot: (P, M) int64 slots.
        confirmed: (P, M) bool, which pairs enter.
        z: (M, 2) observations; Rs: (M, 2, 2) chol R.
        log_w: (P,) log weights (updated in place).
    Returns:
        x⁺ (P, 3), S⁺ (P, 3, 3) (the prior where a particle has no confirmed observation).
    """
    P = xbar.shape[0]
    M = z.shape[0]
    x_cur = xbar.copy()
    S_cur = S.copy()
    x_new = np.empty(3)
    S_new = np.empty((3, 3))
    Z = np.empty((11, 2))
    Y1 = np.empty((2, 5))
    Y2 = np.zeros((2, 5))
    X1 = np.empty((2, 3))
    Zo = np.empty((2, 9))
    K = np.empty((3, 2))
    A = np.empty((3, 12))
    C = np.empty((3, 3))
    for p in range(P):
        for j in range(M):
            if not confirmed[p, j]:
                continue
            s = slot[p, j]
            ll = _proposal_row(codes[j], order, h, x_cur[p], S_cur[p], means[p, s], covs[p, s],
                               z[j], Rs[j], x_new, S_new, Z, Y1, Y2, X1, Zo, K, A, C)
            log_w[p] += ll
            for i in range(3):
                x_cur[p, i] = x_new[i]
                for c in range(3):
                    S_cur[p, i, c] = S_new[i, c]
    return x_cur, S_cur


@_jit
def landmark_update_rows(code, order, h, pose, mu, Sig, z, Rs):
    """``SigmaPointParticleFilter._landmark_update`` row by row (eqs. 30–35, N = 2, 5 points).

    Args:
        pose: (n, 3) fixed poses; mu: (n, 2); Sig: (n, 2, 2); z: (n, 2); Rs: (n, 2, 2) chol R.
    Returns:
        μ⁺ (n, 2) (α wrapped for lines), Σ⁺ (n, 2, 2) = S⁺S⁺ᵀ, log-likelihood (n,) before the update.
    """
    n = pose.shape[0]
    mu_out = np.empty((n, 2))
    Sig_out = np.empty((n, 2, 2))
    ll = np.empty(n)
    Z = np.empty((5, 2))
    Y1 = np.empty((2, 2))
    Y2 = np.zeros((2, 2))
    Sm = np.empty((2, 2))
    Zo = np.empty((2, 4))
    K = np.empty((2, 2))
    A = np.empty((2, 6))
    C = np.empty((2, 2))
    for r in range(n):
        px, py, pt = pose[r, 0], pose[r, 1], pose[r, 2]
        m0, m1 = mu[r, 0], mu[r, 1]
        l00, l10, l11 = _chol2(Sig[r, 0, 0], Sig[r, 1, 0], Sig[r, 1, 1])
        Sm[0, 0] = l00
        Sm[0, 1] = 0.0
        Sm[1, 0] = l10
        Sm[1, 1] = l11
        Z[0, 0], Z[0, 1] = _h(code, px, py, pt, m0, m1)
        for c in range(2):
            a0 = h * Sm[0, c]
            a1 = h * Sm[1, c]
            Z[1 + c, 0], Z[1 + c, 1] = _h(code, px, py, pt, m0 + a0, m1 + a1)
            Z[3 + c, 0], Z[3 + c, 1] = _h(code, px, py, pt, m0 - a0, m1 - a1)
        zh0, zh1 = _moments(Z, 2, order, h, False, True, Y1, Y2)
        q = _other_columns(order, Y1, Y2, 2, Rs[r], Zo)
        s00, s01, s10, s11, i00, i01, i10, i11 = _sr_update(2, Sm, Y1, Zo, q, K, A, C)
        f00, f10, f11 = _chol2(C[0, 0], C[1, 0], C[1, 1])
        n0 = z[r, 0] - zh0
        n1 = _wrap(z[r, 1] - zh1)
        mu_out[r, 0] = m0 + (K[0, 0] * n0 + K[0, 1] * n1)
        u1 = m1 + (K[1, 0] * n0 + K[1, 1] * n1)
        mu_out[r, 1] = u1 if code == POINT else _wrap(u1)
        # Σ⁺ = S⁺S⁺ᵀ with S⁺ = [[f00, 0], [f10, f11]]
        Sig_out[r, 0, 0] = f00 * f00 + 0.0 * 0.0
        Sig_out[r, 0, 1] = f00 * f10 + 0.0 * f11
        Sig_out[r, 1, 0] = f10 * f00 + f11 * 0.0
        Sig_out[r, 1, 1] = f10 * f10 + f11 * f11
        ll[r] = _gauss_ll(n0, n1, i00, i01, i10, i11, s00, s01, s10, s11)
    return mu_out, Sig_out, ll


@_jit
def landmark_init_rows(code, order, h, pose, z, R):
    """``SigmaPointParticleFilter._landmark_init`` row by row: μ = g(x, z) and Σ = sym of the DD
    covariance of g(x, z + v), v ~ N(0, R) (N = 2, 5 points; g on the unnormalised branch).

    Args:
        pose: (n, 3); z: (n, 2); R: (n, 2, 2) observation noise.
    Returns:
        μ (n, 2), Σ (n, 2, 2).
    """
    n = pose.shape[0]
    mu_out = np.empty((n, 2))
    Sig_out = np.empty((n, 2, 2))
    G = np.empty((5, 2))
    Y1 = np.empty((2, 2))
    Y2 = np.zeros((2, 2))
    for r in range(n):
        px, py, pt = pose[r, 0], pose[r, 1], pose[r, 2]
        z0, z1 = z[r, 0], z[r, 1]
        l00, l10, l11 = _chol2(R[r, 0, 0], R[r, 1, 0], R[r, 1, 1])
        G[0, 0], G[0, 1] = _g(code, px, py, pt, z0, z1)
        a0 = h * l00
        a1 = h * l10
        G[1, 0], G[1, 1] = _g(code, px, py, pt, z0 + a0, z1 + a1)
        G[3, 0], G[3, 1] = _g(code, px, py, pt, z0 - a0, z1 - a1)
        b0 = h * 0.0
        b1 = h * l11
        G[2, 0], G[2, 1] = _g(code, px, py, pt, z0 + b0, z1 + b1)
        G[4, 0], G[4, 1] = _g(code, px, py, pt, z0 - b0, z1 - b1)
        _moments(G, 2, order, h, False, code == LINE, Y1, Y2)
        mu_out[r, 0] = G[0, 0]
        mu_out[r, 1] = G[0, 1]
        c00 = Y1[0, 0] * Y1[0, 0] + Y1[0, 1] * Y1[0, 1]
        c01 = Y1[0, 0] * Y1[1, 0] + Y1[0, 1] * Y1[1, 1]
        c11 = Y1[1, 0] * Y1[1, 0] + Y1[1, 1] * Y1[1, 1]
        if order != 1:
            c00 = c00 + (Y2[0, 0] * Y2[0, 0] + Y2[0, 1] * Y2[0, 1])
            c01 = c01 + (Y2[0, 0] * Y2[1, 0] + Y2[0, 1] * Y2[1, 1])
            c11 = c11 + (Y2[1, 0] * Y2[1, 0] + Y2[1, 1] * Y2[1, 1])
        Sig_out[r, 0, 0] = 0.5 * (c00 + c00)
        Sig_out[r, 0, 1] = 0.5 * (c01 + c01)
        Sig_out[r, 1, 0] = 0.5 * (c01 + c01)
        Sig_out[r, 1, 1] = 0.5 * (c11 + c11)
    return mu_out, Sig_out


@_jit
def fading_sums(codes, groups, order, h, softening, xbar, S, means, covs, slot, confirmed, z, R):
    """STSOSLAM's strong-tracking sums over each particle's confirmed observations
    (``STSOSLAM._fading`` without whitening, eqs. 6–10 and the δ statistics), at the un-faded
    prior: εⱼ = wrap(zⱼ − ẑⱼ), S_j = R + P_zzᵐ + P_zzˣ.

    Args:
        codes: (M,) int64 model code per observation; groups: (G,) int64 the codes present, in
            the order the reference sums its kind groups (increasing kind; with the default
            models a kind's value is its model code).
        order, h: as above; softening: β.
        xbar: (P, 3); S: (P, 3, 3); means (P, L, 2); covs (P, L, 2, 2); slot (P, M) int64;
        confirmed (P, M) bool; z (M, 2); R (M, 2, 2).
    Returns:
        (5, P): Σ εᵀε, Σ β tr(R + P_zzᵐ), Σ tr P_zzˣ, Σ tr S, Σ 2‖S‖²_F (summed per kind group,
        groups in the given order, as the reference).
    """
    P = xbar.shape[0]
    M = z.shape[0]
    out = np.zeros((5, P))
    Z = np.empty((11, 2))
    Y1 = np.empty((2, 5))
    Y2 = np.zeros((2, 5))
    G = groups.shape[0]
    for p in range(P):
        for gi in range(G):
            g = groups[gi]
            a_e2 = 0.0
            a_n = 0.0
            a_m = 0.0
            a_s = 0.0
            a_s2 = 0.0
            for j in range(M):
                if codes[j] != g or not confirmed[p, j]:
                    continue
                s = slot[p, j]
                zh0, zh1 = _joint_moments(g, order, h, xbar[p], S[p], means[p, s], covs[p, s],
                                          Z, Y1, Y2)
                e0 = z[j, 0] - zh0
                e1 = _wrap(z[j, 1] - zh1)
                # P_zzˣ, P_zzᵐ (factor_cov of the pose / landmark columns)
                x00 = 0.0
                x01 = 0.0
                x10 = 0.0
                x11 = 0.0
                m00 = 0.0
                m01 = 0.0
                m10 = 0.0
                m11 = 0.0
                for c in range(3):
                    x00 += Y1[0, c] * Y1[0, c]
                    x01 += Y1[0, c] * Y1[1, c]
                    x11 += Y1[1, c] * Y1[1, c]
                for c in range(3, 5):
                    m00 += Y1[0, c] * Y1[0, c]
                    m01 += Y1[0, c] * Y1[1, c]
                    m11 += Y1[1, c] * Y1[1, c]
                if order != 1:
                    q00 = 0.0
                    q01 = 0.0
                    q11 = 0.0
                    for c in range(3):
                        q00 += Y2[0, c] * Y2[0, c]
                        q01 += Y2[0, c] * Y2[1, c]
                        q11 += Y2[1, c] * Y2[1, c]
                    x00 = x00 + q00
                    x01 = x01 + q01
                    x11 = x11 + q11
                    q00 = 0.0
                    q01 = 0.0
                    q11 = 0.0
                    for c in range(3, 5):
                        q00 += Y2[0, c] * Y2[0, c]
                        q01 += Y2[0, c] * Y2[1, c]
                        q11 += Y2[1, c] * Y2[1, c]
                    m00 = m00 + q00
                    m01 = m01 + q01
                    m11 = m11 + q11
                x10 = x01
                m10 = m01
                r00 = R[j, 0, 0] + m00
                r01 = R[j, 0, 1] + m01
                r10 = R[j, 1, 0] + m10
                r11 = R[j, 1, 1] + m11
                t00 = r00 + x00
                t01 = r01 + x01
                t10 = r10 + x10
                t11 = r11 + x11
                a_e2 += e0 * e0 + e1 * e1
                a_n += softening * (r00 + r11)
                a_m += x00 + x11
                a_s += t00 + t11
                a_s2 += 2.0 * (t00 * t00 + t01 * t01 + t10 * t10 + t11 * t11)
            out[0, p] += a_e2
            out[1, p] += a_n
            out[2, p] += a_m
            out[3, p] += a_s
            out[4, p] += a_s2
    return out


@_jit
def predict_odometry(order, h, poses, S, us, Qs):
    """``SigmaPointParticleFilter._predict_many`` for the odometry model (eqs. 11–16): the
    augmented set [x; v₁ … v_k] (N = 3 + 3k, blkdiag(S, chol Q₁ … chol Q_k)) through
    x ⊕ (u + v) (k = 1: ``OdometryModel.f``) or the closed-form composition
    (``OdometryModel.compose_steps``, k > 1); DD moments (heading differenced with wrapping) and
    S_t|t−1 = triag([Y₁, Y₂]) (the semi-definite Cholesky of the Gram matrix, as ``triag``).

    Args:
        poses: (P, 3); S: (P, 3, 3) factors; us: (k, 3) increments; Qs: (k, 3, 3) chol Q per step.
    Returns:
        mean (P, 3) (heading wrapped), factor (P, 3, 3) lower.
    """
    P = poses.shape[0]
    k = us.shape[0]
    r = 3
    N = 3 + r * k
    n2 = 2 * N + 1
    wim, s1, s2 = _weights(N, h)
    X = np.empty((n2, 3))           # start points of one particle
    V = np.zeros((k, n2, 3))        # noise points (noise_points)
    for i in range(k):
        a = 1 + 3 + r * i
        for e in range(r):
            for c in range(3):
                V[i, a + e, c] = h * Qs[i, c, e]
                V[i, N + a + e, c] = -h * Qs[i, c, e]
    Y = np.empty((n2, 3))
    D = np.empty((3, 2 * N))
    C = np.empty((3, 3))
    mean = np.empty((P, 3))
    S_out = np.empty((P, 3, 3))
    for p in range(P):
        for i in range(n2):
            for c in range(3):
                X[i, c] = poses[p, c]
        for e in range(3):
            for c in range(3):
                hs = h * S[p, c, e]
                X[1 + e, c] = X[1 + e, c] + hs
                X[1 + N + e, c] = X[1 + N + e, c] - hs
        if k == 1:
            for i in range(n2):
                d0 = us[0, 0] + V[0, i, 0]
                d1 = us[0, 1] + V[0, i, 1]
                d2 = us[0, 2] + V[0, i, 2]
                co = math.cos(X[i, 2])
                si = math.sin(X[i, 2])
                Y[i, 0] = X[i, 0] + co * d0 - si * d1
                Y[i, 1] = X[i, 1] + si * d0 + co * d1
                Y[i, 2] = _wrap(X[i, 2] + d2)
        else:
            for i in range(n2):
                before = 0.0
                sx = 0.0
                sy = 0.0
                st = 0.0
                for j in range(k):
                    d0 = us[j, 0] + V[j, i, 0]
                    d1 = us[j, 1] + V[j, i, 1]
                    d2 = us[j, 2] + V[j, i, 2]
                    th = X[i, 2] + before
                    co = math.cos(th)
                    si = math.sin(th)
                    tx = co * d0 - si * d1
                    ty = si * d0 + co * d1
                    sx = tx if j == 0 else sx + tx
                    sy = ty if j == 0 else sy + ty
                    st = d2 if j == 0 else st + d2
                    before = d2 if j == 0 else before + d2
                Y[i, 0] = X[i, 0] + sx
                Y[i, 1] = X[i, 1] + sy
                Y[i, 2] = _wrap(X[i, 2] + st)
        # dd_moments with the heading an angle, then the Gram matrix of [Y₁, Y₂]
        for c in range(3):
            acc = 0.0
            for e in range(N):
                dp = Y[1 + e, c] - Y[0, c]
                dm = Y[1 + N + e, c] - Y[0, c]
                if c == 2:
                    dp = _wrap(dp)
                    dm = _wrap(dm)
                D[c, e] = s1 * (dp - dm)
                if order != 1:
                    t = dp + dm
                    acc = t if e == 0 else acc + t
                    D[c, N + e] = s2 * t
            if order == 1:
                mean[p, c] = Y[0, c]
            else:
                v = Y[0, c] + wim * acc
                mean[p, c] = _wrap(v) if c == 2 else v
        ncol = N if order == 1 else 2 * N
        for i in range(3):
            for j in range(i + 1):
                acc = 0.0
                for c in range(ncol):
                    acc += D[i, c] * D[j, c]
                C[i, j] = acc
                C[j, i] = acc
        _psd_sqrt3(C, S_out[p])
    return mean, S_out
