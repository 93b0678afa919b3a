"""The stacked proposal update (``filter.proposal_fold = 'stacked'``) against the sequential fold."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from stsoslam_offline.config import Association, FilterConfig, ProposalFold, load_config
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.fastslam2 import _rb_stacked_info
from stsoslam_offline.filters.framework import ParticleFilter, _kind_groups
from stsoslam_offline.filters.sigma_points import chol2, psd_sqrt3, stacked_update
from stsoslam_offline.models.observation import RangeBearingModel
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, LandmarkSet

from . import toy_world as tw

# H_x of the linear test model: z = m − (x, y) + B θ
_B = np.array([-0.5, 1.0])


@dataclass(frozen=True)
class LinearModel:
    """A linear observation of a point: z = m − (x, y) + B θ (both components non-angular)."""
    kind: LandmarkKind = LandmarkKind.POINT
    z_angle: tuple[bool, bool] = (False, False)
    m_angle: tuple[bool, bool] = (False, False)

    def h(self, pose, m):
        return m - pose[..., :2] + pose[..., 2:3] * _B

    def g(self, pose, z, normalise=True):
        return z + pose[..., :2] - pose[..., 2:3] * _B

    def jac_pose(self, pose, m):
        shape = np.broadcast_shapes(pose.shape[:-1], m.shape[:-1])
        J = np.zeros(shape + (2, 3))
        J[..., 0, 0] = J[..., 1, 1] = -1.0
        J[..., :, 2] = _B
        return J

    def jac_landmark(self, pose, m):
        shape = np.broadcast_shapes(pose.shape[:-1], m.shape[:-1])
        return np.broadcast_to(np.eye(2), shape + (2, 2)).copy()

    def jac_g_z(self, pose, z, normalise=True):
        return np.broadcast_to(np.eye(2), np.broadcast_shapes(pose.shape[:-1], z.shape[:-1]) + (2, 2)).copy()

    def wrap_landmark(self, m):
        return m

    def expected_in_view(self, pose, m, extents, max_range, half_fov):
        return np.ones(np.broadcast_shapes(pose.shape[:-1], m.shape[:-1]), bool)


PROPOSAL_FILTERS = [('fastslam2', {}), ('cdfastslam', {}), ('cdfastslam', {'cd_order': 2}),
                    ('stsoslam', {})]


def _make(alg, kw, model=None, fold='sequential'):
    cfg = FilterConfig(algorithm=alg, association=Association.KNOWN, proposal_fold=fold, **kw)
    models = None if model is None else {LandmarkKind.POINT: model}
    return make_filter(cfg, tw.car(), models)


def _cov(f, U):
    return U @ U.mT if f.sqrt_form else U


def _problem(rng, P=6, K=4, scale_p=0.05, scale_m=0.2, far=1.0, mask_frac=0.3, model=None):
    """A prior (x̄, U), a landmark set and one step's observations with a confirmed mask."""
    A = rng.normal(size=(P, 3, 2)) * scale_p                    # rank-2 prior, as with the car model
    Pc = A @ A.mT
    xbar = rng.normal(size=(P, 3)) * [1.0, 1.0, 0.3]
    lm = LandmarkSet.empty(P, 8)
    base = rng.normal(size=(K, 2)) * 4.0 * far + np.array([6.0, 2.0]) * far
    lm.means[:, :K] = base + rng.normal(size=(P, K, 2)) * 0.1
    B = rng.normal(size=(P, K, 2, 2)) * scale_m
    lm.covs[:, :K] = B @ B.mT + 1e-3 * np.eye(2)
    lm.active[:, :K] = True
    lm.seen[:, :K] = 5
    model = RangeBearingModel() if model is None else model
    z = model.h(np.zeros(3), base) + rng.normal(size=(K, 2)) * [0.05, 0.01]
    R = np.tile(np.diag([0.05 ** 2, 0.01 ** 2]), (K, 1, 1))
    obs = LandmarkObservations.points(0.0, z, R, np.arange(K))
    slot = np.tile(np.arange(K), (P, 1))
    confirmed = rng.random((P, K)) > mask_frac
    confirmed[0] = True                                         # one particle sees everything
    confirmed[1] = False                                        # one sees nothing
    return xbar, Pc, lm, obs, slot, confirmed


