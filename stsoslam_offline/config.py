"""One nested configuration (CONVENTIONS §5): defaults in code → YAML → ``--set`` overrides.

Each component receives only the section it needs (``make_motion_model(cfg.motion)``).
Sections belong to the modules that read them; add a field to your section with a
unit in its name where it could be ambiguous, and validate it in ``__post_init__``.
"""
from __future__ import annotations

import dataclasses
import difflib
import enum
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from stsoslam_offline.errors import ConfigError


class Association(str, enum.Enum):
    KNOWN = 'known'        # by landmark id (simulation)
    UNKNOWN = 'unknown'    # per-particle maximum likelihood with gates


class StfStatistic(str, enum.Enum):
    """How STSOSLAM carries the residual statistic V of eq. 10 (ALGORITHM §3)."""
    PER_PARTICLE_SCALAR = 'per_particle_scalar'


class Kernels(str, enum.Enum):
    """How the filter's per-step arithmetic is evaluated (``filter.kernels``)."""
    NUMPY = 'numpy'   # the reference: numpy array code vectorised over particles
    NUMBA = 'numba'   # compiled loops over particles (stsoslam_offline/jit.py); same equations


class ProposalFold(str, enum.Enum):
    """How the proposal update folds a step's observations in (ALGORITHM §4 step 3)."""
    SEQUENTIAL = 'sequential'  # one after another, each about the posterior of the earlier ones
    STACKED = 'stacked'        # all in one update about the prior (exact for linear models)


@dataclass(frozen=True)
class InputConfig:
    format: str = 'auto'               # key into formats.READERS, or 'auto'
    scan_topic: str | None = None
    odom_topic: str | None = None
    lenient: bool = False              # skip bad records (counted and located) instead of failing
    max_range_m: float | None = None   # clip the scanner's range_max (None: the log's)


