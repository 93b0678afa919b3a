"""Weights in log space and low-variance (systematic) resampling (ALGORITHM §4 step 6)."""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import FilterError

F64 = NDArray[np.float64]


def logsumexp(a: F64) -> float:
    """log Σ exp(a), stable; the same value as ``scipy.special.logsumexp`` (tested), without its
    per-call array-API overhead (~0.5 ms), which matters at one call per observation step."""
    m = np.max(a)
    if not np.isfinite(m):
        return float(m) if m == np.inf else float('-inf') if m == -np.inf else float('nan')
    return float(m + np.log(np.sum(np.exp(a - m))))


def normalise_log_weights(log_w: F64) -> F64:
    """Shift log weights so that logsumexp == 0.

    Raises:
        FilterError: every weight is -inf or NaN (no particle explains the data).
    """
    lse = logsumexp(log_w)
    if not np.isfinite(lse):
        raise FilterError('every particle weight vanished (all log-weights are -inf or NaN); '
                          'the observations are inconsistent with every particle')
    return log_w - lse


def effective_sample_size(log_w: F64) -> float:
    """N_eff = 1 / Σ w² of normalised log weights."""
    w = np.exp(log_w)
    return float(1.0 / np.dot(w, w))


def systematic_resample(log_w: F64, rng: np.random.Generator) -> NDArray[np.intp]:
    """Low-variance resampling: one uniform offset, P evenly spaced pointers.

    Particle i is drawn floor(P wᵢ) or ceil(P wᵢ) times.

    Args:
        log_w: (P,) normalised log weights.
        rng: the run's generator.
    Returns:
        (P,) ancestor indices, non-decreasing.
    """
    P = log_w.shape[0]
    c = np.cumsum(np.exp(log_w))
    c /= c[-1]
    c[-1] = 1.0                                   # guard round-off: every pointer finds a particle
    pointers = (rng.random() + np.arange(P)) / P
    return np.searchsorted(c, pointers, side='right').astype(np.intp)
