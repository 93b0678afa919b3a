"""DD1/DD2 moments and the square-root updates (ALGORITHM §2)."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.filters.sigma_points import (augmented_points, chol2, dd_moments, dd_weights,
                                                   factor_cov, inv2, noise_points, other_columns,
                                                   psd_sqrt3, sigma_points, sr_measurement_update,
                                                   triag, triag_qr)
from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.models.motion import CarModel
from stsoslam_offline.models.observation import RangeBearingModel

H = np.sqrt(3.0)


def _rand_cov(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n)


def test_weights_sum_to_one():
    for N in (2, 3, 5, 7):
        w0, wi, _, _ = dd_weights(N, H)
        assert w0 + 2 * N * wi == pytest.approx(1.0)
    assert dd_weights(2, H)[0] == pytest.approx(1 / 3)


@pytest.mark.parametrize('order', [1, 2])
def test_moments_exact_for_linear_maps(order):
    rng = np.random.default_rng(0)
    P = _rand_cov(rng, 3)
    x = rng.normal(size=3)
    A = rng.normal(size=(2, 3))
    b = rng.normal(size=2)
    S = np.linalg.cholesky(P)
    X = sigma_points(x, S, H)
    assert X.shape == (7, 3)
    Y = X @ A.T + b
    mean, Y1, Y2 = dd_moments(Y, H, order)
    np.testing.assert_allclose(mean, A @ x + b, atol=1e-12)
    np.testing.assert_allclose(factor_cov(Y1, Y2), A @ P @ A.T, atol=1e-12)
    # cross covariance P_xy = S Y1^T (eq. 21 with S_i)
    np.testing.assert_allclose(S @ Y1.T, P @ A.T, atol=1e-12)
    if order == 2:
        np.testing.assert_allclose(Y2, 0, atol=1e-12)   # no curvature


def test_dd2_mean_exact_for_squares():
    # E[x^2] = mu^2 + sigma^2 for each single variable (not for cross terms: ALGORITHM §2)
    mu = np.array([1.5, -0.7])
    sig = np.array([0.4, 2.0])
    X = sigma_points(mu, np.diag(sig), H)
    mean2, _, _ = dd_moments(X ** 2, H, 2)
    np.testing.assert_allclose(mean2, mu ** 2 + sig ** 2, rtol=1e-12)
    mean1, _, _ = dd_moments(X ** 2, H, 1)
    np.testing.assert_allclose(mean1, mu ** 2)          # DD1 keeps the centre value
    # Var[x^2] = 4 mu^2 s^2 + 2 s^4 for a Gaussian; DD2 with h^2 = 3 gets it exactly
    _, Y1, Y2 = dd_moments(X ** 2, H, 2)
    np.testing.assert_allclose(np.diag(factor_cov(Y1, Y2)), 4 * mu ** 2 * sig ** 2 + 2 * sig ** 4,
                               rtol=1e-12)


def test_range_bearing_moments_close_to_monte_carlo():
    rng = np.random.default_rng(3)
    rb = RangeBearingModel()
    pose = np.array([0.0, 0.0, 0.3])
    m = np.array([6.0, 3.0])
    Sig = np.array([[1.0, 0.3], [0.3, 0.5]])
    X = sigma_points(m, np.linalg.cholesky(Sig), H)
    Z = rb.h(pose, X)
    mean, Y1, Y2 = dd_moments(Z, H, 2, rb.z_angle)
    samples = rb.h(pose, rng.multivariate_normal(m, Sig, size=400_000))
    mc_mean = np.array([samples[:, 0].mean(), wrap_angle(np.angle(np.exp(1j * samples[:, 1]).mean()))])
    np.testing.assert_allclose(mean, mc_mean, atol=5e-3)
    C = factor_cov(Y1, Y2)
    C_mc = np.cov(samples.T)
    np.testing.assert_allclose(np.diag(C), np.diag(C_mc), rtol=0.05)
    # the cross term is not exact for DD2 (ALGORITHM §2): compare correlations loosely
    corr = C[0, 1] / np.sqrt(C[0, 0] * C[1, 1])
    corr_mc = C_mc[0, 1] / np.sqrt(C_mc[0, 0] * C_mc[1, 1])
    assert abs(corr - corr_mc) < 0.05
    # the second-order mean range beats the first-order one (the norm is convex)
    mean1, _, _ = dd_moments(Z, H, 1, rb.z_angle)
    assert abs(mean[0] - mc_mean[0]) < 0.3 * abs(mean1[0] - mc_mean[0])


def test_angle_outputs_near_pi_are_differenced_with_wrapping():
    # headings straddling +-pi: the mean must be near -pi + 0.01, never a raw average near 0
    c = -np.pi + 0.01
    X = sigma_points(np.array([c]), np.array([[0.2]]), H)
    Y = wrap_angle(X)
    for order in (1, 2):
        mean, Y1, _ = dd_moments(Y, H, order, (True,))
        assert wrap_angle(mean[0] - c) == pytest.approx(0.0, abs=1e-12)
        assert factor_cov(Y1)[0, 0] == pytest.approx(0.04, rel=1e-9)


def test_triag_matches_qr_and_cholesky():
    rng = np.random.default_rng(4)
    for n in (2, 3):
        A = rng.normal(size=(50, n, 7))
        S = triag(A)
        Sq = triag_qr(A)
        C = A @ np.swapaxes(A, -1, -2)
        np.testing.assert_allclose(S @ np.swapaxes(S, -1, -2), C, atol=1e-10)
        np.testing.assert_allclose(S, Sq, atol=1e-8)      # both lower with a positive diagonal
        np.testing.assert_allclose(np.triu(S[0], 1), 0)
        np.testing.assert_allclose(S, np.linalg.cholesky(C), atol=1e-8)


def test_triag_of_rank_deficient_and_zero_factors():
    # zero factor -> zero, no NaN
    np.testing.assert_array_equal(triag(np.zeros((4, 3, 5))), 0)
    np.testing.assert_array_equal(chol2(np.zeros((2, 2))), 0)
    # rank 2: the car model after sampling (S = 0): P_t|t-1 from two noise inputs only
    car = CarModel()
    Fv = car.jac_noise(np.array([1.0, 2.0, 0.4]), np.array([3.0, 0.2]), 0.025)
    Q = car.Q(None, 0.025)
    P = Fv @ Q @ Fv.T
    assert np.linalg.cond(P) > 1e12
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(P - 1e-18 * np.eye(3))
    L = psd_sqrt3(P)
    assert np.all(np.isfinite(L))
    np.testing.assert_allclose(L @ L.T, P, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(L @ L.T) >= -1e-18)


def _plain_update(P, Pxz, Szz):
    Sinv = np.linalg.inv(Szz)
    K = Pxz @ Sinv
    return K, P - K @ Szz @ K.T


@pytest.mark.parametrize('rank2', [False, True])
def test_square_root_update_equals_plain_update(rank2):
    rng = np.random.default_rng(5)
    if rank2:
        car = CarModel()
        Fv = car.jac_noise(np.array([0.0, 0.0, 1.2]), np.array([3.0, 0.1]), 0.2)
        S = psd_sqrt3(Fv @ car.Q(None, 0.2) @ Fv.T)       # rank-2 predicted covariance
    else:
        S = np.linalg.cholesky(_rand_cov(rng, 3))
    Z1x = rng.normal(size=(2, 3))
    Z1m = rng.normal(size=(2, 2))
    Z2x = 0.1 * rng.normal(size=(2, 3))
    Z2m = 0.1 * rng.normal(size=(2, 2))
    Rs = np.linalg.cholesky(np.diag([0.16, 0.0076]))
    Z1 = np.concatenate((Z1x, Z1m), axis=-1)
    Z2 = np.concatenate((Z2x, Z2m), axis=-1)
    K, Szz, Sinv, S_new = sr_measurement_update(S, Z1x, other_columns(Z1, Z2, 3, Rs))
    Szz_plain = factor_cov(Z1x, Z1m, Z2x, Z2m) + Rs @ Rs.T
    np.testing.assert_allclose(Szz, Szz_plain, atol=1e-14)
    np.testing.assert_allclose(Sinv @ Szz, np.eye(2), atol=1e-10)
    K_plain, P_plain = _plain_update(S @ S.T, S @ Z1x.T, Szz_plain)
    np.testing.assert_allclose(K, K_plain, atol=1e-12)
    np.testing.assert_allclose(S_new @ S_new.T, P_plain, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(S_new @ S_new.T) >= -1e-15)


def test_inv2_closed_form():
    rng = np.random.default_rng(6)
    C = np.stack([_rand_cov(rng, 2) for _ in range(10)])
    inv, det = inv2(C)
    np.testing.assert_allclose(inv, np.linalg.inv(C), rtol=1e-10)
    np.testing.assert_allclose(det, np.linalg.det(C), rtol=1e-10)


def test_augmented_points_equal_the_joint_set():
    rng = np.random.default_rng(7)
    x = rng.normal(size=(4, 3))
    Sx = np.linalg.cholesky(np.stack([_rand_cov(rng, 3) for _ in range(4)]))
    v = np.zeros(2)
    Sv = np.diag([0.3, 0.05])
    X, V = augmented_points([x, v], [Sx, Sv], H)
    assert X.shape == (4, 11, 3) and V.shape == (11, 2)
    for p in range(4):
        S = np.zeros((5, 5))
        S[:3, :3] = Sx[p]
        S[3:, 3:] = Sv
        J = sigma_points(np.concatenate((x[p], v)), S, H)
        np.testing.assert_allclose(X[p], J[:, :3])
        np.testing.assert_allclose(V, J[:, 3:])


def test_noise_points_complete_the_augmented_set():
    rng = np.random.default_rng(8)
    x = rng.normal(size=(2, 3))
    Sx = np.linalg.cholesky(np.stack([_rand_cov(rng, 3) for _ in range(2)]))
    Q1, Q2 = np.diag([0.3, 0.05]), np.array([[0.2, 0.0], [0.1, 0.04]])
    X, = augmented_points([x], [Sx], H, total_dims=7)
    V = noise_points([Q1, Q2], H, 7, offset=3)
    X_ref, V1, V2 = augmented_points([x, np.zeros(2), np.zeros(2)], [Sx, Q1, Q2], H)
    np.testing.assert_allclose(X, X_ref)
    np.testing.assert_allclose(V[0], V1)
    np.testing.assert_allclose(V[1], V2)


def test_joint_points_is_augmented_points_bit_for_bit():
    from stsoslam_offline.filters.sigma_points import augmented_points, joint_points
    rng = np.random.default_rng(5)
    x, m = rng.normal(size=(7, 3)), rng.normal(size=(7, 2))
    S, Sm = np.tril(rng.normal(size=(7, 3, 3))), np.tril(rng.normal(size=(7, 2, 2)))
    for a, b in zip(joint_points(x, S, m, Sm, np.sqrt(3.0)), augmented_points([x, m], [S, Sm], np.sqrt(3.0))):
        np.testing.assert_array_equal(a, b)


def test_fast_cholesky_branches_equal_the_guarded_ones():
    """chol2 / psd_sqrt3 take a shorter branch when every pivot is well above the guards; the
    guarded branch (forced by one semi-definite matrix in the batch) gives the same bits."""
    from stsoslam_offline.filters.sigma_points import chol2, psd_sqrt3
    rng = np.random.default_rng(6)
    for n, fn in ((2, chol2), (3, psd_sqrt3)):
        A = rng.normal(size=(30, n, n))
        C = A @ A.mT + 1e-3 * np.eye(n)
        fast = fn(C)
        Cs = np.concatenate((C, np.zeros((1, n, n))))              # a zero matrix: guarded branch
        guarded = fn(Cs)
        np.testing.assert_array_equal(fast, guarded[:30])
        np.testing.assert_array_equal(guarded[30], 0.0)
        np.testing.assert_allclose(fast @ fast.mT, C, atol=1e-12)