@dataclass(frozen=True)
class FrontendConfig:
    use_lines: bool = True
    use_corners: bool = True
    min_line_points: int = 8
    min_line_length_m: float = 0.5
    split_threshold_m: float = 0.05            # split-and-merge distance threshold
    breakpoint_lambda_deg: float = 10.0        # adaptive breakpoint (Borges & Aldon)
    breakpoint_sigma_m: float = 0.03
    range_sigma_m: float = 0.02                # per-beam range noise for line covariances
    max_range_m: float = 30.0                  # beams further than this are not used for features
    corner_min_angle_deg: float = 45.0         # corners only where lines meet at 45..135 deg
    corner_max_gap_m: float = 0.3              # segment endpoints must meet within this distance
    min_update_distance_m: float = 0.2         # GMapping-style linear update threshold
    min_update_angle_deg: float = 10.0         # ... and angular
    odometry: str = 'icp'                      # 'raw' | 'icp' (scan-matched; see benchmarks/intel)
    # Observation noise floors added to the fitted covariances in extract_observations:
    # the closed-form (rho, alpha) covariance only knows range noise, not walls that are not
    # quite straight, so a 100-point fit would claim mm accuracy. Set 0 to use the fits as is.
    line_rho_floor_m: float = 0.02             # std added (in quadrature) to rho
    line_alpha_floor_deg: float = 0.5          # ... to alpha
    corner_range_floor_m: float = 0.03         # ... to a corner's range
    corner_bearing_floor_deg: float = 0.5      # ... to a corner's bearing
    # degeneracy (frontend.degeneracy): a direction is unconstrained when the observations
    # alone locate the robot along it worse than this (1 sigma)
    degeneracy_max_sigma_m: float = 0.5
    # ICP odometry (frontend.scanmatch, used with odometry: icp)
    icp_min_distance_m: float = 0.0            # match only after moving this far (odometry) ...
    icp_min_angle_deg: float = 0.0             # ... or turning this much since the last match
                                               # (0/0: every scan; the most accurate on Intel)
    icp_burst_gap_s: float = 0.02              # ... or when stamped this soon after the previous scan
    icp_keyframe_distance_m: float = 0.5       # new keyframe after this much refined motion ...
    icp_keyframe_angle_deg: float = 15.0       # ... or rotation
    icp_local_map_keyframes: int = 8           # local map = the last N keyframes
    icp_max_iterations: int = 15
    icp_max_correspondence_m: float = 0.5      # first-iteration gate; shrinks to a third of it
    icp_min_inliers: int = 40                  # fewer inlier pairs: fall back to odometry
    icp_map: str = 'grid'                      # local map lookup: 'grid' (cells) | 'kdtree' (scipy)
    icp_cell_m: float = 0.1                    # grid cell size [m]
    icp_max_correction_m: float = 0.5          # match moving the increment more than this ...
    icp_max_correction_deg: float = 20.0       # ... or turning it more than this: rejected
    icp_degenerate_sigma_m: float = 0.05       # directions the scan fixes worse than this keep odometry
    # map normals face the sensor; match facing walls only. Off: on Intel (loop closure on) it
    # took the relations error 0.164 -> 2.583 m (seed 0); it helps the thin-walled simulated office
    # (benchmarks/floorplan) but the office meets its target without it
    icp_oriented_normals: bool = False
    # local-map quality gate (frontend.icp_gate): while the median RMS residual of the last
    # icp_gate_window matches is above icp_gate_rmse_m, a match turning the odometry guess by
    # more than icp_gate_max_turn_deg is refused (the scan keeps the odometry increment).
    # On: Intel 0.1643 -> 0.1526 m (seed 0), 0.2064 -> 0.1942 m (seed 1), refusing 2 of 13,631
    # matches (t = 2,646 s); simulated office and mine: refuses none (benchmarks/intel_acceptance)
    icp_gate: bool = True
    icp_gate_window: int = 10
    icp_gate_rmse_m: float = 0.04
    icp_gate_max_turn_deg: float = 5.0
    # poor match (session 8, issue 6): an accepted-or-not ICP match with an RMS residual above
    # icp_poor_rmse_m or fewer than icp_poor_inliers inliers. With icp_turn_search, such a match
    # is checked by a coarse rotation search (±icp_turn_search_deg in icp_turn_search_step_deg
    # steps, every icp_turn_search_stride-th point, scored by points within icp_turn_search_gate_m
    # of a map line; Olson's correlative matching, as Cartographer's real-time matcher does before
    # its optimisation); when a rotation scores icp_turn_search_gain times the match's own score,
    # ICP is run again from it and the better of the two matches is kept. On since session 8
    # (with icp_catchup_guess: Intel x2 lap 2 follows lap 1, 1,287 -> 1,081 landmarks at seed 0;
    # x1 relations 0.0357/0.0404 -> 0.0316/0.0305 m at seeds 0/1, 4-seed mean 0.0385 -> 0.0358;
    # +0.18 s ICP CPU per Intel copy; benchmarks/frontend/SECTION.md). (Session 8 also measured "a poor match never becomes a keyframe unless 4x the
    # keyframe distance / angle away": worse, Intel ICP short relations 0.0188 -> 0.0257 m.)
    # The loop closer's drift bound counts poor matches too (loop_drift_deg_per_poor_match).
    icp_poor_rmse_m: float = 0.04
    icp_poor_inliers: int = 80
    icp_turn_search: bool = True
    icp_turn_search_deg: float = 20.0
    icp_turn_search_step_deg: float = 1.0
    icp_turn_search_stride: int = 2
    icp_turn_search_gate_m: float = 0.05
    icp_turn_search_gain: float = 1.25
    # after a match that corrected its guess's rotation by icp_catchup_min_deg or more, a poor or
    # too large match (beyond icp_max_correction_*) is checked against the "catch-up" guess (the
    # guess less that correction: the odometry caught up with a lag the match had already
    # corrected, Intel's stamp bursts): kept when within the limits of it, else ICP runs from
    # it and the better match is kept (icp_catchup_retry). On since session 8 (above).
    icp_catchup_guess: bool = True
    icp_catchup_min_deg: float = 5.0
    icp_catchup_retry: bool = True             # ... False: only keep a too large match within the limits of it
    # the first read's scans kept in memory (float32 where exact, at most this many MiB) for the
    # pose-graph refinement and the render pass, instead of reading and decoding the log twice
    # more (pipeline.ScanStore; the same scans, so the same outputs); 0: read the log again
    reuse_scans_mib: float = 32.0
    # loop closure (frontend.loop_closure): register each particle's lines to its old landmarks
    # on: Intel 0.786 -> 0.164 m (seed 0), 0.206 m seed 1; simulated office unchanged (no
    # correction passes the drift bound and confirmation), mine 382 -> 303 mm span RMSE (3 seeds)
    loop_closure: bool = True
    loop_check_every: int = 1                  # try every N-th filter update
    loop_min_seen: int = 5                     # "old" landmark: associated at least this often ...
    loop_min_age_s: float = 30.0               # ... and last associated at least this long ago
    loop_window_m: float = 8.0                 # search window: translation ...
    loop_window_deg: float = 30.0              # ... and rotation of the correction
    loop_inlier_m: float = 0.1                 # inlier: rho residual ...
    loop_inlier_deg: float = 3.0               # ... and direction difference
    loop_extent_gap_m: float = 0.5             # corrected segment must overlap the landmark extent
    loop_min_inliers: int = 4                  # observed lines matching at the correction
    loop_margin: int = 3                       # inliers needed over the runner-up and no correction
    loop_min_inlier_fraction: float = 0.7      # ... and this share of the lines with candidates
    loop_min_spread: float = 0.25              # least eigenvalue of sum n n^T of inlier normals
    loop_max_hypotheses: int = 400             # two-pair hypotheses per particle (random draw above)
    loop_min_correction_m: float = 0.05        # smaller corrections are left to the filter ...
    loop_min_correction_deg: float = 0.5       # ... (translation and rotation)
    loop_apply_per_cluster: int = 0            # particles (of those sharing the old landmarks) moved per accepted registration; 0: all
    loop_drift_per_m: float = 0.08             # correction must be <= loop_drift_m + this * travel since
    loop_drift_m: float = 0.3                  # ... the landmarks were last seen (0: no check), and
    loop_drift_deg: float = 3.0                # <= loop_drift_deg + loop_drift_deg_per_m * travel
    loop_drift_deg_per_m: float = 0.2
    loop_drift_deg_per_rad: float = 0.0        # ... + this * odometry rotation |dtheta| summed since then [rad] (spins in place; session 7: 1.0 with loop_retire_duplicates pushed Intel's refinement to its LM cap, +1.6 s)
    # ... + this per poor ICP match (icp_poor_rmse_m) since then [deg], and that heading error times
    # the path in translation: a wrong minimum while turning fast in a stamp burst jumps the heading
    # by 10-20 deg, travelling nothing (session 8: Intel x2 1,287 -> 1,111 landmarks, lap 2 follows
    # lap 1; Intel x1 and the floor-plan worlds byte-identical: no refusal there to lift)
    loop_drift_deg_per_poor_match: float = 8.0
    loop_retire_duplicates: bool = False       # after a correction free the drifted stretch's landmarks that repeat old ones (session 7):
    loop_dup_offset_m: float = 0.3             # ... same wall within this perpendicular distance,
    loop_dup_deg: float = 5.0                  # ... direction,
    loop_dup_gap_m: float = 0.5                # ... gap between the extents,
    loop_dup_min_seen: int = 2                 # ... of an old landmark seen at least this often
    loop_confirmations: int = 2                # apply a correction once this many registrations agree ...
    loop_confirm_updates: int = 3              # ... within this many updates (1: at once)
    loop_smoothing: bool = False               # spread accepted corrections back along the best path (Intel: worse, see benchmarks/intel)
    loop_smooth_angle_weight_m: float = 0.2    # metres of travel one radian of turning counts as there
    loop_kernels: Kernels = Kernels.NUMBA      # the closer's compiled kernels | 'numpy' (the reference; same results)

    def __post_init__(self) -> None:
        if self.odometry not in ('raw', 'icp'):
            raise ConfigError(f"frontend.odometry must be 'raw' or 'icp', got {self.odometry!r}")
        if self.icp_map not in ('grid', 'kdtree'):
            raise ConfigError(f"frontend.icp_map must be 'grid' or 'kdtree', got {self.icp_map!r}")
        if self.min_line_points < 2:
            raise ConfigError(f'frontend.min_line_points must be >= 2, got {self.min_line_points}')
        for key in ('min_line_length_m', 'split_threshold_m', 'breakpoint_sigma_m', 'range_sigma_m',
                    'max_range_m', 'corner_max_gap_m', 'degeneracy_max_sigma_m',
                    'icp_max_correspondence_m', 'icp_max_correction_m', 'icp_max_correction_deg',
                    'icp_cell_m', 'icp_degenerate_sigma_m', 'icp_gate_rmse_m', 'icp_gate_max_turn_deg',
                    'icp_poor_rmse_m', 'icp_turn_search_deg', 'icp_turn_search_step_deg',
                    'icp_turn_search_gate_m', 'icp_turn_search_gain', 'icp_catchup_min_deg'):
            if getattr(self, key) <= 0:
                raise ConfigError(f'frontend.{key} must be > 0, got {getattr(self, key)}')
        if not 0.0 < self.breakpoint_lambda_deg < 90.0:
            raise ConfigError('frontend.breakpoint_lambda_deg must be in (0, 90), got '
                              f'{self.breakpoint_lambda_deg}')
        if not 0.0 <= self.corner_min_angle_deg <= 90.0:
            raise ConfigError('frontend.corner_min_angle_deg must be in [0, 90], got '
                              f'{self.corner_min_angle_deg}')
        for key in ('line_rho_floor_m', 'line_alpha_floor_deg', 'corner_range_floor_m',
                    'corner_bearing_floor_deg', 'icp_min_distance_m', 'icp_min_angle_deg',
                    'icp_keyframe_distance_m', 'icp_keyframe_angle_deg', 'icp_burst_gap_s',
                    'reuse_scans_mib'):
            if getattr(self, key) < 0:
                raise ConfigError(f'frontend.{key} must be >= 0, got {getattr(self, key)}')
        for key in ('icp_local_map_keyframes', 'icp_max_iterations', 'icp_min_inliers',
                    'icp_gate_window', 'icp_poor_inliers', 'icp_turn_search_stride'):
            if getattr(self, key) < 1:
                raise ConfigError(f'frontend.{key} must be >= 1, got {getattr(self, key)}')
        for key in ('loop_check_every', 'loop_min_inliers', 'loop_max_hypotheses',
                    'loop_confirmations', 'loop_confirm_updates'):
            if getattr(self, key) < 1:
                raise ConfigError(f'frontend.{key} must be >= 1, got {getattr(self, key)}')
        for key in ('loop_window_m', 'loop_window_deg', 'loop_inlier_m', 'loop_inlier_deg'):
            if getattr(self, key) <= 0:
                raise ConfigError(f'frontend.{key} must be > 0, got {getattr(self, key)}')
        for key in ('loop_min_seen', 'loop_min_age_s', 'loop_extent_gap_m', 'loop_margin',
                    'loop_min_spread', 'loop_min_correction_m', 'loop_min_correction_deg',
                    'loop_min_inlier_fraction', 'loop_smooth_angle_weight_m', 'loop_drift_per_m',
                    'loop_drift_m', 'loop_drift_deg', 'loop_drift_deg_per_m', 'loop_drift_deg_per_rad',
                    'loop_drift_deg_per_poor_match',
                    'loop_dup_offset_m', 'loop_dup_deg', 'loop_dup_gap_m', 'loop_dup_min_seen',
                    'loop_apply_per_cluster'):
            if getattr(self, key) < 0:
                raise ConfigError(f'frontend.{key} must be >= 0, got {getattr(self, key)}')
        if self.loop_kernels not in tuple(Kernels):
            raise ConfigError(f"frontend.loop_kernels must be 'numpy' or 'numba', got "
                              f'{self.loop_kernels!r}')


