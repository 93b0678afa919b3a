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
With ``filter.proposal_fold = 'stacked'`` the step's observations form one stacked EKF update:
H_x (2K × 3) and H_m of every observation at the prior mean, S = H_x P H_xᵀ + blkdiag(H_m Σ H_mᵀ + R)
(eqs. 27–29 for the stacked vector) and the weight of eq. 36 as one stacked Gaussian, evaluated
through a 3 × 3 information matrix (``sigma_points.stacked_solve``; closed form for range-bearing,
``_rb_stacked_info``); P⁺ = F Fᵀ with F its lower Cholesky factor, which the sampler then uses.
With ``filter.kernels = 'numba'`` the range-bearing hooks (prediction, proposal, sampling,
landmark update / init) run as the compiled kernels of ``filters/ekf_kernels.py`` (same
equations, same random numbers), and the known-association observation step of range-bearing
points runs as one fused kernel (``ekf_kernels.observe_known_rb``, either proposal fold).
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.config import Kernels, ProposalFold
from stsoslam_offline.errors import FilterError
from stsoslam_offline.filters import ekf_kernels as ek
from stsoslam_offline.filters.framework import _LOG_2PI, ParticleFilter, _wrap, gauss_loglik
from stsoslam_offline.filters.landmarks import ensure_free, mutable_copy
from stsoslam_offline.filters.resampling import systematic_resample
from stsoslam_offline.filters.sigma_points import inv2, psd_sqrt3, sym
from stsoslam_offline.models.observation import RangeBearingModel
from stsoslam_offline.types import ControlInput, FilterState, LandmarkKind, StepInfo

F64 = NDArray[np.float64]
_C = np.ascontiguousarray
_POINT = int(LandmarkKind.POINT)


def _repeated_ids(ids) -> bool:
    """An id ≥ 0 occurs twice among a step's observations (the fused kernel assumes distinct ids:
    the reference's batched scatter resolves a repeat by its last write)."""
    pos = [i for i in ids.tolist() if i >= 0]
    return len(set(pos)) != len(pos)


def _flat_call(kernel, lead: tuple, *arrays, tails: tuple):
    """``kernel`` on ``arrays`` broadcast to the leading shape ``lead`` and flattened to one
    contiguous leading axis (one compiled signature); outputs reshaped back to ``lead``."""
    n = int(np.prod(lead, dtype=np.int64))
    flat = [_C(np.broadcast_to(a, lead + t).reshape((n,) + t)) for a, t in zip(arrays, tails)]
    return tuple(o.reshape(lead + o.shape[1:]) for o in kernel(*flat))

def _h_jac(model, pose, m):
    """(ẑ, H_x, H_m): the model's fused ``h_jac`` when it has one (same values), else the three calls."""
    fused = getattr(model, 'h_jac', None)
    if fused is not None:
        return fused(pose, m)
    return model.h(pose, m), model.jac_pose(pose, m), model.jac_landmark(pose, m)


def shear_predict(P: F64, w: F64, Fq: F64) -> F64:
    """Eq. 16 for F_x = I + w e₂ᵀ: F_x P F_xᵀ + F_v Q F_vᵀ in closed form, exactly symmetric.

    Every motion model here (car, odometry, unicycle) has a state Jacobian that differs from the
    identity only in the heading column (the position moves with the heading, the heading does
    not depend on the position), so F_x P F_xᵀ = P + (w p₂ᵀ + p₂ wᵀ) + p₂₂ w wᵀ with p₂ = P e₂;
    with Q = diag(q) and Fq = F_v diag(√q), F_v Q F_vᵀ = Fq Fqᵀ. Elementwise over the particle
    axis (no matrix products on stacks of 3×3 matrices), each term symmetric by construction.

    Args:
        P: (M, 3, 3) symmetric pose covariances (all zero is allowed and short-cut).
        w: (M, 3) the heading column of F_x minus e₂ (w₂ = 0).
        Fq: (M, 3, r) F_v diag(√q).
    Returns:
        (M, 3, 3) predicted covariances.
    """
    G = (Fq[:, :, None, :] * Fq[:, None, :, :]).sum(axis=-1)
    if not P.any():                         # sampled at the last observation step: P = 0
        return G
    X = w[:, :, None] * P[:, None, :, 2]
    return P + ((X + X.mT) + P[:, 2, 2, None, None] * (w[:, :, None] * w[:, None, :])) + G


