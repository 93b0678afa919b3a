"""Does one scan's geometry pin the robot down? (long featureless tunnels see only parallel walls)

The Fisher information of the observations about the robot pose (x, y, theta), evaluated at the
robot (all observations are robot-frame), is

    I = sum_j H_j^T R_j^-1 H_j

with, for a line (rho, alpha) seen from the robot (ALGORITHM §5, rho' = rho - (x cos a + y sin a),
alpha' = alpha - theta):     H = [[-cos a, -sin a, 0], [0, 0, -1]]
and for a point (range r, bearing b):
                             H = [[-cos b, -sin b, 0], [sin b / r, -cos b / r, -1]].

The position information with the heading marginalised is the Schur complement
I_xy - I_xt I_tt^-1 I_tx (2x2). Its eigenvector with the smallest eigenvalue lambda_min is the
weakest direction, and sigma_weak = 1 / sqrt(lambda_min) is the best 1-sigma position accuracy the
scan alone could give along it. A scan is *degenerate* when sigma_weak exceeds
``FrontendConfig.degeneracy_max_sigma_m`` (default 0.5 m): e.g. two tunnel walls 1 deg off
parallel with sigma_rho = 2 cm give sigma_along ~ 1.6 m -> degenerate; a single corner
(sigma ~ 3 cm) or a cross wall makes it well constrained. When a travel direction is given,
``sigma_along_travel_m`` (marginal std along it, with a weak 10 m prior on each axis so that
it stays finite: an unconstrained travel direction reads ~10 m) decides instead, so that a
corridor only seen side-on while turning on the spot is not flagged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stsoslam_offline.jit import njit
from stsoslam_offline.types import LandmarkKind, LandmarkObservations

F64 = NDArray[np.float64]

_PRIOR_SIGMA_M = 10.0    # regulariser of the travel-direction marginal (see below)
_LINE = int(LandmarkKind.LINE)


@dataclass(frozen=True, slots=True)
class DegeneracyInfo:
    """Result of ``degenerate_directions`` (robot frame).

    Attributes:
        degenerate: the observations leave a direction (or the travel direction) unconstrained.
        info_xy: (2, 2) position information, heading marginalised [1/m^2].
        eigenvalues: (2,) ascending eigenvalues of ``info_xy``.
        weak_direction: (2,) unit eigenvector of the smallest eigenvalue.
        sigma_weak_m: 1/sqrt(lambda_min) [m] (inf when singular).
        sigma_along_travel_m: marginal std along the travel direction [m], None without one.
        threshold_m: the threshold used.
    """
    degenerate: bool
    info_xy: F64
    eigenvalues: F64
    weak_direction: F64
    sigma_weak_m: float
    sigma_along_travel_m: float | None
    threshold_m: float


def information_matrix(obs: LandmarkObservations) -> F64:
    """(3, 3) Fisher information of ``obs`` about the robot pose (x, y, theta) at the robot."""
    M = obs.count
    if M == 0:
        return np.zeros((3, 3))
    H = np.zeros((M, 2, 3))
    line = obs.kind == _LINE          # a plain int: comparing with the IntEnum costs ~15 us
    a = obs.z[:, 1]
    ca, sa = np.cos(a), np.sin(a)
    H[:, 0, 0] = -ca
    H[:, 0, 1] = -sa
    H[:, 1, 2] = -1.0
    pt = ~line
    if pt.any():
        r = np.maximum(obs.z[pt, 0], 1e-6)
        H[pt, 1, 0] = sa[pt] / r
        H[pt, 1, 1] = -ca[pt] / r
    Rinv = np.linalg.inv(obs.R)
    return np.einsum('mki,mkl,mlj->ij', H, Rinv, H)


def degenerate_directions(obs: LandmarkObservations, travel_direction: ArrayLike | None = None,
                          max_sigma_m: float = 0.5) -> DegeneracyInfo:
    """Whether the scan's observations constrain the robot position (see the module docstring).

    Args:
        obs: one scan's observations (robot frame), e.g. ``extract_observations``.
        travel_direction: (2,) robot-frame direction of motion (any length; (1, 0) for a robot
            driving forward), or None to test the weakest direction.
        max_sigma_m: threshold on the 1-sigma accuracy [m] (``FrontendConfig.degeneracy_max_sigma_m``).
    Returns:
        ``DegeneracyInfo``.
    """
    I = information_matrix(obs)
    itt = I[2, 2]
    if itt > 1e-12:
        Ixy = I[:2, :2] - (I[:2, 2, None] * I[2, :2]) / itt      # np.outer's product, without its wrapper
    else:
        Ixy = I[:2, :2]
    Ixy = 0.5 * (Ixy + Ixy.T)
    w, v = np.linalg.eigh(Ixy)
    w = np.maximum(w, 0.0)
    lam_min = float(w[0])
    sigma_weak = float(1.0 / np.sqrt(lam_min)) if lam_min > 1e-12 else float('inf')
    sigma_travel = None
    if travel_direction is not None:
        u = np.asarray(travel_direction, float)
        nu = float(np.hypot(u[0], u[1]))
        if nu > 0:
            u = u / nu
            proj = (v.T @ u) ** 2                   # (2,) weights on the eigen-directions
            # Regularised by a 10 m prior: without it, the slight non-parallelism of two fitted
            # corridor walls couples the free axis into the marginal of the constrained one.
            var = proj / (w + 1.0 / _PRIOR_SIGMA_M ** 2)
            sigma_travel = float(np.sqrt(var.sum()))
    decisive = sigma_travel if sigma_travel is not None else sigma_weak
    return DegeneracyInfo(degenerate=bool(decisive > max_sigma_m), info_xy=Ixy, eigenvalues=w,
                          weak_direction=v[:, 0].copy(), sigma_weak_m=sigma_weak,
                          sigma_along_travel_m=sigma_travel, threshold_m=float(max_sigma_m))


# How is_degenerate decides: 'numba' (a compiled closed form, falling back to
# degenerate_directions whenever its answer could depend on rounding) or 'numpy' (always
# degenerate_directions, the reference); the same decisions either way
DECISION_KERNEL = 'numba'

# the closed form's smallest eigenvalue is trusted when it is farther from the threshold
# than this share of the threshold plus this share of the largest eigenvalue (LAPACK's and the
# closed form's eigenvalues differ by a few ulp of the largest; the margins are 10^6 times that)
_MARGIN_REL = 1e-6
_MARGIN_SPREAD = 1e-9


def is_degenerate(obs: LandmarkObservations, max_sigma_m: float = 0.5) -> bool:
    """``degenerate_directions(obs, None, max_sigma_m).degenerate`` (no travel direction): the
    decision the filter loop records per update, without the DegeneracyInfo around it.

    With ``DECISION_KERNEL == 'numba'`` the information and the 2x2 Schur complement's smallest
    eigenvalue come from a closed form in one compiled loop (``_min_eigenvalue_kernel``), and
    the decision sigma_weak > max_sigma_m is read as lambda_min < 1 / max_sigma_m^2; when
    lambda_min lies within a margin of that threshold (see ``_MARGIN_REL``), or anything is not
    finite, ``degenerate_directions`` decides, so the answer is the reference's.
    """
    if DECISION_KERNEL != 'numba' or obs.count == 0 or not max_sigma_m > 0:
        return bool(degenerate_directions(obs, None, max_sigma_m).degenerate)
    lam_min, lam_max = _min_eigenvalue_kernel(np.ascontiguousarray(obs.z, dtype=np.float64),
                                              np.ascontiguousarray(obs.R, dtype=np.float64),
                                              np.ascontiguousarray(obs.kind == _LINE))
    thr = 1.0 / (max_sigma_m * max_sigma_m)
    margin = _MARGIN_REL * thr + _MARGIN_SPREAD * abs(lam_max)
    if not (np.isfinite(lam_min) and np.isfinite(lam_max)) or thr <= 1e-9 \
            or abs(lam_min - thr) <= margin:
        return bool(degenerate_directions(obs, None, max_sigma_m).degenerate)
    return bool(lam_min < thr)


@njit
def _min_eigenvalue_kernel(z, R, line):
    """Smallest and largest eigenvalue of ``degenerate_directions``'s heading-marginalised
    position information (module docstring), from the same H_j and R_j^-1 (2x2 closed form)
    summed over the observations; ``z`` (M, 2), ``R`` (M, 2, 2), ``line`` (M,) bool."""
    i00 = i01 = i02 = i11 = i12 = i22 = 0.0
    for m in range(z.shape[0]):
        a = z[m, 1]
        ca = math.cos(a)
        sa = math.sin(a)
        # H = [[h0, h1, 0], [h3, h4, -1]]
        h0 = -ca
        h1 = -sa
        if line[m]:
            h3 = 0.0
            h4 = 0.0
        else:
            r = max(z[m, 0], 1e-6)
            h3 = sa / r
            h4 = -ca / r
        r00 = R[m, 0, 0]
        r01 = 0.5 * (R[m, 0, 1] + R[m, 1, 0])
        r11 = R[m, 1, 1]
        det = r00 * r11 - r01 * r01
        if not det > 0.0:
            return math.nan, math.nan
        q00 = r11 / det
        q01 = -r01 / det
        q11 = r00 / det
        # H^T Q H for H's columns c0 = (h0, h3), c1 = (h1, h4), c2 = (0, -1)
        i00 += h0 * (q00 * h0 + q01 * h3) + h3 * (q01 * h0 + q11 * h3)
        i01 += h0 * (q00 * h1 + q01 * h4) + h3 * (q01 * h1 + q11 * h4)
        i11 += h1 * (q00 * h1 + q01 * h4) + h4 * (q01 * h1 + q11 * h4)
        i02 += -(h0 * q01 + h3 * q11)
        i12 += -(h1 * q01 + h4 * q11)
        i22 += q11
    if i22 > 1e-12:
        a00 = i00 - i02 * i02 / i22
        a01 = i01 - i02 * i12 / i22
        a11 = i11 - i12 * i12 / i22
    else:
        a00, a01, a11 = i00, i01, i11
    half_tr = 0.5 * (a00 + a11)
    disc = math.sqrt(0.25 * (a00 - a11) ** 2 + a01 * a01)
    lo = half_tr - disc
    hi = half_tr + disc
    # eigh's eigenvalues clipped at 0 (degenerate_directions: np.maximum(w, 0))
    return max(lo, 0.0), max(hi, 0.0)
