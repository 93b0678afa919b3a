"""Motion models: batched f, noise covariance, analytic Jacobians vs finite differences."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import MotionConfig
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.geometry import compose, wrap_angle
from stsoslam_offline.models.motion import CarModel, OdometryModel, make_motion_model


def _fd(fun, x0, eps=1e-6):
    """Central finite-difference Jacobian of fun at x0 (columns over x0), angles wrapped."""
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = eps
        d = fun(x0 + e) - fun(x0 - e)
        d[2] = wrap_angle(d[2])
        cols.append(d / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize('model,u', [(CarModel(4.0, 0.3, np.deg2rad(3)), np.array([3.0, 0.2])),
                                     (OdometryModel(), np.array([0.4, -0.1, 0.3]))])
def test_jacobians_match_finite_differences(model, u):
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=3) * [5, 5, 3]
        dt = 0.1
        Fx = model.jac_state(x, u, dt)
        Fv = model.jac_noise(x, u, dt)
        np.testing.assert_allclose(Fx, _fd(lambda xx: model.f(xx, u, None, dt), x), atol=1e-6)
        np.testing.assert_allclose(
            Fv, _fd(lambda vv: model.f(x, u, vv, dt), np.zeros(model.noise_dim)), atol=1e-6)


def test_car_model_equations_and_batching():
    car = CarModel(wheelbase_m=4.0)
    x = np.array([1.0, 2.0, np.pi - 0.01])
    u = np.array([3.0, 0.1])
    out = car.f(x, u, None, 0.025)
    th = x[2] + 0.1
    np.testing.assert_allclose(out[:2], [1 + 0.075 * np.cos(th), 2 + 0.075 * np.sin(th)])
    assert out[2] == pytest.approx(wrap_angle(x[2] + 0.075 * np.sin(0.1) / 4.0))
    assert -np.pi <= out[2] < np.pi          # wrapped across +pi
    # batched over particles and sigma points: (P, K, 3) poses with (K, 2) noise
    X = np.tile(x, (4, 5, 1))
    V = np.linspace(-0.1, 0.1, 10).reshape(5, 2)
    Y = car.f(X, u, V, 0.025)
    assert Y.shape == (4, 5, 3)
    np.testing.assert_allclose(Y[2, 3], car.f(x, u, V[3], 0.025))


def test_odometry_model_is_compose_with_noise_growing_with_motion():
    m = OdometryModel(0.1, 0.0, 0.0, 0.2, 0.001, 0.001)
    x = np.array([1.0, -1.0, 0.5])
    u = np.array([0.3, 0.1, 0.2])
    np.testing.assert_allclose(m.f(x, u, None, 0.1), compose(x, u))
    Q_small = m.Q(u * 0.1, 0.1)
    Q_big = m.Q(u, 0.1)
    assert np.all(np.diag(Q_big) > np.diag(Q_small))
    st, sr = m.sigmas(u)
    assert st == pytest.approx(0.1 * np.hypot(0.3, 0.1))
    assert sr == pytest.approx(0.2 * 0.2)
    # the floors apply when standing still
    assert m.sigmas(np.zeros(3)) == (0.001, 0.001)
    np.testing.assert_allclose(m.Q_sqrt(u, 0.1) @ m.Q_sqrt(u, 0.1).T, Q_big)


def test_make_motion_model():
    assert isinstance(make_motion_model(MotionConfig(model='car')), CarModel)
    odo = make_motion_model(MotionConfig(model='odometry', min_sigma_theta_deg=1.0))
    assert isinstance(odo, OdometryModel)
    assert odo.min_sigma_theta_rad == pytest.approx(np.deg2rad(1.0))
    with pytest.raises(ConfigError, match="motion.model"):
        MotionConfig(model='bicycle')
    with pytest.raises(ConfigError, match="motion.alpha_rot_per_m must be >= 0"):
        MotionConfig(alpha_rot_per_m=-0.1)
    with pytest.raises(ConfigError, match="motion.wheelbase_m"):
        MotionConfig(wheelbase_m=0.0)


@pytest.mark.parametrize('model, u', [(CarModel(), np.array([3.0, 0.3])),
                                      (OdometryModel(), np.array([0.4, -0.05, 0.1]))])
def test_fused_prediction_is_bitwise_the_separate_calls(model, u):
    rng = np.random.default_rng(4)
    x = np.column_stack((rng.normal(0, 5, 100), rng.normal(0, 5, 100), rng.uniform(-np.pi, np.pi, 100)))
    xn, Fx, Fv = model.f_jac(x, u, 0.025)
    np.testing.assert_array_equal(xn, model.f(x, u, None, 0.025))
    np.testing.assert_array_equal(Fx, model.jac_state(x, u, 0.025))
    np.testing.assert_array_equal(Fv, model.jac_noise(x, u, 0.025))
    np.testing.assert_array_equal(np.diag(model.Q_diag(u, 0.025)), model.Q(u, 0.025))
