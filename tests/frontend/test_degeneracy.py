"""Degeneracy: a corridor seen side-on leaves the along-corridor direction unconstrained."""
from __future__ import annotations

import numpy as np

from frontend_scenes import raycast
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend.degeneracy import degenerate_directions, information_matrix
from stsoslam_offline.frontend.extract import extract_observations
from stsoslam_offline.types import LandmarkObservations

CFG = FrontendConfig(range_sigma_m=0.01, max_range_m=30.0)
CORRIDOR = np.array([[[-40.0, -1.5], [40.0, -1.5]], [[-40.0, 1.5], [40.0, 1.5]]])


def test_corridor_is_degenerate_along_its_axis(rng):
    obs = extract_observations(raycast(CORRIDOR, (0.0, 0.0, 0.0), n_beams=361, fov_deg=360 - 1e-9,
                                       sigma_r=0.01, rng=rng), CFG)
    assert obs.count >= 2
    info = degenerate_directions(obs, max_sigma_m=CFG.degeneracy_max_sigma_m)
    assert info.degenerate
    assert abs(info.weak_direction[0]) > 0.99            # along x, the corridor axis
    assert info.sigma_weak_m > 0.5
    # travelling along the corridor: degenerate; moving across it: constrained to cm
    along = degenerate_directions(obs, travel_direction=(1.0, 0.0))
    across = degenerate_directions(obs, travel_direction=(0.0, 1.0))
    assert along.degenerate and along.sigma_along_travel_m > 0.5
    assert not across.degenerate and across.sigma_along_travel_m < 0.05


def test_end_wall_makes_it_constrained(rng):
    walls = np.concatenate((CORRIDOR, [[[8.0, -1.5], [8.0, 1.5]]]))
    obs = extract_observations(raycast(walls, (0.0, 0.0, 0.0), n_beams=361, fov_deg=360 - 1e-9,
                                       sigma_r=0.01, rng=rng), CFG)
    info = degenerate_directions(obs)
    assert not info.degenerate
    assert info.sigma_weak_m < 0.1


def test_information_of_one_point_matches_hand_computation():
    r, b = 2.0, 0.5
    R = np.diag([0.1 ** 2, 0.02 ** 2])
    obs = LandmarkObservations.points(0.0, np.array([[r, b]]), R[None])
    I = information_matrix(obs)
    H = np.array([[-np.cos(b), -np.sin(b), 0.0], [np.sin(b) / r, -np.cos(b) / r, -1.0]])
    np.testing.assert_allclose(I, H.T @ np.linalg.inv(R) @ H)
    # a single point fixes nothing once the heading is free: position info has rank 1
    assert degenerate_directions(obs).degenerate


def test_no_observations_is_degenerate():
    info = degenerate_directions(LandmarkObservations.empty())
    assert info.degenerate and info.sigma_weak_m == float('inf')
