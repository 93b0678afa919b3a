"""FastSLAM 1.0: poses sampled from the motion model, EKF landmarks, weights from the map.

M. Montemerlo, S. Thrun, D. Koller, B. Wegbreit, "FastSLAM: A factored solution to the
simultaneous localization and mapping problem", AAAI 2002 — the lower bar next to the filters of
Dai, Li, Wang, Liang, Robotics and Autonomous Systems 116 (2019) 114–125 (ALGORITHM §1).

Each control step draws x_t ~ p(x_t | x_{t−1}, u_t) per particle (v ~ N(0, Q), x_t = f(x, u + v));
there is no proposal update. Each confirmed observation weighs the particle by
N(z; h(x_t, μ), H_m Σ H_mᵀ + R) (eq. 36 with the pose fixed) and updates its landmark with the
EKF of FastSLAM 2.0. Q: control noise; R: observation noise; pose covariance stays zero.
"""
from __future__ import annotations


from stsoslam_offline.filters.fastslam2 import FastSLAM2
from stsoslam_offline.types import ControlInput


class FastSLAM1(FastSLAM2):
    """FastSLAM 1.0 (motion-model proposal, EKF landmarks)."""

    name = 'fastslam1'
    uses_proposal = False

    def _predict(self, poses, P, u: ControlInput, rng):
        Qs = self.motion.Q_sqrt(u.u, u.dt)                                  # (r, r)
        v = rng.standard_normal((poses.shape[0], Qs.shape[0])) @ Qs.T
        return self.motion.f(poses, u.u, v, u.dt), P

    def _sample(self, xbar, P, rng):
        return xbar
