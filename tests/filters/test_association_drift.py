"""Drift-tolerant gate (issue 5): the gate allows for pose drift over the travel since a landmark
was last associated (``LandmarkSet.last_seen`` / ``odometer``), so a revisit re-associates
instead of doubling the wall."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.association import IGNORE, NEW, associate_unknown
from stsoslam_offline.filters.landmarks import grow, mutable_copy
from stsoslam_offline.models.motion import OdometryModel
from stsoslam_offline.models.observation import LineModel, RangeBearingModel
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, LandmarkSet

MODELS = {LandmarkKind.LINE: LineModel(), LandmarkKind.POINT: RangeBearingModel()}


def _filter():
    return make_filter(FilterConfig(algorithm='stsoslam', num_particles=1), OdometryModel())


def _at(lm: LandmarkSet, odometer_m: float, pose: np.ndarray) -> LandmarkSet:
    """``lm`` with every particle's odometer at ``odometer_m``, last advanced at ``pose``."""
    lm.odometer[:, 0] = odometer_m
    lm.odometer[:, 1:] = np.asarray(pose)[..., :2]
    return lm


def _wall(last_seen: float, now: float = 100.0) -> LandmarkSet:
    """One confirmed wall y = 2 over x in [0, 10] (extent t = -x in [-10, 0]), last associated
    at odometer ``last_seen`` [m]; the odometer now at ``now`` [m], last advanced at (5, 0)."""
    lm = LandmarkSet.empty(1, 2)
    lm.active[0, 0] = True
    lm.kind[0, 0] = LandmarkKind.LINE
    lm.means[0, 0] = [2.0, np.pi / 2]
    lm.covs[0, 0] = np.diag([0.01 ** 2, np.deg2rad(0.2) ** 2])
    lm.extents[0, 0] = [-10.0, 0.0]
    lm.seen[0, 0] = 20
    lm.last_seen[0, 0] = last_seen
    return _at(lm, now, [5.0, 0.0])


def _obs_of_wall_at(stamp: float, pose: np.ndarray, wall_y: float) -> LandmarkObservations:
    """The wall y = wall_y seen from ``pose`` over x in [3, 8] (robot frame)."""
    z = LineModel().h(pose, np.array([wall_y, np.pi / 2]))
    c, s = np.cos(pose[2]), np.sin(pose[2])
    ends = (np.array([[3.0, wall_y], [8.0, wall_y]]) - pose[:2]) @ np.array([[c, s], [-s, c]]).T
    return LandmarkObservations(stamp, z[None], np.diag([0.02 ** 2, np.deg2rad(1) ** 2])[None],
                                np.array([LandmarkKind.LINE], np.int8), np.array([-1]), ends[None])


def test_old_wall_seen_0p3m_off_reassociates_only_with_the_drift_gate():
    # pose drifted 0.3 m across the wall: d2 = (0.3 / 0.022)^2 ~ 180 without drift -> a new wall
    # (odometer 40 m at its last sighting, 100 m now)
    pose = np.array([[5.0, 0.0, 0.0]])
    obs = _obs_of_wall_at(100.0, pose[0], 2.3)
    U = np.zeros((1, 3, 3))
    lm = _wall(last_seen=40.0)
    a, d2 = associate_unknown(pose, U, mutable_copy(lm), obs, MODELS, _filter()._innovation, 4.0, 25.0)
    assert a[0, 0] == NEW and d2[0, 0, 0] > 100
    # 60 m travelled since, 0.01 m/m: sigma_p = 0.6 m; the 0.3 m offset is inside the gate
    lm2 = mutable_copy(lm)
    a, d2 = associate_unknown(pose, U, lm2, obs, MODELS, _filter()._innovation, 4.0, 25.0,
                              drift_m_per_m=0.01)
    assert a[0, 0] == 0 and d2[0, 0, 0] < 1.0
    assert lm2.last_seen[0, 0] == 100.0                  # stamped on association (odometer)
    assert lm.last_seen[0, 0] == 40.0                    # the caller's copy only