@dataclass(frozen=True)
class MotionConfig:
    model: str = 'odometry'            # 'odometry' (real logs) | 'car' (ACFR simulator)
    # odometry model: std of each increment component grows with the motion (Thrun's alphas)
    alpha_trans_per_m: float = 0.05    # [m per m] translational noise from translation
    alpha_trans_per_rad: float = 0.01  # [m per rad]
    alpha_rot_per_m: float = 0.02      # [rad per m]
    alpha_rot_per_rad: float = 0.05    # [rad per rad]
    min_sigma_xy_m: float = 0.005
    min_sigma_theta_deg: float = 0.2
    # car model (ACFR): u = (V, G)
    wheelbase_m: float = 4.0
    sigma_v_mps: float = 0.3
    sigma_g_deg: float = 3.0

    def __post_init__(self) -> None:
        if self.model not in ('odometry', 'car'):
            raise ConfigError(f"motion.model must be 'odometry' or 'car', got {self.model!r}")
        for key in ('alpha_trans_per_m', 'alpha_trans_per_rad', 'alpha_rot_per_m', 'alpha_rot_per_rad',
                    'min_sigma_xy_m', 'min_sigma_theta_deg', 'sigma_v_mps', 'sigma_g_deg'):
            if getattr(self, key) < 0:
                raise ConfigError(f'motion.{key} must be >= 0, got {getattr(self, key)}')
        if self.wheelbase_m <= 0:
            raise ConfigError(f'motion.wheelbase_m must be > 0, got {self.wheelbase_m}')