def composed_shear_cov(W: F64, Fq: F64) -> F64:
    """Eq. 16 applied over k steps from a zero covariance, all steps at once.

    With P₀ = 0 and P_j = F_j P_{j−1} F_jᵀ + G_j (F_j = I + w_j e₂ᵀ, G_j = Fq_j Fq_jᵀ), the
    product F_k ⋯ F_{j+1} = I + (Σ_{i>j} w_i) e₂ᵀ (e₂ᵀ w_i = 0), so
    P_k = Σ_j A_j G_j A_jᵀ with A_j = I + W_j e₂ᵀ, W_j = Σ_{i>j} w_i — the per-step recursion
    exactly (up to round-off), evaluated as one batch over the steps.

    Args:
        W: (k, M, 3) heading columns w_j of the state Jacobians (w₂ = 0).
        Fq: (k, M, 3, r) F_v diag(√q) of each step.
    Returns:
        (M, 3, 3) P_k (exactly symmetric).
    """
    suffix = np.zeros_like(W)
    if W.shape[0] > 1:
        suffix[:-1] = np.cumsum(W[:0:-1], axis=0)[::-1]                  # Σ_{i>j} w_i
    G = (Fq[..., :, None, :] * Fq[..., None, :, :]).sum(axis=-1)         # (k, M, 3, 3)
    X = suffix[..., :, None] * G[..., None, :, 2]
    T = G + ((X + X.mT) + G[..., 2, 2, None, None] * (suffix[..., :, None] * suffix[..., None, :]))
    return T.sum(axis=0)


