"""Observation models, one per ``LandmarkKind`` (ALGORITHM §5), batched over leading axes.

Each model offers ``h(pose, m)`` (predicted observation), ``g(pose, z)`` (inverse: the landmark
that explains ``z`` from ``pose``), analytic Jacobians ``jac_pose`` (2x3), ``jac_landmark`` (2x2)
and ``jac_g_z`` (2x2, for EKF landmark initialisation), the angle masks of z and m, and
``expected_in_view`` for the landmark life cycle.

- ``RangeBearingModel``: world point m = (x, y); z = (r, b) with
  r = ‖m − p‖, b = wrap(atan2(m_y − y, m_x − x) − θ).
- ``LineModel``: world line in Hessian form m = (ρ, α) (points q with q·(cos α, sin α) = ρ);
  the robot at (x, y, θ) sees ρ' = ρ − (x cos α + y sin α), α' = wrap(α − θ), and if ρ' < 0,
  (ρ', α') ← (−ρ', wrap(α' + π)). h is discontinuous at ρ' = 0; the filters handle this by
  gating (``LineModel.too_close``: lines whose predicted |ρ'| is within ``k`` innovation std of
  zero are not associated), so sigma points never straddle the switch in practice.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.types import LandmarkKind

F64 = NDArray[np.float64]
_TWO_PI = 2.0 * np.pi


def _wrap(a: F64) -> F64:
    return (a + np.pi) % _TWO_PI - np.pi


def _in_view(dx: F64, dy: F64, theta: F64, max_range: float, half_fov: float) -> NDArray[np.bool_]:
    """Within ``max_range`` of the pose and within ±``half_fov`` of its heading θ, elementwise.

    The same test as hypot(dx, dy) < max_range and |wrap(atan2(dy, dx) − θ)| ≤ half_fov, without
    the arc tangent: the angle to the heading is at most half_fov exactly when
    (dx, dy)·(cos θ, sin θ) ≥ cos(half_fov)·‖(dx, dy)‖ (cos decreases on [0, π]); θ is only
    as large as the poses (it broadcasts), so its cosine is cheap.
    """
    d2 = dx * dx + dy * dy
    out = d2 < max_range * max_range
    if half_fov < np.pi:
        dot = dx * np.cos(theta) + dy * np.sin(theta)
        out &= dot >= np.cos(half_fov) * np.sqrt(d2)
    return out


def _range_bearing_jac_landmark(dx: F64, dy: F64) -> F64:
    """(..., 2, 2) ∂(range, bearing)/∂m for the landmark offset (dx, dy) from the sensor."""
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    J = np.empty(dx.shape + (2, 2))
    J[..., 0, 0] = dx / r
    J[..., 0, 1] = dy / r
    J[..., 1, 0] = -dy / q
    J[..., 1, 1] = dx / q
    return J


@dataclass(frozen=True)

class RangeBearingModel:
    """Range-bearing to a point landmark."""
    kind: LandmarkKind = LandmarkKind.POINT
    z_angle: tuple[bool, bool] = (False, True)
    m_angle: tuple[bool, bool] = (False, False)

    def h(self, pose: F64, m: F64) -> F64:
        """(..., 2) (range [m], bearing [rad]) of landmarks ``m`` (..., 2) from poses (..., 3)."""
        dx = m[..., 0] - pose[..., 0]
        dy = m[..., 1] - pose[..., 1]
        out = np.empty(dx.shape + (2,))
        out[..., 0] = np.hypot(dx, dy)
        out[..., 1] = _wrap(np.arctan2(dy, dx) - pose[..., 2])
        return out

    def g(self, pose: F64, z: F64, normalise: bool = True) -> F64:
        """(..., 2) world point seen at ``z`` (..., 2) from ``pose`` (..., 3) (``normalise`` unused)."""
        a = pose[..., 2] + z[..., 1]
        out = np.empty(a.shape + (2,))
        out[..., 0] = pose[..., 0] + z[..., 0] * np.cos(a)
        out[..., 1] = pose[..., 1] + z[..., 0] * np.sin(a)
        return out

    def jac_pose(self, pose: F64, m: F64) -> F64:
        """(..., 2, 3) ∂h/∂pose."""
        dx = m[..., 0] - pose[..., 0]
        dy = m[..., 1] - pose[..., 1]
        q = dx * dx + dy * dy
        r = np.sqrt(q)
        J = np.zeros(dx.shape + (2, 3))
        J[..., 0, 0] = -dx / r
        J[..., 0, 1] = -dy / r
        J[..., 1, 0] = dy / q
        J[..., 1, 1] = -dx / q
        J[..., 1, 2] = -1.0
        return J

    def jac_landmark(self, pose: F64, m: F64) -> F64:
        """(..., 2, 2) ∂h/∂m."""
        return _range_bearing_jac_landmark(m[..., 0] - pose[..., 0], m[..., 1] - pose[..., 1])

    def h_jac(self, pose: F64, m: F64) -> tuple[F64, F64, F64]:
        """``h``, ``jac_pose`` and ``jac_landmark`` in one pass (FastSLAM 2.0): the same arithmetic,
        bitwise the same values (∂h/∂(x, y) = −∂h/∂m exactly: negation is exact).

        Returns:
            (..., 2) ẑ, (..., 2, 3) H_x, (..., 2, 2) H_m.
        """
        dx = m[..., 0] - pose[..., 0]
        dy = m[..., 1] - pose[..., 1]
        out = np.empty(dx.shape + (2,))
        out[..., 0] = np.hypot(dx, dy)
        out[..., 1] = _wrap(np.arctan2(dy, dx) - pose[..., 2])
        Hm = _range_bearing_jac_landmark(dx, dy)
        Hx = np.zeros(dx.shape + (2, 3))
        Hx[..., :2] = -Hm
        Hx[..., 1, 2] = -1.0
        return out, Hx, Hm

    def jac_g_z(self, pose: F64, z: F64, normalise: bool = True) -> F64:
        """(..., 2, 2) ∂g/∂z."""
        a = pose[..., 2] + z[..., 1]
        c, s = np.cos(a), np.sin(a)
        J = np.empty(a.shape + (2, 2))
        J[..., 0, 0] = c
        J[..., 0, 1] = -z[..., 0] * s
        J[..., 1, 0] = s
        J[..., 1, 1] = z[..., 0] * c
        return J

    def wrap_landmark(self, m: F64) -> F64:
        return m

    def expected_in_view(self, pose: F64, m: F64, extents: F64, max_range: float,
                         half_fov: float) -> NDArray[np.bool_]:
        """(...,) True where the point lies within ``max_range`` and ±``half_fov`` of the heading."""
        dx = m[..., 0] - pose[..., 0]
        dy = m[..., 1] - pose[..., 1]
        return _in_view(dx, dy, pose[..., 2], max_range, half_fov)


@dataclass(frozen=True)
class LineModel:
    """Hessian-normal-form line (ρ, α) observed as (ρ', α') in the robot frame."""
    kind: LandmarkKind = LandmarkKind.LINE
    z_angle: tuple[bool, bool] = (False, True)
    m_angle: tuple[bool, bool] = (False, True)

    def _raw(self, pose: F64, m: F64, trig: tuple[F64, F64] | None = None) -> tuple[F64, F64]:
        ca, sa = (np.cos(m[..., 1]), np.sin(m[..., 1])) if trig is None else trig
        rho = m[..., 0] - (pose[..., 0] * ca + pose[..., 1] * sa)
        return rho, m[..., 1] - pose[..., 2]

    def h(self, pose: F64, m: F64, trig: tuple[F64, F64] | None = None) -> F64:
        """(..., 2) (ρ' [m] ≥ 0, α' [rad]) of lines ``m`` (..., 2) seen from poses (..., 3).

        ``trig``: (cos α, sin α) of ``m`` already at hand (e.g. ``TrigCache``), same shape as
        ``m[..., 1]``; the result is the same as without it.
        """
        rho, al = self._raw(pose, m, trig)
        neg = rho < 0
        out = np.empty(rho.shape + (2,))
        out[..., 0] = np.abs(rho)
        out[..., 1] = _wrap(al + np.pi * neg)
        return out

    def signed_rho(self, pose: F64, m: F64) -> F64:
        """(...,) ρ' before the sign flip (its sign says which side of the line the robot is on)."""
        return self._raw(pose, m)[0]

    def g(self, pose: F64, z: F64, normalise: bool = True) -> F64:
        """(..., 2) world line seen as ``z`` (..., 2) from ``pose`` (..., 3).

        With ``normalise`` the result has ρ ≥ 0; without, it stays on the branch α = θ + α'
        (ρ of either sign), which is smooth in z and pose — the filters use that for sigma
        points, because (ρ, α) and (−ρ, α + π) are the same line and h gives both the same z.
        """
        al = pose[..., 2] + z[..., 1]
        rho = z[..., 0] + pose[..., 0] * np.cos(al) + pose[..., 1] * np.sin(al)
        out = np.empty(rho.shape + (2,))
        if normalise:
            neg = rho < 0
            out[..., 0] = np.abs(rho)
            out[..., 1] = _wrap(al + np.pi * neg)
        else:
            out[..., 0] = rho
            out[..., 1] = _wrap(al)
        return out

    def jac_pose(self, pose: F64, m: F64) -> F64:
        """(..., 2, 3) ∂h/∂pose (on the branch h takes at this point)."""
        rho, _ = self._raw(pose, m)
        sgn = np.where(rho < 0, -1.0, 1.0)
        ca, sa = np.cos(m[..., 1]), np.sin(m[..., 1])
        J = np.zeros(rho.shape + (2, 3))
        J[..., 0, 0] = -ca * sgn
        J[..., 0, 1] = -sa * sgn
        J[..., 1, 2] = -1.0
        return J

    def jac_landmark(self, pose: F64, m: F64) -> F64:
        """(..., 2, 2) ∂h/∂m."""
        rho, _ = self._raw(pose, m)
        sgn = np.where(rho < 0, -1.0, 1.0)
        ca, sa = np.cos(m[..., 1]), np.sin(m[..., 1])
        J = np.zeros(rho.shape + (2, 2))
        J[..., 0, 0] = sgn
        J[..., 0, 1] = (pose[..., 0] * sa - pose[..., 1] * ca) * sgn
        J[..., 1, 1] = 1.0
        return J

    def jac_g_z(self, pose: F64, z: F64, normalise: bool = True) -> F64:
        """(..., 2, 2) ∂g/∂z (of the same branch as ``g(pose, z, normalise)``)."""
        al = pose[..., 2] + z[..., 1]
        rho = z[..., 0] + pose[..., 0] * np.cos(al) + pose[..., 1] * np.sin(al)
        sgn = np.where(rho < 0, -1.0, 1.0) if normalise else np.ones_like(rho)
        J = np.zeros(al.shape + (2, 2))
        J[..., 0, 0] = sgn
        J[..., 0, 1] = (-pose[..., 0] * np.sin(al) + pose[..., 1] * np.cos(al)) * sgn
        J[..., 1, 1] = 1.0
        return J

    def h_jac(self, pose: F64, m: F64) -> tuple[F64, F64, F64]:
        """(``h``, ``jac_pose``, ``jac_landmark``) at (pose, m)."""
        return self.h(pose, m), self.jac_pose(pose, m), self.jac_landmark(pose, m)

    def wrap_landmark(self, m: F64) -> F64:
        """Wrap α (ρ may have either sign: the filters keep lines on a smooth branch)."""
        m = m.copy()
        m[..., 1] = _wrap(m[..., 1])
        return m

    def too_close(self, pose: F64, m: F64, S_rho: F64, k: float = 3.0) -> NDArray[np.bool_]:
        """True where the predicted |ρ'| is within ``k`` std (``S_rho`` = innovation variance of ρ)."""
        return np.abs(self.signed_rho(pose, m)) < k * np.sqrt(np.maximum(S_rho, 0.0))

    def expected_in_view(self, pose: F64, m: F64, extents: F64, max_range: float,
                         half_fov: float, trig: tuple[F64, F64] | None = None) -> NDArray[np.bool_]:
        """(...,) True where the midpoint of the known extent is within range and field of view
        (``trig`` as in ``h``)."""
        t = 0.5 * (extents[..., 0] + extents[..., 1])          # NaN extent: never expected
        ca, sa = (np.cos(m[..., 1]), np.sin(m[..., 1])) if trig is None else trig
        px = m[..., 0] * ca - t * sa
        py = m[..., 0] * sa + t * ca
        dx = px - pose[..., 0]
        dy = py - pose[..., 1]
        return _in_view(dx, dy, pose[..., 2], max_range, half_fov)