@dataclass(frozen=True)
class FilterConfig:
    algorithm: str = 'stsoslam'        # key into filters.FILTERS
    num_particles: int = 30
    resample_ess_ratio: float = 0.5    # resample when ESS < ratio * P
    seed: int = 0
    association: Association = Association.UNKNOWN
    gate_reject: float = 4.0           # squared Mahalanobis distance: associate below
    gate_augment: float = 25.0         # ... create a new landmark above; ignore in between
    sigma_h: float = 1.7320508075688772   # Stirling step h = sqrt(3) (ALGORITHM §2)
    cd_order: int = 1                  # CDFastSLAM moment order: 1 = DD1 (default), 2 = DD2
    stf_forgetting: float = 0.95       # rho in eq. 10
    stf_softening: float = 1.0         # beta >= 1
    stf_lambda_max: float = 10.0
    stf_statistic: StfStatistic = StfStatistic.PER_PARTICLE_SCALAR
    stf_whiten: bool = False           # whiten residuals by R^-1/2 before the traces
    # STF: N also subtracts the excess that a matched filter's V reaches with probability alpha
    # (its sampling spread, ALGORITHM §3); None = the literal eqs. 6-8 (lambda ~ 5 on the webmap)
    stf_alpha: float | None = 0.01
    landmark_min_seen: int = 2         # tentative until seen this many times
    landmark_prune_missed: int = 5     # pruned when missed this many more times than seen
    landmark_prune_confirmed: bool = False  # prune confirmed landmarks too (occlusion is not modelled)
    landmark_capacity: int = 16        # initial landmark slots per particle (grows by doubling)
    association_candidates: int = 3    # nearest landmarks per observation given the full Mahalanobis test
    line_extent_gap_m: float = 1.0     # a line observation must overlap the landmark's extent within this
    line_min_rho_sigmas: float = 3.0   # lines passing within this many std of the robot are not associated
    # ambiguity rejection (issue 5): an observation whose best and runner-up landmarks are both
    # inside gate_reject and less than this apart in d^2 is ignored; 0: off
    association_ambiguity_d2: float = 0.0
    # drift-tolerant gate (issue 5, filters/association.py): the gate allows the pose to have
    # drifted by this much (std) per metre travelled since the landmark was last associated; 0: off
    association_drift_m_per_m: float = 0.0
    association_drift_deg_per_m: float = 0.0
    association_drift_max_m: float = 1.0       # ... capped at this std [m] ...
    association_drift_max_deg: float = 5.0     # ... and this [deg]
    sensor_max_range_m: float | None = None  # for the landmark life cycle (None: never prune)
    # duplicate merging (issue 6, filters/landmarks.merge_duplicate_lines): every N updates each
    # particle's confirmed lines near its pose that are one wall (direction, perpendicular offset,
    # extents overlapping within a gap) are fused into one slot; 0: off
    landmark_merge_every: int = 0
    # new-landmark veto (filters/landmarks.duplicate_of_confirmed): an observation the gate would
    # map as new is ignored when it is the same wall / point as a confirmed landmark by the test below
    landmark_new_veto: bool = False
    landmark_merge_offset_m: float = 0.15      # perpendicular distance over the common stretch
    landmark_merge_deg: float = 3.0            # direction difference
    landmark_merge_gap_m: float = 0.5          # gap between the extents along the line
    landmark_merge_reach_m: float = 10.0       # lines passing within this of the pose are compared
    landmark_merge_min_seen: int = 2           # both associated at least this often
    sensor_fov_deg: float = 360.0      # field of view for 'expected in view' (pruning)
    # occlusion-aware negative evidence (issue 6, framework._life_cycle): a landmark expected in
    # view but not associated gains a miss only when the scan's beam towards it (a point; a
    # line's extent midpoint) returns within the margin of it (something there, not associated)
    # or passes beyond it (free space; +free_weight misses), not when the beam is shorter
    # (occluded); every landmark, confirmed or not, then carries a net miss score in ``missed``:
    # +surface_weight / +free_weight per miss, -hit_weight per association clamped at -cap,
    # pruned at >= landmark_prune_missed; a line the beam meets at less than min_incidence_deg
    # gives no evidence (grazing). Off (or a step without beams): the older rule (tentative only).
    # Session 8, on with hit_weight 5, cap 50 (the values below): Intel x3 laps keep 461 / +78 / +2
    # landmarks (x2/x1 1.17 / 1.30 at seeds 0 / 1; off: 1.65 / 1.86), but accuracy pays: Intel x1
    # relations 0.0309 / 0.0427 / 0.0416 / 0.0324 m at seeds 0-3 (off: 0.0316 / 0.0305 / 0.0420 /
    # 0.0392), floor plans mine 0.208 %, office 5.80 mm (off: 0.172 %, 5.60 mm), and the corridor
    # sample 45 / 117 / 202 / 17 mm at seeds 0-3 (off: 14 / 20 / 24 / 16 mm): off by default
    # (benchmarks/filters/SECTION.md, session 8). Session 9: on by default. Over 30 seeds the
    # corridor's failures were mostly the refinement's (4 of 30 off, 6 on; refine.loop_thin_below
    # leaves 0 off, 2 on), the refined Intel x1 path is as good (seeds 0-7: 0.0347 m mean, off
    # 0.0369 m) and Intel x10 keeps 617 landmarks against 411 at x1 (off: 7,648 vs 661). The
    # cost: the filter's own path is worse before the refinement (same seeds 0.304 m, off 0.215 m)
    # and the mine's spans 0.208 % (off 0.172 %) (benchmarks/filters/SECTION.md, session 9)
    landmark_occlusion: bool = True
    landmark_occlusion_margin_m: float = 0.3
    landmark_occlusion_cap: int = 50
    landmark_occlusion_free_weight: int = 1
    landmark_occlusion_hit_weight: int = 5     # the score drops this much per association
    landmark_occlusion_surface_weight: int = 1  # misses a return at the landmark counts
    landmark_occlusion_min_incidence_deg: float = 0.0  # lines met by the beam at less: no evidence
    # landmarks further than this [m] give no evidence either way: a far wall that few beams
    # reach is often not extracted, and that is no evidence of its absence. Session 9, 8 m: the
    # corridor sample's 30 seeds 0 failures, 14.7 mm mean (none: 2 failures, 24.7 mm; the end
    # walls of its 22 m corridors are the only landmarks that fix travel along them), mine
    # 0.133 % (none: 0.208 %), but Intel seed 2 0.242 m and Intel x3 500 / 716 / 776 landmarks
    # after each lap; 10 m: Intel seed 0 0.085 m. None (the default): sensor_max_range_m
    landmark_occlusion_max_range_m: float | None = None
    # a miss counts only when the beam's return lies within the margin of a landmark associated
    # (or created) this step: another landmark won (duplicates compete); no-returns give none
    landmark_occlusion_explained: bool = False
    compose_max_steps: int = 16        # sigma-point filters: predict-only steps composed into one DD step
    # proposal update (FastSLAM 2.0, CDFastSLAM, STSOSLAM): the step's observations folded in one
    # after another ('sequential', the paper's) or as one stacked observation ('stacked')
    proposal_fold: ProposalFold = ProposalFold.SEQUENTIAL
    # 'numpy' (the reference implementation) or 'numba' (compiled kernels of the same equations)
    kernels: Kernels = Kernels.NUMBA

    def __post_init__(self) -> None:
        if self.num_particles < 1:
            raise ConfigError(f'filter.num_particles must be >= 1, got {self.num_particles}')
        if not 0.0 < self.resample_ess_ratio <= 1.0:
            raise ConfigError(f'filter.resample_ess_ratio must be in (0, 1], got {self.resample_ess_ratio}')
        if self.gate_reject > self.gate_augment:
            raise ConfigError('filter.gate_reject must not exceed filter.gate_augment')
        if self.cd_order not in (1, 2):
            raise ConfigError(f'filter.cd_order must be 1 or 2, got {self.cd_order}')
        if not 0.0 < self.stf_forgetting <= 1.0:
            raise ConfigError(f'filter.stf_forgetting must be in (0, 1], got {self.stf_forgetting}')
        if self.stf_softening < 1.0:
            raise ConfigError(f'filter.stf_softening must be >= 1, got {self.stf_softening}')
        if self.stf_lambda_max < 1.0:
            raise ConfigError(f'filter.stf_lambda_max must be >= 1, got {self.stf_lambda_max}')
        if self.stf_alpha is not None and not 0.0 < self.stf_alpha < 1.0:
            raise ConfigError(f'filter.stf_alpha must be in (0, 1) or null, got {self.stf_alpha}')
        if self.landmark_capacity < 1:
            raise ConfigError(f'filter.landmark_capacity must be >= 1, got {self.landmark_capacity}')
        for key in ('association_drift_m_per_m', 'association_drift_deg_per_m',
                    'association_drift_max_m', 'association_drift_max_deg'):
            if not getattr(self, key) >= 0.0:
                raise ConfigError(f'filter.{key} must be >= 0, got {getattr(self, key)}')
        if not self.association_ambiguity_d2 >= 0.0:
            raise ConfigError('filter.association_ambiguity_d2 must be >= 0, got '
                              f'{self.association_ambiguity_d2}')
        if self.association_candidates < 1:
            raise ConfigError(f'filter.association_candidates must be >= 1, got {self.association_candidates}')
        if self.sigma_h <= 0:
            raise ConfigError(f'filter.sigma_h must be > 0, got {self.sigma_h}')
        if self.landmark_merge_every < 0 or self.landmark_merge_min_seen < 1:
            raise ConfigError('filter.landmark_merge_every must be >= 0 and '
                              f'filter.landmark_merge_min_seen >= 1, got {self.landmark_merge_every}, '
                              f'{self.landmark_merge_min_seen}')
        for key in ('landmark_merge_offset_m', 'landmark_merge_deg', 'landmark_merge_reach_m'):
            if not getattr(self, key) > 0.0:
                raise ConfigError(f'filter.{key} must be > 0, got {getattr(self, key)}')
        if not float('-inf') < self.landmark_merge_gap_m < float('inf'):
            raise ConfigError(f'filter.landmark_merge_gap_m must be finite, got {self.landmark_merge_gap_m}')
        if self.sensor_max_range_m is not None and self.sensor_max_range_m <= 0:
            raise ConfigError(f'filter.sensor_max_range_m must be > 0, got {self.sensor_max_range_m}')
        if not 0.0 < self.sensor_fov_deg <= 360.0:
            raise ConfigError(f'filter.sensor_fov_deg must be in (0, 360], got {self.sensor_fov_deg}')
        if not self.landmark_occlusion_margin_m > 0.0:
            raise ConfigError('filter.landmark_occlusion_margin_m must be > 0, got '
                              f'{self.landmark_occlusion_margin_m}')
        for key in ('landmark_occlusion_cap', 'landmark_occlusion_free_weight',
                    'landmark_occlusion_hit_weight', 'landmark_occlusion_surface_weight'):
            if getattr(self, key) < 0:
                raise ConfigError(f'filter.{key} must be >= 0, got {getattr(self, key)}')
        if self.landmark_occlusion_max_range_m is not None and not self.landmark_occlusion_max_range_m > 0.0:
            raise ConfigError('filter.landmark_occlusion_max_range_m must be > 0, got '
                              f'{self.landmark_occlusion_max_range_m}')
        if not 0.0 <= self.landmark_occlusion_min_incidence_deg < 90.0:
            raise ConfigError('filter.landmark_occlusion_min_incidence_deg must be in [0, 90), got '
                              f'{self.landmark_occlusion_min_incidence_deg}')
        if self.compose_max_steps < 1:
            raise ConfigError(f'filter.compose_max_steps must be >= 1, got {self.compose_max_steps}')
        if self.proposal_fold not in tuple(ProposalFold):
            raise ConfigError(f"filter.proposal_fold must be 'sequential' or 'stacked', got "
                              f'{self.proposal_fold!r}')
        if self.kernels not in tuple(Kernels):
            raise ConfigError(f"filter.kernels must be 'numpy' or 'numba', got {self.kernels!r}")


