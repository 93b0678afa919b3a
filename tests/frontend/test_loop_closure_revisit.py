"""Loop closer on a revisit: the rotation term of the drift bound and the retirement of the
duplicates a drifted stretch mapped (``frontend.loop_drift_deg_per_rad``,
``frontend.loop_retire_duplicates``)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stsoslam_offline import geometry
from stsoslam_offline.config import FrontendConfig, load_config
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.frontend.loop_closure import LoopCloser
from stsoslam_offline.types import LandmarkObservations

from test_loop_closure import LOOSE, ROOM, _map, _obs, _observe, _offset_pose, _state


def _moved_segments(T, segments):
    out = []
    for a, b in segments:
        pts = geometry.transform_points(T, np.array([a, b], float))
        out.append((tuple(pts[0]), tuple(pts[1])))
    return out


def test_spin_in_place_widens_the_rotation_bound(rng):
    """A 7° heading error gathered while turning on the spot (2 m of travel, two full turns) is
    refused by the per-metre bound alone and accepted with the per-radian term."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    drift = _offset_pose(true, (0.0, 0.0, math.radians(7)))
    z, ends = _observe(true, ROOM)
    res = {}
    for per_rad in (0.0, 1.0):
        cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, **dict(
            LOOSE, loop_drift_per_m=0.05, loop_drift_m=0.2, loop_drift_deg=2.0,
            loop_drift_deg_per_m=0.25, loop_drift_deg_per_rad=per_rad))
        closer = LoopCloser(cfg)
        state = _state(drift[None], means, extents)
        closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(0.0), rng)
        closer.correct(None, state, np.array([2.0, 0.0, 0.0]), LandmarkObservations.empty(1.0), rng)
        for k in range(8):                                  # 8 × 1.6 rad ≈ two turns
            closer.correct(None, state, np.array([0.0, 0.0, 1.6 * (-1) ** k]),
                           LandmarkObservations.empty(2.0 + k), rng)
        out = closer.correct(None, state, np.zeros(3), _obs(100.0, z, ends), rng)
        res[per_rad] = (closer.corrections, closer.rejected_drift, out.poses[0])
    assert res[0.0][:2] == (0, 1)
    assert res[1.0][:2] == (1, 0)
    assert abs(geometry.wrap_angle(res[1.0][2][2] - true[2])) < 1e-6


