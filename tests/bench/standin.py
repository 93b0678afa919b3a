"""A dead-reckoning stand-in for the filters (tests only): particles follow the noisy control."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.simulation.acfr import car_model
from stsoslam_offline.types import FilterState, LandmarkSet, StepInfo


class DeadReckoning:
    """Follows the SlamFilter protocol; ignores observations; spreads particles with the motion noise."""
    name = 'dead_reckoning'

    def __init__(self, fcfg, mcfg):
        self.B = mcfg.wheelbase_m
        self.sig = np.array([mcfg.sigma_v_mps, np.radians(mcfg.sigma_g_deg)])

    def initial_state(self, num_particles, pose=None):
        p = np.zeros(3) if pose is None else np.asarray(pose, float)
        return FilterState(np.tile(p, (num_particles, 1)), np.zeros((num_particles, 3, 3)),
                           np.full(num_particles, -np.log(num_particles)), LandmarkSet.empty(num_particles, 1))

    def step(self, state, u, obs, rng):
        n = rng.standard_normal((state.num_particles, 2)) * self.sig
        poses = car_model(state.poses, u.u[0] + n[:, 0], u.u[1] + n[:, 1], u.dt, self.B)
        st = FilterState(poses, state.pose_covs, state.log_weights, state.landmarks, state.step + 1)
        return st, StepInfo(float(state.num_particles), False, obs.count, 0, 0)

    def estimate(self, state):
        w = np.exp(state.log_weights)
        return np.array([w @ state.poses[:, 0], w @ state.poses[:, 1],
                         np.arctan2(w @ np.sin(state.poses[:, 2]), w @ np.cos(state.poses[:, 2]))])


def standin_factory(fcfg, mcfg):
    return DeadReckoning(fcfg, mcfg)
