"""RMSE (eq. 37), t confidence intervals, paired CIs, NEES."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from stsoslam_offline.bench.stats import (cloud_moments, mean_ci, nees, nees_bounds, paired_ci, rmse_eq37)


def test_rmse_eq37_uses_the_literal_normalisation():
    truth = np.zeros((5, 3))                   # Ns = 4: five poses k = 0..4
    est = np.zeros((5, 3))
    est[:, 0] = [0, 1, 2, 0, 2]                # squared errors 0, 1, 4, 0, 4 -> sum 9
    assert rmse_eq37(truth, est) == pytest.approx(np.sqrt(9 / 3))
    est[:, 1] = 1.0                            # y errors add 5
    assert rmse_eq37(truth[:, :2], est[:, :2]) == pytest.approx(np.sqrt(14 / 3))
    with pytest.raises(ValueError):
        rmse_eq37(truth, est[:4])


def test_mean_ci_matches_scipy():
    x = np.array([1.0, 2.0, 4.0, 7.0, np.nan])
    ci = mean_ci(x)
    lo, hi = stats.t.interval(0.95, 3, loc=3.5, scale=np.std(x[:4], ddof=1) / 2)
    assert ci.n == 4 and ci.mean == pytest.approx(3.5)
    assert (ci.low, ci.high) == pytest.approx((lo, hi))


def test_paired_ci_is_tighter_than_unpaired_when_runs_vary():
    rng = np.random.default_rng(0)
    run_effect = rng.normal(0, 3.0, 30)        # big run-to-run spread shared by both algorithms
    a = 5 + run_effect + rng.normal(0, 0.1, 30)
    b = 5.3 + run_effect + rng.normal(0, 0.1, 30)
    c = paired_ci(a, b)
    assert c.high < 0 and c.verdict == 'lower'
    assert c.mean_diff == pytest.approx(np.mean(a - b))
    assert c.p_value == pytest.approx(stats.ttest_rel(a, b).pvalue)
    # the unpaired intervals overlap: only pairing reveals the difference
    assert mean_ci(a).high > mean_ci(b).low
    assert paired_ci(b, a).verdict == 'higher'
    assert paired_ci(a, a + rng.normal(0, 1, 30)).verdict == 'no significant difference'


def test_paired_ci_drops_failed_pairs():
    a = np.array([1.0, np.nan, 2.0, 3.0])
    b = np.array([2.0, 1.0, np.nan, 5.0])
    c = paired_ci(a, b)
    assert c.n == 2 and c.mean_diff == pytest.approx(-1.5) and c.wins == 2


def test_cloud_moments_and_nees():
    rng = np.random.default_rng(1)
    poses = rng.normal(0, [1.0, 2.0, 0.1], (4000, 3))
    poses[:, 2] += np.pi                       # straddles the wrap
    poses[:, 2] = (poses[:, 2] + np.pi) % (2 * np.pi) - np.pi
    m, P = cloud_moments(poses, np.zeros(4000))
    assert abs(abs(m[2]) - np.pi) < 0.01
    np.testing.assert_allclose(np.diag(P), [1.0, 4.0, 0.01], rtol=0.08)
    m2, P2 = cloud_moments(poses, np.zeros(4000), np.broadcast_to(np.eye(3), (4000, 3, 3)))
    np.testing.assert_allclose(P2 - P, np.eye(3), atol=1e-12)
    # a consistent Gaussian estimator has mean NEES = dim
    e = rng.normal(0, [1.0, 2.0, 0.1], (20000, 3))
    cov = np.broadcast_to(np.diag([1.0, 4.0, 0.01]), (20000, 3, 3))
    assert nees(e, cov).mean() == pytest.approx(3.0, rel=0.03)
    lo, hi = nees_bounds(3, 10)
    assert lo < 3 < hi and hi == pytest.approx(stats.chi2.ppf(0.975, 30) / 10)
