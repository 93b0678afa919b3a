"""Data association: gates, mutual exclusion, known ids, the line extent check."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.association import (IGNORE, NEW, associate_unknown, greedy_assign,
                                                  known_slots, line_extent_ok)
from stsoslam_offline.models.motion import OdometryModel
from stsoslam_offline.models.observation import LineModel, RangeBearingModel
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, LandmarkSet

INF = np.inf


def test_gates_reject_augment_and_ignore():
    d2 = np.array([[[1.0, 30.0],      # obs 0: associates with 0
                    [10.0, 40.0],     # obs 1: between the gates -> ignored
                    [30.0, 26.0]]])   # obs 2: beyond gate_augment for all -> new
    a = greedy_assign(d2, gate_reject=4.0, gate_augment=25.0)
    np.testing.assert_array_equal(a, [[0, IGNORE, NEW]])


def test_mutual_exclusion_greedy_by_distance():
    # both observations prefer landmark 0; the closer one gets it, the other takes landmark 1
    d2 = np.array([[[0.5, 3.0], [0.2, 2.0]],
                   [[0.5, 3.0], [INF, INF]]])
    a = greedy_assign(d2, 4.0, 25.0)
    np.testing.assert_array_equal(a[0], [1, 0])
    np.testing.assert_array_equal(a[1], [0, NEW])
    # one landmark, two candidates within the gate: one associates, the other is ignored
    a = greedy_assign(np.array([[[1.0], [2.0]]]), 4.0, 25.0)
    np.testing.assert_array_equal(a, [[0, IGNORE]])


def test_known_slots_by_id_and_kind():
    lm = LandmarkSet.empty(2, 4)
    lm.active[:, :2] = True
    lm.ids[:, 0], lm.ids[:, 1] = 7, 3
    lm.ids[1, 1] = 9
    obs = LandmarkObservations.points(0.0, np.ones((3, 2)), np.tile(np.eye(2), (3, 1, 1)),
                                      np.array([3, 7, -1]))
    np.testing.assert_array_equal(known_slots(lm, obs), [[1, 0, IGNORE], [NEW, 0, IGNORE]])


def _line_set(rho, alpha, extent):
    lm = LandmarkSet.empty(1, 2)
    lm.active[0, 0] = True
    lm.kind[0, 0] = LandmarkKind.LINE
    lm.means[0, 0] = [rho, alpha]
    lm.covs[0, 0] = np.diag([0.01, 1e-4])
    lm.extents[0, 0] = extent
    return lm


def _line_obs(pose, rho, alpha, seg_world):
    """A line observation of the world line (rho, alpha) with world segment ends, from pose."""
    lmod = LineModel()
    z = lmod.h(pose, np.array([rho, alpha]))
    c, s = np.cos(pose[2]), np.sin(pose[2])
    Rt = np.array([[c, s], [-s, c]])
    ends = (seg_world - pose[:2]) @ Rt.T
    return LandmarkObservations(0.0, z[None], np.diag([0.02 ** 2, np.deg2rad(1) ** 2])[None],
                                np.array([LandmarkKind.LINE], np.int8), np.array([-1]), ends[None])


def test_line_extent_rejects_collinear_wall_40m_away():
    # wall y = 2 known over x in [0, 10]; direction (-sin a, cos a) = (-1, 0): t = -x, extent [-10, 0]
    lm = _line_set(2.0, np.pi / 2, [-10.0, 0.0])
    filt = make_filter(FilterConfig(algorithm='fastslam2', num_particles=1), OdometryModel())
    near_pose = np.array([[5.0, 0.0, 0.0]])
    far_pose = np.array([[50.0, 0.0, 0.0]])
    near = _line_obs(near_pose[0], 2.0, np.pi / 2, np.array([[3.0, 2.0], [8.0, 2.0]]))
    far = _line_obs(far_pose[0], 2.0, np.pi / 2, np.array([[48.0, 2.0], [53.0, 2.0]]))
    assert line_extent_ok(near_pose, near.endpoints, lm.means, lm.extents, 1.0)[0, 0, 0]
    assert not line_extent_ok(far_pose, far.endpoints, lm.means, lm.extents, 1.0)[0, 0, 0]
    # a segment starting 0.5 m past the known end is within the 1 m gap
    gap = _line_obs(near_pose[0], 2.0, np.pi / 2, np.array([[10.5, 2.0], [14.0, 2.0]]))
    assert line_extent_ok(near_pose, gap.endpoints, lm.means, lm.extents, 1.0)[0, 0, 0]
    U = np.zeros((1, 3, 3))
    models = {LandmarkKind.LINE: LineModel(), LandmarkKind.POINT: RangeBearingModel()}
    a_near, _ = associate_unknown(near_pose[:, :3], U, lm, near, models, filt._innovation, 4.0, 25.0)
    a_far, d2 = associate_unknown(far_pose[:, :3], U, lm, far, models, filt._innovation, 4.0, 25.0)
    assert a_near[0, 0] == 0
    assert a_far[0, 0] == NEW and np.isinf(d2[0, 0, 0])   # (rho', alpha') alone would match


def test_only_same_kind_pairs_associate():
    lm = _line_set(2.0, np.pi / 2, [np.nan, np.nan])
    filt = make_filter(FilterConfig(algorithm='stsoslam', num_particles=1), OdometryModel())
    pose = np.zeros((1, 3))
    # a point observation that happens to have the line's (rho', alpha') numbers
    obs = LandmarkObservations.points(0.0, np.array([[2.0, np.pi / 2]]), np.diag([0.01, 1e-3])[None])
    a, _ = associate_unknown(pose, np.zeros((1, 3, 3)), lm, obs,
                             {LandmarkKind.LINE: LineModel(), LandmarkKind.POINT: RangeBearingModel()},
                             filt._innovation, 4.0, 25.0)
    assert a[0, 0] == NEW


def test_point_association_uses_pose_uncertainty():
    # a landmark 1 m off the observation: rejected with a certain pose, accepted with an uncertain one
    lm = LandmarkSet.empty(2, 2)
    lm.active[:, 0] = True
    lm.means[:, 0] = [10.0, 1.0]
    lm.covs[:, 0] = np.eye(2) * 1e-4
    pose = np.zeros((2, 3))
    U = np.zeros((2, 3, 3))
    U[1] = np.diag([0.1, 1.0, 0.2])           # square-root factor for the sigma-point filter
    obs = LandmarkObservations.points(0.0, np.array([[10.0, 0.0]]), np.diag([0.05 ** 2, 1e-4])[None])
    filt = make_filter(FilterConfig(algorithm='stsoslam', num_particles=2), OdometryModel())
    a, d2 = associate_unknown(pose, U, lm, obs, filt.models, filt._innovation, 4.0, 25.0)
    assert a[0, 0] == NEW and a[1, 0] == 0
    assert d2[1, 0, 0] < 4.0 < 25.0 < d2[0, 0, 0]