@dataclass(frozen=True)
class MapConfig:
    resolution_m: float = 0.05
    max_range_m: float = 30.0
    log_odds_hit: float = 0.85
    log_odds_miss: float = -0.4
    log_odds_clamp: float = 10.0
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    wall_height_m: float = 2.5         # walls.ply extrusion
    render_png: bool = True
    exports: tuple[str, ...] = ('pgm', 'png', 'geojson', 'csv', 'dxf', 'ply', 'report')
    render_every_k: int = 1            # ray-cast only every k-th scan into the occupancy grid
    invalid_beams: str = 'clear'       # NaN / below range_min: 'clear' to max range | 'ignore'
    noreturn_beams: str = 'clear'      # >= range_max: 'clear' to max range | 'ignore' (dropouts)
    cloud_max_points: int = 1_000_000  # cloud.ply: at most this many points (voxel side doubled to fit)
    cloud_voxel_m: float = 0.02        # cloud.ply voxel filter: one point (centroid) per voxel [m]
    cloud_counts: bool = True          # cloud.ply: a 'count' property per point (returns in its voxel)
    dxf_occupied: bool = True          # OCCUPIED layer in map.dxf (one POINT per occupied cell)
    helper_process: bool = True        # map.png and uncertainty.png drawn in a forked helper while
                                       # this process renders and writes the rest, when a second CPU
                                       # is free (stsoslam_offline.helper; the same files)

    def __post_init__(self) -> None:
        if self.resolution_m <= 0:
            raise ConfigError(f'map.resolution_m must be > 0, got {self.resolution_m}')
        if self.max_range_m <= 0:
            raise ConfigError(f'map.max_range_m must be > 0, got {self.max_range_m}')
        if self.log_odds_hit <= 0 or self.log_odds_miss >= 0:
            raise ConfigError('map.log_odds_hit must be > 0 and map.log_odds_miss < 0, got '
                              f'{self.log_odds_hit} and {self.log_odds_miss}')
        if self.log_odds_clamp <= 0:
            raise ConfigError(f'map.log_odds_clamp must be > 0, got {self.log_odds_clamp}')
        if not 0.0 < self.free_thresh < 0.5 < self.occupied_thresh < 1.0:
            raise ConfigError('map thresholds need 0 < map.free_thresh < 0.5 < '
                              f'map.occupied_thresh < 1, got {self.free_thresh} and '
                              f'{self.occupied_thresh}')
        if self.wall_height_m <= 0:
            raise ConfigError(f'map.wall_height_m must be > 0, got {self.wall_height_m}')
        if self.render_every_k < 1:
            raise ConfigError(f'map.render_every_k must be >= 1, got {self.render_every_k}')
        if not self.cloud_voxel_m > 0:
            raise ConfigError(f'map.cloud_voxel_m must be > 0, got {self.cloud_voxel_m}')
        if self.cloud_max_points < 1:
            raise ConfigError(f'map.cloud_max_points must be >= 1, got {self.cloud_max_points}')
        if self.invalid_beams not in ('clear', 'ignore'):
            raise ConfigError(f"map.invalid_beams must be 'clear' or 'ignore', "
                              f'got {self.invalid_beams!r}')
        if self.noreturn_beams not in ('clear', 'ignore'):
            raise ConfigError(f"map.noreturn_beams must be 'clear' or 'ignore', "
                              f'got {self.noreturn_beams!r}')
        if self.cloud_max_points < 1:
            raise ConfigError(f'map.cloud_max_points must be >= 1, got {self.cloud_max_points}')
        unknown = sorted(set(self.exports) - set(EXPORTS))
        if unknown:
            raise ConfigError(f'map.exports: unknown export(s) {", ".join(map(repr, unknown))}; '
                              f'choose from {", ".join(EXPORTS)}')


