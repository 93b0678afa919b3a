"""Loop-edge verification before a loop enters the pose graph (``refine.verify_*``).

A loop edge's information (``constraints.edge_information``) is the registration's Gauss–Newton
information scaled to ``refine.information_points`` independent points, plus a floor: that is
the weight the graph gives it. The registration's own degeneracy test
(``refine.loop_degenerate_sigma_m`` on the *unscaled* information, summed over hundreds of
inliers) almost never fires, so a loop matched in a corridor, or along a rib, can enter the graph
with a weak axis along which it slid to the wrong place and still carry a few-centimetre σ.

``accept_loop`` rejects a loop whose graph information leaves a translational σ above
``refine.verify_max_sigma_m`` along its weakest direction. Measured (session 5, benchmarks/
floorplan/FINDINGS.md): on the simulated corridor seed 1 the four wrong loops at the revisit
(0.44–1.03 m off along the corridor) had σ 0.041–0.115 m, the three right ones 0.028–0.032 m; on
the mine seed 10 every one of the six loops more than 0.1 m off had σ ≥ 0.084 m.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def translation_sigma_max(information: F64) -> float:
    """Largest translational standard deviation [m] of an edge with (3, 3) SPD ``information``:
    the square root of the largest eigenvalue of the covariance's (x, y) block."""
    cov = np.linalg.inv(np.asarray(information, float))
    w = np.linalg.eigvalsh(0.5 * (cov[:2, :2] + cov[:2, :2].T))
    return float(np.sqrt(max(float(w[-1]), 0.0)))


def accept_loop(edge: tuple, max_sigma_m: float | None) -> bool:
    """Whether a loop edge ``(i, j, z (3,), Ω (3, 3))`` may enter the graph.

    Args:
        edge: the loop edge as ``constraints.loop_edge`` returns it.
        max_sigma_m: largest translational σ [m] allowed along the edge's weakest direction
            (None: every edge is accepted).
    """
    if max_sigma_m is None:
        return True
    return translation_sigma_max(edge[3]) <= max_sigma_m
