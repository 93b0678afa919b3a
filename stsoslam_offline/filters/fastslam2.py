"""FastSLAM 2.0: EKF proposal and EKF landmarks with analytic Jacobians.

M. Montemerlo, S. Thrun, D. Koller, B. Wegbreit, "FastSLAM 2.0: An improved particle filtering
algorithm for simultaneous localization and mapping that provably converges", IJCAI 2003; the
comparison baseline of Dai, Li, Wang, Liang, "A novel STSOSLAM algorithm based on strong tracking
second order central difference Kalman filter", Robotics and Autonomous Systems 116 (2019) 114–125
(ALGORITHM §1, §4 with first-order Taylor linearisation in place of sigma points).

Implements, in the paper's numbering: the prediction (eqs. 14–16 as x̄ = f(x, u),
P = F_x P F_xᵀ + F_v Q F_vᵀ, applied every control step as Bailey's code does), the proposal
update (eqs. 27–29 with S = H_x P H_xᵀ + H_m Σ H_mᵀ + R, K = P H_xᵀ S⁻¹), the importance weight
before each update (eq. 36, L = S), sampling (§4 step 4), EKF landmark update (eqs. 30–35 with
Jacobians) and initialisation Σ = G_z R G_zᵀ.
Symbols: Q control noise (paper's Q), R observation noise (paper's R), P pose covariance,
Σ landmark covariance, H_x/H_m observation Jacobians wrt pose/landmark.
Covariance updates use the Joseph form so P and Σ stay symmetric positive semi-definite; the
proposal is sampled with a semi-definite closed-form Cholesky (P may be rank 2 with the car model).
"""
from __future__ import annotations

import numpy as np

from stsoslam_offline.filters.framework import ParticleFilter, _wrap, gauss_loglik
from stsoslam_offline.filters.sigma_points import inv2, psd_sqrt3, sym
from stsoslam_offline.types import ControlInput

def _h_jac(model, pose, m):
    """(ẑ, H_x, H_m): the model's fused ``h_jac`` when it has one (same values), else the three calls."""
    fused = getattr(model, 'h_jac', None)
    if fused is not None:
        return fused(pose, m)
    return model.h(pose, m), model.jac_pose(pose, m), model.jac_landmark(pose, m)


class FastSLAM2(ParticleFilter):
    """FastSLAM 2.0 (EKF proposal, EKF landmarks)."""

    name = 'fastslam2'
    sqrt_form = False

    def _predict(self, poses, P, u: ControlInput, rng):
        fj = getattr(self.motion, 'f_jac', None)
        if fj is not None:                      # one pass, the same arithmetic
            x, Fx, Fv = fj(poses, u.u, u.dt)
        else:
            x = self.motion.f(poses, u.u, None, u.dt)
            Fx = self.motion.jac_state(poses, u.u, u.dt)
            Fv = self.motion.jac_noise(poses, u.u, u.dt)
        qd = getattr(self.motion, 'Q_diag', None)
        if qd is not None:                      # Q diagonal: F_v Q elementwise, exactly the product
            FvQ = Fv * qd(u.u, u.dt)
        else:
            FvQ = Fv @ self.motion.Q(u.u, u.dt)
        return x, sym(Fx @ P @ Fx.mT + FvQ @ Fv.mT)

    def _innovation(self, xbar, P, mu, Sig, model):
        zh, Hx, Hm = _h_jac(model, xbar, mu)
        return zh, Hx @ P @ Hx.mT, Hm @ Sig @ Hm.mT

    def _proposal_update(self, xbar, P, mu, Sig, z, R, R_sqrt, model):
        zh, Hx, Hm = _h_jac(model, xbar, mu)
        Rm = Hm @ Sig @ Hm.mT + R                                 # landmark + sensor part
        PHt = P @ Hx.mT
        S = Hx @ PHt + Rm
        Sinv, _ = inv2(S)
        K = PHt @ Sinv                                                      # eq. 27
        nu = z - zh
        nu[..., 1] = _wrap(nu[..., 1])
        x = xbar + np.einsum('...ij,...j->...i', K, nu)                     # eq. 28
        x[..., 2] = _wrap(x[..., 2])
        IKH = np.eye(3) - K @ Hx
        P_new = IKH @ P @ IKH.mT + K @ Rm @ K.mT          # eq. 29 (Joseph form)
        return x, sym(P_new), gauss_loglik(nu, Sinv, S)

    def _sample(self, xbar, P, rng):
        xi = rng.standard_normal(xbar.shape)
        x = xbar + np.einsum('...ij,...j->...i', psd_sqrt3(sym(P)), xi)
        x[..., 2] = _wrap(x[..., 2])
        return x

    def _landmark_update(self, pose, mu, Sig, z, R, R_sqrt, model):
        zh, _, Hm = _h_jac(model, pose, mu)
        SHt = Sig @ Hm.mT
        S = Hm @ SHt + R
        Sinv, _ = inv2(S)
        K = SHt @ Sinv
        nu = z - zh
        nu[..., 1] = _wrap(nu[..., 1])
        mu_new = model.wrap_landmark(mu + np.einsum('...ij,...j->...i', K, nu))
        IKH = np.eye(2) - K @ Hm
        Sig_new = IKH @ Sig @ IKH.mT + K @ R @ K.mT
        return mu_new, sym(Sig_new), gauss_loglik(nu, Sinv, S)

    def _landmark_init(self, pose, z, R, model):
        Gz = model.jac_g_z(pose, z, normalise=False)
        return model.g(pose, z, normalise=False), sym(Gz @ R @ Gz.mT)