def test_recently_seen_wall_keeps_the_tight_gate():
    # the same 0.3 m offset against a wall seen 1 m of travel ago: sigma_p = 0.01 m, a new wall
    pose = np.array([[5.0, 0.0, 0.0]])
    obs = _obs_of_wall_at(100.0, pose[0], 2.3)
    a, d2 = associate_unknown(pose, np.zeros((1, 3, 3)), _wall(last_seen=99.0), obs, MODELS,
                              _filter()._innovation, 4.0, 25.0, drift_m_per_m=0.01)
    assert a[0, 0] == NEW and d2[0, 0, 0] > 25


def test_far_face_of_a_thin_wall_is_not_taken_for_the_near_one():
    # the wall y = 2 was first seen from below (y < 2); a 15 cm thick wall's far face y = 2.15 is
    # now seen from above: the same (rho', alpha') numbers within 15 cm, but the other side
    lm = _wall(last_seen=40.0)
    pose = np.array([[5.0, 4.0, 0.0]])
    obs = _obs_of_wall_at(100.0, pose[0], 2.15)
    a, d2 = associate_unknown(pose, np.zeros((1, 3, 3)), mutable_copy(lm), obs, MODELS,
                              _filter()._innovation, 4.0, 25.0, drift_m_per_m=0.01)
    assert a[0, 0] == NEW and np.isinf(d2[0, 0, 0])
    # the near face from its own side, 15 cm off, is matched under the same drift gate
    pose = np.array([[5.0, 0.0, 0.0]])
    obs = _obs_of_wall_at(100.0, pose[0], 2.15)
    a, _ = associate_unknown(pose, np.zeros((1, 3, 3)), mutable_copy(lm), obs, MODELS,
                             _filter()._innovation, 4.0, 25.0, drift_m_per_m=0.01)
    assert a[0, 0] == 0


def test_heading_drift_widens_the_direction_gate():
    # the wall seen 3 degrees rotated (heading drift): needs the heading term
    pose = np.array([[5.0, 0.0, np.deg2rad(3.0)]])
    obs = _obs_of_wall_at(100.0, np.array([5.0, 0.0, 0.0]), 2.0)   # as if the pose were 3 deg off
    U = np.zeros((1, 3, 3))
    a, _ = associate_unknown(pose, U, _wall(0.0), obs, MODELS, _filter()._innovation, 4.0, 25.0,
                             drift_m_per_m=0.01)
    assert a[0, 0] != 0
    a, _ = associate_unknown(pose, U, _wall(0.0), obs, MODELS, _filter()._innovation, 4.0, 25.0,
                             drift_m_per_m=0.01, drift_rad_per_m=np.deg2rad(0.02))
    assert a[0, 0] == 0


def test_point_drift_gate_and_new_slots_are_stamped():
    lm = LandmarkSet.empty(1, 3)
    lm.active[0, :2] = True
    lm.means[0, 0] = [10.0, 1.0]                     # seen at t = 0
    lm.covs[0, :2] = np.eye(2) * 1e-4
    lm.last_seen[0, 0] = 0.0
    lm.means[0, 1] = [0.0, 10.0]                     # created by the last step: not yet stamped
    lm.last_seen[0, 2] = 5.0                         # an inactive slot keeps no stamp
    _at(lm, 47.0, [0.0, -3.0])                       # 3 m more to the pose below: 50 m
    obs = LandmarkObservations.points(50.0, np.array([[10.0, 0.0]]), np.diag([0.05 ** 2, 1e-4])[None])
    pose, U = np.zeros((1, 3)), np.zeros((1, 3, 3))
    a, _ = associate_unknown(pose, U, mutable_copy(lm), obs, MODELS, _filter()._innovation, 4.0, 25.0)
    assert a[0, 0] == NEW                             # 1 m off (6 deg), bearing noise 0.6 deg
    lm2 = mutable_copy(lm)
    a, _ = associate_unknown(pose, U, lm2, obs, MODELS, _filter()._innovation, 4.0, 25.0,
                             drift_m_per_m=0.01)     # sigma_p = 0.5 m after 50 s
    assert a[0, 0] == 0
    np.testing.assert_array_equal(lm2.last_seen[0], [50.0, 50.0, np.nan])