# every product map.exports may name (mapping.exports.write_map_products; 'report' is
# written by report.write_report, which the CLI calls)
EXPORTS = ('pgm', 'png', 'geojson', 'csv', 'dxf', 'ply', 'report')


@dataclass(frozen=True)
class RefineConfig:
    """Pose-graph refinement after the filter (``stsoslam_offline.posegraph``, issue 4).

    Keyframes every ``keyframe_distance_m`` / ``keyframe_angle_deg`` of the best path; their
    scans decimated to ``max_points``; odometry and loop edges by point-to-line ICP against
    submaps of ``submap_keyframes`` neighbours; sparse LM with a Cauchy kernel (``cauchy_c``,
    Mahalanobis units) on loop edges and pruning of loops with χ² above ``prune_chi2``.
    """
    posegraph: bool = True                # run the refinement (``map --refine none`` or ``--set refine.posegraph=false``: off)
    keyframe_distance_m: float = 0.4
    keyframe_angle_deg: float = 15.0
    max_points: int = 150                 # per keyframe scan (decimated in scan order)
    cell_m: float = 0.2                   # submap GridMap cell
    max_correspondence_m: float = 0.5     # ICP's first gate (shrinks to a third)
    max_iterations: int = 20              # ICP iterations per registration
    submap_keyframes: int = 3             # neighbours drawn into a submap (each side for loops)
    information_points: float = 10.0      # a registration counts as this many independent points
    floor_sigma_m: float = 0.5            # isotropic information floor of an ICP edge
    floor_sigma_deg: float = 10.0
    odom_min_inlier_fraction: float = 0.5
    odom_max_rmse_m: float = 0.05
    odom_prior: str = 'raw'               # directions a scan cannot fix keep 'raw' odometry | the filter 'path'
    fallback_sigma_m: float = 0.1         # odometry edge from the filter path where ICP fails
    fallback_sigma_deg: float = 2.0
    fallback_guess: str = 'raw'           # ... with the relative pose of the 'raw' odometry | the filter 'path'
    raw_first_m: float | None = None      # odometry ICP starts from the wheels where the path differs this much
    raw_first_deg: float = 5.0            # ... or this many degrees (None: from the path first)
    odom_max_correction_m: float | None = 0.25  # odometry ICP may end at most this far from the nearer guess
    loop_defer_near_jumps: bool = True    # no round-1 loop search at keyframes next to a path jump
    path_edge_span: int = 5               # filter-path shape edges k -> k+span (0: none)
    path_sigma_m: float = 0.05
    path_sigma_deg: float = 1.0
    path_jump_m: float | None = 0.3       # no path edge across an odometry edge this far from the path
    path_jump_deg: float = 5.0            # ... or this many degrees (None: path edges everywhere)
    path_jump_wheels: bool = False        # ... and only where that edge agrees with the wheels
    loop_search_radius_m: float = 2.0     # candidates within this of the query (current estimate)
    loop_min_travel_m: float = 10.0       # ... and at least this much travel earlier
    loop_max_candidates: int = 2          # earlier visits tried per query keyframe
    loop_min_inlier_fraction: float = 0.6
    loop_max_rmse_m: float = 0.04
    loop_degenerate_sigma_m: float = 0.05  # reject loops the scan cannot pin down this well
    loop_stride: int = 1                  # every n-th keyframe is a loop query
    loop_rounds: int = 2                  # search → optimise rounds
    loop_thin_below: int = 4              # a round leaving the graph with fewer loops than this
                                          # registers its pairs again from shifted starts (0: never)
    loop_shifts_m: tuple[float, ...] = (0.5, 1.0, 1.5)  # ... the guess shifted by ± these along the weak axis
    loop_ambiguous_m: float = 0.25        # ... rejected when a start this far from the best ...
    loop_ambiguous_fraction: float | None = 0.95  # ... has this share of its inliers (None: never)
    retry_shift_m: float = 0.2            # a rejected pair is retried when its guess moved this
    retry_shift_deg: float = 3.0
    cauchy_c: float = 2.0
    prune_chi2: float | None = 16.0       # loops with χ² above this are switched off (None: never)
    max_iterations_lm: int = 50           # Levenberg-Marquardt iterations per optimisation
    lm_step_tol: float = 1e-7             # LM stops when no pose moves more than this [m, rad] ...
    lm_cost_tol: float = 1e-6             # ... or the cost falls by less than this fraction
    optimize_window: int | None = 3000    # keyframes optimised at once; a longer graph in overlapping
                                          # windows (the factor's memory; None: always whole)
    landmark_radius_m: float = 8.0        # a landmark follows a keyframe this near ...
    landmark_refit: bool = True           # ... the one whose correction fits the refined scans best
                                          # (false: the latest one)
    verify_max_sigma_m: float | None = 0.05  # loops whose graph σ along the weakest axis is above
                                          # this are rejected (posegraph/verify.py; None: off)
    lm_solver: str = 'spd'                # LM step: 'superlu' (spsolve, COLAMD) | 'spd' (one
                                          # ordering per solve, no pivoting; posegraph/optimize.py)
    helper_process: bool = True           # half of the odometry edges and of each round's loop
                                          # registrations in a forked helper when a second CPU is
                                          # free (stsoslam_offline.helper; the same edges, bit for bit)

    def __post_init__(self) -> None:
        positive = ('keyframe_distance_m', 'keyframe_angle_deg', 'cell_m', 'max_correspondence_m',
                    'information_points', 'floor_sigma_m', 'floor_sigma_deg', 'odom_max_rmse_m',
                    'fallback_sigma_m', 'fallback_sigma_deg', 'loop_search_radius_m',
                    'loop_max_rmse_m', 'loop_degenerate_sigma_m', 'cauchy_c', 'landmark_radius_m',
                    'path_sigma_m', 'path_sigma_deg', 'lm_step_tol', 'lm_cost_tol')
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f'refine.{name} must be > 0, got {getattr(self, name)}')
        for name in ('max_points', 'max_iterations', 'submap_keyframes', 'loop_max_candidates',
                     'loop_stride', 'loop_rounds', 'max_iterations_lm'):
            if getattr(self, name) < 1:
                raise ConfigError(f'refine.{name} must be >= 1, got {getattr(self, name)}')
        for name in ('odom_min_inlier_fraction', 'loop_min_inlier_fraction'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f'refine.{name} must be in [0, 1], got {getattr(self, name)}')
        if self.path_edge_span < 0:
            raise ConfigError(f'refine.path_edge_span must be >= 0, got {self.path_edge_span}')
        if self.loop_min_travel_m < 0 or self.retry_shift_m < 0 or self.retry_shift_deg < 0:
            raise ConfigError('refine.loop_min_travel_m, retry_shift_m and retry_shift_deg must be >= 0')
        if self.lm_solver not in ('superlu', 'spd'):
            raise ConfigError(f"refine.lm_solver must be 'superlu' or 'spd', got {self.lm_solver!r}")
        if self.verify_max_sigma_m is not None and not self.verify_max_sigma_m > 0:
            raise ConfigError(f'refine.verify_max_sigma_m must be > 0 or null, got {self.verify_max_sigma_m}')
        if self.optimize_window is not None and self.optimize_window < 2:
            raise ConfigError(f'refine.optimize_window must be >= 2 or null, got {self.optimize_window}')
        if self.odom_max_correction_m is not None and not self.odom_max_correction_m > 0:
            raise ConfigError(f'refine.odom_max_correction_m must be > 0 or null, got {self.odom_max_correction_m}')
        if self.raw_first_m is not None and not (self.raw_first_m > 0 and self.raw_first_deg > 0):
            raise ConfigError('refine.raw_first_m and refine.raw_first_deg must be > 0 (raw_first_m may be null)')
        if self.fallback_guess not in ('raw', 'path'):
            raise ConfigError(f"refine.fallback_guess must be 'raw' or 'path', got {self.fallback_guess!r}")
        if self.path_jump_m is not None and not (self.path_jump_m > 0 and self.path_jump_deg > 0):
            raise ConfigError('refine.path_jump_m and refine.path_jump_deg must be > 0 (path_jump_m may be null)')
        if self.odom_prior not in ('raw', 'path'):
            raise ConfigError(f"refine.odom_prior must be 'raw' or 'path', got {self.odom_prior!r}")
        if self.loop_thin_below < 0 or any(not v > 0 for v in self.loop_shifts_m):
            raise ConfigError('refine.loop_thin_below must be >= 0 and refine.loop_shifts_m > 0')
        if not self.loop_ambiguous_m > 0 or (self.loop_ambiguous_fraction is not None
                                             and not 0.0 < self.loop_ambiguous_fraction <= 1.0):
            raise ConfigError('refine.loop_ambiguous_m must be > 0 and '
                              'refine.loop_ambiguous_fraction in (0, 1] or null')
        if self.prune_chi2 is not None and not self.prune_chi2 > 0:
            raise ConfigError(f'refine.prune_chi2 must be > 0 or null, got {self.prune_chi2}')