class FastSLAM2(ParticleFilter):
    """FastSLAM 2.0 (EKF proposal, EKF landmarks).

    Deferred prediction (as the sigma-point filters, ``framework.SigmaPointParticleFilter``):
    after sampling the pose covariance is zero, so on the following steps without observations
    only the mean is propagated (x = f(x, u), eq. 14, ``motion.f_lin``) and what the step's
    Jacobians need is queued in ``state.pending_lin``; the covariance of eq. 16 over those steps is
    formed at the next observation step (``composed_shear_cov``), after ``compose_max_steps``
    steps, or on ``materialise`` — the same value as predicting every step, up to round-off.
    Needs a motion model with ``f_lin`` and ``shear_batch`` (car, odometry); otherwise, and with
    ``compose_max_steps = 1``, it predicts every step. ``pending_lin[0]`` is the base headings:
    a rigid world correction of the queued state (``loop_closure.apply_world_correction`` moves
    ``poses`` and ``base_poses``) rotates the composed covariance by the heading change.
    """

    name = 'fastslam2'
    sqrt_form = False

    def _deferrable(self) -> bool:
        return (self.uses_proposal and self.cfg.compose_max_steps > 1
                and getattr(self.motion, 'f_lin', None) is not None
                and getattr(self.motion, 'shear_batch', None) is not None)

    def step(self, state, u: ControlInput, obs, rng):
        """Move by ``u``, fold in ``obs`` (may be empty), resample if needed (framework docstring)."""
        if obs.count == 0 and self._deferrable() and len(state.pending) + 1 < self.cfg.compose_max_steps \
                and (state.pending or not state.pose_covs.any()):
            x, term = self.motion.f_lin(state.poses, u.u, u.dt)
            if state.pending:
                base, lin = state.base_poses, state.pending_lin + (term,)
            else:
                base, lin = state.poses, (state.poses[:, 2].copy(), term)
            new = FilterState(x, self._nan_covs(state.num_particles), state.log_weights,
                              state.landmarks, state.step + 1, state.stf_v, None,
                              state.pending + (u,), base, lin)
            return new, StepInfo(self._ess(state.log_weights), False, 0, 0, 0, 1.0, None)
        return super().step(self.materialise(state), u, obs, rng)

    def materialise(self, state):
        """The state with its deferred prediction formed (exact poses and covariances)."""
        if not state.pending:
            return state
        head0, *terms = state.pending_lin
        W, Fq = self.motion.shear_batch(terms, state.pending)
        P = ek.composed_shear_cov(_C(W), _C(Fq)) if self.cfg.kernels == Kernels.NUMBA \
            else composed_shear_cov(W, Fq)
        phi = _wrap(state.base_poses[:, 2] - head0)
        if phi.any():                            # a rigid world correction since the base
            c, s = np.cos(phi), np.sin(phi)
            J = np.zeros(P.shape)
            J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1], J[:, 2, 2] = c, -s, s, c, 1.0
            P = sym(J @ P @ J.mT)
        return FilterState(state.poses, P, state.log_weights, state.landmarks, state.step,
                           state.stf_v, None)

    def _predict(self, poses, P, u: ControlInput, rng):
        fs = getattr(self.motion, 'f_shear', None)
        qd = getattr(self.motion, 'Q_diag', None)
        if fs is not None and qd is not None:   # closed form (eq. 16, shear_predict)
            x, w, Fv = fs(poses, u.u, u.dt)
            if self.cfg.kernels == Kernels.NUMBA:
                return x, ek.shear_predict(_C(P), _C(w), _C(Fv * np.sqrt(qd(u.u, u.dt))))
            return x, shear_predict(P, w, Fv * np.sqrt(qd(u.u, u.dt)))
        fj = getattr(self.motion, 'f_jac', None)
        if fj is not None:                      # one pass, the same arithmetic
            x, Fx, Fv = fj(poses, u.u, u.dt)
        else:
            x = self.motion.f(poses, u.u, None, u.dt)
            Fx = self.motion.jac_state(poses, u.u, u.dt)
            Fv = self.motion.jac_noise(poses, u.u, u.dt)
        if qd is not None:                      # Q diagonal: F_v Q elementwise, exactly the product
            FvQ = Fv * qd(u.u, u.dt)
        else:
            FvQ = Fv @ self.motion.Q(u.u, u.dt)
        return x, sym(Fx @ P @ Fx.mT + FvQ @ Fv.mT)

    def _innovation(self, xbar, P, mu, Sig, model):
        zh, Hx, Hm = _h_jac(model, xbar, mu)
        return zh, Hx @ P @ Hx.mT, Hm @ Sig @ Hm.mT

    def _proposal_update(self, xbar, P, mu, Sig, z, R, R_sqrt, model):
        """Eqs. 27–29 and the weight of eq. 36 for one observation of every particle."""
        if isinstance(model, RangeBearingModel):
            if self.cfg.kernels == Kernels.NUMBA and xbar.ndim == 2:
                return ek.rb_proposal(_C(xbar), _C(P), _C(mu), _C(Sig), _C(z), _C(R))
            return _rb_proposal(xbar, P, mu, Sig, z, R)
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

    def _pose_factor(self, P):
        return psd_sqrt3(P)

    def _stacked_terms(self, xbar, T, mu, Sig, z, R, R_sqrt, model):
        """Stacked EKF terms: H_x, H_m of every observation at the prior mean x̄, W = H_x T
        (so that W Wᵀ = H_x P H_xᵀ), D = H_m Σ H_mᵀ + R (eq. 27's S = W Wᵀ + blkdiag D)."""
        zh, Hx, Hm = _h_jac(model, xbar[:, None, :], mu)                    # (P, K, ...)
        D = Hm @ Sig @ Hm.mT + R
        nu = z - zh
        nu[..., 1] = _wrap(nu[..., 1])
        return nu, Hx @ T[:, None], D

    def _stacked_info(self, xbar, T, mu, Sig, z, R, R_sqrt, model, mask):
        """``stacked_information`` of the stacked EKF terms; closed form for range-bearing."""
        if isinstance(model, RangeBearingModel):
            return _rb_stacked_info(xbar, T, mu, Sig, z, R, mask)
        return super()._stacked_info(xbar, T, mu, Sig, z, R, R_sqrt, model, mask)

    # ------------------------------------------------------------------ fused known-association step

    def _fused_ok(self, obs) -> bool:
        """The fused kernel applies: numba kernels, known association, range-bearing points only."""
        return (self.cfg.kernels == Kernels.NUMBA and self.known and not self.stf
                and type(self.models.get(LandmarkKind.POINT)) is RangeBearingModel
                and not (obs.kind != _POINT).any())

    def _observe(self, state, xbar, U, obs, rng):
        """``ParticleFilter._observe``; with ``filter.kernels = 'numba'`` and known association of
        range-bearing points, one fused kernel (``ekf_kernels.observe_known_rb``) does the
        association, proposal, sampling, landmark updates / initialisation and weight factors;
        normalisation and systematic resampling follow as in the reference (same rng draws:
        the sampler's normals, then the resampling offset)."""
        if not self._fused_ok(obs) or _repeated_ids(obs.ids):
            return super()._observe(state, xbar, U, obs, rng)
        cfg = self.cfg
        lm0 = ensure_free(state.landmarks, obs.count)
        P = state.num_particles
        M = obs.count
        lm = mutable_copy(lm0)
        log_w = state.log_weights.copy()
        xi = rng.standard_normal((P, 3)) if self.uses_proposal else np.zeros((P, 3))
        poses, n_has, n_new = ek.observe_known_rb(
            _C(xbar), _C(U), lm.means, lm.covs, lm.active, lm.kind, lm.ids, lm.seen, lm.missed,
            lm.extents, _C(obs.z), _C(obs.R), _C(obs.ids), _C(obs.kind), xi, log_w,
            self.uses_proposal, _POINT, cfg.proposal_fold == ProposalFold.STACKED)
        if n_has[0] < 0:                        # excluded above (_repeated_ids)
            raise FilterError(f'observation ids repeat within the step at t={obs.stamp:.3f} s')
        log_w, ess, ok = ek.normalise_ess(log_w)
        if not ok:
            raise FilterError('every particle weight vanished (all log-weights are -inf or NaN); '
                              'the observations are inconsistent with every particle '
                              f'(step {state.step + 1}, t={obs.stamp:.3f} s)')
        best = int(np.argmax(log_w))
        parents = None
        if ess < cfg.resample_ess_ratio * P:
            parents = systematic_resample(log_w, rng)
            poses = poses[parents]
            lm = lm.take(parents)
            log_w = np.full(P, -np.log(P))
        new = FilterState(poses, np.zeros((P, 3, 3)), log_w, lm, state.step + 1, state.stf_v, None)
        info = StepInfo(ess, parents is not None, M, int(n_has[best]), int(n_new[best]), 1.0, parents)
        return new, info

    def _from_factor(self, F):
        P = F @ F.mT
        self._factor_of = (P, F)                 # the sampler draws with F, P⁺'s lower factor
        return P

    def _sample(self, xbar, P, rng):
        xi = rng.standard_normal(xbar.shape)
        f = self.__dict__.get('_factor_of')
        stacked_factor = f is not None and f[0] is P
        self._factor_of = None
        if not stacked_factor and self.cfg.kernels == Kernels.NUMBA and xbar.ndim == 2:
            return ek.sample_psd(_C(xbar), _C(P), xi)
        F = f[1] if stacked_factor else psd_sqrt3(P)
        x = xbar + (F * xi[:, None, :]).sum(axis=-1)
        x[..., 2] = _wrap(x[..., 2])
        return x

    def _landmark_update(self, pose, mu, Sig, z, R, R_sqrt, model):
        if isinstance(model, RangeBearingModel):
            if self.cfg.kernels == Kernels.NUMBA:
                lead = np.broadcast_shapes(pose.shape[:-1], mu.shape[:-1], Sig.shape[:-2],
                                           z.shape[:-1], R.shape[:-2])
                return _flat_call(ek.rb_landmark_update, lead, pose, mu, Sig, z, R,
                                  tails=((3,), (2,), (2, 2), (2,), (2, 2)))
            return _rb_landmark_update(pose, mu, Sig, z, R)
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
        if isinstance(model, RangeBearingModel) and self.cfg.kernels == Kernels.NUMBA:
            lead = np.broadcast_shapes(pose.shape[:-1], z.shape[:-1], R.shape[:-2])
            return _flat_call(ek.rb_landmark_init, lead, pose, z, R, tails=((3,), (2,), (2, 2)))
        Gz = model.jac_g_z(pose, z, normalise=False)
        return model.g(pose, z, normalise=False), sym(Gz @ R @ Gz.mT)


