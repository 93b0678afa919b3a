"""The speed helpers of the observation models give what the plain formulas give."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.models.observation import (LineModel, RangeBearingModel, TrigCache,
                                                 _in_view, _wrap)


def test_trig_cache_matches_numpy_after_changes():
    rng = np.random.default_rng(0)
    a = rng.uniform(-np.pi, np.pi, (5, 16))
    tc = TrigCache()
    for step in range(6):
        c, s = tc.get(a)
        np.testing.assert_array_equal(c, np.cos(a))
        np.testing.assert_array_equal(s, np.sin(a))
        a = a.copy()
        a[rng.integers(0, 5, 3), rng.integers(0, 16, 3)] = rng.uniform(-3, 3, 3)
        if step == 2:
            a[0, 0] = np.nan
        if step == 3:
            a = np.concatenate((a, rng.uniform(-3, 3, (5, 16))), axis=1)   # capacity grew
    c, s = tc.get(a[::-1])                                               # rows permuted (resampling)
    np.testing.assert_array_equal(c, np.cos(a[::-1]))
    np.testing.assert_array_equal(s, np.sin(a[::-1]))


def test_line_h_with_trig_equals_plain():
    rng = np.random.default_rng(1)
    m = np.column_stack((rng.uniform(-5, 5, 50), rng.uniform(-np.pi, np.pi, 50)))
    pose = rng.normal(0, 2, (50, 3))
    lmod = LineModel()
    np.testing.assert_array_equal(lmod.h(pose, m, (np.cos(m[:, 1]), np.sin(m[:, 1]))), lmod.h(pose, m))


def test_in_view_equals_atan2_form_away_from_the_boundary():
    rng = np.random.default_rng(2)
    dx, dy = rng.uniform(-40, 40, (2, 20000))
    th = rng.uniform(-np.pi, np.pi, 20000)
    for half_fov in (np.pi / 2, np.deg2rad(60), np.deg2rad(170), np.pi):
        b = np.abs(_wrap(np.arctan2(dy, dx) - th))
        ref = (np.hypot(dx, dy) < 30.0) & (b <= half_fov)
        away = (np.abs(b - half_fov) > 1e-9) & (np.abs(np.hypot(dx, dy) - 30.0) > 1e-9)
        got = _in_view(dx, dy, th, 30.0, half_fov)
        np.testing.assert_array_equal(got[away], ref[away])
        assert ref.any() and (~ref).any()
    # the models use it: a point ahead in range is expected, behind or far is not
    pmod = RangeBearingModel()
    pose = np.zeros(3)
    pts = np.array([[5.0, 0.0], [-5.0, 0.0], [50.0, 0.0]])
    np.testing.assert_array_equal(pmod.expected_in_view(pose, pts, None, 30.0, np.pi / 2),
                                  [True, False, False])