def _both(f, xbar, Pc, lm, obs, slot, confirmed):
    U = psd_sqrt3(Pc) if f.sqrt_form else Pc
    R_sqrt = chol2(obs.R) if f.sqrt_form else None
    log_w = np.zeros(xbar.shape[0])
    xs, Us = f._sequential_proposal(xbar.copy(), U.copy(), lm, obs, slot, confirmed, R_sqrt, log_w)
    xk, Uk, llk = f._stacked_proposal(xbar.copy(), U.copy(), lm, obs, slot, confirmed,
                                      _kind_groups(obs.kind), R_sqrt)
    return (xs, _cov(f, Us), log_w), (xk, _cov(f, Uk), llk), U


@pytest.mark.parametrize('alg,kw', PROPOSAL_FILTERS)
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_stacked_equals_sequential_for_a_linear_model(alg, kw, seed):
    """Linear h: the stacked update is the sequential one exactly (pose, covariance, and the
    weight = the product of the sequential factors), masked pairs included."""
    model = LinearModel()
    f = _make(alg, kw, model)
    xbar, Pc, lm, obs, slot, confirmed = _problem(np.random.default_rng(seed), model=model)
    (xs, Ps, lls), (xk, Pk, llk), _ = _both(f, xbar, Pc, lm, obs, slot, confirmed)
    np.testing.assert_allclose(xk, xs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Pk, Ps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(llk, lls, rtol=1e-9, atol=1e-9)
    assert np.ptp(lls) > 1.0                                    # the weights do differ


@pytest.mark.parametrize('alg,kw', PROPOSAL_FILTERS)
def test_stacked_close_to_sequential_for_nearly_linear_range_bearing(alg, kw):
    """Far landmarks and a tiny pose uncertainty: the linearisation points of the two folds
    differ by little, so do the results (and not at all for the particle that sees nothing)."""
    f = _make(alg, kw)
    xbar, Pc, lm, obs, slot, confirmed = _problem(np.random.default_rng(3), scale_p=1e-4, far=50.0)
    (xs, Ps, lls), (xk, Pk, llk), _ = _both(f, xbar, Pc, lm, obs, slot, confirmed)
    np.testing.assert_allclose(xk, xs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Pk, Ps, rtol=0, atol=1e-12)
    np.testing.assert_allclose(llk, lls, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize('alg,kw', PROPOSAL_FILTERS)
def test_stacked_differs_from_sequential_when_nonlinear(alg, kw):
    """Near landmarks and a large pose uncertainty: the folds are not the same thing (so the
    test above is not passing trivially), but both stay sane."""
    f = _make(alg, kw)
    xbar, Pc, lm, obs, slot, confirmed = _problem(np.random.default_rng(4), scale_p=0.5, far=0.3)
    (xs, Ps, lls), (xk, Pk, llk), _ = _both(f, xbar, Pc, lm, obs, slot, confirmed)
    assert np.abs(xk - xs).max() > 1e-6
    assert np.all(np.isfinite(xk)) and np.all(np.isfinite(Pk)) and np.all(np.isfinite(llk))


@pytest.mark.parametrize('alg,kw', PROPOSAL_FILTERS)
def test_particles_without_confirmed_observations_keep_their_prior(alg, kw):
    f = _make(alg, kw)
    xbar, Pc, lm, obs, slot, confirmed = _problem(np.random.default_rng(5))
    _, (xk, Pk, llk), U = _both(f, xbar, Pc, lm, obs, slot, confirmed)
    none = ~confirmed.any(axis=1)
    assert none.sum() >= 1
    np.testing.assert_array_equal(xk[none], xbar[none])
    np.testing.assert_array_equal(Pk[none], _cov(f, U)[none])
    np.testing.assert_array_equal(llk[none], 0.0)
    assert not np.allclose(xk[~none], xbar[~none])


def _brute_force(xbar, T, nu, W, D, mask):
    """x⁺, P⁺, log N(ν; 0, S) with the full 2K × 2K S of the stacked confirmed observations."""
    P = xbar.shape[0]
    xs, Ps, lls = [], [], []
    for p in range(P):
        idx = np.flatnonzero(mask[p])
        Pc = T[p] @ T[p].T
        if idx.size == 0:
            xs.append(xbar[p])
            Ps.append(Pc)
            lls.append(0.0)
            continue
        Wp = W[p, idx].reshape(2 * idx.size, -1)                # (2K, q)
        Dp = np.zeros((2 * idx.size,) * 2)
        for i, k in enumerate(idx):
            Dp[2 * i:2 * i + 2, 2 * i:2 * i + 2] = D[p, k]
        S = Wp @ Wp.T + Dp
        Pxz = T[p] @ Wp[:, :3].T
        K = Pxz @ np.linalg.inv(S)
        v = nu[p, idx].reshape(-1)
        x = xbar[p] + K @ v
        x[2] = (x[2] + np.pi) % (2 * np.pi) - np.pi
        xs.append(x)
        Ps.append(Pc - K @ S @ K.T)
        _, logdet = np.linalg.slogdet(S)
        lls.append(-0.5 * v @ np.linalg.solve(S, v) - 0.5 * logdet - idx.size * np.log(2 * np.pi))
    return np.array(xs), np.array(Ps), np.array(lls)


@pytest.mark.parametrize('q', [3, 6])
def test_stacked_update_equals_the_full_stacked_kalman_update(q):
    """The Woodbury / determinant-lemma evaluation equals K = P_xz S⁻¹ with the full S."""
    rng = np.random.default_rng(7)
    P, K = 5, 4
    xbar = rng.normal(size=(P, 3))
    T = np.tril(rng.normal(size=(P, 3, 3))) * 0.3
    nu = rng.normal(size=(P, K, 2)) * 0.2
    W = rng.normal(size=(P, K, 2, q))
    B = rng.normal(size=(P, K, 2, 2))
    D = B @ B.mT + 0.1 * np.eye(2)
    mask = rng.random((P, K)) > 0.3
    mask[1] = False
    x, F, ll = stacked_update(xbar, T, nu, W, D, mask)
    xb, Pb, llb = _brute_force(xbar, T, nu, W, D, mask)
    np.testing.assert_allclose(x, xb, atol=1e-10)
    np.testing.assert_allclose(F @ F.mT, Pb, atol=1e-10)
    np.testing.assert_allclose(ll, llb, atol=1e-9)
    # no mask = all observations
    x, F, ll = stacked_update(xbar, T, nu, W, D)
    xb, Pb, llb = _brute_force(xbar, T, nu, W, D, np.ones((P, K), bool))
    np.testing.assert_allclose(x, xb, atol=1e-10)
    np.testing.assert_allclose(ll, llb, atol=1e-9)


def test_stacked_update_stays_psd_on_ill_conditioned_inputs():
    """A singular prior, near-exact observations (D ~ 1e-12) and huge W: P⁺ = F Fᵀ stays
    symmetric positive semi-definite and finite (the Joseph-free P − K S Kᵀ would not)."""
    rng = np.random.default_rng(8)
    P, K = 50, 6
    xbar = rng.normal(size=(P, 3))
    A = rng.normal(size=(P, 3, 2)) * np.logspace(-6, 2, P)[:, None, None]
    T = psd_sqrt3(A @ A.mT)                                    # rank 2, condition ~1e17
    nu = rng.normal(size=(P, K, 2))
    W = rng.normal(size=(P, K, 2, 3)) * 1e4
    D = np.tile(np.eye(2), (P, K, 1, 1)) * np.logspace(-12, 0, K)[None, :, None, None]
    x, F, ll = stacked_update(xbar, T, nu, W, D)
    Pn = F @ F.mT
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(Pn)) and np.all(np.isfinite(ll))
    np.testing.assert_allclose(Pn, Pn.mT, rtol=1e-12, atol=1e-300)
    ev = np.linalg.eigvalsh(Pn)
    assert (ev >= -1e-12 * np.abs(ev).max(axis=1, keepdims=True)).all()
    # the posterior is no larger than the prior
    ev_gap = np.linalg.eigvalsh(T @ T.mT - Pn)
    assert (ev_gap >= -1e-9 * np.abs(ev_gap).max(axis=1, keepdims=True)).all()


@pytest.mark.parametrize('alg,kw', PROPOSAL_FILTERS)
def test_stacked_filter_covariance_spd_on_ill_conditioned_inputs(alg, kw):
    f = _make(alg, kw)
    rng = np.random.default_rng(9)
    xbar, Pc, lm, obs, slot, confirmed = _problem(rng, scale_p=3.0)
    lm.covs[:, :4] *= 1e-10                                     # near-exact landmarks
    obs = LandmarkObservations.points(0.0, obs.z, obs.R * 1e-8, obs.ids)
    _, (xk, Pk, llk), _ = _both(f, xbar, Pc, lm, obs, slot, confirmed)
    assert np.all(np.isfinite(xk)) and np.all(np.isfinite(Pk)) and np.all(np.isfinite(llk))
    np.testing.assert_allclose(Pk, Pk.mT, atol=1e-15)
    ev = np.linalg.eigvalsh(Pk)
    assert (ev >= -1e-12 * np.maximum(np.abs(ev).max(axis=1, keepdims=True), 1e-300)).all()


def test_closed_form_range_bearing_info_equals_the_generic_terms():
    f = _make('fastslam2', {})
    rng = np.random.default_rng(10)
    xbar, Pc, lm, obs, slot, confirmed = _problem(rng, P=7, K=5)
    L = psd_sqrt3(Pc)
    mu, Sig = lm.means[:, :5], lm.covs[:, :5]
    for mask in (None, confirmed):
        a = _rb_stacked_info(xbar, L, mu, Sig, obs.z, obs.R, mask)
        b = ParticleFilter._stacked_info(f, xbar, L, mu, Sig, obs.z, obs.R, None, RangeBearingModel(), mask)
        for u, v in zip(a, b):
            np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize('alg', ['fastslam2', 'cdfastslam', 'stsoslam'])
def test_stacked_fold_tracks_the_toy_world(alg):
    """End to end with the stacked fold (same bound as test_filters' sequential run)."""
    run = tw.point_world(seed=1)
    f = make_filter(FilterConfig(algorithm=alg, association=Association.KNOWN,
                                 proposal_fold='stacked'), tw.car())
    est, state, infos = tw.run_filter(f, run, P=20, seed=2)
    assert tw.ate(est, run.truth) < 0.8


@dataclass(frozen=True)
class LinearLineModel(LinearModel):
    """The linear model again, registered for the LINE kind (a second group of the step)."""
    kind: LandmarkKind = LandmarkKind.LINE

    def h(self, pose, m):
        return 2.0 * m - pose[..., :2] - pose[..., 2:3] * _B

    def g(self, pose, z, normalise=True):
        return 0.5 * (z + pose[..., :2] + pose[..., 2:3] * _B)

    def jac_pose(self, pose, m):
        J = super().jac_pose(pose, m)
        J[..., :, 2] = -_B
        return J

    def jac_landmark(self, pose, m):
        return 2.0 * super().jac_landmark(pose, m)


@pytest.mark.parametrize('alg,kw', PROPOSAL_FILTERS)
def test_stacked_sums_groups_of_several_kinds(alg, kw):
    """Points and lines in one step (two kind groups, interleaved): one stacked update of both
    equals the sequential fold for linear models."""
    models = {LandmarkKind.POINT: LinearModel(), LandmarkKind.LINE: LinearLineModel()}
    cfg = FilterConfig(algorithm=alg, association=Association.KNOWN, **kw)
    f = make_filter(cfg, tw.car(), models)
    xbar, Pc, lm, obs, slot, confirmed = _problem(np.random.default_rng(11), K=5, model=LinearModel())
    kind = np.array([0, 1, 0, 1, 1], np.int8)
    assert int(LandmarkKind.POINT) == 0 and int(LandmarkKind.LINE) == 1
    z = obs.z.copy()
    for j in np.flatnonzero(kind == 1):
        z[j] = models[LandmarkKind.LINE].h(np.zeros(3), lm.means[0, j])
    obs = LandmarkObservations(0.0, z, obs.R, kind, obs.ids, np.full((5, 2, 2), np.nan))
    lm.kind[:, :5] = kind
    assert len(_kind_groups(obs.kind)) == 2
    (xs, Ps, lls), (xk, Pk, llk), _ = _both(f, xbar, Pc, lm, obs, slot, confirmed)
    np.testing.assert_allclose(xk, xs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Pk, Ps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(llk, lls, rtol=1e-9, atol=1e-9)


def test_unknown_association_lines_with_the_stacked_fold():
    """Lines under unknown association (tentative landmarks: partly masked steps), as
    test_filters' sequential run."""
    run = tw.room_world(seed=5)
    for alg in ('fastslam2', 'cdfastslam', 'stsoslam'):
        f = make_filter(FilterConfig(algorithm=alg, association=Association.UNKNOWN,
                                     sensor_max_range_m=40.0, sensor_fov_deg=360.0,
                                     proposal_fold='stacked'), tw.car())
        est, state, infos = tw.run_filter(f, run, P=10, seed=6)
        assert tw.ate(est, run.truth) < 0.8, alg


def test_config():
    assert FilterConfig().proposal_fold == ProposalFold.SEQUENTIAL
    assert load_config(None, ['filter.proposal_fold=stacked']).filter.proposal_fold == ProposalFold.STACKED
    with pytest.raises(ConfigError, match='proposal_fold'):
        FilterConfig(proposal_fold='parallel')


def test_fading_from_the_stacked_terms_equals_the_fading_from_the_moments():
    """STSOSLAM's fading from the stacked terms (no second pass through h) gives the λ and V of
    the per-group moments, and the proposal after it (terms recomputed only where λ > 1) equals
    the one computed afresh from the inflated prior."""
    f = _make('stsoslam', {}, fold='stacked')
    xbar, Pc, lm, obs, slot, confirmed = _problem(np.random.default_rng(12), scale_p=0.3)
    U = psd_sqrt3(Pc)
    R_sqrt = chol2(obs.R)
    groups = _kind_groups(obs.kind)
    v0 = np.full(xbar.shape[0], 0.05)
    lam_ref, v_ref = f._fading(xbar, U, lm, obs, slot, confirmed, v0, groups)
    pre = f._stacked_terms_groups(xbar, U, lm, obs, slot, confirmed, groups, R_sqrt)
    lam, v = f._fading(xbar, U, lm, obs, slot, confirmed, v0, groups,
                       terms=[(g[1], g[-3], g[-2], g[-1]) for g in pre])
    np.testing.assert_allclose(lam, lam_ref, rtol=1e-12)
    np.testing.assert_allclose(v, v_ref, rtol=1e-12)
    assert (lam > 1).any() and (lam == 1).any()                 # both paths of the reuse are taken
    Ui = f._inflate(U, lam)
    got = f._stacked_proposal(xbar, Ui, lm, obs, slot, confirmed, groups, R_sqrt, pre, lam)
    ref = f._stacked_proposal(xbar, Ui, lm, obs, slot, confirmed, groups, R_sqrt)
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize('q', [3, 6])
def test_stacked_factor_is_the_lower_cholesky_factor(q):
    """F is lower triangular with a non-negative diagonal (P⁺'s Cholesky factor, the one the
    sequential fold samples with), also for a rank-2 prior."""
    rng = np.random.default_rng(13)
    P, K = 8, 3
    A = rng.normal(size=(P, 3, 2))
    T = psd_sqrt3(A @ A.mT)
    W = rng.normal(size=(P, K, 2, q))
    B = rng.normal(size=(P, K, 2, 2))
    D = B @ B.mT + 0.1 * np.eye(2)
    x, F, ll = stacked_update(rng.normal(size=(P, 3)), T, rng.normal(size=(P, K, 2)), W, D)
    np.testing.assert_array_equal(np.triu(F, 1), 0.0)
    assert (np.diagonal(F, axis1=1, axis2=2) >= 0).all()
    np.testing.assert_allclose(F, psd_sqrt3(F @ F.mT), atol=1e-7)   # √eps in the null direction
