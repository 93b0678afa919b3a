"""Loop closure as a per-particle proposal aid: register the current line observations to the
particle's *old* landmarks and move the particle by the registration before the filter step.

Why: on a revisit a particle's accumulated drift (metres, degrees) puts the predicted
observations of the landmarks it mapped long ago far outside the Mahalanobis gates of the normal
association (``filter.gate_reject`` / ``gate_augment``, ALGORITHM §2), so the filter creates
duplicate landmarks and keeps the drift. ``LoopCloser.correct`` runs before ``slam.step`` (hook in
``pipeline.run_slam``): for each particle it predicts the pose (``compose(pose, u)``), takes the
confirmed line landmarks of that particle's map that were last associated long ago and lie within
sensor range plus the search window, and looks for a rigid correction (δx, δy, δθ) of the
predicted pose that makes the observed lines coincide with them:

1. candidate pairs (observation i, old landmark j): line directions within ±``loop_window_deg``
   (lines are undirected; the landmark's (ρ, α) is flipped to (−ρ, α + π) when that faces the
   observation) and the needed normal shift within ±``loop_window_m``;
2. rotation by voting: direction differences binned at ``loop_inlier_deg``, one vote per
   observation and bin; the pairs of the two strongest modes go on;
   hypotheses from two pairs with non-parallel walls (RANSAC-like: all combinations when few, a
   random draw of ``loop_max_hypotheses`` otherwise): δθ is the mean of their direction
   differences, (δx, δy) solves the two ρ equations
   ``cos α_j δx + sin α_j δy = ρ_j − ρ'_i − x cos α_j − y sin α_j`` (the Hessian line model
   ``h`` of ALGORITHM §1 read backwards, linear in the translation once α is fixed);
3. each hypothesis is scored by the number of observations with an inlier pair (direction within
   ``loop_inlier_deg``, ρ residual within ``loop_inlier_m``); the best dozen by that score are
   rescored with the corrected segment required to overlap the landmark's known extent within
   ``loop_extent_gap_m`` — so a collinear wall of another room does not count;
4. the best hypothesis is refined by least squares over its inliers and accepted only with at
   least ``loop_min_inliers`` observations (and ``loop_min_inlier_fraction`` of those with any
   candidate pair) whose walls span two directions, a margin of
   ``loop_margin`` inliers over the best *different* hypothesis (ambiguous registrations, e.g. a
   corridor seen only along its walls, are rejected) and over the uncorrected pose.

Cost and safety around that registration (``LoopCloser.correct``):

- particles that descend from one ancestor hold its old landmarks bit for bit, so the particles
  worth trying are grouped by the exact set (slots, means, extents) of old landmarks in reach and
  one registration is run per group; its registered pose is given to every member (the ρ
  equations and the direction mean fix it absolutely, whatever the member's predicted pose).
  On Intel that is ~2,000 registrations instead of ~45,000 (loop-closure CPU ≈ 11 s, was ≈ 100+);
- drift bound: an accepted correction must be no larger than the odometry can have drifted
  since the matched landmarks were last associated (``loop_drift_m + loop_drift_per_m ·
  travel``, likewise in rotation, plus ``loop_drift_deg_per_rad`` per radian turned: a heading
  error gathers while turning on the spot, which travels no distance); look-alike places far
  from the particle are refused;
- confirmation: a correction is applied only when a second registration within
  ``loop_confirm_updates`` updates gives the same world-frame correction
  (``loop_confirmations``; a revisit repeats scan after scan, a look-alike match rarely does);
- the closer draws from its own random stream (``pipeline.run_slam``), so a run in which it
  corrects nothing equals the run without it;
- compiled kernels (``frontend.loop_kernels``: 'numba', default; 'numpy' runs the reference
  code kept here): the candidate pairs, hypotheses and their scores, the extent check, the
  reach test and the pre-test are loops in ``loop_closure_kernels`` with the same results bit
  for bit (tests/frontend/test_loop_closure_kernels.py; Intel: benchmarks/profile/SECTION.md).

- retirement (``loop_retire_duplicates``, optional): after a correction, the landmarks the
  particle mapped during its drifted stretch (last associated after the anchor) that, moved by
  the correction, repeat one of its old landmarks are freed (``_retire_duplicates``), so the
  revisit goes on with one copy of each wall.

Measured on the repeated Intel log (benchmarks/filters/SECTION.md, session 7): at the copy
boundary the closer does fire (41 s into lap 2: a 4.5 m / 4.6° correction, confirmed; the best
particle is then within 0.04 m of its lap-1 pose), so the map's growth per lap is not a missing
closure at the start; it comes from walls re-mapped beside their old copy while aligned to
0.1–1 m, and from heading jumps of 14–20° while the robot turns on the spot in lap 2, which the
per-metre drift bound refused to correct (215 refusals in lap 2, none in lap 1).

``smooth_path`` (optional, ``frontend.loop_smoothing``, off: on Intel it made the relations
error worse in 2 of 3 runs) spreads each accepted correction of the best particle back along its
path for the reported trajectory.

The correction is a world-frame rigid motion T applied on the left of the particle's pose (and of
``base_poses`` when the sigma-point filters defer their prediction, ``state.pending``), so the
deferred composition stays consistent; the pose square-root factor / covariance is rotated by δθ.
Measured on Intel: benchmarks/intel/SECTION.md. Only the particles whose registration succeeds move; their weights then come from the filter's
normal observation likelihood in the step that follows (the correction is part of the proposal).

Bookkeeping of "last associated" per (particle, slot) is kept here: the filter increments
``LandmarkSet.seen`` of the slots it associates and copies whole particles on resampling
(``LandmarkSet.take``), so at each call every particle's parent before the previous step is found
as the old particle whose ``seen`` counts differ least (true parents differ by at most one per
associated or new slot), and slots whose count rose are stamped with the previous update's time.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline import geometry
from stsoslam_offline.types import FilterState, LandmarkKind, LandmarkObservations

F64 = NDArray[np.float64]
_HALF_PI = 0.5 * np.pi


_TWO_PI = 2.0 * np.pi


def _wrap_half(a: F64) -> F64:
    """Wrap line-direction differences to [-pi/2, pi/2) (lines are undirected).

    Bit for bit ``(a + pi/2) % pi - pi/2`` (numpy's floored float modulo, which costs ~30-150 ns
    an element: the loop closer's hottest line on Intel), computed without the modulo where
    ``x = a + pi/2`` allows: in [0, pi) ``x % pi`` is x; in [pi, 2 pi) it is ``x - pi`` (exact,
    Sterbenz); in [-pi, 0) ``x + pi`` (numpy's fmod then one rounded add); in [-2 pi, -pi)
    ``(x + pi) + pi`` (exact fmod, then the rounded add). Elsewhere (or NaN), and for arrays of
    fewer than 512 elements, the modulo itself.
    """
    x = np.asarray(a, dtype=float) + _HALF_PI
    if x.size < 512:                          # small: the two reductions cost more than they save
        return x % np.pi - _HALF_PI
    lo, hi = x.min(), x.max()
    if lo >= 0.0 and hi < np.pi:              # the usual case: small differences
        return x - _HALF_PI
    if not (lo >= -_TWO_PI and hi < _TWO_PI):  # large, infinite or NaN values
        return x % np.pi - _HALF_PI
    r = np.where(x < 0.0, x + np.pi, x)
    r = np.where(x < -np.pi, r + np.pi, r)
    r = np.where(x >= np.pi, x - np.pi, r)
    return r - _HALF_PI


@dataclasses.dataclass(frozen=True)
class Registration:
    """Result of registering one particle's observed lines to its old landmarks.

    ``correction`` is (δx [m], δy [m], δθ [rad]) to add to the predicted pose (world frame,
    rotation about the robot's position); ``inliers`` the number of observations matched at it,
    ``runner_up`` the inliers of the best clearly different hypothesis, ``identity`` the inliers
    without correction.
    """
    accepted: bool
    correction: F64
    inliers: int
    runner_up: int
    identity: int
    reason: str
    matched: NDArray[np.intp] | None = None     # indices (into lm_means) of the inlier landmarks


def register_lines(pose: F64, z: F64, endpoints: F64, lm_means: F64, lm_extents: F64, *,
                   window_m: float, window_rad: float, inlier_m: float, inlier_rad: float,
                   extent_gap_m: float, min_inliers: int, margin: int, min_spread: float,
                   max_hypotheses: int, min_correction_m: float, min_correction_rad: float,
                   rng: np.random.Generator, num_rotation_modes: int = 2,
                   full_checks: int = 12, min_inlier_fraction: float = 0.0,
                   use_kernels: bool = True) -> Registration:
    """Register observed lines (robot frame) to map lines (world frame) around a predicted pose.

    Args:
        pose: (3,) predicted robot pose [m, m, rad].
        z: (M, 2) observed lines (ρ' [m] ≥ 0, α' [rad]) in the robot frame.
        endpoints: (M, 2, 2) observed segment ends in the robot frame [m].
        lm_means: (K, 2) map lines (ρ [m], α [rad]) in the world frame (ρ of either sign).
        lm_extents: (K, 2) [t_min, t_max] along (−sin α, cos α) [m] (NaN: unknown, passes).
        window_m, window_rad: search window of the correction (translation along each wall
            normal, rotation).
        inlier_m, inlier_rad: inlier tolerances of the ρ residual and the direction.
        extent_gap_m: allowed gap between a corrected observed segment and the landmark extent.
        min_inliers: observations that must match at the accepted correction.
        margin: inliers the best hypothesis needs over the runner-up and over no correction.
        min_spread: least eigenvalue of Σ n nᵀ over the inlier wall normals (0.25: two walls at
            30°; 1: two perpendicular walls) — both translation directions must be fixed.
        max_hypotheses: cap on two-pair hypotheses (a random subset above it).
        num_rotation_modes: rotations (modes of the direction-difference vote) whose pairs make
            hypotheses; two, so that a second plausible rotation competes for the runner-up.
        full_checks: hypotheses (best by residuals alone) given the extent check.
        min_inlier_fraction: inliers needed as a fraction of the observations that have any
            candidate pair (lines of unmapped space do not count).
        min_correction_m, min_correction_rad: smaller corrections are not applied (the normal
            association handles them).
        rng: for the hypothesis subset.
        use_kernels: the candidate pairs and the hypothesis scores by the compiled kernels of
            ``loop_closure_kernels`` (bit for bit the numpy code's results, ~4x cheaper on
            Intel); False: the numpy reference.
    Returns:
        The Registration (``accepted`` False with a ``reason`` when rejected).
    """
    none = np.zeros(3)
    M, K = z.shape[0], lm_means.shape[0]
    if M < 2 or K < 2:
        return Registration(False, none, 0, 0, 0, 'too few lines')
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    a_obs = geometry.wrap_angle(th + z[:, 1])                                   # (M,) world normal
    kern = None
    if use_kernels:
        from stsoslam_offline.frontend import loop_closure_kernels as kern
        lm_a = np.ascontiguousarray(lm_means[:, 1], dtype=float)
        lm_c, lm_s = np.cos(lm_a), np.sin(lm_a)                                 # (K,)
        lm_f = lm_a - np.pi
        ii, jj, pa, pca, psa, pb = kern.candidate_pairs_kernel(
            x, y, np.ascontiguousarray(a_obs), np.ascontiguousarray(z[:, 0], dtype=float),
            np.ascontiguousarray(lm_means[:, 0], dtype=float), lm_a, lm_c, lm_s,
            np.cos(lm_f), np.sin(lm_f), float(window_m), float(window_rad))
    else:
        # pair every observation with every landmark; flip the landmark to face the observation
        d_raw = geometry.wrap_angle(lm_means[None, :, 1] - a_obs[:, None])      # (M, K)
        flip = np.abs(d_raw) > _HALF_PI
        a_lm = np.where(flip, lm_means[None, :, 1] - np.pi, lm_means[None, :, 1])   # (M, K)
        r_lm = np.where(flip, -lm_means[None, :, 0], lm_means[None, :, 0])
        d_a = _wrap_half(d_raw)                                                 # (M, K)
        ca, sa = np.cos(a_lm), np.sin(a_lm)
        b = r_lm - z[:, None, 0] - x * ca - y * sa                              # (M, K) needed shift
        ok = (np.abs(d_a) <= window_rad) & (np.abs(b) <= window_m)
        ii, jj = np.nonzero(ok)
        pa, pca, psa, pb = d_a[ii, jj], ca[ii, jj], sa[ii, jj], b[ii, jj]
    C = ii.size
    if C < 2:
        return Registration(False, none, 0, 0, 0, 'no candidate pairs')
    # ii is sorted (np.nonzero is row-major): the pairs of observation m are one run
    starts = np.flatnonzero(np.r_[True, ii[1:] != ii[:-1]])
    # rotation first: vote over the direction differences in bins of inlier_rad, one vote per
    # observation and bin, summed over three neighbouring bins (a mode may straddle a bin edge)
    nb = max(int(math.ceil(2.0 * window_rad / inlier_rad)), 1) + 2
    bins = np.clip(((pa + window_rad) / inlier_rad).astype(np.intp) + 1, 1, nb - 2)
    first = np.unique(bins * M + ii) // M                          # distinct (bin, observation)
    votes = np.bincount(first, minlength=nb).astype(float)
    smooth = votes + np.r_[0.0, votes[:-1]] + np.r_[votes[1:], 0.0]
    in_mode = np.zeros(C, bool)
    for _ in range(num_rotation_modes):
        k = int(np.argmax(smooth))
        if smooth[k] <= 0:
            break
        in_mode |= np.abs(bins - k) <= 1
        smooth[max(k - 2, 0):k + 3] = 0.0                          # next mode elsewhere
    # hypotheses from two pairs of one mode: distinct observations and landmarks, non-parallel
    # walls, direction differences that agree; all combinations when few, else a random draw
    cm = np.flatnonzero(in_mode)
    all_pairs = cm.size * (cm.size - 1) // 2 <= max_hypotheses
    if all_pairs:
        u1 = u2 = None
    else:
        u1 = rng.integers(0, cm.size, size=4 * max_hypotheses)
        u2 = rng.integers(0, cm.size, size=4 * max_hypotheses)
    if kern is not None:
        e = np.zeros(0, np.int64)
        n_good, hyp = kern.hypotheses_kernel(
            cm, all_pairs, e if all_pairs else u1, e if all_pairs else u2, ii, jj, pa, pca,
            psa, pb, math.sqrt(min_spread), 2.0 * inlier_rad, int(max_hypotheses),
            float(window_m))
        if n_good == 0:
            return Registration(False, none, 0, 0, 0, 'no non-parallel pair of pairs')
        if hyp.shape[0] == 1:
            return Registration(False, none, 0, 0, 0, 'hypotheses outside the window')
    else:
        hyp = _hypotheses(cm, u1, u2, (ii, jj, pa, pca, psa, pb), min_spread, inlier_rad,
                          max_hypotheses, window_m)
        if isinstance(hyp, str):
            return Registration(False, none, 0, 0, 0, hyp)
    pair = (ii, jj, pa, pca, psa, pb)
    if kern is not None:
        ext = _ExtentInputs(endpoints, lm_c, lm_s, lm_extents)
        # cheap score (residuals only) for all; the extent check only for the best few
        cheap = kern.residual_counts_kernel(np.ascontiguousarray(hyp), starts.astype(np.int64),
                                            pa, pca, psa, pb, float(inlier_m), float(inlier_rad))
    else:
        ext = None
        cheap = _obs_counts(_residual_ok(hyp, pair, inlier_m, inlier_rad), starts)  # (H,)
    cheap[0] = cheap.max() + 1                                                  # keep identity
    top = np.argsort(-cheap, kind='stable')[:max(int(full_checks), 2) + 1]
    hyp = hyp[top]
    inl = _inliers(hyp, pair, pose, endpoints, lm_means, lm_extents, inlier_m, inlier_rad,
                   extent_gap_m, ext)                                           # (K, C)
    counts = _obs_counts(inl, starts)                                           # (K,)
    identity = int(counts[0])
    best = int(np.argmax(counts[1:])) + 1
    h = _refine(hyp[best], inl[best], pair)
    inl_h = _inliers(h[None], pair, pose, endpoints, lm_means, lm_extents, inlier_m, inlier_rad,
                     extent_gap_m, ext)[0]
    n_best = int(_obs_counts(inl_h[None], starts)[0])
    if n_best < int(counts[best]):            # refinement made it worse: keep the raw hypothesis
        h, inl_h, n_best = hyp[best], inl[best], int(counts[best])
    # runner-up: best hypothesis clearly different from the winner (not the same solution again)
    diff = ((np.hypot(hyp[:, 0] - h[0], hyp[:, 1] - h[1]) > 2.0 * inlier_m + 0.1)
            | (np.abs(_wrap_half(hyp[:, 2] - h[2])) > 2.0 * inlier_rad))
    diff[0] = False
    runner = int(counts[diff].max()) if diff.any() else 0
    if n_best < min_inliers or n_best < min_inlier_fraction * starts.size:
        return Registration(False, h, n_best, runner, identity, 'too few inliers')
    # the inlier walls must fix both translation directions
    sel = _first_inlier_per_obs(inl_h, ii)
    n = np.stack((pca[sel], psa[sel]), axis=-1)
    lam_min = float(np.linalg.eigvalsh(n.T @ n)[0]) if sel.size else 0.0
    if lam_min < min_spread:
        return Registration(False, h, n_best, runner, identity, 'inliers along one direction only')
    if n_best < runner + margin:
        return Registration(False, h, n_best, runner, identity, 'ambiguous')
    if n_best < identity + margin:
        return Registration(False, h, n_best, runner, identity, 'no better than no correction')
    if math.hypot(h[0], h[1]) < min_correction_m and abs(h[2]) < min_correction_rad:
        return Registration(False, h, n_best, runner, identity, 'correction too small')
    return Registration(True, h, n_best, runner, identity, 'accepted', np.unique(jj[sel]))


def _hypotheses(cm: NDArray[np.intp], u1: NDArray[np.intp] | None, u2: NDArray[np.intp] | None,
                pair: tuple, min_spread: float, inlier_rad: float, max_hypotheses: int,
                window_m: float) -> F64 | str:
    """(1 + H, 3) two-pair hypotheses, the identity first (``register_lines`` step 2), or the
    rejection's reason. ``u1``, ``u2`` None: all combinations of the pairs ``cm``."""
    ii, jj, pa, pca, psa, pb = pair
    if u1 is None:
        u1, u2 = np.triu_indices(cm.size, k=1)
    c1, c2 = cm[u1], cm[u2]
    det = pca[c1] * psa[c2] - psa[c1] * pca[c2]                                 # sin of the angle
    good = ((ii[c1] != ii[c2]) & (jj[c1] != jj[c2]) & (np.abs(det) >= math.sqrt(min_spread))
            & (np.abs(_wrap_half(pa[c1] - pa[c2])) <= 2.0 * inlier_rad))
    c1, c2, det = c1[good][:max_hypotheses], c2[good][:max_hypotheses], det[good][:max_hypotheses]
    if c1.size == 0:
        return 'no non-parallel pair of pairs'
    dth = pa[c1] + 0.5 * _wrap_half(pa[c2] - pa[c1])
    dx = (pb[c1] * psa[c2] - psa[c1] * pb[c2]) / det                            # Cramer's rule
    dy = (pca[c1] * pb[c2] - pb[c1] * pca[c2]) / det
    hyp = np.stack((dx, dy, dth), axis=-1)                                      # (H, 3)
    hyp = hyp[(np.hypot(dx, dy) <= window_m)]
    if hyp.shape[0] == 0:
        return 'hypotheses outside the window'
    return np.vstack((np.zeros((1, 3)), hyp))                                   # row 0: identity


def _residual_ok(hyp: F64, pair: tuple, inlier_m: float, inlier_rad: float) -> NDArray[np.bool_]:
    """(H, C) pairs whose direction and ρ residuals are within tolerance under each hypothesis."""
    ii, jj, pa, pca, psa, pb = pair
    e_a = _wrap_half(pa[None, :] - hyp[:, 2:3])                                 # (H, C)
    e_r = pb[None, :] - (pca[None, :] * hyp[:, 0:1] + psa[None, :] * hyp[:, 1:2])
    return (np.abs(e_a) <= inlier_rad) & (np.abs(e_r) <= inlier_m)


class _ExtentInputs:
    """The extent check's per-call inputs for ``inliers_kernel``, made contiguous once."""

    def __init__(self, endpoints: F64, lm_c: F64, lm_s: F64, lm_extents: F64) -> None:
        self.ends = np.ascontiguousarray(endpoints, dtype=float)
        self.m_c, self.m_s = lm_c, lm_s
        self.tmin = np.ascontiguousarray(lm_extents[:, 0], dtype=float)
        self.tmax = np.ascontiguousarray(lm_extents[:, 1], dtype=float)


def _inliers(hyp: F64, pair: tuple, pose: F64, endpoints: F64, lm_means: F64, lm_extents: F64,
             inlier_m: float, inlier_rad: float, extent_gap_m: float,
             ext: _ExtentInputs | None = None) -> NDArray[np.bool_]:
    """(H, C) inlier flags of the candidate pairs under each correction hypothesis (H, 3);
    with ``ext`` by ``loop_closure_kernels.inliers_kernel`` (the same flags)."""
    ii, jj = pair[0], pair[1]
    if ext is not None:
        from stsoslam_offline.frontend.loop_closure_kernels import inliers_kernel
        cp = _corrected_poses(pose, hyp)                                        # (H, 3)
        return inliers_kernel(np.ascontiguousarray(hyp, dtype=float), cp[:, 0].copy(),
                              cp[:, 1].copy(), np.cos(cp[:, 2]), np.sin(cp[:, 2]), *pair,
                              ext.ends, ext.m_c, ext.m_s, ext.tmin, ext.tmax, float(inlier_m),
                              float(inlier_rad), float(extent_gap_m))
    ok = _residual_ok(hyp, pair, inlier_m, inlier_rad)
    # extent: observed segment ends at the corrected pose, projected on the stored landmark line
    cp = _corrected_poses(pose, hyp)                                            # (H, 3)
    H = hyp.shape[0]
    pts = np.broadcast_to(endpoints[ii].reshape(1, -1, 2), (H, 2 * ii.size, 2))
    ends = geometry.transform_points(cp, pts).reshape(H, ii.size, 2, 2)         # (H, C, 2, 2)
    m = lm_means[jj]                                                            # (C, 2)
    t = -ends[..., 0] * np.sin(m[None, :, None, 1]) + ends[..., 1] * np.cos(m[None, :, None, 1])
    lo, hi = t.min(axis=-1), t.max(axis=-1)                                     # (H, C)
    tmin, tmax = lm_extents[jj, 0][None], lm_extents[jj, 1][None]
    with np.errstate(invalid='ignore'):
        ext = (hi >= tmin - extent_gap_m) & (lo <= tmax + extent_gap_m)
    ext |= np.isnan(lo) | np.isnan(tmin) | np.isnan(tmax)
    return ok & ext


def _obs_counts(inl: NDArray[np.bool_], starts: NDArray[np.intp]) -> NDArray[np.int64]:
    """(H,) number of distinct observations with at least one inlier pair.

    ``starts``: first pair index of each observation's run (pairs sorted by observation).
    """
    return np.logical_or.reduceat(inl, starts, axis=1).sum(axis=1)


def _first_inlier_per_obs(inl: NDArray[np.bool_], ii: NDArray[np.intp]) -> NDArray[np.intp]:
    """Indices of one inlier pair per matched observation (the first)."""
    idx = np.flatnonzero(inl)
    _, first = np.unique(ii[idx], return_index=True)
    return idx[first]


def _refine(h: F64, inl: NDArray[np.bool_], pair: tuple) -> F64:
    """Least-squares correction over one inlier pair per observation (δθ: mean, then δx, δy)."""
    ii, jj, pa, pca, psa, pb = pair
    sel = _first_inlier_per_obs(inl, ii)
    if sel.size < 2:
        return h
    dth = h[2] + float(np.mean(_wrap_half(pa[sel] - h[2])))
    A = np.stack((pca[sel], psa[sel]), axis=-1)
    sol, *_ = np.linalg.lstsq(A, pb[sel], rcond=None)
    return np.array([sol[0], sol[1], dth])


def _corrected_poses(pose: F64, hyp: F64) -> F64:
    """(H, 3) predicted pose moved by each correction (δx, δy, δθ)."""
    out = np.empty((hyp.shape[0], 3))
    out[:, 0] = pose[0] + hyp[:, 0]
    out[:, 1] = pose[1] + hyp[:, 1]
    out[:, 2] = geometry.wrap_angle(pose[2] + hyp[:, 2])
    return out


@dataclasses.dataclass(frozen=True)
class LoopEvent:
    """One accepted correction of one particle, as the path smoother needs it.

    ``update`` is the index of the filter update the correction was applied before (the pose of
    update ``update - 1`` moved fully); ``particle`` the particle's index *before* that step;
    the correction rotates by ``correction[2]`` about ``center`` (the predicted position, world
    frame [m]) and then translates by ``correction[:2]`` [m]; ``anchor_stamp`` is when the matched
    landmarks were last associated by this particle's line (the path is taken as right there).
    """
    update: int
    particle: int
    center: F64
    correction: F64
    anchor_stamp: float
    travelled_m: float = math.nan       # odometry path length since the anchor [m]


class LoopCloser:
    """Per-particle loop closure before each filter step (see the module docstring).

    Args:
        cfg: the front-end section (``FrontendConfig``: ``loop_*`` fields, ``max_range_m``).
    """

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        # compiled kernels (frontend.loop_kernels; 'numpy': the reference code, same results)
        self._kernels = str(getattr(getattr(cfg, 'loop_kernels', 'numba'), 'value',
                                    getattr(cfg, 'loop_kernels', 'numba'))) == 'numba'
        self._seen: NDArray[np.int32] | None = None      # (P, L) seen counts after the last call
        self._last: F64 | None = None                    # (P, L) stamp last associated [s]
        self._stamp: float | None = None                 # stamp of the previous call
        self._calls = 0
        self._told = False                               # after_step() reported the last step
        self._step_parents: NDArray[np.intp] | None = None
        self.corrections = 0                             # particle corrections applied
        self.checks = 0                                  # registrations run (one per cluster)
        self.clusters = 0                                # distinct old-landmark sets tried
        self.log: list[tuple[float, int, F64, int, int]] = []   # (stamp, particle, corr, inl, runner)
        self.events: list[LoopEvent] = []                # accepted corrections, for the smoother
        self.unconfirmed = 0                             # accepted registrations waiting to repeat
        self._pending: list[tuple[int, F64]] = []        # (call, world correction T) not yet applied
        self.rejected_drift = 0                          # accepted registrations beyond the drift bound
        self.retired = 0                                 # drifted-stretch landmarks freed (repeats of old ones)
        self._travel = 0.0                               # odometry path length so far [m]
        self._trav_stamps: list[float] = []              # stamp of every call ...
        self._trav: list[float] = []                     # ... and the path length up to it [m]
        self._turn = 0.0                                 # odometry rotation so far, |Δθ| summed [rad]
        self._turns: list[float] = []                    # ... up to every call [rad]
        self._poor = 0                                   # poor ICP matches so far ...
        self._poors: list[int] = []                      # ... up to every call

    # ------------------------------------------------------------------ bookkeeping

    def _update_bookkeeping(self, state: FilterState) -> F64:
        """(P, L) stamp each slot was last associated (NaN: never / slot inactive)."""
        lm = state.landmarks
        P, L = lm.active.shape
        seen = lm.seen.astype(np.int32)
        if self._seen is None or self._seen.shape[0] != P:
            last = np.full((P, L), np.nan)
            last[lm.active] = -np.inf if self._stamp is None else self._stamp
        else:
            old_seen, old_last = self._seen, self._last
            if old_seen.shape[1] < L:                      # the filter grew its capacity
                pad = L - old_seen.shape[1]
                old_seen = np.pad(old_seen, ((0, 0), (0, pad)))
                old_last = np.pad(old_last, ((0, 0), (0, pad)), constant_values=np.nan)
            d_same = seen - old_seen
            if self._step_parents is not None:             # told by the caller (exact)
                parent = self._step_parents
            elif self._told and self._step_parents is None:
                parent = np.arange(P)                      # told: no resampling
            elif ((d_same >= 0) & (d_same <= 1)).all():
                parent = np.arange(P)                      # no resampling (the usual case)
            else:
                parent = self._parents(seen, old_seen)
            last = old_last[parent].copy()
            # a slot freed (pruned, or merged into another: its count stays high) and taken by a
            # new landmark has NaN there: stamp it now, whatever its new count
            rose = (seen > old_seen[parent]) | (np.isnan(last) & lm.active)
            last[rose] = self._stamp
            last[~lm.active] = np.nan
        self._seen = seen
        self._last = last
        self._told, self._step_parents = False, None
        return last

    def after_step(self, parents: NDArray[np.intp] | None) -> None:
        """Tell the closer the resampling of the step that just ran (``StepInfo.parents``).

        Optional: without it the parents are inferred from the ``seen`` counts (costly for many
        particles: a (P, P, slots) comparison after every resampling).
        """
        self._told = True
        self._step_parents = None if parents is None else np.asarray(parents, np.intp)

    @staticmethod
    def _parents(seen: NDArray[np.int32], old_seen: NDArray[np.int32], max_slots: int = 256
                 ) -> NDArray[np.intp]:
        """(P,) the old particle each particle descends from: the one whose counts differ least.

        A true parent differs by rises of at most one per slot (associated or new), never by a
        drop. Only slots whose old counts differ between particles can tell parents apart; at most
        ``max_slots`` of them (evenly spaced) are compared, to bound the (P, P, slots) work.
        """
        varying = np.flatnonzero((old_seen != old_seen[:1]).any(axis=0))
        if varying.size == 0:
            return np.zeros(seen.shape[0], np.intp)        # all old particles alike: any will do
        if varying.size > max_slots:
            varying = varying[np.linspace(0, varying.size - 1, max_slots).astype(np.intp)]
        diff = seen[:, None, varying] - old_seen[None, :, varying]             # (P, P, S)
        cost = (np.abs(diff) + 100 * (diff < 0) + 100 * (diff > 1)).sum(axis=-1)
        return np.argmin(cost, axis=1)

    # ------------------------------------------------------------------ the hook

    def correct(self, slam, state: FilterState, u: F64, obs: LandmarkObservations,
                rng: np.random.Generator, poor_matches: int = 0) -> FilterState:
        """Move particles whose lines register to their old landmarks; others unchanged.

        Args:
            slam: the filter (unused but for its protocol; poses are corrected rigidly so the
                deferred prediction of the sigma-point filters stays valid).
            state: the state before ``slam.step``; poses at the previous update.
            u: (3,) odometry increment to the current scan (robot frame) [m, m, rad].
            obs: this scan's observations (robot frame).
            rng: the run's generator.
            poor_matches: poor ICP matches among the scans ``u`` spans
                (``FrontendItem.poor_matches``), for the drift bound.
        Returns:
            The state with the corrected particles moved (same shapes; a new FilterState).
        """
        cfg = self.cfg
        last = self._update_bookkeeping(state)
        self._calls += 1
        self._stamp = obs.stamp                  # slots associated in the coming step get it
        self._travel += math.hypot(float(u[0]), float(u[1]))
        self._trav_stamps.append(obs.stamp)
        self._trav.append(self._travel)
        self._turn += abs(float(u[2]))
        self._turns.append(self._turn)
        self._poor += int(poor_matches)
        self._poors.append(self._poor)
        lines = np.flatnonzero(obs.kind == int(LandmarkKind.LINE))
        if lines.size < cfg.loop_min_inliers or (self._calls - 1) % cfg.loop_check_every != 0:
            return state
        lm = state.landmarks
        old = (lm.active & (lm.kind == int(LandmarkKind.LINE)) & (lm.seen >= cfg.loop_min_seen)
               & (last <= obs.stamp - cfg.loop_min_age_s))                      # (P, L)
        if not old.any():
            return state
        xbar = geometry.compose(state.poses, np.asarray(u, float)[None, :])      # (P, 3)
        z, ends = obs.z[lines], obs.endpoints[lines]
        if self._kernels:
            # the same masks as below, computed at the old slots only (no (P, slots) copies):
            # near_full (P, L) is old & in reach, so its columns with any True are reach_cols
            from stsoslam_offline.frontend.loop_closure_kernels import in_reach_kernel
            pi, li = np.nonzero(old)
            a_o = lm.means[pi, li, 1]
            cos_o, sin_o = np.cos(a_o), np.sin(a_o)
            means_c = np.ascontiguousarray(lm.means, dtype=float)
            near_full = in_reach_kernel(np.ascontiguousarray(xbar, dtype=float), means_c,
                                        np.ascontiguousarray(lm.extents, dtype=float), pi, li,
                                        cos_o, sin_o,
                                        float(cfg.max_range_m + cfg.loop_window_m))
            reach_cols = np.flatnonzero(near_full.any(axis=0))
            near = near_full[:, reach_cols]
            ca_full = np.zeros(old.shape)
            sa_full = np.zeros(old.shape)
            ca_full[pi, li] = cos_o
            sa_full[pi, li] = sin_o
            tries = np.flatnonzero(self._worth_trying_k(xbar, z, means_c, ca_full, sa_full,
                                                        near_full, reach_cols))
        else:
            cols = np.flatnonzero(old.any(axis=0))      # only slots old in some particle
            near_c = old[:, cols] & self._in_reach(xbar, lm.means[:, cols], lm.extents[:, cols])
            # only the slots in reach of some particle can count (the test masks the rest with
            # ``near``): the (P, M, slots) work follows what is in reach, not the whole map
            in_reach = near_c.any(axis=0)
            reach_cols = cols[in_reach]                 # ascending slot indices
            near = near_c[:, in_reach]                  # (P, R) old and in reach, per particle
            tries = np.flatnonzero(self._worth_trying(xbar, z, lm.means[:, reach_cols], near))
        T = np.zeros((state.num_particles, 3))
        moved = np.zeros(state.num_particles, bool)
        anchors = np.full(state.num_particles, -math.inf)
        window_rad = math.radians(cfg.loop_window_deg)
        min_corr_rad = math.radians(cfg.loop_min_correction_deg)
        # particles descended from one ancestor share its old landmarks bit for bit (the filter
        # leaves landmarks it does not associate untouched): register once per distinct set of
        # old landmarks in reach and give every member the registered pose. Given the same
        # inliers the registered pose does not depend on the predicted one (the ρ equations and
        # the direction mean fix it absolutely), so this is the per-particle result up to
        # members whose window holds different candidate pairs.
        clusters: dict[bytes, list[int]] = {}
        if tries.size:
            # the key of a particle: its slots in reach (all within reach_cols) and their means
            # and extents, bit for bit; built for all tried particles at once (one row each:
            # the flags, then the means and extents with 0.0 where a slot is not in reach)
            nr = near[tries]                                                  # (W, R)
            if self._kernels:
                # the same rows by a gather loop (the keys only group particles: the same
                # bytes, so the same clusters in the same order)
                from stsoslam_offline.frontend.loop_closure_kernels import cluster_rows_kernel
                vals = cluster_rows_kernel(tries.astype(np.int64), reach_cols.astype(np.int64),
                                           near_full, means_c,
                                           np.ascontiguousarray(lm.extents, dtype=float))
                rows = np.concatenate((nr.view(np.uint8),
                                       vals.view(np.uint8).reshape(tries.size, -1)), axis=1)
            else:
                keep = nr[:, :, None]
                rows = np.concatenate((
                    nr.view(np.uint8),
                    np.where(keep, lm.means[np.ix_(tries, reach_cols)], 0.0).view(np.uint8)
                    .reshape(tries.size, -1),
                    np.where(keep, lm.extents[np.ix_(tries, reach_cols)], 0.0).view(np.uint8)
                    .reshape(tries.size, -1)), axis=1)
            for i, p in enumerate(tries.tolist()):
                clusters.setdefault(rows[i].tobytes(), []).append(p)
        self.clusters += len(clusters)
        for members in clusters.values():
            p = members[0]
            sl = reach_cols[np.flatnonzero(near[p])]
            self.checks += 1
            reg = register_lines(
                xbar[p], z, ends, lm.means[p, sl], lm.extents[p, sl],
                window_m=cfg.loop_window_m, window_rad=window_rad,
                inlier_m=cfg.loop_inlier_m, inlier_rad=math.radians(cfg.loop_inlier_deg),
                extent_gap_m=cfg.loop_extent_gap_m, min_inliers=cfg.loop_min_inliers,
                margin=cfg.loop_margin, min_spread=cfg.loop_min_spread,
                max_hypotheses=cfg.loop_max_hypotheses, min_correction_m=cfg.loop_min_correction_m,
                min_correction_rad=min_corr_rad, rng=rng,
                min_inlier_fraction=cfg.loop_min_inlier_fraction, use_kernels=self._kernels)
            if not reg.accepted:
                continue
            target = _corrected_poses(xbar[p], reg.correction[None])[0]
            if cfg.loop_confirmations > 1 and not self._confirmed(xbar[p], target):
                continue
            k = cfg.loop_apply_per_cluster
            if 0 < k < len(members):
                # move only a few members: the unmoved ones keep the uncorrected hypothesis, and
                # the observation likelihood of the coming step weighs the two (all moving at
                # once would leave no particle to fall back on after a false match)
                members = sorted(int(m) for m in rng.choice(members, size=k, replace=False))
            for q in members:
                c = np.array([target[0] - xbar[q, 0], target[1] - xbar[q, 1],
                              geometry.wrap_angle(target[2] - xbar[q, 2])])
                if math.hypot(c[0], c[1]) > cfg.loop_window_m or abs(c[2]) > window_rad:
                    continue
                if math.hypot(c[0], c[1]) < cfg.loop_min_correction_m and abs(c[2]) < min_corr_rad:
                    continue
                anchor = float(np.max(last[q, sl[reg.matched]])) if reg.matched is not None \
                    and reg.matched.size else -math.inf
                travelled = self._travelled_since(anchor)
                if not self._drift_plausible(c, travelled, self._turned_since(anchor),
                                             self._poor_since(anchor)):
                    self.rejected_drift += 1
                    continue
                T[q] = geometry.compose(target, geometry.inverse(xbar[q]))   # T ⊕ xbar = target
                moved[q] = True
                anchors[q] = anchor
                self.log.append((obs.stamp, q, c, reg.inliers, reg.runner_up))
                self.events.append(LoopEvent(self._calls - 1, q, xbar[q, :2].copy(), c, anchor,
                                             travelled))
        if not moved.any():
            return state
        self.corrections += int(moved.sum())
        out = apply_world_correction(state, T, moved)
        if cfg.loop_retire_duplicates:
            out = self._retire_duplicates(out, xbar, T, moved, anchors, last)
        return out

    def _retire_duplicates(self, state: FilterState, xbar: F64, T: F64,
                           moved: NDArray[np.bool_], anchors: F64, last: F64) -> FilterState:
        """Free the landmarks a corrected particle mapped during its drifted stretch that, moved
        by the correction, repeat one of its old landmarks (``frontend.loop_retire_duplicates``).

        After an accepted correction T (world frame, on the left) of particle q, anchored at the
        stamp its matched landmarks were last associated, q's landmarks last associated *after*
        the anchor were mapped from the drifted poses. Those within sensor range plus the window
        of the predicted pose are moved by T (lines: α' = α + δθ, ρ' = ρ + n'·t; points: T p)
        and tested against q's landmarks last associated at or before the anchor with
        ``landmarks.duplicate_of_confirmed`` (the thresholds of ``filter.landmark_merge_*``
        given to the closer: ``dup_offset_m``, ``dup_angle_deg``, ``dup_gap_m``,
        ``dup_min_seen``); repeats are freed, so the revisit goes on with the old map alone
        (no second copy for the association to choose from). The others stay as they are.
        """
        from stsoslam_offline.filters.landmarks import (duplicate_of_confirmed, line_segments,
                                                        mutable_copy)
        cfg = self.cfg
        lm = state.landmarks
        line = int(LandmarkKind.LINE)
        reach = cfg.max_range_m + cfg.loop_window_m
        q_idx = np.flatnonzero(moved)
        with np.errstate(invalid='ignore'):
            recent = lm.active[q_idx] & (last[q_idx] > anchors[q_idx, None])          # (Q, L)
            old = lm.active[q_idx] & (last[q_idx] <= anchors[q_idx, None])
        qq, ll = np.nonzero(recent)
        if qq.size == 0 or not old.any():
            return state
        pp = q_idx[qq]
        kinds = lm.kind[pp, ll]
        m = lm.means[pp, ll]                                                           # (n, 2)
        Tn = T[pp]
        is_line = kinds == line
        ends = np.full((pp.size, 2, 2), np.nan)
        if is_line.any():
            ends[is_line] = line_segments(m[is_line], lm.extents[pp[is_line], ll[is_line]])
        world = np.empty_like(m)
        a2 = geometry.wrap_angle(m[:, 1] + Tn[:, 2])
        world[is_line, 0] = m[is_line, 0] + (Tn[is_line, 0] * np.cos(a2[is_line])
                                             + Tn[is_line, 1] * np.sin(a2[is_line]))
        world[is_line, 1] = a2[is_line]
        if (~is_line).any():
            world[~is_line] = geometry.transform_points(Tn[~is_line], m[~is_line][:, None, :])[:, 0]
        ends = geometry.transform_points(Tn, ends)
        # only what the robot sees now: the stretch's far past is left alone
        mid = world.copy()
        mid[is_line] = ends[is_line].mean(axis=1)
        sel = np.hypot(mid[:, 0] - xbar[pp, 0], mid[:, 1] - xbar[pp, 1]) <= reach
        if not sel.any():
            return state
        pp, ll, kinds, world, ends = pp[sel], ll[sel], kinds[sel], world[sel], ends[sel]
        cand = np.zeros(lm.active.shape, bool)
        cand[q_idx] = old
        dup = duplicate_of_confirmed(
            lm, pp, kinds, world, ends, max_offset_m=cfg.loop_dup_offset_m,
            max_angle_rad=math.radians(cfg.loop_dup_deg), max_gap_m=cfg.loop_dup_gap_m,
            min_seen=cfg.loop_dup_min_seen, candidates=cand, use_kernel=self._kernels)
        if not dup.any():
            return state
        new = mutable_copy(lm)
        new.active[pp[dup], ll[dup]] = False
        self.retired += int(dup.sum())
        return dataclasses.replace(state, landmarks=new)

    def _confirmed(self, pred: F64, target: F64) -> bool:
        """Whether an accepted registration repeats an earlier one (``loop_confirmations``).

        A revisit is seen from several consecutive scans and gives the same world-frame
        correction T each time (the particle's drift hardly changes in a few updates); a match
        to a look-alike place tends not to repeat. T is kept for ``loop_confirm_updates``
        updates; a registration is applied once ``loop_confirmations`` of them agree (the
        corrected poses within ``3 loop_inlier_m`` and ``loop_inlier_deg``). Unconfirmed ones
        are remembered and not applied.
        """
        cfg = self.cfg
        now = self._calls - 1
        T = geometry.compose(target, geometry.inverse(pred))
        self._pending = [(c, t) for c, t in self._pending if now - c <= cfg.loop_confirm_updates]
        agree = 0
        for _, t_old in self._pending:
            moved = geometry.compose(t_old, pred)
            if (math.hypot(moved[0] - target[0], moved[1] - target[1]) <= 3 * cfg.loop_inlier_m
                    and abs(geometry.wrap_angle(moved[2] - target[2]))
                    <= math.radians(cfg.loop_inlier_deg)):
                agree += 1
        if agree + 1 >= cfg.loop_confirmations:
            self._pending = []
            return True
        self._pending.append((now, T))
        self.unconfirmed += 1
        return False

    def _since(self, sums: list, total, stamp: float):
        """How much of a running sum (``sums``: its value at every call; ``total``: now) gathered
        from the update at ``stamp`` to the current one (−inf: all of it)."""
        i = int(np.searchsorted(np.asarray(self._trav_stamps), stamp, side='left'))
        base = sums[i] if i < len(sums) else total
        return total - (base if math.isfinite(stamp) else 0)

    def _travelled_since(self, stamp: float) -> float:
        """Odometry path length [m] from the update at ``stamp`` to the current one."""
        return self._since(self._trav, self._travel, stamp)

    def _turned_since(self, stamp: float) -> float:
        """Odometry rotation [rad] (|Δθ| summed) from the update at ``stamp`` to the current one."""
        return self._since(self._turns, self._turn, stamp)

    def _poor_since(self, stamp: float) -> int:
        """Poor ICP matches from the update at ``stamp`` to the current one."""
        return self._since(self._poors, self._poor, stamp)

    def _drift_plausible(self, c: F64, travelled_m: float, turned_rad: float = 0.0,
                         poor_matches: int = 0) -> bool:
        """Whether a correction (δx, δy, δθ) is drift the odometry can have gathered.

        Bound: ``loop_drift_m + (loop_drift_per_m + δ_poor) · travelled`` in translation and
        ``loop_drift_deg + loop_drift_deg_per_m · travelled + loop_drift_deg_per_rad · turned
        + δ_poor`` in rotation, δ_poor = ``loop_drift_deg_per_poor_match · poor_matches``
        (in radians where it multiplies the path: the offset such a heading error makes over
        the path, an upper bound as the error happened somewhere along it), ``travelled`` being the
        odometry path length, ``turned`` [rad] the odometry rotation (|Δθ| summed) and
        ``poor_matches`` the poor ICP matches (``IcpOdometry.last_poor``) since the matched
        landmarks were last associated. A jump larger than that is a look-alike place, not the
        drift of this particle; but a poor match while the robot turns on the spot in a stamp
        burst can jump the odometry's heading by 10–20° without travelling (benchmarks/filters/
        SECTION.md, session 8). ``loop_drift_per_m`` ≤ 0 switches the check off.
        """
        cfg = self.cfg
        if cfg.loop_drift_per_m <= 0:
            return True
        # a heading error δ gathered at a poor match moves the pose by ≈ δ · (path since)
        poor_rad = math.radians(cfg.loop_drift_deg_per_poor_match * poor_matches)
        max_m = cfg.loop_drift_m + (cfg.loop_drift_per_m + poor_rad) * travelled_m
        max_rad = math.radians(cfg.loop_drift_deg + cfg.loop_drift_deg_per_m * travelled_m
                               + cfg.loop_drift_deg_per_rad * turned_rad) + poor_rad
        return math.hypot(c[0], c[1]) <= max_m and abs(c[2]) <= max_rad

    def _worth_trying(self, xbar: F64, z: F64, means: F64, near: NDArray[np.bool_],
                      trig: tuple[F64, F64] | None = None) -> NDArray[np.bool_]:
        """(P,) particles where a registration could be accepted (a cheap test for all at once).

        An accepted correction needs ``loop_min_inliers`` observations with a candidate pair in
        the window and ``loop_margin`` more than match without correction; the count without
        correction here skips the extent check (it can only be higher than the full count), so a
        particle is skipped a little more often than strictly needed. ``trig``: (P, L) cos and
        sin of ``means[..., 1]`` if already computed (kernels only).
        """
        cfg = self.cfg
        if self._kernels:
            m = np.ascontiguousarray(means, dtype=float)
            ca, sa = (np.cos(m[..., 1]), np.sin(m[..., 1])) if trig is None else trig
            return self._worth_trying_k(xbar, z, m, ca, sa, near,
                                        np.arange(m.shape[1], dtype=np.int64))
        a_obs = xbar[:, None, 2] + z[None, :, 1]                                 # (P, M)
        d_a = _wrap_half(means[:, None, :, 1] - a_obs[:, :, None])               # (P, M, L)
        ca, sa = np.cos(means[:, None, :, 1]), np.sin(means[:, None, :, 1])
        rho_pred = means[:, None, :, 0] - xbar[:, None, None, 0] * ca - xbar[:, None, None, 1] * sa
        # |ρ| comparison: the landmark's ρ sign depends on its branch, the observed ρ' ≥ 0
        b = np.abs(rho_pred) - z[None, :, None, 0]
        nearb = near[:, None, :]
        np.abs(d_a, out=d_a)
        np.abs(b, out=b)
        cand = (nearb & (d_a <= math.radians(cfg.loop_window_deg))
                & (b <= cfg.loop_window_m)).any(axis=-1).sum(axis=-1)  # (P,)
        ident = (nearb & (d_a <= math.radians(cfg.loop_inlier_deg))
                 & (b <= cfg.loop_inlier_m)).any(axis=-1).sum(axis=-1)
        return (cand >= cfg.loop_min_inliers) & (cand >= ident + cfg.loop_margin)

    def _worth_trying_k(self, xbar: F64, z: F64, means: F64, ca: F64, sa: F64,
                        near: NDArray[np.bool_], cols: NDArray[np.int64]) -> NDArray[np.bool_]:
        """``_worth_trying`` by ``worth_trying_kernel`` over the slots ``cols`` of (P, L, 2)
        ``means`` (``ca``, ``sa``, ``near``: (P, L))."""
        from stsoslam_offline.frontend.loop_closure_kernels import worth_trying_kernel
        cfg = self.cfg
        return worth_trying_kernel(
            np.ascontiguousarray(xbar, dtype=float), np.ascontiguousarray(z[:, 0], dtype=float),
            np.ascontiguousarray(z[:, 1], dtype=float), means, ca, sa, near, cols,
            float(cfg.loop_window_m), math.radians(cfg.loop_window_deg), float(cfg.loop_inlier_m),
            math.radians(cfg.loop_inlier_deg), int(cfg.loop_min_inliers), int(cfg.loop_margin))

    def _in_reach(self, xbar: F64, means: F64, extents: F64,
                  trig: tuple[F64, F64] | None = None) -> NDArray[np.bool_]:
        """(P, L) lines whose known extent passes within sensor range + window of the pose
        (``trig``: cos and sin of ``means[..., 1]`` if already computed)."""
        cfg = self.cfg
        reach = cfg.max_range_m + cfg.loop_window_m
        ca, sa = (np.cos(means[..., 1]), np.sin(means[..., 1])) if trig is None else trig
        if self._kernels:
            from stsoslam_offline.frontend.loop_closure_kernels import in_reach_kernel
            pi, li = np.nonzero(np.ones(means.shape[:2], bool))
            return in_reach_kernel(np.ascontiguousarray(xbar, dtype=float),
                                   np.ascontiguousarray(means, dtype=float),
                                   np.ascontiguousarray(extents, dtype=float), pi, li,
                                   ca[pi, li], sa[pi, li], float(reach))
        # robot position projected on each line: signed distance and coordinate along it
        d = means[..., 0] - (xbar[:, None, 0] * ca + xbar[:, None, 1] * sa)
        t = -xbar[:, None, 0] * sa + xbar[:, None, 1] * ca
        with np.errstate(invalid='ignore'):
            along = np.where(np.isnan(extents[..., 0]), 0.0,
                             np.maximum(np.maximum(extents[..., 0] - t, t - extents[..., 1]), 0.0))
        return np.hypot(d, along) <= reach


def smooth_path(path: F64, lineage: NDArray[np.intp], events: list[LoopEvent],
                update_stamps: F64, angle_weight_m: float = 0.2) -> F64:
    """Spread each accepted loop correction of one particle's line back along its path.

    A cheap smoother for the reported path, not a map correction: the filter moved the particle
    by the correction at once (a jump in its path); here the jump is distributed over the poses
    since the anchor (the update at which the matched landmarks were last associated, taken as
    right), in proportion to the travelled distance ``|Δp| + angle_weight_m |Δθ|``: the heading
    correction δθ grows linearly along the stretch and every step's displacement is turned by its
    share, then the remaining position error at the end is spread the same way. The pose just
    before the corrected update gets the full correction; poses from the corrected update on are
    the filter's own. Corrections are applied in time order, so a later one bends a stretch
    already smoothed by an earlier one.

    Args:
        path: (U, 3) the particle's pose at each filter update [m, m, rad].
        lineage: (U,) the particle's index *before* each update's step (its ancestry).
        events: the LoopCloser's accepted corrections (all particles; others are ignored).
        update_stamps: (U,) stamps of the updates [s].
        angle_weight_m: metres of travel one radian of turning counts as.
    Returns:
        (U, 3) the smoothed path (a new array).
    """
    out = np.array(path, float, copy=True)
    U = out.shape[0]
    mine = sorted((e for e in events if 0 < e.update < U and lineage[e.update] == e.particle),
                  key=lambda e: e.update)
    for e in mine:
        k = e.update
        a = int(np.searchsorted(update_stamps, e.anchor_stamp, side='left'))
        a = min(max(a, 0), k - 1)
        seg = out[a:k]                                                          # (n, 3), n ≥ 1
        end = seg[-1]
        dth = float(e.correction[2])
        c, s_ = math.cos(dth), math.sin(dth)
        rel = end[:2] - e.center
        target = e.center + np.array([c * rel[0] - s_ * rel[1], s_ * rel[0] + c * rel[1]]) \
            + e.correction[:2]                                                  # T(end)
        if seg.shape[0] == 1:
            out[k - 1, :2] = target
            out[k - 1, 2] = geometry.wrap_angle(end[2] + dth)
            continue
        dp = np.diff(seg[:, :2], axis=0)                                        # (n-1, 2)
        ds = np.hypot(dp[:, 0], dp[:, 1]) + angle_weight_m * np.abs(
            geometry.wrap_angle(np.diff(seg[:, 2])))
        cum = np.r_[0.0, np.cumsum(ds)]
        f = cum / cum[-1] if cum[-1] > 0 else np.linspace(0.0, 1.0, seg.shape[0])
        rot = f[1:] * dth                                                       # (n-1,)
        cr, sr = np.cos(rot), np.sin(rot)
        dp_rot = np.stack((cr * dp[:, 0] - sr * dp[:, 1], sr * dp[:, 0] + cr * dp[:, 1]), axis=-1)
        pos = seg[0, :2] + np.vstack((np.zeros((1, 2)), np.cumsum(dp_rot, axis=0)))
        pos += f[:, None] * (target - pos[-1])[None, :]
        out[a:k, :2] = pos
        out[a:k, 2] = geometry.wrap_angle(seg[:, 2] + f * dth)
    return out


def apply_world_correction(state: FilterState, T: F64, mask: NDArray[np.bool_]) -> FilterState:
    """Apply world-frame rigid motions T (P, 3) on the left of the masked particles' poses.

    ``poses`` and ``base_poses`` (deferred prediction) move alike, so composing the pending
    controls later gives T ⊕ (the uncorrected propagation); pose covariances and square-root
    factors are rotated by T's angle (a rigid motion maps a Gaussian to a Gaussian).
    """
    poses = state.poses.copy()
    poses[mask] = geometry.compose(T[mask], poses[mask])
    changes = {'poses': poses}
    if state.base_poses is not None:
        base = state.base_poses.copy()
        base[mask] = geometry.compose(T[mask], base[mask])
        changes['base_poses'] = base
    c, s = np.cos(T[:, 2]), np.sin(T[:, 2])
    J = np.zeros((T.shape[0], 3, 3))
    J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1], J[:, 2, 2] = c, -s, s, c, 1.0
    if state.pose_covs is not None:
        covs = state.pose_covs.copy()
        covs[mask] = J[mask] @ covs[mask] @ np.swapaxes(J[mask], -1, -2)
        changes['pose_covs'] = covs
    if state.pose_sqrt is not None:
        sq = state.pose_sqrt.copy()
        sq[mask] = J[mask] @ sq[mask]
        changes['pose_sqrt'] = sq
    return dataclasses.replace(state, **changes)


__all__ = ['LoopCloser', 'LoopEvent', 'Registration', 'smooth_path', 'register_lines', 'apply_world_correction']