# --------------------------------------------------------------------------- closed-form range-bearing EKF

def _rb_proposal(xbar: F64, P: F64, mu: F64, Sig: F64, z: F64, R: F64) -> tuple[F64, F64, F64]:
    """Eqs. 27–29 and 36 for a range-bearing observation, elementwise over the particles.

    With (dx, dy) = m − p, r = ‖(dx, dy)‖, c = dx/r, s = dy/r: H_m = [[c, s], [−s/r, c/r]],
    H_x = [−H_m | (0, −1)ᵀ]. The 3×2 product P H_xᵀ = [g, k] (columns), S = H_x P H_xᵀ + H_m Σ H_mᵀ
    + R, and with the closed-form Cholesky S⁻¹ = L Lᵀ (L lower) and [a, b] = [g, k] L:
    K = [a, b] Lᵀ (eq. 27), x⁺ = x̄ + a η₀ + b η₁ with η = Lᵀ ν (eq. 28), P⁺ = P − K S Kᵀ
    = P − (a aᵀ + b bᵀ) (eq. 29 — the Joseph update's value, algebraically; exactly symmetric by
    construction), and νᵀS⁻¹ν = ‖η‖², log|S| = −2 log(l₀₀ l₁₁) (eq. 36). P⁺ only feeds the next
    observation of this step (whose S ⪰ R ≻ 0 whatever round-off does to P⁺) and the sampler
    (a clamped semi-definite Cholesky); it is set to zero after sampling.

    Args:
        xbar: (M, 3) proposal means; P: (M, 3, 3) covariances; mu: (M, 2) landmark means;
        Sig: (M, 2, 2) landmark covariances; z: (2,) observation (range [m], bearing [rad]);
        R: (2, 2) observation noise.
    Returns:
        x⁺ (M, 3), P⁺ (M, 3, 3), log N(ν; 0, S) (M,) (eq. 36, before the update).
    """
    dx = mu[:, 0] - xbar[:, 0]
    dy = mu[:, 1] - xbar[:, 1]
    r = np.hypot(dx, dy)
    c = dx / r
    s = dy / r
    sr = s / r
    cr = c / r
    s00, s01, s11 = Sig[:, 0, 0], Sig[:, 0, 1], Sig[:, 1, 1]
    # H_m Σ H_mᵀ + R (symmetric, 3 elements)
    t0 = c * s00 + s * s01
    t1 = c * s01 + s * s11
    u0 = cr * s01 - sr * s00
    u1 = cr * s11 - sr * s01
    # [g, k] = P H_xᵀ (P symmetric: its rows are its columns)
    P0, P1 = P[:, 0], P[:, 1]
    g = -(c[:, None] * P0 + s[:, None] * P1)                               # (M, 3)
    k = sr[:, None] * P0 - cr[:, None] * P1 - P[:, 2]
    S00 = (t0 * c + t1 * s + R[0, 0]) - (c * g[:, 0] + s * g[:, 1])
    S01 = (cr * t1 - sr * t0 + R[0, 1]) - (c * k[:, 0] + s * k[:, 1])
    S11 = (cr * u1 - sr * u0 + R[1, 1]) + (sr * k[:, 0] - cr * k[:, 1] - k[:, 2])
    det = S00 * S11 - S01 * S01
    # S⁻¹ = L Lᵀ: l00 = √i00, l10 = i01 / l00, l11 = √(i11 − l10²) = 1 / √S11
    l00 = np.sqrt(S11 / det)
    l11 = 1.0 / np.sqrt(S11)
    l10 = -S01 * l11 / np.sqrt(det)
    nu0 = z[0] - r
    nu1 = _wrap(z[1] - np.arctan2(dy, dx) + xbar[:, 2])                   # wrap(z_b − ẑ_b)
    e0 = l00 * nu0 + l10 * nu1
    e1 = l11 * nu1
    a = g * l00[:, None] + k * l10[:, None]
    b = k * l11[:, None]
    x = xbar + a * e0[:, None] + b * e1[:, None]                            # eq. 28
    x[:, 2] = _wrap(x[:, 2])
    P_new = P - (a[:, :, None] * a[:, None, :] + b[:, :, None] * b[:, None, :])   # eq. 29
    ll = -0.5 * (e0 * e0 + e1 * e1) - _LOG_2PI - 0.5 * np.log(det)         # eq. 36
    return x, P_new, ll


