"""Log weights and systematic resampling."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp as scipy_logsumexp

from stsoslam_offline.errors import FilterError
from stsoslam_offline.filters.resampling import (effective_sample_size, logsumexp,
                                                 normalise_log_weights, systematic_resample)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(min_value=-50, max_value=0), min_size=1, max_size=60),
       st.integers(min_value=0, max_value=2 ** 32 - 1))
def test_systematic_draws_floor_or_ceil(raw, seed):
    lw = normalise_log_weights(np.array(raw))
    P = lw.size
    idx = systematic_resample(lw, np.random.default_rng(seed))
    assert idx.shape == (P,)
    counts = np.bincount(idx, minlength=P)
    expected = P * np.exp(lw)
    assert np.all(counts >= np.floor(expected - 1e-9))
    assert np.all(counts <= np.ceil(expected + 1e-9))
    assert np.all(np.diff(idx) >= 0)


def test_zero_weight_particles_never_drawn():
    lw = normalise_log_weights(np.array([0.0, -np.inf, 0.0, -np.inf]))
    idx = systematic_resample(lw, np.random.default_rng(0))
    assert set(idx.tolist()) <= {0, 2}


def test_logsumexp_matches_scipy_and_normalises():
    rng = np.random.default_rng(1)
    a = rng.normal(size=30) * 300
    assert logsumexp(a) == pytest.approx(float(scipy_logsumexp(a)), rel=1e-12)
    lw = normalise_log_weights(a)
    assert float(scipy_logsumexp(lw)) == pytest.approx(0.0, abs=1e-12)
    assert logsumexp(np.array([-np.inf, -np.inf])) == -np.inf


def test_ess_bounds_and_all_dead_raises():
    P = 10
    assert effective_sample_size(np.full(P, -np.log(P))) == pytest.approx(P)
    lw = np.full(P, -np.inf)
    lw[3] = 0.0
    assert effective_sample_size(lw) == pytest.approx(1.0)
    with pytest.raises(FilterError, match='every particle weight vanished'):
        normalise_log_weights(np.full(P, -np.inf))
