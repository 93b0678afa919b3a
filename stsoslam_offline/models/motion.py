"""Motion models x_t = f(x_{t-1}, u_t + v), v ~ N(0, Q(u, dt)) (ALGORITHM §5).

Both models are batched over any leading axes of the pose and of the noise, expose the noise
covariance ``Q(u, dt)`` (paper's Q; r noise dimensions), and analytic Jacobians wrt the state
(``F_x``, 3x3) and the noise (``F_v``, 3xr) for FastSLAM 2.0. The derivative-free filters only
call ``f``.

- ``CarModel``: the ACFR simulator's vehicle, u = (V [m/s], G [rad]), wheelbase B,
  x' = x + V dt cos(θ+G), y' = y + V dt sin(θ+G), θ' = wrap(θ + V dt sin(G) / B).
- ``OdometryModel``: real logs, u = robot-frame increment (dx, dy, dθ); additive noise in the
  increment whose std grows with the motion (Thrun's alphas), f(x, u + v) = x ⊕ (u + v).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.config import MotionConfig
from stsoslam_offline.errors import ConfigError

F64 = NDArray[np.float64]

_TWO_PI = 2.0 * np.pi


def _wrap(a: F64) -> F64:
    return (a + np.pi) % _TWO_PI - np.pi


def _readonly(a: F64) -> F64:
    a.setflags(write=False)
    return a


def _compose_cs(x: F64, d: F64, c: F64, s: F64) -> F64:
    """(..., 3) x ⊕ d given c, s = cos, sin of x's heading (the odometry model's f)."""
    dx, dy, dth = d[..., 0], d[..., 1], d[..., 2]
    ox = x[..., 0] + c * dx - s * dy
    out = np.empty(ox.shape + (3,))
    out[..., 0] = ox
    out[..., 1] = x[..., 1] + s * dx + c * dy
    out[..., 2] = _wrap(x[..., 2] + dth)
    return out



def _jac_state_cs(x: F64, u: F64, c: F64, s: F64) -> F64:
    """(..., 3, 3) ∂(x ⊕ u)/∂x given c, s = cos, sin of x's heading."""
    J = np.zeros(x.shape[:-1] + (3, 3))
    J[..., 0, 0] = J[..., 1, 1] = J[..., 2, 2] = 1.0
    J[..., 0, 2] = -s * u[0] - c * u[1]
    J[..., 1, 2] = c * u[0] - s * u[1]
    return J


def _jac_noise_cs(x: F64, c: F64, s: F64) -> F64:
    """(..., 3, 3) ∂(x ⊕ (u + v))/∂v: the rotation of the increment into the world."""
    J = np.zeros(x.shape[:-1] + (3, 3))
    J[..., 0, 0] = c
    J[..., 0, 1] = -s
    J[..., 1, 0] = s
    J[..., 1, 1] = c
    J[..., 2, 2] = 1.0
    return J

