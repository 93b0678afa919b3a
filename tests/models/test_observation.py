"""Observation models: inverse, Jacobians vs finite differences, the line sign flip, angles."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.models.observation import (LineModel, RangeBearingModel, line_coordinate,
                                                 line_point)


def _fd(fun, x0, eps=1e-6):
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = eps
        d = fun(x0 + e) - fun(x0 - e)
        d[1] = wrap_angle(d[1])
        cols.append(d / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize('model', [RangeBearingModel(), LineModel()])
def test_jacobians_match_finite_differences(model):
    rng = np.random.default_rng(1)
    for _ in range(10):
        pose = rng.normal(size=3) * [3, 3, 2]
        if isinstance(model, LineModel):
            m = np.array([rng.uniform(-8, 8), rng.uniform(-np.pi, np.pi)])
            if abs(model.signed_rho(pose, m)) < 0.5:      # away from the discontinuity
                continue
        else:
            m = pose[:2] + rng.normal(size=2) * 5
        np.testing.assert_allclose(model.jac_pose(pose, m), _fd(lambda p: model.h(p, m), pose), atol=1e-5)
        np.testing.assert_allclose(model.jac_landmark(pose, m), _fd(lambda mm: model.h(pose, mm), m), atol=1e-5)
        z = model.h(pose, m)
        for norm in (True, False):
            np.testing.assert_allclose(model.jac_g_z(pose, z, normalise=norm),
                                       _fd(lambda zz: model.g(pose, zz, normalise=norm), z), atol=1e-5)


@pytest.mark.parametrize('model', [RangeBearingModel(), LineModel()])
def test_inverse_model_round_trip(model):
    rng = np.random.default_rng(2)
    poses = rng.normal(size=(50, 3)) * [3, 3, 2]
    z = np.column_stack((rng.uniform(0.5, 10, 50), rng.uniform(-np.pi, np.pi, 50)))
    m = model.g(poses, z)
    back = model.h(poses, m)
    np.testing.assert_allclose(back[:, 0], z[:, 0], atol=1e-9)
    np.testing.assert_allclose(wrap_angle(back[:, 1] - z[:, 1]), 0, atol=1e-9)


def test_line_sign_flip_and_double_cover():
    lm = LineModel()
    # the wall x = 2 (rho 2, alpha 0); a robot at x = 5 looking along +x sees it behind: rho' < 0
    z = lm.h(np.array([5.0, 0.0, 0.0]), np.array([2.0, 0.0]))
    np.testing.assert_allclose(z, [3.0, -np.pi], atol=1e-12)
    assert lm.signed_rho(np.array([5.0, 0.0, 0.0]), np.array([2.0, 0.0])) == pytest.approx(-3.0)
    # (rho, alpha) and (-rho, alpha + pi) are the same line: the same observation
    pose = np.array([0.3, -1.0, 0.4])
    a = lm.h(pose, np.array([2.0, 0.7]))
    b = lm.h(pose, np.array([-2.0, 0.7 + np.pi]))
    np.testing.assert_allclose(a[0], b[0])
    assert wrap_angle(a[1] - b[1]) == pytest.approx(0.0, abs=1e-12)
    # normalised inverse always gives rho >= 0
    g = lm.g(np.array([5.0, 0.0, 0.0]), z)
    assert g[0] >= 0
    np.testing.assert_allclose(g, [2.0, 0.0], atol=1e-12)


def test_too_close_gate_and_bearing_wrap():
    lm = LineModel()
    pose = np.array([0.0, 0.0, 0.0])
    assert lm.too_close(pose, np.array([0.05, 1.0]), S_rho=np.array(0.02 ** 2))
    assert not lm.too_close(pose, np.array([1.0, 1.0]), S_rho=np.array(0.02 ** 2))
    rb = RangeBearingModel()
    # a landmark just behind-left and just behind-right: bearings near +pi and -pi, both wrapped
    z = rb.h(np.array([0.0, 0.0, 0.0]), np.array([[-5.0, 1e-3], [-5.0, -1e-3]]))
    assert np.all((z[:, 1] >= -np.pi) & (z[:, 1] < np.pi))
    assert abs(wrap_angle(z[0, 1] - z[1, 1])) < 1e-3


def test_line_coordinates():
    m = np.array([2.0, np.pi / 2])            # the line y = 2, direction (-1, 0)
    p = line_point(m, np.array(3.0))
    np.testing.assert_allclose(p, [-3.0, 2.0], atol=1e-12)
    assert line_coordinate(m, p) == pytest.approx(3.0)


def test_expected_in_view():
    rb = RangeBearingModel()
    pose = np.array([0.0, 0.0, 0.0])
    m = np.array([[5.0, 0.0], [-5.0, 0.0], [50.0, 0.0]])
    ev = rb.expected_in_view(pose, m, np.full((3, 2), np.nan), 30.0, np.pi / 2)
    np.testing.assert_array_equal(ev, [True, False, False])


@pytest.mark.parametrize('model', [RangeBearingModel(), LineModel()])
def test_fused_h_jac_is_bitwise_the_separate_calls(model):
    rng = np.random.default_rng(5)
    pose = np.column_stack((rng.normal(0, 5, 200), rng.normal(0, 5, 200), rng.uniform(-np.pi, np.pi, 200)))
    m = np.column_stack((rng.normal(0, 20, 200), rng.uniform(-np.pi, np.pi, 200)))
    zh, Hx, Hm = model.h_jac(pose, m)
    np.testing.assert_array_equal(zh, model.h(pose, m))
    np.testing.assert_array_equal(Hx, model.jac_pose(pose, m))
    np.testing.assert_array_equal(Hm, model.jac_landmark(pose, m))
