"""degeneracy.is_degenerate (closed form in a numba loop, the reference deciding near the
threshold) gives degenerate_directions' decision: random line / point sets, corridors, thresholds
placed on the computed sigma, and the fallbacks."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.frontend import degeneracy as dg
from stsoslam_offline.types import LandmarkObservations


def _obs(rng, n_lines, n_points, spread_deg=180.0):
    m = n_lines + n_points
    z = np.empty((m, 2))
    z[:, 0] = rng.uniform(0.3, 15.0, m)
    z[:, 1] = np.deg2rad(rng.uniform(-spread_deg / 2, spread_deg / 2, m))
    A = rng.normal(size=(m, 2, 2)) * rng.uniform(0.005, 0.05, (m, 1, 1))
    R = A @ np.transpose(A, (0, 2, 1)) + np.eye(2) * 1e-6
    kind = np.array([1] * n_lines + [0] * n_points, np.int8)
    return LandmarkObservations(0.0, z, R, kind, -np.ones(m, np.int64), np.full((m, 2, 2), np.nan))


def test_decisions_equal_the_reference(rng):
    n = 0
    for _ in range(400):
        o = _obs(rng, int(rng.integers(0, 5)), int(rng.integers(0, 3)),
                 spread_deg=float(rng.choice([2.0, 20.0, 180.0])))
        for thr in (0.05, 0.5, 2.0):
            assert dg.is_degenerate(o, thr) == dg.degenerate_directions(o, None, thr).degenerate
            n += 1
    assert n == 1200


def test_threshold_on_the_computed_sigma_falls_back(rng, monkeypatch):
    # a threshold exactly at (and a few ulp around) sigma_weak: the closed form must not decide
    calls = []
    real = dg.degenerate_directions

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    o = _obs(rng, 3, 1, spread_deg=60.0)
    sigma = real(o).sigma_weak_m
    assert np.isfinite(sigma)
    monkeypatch.setattr(dg, 'degenerate_directions', counting)
    for thr in (sigma, np.nextafter(sigma, 0.0), np.nextafter(sigma, 10.0)):
        calls.clear()
        assert dg.is_degenerate(o, thr) == real(o, None, thr).degenerate
        assert calls                                       # the reference decided
    calls.clear()
    assert dg.is_degenerate(o, 3.0 * sigma) == real(o, None, 3.0 * sigma).degenerate
    assert not calls                                       # far from it: the closed form


def test_closed_form_eigenvalues_match_eigh(rng):
    for _ in range(200):
        o = _obs(rng, int(rng.integers(1, 6)), int(rng.integers(0, 3)))
        lo, hi = dg._min_eigenvalue_kernel(o.z, o.R, o.kind == 1)
        w = dg.degenerate_directions(o).eigenvalues
        assert abs(lo - w[0]) <= 1e-12 * max(w[1], 1e-300)
        assert abs(hi - w[1]) <= 1e-12 * max(w[1], 1e-300)


@pytest.mark.parametrize('case', ['empty', 'nan', 'parallel', 'numpy'])
def test_edge_cases(rng, monkeypatch, case):
    if case == 'empty':
        o = LandmarkObservations.empty()
    elif case == 'nan':
        o = _obs(rng, 2, 1)
        o.z[0, 1] = np.nan
    elif case == 'parallel':                  # a corridor: two parallel walls, nothing else
        o = _obs(rng, 2, 0)
        o.z[:, 1] = [np.pi / 2, -np.pi / 2]
    else:
        monkeypatch.setattr(dg, 'DECISION_KERNEL', 'numpy')
        o = _obs(rng, 2, 1)
    assert dg.is_degenerate(o) == dg.degenerate_directions(o).degenerate
    if case == 'parallel':
        assert dg.is_degenerate(o)
