"""The Rao-Blackwellised particle-filter framework the four estimators share (ALGORITHM §1, §4).

One step, for all particles at once (P particles, M observations):

1. predict the pose mean and its uncertainty from the control (filter-specific; FastSLAM 1.0
   samples here). Steps without observations stop here: the particle keeps the predicted
   mean and the accumulated uncertainty, as Bailey's FastSLAM 2.0 does, so the proposal at the
   next observation step sees the whole motion since the last sample.
2. associate (known by id, or per-particle maximum likelihood, ``association.py``);
3. STSOSLAM only: strong-tracking fading of the predicted uncertainty (§3);
4. proposal update with the confirmed landmarks (eqs. 18–29), with the importance weight taken
   before the update (eq. 36). ``filter.proposal_fold`` chooses how a step's observations enter
   (§4 step 3): 'sequential' (the paper's, the default) folds them in one after another, each
   about the pose posterior of the earlier ones and with its own weight factor; 'stacked' makes
   them one stacked observation, linearised / pushed through the sigma set about the prior, in one
   update with one stacked Gaussian weight (``sigma_points.stacked_solve``: no Python loop over
   observations; the same result for a linear model, the sequential one's up to the change of
   linearisation point otherwise). A step with a single confirmed observation column is the same
   update either way and takes the per-observation code;
5. sample the pose from the proposal, set its uncertainty to zero (§4 steps 1, 4);
6. landmark updates with the sampled pose, batched over all (particle, observation) pairs —
   mutual exclusion guarantees each landmark is touched at most once per step;
   new landmarks from the inverse model; line extents; landmark life cycle;
7. normalise the log weights, resample (systematic) when N_eff < ratio·P. Resampling happens
   after the update (Montemerlo's order; Bailey resamples before sampling — both are defensible).

Landmark life cycle under unknown association: a landmark is tentative while seen <
``landmark_min_seen``; a tentative landmark is updated when associated but does not enter the
proposal or the weight (it has not yet proved it is not clutter). Every observation that does not
enter the weight through a confirmed landmark (new, tentative, ignored) contributes the constant
new-feature likelihood log p₀ = −½ gate_augment − log 2π − ½ log|R|, so that all particles
receive one factor per observation. Landmarks expected in view (range and field of view from
``sensor_max_range_m``/``sensor_fov_deg``; lines by their extent's midpoint) but not associated
gain a miss; a landmark is pruned when misses − sightings ≥ ``landmark_prune_missed``. Occlusion
is not modelled (a wall behind another is "expected"), so by default only tentative landmarks are
pruned (clutter); ``landmark_prune_confirmed`` applies the rule to every landmark. Under known
association (simulation) every landmark is confirmed at once and none is pruned; a new
landmark's constant factor is the same in every particle, so it is left out of the weights (§4 step 5).
With ``landmark_merge_every`` = N > 0, every N-th update merges each particle's confirmed lines near
its pose that are one wall (``landmarks.merge_duplicate_lines``): a revisit that mapped walls again
before its pose was back on the old map leaves one landmark per wall, not one per visit (issue 6).

``filter.kernels = 'numba'``: the unknown association, the life cycle, the landmark updates'
write-back and the new landmarks' slot allocation run as compiled kernels
(``association_kernels.py``) with the same results as the numpy code here, which stays the
reference.
"""
from __future__ import annotations

import abc
import functools
import math

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.config import Association, FilterConfig, Kernels, ProposalFold
from stsoslam_offline.errors import FilterError
from stsoslam_offline.filters.association import IGNORE, NEW, associate_unknown, known_slots
from stsoslam_offline.filters.landmarks import (allocate_slots, duplicate_of_confirmed, ensure_free,
                                                merge_duplicate_lines, mutable_copy)
from stsoslam_offline.filters.sigma_points import (augmented_points, chol2, dd_moments,
                                                   factor_cov, joint_points, noise_points, other_columns,
                                                   sigma_points, sr_measurement_update, stacked_information,
                                                   stacked_solve,
                                                   sym, triag)
from stsoslam_offline.filters.resampling import (effective_sample_size, normalise_log_weights,
                                                 systematic_resample)
from stsoslam_offline.geometry import transform_points
from stsoslam_offline.models.motion import OdometryModel
from stsoslam_offline.models.observation import (LineModel, RangeBearingModel, TrigCache,
                                                 default_observation_models, line_coordinate)
from stsoslam_offline.types import (ControlInput, FilterState, LandmarkKind, LandmarkObservations,
                                    LandmarkSet, ScanBeams, StepInfo)

F64 = NDArray[np.float64]
_LOG_2PI = float(np.log(2.0 * np.pi))
_TWO_PI = 2.0 * np.pi


def _wrap(a: F64) -> F64:
    return (a + np.pi) % _TWO_PI - np.pi


def beam_evidence(qx: F64, qy: F64, xs: F64, ys: F64, ts: F64, beams: ScanBeams,
                  margin: float, return_beam: bool = False):
    """What the scan's beam towards each world point says about a landmark there (numpy
    reference of ``association_kernels.beam_evidence``, the same values).

    Args:
        qx, qy: (K,) the points [m]; xs, ys, ts: (K,) the sensor's world pose [m, m, rad].
        beams: the scan (beam i at ``angle_min + i * angle_increment``; returns in
            [range_min, range_max)).
        margin: [m].
    Returns:
        (K,) int8: 0 no evidence (no beam that way, an invalid beam, or a return shorter than
        d − margin: occluded), 1 a return within ±margin of the distance d (something there),
        2 the beam passed beyond d + margin, or no return while d + margin < range_max (free space).
        With ``return_beam`` also (K,) int64 the beam's index (−1: no beam that way).
    """
    dx = qx - xs
    dy = qy - ys
    d = np.sqrt(dx * dx + dy * dy)
    rel = _wrap(np.arctan2(dy, dx) - ts)
    kf = np.floor((rel - beams.angle_min) / beams.angle_increment + 0.5)
    n = beams.ranges.shape[0]
    ok = (kf >= 0.0) & (kf < n) & (d == d)
    r = np.full(d.shape, np.nan)
    r[ok] = beams.ranges[kf[ok].astype(np.int64)]
    with np.errstate(invalid='ignore'):
        valid = r >= beams.range_min
        noret = valid & (r >= beams.range_max)
        ret = valid & (r < beams.range_max)
        code = np.zeros(d.shape, np.int8)
        code[noret & (d + margin < beams.range_max)] = 2
        code[ret & (r >= d - margin) & (r <= d + margin)] = 1
        code[ret & (r > d + margin)] = 2
    if return_beam:
        return code, np.where(ok, kf, -1.0).astype(np.int64)
    return code


def _explained(rx: F64, ry: F64, pp: NDArray[np.intp], has: NDArray[np.bool_], slot: NDArray[np.intp],
               lm: LandmarkSet, ca: F64 | None, sa: F64 | None, line_kind: int, point_kind: int,
               margin: float) -> NDArray[np.bool_]:
    """(K,) whether the world points (rx, ry) (K,) lie within ``margin`` of a landmark their
    particle ``pp`` (K,) associated or created this step (``has``, ``slot``: (P, M)): a line
    (perpendicular offset; along its extent ± margin) or a point (numpy reference of
    ``association_kernels._explained``)."""
    hs, sl = has[pp], slot[pp]                                  # (K, M)
    P_ = pp[:, None]
    m = lm.means[P_, sl]                                        # (K, M, 2)
    kd = lm.kind[P_, sl]
    ext = lm.extents[P_, sl]
    X, Y = rx[:, None], ry[:, None]
    ok = np.zeros(hs.shape, bool)
    with np.errstate(invalid='ignore'):
        if ca is not None:
            c, s_ = ca[P_, sl], sa[P_, sl]
            off = m[..., 0] - (X * c + Y * s_)
            tt = Y * c - X * s_
            ok |= ((kd == line_kind) & (np.abs(off) <= margin) & (tt >= ext[..., 0] - margin)
                   & (tt <= ext[..., 1] + margin))
        ddx = X - m[..., 0]
        ddy = Y - m[..., 1]
        ok |= (kd == point_kind) & (ddx * ddx + ddy * ddy <= margin * margin)
    return (hs & ok).any(axis=1)


def _pose_trig(poses: F64) -> F64:
    """(P, 4) x, y, cos θ, sin θ (for the weighted circular mean)."""
    out = np.empty((poses.shape[0], 4))
    out[:, :2] = poses[:, :2]
    np.cos(poses[:, 2], out=out[:, 2])
    np.sin(poses[:, 2], out=out[:, 3])
    return out


def _kind_groups(kind: NDArray[np.int8]) -> list[tuple[int, NDArray[np.intp]]]:
    """[(kind, indices of the observations of that kind)] in increasing kind (as ``np.unique``)."""
    k0 = int(kind[0])
    if not (kind != k0).any():                  # one kind (the usual case): no sort
        return [(k0, np.arange(kind.shape[0], dtype=np.intp))]
    return [(int(k), np.flatnonzero(kind == k)) for k in np.unique(kind)]


