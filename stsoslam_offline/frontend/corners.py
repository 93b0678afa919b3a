"""Corners: intersections of adjacent line segments that really meet.

Two segments i, i+1 (consecutive in beam order) give a corner when the angle between them
is at least ``corner_min_angle_deg`` away from 0 deg / 180 deg and the intersection lies within
``corner_max_gap_m`` of the facing end points of both (so a wall seen past an occluding edge
does not make a phantom corner). The corner's covariance is propagated from the two lines'
independent (rho, alpha) covariances through the Jacobian of the intersection

    A p = b,  A = [[cos a1, sin a1], [cos a2, sin a2]],  b = (rho1, rho2)
    dp = A^-1 [[1, -d1.p, 0, 0], [0, 0, 1, -d2.p]] (drho1, da1, drho2, da2),  d = (-sin a, cos a)

and then through range-bearing ``r = |p|, b = atan2(p_y, p_x)``. The two fits share no point
(lines.py cuts segments into disjoint pieces), so the block-diagonal input covariance is exact
to first order.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend.lines import LineSegments
from stsoslam_offline.geometry import wrap_angle

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class Corners:
    """Corner points of one scan, robot frame.

    Attributes:
        xy: (C, 2) corner position [m].
        cov_xy: (C, 2, 2) its covariance [m^2].
        z: (C, 2) (range [m], bearing [rad]) from the robot origin.
        R: (C, 2, 2) covariance of z.
        lines: (C, 2) indices of the two lines (into the scan's LineSegments).
        angle: (C,) angle between the two lines, folded to [0, 90] deg [rad].
    """
    xy: F64
    cov_xy: F64
    z: F64
    R: F64
    lines: I64
    angle: F64

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @staticmethod
    def empty() -> 'Corners':
        return Corners(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)),
                       np.zeros((0, 2), np.int64), np.zeros(0))


def intersect_lines(rho1: F64, a1: F64, c1: F64, rho2: F64, a2: F64, c2: F64) -> tuple[F64, F64]:
    """Intersections of line pairs in Hessian normal form with first-order covariance.

    Args:
        rho1, a1: (C,) first lines; c1: (C, 2, 2) their (rho, alpha) covariance.
        rho2, a2, c2: the second lines.
    Returns:
        p (C, 2) intersection points and cov (C, 2, 2) their covariance.
    """
    ca1, sa1, ca2, sa2 = np.cos(a1), np.sin(a1), np.cos(a2), np.sin(a2)
    det = ca1 * sa2 - sa1 * ca2                                      # sin(a2 - a1)
    inv = np.empty((rho1.shape[0], 2, 2))
    inv[:, 0, 0] = sa2 / det
    inv[:, 0, 1] = -sa1 / det
    inv[:, 1, 0] = -ca2 / det
    inv[:, 1, 1] = ca1 / det
    rr = np.empty((rho1.shape[0], 2))
    rr[:, 0] = rho1
    rr[:, 1] = rho2
    p = np.einsum('cij,cj->ci', inv, rr)
    g1 = -(-sa1 * p[:, 0] + ca1 * p[:, 1])
    g2 = -(-sa2 * p[:, 0] + ca2 * p[:, 1])
    B = np.zeros((rho1.shape[0], 2, 4))
    B[:, 0, 0] = 1.0
    B[:, 0, 1] = g1
    B[:, 1, 2] = 1.0
    B[:, 1, 3] = g2
    J = inv @ B                                                      # (C, 2, 4)
    C = np.zeros((rho1.shape[0], 4, 4))
    C[:, :2, :2] = c1
    C[:, 2:, 2:] = c2
    cov = J @ C @ J.swapaxes(-1, -2)
    return p, 0.5 * (cov + cov.swapaxes(-1, -2))


def to_range_bearing(p: F64, cov: F64) -> tuple[F64, F64]:
    """(C, 2) points with (C, 2, 2) covariances -> (range, bearing) and their covariance."""
    r = np.hypot(p[:, 0], p[:, 1])
    b = np.arctan2(p[:, 1], p[:, 0])
    J = np.empty((p.shape[0], 2, 2))
    J[:, 0, 0] = p[:, 0] / r
    J[:, 0, 1] = p[:, 1] / r
    J[:, 1, 0] = -p[:, 1] / r ** 2
    J[:, 1, 1] = p[:, 0] / r ** 2
    R = J @ cov @ J.swapaxes(-1, -2)
    z = np.empty((p.shape[0], 2))
    z[:, 0] = r
    z[:, 1] = (b + np.pi) % (2.0 * np.pi) - np.pi     # geometry.wrap_angle
    return z, 0.5 * (R + R.swapaxes(-1, -2))


def extract_corners(lines: LineSegments, cfg: FrontendConfig,
                    scan_of_line: I64 | None = None) -> Corners:
    """Corners between consecutive segments of ``lines`` (see the module docstring).

    Args:
        lines: segments of one scan in beam order, or of many scans concatenated.
        cfg: ``corner_min_angle_deg``, ``corner_max_gap_m``.
        scan_of_line: (L,) scan of each segment when ``lines`` spans several scans; only
            segments of the same scan pair up.
    Returns:
        Corners with ``lines`` indexing into ``lines``.
    """
    if len(lines) < 2:
        return Corners.empty()
    i = np.arange(len(lines) - 1)
    if scan_of_line is not None:
        i = i[scan_of_line[:-1] == scan_of_line[1:]]
    j = i + 1
    diff = np.abs(wrap_angle(lines.alpha[j] - lines.alpha[i]))       # [0, pi]
    angle = np.minimum(diff, np.pi - diff)                           # [0, pi/2]
    sharp = angle >= np.deg2rad(cfg.corner_min_angle_deg)
    i, j, angle = i[sharp], j[sharp], angle[sharp]
    if i.size == 0:
        return Corners.empty()
    p, cov = intersect_lines(lines.rho[i], lines.alpha[i], lines.cov[i],
                             lines.rho[j], lines.alpha[j], lines.cov[j])
    # facing ends: the last end of segment i and the first end of segment i+1
    g1 = np.hypot(*(p - lines.endpoints[i, 1]).T)
    g2 = np.hypot(*(p - lines.endpoints[j, 0]).T)
    meet = (g1 <= cfg.corner_max_gap_m) & (g2 <= cfg.corner_max_gap_m)
    p, cov, i, j, angle = p[meet], cov[meet], i[meet], j[meet], angle[meet]
    if i.size == 0:
        return Corners.empty()
    z, R = to_range_bearing(p, cov)
    return Corners(xy=p, cov_xy=cov, z=z, R=R, lines=np.stack((i, j), 1).astype(np.int64),
                   angle=angle)