@dataclass(frozen=True)
class CarModel:
    """ACFR car-like vehicle (front-wheel steered bicycle), control u = (V, G).

    Attributes:
        wheelbase_m: B [m].
        sigma_v_mps: std of the speed noise [m/s].
        sigma_g_rad: std of the steering noise [rad].
    """
    wheelbase_m: float = 4.0
    sigma_v_mps: float = 0.3
    sigma_g_rad: float = np.deg2rad(3.0)

    noise_dim: int = 2

    def f(self, x: F64, u: F64, v: F64 | None, dt: float) -> F64:
        """Propagate poses.

        Args:
            x: (..., 3) poses.
            u: (2,) control (V [m/s], G [rad]).
            v: (..., 2) control noise broadcasting against ``x``'s leading axes, or None.
            dt: time step [s].
        Returns:
            (..., 3) new poses, heading wrapped.
        """
        if v is None:
            V, G = float(u[0]), float(u[1])
        else:
            V = u[0] + v[..., 0]
            G = u[1] + v[..., 1]
        a = x[..., 2] + G
        vdt = V * dt
        out = np.empty(np.shape(a) + (3,))
        out[..., 0] = x[..., 0] + vdt * np.cos(a)
        out[..., 1] = x[..., 1] + vdt * np.sin(a)
        out[..., 2] = _wrap(x[..., 2] + vdt * np.sin(G) / self.wheelbase_m)
        return out

    def Q(self, u: F64, dt: float) -> F64:
        """(2, 2) control noise covariance diag(σV², σG²) (constant: one read-only array per model)."""
        return self._Q_const

    def Q_sqrt(self, u: F64, dt: float) -> F64:
        """(2, 2) lower-triangular factor of Q (constant, read-only)."""
        return self._Q_sqrt_const

    def Q_diag(self, u: F64, dt: float) -> F64:
        """(2,) the diagonal of Q (Q is diagonal), read-only."""
        return self._Q_diag_const

    @cached_property
    def _Q_diag_const(self) -> F64:
        return _readonly(np.array([self.sigma_v_mps ** 2, self.sigma_g_rad ** 2]))

    @cached_property
    def _Q_const(self) -> F64:
        return _readonly(np.diag([self.sigma_v_mps ** 2, self.sigma_g_rad ** 2]))

    @cached_property
    def _Q_sqrt_const(self) -> F64:
        return _readonly(np.diag([self.sigma_v_mps, self.sigma_g_rad]))

    def f_jac(self, x: F64, u: F64, dt: float) -> tuple[F64, F64, F64]:
        """``f(x, u, None, dt)``, ``jac_state`` and ``jac_noise`` in one pass (FastSLAM 2.0's prediction).

        The same arithmetic as the three separate calls, element for element (so bitwise the same
        results), with cos/sin of θ + G evaluated once.

        Args:
            x: (P, 3) poses.
            u: (2,) control (V [m/s], G [rad]).
            dt: time step [s].
        Returns:
            (P, 3) new poses, (P, 3, 3) ∂f/∂x, (P, 3, 2) ∂f/∂v.
        """
        V, G = float(u[0]), float(u[1])
        a = x[..., 2] + G
        ca, sa = np.cos(a), np.sin(a)
        vdt = V * dt
        sG = np.sin(G)
        B = self.wheelbase_m
        out = np.empty(x.shape)
        out[..., 0] = x[..., 0] + vdt * ca
        out[..., 1] = x[..., 1] + vdt * sa
        out[..., 2] = _wrap(x[..., 2] + vdt * sG / B)
        Fx = np.zeros(x.shape[:-1] + (3, 3))
        Fx[..., 0, 0] = Fx[..., 1, 1] = Fx[..., 2, 2] = 1.0
        mvdt = -V * dt
        Fx[..., 0, 2] = mvdt * sa
        Fx[..., 1, 2] = vdt * ca
        Fv = np.empty(x.shape[:-1] + (3, 2))
        Fv[..., 0, 0] = dt * ca
        Fv[..., 0, 1] = mvdt * sa
        Fv[..., 1, 0] = dt * sa
        Fv[..., 1, 1] = vdt * ca
        Fv[..., 2, 0] = dt * sG / B
        Fv[..., 2, 1] = vdt * np.cos(G) / B
        return out, Fx, Fv

    def compose_steps(self, x: F64, us: F64, V: F64, dts: F64) -> F64:
        """k steps x_k = f(… f(x, u₁ + v₁) …, u_k + v_k) in closed form (the sigma-point filters'
        composed prediction): the heading increments V dt sin(G)/B do not depend on the state,
        so the headings are a cumulative sum and the position a sum of V dt (cos, sin)(θ_{j−1} + G).
        The same values as k calls of ``f`` up to round-off (the sums are ordered differently;
        the heading is wrapped once at the end instead of every step).

        Args:
            x: (..., n, 3) start poses (e.g. particles × sigma points).
            us: (k, 2) controls (V, G).
            V: (k, n, 2) control noise of each step and point.
            dts: (k,) time steps [s].
        Returns:
            (..., n, 3) poses after the k steps.
        """
        Vel = us[:, 0, None] + V[..., 0]                                   # (k, n)
        G = us[:, 1, None] + V[..., 1]
        vdt = Vel * dts[:, None]
        dth = vdt * np.sin(G) / self.wheelbase_m
        before = np.cumsum(dth, axis=0)
        before[1:] = before[:-1].copy()
        before[0] = 0.0                                                    # Σ_{i<j} Δθ_i
        a = x[..., None, :, 2] + (before + G)                              # (..., k, n)
        out = np.empty(x.shape)
        out[..., 0] = x[..., 0] + (vdt * np.cos(a)).sum(axis=-2)
        out[..., 1] = x[..., 1] + (vdt * np.sin(a)).sum(axis=-2)
        out[..., 2] = _wrap(x[..., 2] + dth.sum(axis=0))
        return out

    def f_lin(self, x: F64, u: F64, dt: float) -> tuple[F64, tuple]:
        """``f(x, u, None, dt)`` (the same values) and the per-particle terms ``shear_batch`` needs
        to form this step's Jacobians later (FastSLAM 2.0's deferred prediction): (cos, sin) of θ + G.

        Args:
            x: (P, 3) poses; u: (2,) control (V [m/s], G [rad]); dt: time step [s].
        Returns:
            (P, 3) new poses, (cos(θ+G), sin(θ+G)) each (P,).
        """
        V, G = float(u[0]), float(u[1])
        a = x[:, 2] + G
        ca, sa = np.cos(a), np.sin(a)
        vdt = V * dt
        out = np.empty(x.shape)
        out[:, 0] = x[:, 0] + vdt * ca
        out[:, 1] = x[:, 1] + vdt * sa
        out[:, 2] = _wrap(x[:, 2] + vdt * np.sin(G) / self.wheelbase_m)
        return out, (ca, sa)

    def shear_batch(self, lins: list[tuple], controls: list) -> tuple[F64, F64]:
        """The Jacobian terms of k steps at once from their ``f_lin`` terms.

        Args:
            lins: k ``f_lin`` terms ((P,) cos, (P,) sin of θ + G).
            controls: the k ``ControlInput`` (u = (V, G), dt).
        Returns:
            (k, P, 3) w_j (∂f/∂x = I + w_j e₂ᵀ, as ``f_shear``), (k, P, 3, 2) ∂f/∂v diag(√q).
        """
        CA = np.stack([l[0] for l in lins])                              # (k, P)
        SA = np.stack([l[1] for l in lins])
        u = np.array([c.u for c in controls], float)                     # (k, 2)
        dt = np.array([c.dt for c in controls], float)[:, None]
        V, G = u[:, 0, None], u[:, 1, None]
        vdt = V * dt
        B = self.wheelbase_m
        k, P = CA.shape
        W = np.zeros((k, P, 3))
        W[..., 0] = -vdt * SA
        W[..., 1] = vdt * CA
        sv, sg = self.sigma_v_mps, self.sigma_g_rad
        Fq = np.empty((k, P, 3, 2))
        Fq[..., 0, 0] = (dt * sv) * CA
        Fq[..., 0, 1] = W[..., 0] * sg
        Fq[..., 1, 0] = (dt * sv) * SA
        Fq[..., 1, 1] = W[..., 1] * sg
        Fq[..., 2, 0] = dt * np.sin(G) / B * sv
        Fq[..., 2, 1] = vdt * np.cos(G) / B * sg
        return W, Fq

    def f_shear(self, x: F64, u: F64, dt: float) -> tuple[F64, F64, F64]:
        """``f(x, u, None, dt)``, the heading column of ∂f/∂x and ∂f/∂v (FastSLAM 2.0's closed-form
        prediction, ``filters.fastslam2.shear_predict``): ∂f/∂x = I + w e₂ᵀ.

        Args:
            x: (P, 3) poses.
            u: (2,) control (V [m/s], G [rad]).
            dt: time step [s].
        Returns:
            (P, 3) new poses, (P, 3) w = (−V dt sin(θ+G), V dt cos(θ+G), 0), (P, 3, 2) ∂f/∂v —
            the same values as ``f_jac`` (same arithmetic).
        """
        V, G = float(u[0]), float(u[1])
        a = x[:, 2] + G
        ca, sa = np.cos(a), np.sin(a)
        vdt = V * dt
        sG = np.sin(G)
        B = self.wheelbase_m
        P = x.shape[0]
        out = np.empty((P, 3))
        out[:, 0] = x[:, 0] + vdt * ca
        out[:, 1] = x[:, 1] + vdt * sa
        out[:, 2] = _wrap(x[:, 2] + vdt * sG / B)
        w = np.zeros((P, 3))
        mvdt = -V * dt
        w[:, 0] = mvdt * sa
        w[:, 1] = vdt * ca
        Fv = np.empty((P, 3, 2))
        Fv[:, 0, 0] = dt * ca
        Fv[:, 0, 1] = w[:, 0]
        Fv[:, 1, 0] = dt * sa
        Fv[:, 1, 1] = w[:, 1]
        Fv[:, 2, 0] = dt * sG / B
        Fv[:, 2, 1] = vdt * np.cos(G) / B
        return out, w, Fv

    def jac_state(self, x: F64, u: F64, dt: float) -> F64:
        """(..., 3, 3) ∂f/∂x at zero noise."""
        V, G = float(u[0]), float(u[1])
        a = x[..., 2] + G
        J = np.zeros(x.shape[:-1] + (3, 3))
        J[..., 0, 0] = J[..., 1, 1] = J[..., 2, 2] = 1.0
        J[..., 0, 2] = -V * dt * np.sin(a)
        J[..., 1, 2] = V * dt * np.cos(a)
        return J

    def jac_noise(self, x: F64, u: F64, dt: float) -> F64:
        """(..., 3, 2) ∂f/∂v at zero noise."""
        V, G = float(u[0]), float(u[1])
        a = x[..., 2] + G
        ca, sa = np.cos(a), np.sin(a)
        J = np.zeros(x.shape[:-1] + (3, 2))
        J[..., 0, 0] = dt * ca
        J[..., 0, 1] = -V * dt * sa
        J[..., 1, 0] = dt * sa
        J[..., 1, 1] = V * dt * ca
        J[..., 2, 0] = dt * np.sin(G) / self.wheelbase_m
        J[..., 2, 1] = V * dt * np.cos(G) / self.wheelbase_m
        return J


