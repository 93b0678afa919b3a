"""Statistics for the simulation studies: eq. 37 RMSE, t-based and paired confidence intervals, NEES.

Paired comparisons (every algorithm sees the same noise draws in run i) use the CI of the mean
of the per-run differences, with Student's t (scipy.stats), which is far tighter than comparing
two independent means when run-to-run spread is large (ALGORITHM §6: FastSLAM 2.0's RMSE spreads
2.5-12.6 m over six seeds).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats as _st

from stsoslam_offline.geometry import circular_mean, wrap_angle

F64 = NDArray[np.float64]


def rmse_eq37(true_xy: ArrayLike, est_xy: ArrayLike) -> float:
    """Position RMSE with the paper's literal normalisation (eq. 37, ALGORITHM §6).

    RMSE = sqrt( sum_{k=0}^{Ns} ||p_k - p̂_k||² / (Ns - 1) ): Ns + 1 poses (k = 0 the start) over
    Ns - 1.

    Args:
        true_xy: (Ns + 1, 2) true positions [m] (extra columns, e.g. heading, are ignored).
        est_xy: (Ns + 1, 2) estimated positions [m].
    Returns:
        RMSE [m].
    """
    t = np.asarray(true_xy, float)[:, :2]
    e = np.asarray(est_xy, float)[:, :2]
    if t.shape != e.shape or t.shape[0] < 3:
        raise ValueError(f'rmse_eq37 needs two (Ns + 1, 2) arrays with Ns >= 2, got {t.shape} and {e.shape}')
    ns = t.shape[0] - 1
    return float(np.sqrt(np.sum((t - e) ** 2) / (ns - 1)))


def heading_rmse(true_theta: ArrayLike, est_theta: ArrayLike) -> float:
    """Plain RMSE of the wrapped heading error [rad] (reported apart from eq. 37)."""
    d = wrap_angle(np.asarray(true_theta, float) - np.asarray(est_theta, float))
    return float(np.sqrt(np.mean(d ** 2)))


@dataclass(frozen=True)
class MeanCI:
    """Mean of n samples with the sample std and a two-sided t confidence interval."""
    mean: float
    std: float            # sample std (ddof = 1); 0 for n = 1
    low: float
    high: float
    n: int


def mean_ci(x: ArrayLike, confidence: float = 0.95) -> MeanCI:
    """t-based CI of the mean of ``x`` (NaNs dropped). n = 1 gives an infinite interval."""
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    n = a.shape[0]
    if n == 0:
        return MeanCI(float('nan'), float('nan'), float('nan'), float('nan'), 0)
    m = float(a.mean())
    if n == 1:
        return MeanCI(m, 0.0, float('-inf'), float('inf'), 1)
    s = float(a.std(ddof=1))
    half = float(_st.t.ppf(0.5 + confidence / 2.0, n - 1)) * s / np.sqrt(n)
    return MeanCI(m, s, m - half, m + half, n)


@dataclass(frozen=True)
class PairedComparison:
    """a - b over paired runs: mean difference, its t CI, a two-sided p-value and a verdict."""
    mean_diff: float
    low: float
    high: float
    n: int
    p_value: float
    wins: int             # runs with a < b

    @property
    def verdict(self) -> str:
        """'lower' (a < b: CI entirely below 0), 'higher', or 'no significant difference'."""
        if self.n < 2:
            return 'too few runs'
        if self.high < 0:
            return 'lower'
        if self.low > 0:
            return 'higher'
        return 'no significant difference'


def paired_ci(a: ArrayLike, b: ArrayLike, confidence: float = 0.95) -> PairedComparison:
    """CI of mean(a_i - b_i) over pairs where both are finite (Student's t, n - 1 dof).

    Args:
        a, b: (n,) per-run values of two algorithms on the same runs (same noise draws).
    """
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError(f'paired_ci needs equal shapes, got {a.shape} and {b.shape}')
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    n = d.shape[0]
    if n == 0:
        return PairedComparison(float('nan'), float('nan'), float('nan'), 0, float('nan'), 0)
    m = float(d.mean())
    wins = int(np.sum(d < 0))
    if n == 1:
        return PairedComparison(m, float('-inf'), float('inf'), 1, float('nan'), wins)
    s = float(d.std(ddof=1))
    if s == 0.0:
        p = 1.0 if m == 0.0 else 0.0
        return PairedComparison(m, m, m, n, p, wins)
    se = s / np.sqrt(n)
    half = float(_st.t.ppf(0.5 + confidence / 2.0, n - 1)) * se
    p = float(2.0 * _st.t.sf(abs(m) / se, n - 1))
    return PairedComparison(m, m - half, m + half, n, p, wins)


def cloud_moments(poses: ArrayLike, log_weights: ArrayLike, pose_covs: ArrayLike | None = None
                  ) -> tuple[F64, F64]:
    """Weighted mean and covariance of a particle cloud (mixture covariance).

    cov = sum_k w_k (P_k + d_k d_kᵀ), d_k = x_k - mean with the heading difference wrapped; P_k is the
    particle's own pose covariance (zero right after sampling).

    Args:
        poses: (P, 3); log_weights: (P,) (need not be normalised); pose_covs: (P, 3, 3) or None.
    Returns:
        (3,) mean, (3, 3) covariance.
    """
    x = np.asarray(poses, float)
    lw = np.asarray(log_weights, float)
    w = np.exp(lw - lw.max())
    w /= w.sum()
    mean = np.empty(3)
    mean[:2] = w @ x[:, :2]
    mean[2] = circular_mean(x[:, 2], w)
    d = x - mean
    d[:, 2] = wrap_angle(d[:, 2])
    cov = (d * w[:, None]).T @ d
    if pose_covs is not None:
        cov = cov + np.einsum('k,kij->ij', w, np.asarray(pose_covs, float))
    return mean, 0.5 * (cov + cov.T)


def nees(err: ArrayLike, cov: ArrayLike, jitter: float = 1e-12) -> F64:
    """Normalised estimation error squared eᵀ P⁻¹ e for a batch.

    Args:
        err: (T, d) true - estimate (heading already wrapped).
        cov: (T, d, d) the estimator's covariance; ``jitter``·I is added so that a collapsed cloud
            gives a huge (honest) NEES instead of a LinAlgError.
    Returns:
        (T,) NEES values; expected value d for a consistent estimator.
    """
    e = np.asarray(err, float)
    P = np.asarray(cov, float) + jitter * np.eye(e.shape[-1])
    sol = np.linalg.solve(P, e[..., None])[..., 0]
    return np.einsum('...i,...i->...', e, sol)


def nees_bounds(dim: int, runs: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds for the NEES averaged over ``runs`` runs: chi²(dim·runs) / runs."""
    lo = _st.chi2.ppf((1.0 - confidence) / 2.0, dim * runs) / runs
    hi = _st.chi2.ppf(0.5 + confidence / 2.0, dim * runs) / runs
    return float(lo), float(hi)


def timed_child(cmd: list[str], env: dict | None = None, cwd: str | None = None):
    """Run ``cmd`` as a child process (output captured as text); raise RuntimeError with the
    tail of its stderr when it fails.

    Returns:
        (the CompletedProcess, CPU s of the child and its descendants (user + sys, from
        ``RUSAGE_CHILDREN``), wall s).
    """
    import resource
    import subprocess
    import time

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=cwd)
    w1 = time.perf_counter()
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if res.returncode != 0:
        raise RuntimeError(f'{" ".join(cmd)} failed ({res.returncode}): {res.stderr[-2000:]}')
    return res, cpu, w1 - w0