@dataclass(frozen=True)
class SlamConfig:
    input: InputConfig = field(default_factory=InputConfig)
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    map: MapConfig = field(default_factory=MapConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)


# --------------------------------------------------------------------------- loading

def to_dict(cfg: Any) -> dict:
    """The config as plain YAML-able data (enums by value, tuples as lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, enum.Enum):
            out[f.name] = v.value
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def dump_yaml(cfg: SlamConfig) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        if isinstance(value, str) and value.lower() in ('none', 'null', '~'):
            return None
        return _coerce(value, args[0], key)
    if origin is tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(',') if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}': expected a list, got {value!r}")
        (item_tp, *_rest) = typing.get_args(tp)
        return tuple(_coerce(v, item_tp, key) for v in value)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            choices = ', '.join(repr(m.value) for m in tp)
            raise ConfigError(f"config key '{key}': {value!r} is not one of {choices}") from None
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ('true', 'yes', '1', 'on', 'false', 'no', '0', 'off'):
            return value.lower() in ('true', 'yes', '1', 'on')
        raise ConfigError(f"config key '{key}': expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"config key '{key}': expected an integer, got {value!r}")
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"config key '{key}': expected an integer, got {value!r}") from None
    if tp is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"config key '{key}': expected a number, got {value!r}") from None
    if tp is str:
        if not isinstance(value, (str, int, float)):
            raise ConfigError(f"config key '{key}': expected a string, got {value!r}")
        return str(value)
    return value


def _build(cls: type, data: dict, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f'{prefix}{key}'
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else ''
            raise ConfigError(f"unknown config key '{dotted}'{hint}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"config key '{dotted}' is a section; expected a mapping")
            kwargs[key] = _build(tp, value, dotted + '.')
        else:
            kwargs[key] = _coerce(value, tp, dotted)
    return cls(**kwargs)


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_override(text: str) -> dict:
    """``'filter.num_particles=300'`` → ``{'filter': {'num_particles': 300}}`` (value parsed as YAML)."""
    if '=' not in text:
        raise ConfigError(f"--set needs KEY=VALUE, got {text!r}")
    key, raw = text.split('=', 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set needs KEY=VALUE, got {text!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ''
    except yaml.YAMLError:
        value = raw
    node: Any = value
    for part in reversed(key.split('.')):
        node = {part: node}
    return node


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                extra: dict | None = None) -> SlamConfig:
    """Defaults → YAML file (may set only what it changes) → ``extra`` → ``--set`` overrides."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding='utf-8')
        except OSError as err:
            raise ConfigError(f'{p}: cannot read config: {err.strerror or err}') from err
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as err:
            mark = getattr(err, 'problem_mark', None)
            where = f':{mark.line + 1}' if mark is not None else ''
            raise ConfigError(f'{p}{where}: invalid YAML: {getattr(err, "problem", err)}') from err
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f'{p}: a config file must be a mapping of sections')
        data = loaded
    if extra:
        data = _merge(data, extra)
    for text in overrides:
        data = _merge(data, parse_override(text))
    return _build(SlamConfig, data, '')


def replace(cfg: SlamConfig, **sections: dict) -> SlamConfig:
    """A copy with some fields of some sections changed: ``replace(cfg, filter={'seed': 3})``."""
    return _build(SlamConfig, _merge(to_dict(cfg), sections), '')