@functools.lru_cache(maxsize=64)
def _prefix_order(N: int, r: int, pose_last: bool = False) -> NDArray[np.intp]:
    """Gather index from the prefix order [centre, +pose, −pose, +v₁, −v₁, …] (``pose_last``:
    [centre, +v₁, −v₁, …, +pose, −pose]) of ``SigmaPointParticleFilter._propagate_prefix`` to
    the order of ``sigma_points`` [centre, +dirs 1…N, −dirs 1…N] (pose directions 0–2, then r
    per control step)."""
    k = (N - 3) // r
    n2 = 2 * N + 1
    p0, base = (n2 - 6, 1) if pose_last else (1, 7)
    plus = [p0, p0 + 1, p0 + 2] + [base + 2 * r * i + e for i in range(k) for e in range(r)]
    minus = [p0 + 3, p0 + 4, p0 + 5] + [base + 2 * r * i + r + e for i in range(k) for e in range(r)]
    idx = np.array([0] + plus + minus, np.intp)
    idx.setflags(write=False)
    return idx


class ParticleFilter(abc.ABC):
    """Shared machinery; subclasses provide the Gaussian-propagation hooks.

    Subclass hooks (all batched over leading axes; U is the pose uncertainty representation —
    the lower square-root factor when ``sqrt_form``, else the covariance):

    - ``_predict(poses (P,3), U (P,3,3), u, rng) -> (poses, U)``
    - ``_innovation(xbar, U, mu, Sigma, model) -> (z_hat, Pzz_x, Pzz_m)``
    - ``_proposal_update(xbar, U, mu, Sigma, z, R, R_sqrt, model) -> (xbar, U, log_lik)``
    - ``_sample(xbar, U, rng) -> poses``
    - ``_landmark_update(pose, mu, Sigma, z, R, R_sqrt, model) -> (mu, Sigma, log_lik)``

    ``log_lik`` is log N(wrap(z − ẑ); 0, S) with S the innovation covariance of the update
    (eq. 36, evaluated before the update).
    - ``_landmark_init(pose, z, R, model) -> (mu, Sigma)``
    """

    name = 'base'
    sqrt_form = False       # U is a square-root factor (sigma-point filters)
    uses_proposal = True    # FastSLAM 2.0 family; False: FastSLAM 1.0 (weights from the map)
    stf = False             # strong tracking fading (STSOSLAM)

    def __init__(self, cfg: FilterConfig, motion_model, observation_models: dict | None = None
                 ) -> None:
        self.cfg = cfg
        self.motion = motion_model
        self.models = dict(default_observation_models() if observation_models is None
                           else observation_models)
        self.h = float(cfg.sigma_h)
        self.known = cfg.association == Association.KNOWN
        self._line_trig = TrigCache()          # cos/sin of the landmark directions α (lines)
        # 'numba': the association and life-cycle kernels (filters/association_kernels.py)
        self._kernels = Kernels(cfg.kernels).value
        self.merged = 0                        # duplicate landmarks merged (all particles)
        self.vetoed = 0                        # new landmarks not created: repeats of confirmed ones
        self._sin_min_incidence = math.sin(math.radians(cfg.landmark_occlusion_min_incidence_deg))

    # ------------------------------------------------------------------ protocol

    def initial_state(self, num_particles: int, pose: F64 | None = None) -> FilterState:
        """All particles at ``pose`` (default the origin), equal weights, no landmarks, zero covariance."""
        P = int(num_particles)
        if P < 1:
            raise FilterError(f'need at least one particle, got {P}')
        p0 = np.zeros(3) if pose is None else np.asarray(pose, float).reshape(3).copy()
        p0[2] = _wrap(p0[2])
        return FilterState(
            poses=np.tile(p0, (P, 1)), pose_covs=np.zeros((P, 3, 3)),
            log_weights=np.full(P, -np.log(P)),
            landmarks=LandmarkSet.empty(P, self.cfg.landmark_capacity), step=0,
            stf_v=np.full(P, np.nan) if self.stf else None,
            pose_sqrt=np.zeros((P, 3, 3)) if self.sqrt_form else None)

    def estimate(self, state: FilterState) -> F64:
        """(3,) weighted mean pose; circular mean for θ."""
        x, y, c, s = (self._weights(state.log_weights) @ _pose_trig(state.poses)).tolist()
        return np.array([x, y, math.atan2(s, c)])

    def _weights(self, log_w: F64) -> F64:
        """exp(log_w), cached for the array object (states between observations share it)."""
        c = self.__dict__.get('_w_cache')
        if c is None or c[0] is not log_w:
            w = np.exp(log_w)
            c = (log_w, w, float(1.0 / np.dot(w, w)))
            self._w_cache = c
        return c[1]

    def _ess(self, log_w: F64) -> float:
        """N_eff of normalised log weights (cached like ``_weights``)."""
        self._weights(log_w)
        return self._w_cache[2]

    def materialise(self, state: FilterState) -> FilterState:
        """The state with any deferred prediction formed (this filter defers none: unchanged)."""
        return state

    def step(self, state: FilterState, u: ControlInput, obs: LandmarkObservations,
             rng: np.random.Generator) -> tuple[FilterState, StepInfo]:
        """Move by ``u``, fold in ``obs`` (may be empty), resample if needed (module docstring)."""
        U0 = state.pose_sqrt if self.sqrt_form else state.pose_covs
        if U0 is None:
            U0 = np.zeros_like(state.pose_covs)
        xbar, U = self._predict(state.poses, U0, u, rng)
        M = obs.count
        if M == 0:
            covs = U @ U.mT if self.sqrt_form else U
            new = FilterState(xbar, covs, state.log_weights, state.landmarks, state.step + 1,
                              state.stf_v, U if self.sqrt_form else None)
            return new, StepInfo(self._ess(state.log_weights), False, 0, 0, 0, 1.0, None)
        return self._observe(state, xbar, U, obs, rng)

    # ------------------------------------------------------------------ observation step

    def _observe(self, state: FilterState, xbar: F64, U: F64, obs: LandmarkObservations,
                 rng: np.random.Generator) -> tuple[FilterState, StepInfo]:
        cfg = self.cfg
        P = state.num_particles
        M = obs.count
        groups = _kind_groups(obs.kind)
        for k, _ in groups:
            if LandmarkKind(k) not in self.models:
                raise FilterError(f'observations of kind {LandmarkKind(int(k)).name} at t={obs.stamp:.3f} s '
                                  f'but the filter has no observation model for them')
        lm = mutable_copy(ensure_free(state.landmarks, M))
        R_sqrt = chol2(obs.R) if self.sqrt_form else None                  # (M, 2, 2), once per step
        ar = np.arange(P)
        log_w = state.log_weights.copy()

        # ---- association (from the predicted, un-faded pose distribution)
        if self.known:
            assoc = known_slots(lm, obs)
        else:
            assoc, _ = associate_unknown(xbar, U, lm, obs, self.models, self._innovation,
                                         cfg.gate_reject, cfg.gate_augment,
                                         cfg.association_candidates, cfg.line_extent_gap_m,
                                         cfg.line_min_rho_sigmas, return_d2=False,
                                         line_trig=lambda: self._line_trig.get(lm.means[..., 1]),
                                         ambiguity_margin=cfg.association_ambiguity_d2,
                                         drift_m_per_m=cfg.association_drift_m_per_m,
                                         drift_rad_per_m=math.radians(cfg.association_drift_deg_per_m),
                                         drift_max_m=cfg.association_drift_max_m,
                                         drift_max_rad=math.radians(cfg.association_drift_max_deg),
                                         kernels=self._kernels)
            if cfg.landmark_new_veto:
                self._veto_duplicates(assoc, xbar, lm, obs)
        has = assoc >= 0
        slot = np.where(has, assoc, 0)                                      # (P, M)
        if self.known:
            confirmed = has
        else:
            confirmed = has & (lm.seen[ar[:, None], slot] >= cfg.landmark_min_seen)

        # ---- strong tracking fading (STSOSLAM, §3)
        lam = np.ones(P)
        stf_v = state.stf_v
        # one confirmed observation: the stacked update IS the sequential one (same maths), and the
        # per-observation code is the cheaper evaluation of it
        stacked = (self.uses_proposal and cfg.proposal_fold == ProposalFold.STACKED
                   and int(np.count_nonzero(confirmed.any(axis=0))) > 1)
        pre = None
        if self.stf and confirmed.any():
            if stacked and not cfg.stf_whiten:
                # the stacked terms at the un-faded prior serve the fading statistics too; the
                # proposal recomputes them only for the particles that λ > 1 inflates
                pre = self._stacked_terms_groups(xbar, self._pose_factor(U), lm, obs, slot,
                                                 confirmed, groups, R_sqrt)
                lam, stf_v = self._fading(xbar, U, lm, obs, slot, confirmed, stf_v, groups,
                                          terms=[(g[1], g[-3], g[-2], g[-1]) for g in pre])
            else:
                lam, stf_v = self._fading(xbar, U, lm, obs, slot, confirmed, stf_v, groups)
            U = self._inflate(U, lam)

        # ---- proposal: fold the confirmed observations in (eqs. 18–29), one after another
        # (``filter.proposal_fold = 'sequential'``) or stacked into one update ('stacked')
        if stacked:
            if confirmed.any():
                xbar, U, ll = self._stacked_proposal(xbar, U, lm, obs, slot, confirmed, groups,
                                                     R_sqrt, pre, lam)
                log_w += ll
        elif self.uses_proposal:
            xbar, U = self._sequential_proposal(xbar, U, lm, obs, slot, confirmed, R_sqrt, log_w)

        # ---- sample the pose; its uncertainty becomes zero (§4 steps 1, 4)
        poses = self._sample(xbar, U, rng)

        # ---- landmark updates with the sampled pose, all pairs at once (eqs. 30–35)
        num_new = np.zeros(P, int)
        for k, J in groups:
            model = self.models[LandmarkKind(k)]
            m_has = has[:, J]
            if m_has.any() and self.uses_proposal:
                # only the associated (particle, observation) pairs; each pair's update is
                # computed alone (its log-likelihood is not used by the proposal filters)
                pp, jj = np.nonzero(m_has)
                Jj = J[jj] if len(groups) > 1 else jj
                s_pj = slot[pp, Jj]
                mu_n, Sig_n, _ = self._landmark_update(poses[pp], lm.means[pp, s_pj],
                                                       lm.covs[pp, s_pj], obs.z[Jj],
                                                       obs.R[Jj], None if R_sqrt is None else R_sqrt[Jj],
                                                       model)
                if self._kernels == 'numba':
                    self._scatter_numba(lm, poses, obs, pp, s_pj, Jj, mu_n, Sig_n, model)
                else:
                    lm.means[pp, s_pj] = mu_n
                    lm.covs[pp, s_pj] = Sig_n
                    lm.seen[pp, s_pj] += 1
                    if model.kind == LandmarkKind.LINE:
                        t = self._segment_coords(poses[pp], obs.endpoints[Jj], mu_n)
                        ext = lm.extents[pp, s_pj]
                        lm.extents[pp, s_pj, 0] = np.fmin(ext[:, 0], t.min(axis=-1))
                        lm.extents[pp, s_pj, 1] = np.fmax(ext[:, 1], t.max(axis=-1))
            elif m_has.any():
                sl = slot[:, J]
                mu = lm.means[ar[:, None], sl]
                Sig = lm.covs[ar[:, None], sl]
                stand_in = model.g(poses[:, None, :], obs.z[J][None], normalise=False)
                mu = np.where(m_has[..., None], mu, stand_in)
                Sig = np.where(m_has[..., None, None], Sig, np.eye(2))
                mu_n, Sig_n, ll = self._landmark_update(poses[:, None, :], mu, Sig, obs.z[J][None],
                                                        obs.R[J][None],
                                                        None if R_sqrt is None else R_sqrt[J][None], model)
                if not self.uses_proposal:
                    log_w += np.where(confirmed[:, J], ll, 0.0).sum(axis=1)
                pp, jj = np.nonzero(m_has)
                lm.means[pp, sl[pp, jj]] = mu_n[pp, jj]
                lm.covs[pp, sl[pp, jj]] = Sig_n[pp, jj]
                lm.seen[pp, sl[pp, jj]] += 1
                if model.kind == LandmarkKind.LINE:
                    t = self._segment_coords(poses[pp], obs.endpoints[J][jj], mu_n[pp, jj])
                    ext = lm.extents[pp, sl[pp, jj]]
                    lo = np.fmin(ext[:, 0], t.min(axis=-1))
                    hi = np.fmax(ext[:, 1], t.max(axis=-1))
                    lm.extents[pp, sl[pp, jj], 0] = lo
                    lm.extents[pp, sl[pp, jj], 1] = hi
        new_mask = assoc == NEW
        if new_mask.any():
            if self._kernels == 'numba':
                from stsoslam_offline.filters import association_kernels as ak
                new_slot = ak.allocate_slots(lm.active, new_mask)
            else:
                new_slot = allocate_slots(lm.active, new_mask)
            for k, J in groups:
                model = self.models[LandmarkKind(k)]
                nm = new_mask[:, J]
                if not nm.any():
                    continue
                pp, jj = np.nonzero(nm)
                mu0, Sig0 = self._landmark_init(poses[pp], obs.z[J][jj], obs.R[J][jj], model)
                s = new_slot[:, J][pp, jj]
                lm.means[pp, s] = mu0
                lm.covs[pp, s] = Sig0
                lm.active[pp, s] = True
                lm.kind[pp, s] = int(k)
                lm.ids[pp, s] = obs.ids[J][jj]
                lm.seen[pp, s] = 1
                lm.missed[pp, s] = 0
                if model.kind == LandmarkKind.LINE:
                    t = self._segment_coords(poses[pp], obs.endpoints[J][jj], mu0)
                    lm.extents[pp, s, 0] = t.min(axis=-1)
                    lm.extents[pp, s, 1] = t.max(axis=-1)
                else:
                    lm.extents[pp, s] = np.nan
            num_new = new_mask.sum(axis=1)

        if not self.known:
            # constant new-feature likelihood for every observation outside the weight
            detR = obs.R[:, 0, 0] * obs.R[:, 1, 1] - obs.R[:, 0, 1] * obs.R[:, 1, 0]
            log_p0 = -0.5 * cfg.gate_augment - _LOG_2PI - 0.5 * np.log(detR)     # (M,)
            log_w += np.where(confirmed, 0.0, log_p0[None, :]).sum(axis=1)
            if cfg.landmark_occlusion and obs.beams is not None:
                # the landmarks this step created were seen too
                if new_mask.any():
                    self._life_cycle(lm, poses, has | new_mask, np.where(has, slot, new_slot),
                                     obs.beams)
                else:
                    self._life_cycle(lm, poses, has, slot, obs.beams)
            else:
                self._life_cycle(lm, poses, has, slot)
            every = cfg.landmark_merge_every
            if every > 0 and (state.step + 1) % every == 0:
                # pairs with a landmark this step associated (a duplicate in view is seen)
                touched = np.zeros(lm.active.shape, bool)
                pp, jj = np.nonzero(has)
                touched[pp, slot[pp, jj]] = True
                self.merged += int(merge_duplicate_lines(
                    lm, poses, reach_m=cfg.landmark_merge_reach_m,
                    max_offset_m=cfg.landmark_merge_offset_m,
                    max_angle_rad=math.radians(cfg.landmark_merge_deg),
                    max_gap_m=cfg.landmark_merge_gap_m, min_seen=cfg.landmark_merge_min_seen,
                    touched=touched, use_kernel=self._kernels == 'numba').sum())

        # ---- weights and resampling
        if not np.all(np.isfinite(log_w)):
            log_w = np.where(np.isfinite(log_w), log_w, -np.inf)
        try:
            log_w = normalise_log_weights(log_w)
        except FilterError as err:
            raise FilterError(f'{err} (step {state.step + 1}, t={obs.stamp:.3f} s)') from None
        ess = effective_sample_size(log_w)
        best = int(np.argmax(log_w))
        info_assoc = int(has[best].sum())
        info_new = int(num_new[best])
        parents = None
        if ess < cfg.resample_ess_ratio * P:
            parents = systematic_resample(log_w, rng)
            poses = poses[parents]
            lm = lm.take(parents)
            log_w = np.full(P, -np.log(P))
            if stf_v is not None:
                stf_v = stf_v[parents]
        zeros = np.zeros((P, 3, 3))
        new = FilterState(poses, zeros, log_w, lm, state.step + 1, stf_v,
                          np.zeros((P, 3, 3)) if self.sqrt_form else None)
        info = StepInfo(ess, parents is not None, M, info_assoc, info_new, float(lam.mean()),
                        parents)
        return new, info

    def _sequential_proposal(self, xbar: F64, U: F64, lm: LandmarkSet, obs: LandmarkObservations,
                             slot: NDArray[np.intp], confirmed: NDArray[np.bool_], R_sqrt: F64 | None,
                             log_w: F64) -> tuple[F64, F64]:
        """The proposal update folding the confirmed observations in one after another
        (``filter.proposal_fold = 'sequential'``, the paper's; eqs. 18–29, 36): each one uses
        the pose posterior updated by the earlier ones, and its weight factor is taken before
        its own update. Particles without observation j keep their state through step j.
        Each factor is added to ``log_w`` (P,) in place.

        Returns:
            x⁺ (P, 3), U⁺.
        """
        P = xbar.shape[0]
        M = obs.count
        ar = np.arange(P)
        # the landmarks do not change during the proposal: gather them for all j at once
        mu_all = lm.means[ar[:, None], slot]                            # (P, M, 2)
        Sig_all = lm.covs[ar[:, None], slot]                            # (P, M, 2, 2)
        col_any = confirmed.any(axis=0).tolist()
        col_all = confirmed.all(axis=0).tolist()
        kinds = obs.kind.tolist()
        for j in range(M):
            if not col_any[j]:
                continue
            mask = confirmed[:, j]
            model = self.models[LandmarkKind(kinds[j])]
            z_j = obs.z[j]
            mu, Sig = mu_all[:, j], Sig_all[:, j]
            if not col_all[j]:
                mu = np.where(mask[:, None], mu, model.g(xbar, z_j[None], normalise=False))
                Sig = np.where(mask[:, None, None], Sig, np.eye(2))
            xn, Un, ll = self._proposal_update(xbar, U, mu, Sig, z_j, obs.R[j],
                                               None if R_sqrt is None else R_sqrt[j],
                                               model)                   # ll: eq. 36, before the update
            if col_all[j]:
                xbar, U = xn, Un
                log_w += ll
            else:
                xbar = np.where(mask[:, None], xn, xbar)
                U = np.where(mask[:, None, None], Un, U)
                log_w += np.where(mask, ll, 0.0)
        return xbar, U

    def _stacked_groups(self, xbar: F64, lm: LandmarkSet, obs: LandmarkObservations,
                        slot: NDArray[np.intp], confirmed: NDArray[np.bool_], groups: list):
        """Per kind group with a confirmed observation: (J, c, all_c, model, mu, Sig) —
        observation indices, their (P, K) confirmed mask, whether all are, the model and the
        landmarks (P, K, 2), (P, K, 2, 2) (stand-ins where unconfirmed keep the arithmetic finite)."""
        ar = np.arange(xbar.shape[0])
        for k, J in groups:
            c = confirmed[:, J]
            if not c.any():
                continue
            model = self.models[LandmarkKind(k)]
            mu = lm.means[ar[:, None], slot[:, J]]                          # (P, K, 2)
            Sig = lm.covs[ar[:, None], slot[:, J]]
            all_c = bool(c.all())
            if not all_c:
                mu = np.where(c[..., None], mu, model.g(xbar[:, None, :], obs.z[J][None],
                                                        normalise=False))
                Sig = np.where(c[..., None, None], Sig, np.eye(2))
            yield J, c, all_c, model, mu, Sig

    def _stacked_terms_groups(self, xbar: F64, T: F64, lm: LandmarkSet, obs: LandmarkObservations,
                              slot: NDArray[np.intp], confirmed: NDArray[np.bool_], groups: list,
                              R_sqrt: F64 | None) -> list[tuple]:
        """``_stacked_groups`` with each group's ``_stacked_terms`` appended: (…, ν, W, D)."""
        return [g + self._stacked_terms(xbar, T, g[4], g[5], obs.z[g[0]], obs.R[g[0]],
                                        None if R_sqrt is None else R_sqrt[g[0]], g[3])
                for g in self._stacked_groups(xbar, lm, obs, slot, confirmed, groups)]

    def _stacked_proposal(self, xbar: F64, U: F64, lm: LandmarkSet, obs: LandmarkObservations,
                          slot: NDArray[np.intp], confirmed: NDArray[np.bool_], groups: list,
                          R_sqrt: F64 | None, pre: list | None = None, lam: F64 | None = None
                          ) -> tuple[F64, F64, F64]:
        """The proposal update with all of the step's confirmed observations as one stacked
        observation (``filter.proposal_fold = 'stacked'``; ALGORITHM §4 step 3, eqs. 18–29, 36).

        Every observation is linearised (FastSLAM 2.0) or pushed through the sigma set
        (CDFastSLAM, STSOSLAM) about the same prior (x̄, P) — the sequential fold uses each
        posterior in turn; the two agree exactly for a linear model and to second order
        otherwise. The hook ``_stacked_terms`` gives each observation's innovation ν, latent
        columns W and landmark + sensor covariance D (``_stacked_info`` their sums);
        ``sigma_points.stacked_solve`` does the update. Unconfirmed (particle, observation)
        pairs get zero gain and no weight factor; a particle with none keeps its prior.

        ``pre``: ``_stacked_terms_groups`` at the un-faded prior (STSOSLAM's fading used them);
        the particles with ``lam`` > 1 (whose U was inflated since) get theirs recomputed.

        Returns:
            x⁺ (P, 3), U⁺ (the filter's pose uncertainty representation), log-likelihood (P,)
            of the stacked innovation before the update (0 without confirmed observations).
        """
        P = xbar.shape[0]
        T = self._pose_factor(U)
        info = None
        some = np.zeros(P, bool)
        if pre is None:
            for J, c, all_c, model, mu, Sig in self._stacked_groups(xbar, lm, obs, slot, confirmed,
                                                                    groups):
                some |= c.any(axis=1)
                inf = self._stacked_info(xbar, T, mu, Sig, obs.z[J], obs.R[J],
                                         None if R_sqrt is None else R_sqrt[J], model,
                                         None if all_c else c)
                info = inf if info is None else tuple(a + b for a, b in zip(info, inf))
        else:
            redo = np.flatnonzero(lam > 1.0)
            for J, c, all_c, model, mu, Sig, nu, W, D in pre:
                some |= c.any(axis=1)
                if redo.size:
                    nu, W = nu.copy(), W.copy()
                    nu[redo], W[redo], _ = self._stacked_terms(
                        xbar[redo], T[redo], mu[redo], Sig[redo], obs.z[J], obs.R[J],
                        None if R_sqrt is None else R_sqrt[J], model)
                inf = stacked_information(nu, W, D, None if all_c else c)
                info = inf if info is None else tuple(a + b for a, b in zip(info, inf))
        x, F, ll = stacked_solve(xbar, T, *info)
        Un = self._from_factor(F)
        if not some.all():                           # particles without any: prior kept exactly
            x = np.where(some[:, None], x, xbar)
            Un = np.where(some[:, None, None], Un, U)
        return x, Un, ll

    def _stacked_info(self, xbar: F64, T: F64, mu: F64, Sig: F64, z: F64, R: F64,
                      R_sqrt: F64 | None, model, mask: NDArray[np.bool_] | None) -> tuple:
        """``sigma_points.stacked_information`` of one group's ``_stacked_terms``."""
        return stacked_information(*self._stacked_terms(xbar, T, mu, Sig, z, R, R_sqrt, model), mask)

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def _segment_coords(poses: F64, endpoints: F64, lines: F64) -> F64:
        """(K, 2) coordinates along ``lines`` (K, 2) of observed segment ends (K, 2, 2) seen from ``poses`` (K, 3)."""
        world = transform_points(poses, endpoints)                          # (K, 2, 2)
        return line_coordinate(lines[:, None, :], world)

    def _veto_duplicates(self, assoc: NDArray[np.intp], xbar: F64, lm: LandmarkSet,
                         obs: LandmarkObservations) -> None:
        """Turn NEW codes that repeat a confirmed landmark of their particle into IGNORE
        (``filter.landmark_new_veto``, ``landmarks.duplicate_of_confirmed``; in place)."""
        pp, jj = np.nonzero(assoc == NEW)
        if pp.size == 0:
            return
        cfg = self.cfg
        kinds = obs.kind[jj]
        world = np.empty((pp.size, 2))
        for k, model in self.models.items():
            sel = kinds == int(k)
            if sel.any():
                world[sel] = model.g(xbar[pp[sel]], obs.z[jj[sel]], normalise=False)
        ends = transform_points(xbar[pp], obs.endpoints[jj])                 # (n, 2, 2)
        dup = duplicate_of_confirmed(
            lm, pp, kinds, world, ends, max_offset_m=cfg.landmark_merge_offset_m,
            max_angle_rad=math.radians(cfg.landmark_merge_deg), max_gap_m=cfg.landmark_merge_gap_m,
            min_seen=cfg.landmark_merge_min_seen, use_kernel=self._kernels == 'numba')
        if dup.any():
            assoc[pp[dup], jj[dup]] = IGNORE
            self.vetoed += int(dup.sum())

    def _life_cycle(self, lm: LandmarkSet, poses: F64, has: NDArray[np.bool_],
                    slot: NDArray[np.intp], beams: ScanBeams | None = None) -> None:
        """Count misses of landmarks expected in view but not associated; prune (in place).

        Works on the slots up to the last one in use (slots fill from the lowest free one), and
        per kind on the columns some particle holds of that kind, not on the whole capacity.
        With ``beams`` (``filter.landmark_occlusion``): the occlusion-aware rule
        (``_life_cycle_occlusion``).

        Args:
            lm: the landmark set (``missed`` and ``active`` updated in place).
            poses: (P, 3) the sampled poses.
            has: (P, M) observation j associated to slot ``slot[p, j]`` (with ``beams`` also the
                landmarks created this step).
            slot: (P, M) slots.
            beams: the scan's beams, or None.
        """
        cfg = self.cfg
        if cfg.sensor_max_range_m is None:
            return
        used = np.flatnonzero(lm.active.any(axis=0))
        if used.size == 0:
            return
        C = int(used[-1]) + 1
        if beams is not None:
            if self._kernels == 'numba':
                self._life_cycle_occlusion_numba(lm, poses, has, slot, C, beams)
            else:
                self._life_cycle_occlusion(lm, poses, has, slot, C, beams)
            return
        if self._kernels == 'numba':
            self._life_cycle_numba(lm, poses, has, slot, C)
            return
        expected = self._expected_in_view(lm, poses, C)
        act = lm.active[:, :C]
        P = lm.active.shape[0]
        hit = np.zeros((P, C), bool)
        pp, jj = np.nonzero(has)
        hit[pp, slot[pp, jj]] = True
        miss = expected & ~hit
        missed = lm.missed[:, :C]                        # views: updated in place
        missed[miss] += 1
        prune = act & (missed - lm.seen[:, :C] >= cfg.landmark_prune_missed)
        if not cfg.landmark_prune_confirmed:
            # a confirmed wall hidden behind another is "expected" but unseen: keep it
            prune &= lm.seen[:, :C] < cfg.landmark_min_seen
        act[prune] = False

    def _expected_in_view(self, lm: LandmarkSet, poses: F64, C: int,
                          max_range_m: float | None = None) -> NDArray[np.bool_]:
        """(P, C) active landmarks of the slots [0, C) expected in view of ``poses`` (P, 3):
        within ``max_range_m`` (None: ``sensor_max_range_m``) and the field of view (lines: their
        extent's midpoint)."""
        cfg = self.cfg
        max_range = cfg.sensor_max_range_m if max_range_m is None else max_range_m
        P = lm.active.shape[0]
        act = lm.active[:, :C]
        kind_c = lm.kind[:, :C]
        half_fov = np.deg2rad(cfg.sensor_fov_deg) / 2.0
        expected = np.zeros((P, C), bool)
        for kind, model in self.models.items():
            sel = act & (kind_c == int(kind))
            cols = np.flatnonzero(sel.any(axis=0))
            if cols.size == 0:
                continue
            if cols.size == C:
                means, ext = lm.means[:, :C], lm.extents[:, :C]
            else:
                means, ext = lm.means[:, cols], lm.extents[:, cols]
                sel = sel[:, cols]
            kw = {}
            if isinstance(model, LineModel):
                ca, sa = self._line_trig.get(lm.means[..., 1])
                kw['trig'] = (ca[:, :C], sa[:, :C]) if cols.size == C else (ca[:, cols], sa[:, cols])
            with np.errstate(invalid='ignore'):
                ev = model.expected_in_view(poses[:, None, :], means, ext,
                                            max_range, half_fov, **kw)
            if cols.size == C:
                expected |= sel & ev
            else:
                expected[:, cols] |= sel & ev
        return expected

    def _life_cycle_occlusion(self, lm: LandmarkSet, poses: F64, has: NDArray[np.bool_],
                              slot: NDArray[np.intp], C: int, beams: ScanBeams) -> None:
        """The occlusion-aware life cycle on the slots [0, C) (numpy reference; in place).

        FastSLAM's negative evidence (Montemerlo et al. 2003; the FastSLAM book's landmark
        existence counter) with occlusion read from the scan itself: a landmark expected in view
        (``_expected_in_view``) but not associated is looked at along the beam towards it (a
        point; a line's extent midpoint), from the sensor's pose ``pose ⊕ beams.sensor_pose``:
        a return shorter than its distance d − margin means it is hidden (no evidence), a return
        within ±margin of d means something is there and the landmark lost the association
        (``surface_weight`` misses), a beam that passes beyond d + margin or returns nothing
        while d + margin is within range means free space where the landmark should be
        (``free_weight`` misses); a line the beam meets at less than ``min_incidence_deg``
        gives none (grazing).
        ``missed`` holds the net score: + the misses, −hit_weight per association, clamped at
        −``landmark_occlusion_cap`` (the clamp of occupancy grids: history protects a landmark
        only that far), and any landmark, confirmed or not, is pruned at a score ≥
        ``landmark_prune_missed``. Of two copies of one wall the one that keeps losing the
        association is pruned within a few views.
        """
        cfg = self.cfg
        P = lm.active.shape[0]
        act = lm.active[:, :C]
        expected = self._expected_in_view(lm, poses, C, self._occlusion_range())
        hit = np.zeros((P, C), bool)
        pp, jj = np.nonzero(has)
        hit[pp, slot[pp, jj]] = True
        score = lm.missed[:, :C]                         # a view: updated in place
        pp, ll = np.nonzero(expected & ~hit)
        if pp.size:
            x = np.ascontiguousarray(poses, dtype=np.float64)
            cth, sth = np.cos(x[:, 2]), np.sin(x[:, 2])
            sp = beams.sensor_pose
            xs = x[:, 0] + (cth * sp[0] - sth * sp[1])
            ys = x[:, 1] + (sth * sp[0] + cth * sp[1])
            ts = x[:, 2] + sp[2]
            m = lm.means[pp, ll]
            qx, qy = m[:, 0].copy(), m[:, 1].copy()
            use = np.ones(pp.shape, bool)
            line_kind = next((int(k) for k, mod in self.models.items() if isinstance(mod, LineModel)), None)
            if line_kind is not None:
                li = np.flatnonzero(lm.kind[pp, ll] == line_kind)
                if li.size:
                    ca, sa = self._line_trig.get(lm.means[..., 1])
                    c, s_ = ca[pp[li], ll[li]], sa[pp[li], ll[li]]
                    ext = lm.extents[pp[li], ll[li]]
                    t = 0.5 * (ext[:, 0] + ext[:, 1])
                    qx[li] = m[li, 0] * c - t * s_
                    qy[li] = m[li, 0] * s_ + t * c
                    sin_min = self._sin_min_incidence
                    if sin_min > 0.0:
                        # a grazing beam: a small error of the line's direction moves where
                        # the beam meets it far along the beam; no evidence
                        dxs, dys = qx[li] - xs[pp[li]], qy[li] - ys[pp[li]]
                        use[li] = np.abs(dxs * c + dys * s_) >= sin_min * np.sqrt(dxs * dxs + dys * dys)
            code, kb = beam_evidence(qx, qy, xs[pp], ys[pp], ts[pp], beams,
                                     cfg.landmark_occlusion_margin_m, return_beam=True)
            code = np.where(use, code, 0)
            if cfg.landmark_occlusion_explained:
                # a miss counts only when a landmark associated this step explains the return
                ev = np.flatnonzero(code != 0)
                r = beams.ranges[kb[ev]]
                ret = r < beams.range_max
                ev, r = ev[ret], r[ret]
                code[np.setdiff1d(np.flatnonzero(code != 0), ev)] = 0
                if ev.size:
                    cts, sts = np.cos(ts), np.sin(ts)
                    bc, bs = self._beam_trig(beams)
                    k, p_ = kb[ev], pp[ev]
                    rx = xs[p_] + r * (cts[p_] * bc[k] - sts[p_] * bs[k])
                    ry = ys[p_] + r * (sts[p_] * bc[k] + cts[p_] * bs[k])
                    point_kind = next((int(k_) for k_, mod in self.models.items()
                                       if not isinstance(mod, LineModel)), -1)
                    trig = self._line_trig.get(lm.means[..., 1]) if line_kind is not None else (None, None)
                    ex = _explained(rx, ry, p_, has, slot, lm, trig[0], trig[1],
                                    -1 if line_kind is None else line_kind, point_kind,
                                    cfg.landmark_occlusion_margin_m)
                    code[ev[~ex]] = 0
            add = np.where(code == 1, cfg.landmark_occlusion_surface_weight,
                           np.where(code == 2, cfg.landmark_occlusion_free_weight, 0))
            score[pp, ll] += add.astype(score.dtype)
        hh = act & hit
        score[hh] = np.maximum(score[hh] - cfg.landmark_occlusion_hit_weight, -cfg.landmark_occlusion_cap)
        act[act & (score >= cfg.landmark_prune_missed)] = False

    def _occlusion_range(self) -> float:
        """The range [m] within which the occlusion-aware life cycle weighs a landmark's evidence:
        ``sensor_max_range_m`` capped at ``landmark_occlusion_max_range_m`` (None: no cap)."""
        cfg = self.cfg
        if cfg.landmark_occlusion_max_range_m is None:
            return float(cfg.sensor_max_range_m)
        return float(min(cfg.sensor_max_range_m, cfg.landmark_occlusion_max_range_m))

    def _kernel_view(self, lm: LandmarkSet, poses: F64) -> tuple:
        """What the life-cycle kernels take besides the counters: the point and line kind codes
        (-1: no such model), cos / sin of the line directions (the ``TrigCache``; (0, 0) without
        lines), half the field of view [rad] and the poses as a contiguous (P, 3) float64."""
        point_kind = line_kind = -1
        for kind, model in self.models.items():
            if isinstance(model, LineModel):
                line_kind = int(kind)
            else:
                point_kind = int(kind)
        if line_kind >= 0:
            ca, sa = self._line_trig.get(lm.means[..., 1])
        else:
            ca = sa = np.zeros((0, 0))
        half_fov = np.deg2rad(self.cfg.sensor_fov_deg) / 2.0
        return point_kind, line_kind, ca, sa, half_fov, np.ascontiguousarray(poses, dtype=np.float64)

    def _life_cycle_occlusion_numba(self, lm: LandmarkSet, poses: F64, has: NDArray[np.bool_],
                                    slot: NDArray[np.intp], C: int, beams: ScanBeams) -> None:
        """``_life_cycle_occlusion`` by the compiled kernel (the same scores and pruning;
        ``association_kernels.life_cycle_occlusion``)."""
        from stsoslam_offline.filters import association_kernels as ak
        cfg = self.cfg
        point_kind, line_kind, ca, sa, half_fov, x = self._kernel_view(lm, poses)
        explain = bool(cfg.landmark_occlusion_explained)
        if explain:
            ts = x[:, 2] + beams.sensor_pose[2]
            cts, sts = np.cos(ts), np.sin(ts)
            bc, bs = self._beam_trig(beams)
        else:
            cts = sts = bc = bs = np.zeros(0)
        ak.life_cycle_occlusion(
            lm.active, lm.kind, lm.means, lm.extents, ca, sa, x, np.cos(x[:, 2]), np.sin(x[:, 2]),
            np.ascontiguousarray(has), np.ascontiguousarray(slot, np.int64), lm.missed, C,
            point_kind, line_kind, self._occlusion_range(), bool(half_fov < np.pi),
            float(np.cos(half_fov)), int(cfg.landmark_prune_missed),
            np.ascontiguousarray(beams.ranges, dtype=np.float64), float(beams.angle_min),
            float(beams.angle_increment), float(beams.range_min), float(beams.range_max),
            np.ascontiguousarray(beams.sensor_pose, dtype=np.float64),
            float(cfg.landmark_occlusion_margin_m), int(cfg.landmark_occlusion_cap),
            int(cfg.landmark_occlusion_free_weight), int(cfg.landmark_occlusion_hit_weight),
            int(cfg.landmark_occlusion_surface_weight), float(self._sin_min_incidence), explain,
            cts, sts, bc, bs)

    @staticmethod
    def _beam_trig(beams: ScanBeams) -> tuple[F64, F64]:
        """(N,) cos and sin of the beam angles in the sensor frame."""
        a = beams.angle_min + beams.angle_increment * np.arange(beams.ranges.shape[0])
        return np.cos(a), np.sin(a)

    def _scatter_numba(self, lm: LandmarkSet, poses: F64, obs: LandmarkObservations,
                       pp: NDArray[np.intp], sl: NDArray[np.intp], Jj: NDArray[np.intp], mu: F64,
                       Sig: F64, model) -> None:
        """The landmark updates of the pairs written back by the compiled kernel (the numpy
        branch's values: means, covariances, seen + 1, line extents)."""
        from stsoslam_offline.filters import association_kernels as ak
        is_line = model.kind == LandmarkKind.LINE
        mu = np.ascontiguousarray(mu, dtype=np.float64)
        x = np.ascontiguousarray(poses, dtype=np.float64)
        if is_line:
            ca, sa = np.cos(mu[:, 1]), np.sin(mu[:, 1])
            cth, sth = np.cos(x[:, 2]), np.sin(x[:, 2])
        else:
            ca = sa = cth = sth = np.zeros(0)
        # contiguous int64 indices: one compiled signature (np.nonzero gives strided views)
        ak.scatter_updates(lm.means, lm.covs, lm.seen, lm.extents, np.ascontiguousarray(pp, np.int64),
                           np.ascontiguousarray(sl, np.int64), mu,
                           np.ascontiguousarray(Sig, dtype=np.float64), is_line, x, cth, sth,
                           np.ascontiguousarray(obs.endpoints, dtype=np.float64),
                           np.ascontiguousarray(Jj, np.int64), ca, sa)

    def _life_cycle_numba(self, lm: LandmarkSet, poses: F64, has: NDArray[np.bool_],
                          slot: NDArray[np.intp], C: int) -> None:
        """``_life_cycle`` on the slots [0, C) by the compiled kernel (the same counters and
        pruning; ``association_kernels.life_cycle``)."""
        from stsoslam_offline.filters import association_kernels as ak
        cfg = self.cfg
        point_kind, line_kind, ca, sa, half_fov, x = self._kernel_view(lm, poses)
        ak.life_cycle(lm.active, lm.kind, lm.means, lm.extents, ca, sa, x, np.cos(x[:, 2]),
                      np.sin(x[:, 2]), np.ascontiguousarray(has), np.ascontiguousarray(slot, np.int64),
                      lm.seen, lm.missed, C, point_kind, line_kind, float(cfg.sensor_max_range_m),
                      bool(half_fov < np.pi), float(np.cos(half_fov)), int(cfg.landmark_prune_missed),
                      bool(cfg.landmark_prune_confirmed), int(cfg.landmark_min_seen))

    # ------------------------------------------------------------------ STF (§3)

    def _fading(self, xbar: F64, U: F64, lm: LandmarkSet, obs: LandmarkObservations,
                slot: NDArray[np.intp], confirmed: NDArray[np.bool_], stf_v: F64 | None,
                groups: list | None = None) -> tuple[F64, F64]:
        """Per-particle fading factor λ (eqs. 6–10) and the updated residual statistic v.

        Only filters with ``stf = True`` are asked for it; STSOSLAM implements it
        (``filters/stsoslam.py``).

        Returns:
            λ (P,), updated v (P,).
        """
        raise NotImplementedError(f'{type(self).__name__} has no strong tracking fading')

    def _inflate(self, U: F64, lam: F64) -> F64:
        """Eq. 22: P_t|t−1 ← λ P_t|t−1 (square-root form S ← √λ S)."""
        if self.sqrt_form:
            return U * np.sqrt(lam)[:, None, None]
        return U * lam[:, None, None]

    # ------------------------------------------------------------------ hooks

    @abc.abstractmethod
    def _predict(self, poses: F64, U: F64, u: ControlInput, rng: np.random.Generator
                 ) -> tuple[F64, F64]:
        """Pose mean and uncertainty after the control (for all particles)."""

    @abc.abstractmethod
    def _innovation(self, xbar: F64, U: F64, mu: F64, Sig: F64, model) -> tuple[F64, F64, F64]:
        """Predicted observation ẑ and its covariance parts (P_zzˣ from the pose, P_zzᵐ from the landmark)."""

    @abc.abstractmethod
    def _proposal_update(self, xbar: F64, U: F64, mu: F64, Sig: F64, z: F64, R: F64, R_sqrt: F64,
                         model) -> tuple[F64, F64, F64]:
        """Condition the pose proposal on one observation: (x̄⁺, U⁺, log-likelihood before it)."""

    def _pose_factor(self, U: F64) -> F64:
        """(P, 3, 3) square-root factor T of the pose covariance (P = T Tᵀ) from U."""
        raise NotImplementedError(f'{type(self).__name__} has no stacked proposal')

    def _stacked_terms(self, xbar: F64, T: F64, mu: F64, Sig: F64, z: F64, R: F64,
                       R_sqrt: F64 | None, model) -> tuple[F64, F64, F64]:
        """Per observation of the stacked proposal (``sigma_points.stacked_update``):
        innovations ν (P, K, 2), latent columns W (P, K, 2, q) and D (P, K, 2, 2), for landmarks
        ``mu`` (P, K, 2), ``Sig`` (P, K, 2, 2), observations ``z`` (K, 2), noise ``R`` (K, 2, 2)."""
        raise NotImplementedError(f'{type(self).__name__} has no stacked proposal')

    def _from_factor(self, F: F64) -> F64:
        """U from the (P, 3, 3) lower factor F of the pose covariance (P = F Fᵀ)."""
        raise NotImplementedError(f'{type(self).__name__} has no stacked proposal')

    @abc.abstractmethod
    def _sample(self, xbar: F64, U: F64, rng: np.random.Generator) -> F64:
        """Draw each particle's pose from its proposal."""

    @abc.abstractmethod
    def _landmark_update(self, pose: F64, mu: F64, Sig: F64, z: F64, R: F64, R_sqrt: F64, model
                         ) -> tuple[F64, F64, F64]:
        """Landmark posterior given the (fixed) pose: (μ⁺, Σ⁺, log-likelihood before it)."""

    @abc.abstractmethod
    def _landmark_init(self, pose: F64, z: F64, R: F64, model) -> tuple[F64, F64]:
        """A new landmark's mean and covariance from the inverse model."""

    def _nan_covs(self, P: int) -> F64:
        """(P, 3, 3) read-only NaN pose covariances (cached): what ``state.pose_covs`` holds
        while a deferred prediction is pending (``materialise`` gives the real ones)."""
        cache = getattr(self, '_nan_cache', None)
        if cache is None or cache.shape[0] != P:
            cache = np.full((P, 3, 3), np.nan)
            cache.setflags(write=False)
            self._nan_cache = cache
        return cache


