"""Strong tracking fading factor (ALGORITHM §3, eqs. 6–10, 22)."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import Association, FilterConfig
from stsoslam_offline.filters import make_filter
from stsoslam_offline.models.motion import CarModel
from stsoslam_offline.types import LandmarkObservations, LandmarkSet

RHO = 0.95
LMAX = 10.0


def _setup(P=3, alpha=None, pose_sqrt=(0.3, 0.2, 0.05)):
    """STSOSLAM, one landmark at (10, 3); ``alpha=None``: the literal eqs. 6-8 (δ = 0)."""
    f = make_filter(FilterConfig(algorithm='stsoslam', association=Association.KNOWN,
                                 stf_forgetting=RHO, stf_lambda_max=LMAX, stf_alpha=alpha), CarModel())
    lm = LandmarkSet.empty(P, 2)
    lm.active[:, 0] = True
    lm.means[:, 0] = [10.0, 3.0]
    lm.covs[:, 0] = np.diag([0.05, 0.02])
    lm.ids[:, 0] = 0
    xbar = np.zeros((P, 3))
    S = np.tile(np.diag(pose_sqrt), (P, 1, 1))          # predicted pose factor
    R = np.diag([0.1 ** 2, np.deg2rad(2) ** 2])
    zh, Pzx, Pzm = f._innovation(xbar[:, None], S[:, None], lm.means[:, :1], lm.covs[:, :1], f.models[0])
    return f, lm, xbar, S, R, zh[:, 0], Pzx[:, 0], Pzm[:, 0]


def _obs(z, R):
    return LandmarkObservations.points(0.0, z[None], R[None], np.array([0]))


def _residual(direction, e2):
    d = np.asarray(direction, float)
    return d / np.linalg.norm(d) * np.sqrt(e2)


def test_lambda_is_one_when_residuals_match_the_prediction():
    f, lm, xbar, S, R, zh, Pzx, Pzm = _setup()
    trS = np.trace(R + Pzm[0] + Pzx[0])
    z = zh[0] + _residual([1, 1], trS)          # eps^T eps = tr(S): exactly what the filter predicts
    slot = np.zeros((3, 1), np.intp)
    conf = np.ones((3, 1), bool)
    lam, v = f._fading(xbar, S, lm, _obs(z, R), slot, conf, None)
    np.testing.assert_allclose(lam, 1.0, atol=1e-9)
    np.testing.assert_allclose(v, trS)           # v_1 = eps_1^T eps_1 (first step)
    small = zh[0] + _residual([1, 0], 0.1 * trS)
    lam, _ = f._fading(xbar, S, lm, _obs(small, R), slot, conf, None)
    np.testing.assert_array_equal(lam, 1.0)       # never below 1


def test_lambda_grows_with_inflated_residuals_and_is_capped():
    f, lm, xbar, S, R, zh, Pzx, Pzm = _setup()
    trN = np.trace(R + Pzm[0])
    trM = np.trace(Pzx[0])
    slot = np.zeros((3, 1), np.intp)
    conf = np.ones((3, 1), bool)
    z = zh[0] + _residual([1, 0.3], trN + 4.0 * trM)
    lam, _ = f._fading(xbar, S, lm, _obs(z, R), slot, conf, None)
    np.testing.assert_allclose(lam, 4.0, rtol=1e-6)       # (tr V - tr(R + Pzz^m)) / tr Pzz^x
    huge = zh[0] + _residual([1, 0], 1e4)
    lam, _ = f._fading(xbar, S, lm, _obs(huge, R), slot, conf, None)
    np.testing.assert_array_equal(lam, LMAX)


def test_v_is_carried_and_forgotten_per_eq_10():
    f, lm, xbar, S, R, zh, Pzx, Pzm = _setup()
    slot = np.zeros((3, 1), np.intp)
    conf = np.ones((3, 1), bool)
    e2a, e2b = 0.5, 2.0
    _, v1 = f._fading(xbar, S, lm, _obs(zh[0] + _residual([1, 0], e2a), R), slot, conf, None)
    np.testing.assert_allclose(v1, e2a)
    _, v2 = f._fading(xbar, S, lm, _obs(zh[0] + _residual([0, 1], e2b), R), slot, conf, v1)
    np.testing.assert_allclose(v2, (RHO * e2a + e2b) / (1 + RHO))
    # a particle without confirmed observations keeps its v and gets lambda = 1
    conf2 = np.array([[True], [False], [True]])
    lam3, v3 = f._fading(xbar, S, lm, _obs(zh[0] + _residual([1, 0], 1e4), R), slot, conf2, v2)
    assert v3[1] == v2[1] and lam3[1] == 1.0 and lam3[0] > 1.0


def test_fading_inflates_the_proposal_in_a_step():
    """In a full step, a surprising observation gives fading_mean > 1, a consistent one 1."""
    f, lm, xbar, S, R, zh, Pzx, Pzm = _setup(P=4)
    from stsoslam_offline.types import ControlInput, FilterState
    state = FilterState(xbar.copy(), np.zeros((4, 3, 3)), np.full(4, -np.log(4)), lm, 0,
                        np.full(4, np.nan), np.zeros((4, 3, 3)))
    rng = np.random.default_rng(0)
    u = ControlInput(np.array([0.0, 0.0]), 0.025)
    z_true = f.models[0].h(np.zeros(3), lm.means[0, 0])
    _, info_ok = f.step(state, u, _obs(z_true, R), rng)
    _, info_bad = f.step(state, u, _obs(z_true + np.array([3.0, 0.3]), R), rng)
    assert info_ok.fading_mean == pytest.approx(1.0)
    assert 1.0 < info_bad.fading_mean <= LMAX


def _mean_lambda(alpha, pose_sqrt, scale, steps=1000, seed=0):
    """Mean λ over a long run of residuals ε ~ N(0, scale² S), S = R + P_zzᵐ + P_zzˣ the filter's
    own predicted innovation covariance (scale 1: matched linear-Gaussian residuals)."""
    f, lm, xbar, S, R, zh, Pzx, Pzm = _setup(P=1, alpha=alpha, pose_sqrt=pose_sqrt)
    C = np.linalg.cholesky(R + Pzm[0] + Pzx[0])
    rng = np.random.default_rng(seed)
    slot = np.zeros((1, 1), np.intp)
    conf = np.ones((1, 1), bool)
    v = None
    lams = []
    for _ in range(steps):
        z = zh[0] + scale * (C @ rng.standard_normal(2))
        lam, v = f._fading(xbar, S, lm, _obs(z, R), slot, conf, v)
        lams.append(lam[0])
    return float(np.mean(lams)), f, Pzx[0], R + Pzm[0]


# P_zzˣ comparable with R, and P_zzˣ ≈ 0.2 % of tr S as on the webmap (one observation interval of Q)
REGIMES = {'comparable': (0.3, 0.2, 0.05), 'webmap_like': (0.02, 0.02, 0.002)}


@pytest.mark.parametrize('regime', list(REGIMES))
def test_matched_residuals_give_lambda_near_one(regime):
    lam, f, Pzx, N0 = _mean_lambda(0.01, REGIMES[regime], 1.0)
    assert 1.0 <= lam <= 1.3, (regime, lam, np.trace(Pzx) / np.trace(N0))


def test_literal_eq7_overreacts_when_the_pose_term_is_small():
    """The λ ≈ 5 of the webmap study: without δ, tr N / tr M is noise of sd ≫ 1 and the clip to
    [1, λ_max] turns it into a large mean although the residuals are matched."""
    lam, f, Pzx, N0 = _mean_lambda(None, REGIMES['webmap_like'], 1.0)
    assert np.trace(Pzx) / np.trace(N0) < 0.01
    assert lam > 3.0


@pytest.mark.parametrize('regime', list(REGIMES))
def test_inflated_residuals_raise_lambda(regime):
    lam3, *_ = _mean_lambda(0.01, REGIMES[regime], 3.0, steps=300)
    assert lam3 > 5.0                           # residuals x3: strong fading, up to the cap
    if regime == 'comparable':
        lam15, *_ = _mean_lambda(0.01, REGIMES[regime], 1.5, steps=500)
        assert lam15 > 1.2                          # δ softens: the literal form gives ≈ 3 here


def test_sampling_excess_matches_the_chi2_quantile():
    from scipy.special import gammaincc
    from stsoslam_offline.filters.stsoslam import sampling_excess
    nu = np.array([1.0, 4.0, 30.0])
    s = np.array([2.0, 0.5, 1.0])
    var = 2 * s * s / nu                          # V = (s/ν) χ²_ν exactly
    d = sampling_excess(s, var, 0.05)
    x = nu * (s + d) / s                          # the threshold s + δ in χ²_ν units
    np.testing.assert_allclose(gammaincc(nu / 2, x / 2), 0.05, rtol=1e-9)   # P(χ²_ν > x) = α
    assert np.all(sampling_excess(np.array([0.0, 1.0]), np.array([1.0, 0.0]), 0.05) == 0.0)
