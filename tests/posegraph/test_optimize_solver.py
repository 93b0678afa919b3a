"""posegraph.optimize's linear solvers (``refine.lm_solver``): 'spd' (one ordering, no
pivoting) solves the same LM steps as the reference 'superlu' up to round-off."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from stsoslam_offline.config import load_config
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.posegraph.optimize import _SpdSolver, optimize

from tests.posegraph.test_optimize import max_position_error, noisy_graph, square_laps


def _spd(rng, n, density=0.02):
    A = sp.random(n, n, density=density, random_state=np.random.RandomState(int(rng.integers(1e6))))
    A = (A @ A.T + sp.identity(n) * 0.5).tocsc()
    return A


@pytest.mark.parametrize('seed', range(3))
def test_spd_solver_matches_spsolve_on_one_pattern(seed):
    """The first solve finds the ordering; later matrices of the same pattern (new values, as
    in the LM iterations) reuse it and give spsolve's answer to round-off."""
    from scipy.sparse.linalg import spsolve
    rng = np.random.default_rng(seed)
    A = _spd(rng, 300)
    lin = _SpdSolver('spd')
    for it in range(3):
        B = A.copy()
        B.data = B.data * (1.0 + 0.1 * it)
        B = B + sp.diags(np.full(300, 0.1 * it + 1e-3), format='csc')
        b = rng.normal(size=300)
        x = lin.solve(B.tocsc(), b)
        ref = spsolve(B.tocsc(), b)
        np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-12)
    assert lin.order is not None and sorted(lin.order) == list(range(300))


def test_spd_solver_reports_a_singular_matrix_as_nan():
    A = sp.csc_matrix(np.diag([1.0, 0.0, 2.0]))
    assert np.isnan(_SpdSolver('spd').solve(A, np.ones(3))).all()


def test_optimize_with_the_spd_solver_recovers_the_square():
    truth = square_laps()
    ref, _ = noisy_graph(truth, np.random.default_rng(3))
    g, _ = noisy_graph(truth, np.random.default_rng(3))
    r0 = optimize(ref)
    r1 = optimize(g, solver='spd')
    assert max_position_error(g.nodes, truth) < 0.1
    assert max_position_error(g.nodes, ref.nodes) < 1e-6
    assert np.array_equal(r0.active, r1.active)


def test_lm_solver_config():
    assert load_config(None).refine.lm_solver == 'spd'
    assert load_config(None, overrides=['refine.lm_solver=superlu']).refine.lm_solver == 'superlu'
    with pytest.raises(ConfigError):
        load_config(None, overrides=['refine.lm_solver=cholmod'])
    with pytest.raises(ValueError):
        _SpdSolver('cholmod')