def gauss_loglik(nu: F64, Sinv: F64, S: F64) -> F64:
    """log N(ν; 0, S) for (..., 2) innovations, given S⁻¹ (closed form) and S (eq. 36)."""
    n0, n1 = nu[..., 0], nu[..., 1]
    q = Sinv[..., 0, 0] * n0 * n0 + (Sinv[..., 0, 1] + Sinv[..., 1, 0]) * n0 * n1 \
        + Sinv[..., 1, 1] * n1 * n1
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    with np.errstate(invalid='ignore', divide='ignore'):
        return -0.5 * q - _LOG_2PI - 0.5 * np.log(det)


def _dd():
    """The compiled kernels (``filters/dd_kernels.py``), imported on first use so that runs with
    ``filter.kernels = 'numpy'`` never import numba."""
    from stsoslam_offline.filters import dd_kernels
    return dd_kernels


def _c64(a) -> F64:
    """A C-contiguous, writeable float64 array of ``a`` (one numba signature per kernel)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return a if a.flags.writeable else a.copy()


def _rows(lead: tuple, a, tail: int) -> F64:
    """``a`` broadcast to ``lead`` + its last ``tail`` axes, flattened to (n, …) rows (``_c64``)."""
    t = a.shape[a.ndim - tail:]
    if a.shape[:a.ndim - tail] != lead:
        a = np.broadcast_to(a, lead + t)
    return _c64(a.reshape((-1,) + t))


class SigmaPointParticleFilter(ParticleFilter):
    """Derivative-free hooks: Stirling sigma points in square-root form (ALGORITHM §2, §4).

    ``order`` 1 = DD1 (CDFastSLAM), 2 = DD2 (STSOSLAM). U is the lower square-root factor of the
    pose covariance. The measurement sigma set is the pose augmented with the landmark
    (N = 5, 11 points — the paper's "N = 5"); P_xz uses only the pose rows.

    ``filter.kernels = 'numba'``: the hooks ``_innovation``, ``_proposal_update``, the sequential
    fold (``_sequential_proposal``, one compiled call per step), ``_landmark_update``,
    ``_landmark_init`` and, with the odometry model, ``_predict_many`` run the compiled kernels of
    ``filters/dd_kernels.py`` (the same equations; tested against this numpy code, the
    reference). Observation models other than the shipped two, the car model and the stacked
    fold keep the numpy code.
    """

    sqrt_form = True
    order = 2

    _POSE_ANGLES = (False, False, True)

    # Deferred prediction. Between observation steps only the noise-free propagation of each
    # particle's mean is formed; the controls are kept in ``state.pending``. At the next observation
    # step (or after ``compose_max_steps`` steps, or on ``materialise``) one DD step over the
    # composed motion x_k = f(… f(x_0, u_1 + v_1) …, u_k + v_k), with the augmented set
    # [x_0; v_1; …; v_k] (N = 3 + r·k), gives the predicted mean and factor. This is the Stirling
    # interpolation of the whole motion since the last sample — the proposal needs only the
    # prediction at the observation step (Bailey's code predicts every step; with S_0 = 0 both
    # agree to second order). It makes predict-only steps a single f evaluation per particle.

    def step(self, state: FilterState, u: ControlInput, obs: LandmarkObservations,
             rng: np.random.Generator) -> tuple[FilterState, StepInfo]:
        """Move by ``u``, fold in ``obs`` (may be empty), resample if needed (module docstring)."""
        pending = state.pending + (u,)
        if obs.count == 0 and len(pending) < self.cfg.compose_max_steps:
            base = state.poses if not state.pending else state.base_poses
            poses = self.motion.f(state.poses, u.u, None, u.dt)
            new = FilterState(poses, self._nan_covs(state.num_particles), state.log_weights,
                              state.landmarks, state.step + 1, state.stf_v, state.pose_sqrt,
                              pending, base)
            return new, StepInfo(self._ess(state.log_weights), False, 0, 0, 0, 1.0, None)
        xbar, S = self._predict_composed(state, pending)
        if obs.count == 0:
            new = FilterState(xbar, S @ S.mT, state.log_weights, state.landmarks,
                              state.step + 1, state.stf_v, S)
            return new, StepInfo(self._ess(state.log_weights), False, 0, 0, 0, 1.0, None)
        return self._observe(state, xbar, S, obs, rng)

    def materialise(self, state: FilterState) -> FilterState:
        """The state with its deferred prediction formed: exact predicted poses, pose_covs, pose_sqrt."""
        if not state.pending:
            return state
        xbar, S = self._predict_composed(state, state.pending)
        return FilterState(xbar, S @ S.mT, state.log_weights, state.landmarks,
                           state.step, state.stf_v, S)

    def _predict_composed(self, state: FilterState, controls: tuple) -> tuple[F64, F64]:
        """Prediction from the state's base pose and factor over ``controls`` (all since the base)."""
        base = state.poses if not state.pending else state.base_poses
        S0 = state.pose_sqrt if state.pose_sqrt is not None else np.zeros((state.num_particles, 3, 3))
        return self._predict_many(base, S0, controls)

    def _predict(self, poses: F64, S: F64, u: ControlInput, rng: np.random.Generator
                 ) -> tuple[F64, F64]:
        """Eqs. 11–16 for one control step (``_predict_many`` with k = 1)."""
        return self._predict_many(poses, S, (u,))

    def _kernel_code(self, model) -> int | None:
        """The ``dd_kernels`` model code of ``model`` when the compiled kernels serve this call
        (``filter.kernels = 'numba'`` and one of the shipped observation models), else None."""
        if self.cfg.kernels != Kernels.NUMBA:
            return None
        t = type(model)
        if t is RangeBearingModel:
            return 0
        if t is LineModel:
            return 1
        return None

    def _kernel_codes(self, kind: NDArray[np.int8]) -> NDArray[np.int64] | None:
        """(M,) ``dd_kernels`` model codes of observations of ``kind`` when the kernels serve
        all of them and each kind's code is its value (the default models), else None."""
        if self.cfg.kernels != Kernels.NUMBA:
            return None
        for k in set(kind.tolist()):
            if self._kernel_code(self.models.get(LandmarkKind(k))) != k:
                return None
        return kind.astype(np.int64)

    def _predict_many(self, poses: F64, S: F64, controls: tuple) -> tuple[F64, F64]:
        """Eqs. 11–16: augmented set [x; v₁ … v_k] with blkdiag(S, chol Q₁ … chol Q_k) through f.

        One fused pass for mean and factor: 2N+1 points (N = 3 + r·k), DD moments (heading
        differenced with wrapping), S_t|t−1 = triag([Y₁, Y₂]). ``filter.kernels = 'numba'``
        with the odometry model: ``dd_kernels.predict_odometry`` (the same equations).
        """
        h = self.h
        if self.cfg.kernels == Kernels.NUMBA and type(self.motion) is OdometryModel:
            us = _c64(np.array([c.u for c in controls], float).reshape(len(controls), 3))
            Qs = _c64(np.stack([self.motion.Q_sqrt(c.u, c.dt) for c in controls]))
            return _dd().predict_odometry(int(self.order), float(h), _c64(poses), _c64(S), us, Qs)
        Qs = [self.motion.Q_sqrt(c.u, c.dt) for c in controls]              # (r, r) each
        r = Qs[0].shape[0]
        k = len(controls)
        N = 3 + r * k
        cs = getattr(self.motion, 'compose_steps', None)
        if k == 1 or cs is not None:
            X, = augmented_points([poses], [S], h, total_dims=N)
            V = noise_points(Qs, h, N, offset=3)                            # (k, 2N+1, r)
            if k == 1:
                X = self.motion.f(X, controls[0].u, V[0], controls[0].dt)   # (P, 2N+1, 3)
            else:                                                           # all k steps at once
                X = cs(X, np.array([c.u for c in controls], float), V,
                       np.array([c.dt for c in controls], float))
        else:
            X = self._propagate_prefix(poses, S, controls, Qs, h, r, N)
        mean, Y1, Y2 = dd_moments(X, h, self.order, self._POSE_ANGLES)
        return mean, triag(Y1 if Y2 is None else np.concatenate((Y1, Y2), axis=-1))

    def _propagate_prefix(self, poses: F64, S: F64, controls: tuple, Qs: list, h: float, r: int,
                          N: int) -> F64:
        """The augmented set of ``_predict_many`` pushed through the k motion steps, (P, 2N+1, 3).

        The same values, bit for bit, as pushing all 2N+1 points through every step (that is
        the definition; tested), with less work: a point whose noise direction belongs to a later
        step i sits at the centre point until step i (same state, zero noise, so the same f
        output), so step j evaluates f only on the centre, the 6 pose points and the 2r·(j+1)
        noise points of steps ≤ j. Internally the points are ordered [centre, ±pose, ±v₁, ±v₂, …]
        so that the points in play are a prefix; one gather restores the order of
        ``sigma_points`` at the end. When the pose factor S is zero (the usual case: the pose was
        sampled at the last observation step), the pose points are the centre too; they go last
        ([centre, ±v₁, …, ±pose]) and are copied from the centre at the end.
        """
        P = poses.shape[0]
        k = len(controls)
        n2 = 2 * N + 1
        zero_S = not S.any()
        X = np.empty((P, n2, 3))
        X[...] = poses[:, None, :]
        base = 1 if zero_S else 7                          # first noise point
        if not zero_S:
            hS = h * S.mT
            X[:, 1:4] += hS
            X[:, 4:7] -= hS
        V = np.zeros((k, n2, r))
        for i, F in enumerate(Qs):
            a = base + 2 * r * i
            V[i, a:a + r] = h * F.T
            V[i, a + r:a + 2 * r] = -h * F.T
        f = self.motion.f
        for i, c in enumerate(controls):
            a = base + 2 * r * i
            A = a + 2 * r
            if i:
                X[:, a:A] = X[:, :1]                       # these points start from the centre
            X[:, :A] = f(X[:, :A], c.u, V[i, :A], c.dt)
        if zero_S:
            X[:, n2 - 6:] = X[:, :1]                       # the pose points never left the centre
        return X[:, _prefix_order(N, r, zero_S)]

    def _joint_moments(self, xbar: F64, S: F64, mu: F64, Sig: F64, model
                       ) -> tuple[F64, F64, F64 | None]:
        """DD moments of h over the pose ⊕ landmark set (N = 5, 11 points, eqs. 18–21)."""
        if xbar.shape[:-1] == mu.shape[:-1] == S.shape[:-2] == Sig.shape[:-2]:
            Xp, Xm = joint_points(xbar, S, mu, chol2(Sig), self.h)
        else:                                   # leading shapes that broadcast (STF, association)
            Xp, Xm = augmented_points([xbar, mu], [S, chol2(Sig)], self.h)
        Z = model.h(Xp, Xm)
        return dd_moments(Z, self.h, self.order, model.z_angle)

    def _innovation(self, xbar, S, mu, Sig, model):
        code = self._kernel_code(model)
        if code is not None:
            lead = np.broadcast_shapes(xbar.shape[:-1], S.shape[:-2], mu.shape[:-1], Sig.shape[:-2])
            zh, Pzx, Pzm = _dd().innovation_rows(code, int(self.order), float(self.h),
                                                 _rows(lead, xbar, 1), _rows(lead, S, 2),
                                                 _rows(lead, mu, 1), _rows(lead, Sig, 2))
            return zh.reshape(lead + (2,)), Pzx.reshape(lead + (2, 2)), Pzm.reshape(lead + (2, 2))
        zh, Z1, Z2 = self._joint_moments(xbar, S, mu, Sig, model)
        Pzx = factor_cov(Z1[..., :3], None if Z2 is None else Z2[..., :3])
        Pzm = factor_cov(Z1[..., 3:], None if Z2 is None else Z2[..., 3:])
        return zh, Pzx, Pzm

    def _proposal_update(self, xbar, S, mu, Sig, z, R, R_sqrt, model):
        """Eqs. 26–29 in square-root form (sigma_points.sr_measurement_update)."""
        code = self._kernel_code(model)
        if code is not None:
            if R_sqrt is None:
                R_sqrt = chol2(R)
            lead = np.broadcast_shapes(xbar.shape[:-1], S.shape[:-2], mu.shape[:-1], Sig.shape[:-2],
                                       z.shape[:-1], R_sqrt.shape[:-2])
            x, Sn, ll = _dd().proposal_rows(code, int(self.order), float(self.h),
                                            _rows(lead, xbar, 1), _rows(lead, S, 2),
                                            _rows(lead, mu, 1), _rows(lead, Sig, 2),
                                            _rows(lead, z, 1), _rows(lead, R_sqrt, 2))
            return x.reshape(lead + (3,)), Sn.reshape(lead + (3, 3)), ll.reshape(lead)
        zh, Z1, Z2 = self._joint_moments(xbar, S, mu, Sig, model)
        K, Szz, Sinv, S_new = sr_measurement_update(S, Z1[..., :3], other_columns(Z1, Z2, 3, R_sqrt))
        nu = z - zh
        nu[..., 1] = _wrap(nu[..., 1])
        x_new = xbar + np.einsum('...ij,...j->...i', K, nu)                # eq. 28
        x_new[..., 2] = _wrap(x_new[..., 2])
        return x_new, S_new, gauss_loglik(nu, Sinv, Szz)

    def _sequential_proposal(self, xbar, U, lm, obs, slot, confirmed, R_sqrt, log_w):
        """``ParticleFilter._sequential_proposal`` (the reference); with ``filter.kernels =
        'numba'`` the whole fold in one compiled call (``dd_kernels.sequential_fold``: the same
        updates, observation by observation, skipping the pairs the reference masks out)."""
        codes = self._kernel_codes(obs.kind)
        if codes is None:
            return super()._sequential_proposal(xbar, U, lm, obs, slot, confirmed, R_sqrt, log_w)
        if R_sqrt is None:
            R_sqrt = chol2(obs.R)
        lw = _c64(log_w)
        x, S = _dd().sequential_fold(codes, int(self.order), float(self.h), _c64(xbar), _c64(U),
                                     _c64(lm.means), _c64(lm.covs),
                                     np.ascontiguousarray(slot, dtype=np.int64),
                                     np.ascontiguousarray(confirmed, dtype=np.bool_),
                                     _c64(obs.z), _c64(R_sqrt), lw)
        if lw is not log_w:
            log_w[...] = lw
        return x, S

    def _pose_factor(self, S):
        return S

    def _stacked_terms(self, xbar, S, mu, Sig, z, R, R_sqrt, model):
        """Stacked DD moments (eqs. 18–21): the pose ⊕ landmark set of every observation about
        the same (x̄, S) in one call ((P, K, 2N+1) points, N = 5). Because the DD weights of
        eq. 17 do not depend on N, these are exactly the moments of the joint set
        [pose; m₁; …; m_K] (N = 3 + 2K): W = [Z₁ˣ, Z₂ˣ] (DD1: Z₁ˣ), D = Z₁ᵐZ₁ᵐᵀ + Z₂ᵐZ₂ᵐᵀ + R."""
        P, K = mu.shape[:2]
        Xp, Xm = joint_points(np.broadcast_to(xbar[:, None, :], (P, K, 3)),
                              np.broadcast_to(S[:, None], (P, K, 3, 3)), mu, chol2(Sig), self.h)
        Z = model.h(Xp, Xm)                                                 # (P, K, 11, 2)
        zh, Z1, Z2 = dd_moments(Z, self.h, self.order, model.z_angle)
        nu = z - zh
        nu[..., 1] = _wrap(nu[..., 1])
        if Z2 is None:
            return nu, Z1[..., :3], factor_cov(Z1[..., 3:]) + R
        return nu, np.concatenate((Z1[..., :3], Z2[..., :3]), axis=-1), \
            factor_cov(Z1[..., 3:], Z2[..., 3:]) + R

    def _from_factor(self, F):
        return F                # stacked_solve's F is lower triangular: the factor itself

    def _sample(self, xbar, S, rng):
        """x = x̄ + S̄ ξ, ξ ~ N(0, I) (§4 step 4)."""
        xi = rng.standard_normal(xbar.shape)
        x = xbar + np.einsum('...ij,...j->...i', S, xi)
        x[..., 2] = _wrap(x[..., 2])
        return x

    def _landmark_update(self, pose, mu, Sig, z, R, R_sqrt, model):
        """Eqs. 30–35: landmark-only set (N = 2, 5 points) with the pose fixed, square-root form."""
        code = self._kernel_code(model)
        if code is not None:
            if R_sqrt is None:
                R_sqrt = chol2(R)
            lead = np.broadcast_shapes(pose.shape[:-1], mu.shape[:-1], Sig.shape[:-2],
                                       z.shape[:-1], R_sqrt.shape[:-2])
            mu_n, Sig_n, ll = _dd().landmark_update_rows(
                code, int(self.order), float(self.h), _rows(lead, pose, 1), _rows(lead, mu, 1),
                _rows(lead, Sig, 2), _rows(lead, z, 1), _rows(lead, R_sqrt, 2))
            return mu_n.reshape(lead + (2,)), Sig_n.reshape(lead + (2, 2)), ll.reshape(lead)
        Sm = chol2(Sig)
        Xm = sigma_points(mu, Sm, self.h)                                   # (..., 5, 2)
        Z = model.h(pose[..., None, :], Xm)
        zh, Z1, Z2 = dd_moments(Z, self.h, self.order, model.z_angle)
        K, Szz, Sinv, Sm_new = sr_measurement_update(Sm, Z1, other_columns(Z1, Z2, 2, R_sqrt))
        nu = z - zh
        nu[..., 1] = _wrap(nu[..., 1])
        mu_new = model.wrap_landmark(mu + np.einsum('...ij,...j->...i', K, nu))
        return mu_new, Sm_new @ Sm_new.mT, gauss_loglik(nu, Sinv, Szz)

    def _landmark_init(self, pose, z, R, model):
        """μ = g(x, z); Σ = DD covariance of g(x, z + v), v ~ N(0, R) (N = 2, 5 points)."""
        code = self._kernel_code(model)
        if code is not None:
            lead = np.broadcast_shapes(pose.shape[:-1], z.shape[:-1], R.shape[:-2])
            mu0, Sig0 = _dd().landmark_init_rows(code, int(self.order), float(self.h),
                                                 _rows(lead, pose, 1), _rows(lead, z, 1),
                                                 _rows(lead, R, 2))
            return mu0.reshape(lead + (2,)), Sig0.reshape(lead + (2, 2))
        Zp = sigma_points(z, chol2(R), self.h)                              # (K, 5, 2)
        G = model.g(pose[..., None, :], Zp, normalise=False)
        _, G1, G2 = dd_moments(G, self.h, self.order, model.m_angle)
        return model.g(pose, z, normalise=False), sym(factor_cov(G1, G2))