def _rb_stacked_info(xbar: F64, L: F64, mu: F64, Sig: F64, z: F64, R: F64,
                     mask: NDArray[np.bool_] | None) -> tuple[F64, F64, F64, F64, F64]:
    """``sigma_points.stacked_information`` of the stacked EKF terms for range-bearing
    observations, elementwise over (particle, observation) (the values of ``_stacked_terms``).

    H_m = [[c, s], [−s/r, c/r]], H_x = [−H_m | (0, −1)ᵀ] at the prior mean (as ``_rb_proposal``),
    D = H_m Σ H_mᵀ + R, W = H_x L; masked pairs get D⁻¹ = 0.

    Args:
        xbar: (P, 3) prior means; L: (P, 3, 3) factor of the prior covariance; mu: (P, K, 2)
        landmark means; Sig: (P, K, 2, 2) their covariances; z: (K, 2) observations;
        R: (K, 2, 2) noise; mask: (P, K) or None (all).
    Returns:
        A (P, 3, 3), b (P, 3), νᵀD⁻¹ν (P,), Σ log|D| (P,), observation count (P,).
    """
    P, K = mu.shape[:2]
    xT = xbar.T[:, :, None]                      # (3, P, 1): contiguous component planes
    m = np.moveaxis(mu, -1, 0)
    dx = m[0] - xT[0]
    dy = m[1] - xT[1]
    r = np.hypot(dx, dy)
    c = dx / r
    s = dy / r
    sr = s / r
    cr = c / r
    Sg = np.moveaxis(Sig.reshape(P, K, 4), -1, 0).copy()                # (4, P, K)
    s00, s01, s11 = Sg[0], Sg[1], Sg[3]
    t0 = c * s00 + s * s01
    t1 = c * s01 + s * s11
    u0 = cr * s01 - sr * s00
    u1 = cr * s11 - sr * s01
    D00 = t0 * c + t1 * s + R[:, 0, 0]
    D01 = cr * t1 - sr * t0 + R[:, 0, 1]
    D11 = cr * u1 - sr * u0 + R[:, 1, 1]
    det = D00 * D11 - D01 * D01
    if mask is None:
        idet = 1.0 / det
        logdetD = np.log(det).sum(axis=1)
        n_obs = np.full(P, float(K))
    else:
        idet = mask / det
        logdetD = np.log(np.where(mask, det, 1.0)).sum(axis=1)
        n_obs = mask.sum(axis=1).astype(float)
    i00 = D11 * idet
    i01 = -D01 * idet
    i11 = D00 * idet
    nu0 = z[:, 0] - r
    nu1 = _wrap(z[:, 1] - np.arctan2(dy, dx) + xT[2])                    # wrap(z_b − ẑ_b)
    # pose space: A' = H_xᵀ D⁻¹ H_x, b' = H_xᵀ D⁻¹ ν with the rows h₀ = (−c, −s, 0),
    # h₁ = (s/r, −c/r, −1) of H_x and g = D⁻¹ H_x (rows g₀ = i₀₀h₀ + i₀₁h₁, g₁ = i₀₁h₀ + i₁₁h₁)
    g00 = i01 * sr - i00 * c
    g01 = -(i00 * s + i01 * cr)
    g10 = i11 * sr - i01 * c
    g11 = -(i01 * s + i11 * cr)
    e0 = i00 * nu0 + i01 * nu1                                           # D⁻¹ ν
    e1 = i01 * nu0 + i11 * nu1
    terms = np.empty((10, P, K))                 # summed over the observations in one call
    np.subtract(sr * g10, c * g00, out=terms[0])                         # A'₀₀
    np.subtract(sr * g11, c * g01, out=terms[1])                         # A'₀₁
    np.subtract(c * i01, sr * i11, out=terms[2])                         # A'₀₂
    np.add(s * g01, cr * g11, out=terms[3])                              # −A'₁₁
    np.add(s * i01, cr * i11, out=terms[4])                              # A'₁₂
    terms[5] = i11                                                       # A'₂₂
    np.subtract(sr * e1, c * e0, out=terms[6])                           # b'₀
    np.add(s * e0, cr * e1, out=terms[7])                                # −b'₁
    terms[8] = e1                                                        # −b'₂
    np.add(nu0 * e0, nu1 * e1, out=terms[9])                             # νᵀ D⁻¹ ν
    a00, a01, a02, m11, a12, a22, b0, mb1, mb2, quad0 = terms.sum(axis=2)
    Ap = np.empty((P, 3, 3))
    Ap[:, 0, 0] = a00
    Ap[:, 0, 1] = Ap[:, 1, 0] = a01
    Ap[:, 0, 2] = Ap[:, 2, 0] = a02
    Ap[:, 1, 1] = -m11
    Ap[:, 1, 2] = Ap[:, 2, 1] = a12
    Ap[:, 2, 2] = a22
    bp = np.empty((P, 3, 1))
    bp[:, 0, 0] = b0
    bp[:, 1, 0] = -mb1
    bp[:, 2, 0] = -mb2
    Lt = L.mT
    A = Lt @ Ap @ L                                                      # Wᵀ D⁻¹ W, W = H_x L
    b = (Lt @ bp)[..., 0]
    return A, b, quad0, logdetD, n_obs


