"""The fast association agrees with the reference (dense) implementation it replaced."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.association import (associate_unknown, greedy_assign,
                                                  greedy_assign_candidates)
from stsoslam_offline.models.motion import OdometryModel
from stsoslam_offline.models.observation import LineModel, RangeBearingModel
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, LandmarkSet

from .assoc_cases import random_candidate_tables
from .assoc_reference import associate_unknown_reference, greedy_assign_dense


def _scene(rng: np.random.Generator, P: int = 12, L: int = 64, n_lines: int = 30, n_pts: int = 14,
           M_lines: int = 7, M_pts: int = 4):
    """Particles near the origin, a mix of line and point landmarks (some slots inactive, some
    shared between particles as after resampling), observations of some of them plus clutter."""
    lm = LandmarkSet.empty(P, L)
    lmod, pmod = LineModel(), RangeBearingModel()
    lines = np.column_stack((rng.uniform(-8, 8, n_lines), rng.uniform(-np.pi, np.pi, n_lines)))
    lines[: n_lines // 2, 1] = rng.choice([0.0, np.pi / 2, -np.pi / 2, np.pi - 1e-9], n_lines // 2)
    pts = rng.uniform(-10, 10, (n_pts, 2))
    base_m = np.concatenate((lines, pts))
    base_k = np.r_[np.full(n_lines, LandmarkKind.LINE), np.full(n_pts, LandmarkKind.POINT)]
    n = base_m.shape[0]
    for p in range(P):
        perm = rng.permutation(L)[:n]                                   # scattered slots
        jitter = rng.normal(0, 0.03, (n, 2)) * (rng.random((n, 1)) < 0.6)
        lm.means[p, perm] = base_m + jitter
        lm.kind[p, perm] = base_k
        lm.active[p, perm] = rng.random(n) < 0.85
        lm.covs[p, perm] = np.diag([0.02, 0.004]) * rng.uniform(0.5, 2, (n, 1, 1))
        t0 = rng.uniform(-6, 0, n)
        lm.extents[p, perm, 0] = t0
        lm.extents[p, perm, 1] = t0 + rng.uniform(0.5, 8, n)
        lm.extents[p, perm[rng.random(n) < 0.1]] = np.nan
    xbar = np.column_stack((rng.normal(0, 0.2, (P, 2)), rng.normal(0, 0.05, P)))
    true_pose = np.zeros(3)
    jl = rng.choice(n_lines, M_lines, replace=False)
    jp = rng.choice(n_pts, M_pts, replace=False)
    zl = lmod.h(true_pose, lines[jl]) + rng.normal(0, [0.03, 0.01], (M_lines, 2))
    zp = pmod.h(true_pose, pts[jp]) + rng.normal(0, [0.05, 0.01], (M_pts, 2))
    zl[-1] = [rng.uniform(0.5, 5), rng.uniform(-np.pi, np.pi)]         # clutter
    z = np.concatenate((zl, zp))
    M = z.shape[0]
    R = np.tile(np.diag([0.03 ** 2, 0.01 ** 2]), (M, 1, 1))
    R[:, 0, 1] = R[:, 1, 0] = 1e-5
    kind = np.r_[np.full(M_lines, LandmarkKind.LINE), np.full(M_pts, LandmarkKind.POINT)].astype(np.int8)
    ends = np.full((M, 2, 2), np.nan)
    ends[:M_lines, 0] = [1.0, -2.0]
    ends[:M_lines, 1] = [1.0, 2.0]
    ends[:M_lines] += rng.normal(0, 2, (M_lines, 1, 2))
    obs = LandmarkObservations(0.0, z, R, kind, np.full(M, -1, np.int64), ends)
    return xbar, lm, obs


@pytest.mark.parametrize('algorithm', ['stsoslam', 'cdfastslam', 'fastslam2'])
def test_fast_association_equals_reference(algorithm):
    rng = np.random.default_rng(7)
    filt = make_filter(FilterConfig(algorithm=algorithm, num_particles=12), OdometryModel())
    models = {LandmarkKind.LINE: LineModel(), LandmarkKind.POINT: RangeBearingModel()}
    n_assoc = 0
    for trial in range(12):
        xbar, lm, obs = _scene(rng)
        if filt.sqrt_form:
            U = np.tril(rng.normal(0, 0.05, (12, 3, 3)))
        else:
            A = rng.normal(0, 0.05, (12, 3, 3))
            U = A @ np.swapaxes(A, -1, -2)
        for K in (1, 3, 5):
            args = (xbar, U, lm, obs, models, filt._innovation, 4.0, 25.0, K, 1.0, 3.0)
            a_ref, d_ref = associate_unknown_reference(*args)
            a_new, d_new = associate_unknown(*args)
            np.testing.assert_array_equal(a_new, a_ref)
            np.testing.assert_array_equal(np.isinf(d_new), np.isinf(d_ref))
            fin = np.isfinite(d_ref)
            np.testing.assert_allclose(d_new[fin], d_ref[fin], rtol=1e-9, atol=1e-12)
            a_lean, none = associate_unknown(*args, return_d2=False)
            assert none is None
            np.testing.assert_array_equal(a_lean, a_ref)
            n_assoc += int((a_ref >= 0).sum())
    assert n_assoc > 50          # the scenes do associate (the comparison is not all NEW)


def test_fast_association_no_landmarks_all_new():
    filt = make_filter(FilterConfig(num_particles=3), OdometryModel())
    _, _, obs = _scene(np.random.default_rng(1), P=3)
    lm = LandmarkSet.empty(3, 8)
    a, d2 = associate_unknown(np.zeros((3, 3)), np.zeros((3, 3, 3)), lm, obs, filt.models,
                              filt._innovation, 4.0, 25.0)
    assert (a == -1).all() and np.isinf(d2).all()


def test_greedy_candidates_equals_dense_with_ties():
    rng = np.random.default_rng(3)
    for _ in range(150):
        P, M, L = 4, int(rng.integers(1, 7)), int(rng.integers(1, 9))
        K = int(rng.integers(1, L + 1))
        slots, d2c, dense = random_candidate_tables(rng, P, M, L, K, [0.5, 1.0, 2.0, 3.9, 10.0, 30.0])
        ref = greedy_assign_dense(dense, 4.0, 25.0)
        np.testing.assert_array_equal(greedy_assign_candidates(slots, d2c, 4.0, 25.0, min(M, L)), ref)
        np.testing.assert_array_equal(greedy_assign(dense, 4.0, 25.0), ref)
