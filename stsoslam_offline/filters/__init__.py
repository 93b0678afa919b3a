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

``FILTERS = {'fastslam1', 'fastslam2', 'cdfastslam', 'stsoslam'}`` maps names to classes with the
constructor ``Cls(filter_cfg, motion_model, observation_models=None)``; ``make_filter`` looks up
``filter_cfg.algorithm``. Association: ``FilterConfig.association == KNOWN`` uses
``obs.ids`` (>= 0), ``UNKNOWN`` per-particle maximum likelihood with gates.
"""