def _rb_landmark_update(pose: F64, mu: F64, Sig: F64, z: F64, R: F64) -> tuple[F64, F64, F64]:
    """Eqs. 30–35 (EKF, Joseph form) for range-bearing pairs, elementwise over the pairs.

    Args:
        pose: (K, 3) sampled poses; mu: (K, 2) landmark means; Sig: (K, 2, 2) covariances;
        z: (K, 2) observations; R: (K, 2, 2) observation noise.
    Returns:
        μ⁺ (K, 2), Σ⁺ (K, 2, 2) (exactly symmetric), log N(ν; 0, S) (K,) before the update.
    """
    dx = mu[..., 0] - pose[..., 0]
    dy = mu[..., 1] - pose[..., 1]
    r = np.hypot(dx, dy)
    c = dx / r
    s = dy / r
    sr = s / r
    cr = c / r
    s00, s01, s11 = Sig[..., 0, 0], Sig[..., 0, 1], Sig[..., 1, 1]
    R00, R01, R11 = R[..., 0, 0], R[..., 0, 1], R[..., 1, 1]
    # Σ H_mᵀ = [a, b] (columns), H_m = [[c, s], [−s/r, c/r]]
    a0 = s00 * c + s01 * s
    a1 = s01 * c + s11 * s
    b0 = s01 * cr - s00 * sr
    b1 = s11 * cr - s01 * sr
    S00 = c * a0 + s * a1 + R00
    S01 = c * b0 + s * b1 + R01
    S11 = cr * b1 - sr * b0 + R11
    det = S00 * S11 - S01 * S01
    i00 = S11 / det
    i01 = -S01 / det
    i11 = S00 / det
    K00 = a0 * i00 + b0 * i01
    K01 = a0 * i01 + b0 * i11
    K10 = a1 * i00 + b1 * i01
    K11 = a1 * i01 + b1 * i11
    nu0 = z[..., 0] - r
    nu1 = _wrap(z[..., 1] - np.arctan2(dy, dx) + pose[..., 2])           # wrap(z_b − ẑ_b)
    mu_new = np.empty(mu.shape)
    mu_new[..., 0] = mu[..., 0] + (K00 * nu0 + K01 * nu1)
    mu_new[..., 1] = mu[..., 1] + (K10 * nu0 + K11 * nu1)
    # Joseph form: L Σ Lᵀ + K R Kᵀ with L = I − K H_m
    L00 = 1.0 - (K00 * c - K01 * sr)
    L01 = -(K00 * s + K01 * cr)
    L10 = -(K10 * c - K11 * sr)
    L11 = 1.0 - (K10 * s + K11 * cr)
    m00 = L00 * s00 + L01 * s01
    m01 = L00 * s01 + L01 * s11
    m10 = L10 * s00 + L11 * s01
    m11 = L10 * s01 + L11 * s11
    e0 = K00 * R00 + K01 * R01
    e1 = K00 * R01 + K01 * R11
    f0 = K10 * R00 + K11 * R01
    f1 = K10 * R01 + K11 * R11
    Sig_new = np.empty(Sig.shape)
    Sig_new[..., 0, 0] = (m00 * L00 + m01 * L01) + (e0 * K00 + e1 * K01)
    Sig_new[..., 1, 1] = (m10 * L10 + m11 * L11) + (f0 * K10 + f1 * K11)
    o = 0.5 * ((m00 * L10 + m01 * L11) + (m10 * L00 + m11 * L01)
               + (e0 * K10 + e1 * K11) + (f0 * K00 + f1 * K01))
    Sig_new[..., 0, 1] = o
    Sig_new[..., 1, 0] = o
    q = i00 * nu0 * nu0 + 2.0 * i01 * nu0 * nu1 + i11 * nu1 * nu1
    with np.errstate(invalid='ignore', divide='ignore'):
        ll = -0.5 * q - _LOG_2PI - 0.5 * np.log(det)
    return mu_new, Sig_new, ll