@dataclass(frozen=True)
class OdometryModel:
    """Odometry increments u = (dx, dy, dθ) in the robot frame, noise added to the increment.

    σ_trans = a_tm |d| + a_tr |dθ| (floored at ``min_sigma_xy_m``), σ_rot = a_rm |d| + a_rr |dθ|
    (floored at ``min_sigma_theta_rad``), with d = hypot(dx, dy); Q = diag(σ_t², σ_t², σ_r²).
    """
    alpha_trans_per_m: float = 0.05
    alpha_trans_per_rad: float = 0.01
    alpha_rot_per_m: float = 0.02
    alpha_rot_per_rad: float = 0.05
    min_sigma_xy_m: float = 0.005
    min_sigma_theta_rad: float = np.deg2rad(0.2)

    noise_dim: int = 3

    def f(self, x: F64, u: F64, v: F64 | None, dt: float) -> F64:
        """(..., 3) x ⊕ (u + v); ``v`` (..., 3) or None. ``dt`` is unused (kept for the interface)."""
        d = u if v is None else u + v
        return _compose_cs(x, d, np.cos(x[..., 2]), np.sin(x[..., 2]))

    def sigmas(self, u: F64) -> tuple[float, float]:
        """(σ_trans [m], σ_rot [rad]) for the increment ``u``."""
        d = float(np.hypot(u[0], u[1]))
        dth = abs(float(u[2]))
        st = max(self.alpha_trans_per_m * d + self.alpha_trans_per_rad * dth, self.min_sigma_xy_m)
        sr = max(self.alpha_rot_per_m * d + self.alpha_rot_per_rad * dth, self.min_sigma_theta_rad)
        return st, sr

    def Q(self, u: F64, dt: float) -> F64:
        """(3, 3) increment noise covariance."""
        st, sr = self.sigmas(u)
        return np.diag([st * st, st * st, sr * sr])

    def Q_diag(self, u: F64, dt: float) -> F64:
        """(3,) the diagonal of Q (Q is diagonal)."""
        st, sr = self.sigmas(u)
        return np.array([st * st, st * st, sr * sr])

    def Q_sqrt(self, u: F64, dt: float) -> F64:
        st, sr = self.sigmas(u)
        return np.diag([st, st, sr])

    def f_jac(self, x: F64, u: F64, dt: float) -> tuple[F64, F64, F64]:
        """``f(x, u, None, dt)``, ``jac_state`` and ``jac_noise`` in one pass (same arithmetic,
        bitwise the same results; cos/sin of θ once). Shapes (P, 3), (P, 3, 3), (P, 3, 3)."""
        c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
        out = _compose_cs(x, u, c, s)
        return out, _jac_state_cs(x, u, c, s), _jac_noise_cs(x, c, s)

    def compose_steps(self, x: F64, us: F64, V: F64, dts: F64) -> F64:
        """k steps x_k = x ⊕ (u₁ + v₁) ⊕ … ⊕ (u_k + v_k) in closed form (as ``CarModel.compose_steps``):
        headings by a cumulative sum, positions by the sum of the rotated increments.

        Args:
            x: (..., n, 3) start poses; us: (k, 3) increments; V: (k, n, 3) noise; dts: unused.
        Returns:
            (..., n, 3) poses after the k steps (round-off apart, k calls of ``f``).
        """
        d = us[:, None, :] + V                                             # (k, n, 3)
        before = np.cumsum(d[..., 2], axis=0)
        before[1:] = before[:-1].copy()
        before[0] = 0.0
        th = x[..., None, :, 2] + before                                   # (..., k, n) heading before step j
        c, s = np.cos(th), np.sin(th)
        out = np.empty(x.shape)
        out[..., 0] = x[..., 0] + (c * d[..., 0] - s * d[..., 1]).sum(axis=-2)
        out[..., 1] = x[..., 1] + (s * d[..., 0] + c * d[..., 1]).sum(axis=-2)
        out[..., 2] = _wrap(x[..., 2] + d[..., 2].sum(axis=0))
        return out

    def f_lin(self, x: F64, u: F64, dt: float) -> tuple[F64, tuple]:
        """``f(x, u, None, dt)`` (the same values) and (cos θ, sin θ) of the poses, the terms
        ``shear_batch`` needs (FastSLAM 2.0's deferred prediction)."""
        c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
        return _compose_cs(x, u, c, s), (c, s)

    def shear_batch(self, lins: list[tuple], controls: list) -> tuple[F64, F64]:
        """(k, P, 3) w_j and (k, P, 3, 3) ∂f/∂v diag(√q) of k steps from their ``f_lin`` terms
        (as ``CarModel.shear_batch``)."""
        C = np.stack([l[0] for l in lins])                               # (k, P)
        S = np.stack([l[1] for l in lins])
        u = np.array([c.u for c in controls], float)                     # (k, 3)
        sq = np.array([[st, st, sr] for st, sr in (self.sigmas(c.u) for c in controls)])   # √q (k, 3)
        u0, u1 = u[:, 0, None], u[:, 1, None]
        k, P = C.shape
        W = np.zeros((k, P, 3))
        W[..., 0] = -S * u0 - C * u1
        W[..., 1] = C * u0 - S * u1
        Fq = np.zeros((k, P, 3, 3))
        Fq[..., 0, 0] = C * sq[:, 0, None]
        Fq[..., 0, 1] = -S * sq[:, 1, None]
        Fq[..., 1, 0] = S * sq[:, 0, None]
        Fq[..., 1, 1] = C * sq[:, 1, None]
        Fq[..., 2, 2] = sq[:, 2, None]
        return W, Fq

    def f_shear(self, x: F64, u: F64, dt: float) -> tuple[F64, F64, F64]:
        """``f(x, u, None, dt)``, the heading column of ∂f/∂x and ∂f/∂v (FastSLAM 2.0's closed-form
        prediction, ``filters.fastslam2.shear_predict``): ∂f/∂x = I + w e₂ᵀ.

        Returns:
            (P, 3) new poses, (P, 3) w = (−s dx − c dy, c dx − s dy, 0), (P, 3, 3) ∂f/∂v — the
            same values as ``f_jac``.
        """
        c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
        out = _compose_cs(x, u, c, s)
        w = np.zeros(x.shape)
        w[..., 0] = -s * u[0] - c * u[1]
        w[..., 1] = c * u[0] - s * u[1]
        return out, w, _jac_noise_cs(x, c, s)

    def jac_state(self, x: F64, u: F64, dt: float) -> F64:
        """(..., 3, 3) ∂f/∂x at zero noise."""
        return _jac_state_cs(x, u, np.cos(x[..., 2]), np.sin(x[..., 2]))

    def jac_noise(self, x: F64, u: F64, dt: float) -> F64:
        """(..., 3, 3) ∂f/∂v: the rotation of the increment into the world."""
        return _jac_noise_cs(x, np.cos(x[..., 2]), np.sin(x[..., 2]))


MotionModel = CarModel | OdometryModel


def make_motion_model(cfg: MotionConfig) -> MotionModel:
    """The motion model named by ``cfg.model`` ('car' or 'odometry')."""
    if cfg.model == 'car':
        return CarModel(cfg.wheelbase_m, cfg.sigma_v_mps, float(np.deg2rad(cfg.sigma_g_deg)))
    if cfg.model == 'odometry':
        return OdometryModel(cfg.alpha_trans_per_m, cfg.alpha_trans_per_rad, cfg.alpha_rot_per_m,
                             cfg.alpha_rot_per_rad, cfg.min_sigma_xy_m,
                             float(np.deg2rad(cfg.min_sigma_theta_deg)))
    raise ConfigError(f"motion.model must be 'car' or 'odometry', got {cfg.model!r}")