def test_an_ignored_observation_stamps_nothing_and_drift_off_is_unchanged():
    pose = np.array([[5.0, 0.0, 0.0]])
    obs = _obs_of_wall_at(100.0, pose[0], 2.3)
    lm = _wall(last_seen=40.0)
    ref = associate_unknown(pose, np.zeros((1, 3, 3)), lm, obs, MODELS, _filter()._innovation,
                            4.0, 25.0)
    got = associate_unknown(pose, np.zeros((1, 3, 3)), lm, obs, MODELS, _filter()._innovation,
                            4.0, 25.0, drift_m_per_m=0.0, drift_rad_per_m=0.0)
    np.testing.assert_array_equal(ref[0], got[0])
    np.testing.assert_array_equal(ref[1], got[1])
    assert lm.last_seen[0, 0] == 40.0
    # 0.3 m off, 60 m, 0.0012 m/m: sigma_p = 7 cm: between the gates -> ignored, not stamped
    lm2 = mutable_copy(lm)
    a, d2 = associate_unknown(pose, np.zeros((1, 3, 3)), lm2, obs, MODELS, _filter()._innovation,
                              4.0, 25.0, drift_m_per_m=0.0012)
    assert a[0, 0] == IGNORE and 4.0 <= d2[0, 0, 0] < 25.0
    assert lm2.last_seen[0, 0] == 40.0


def test_last_seen_survives_copy_growth_and_resampling():
    lm = _wall(last_seen=7.0)
    g = grow(lm, 5)
    assert g.capacity >= 5 and g.last_seen[0, 0] == 7.0 and np.isnan(g.last_seen[0, 1:]).all()
    np.testing.assert_array_equal(g.odometer, lm.odometer)
    t = g.take(np.array([0, 0]))
    assert t.last_seen.shape == (2, g.capacity) and (t.last_seen[:, 0] == 7.0).all()
    assert t.odometer.shape == (2, 3) and (t.odometer[:, 0] == 100.0).all()
    t.last_seen[0, 0] = 1.0
    assert g.last_seen[0, 0] == 7.0                   # fancy indexing copied


def test_filter_run_keeps_last_seen_and_config_validates():
    from stsoslam_offline.filters.framework import ParticleFilter  # noqa: F401 (the hook's owner)
    with pytest.raises(ConfigError):
        FilterConfig(association_drift_m_per_m=-0.1)
    with pytest.raises(ConfigError):
        FilterConfig(association_drift_deg_per_m=-1.0)
    cfg = FilterConfig(algorithm='stsoslam', num_particles=4, association_drift_m_per_m=0.01)
    filt = make_filter(cfg, OdometryModel())
    state = filt.initial_state(4)
    rng = np.random.default_rng(0)
    from stsoslam_offline.types import ControlInput
    for k in range(3):                                     # 0.5 m forward per step, wall y = 2
        obs = _obs_of_wall_at(float(k), np.array([0.5 * (k + 1), 0.0, 0.0]), 2.0)
        state, _ = filt.step(state, ControlInput(np.array([0.5, 0.0, 0.0]), 0.2), obs, rng)
    lm = state.landmarks
    assert lm.active.sum(axis=1).tolist() == [1, 1, 1, 1]  # one wall, re-associated
    # odometer: 0 at the first association, then the distance between predicted positions
    np.testing.assert_allclose(lm.odometer[:, 0], 1.0, atol=0.15)   # motion noise
    np.testing.assert_array_equal(lm.last_seen[lm.active], lm.odometer[:, 0])