def _revisit(retire: bool, rng, offset=(0.9, -0.6, math.radians(7))):
    """A particle that mapped ROOM long ago (slots 0–5), drifted by ``offset`` and mapped the
    room again from the drifted poses shortly before (slots 6–11), revisits it now."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    drift = _offset_pose(true, offset)
    T_dup = geometry.compose(drift, geometry.inverse(true))      # how the drifted stretch saw ROOM
    d_means, d_ext = _map(_moved_segments(T_dup, ROOM))
    state = _state(drift[None], np.vstack((means, d_means)), np.vstack((extents, d_ext)))
    lm = state.landmarks
    lm.active[:, 6:] = False
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, loop_min_age_s=30.0,
                              loop_retire_duplicates=retire, **LOOSE)
    closer = LoopCloser(cfg)
    closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(0.0), rng)
    closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(80.0), rng)
    lm2 = dataclasses.replace(lm, active=np.ones_like(lm.active), seen=lm.seen.copy())
    lm2.seen[:, 6:] = 3
    state = dataclasses.replace(state, landmarks=lm2)            # the copy appears (t = 80 s)
    closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(95.0), rng)
    z, ends = _observe(true, ROOM)
    out = closer.correct(None, state, np.zeros(3), _obs(100.0, z, ends), rng)
    return closer, state, out, true


def test_a_corrected_revisit_retires_the_drifted_copy(rng):
    closer, state, out, true = _revisit(True, rng)
    assert closer.corrections == 1 and np.allclose(out.poses[0, :2], true[:2], atol=1e-6)
    assert closer.retired == 6
    assert out.landmarks.active[0].tolist() == [True] * 6 + [False] * 6
    # the old map is untouched, and the state handed in is not modified
    for name in ('means', 'covs', 'seen', 'extents'):
        assert np.array_equal(getattr(out.landmarks, name), getattr(state.landmarks, name),
                              equal_nan=True)
    assert state.landmarks.active.all()


def test_without_retirement_the_copy_stays():
    closer, state, out, true = _revisit(False, np.random.default_rng(1))
    assert closer.corrections == 1 and closer.retired == 0
    assert out.landmarks is state.landmarks and out.landmarks.active.all()


def test_no_correction_no_retirement():
    """Already on the old map (no drift): nothing moves, nothing is freed, the same state."""
    closer, state, out, _ = _revisit(True, np.random.default_rng(2), offset=(0.0, 0.0, 0.0))
    assert closer.corrections == 0 and closer.retired == 0
    assert out is state


def test_config_of_the_revisit_fields():
    cfg = load_config(None, ['frontend.loop_retire_duplicates=true',
                             'frontend.loop_drift_deg_per_rad=1.5'])
    assert cfg.frontend.loop_retire_duplicates and cfg.frontend.loop_drift_deg_per_rad == 1.5
    with pytest.raises(ConfigError, match='loop_drift_deg_per_rad'):
        FrontendConfig(loop_drift_deg_per_rad=-1.0)
    with pytest.raises(ConfigError, match='loop_dup_offset_m'):
        FrontendConfig(loop_dup_offset_m=-0.1)


def test_poor_icp_matches_widen_the_drift_bound(rng):
    """A 1.1 m / 7° offset after 2 m of travel is refused by the per-metre bound; the same offset
    with poor ICP matches in the scans since (``poor_matches`` of ``correct``) is accepted, in
    rotation and in the translation the heading error makes over the path."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    drift = _offset_pose(true, (0.9, -0.6, math.radians(7)))
    z, ends = _observe(true, ROOM)
    res = {}
    for per_poor, poor in ((0.0, 3), (8.0, 0), (8.0, 3)):
        cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, **dict(
            LOOSE, loop_drift_per_m=0.05, loop_drift_m=0.2, loop_drift_deg=2.0,
            loop_drift_deg_per_m=0.25, loop_drift_deg_per_poor_match=per_poor))
        closer = LoopCloser(cfg)
        state = _state(drift[None], means, extents)
        closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(0.0), rng)
        closer.correct(None, state, np.array([2.0, 0.0, 0.0]), LandmarkObservations.empty(1.0),
                       rng, poor_matches=poor)
        out = closer.correct(None, state, np.zeros(3), _obs(100.0, z, ends), rng)
        res[per_poor, poor] = (closer.corrections, closer.rejected_drift, out.poses[0])
    assert res[0.0, 3][:2] == (0, 1)           # the allowance is off
    assert res[8.0, 0][:2] == (0, 1)           # no poor match since the landmarks were seen
    assert res[8.0, 3][:2] == (1, 0)
    assert np.allclose(res[8.0, 3][2][:2], true[:2], atol=1e-6)
    assert abs(geometry.wrap_angle(res[8.0, 3][2][2] - true[2])) < 1e-6


def test_poor_matches_before_the_anchor_do_not_count(rng):
    """Only the poor matches after the matched landmarks were last associated widen the bound."""
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True,
                              loop_drift_deg_per_poor_match=8.0)
    closer = LoopCloser(cfg)
    state = _state(np.zeros((1, 3)), *_map(ROOM))
    for k, poor in enumerate((4, 0, 2, 1)):
        closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(float(k)), rng,
                       poor_matches=poor)
    # the matches of the scans leading to the update at the stamp came before the association
    assert closer._poor_since(0.0) == 3 and closer._poor_since(1.0) == 3
    assert closer._poor_since(2.0) == 1 and closer._poor_since(3.0) == 0
    assert closer._poor_since(-math.inf) == 7


def test_poor_match_allowance_must_not_be_negative():
    with pytest.raises(ConfigError, match='loop_drift_deg_per_poor_match'):
        load_config(overrides=['frontend.loop_drift_deg_per_poor_match=-1'])
