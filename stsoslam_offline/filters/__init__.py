"""Estimators, keyed by name (``FILTERS``); see ``base.SlamFilter``.

API (what the simulator, the benchmarks and the pipeline call)::

    from stsoslam_offline.filters import FILTERS, make_filter, best_particle_landmarks
    from stsoslam_offline.models.motion import make_motion_model

    f = make_filter(cfg.filter, make_motion_model(cfg.motion))   # observation models default to
                                                                # {POINT: range-bearing, LINE: Hessian line}
    state = f.initial_state(P, pose)            # pose (3,) or None (origin); zero pose covariance
    for each control step:
        state, info = f.step(state, ControlInput(u, dt), obs, rng)
        # u: car model (V [m/s], G [rad]); odometry model robot-frame increment (dx, dy, dtheta)
        # obs: LandmarkObservations (LandmarkObservations.empty(t) on steps without sightings —
        #      the cheap predict-only path), or LandmarkObservations.points(t, z, R, ids)
        # info: StepInfo (ESS before resampling, resampled?, counts, mean STF lambda, parents)
        pose = f.estimate(state)                # (3,) weighted mean, circular mean for theta
    lm = best_particle_landmarks(state)         # types.MapLandmarks of the highest-weight particle

Deferred prediction (FastSLAM 2.0, CDFastSLAM, STSOSLAM): on steps without observations only the noise-free
mean is propagated and the control is queued in ``state.pending``; ``state.poses`` and
``f.estimate`` are valid at every step, but ``state.pose_covs`` is NaN while controls are pending.
``f.materialise(state)`` returns the state with the exact predicted poses and covariances (use it
before reading ``pose_covs``, e.g. for NEES); ``filter.compose_max_steps = 1`` predicts every step.

Real logs (unknown association, lines and corners): the landmark life cycle prunes landmarks that
are repeatedly expected in view but not seen only when ``filter.sensor_max_range_m`` is set (and
``filter.sensor_fov_deg``); occlusion is not modelled, so by default only tentative landmarks
(seen fewer than ``landmark_min_seen`` times) are pruned — ``landmark_prune_confirmed`` widens it.

``FILTERS = {'fastslam1', 'fastslam2', 'cdfastslam', 'stsoslam'}`` maps names to classes with the
constructor ``Cls(filter_cfg, motion_model, observation_models=None)``; ``make_filter`` looks up
``filter_cfg.algorithm``. Association: ``FilterConfig.association == KNOWN`` uses
``obs.ids`` (>= 0), ``UNKNOWN`` per-particle maximum likelihood with gates.
"""
from __future__ import annotations

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.filters.base import SlamFilter
from stsoslam_offline.filters.cdfastslam import CDFastSLAM
from stsoslam_offline.filters.fastslam1 import FastSLAM1
from stsoslam_offline.filters.fastslam2 import FastSLAM2
from stsoslam_offline.filters.framework import ParticleFilter
from stsoslam_offline.filters.landmarks import best_particle_landmarks
from stsoslam_offline.filters.stsoslam import STSOSLAM

FILTERS: dict[str, type[ParticleFilter]] = {
    'fastslam1': FastSLAM1,
    'fastslam2': FastSLAM2,
    'cdfastslam': CDFastSLAM,
    'stsoslam': STSOSLAM,
}


def make_filter(filter_cfg: FilterConfig, motion_model, observation_models: dict | None = None
                ) -> SlamFilter:
    """The estimator named by ``filter_cfg.algorithm``.

    Args:
        filter_cfg: the ``filter`` config section.
        motion_model: from ``models.motion.make_motion_model(cfg.motion)``.
        observation_models: {LandmarkKind: model}; default range-bearing points and Hessian lines.
    Raises:
        ConfigError: unknown algorithm name.
    """
    try:
        cls = FILTERS[filter_cfg.algorithm]
    except KeyError:
        raise ConfigError(f"filter.algorithm: unknown {filter_cfg.algorithm!r}; choose from "
                          f"{', '.join(FILTERS)}") from None
    return cls(filter_cfg, motion_model, observation_models)


__all__ = ['FILTERS', 'make_filter', 'best_particle_landmarks', 'FastSLAM1', 'FastSLAM2',
           'CDFastSLAM', 'STSOSLAM']