ObservationModel = RangeBearingModel | LineModel


class TrigCache:
    """cos and sin of a (P, L) table of angles, recomputed only where the angles changed.

    The landmark directions α of the line landmarks change only for the few landmarks a step
    updates or creates, but the association and the life cycle need cos α and sin α of all of
    them at every step. ``get(a)`` compares ``a`` with the angles of the last call (exactly,
    elementwise) and refreshes only the entries that differ, so the values are always those
    ``np.cos(a)``, ``np.sin(a)`` would give. One instance per filter; any table may be passed.
    """

    def __init__(self) -> None:
        self._a: F64 | None = None
        self._c: F64 | None = None
        self._s: F64 | None = None

    def get(self, a: F64) -> tuple[F64, F64]:
        """(cos a, sin a) for the (P, L) angles ``a`` (arrays owned by the cache: do not modify)."""
        if self._a is None or self._a.shape != a.shape:
            self._a = np.array(a, copy=True)
            self._c, self._s = np.cos(self._a), np.sin(self._a)
            return self._c, self._s
        diff = self._a != a                                  # NaN entries always refresh
        if diff.any():
            i = np.nonzero(diff)
            v = a[i]
            self._a[i] = v
            self._c[i] = np.cos(v)
            self._s[i] = np.sin(v)
        return self._c, self._s


def default_observation_models() -> dict[LandmarkKind, ObservationModel]:
    """{POINT: range-bearing, LINE: Hessian line}."""
    return {LandmarkKind.POINT: RangeBearingModel(), LandmarkKind.LINE: LineModel()}


def line_point(m: F64, t: F64) -> F64:
    """(..., 2) point ρ(cos α, sin α) + t(−sin α, cos α) on world lines ``m`` (..., 2)."""
    ca, sa = np.cos(m[..., 1]), np.sin(m[..., 1])
    return np.stack((m[..., 0] * ca - t * sa, m[..., 0] * sa + t * ca), axis=-1)


def line_coordinate(m: F64, pts: F64) -> F64:
    """(...,) coordinate t of world points ``pts`` (..., 2) projected on lines ``m`` (..., 2)."""
    return -pts[..., 0] * np.sin(m[..., 1]) + pts[..., 1] * np.cos(m[..., 1])
