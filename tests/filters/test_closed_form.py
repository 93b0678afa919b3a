"""The closed-form FastSLAM 2.0 pieces equal the general matrix formulas they replace.

``fastslam2._rb_proposal`` / ``_rb_landmark_update`` (range-bearing EKF written out over the
particle axis), ``shear_predict`` / ``composed_shear_cov`` (eq. 16 for F_x = I + w e₂ᵀ, per step
and over k deferred steps) and the deferred prediction of ``FastSLAM2`` as a whole.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.fastslam2 import (_rb_landmark_update, _rb_proposal, composed_shear_cov,
                                                shear_predict)
from stsoslam_offline.filters.sigma_points import inv2
from stsoslam_offline.frontend.loop_closure import apply_world_correction
from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.models.motion import CarModel, OdometryModel
from stsoslam_offline.models.observation import RangeBearingModel
from stsoslam_offline.types import ControlInput, LandmarkObservations


def _case(rng, M):
    xbar = np.column_stack((rng.normal(0, 3, M), rng.normal(0, 3, M), rng.uniform(-np.pi, np.pi, M)))
    A = rng.normal(size=(M, 3, 3)) * 0.2
    P = A @ A.mT
    mu = xbar[:, :2] + rng.normal(0, 6, (M, 2))
    B = rng.normal(size=(M, 2, 2)) * 0.4
    Sig = B @ B.mT + 0.01 * np.eye(2)
    return xbar, P, mu, Sig


def _ekf_reference(xbar, P, mu, Sig, z, R):
    """The textbook matrix form (eqs. 27–29, Joseph form; eq. 36)."""
    m = RangeBearingModel()
    zh, Hx, Hm = m.h_jac(xbar, mu)
    Rm = Hm @ Sig @ Hm.mT + R
    S = Hx @ P @ Hx.mT + Rm
    Sinv, det = inv2(S)
    K = P @ Hx.mT @ Sinv
    nu = z - zh
    nu[..., 1] = wrap_angle(nu[..., 1])
    x = xbar + np.einsum('...ij,...j->...i', K, nu)
    x[..., 2] = wrap_angle(x[..., 2])
    IKH = np.eye(3) - K @ Hx
    Pn = IKH @ P @ IKH.mT + K @ Rm @ K.mT
    ll = -0.5 * np.einsum('...i,...ij,...j->...', nu, Sinv, nu) - np.log(2 * np.pi) - 0.5 * np.log(det)
    return x, Pn, ll


def test_rb_proposal_equals_the_matrix_form():
    rng = np.random.default_rng(0)
    xbar, P, mu, Sig = _case(rng, 50)
    R = np.diag([0.16, np.deg2rad(5.0) ** 2])
    z = RangeBearingModel().h(xbar[0], mu[0]) + np.array([0.3, 3.0])   # a bearing far off: wraps
    x, Pn, ll = _rb_proposal(xbar, P, mu, Sig, z, R)
    xr, Pr, llr = _ekf_reference(xbar, P, mu, Sig, z, R)
    np.testing.assert_allclose(wrap_angle(x - xr), 0.0, atol=1e-11)
    np.testing.assert_allclose(Pn, Pr, atol=1e-12 * np.abs(P).max())
    np.testing.assert_allclose(ll, llr, rtol=1e-10)
    np.testing.assert_array_equal(Pn, Pn.mT)                          # exactly symmetric


def test_rb_landmark_update_equals_the_matrix_form():
    rng = np.random.default_rng(1)
    pose, _, mu, Sig = _case(rng, 40)
    R = np.broadcast_to(np.diag([0.09, np.deg2rad(3.0) ** 2]), (40, 2, 2))
    z = RangeBearingModel().h(pose, mu) + rng.normal(0, [0.3, 0.05], (40, 2))
    mu_n, Sig_n, ll = _rb_landmark_update(pose, mu, Sig, z, R)
    m = RangeBearingModel()
    zh, _, Hm = m.h_jac(pose, mu)
    S = Hm @ Sig @ Hm.mT + R
    Sinv, det = inv2(S)
    K = Sig @ Hm.mT @ Sinv
    nu = z - zh
    nu[:, 1] = wrap_angle(nu[:, 1])
    IKH = np.eye(2) - K @ Hm
    ref = IKH @ Sig @ IKH.mT + K @ R @ K.mT
    np.testing.assert_allclose(mu_n, mu + np.einsum('kij,kj->ki', K, nu), atol=1e-12)
    np.testing.assert_allclose(Sig_n, 0.5 * (ref + ref.mT), rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(ll, -0.5 * np.einsum('ki,kij,kj->k', nu, Sinv, nu) - np.log(2 * np.pi)
                               - 0.5 * np.log(det), rtol=1e-10)
    assert np.all(np.linalg.eigvalsh(Sig_n) > 0)


@pytest.mark.parametrize('model, u', [(CarModel(), np.array([3.0, 0.3])),
                                      (OdometryModel(), np.array([0.4, -0.05, 0.1]))])
def test_shear_predict_equals_fx_p_fxt_plus_fv_q_fvt(model, u):
    rng = np.random.default_rng(2)
    x, P, _, _ = _case(rng, 30)
    xn, Fx, Fv = model.f_jac(x, u, 0.025)
    xs, w, Fv2 = model.f_shear(x, u, 0.025)
    np.testing.assert_array_equal(xs, xn)
    np.testing.assert_array_equal(Fv2, Fv)
    Fx_from_w = np.broadcast_to(np.eye(3), Fx.shape).copy()
    Fx_from_w[:, :, 2] += w
    np.testing.assert_array_equal(Fx_from_w, Fx)                      # F_x = I + w e₂ᵀ exactly
    q = model.Q_diag(u, 0.025)
    ref = Fx @ P @ Fx.mT + Fv @ np.diag(q) @ Fv.mT
    out = shear_predict(P, w, Fv * np.sqrt(q))
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(out, out.mT)
    np.testing.assert_allclose(shear_predict(np.zeros_like(P), w, Fv * np.sqrt(q)),
                               Fv @ np.diag(q) @ Fv.mT, rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize('model, us', [
    (CarModel(), [np.array([3.0, 0.2 * np.sin(k)]) for k in range(9)]),
    (OdometryModel(), [np.array([0.3, 0.02, 0.1 * np.cos(k)]) for k in range(9)])])
def test_composed_covariance_equals_the_per_step_recursion(model, us):
    rng = np.random.default_rng(3)
    x, _, _, _ = _case(rng, 12)
    P = np.zeros((12, 3, 3))
    lins, ctrl = [], []
    for u in us:
        c = ControlInput(u, 0.1)
        xl, lin = model.f_lin(x, u, 0.1)
        xs, w, Fv = model.f_shear(x, u, 0.1)
        np.testing.assert_array_equal(xl, xs)
        P = shear_predict(P, w, Fv * np.sqrt(model.Q_diag(u, 0.1)))
        lins.append(lin)
        ctrl.append(c)
        x = xl
    W, Fq = model.shear_batch(lins, ctrl)
    np.testing.assert_allclose(composed_shear_cov(W, Fq), P, rtol=1e-12, atol=1e-16)


@pytest.mark.parametrize('mm', [CarModel(), OdometryModel()])
def test_deferred_prediction_equals_predicting_every_step(mm):
    us = ([np.array([3.0, 0.2 * np.sin(k)]) for k in range(12)] if isinstance(mm, CarModel)
          else [np.array([0.3, 0.02, 0.1 * np.cos(k)]) for k in range(12)])
    f1 = make_filter(FilterConfig(algorithm='fastslam2', compose_max_steps=1), mm)
    f16 = make_filter(FilterConfig(algorithm='fastslam2', compose_max_steps=16), mm)
    rng = np.random.default_rng(4)
    s1 = f1.initial_state(5, np.array([1.0, 2.0, 0.5]))
    s1 = dataclasses.replace(s1, poses=s1.poses + rng.normal(0, 0.5, (5, 3)))
    s16 = dataclasses.replace(s1)
    for u in us:
        s1, _ = f1.step(s1, ControlInput(u, 0.1), LandmarkObservations.empty(), rng)
        s16, _ = f16.step(s16, ControlInput(u, 0.1), LandmarkObservations.empty(), rng)
        np.testing.assert_array_equal(s16.poses, s1.poses)           # the mean every step
        np.testing.assert_array_equal(f16.estimate(s16), f1.estimate(s1))
    assert len(s16.pending) == 12 and not s1.pending and np.all(np.isnan(s16.pose_covs))
    m = f16.materialise(s16)
    np.testing.assert_allclose(m.pose_covs, s1.pose_covs, rtol=1e-12, atol=1e-16)
    # a rigid world correction of the deferred state = the same correction of the formed one
    T = np.array([[2.0, -1.0, 0.7]] * 5)
    mask = np.array([True, False, True, True, False])
    a = f16.materialise(apply_world_correction(s16, T, mask))
    b = apply_world_correction(m, T, mask)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-12)
    np.testing.assert_allclose(a.pose_covs, b.pose_covs, rtol=1e-10, atol=1e-15)


def test_fastslam1_does_not_defer():
    f = make_filter(FilterConfig(algorithm='fastslam1'), CarModel())
    s = f.initial_state(4)
    s, _ = f.step(s, ControlInput(np.array([3.0, 0.1]), 0.1), LandmarkObservations.empty(),
                  np.random.default_rng(0))
    assert not s.pending and np.all(s.pose_covs == 0)
    assert len(np.unique(s.poses[:, 0])) == 4                          # sampled from the motion model
