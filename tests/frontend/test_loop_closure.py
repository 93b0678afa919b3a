"""Loop closure: registration of observed lines to a particle's old landmarks (synthetic maps)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stsoslam_offline import geometry
from stsoslam_offline.config import FrontendConfig, load_config
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.frontend.loop_closure import (LoopCloser, apply_world_correction,
                                                    register_lines)
from stsoslam_offline.models.observation import LineModel, line_coordinate
from stsoslam_offline.types import FilterState, LandmarkKind, LandmarkObservations, LandmarkSet

MODEL = LineModel()


def _segment_line(a, b):
    """World (ρ ≥ 0, α) and extent [t_min, t_max] of the segment a→b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    alpha = math.atan2(d[1], d[0]) + math.pi / 2
    rho = a[0] * math.cos(alpha) + a[1] * math.sin(alpha)
    if rho < 0:
        rho, alpha = -rho, alpha + math.pi
    m = np.array([rho, geometry.wrap_angle(alpha)])
    t = line_coordinate(m[None], np.stack((a, b)))
    return m, np.array([t.min(), t.max()])


def _map(segments):
    pairs = [_segment_line(a, b) for a, b in segments]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def _observe(pose, segments, max_range=15.0):
    """Observed lines (robot frame) and segment ends of the world segments within range."""
    z, ends = [], []
    for a, b in segments:
        m, _ = _segment_line(a, b)
        mid = 0.5 * (np.asarray(a) + np.asarray(b))
        if np.hypot(*(mid - pose[:2])) > max_range:
            continue
        z.append(MODEL.h(pose, m))
        inv = geometry.inverse(pose)
        ends.append(geometry.transform_points(inv, np.array([a, b], float)))
    return np.array(z), np.array(ends)


ROOM = [((0, 0), (8, 0)), ((8, 0), (8, 6)), ((8, 6), (0, 6)), ((0, 6), (0, 0)),
        ((3, 2), (5, 2)), ((5, 2), (5, 4))]          # a room with a free-standing L-shaped pillar

KW = dict(window_m=3.0, window_rad=math.radians(15), inlier_m=0.1, inlier_rad=math.radians(3),
          extent_gap_m=0.5, min_inliers=3, margin=2, min_spread=0.25, max_hypotheses=400,
          min_correction_m=0.05, min_correction_rad=math.radians(0.5))


# the small test room has a 6-vs-4-inlier runner-up; the run defaults (4 inliers, margin 3) are
# tuned for Intel's scans, so the hook tests use the looser acceptance
LOOSE = dict(loop_min_inliers=3, loop_margin=2, loop_min_inlier_fraction=0.0,
             loop_apply_per_cluster=0, loop_drift_per_m=0.0,      # no drift bound (its own test)
             loop_confirmations=1)                                # applied at once (its own test)


def _offset_pose(true, d):
    """Predicted pose = true pose moved by (dx, dy) and turned by dθ about its position."""
    return np.array([true[0] + d[0], true[1] + d[1], geometry.wrap_angle(true[2] + d[2])])


@pytest.mark.parametrize('offset', [(0.8, -0.5, math.radians(6)), (-1.5, 1.2, math.radians(-12)),
                                    (0.3, 0.2, 0.0)])
def test_registration_recovers_the_offset(offset, rng):
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    z, ends = _observe(true, ROOM)
    pred = _offset_pose(true, offset)
    reg = register_lines(pred, z, ends, means, extents, rng=rng, **KW)
    assert reg.accepted, reg.reason
    corrected = _offset_pose(pred, reg.correction)
    assert np.hypot(*(corrected[:2] - true[:2])) < 1e-6
    assert abs(geometry.wrap_angle(corrected[2] - true[2])) < 1e-6
    assert reg.inliers == len(z)


def test_noisy_observations_give_a_close_correction(rng):
    means, extents = _map(ROOM)
    true = np.array([6.0, 1.5, 2.0])
    z, ends = _observe(true, ROOM)
    z = z + rng.normal(scale=[0.01, math.radians(0.3)], size=z.shape)
    pred = _offset_pose(true, (1.0, 0.7, math.radians(8)))
    reg = register_lines(pred, z, ends, means, extents, rng=rng, **KW)
    assert reg.accepted, reg.reason
    corrected = _offset_pose(pred, reg.correction)
    assert np.hypot(*(corrected[:2] - true[:2])) < 0.05
    assert abs(geometry.wrap_angle(corrected[2] - true[2])) < math.radians(1.0)


def test_corridor_along_its_walls_is_rejected(rng):
    """Two parallel walls fix only the cross-corridor translation: no correction."""
    corridor = [((0, 0), (30, 0)), ((0, 2), (30, 2))]
    means, extents = _map(corridor)
    true = np.array([10.0, 1.0, 0.0])
    z, ends = _observe(true, [((5, 0), (15, 0)), ((5, 2), (15, 2))])
    pred = _offset_pose(true, (1.0, 0.4, math.radians(3)))
    reg = register_lines(pred, z, ends, means, extents, rng=rng, **dict(KW, min_inliers=2))
    assert not reg.accepted


def test_identical_rooms_side_by_side_are_ambiguous(rng):
    """The same room twice, 2.5 m apart: both registrations fit equally well → rejected."""
    room_b = [(tuple(np.add(a, (2.5, 0))), tuple(np.add(b, (2.5, 0)))) for a, b in ROOM]
    small = [((0, 0), (2, 0)), ((2, 0), (2, 1.5)), ((0, 1.5), (0, 0)), ((0, 1.5), (1.0, 1.5))]
    room_b = [(tuple(np.add(a, (2.5, 0))), tuple(np.add(b, (2.5, 0)))) for a, b in small]
    means, extents = _map(small + room_b)
    true = np.array([1.0, 0.7, 0.0])
    z, ends = _observe(true, small)
    pred = _offset_pose(true, (1.2, 0.0, 0.0))               # halfway between the two copies
    reg = register_lines(pred, z, ends, means, extents, rng=rng, **KW)
    assert not reg.accepted
    assert reg.reason == 'ambiguous'


def test_collinear_wall_of_another_room_does_not_count(rng):
    """A wall collinear with an observed one but elsewhere along it is excluded by its extent."""
    # the map holds only a far collinear copy of the observed long wall, plus the two short walls
    mapped = [((20, 0), (28, 0)), ((8, 0), (8, 6)), ((0, 6), (0, 0))]
    means, extents = _map(mapped)
    true = np.array([4.0, 3.0, 0.0])
    observed = [((0, 0), (8, 0)), ((8, 0), (8, 6)), ((0, 6), (0, 0))]
    z, ends = _observe(true, observed)
    pred = _offset_pose(true, (0.5, 0.6, 0.0))
    reg = register_lines(pred, z, ends, means, extents, rng=rng, **KW)
    # without the extent check the far wall would make a third inlier fixing y; with it, the two
    # vertical walls fix only x: rejected
    assert not reg.accepted
    reg_no_ext = register_lines(pred, z, ends, means, extents, rng=rng,
                                **dict(KW, extent_gap_m=100.0))
    assert reg_no_ext.accepted


def _state(poses, means, extents, seen=10):
    P, L = poses.shape[0], means.shape[0]
    lm = LandmarkSet.empty(P, L)
    lm.means[:] = means[None]
    lm.extents[:] = extents[None]
    lm.active[:] = True
    lm.kind[:] = int(LandmarkKind.LINE)
    lm.seen[:] = seen
    lm.covs[:] = np.eye(2) * 1e-4
    return FilterState(poses.copy(), np.zeros((P, 3, 3)), np.full(P, -math.log(P)), lm,
                       pose_sqrt=np.zeros((P, 3, 3)))


def _obs(stamp, z, ends):
    M = z.shape[0]
    R = np.tile(np.diag([0.02 ** 2, math.radians(0.5) ** 2]), (M, 1, 1))
    return LandmarkObservations(stamp, z, R, np.full(M, int(LandmarkKind.LINE), np.int8),
                                np.full(M, -1, np.int64), ends)


def test_loop_closer_moves_only_drifted_particles(rng):
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    u = np.array([0.3, 0.0, 0.05])
    prev_true = geometry.compose(true, geometry.inverse(u))
    drift = geometry.compose(np.array([[0.9, -0.6, math.radians(7)]]), prev_true[None])[0]
    poses = np.stack((drift, prev_true, drift))
    state = _state(poses, means, extents)
    z, ends = _observe(true, ROOM)
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, loop_min_age_s=30.0, **LOOSE)
    closer = LoopCloser(cfg)
    out = closer.correct(None, state, u, _obs(100.0, z, ends), rng)
    pred = geometry.compose(out.poses, u[None])
    assert np.allclose(pred[[0, 2], :2], true[:2], atol=1e-6)
    assert np.allclose(geometry.wrap_angle(pred[[0, 2], 2] - true[2]), 0.0, atol=1e-6)
    assert np.array_equal(out.poses[1], state.poses[1])       # already right: untouched
    assert closer.corrections == 2
    assert out.landmarks is state.landmarks and out.log_weights is state.log_weights


def test_recently_seen_landmarks_are_not_loop_candidates(rng):
    """Landmarks associated in the last loop_min_age_s are the filter's business, not ours."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    u = np.zeros(3)
    drift = _offset_pose(true, (0.9, -0.6, math.radians(7)))
    state = _state(drift[None], means, extents)
    z, ends = _observe(true, ROOM)
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, loop_min_age_s=30.0, **LOOSE)
    closer = LoopCloser(cfg)
    closer.correct(None, state, u, LandmarkObservations.empty(100.0), rng)   # first call at t=100
    seen_state = dataclasses.replace(state, landmarks=dataclasses.replace(
        state.landmarks, seen=state.landmarks.seen + 1))          # the filter associated them all
    out = closer.correct(None, seen_state, u, _obs(110.0, z, ends), rng)
    assert np.array_equal(out.poses, seen_state.poses)
    out = closer.correct(None, out, u, _obs(141.0, z, ends), rng)   # 31 s after: old again
    assert np.allclose(out.poses[0, :2], true[:2], atol=1e-6)


def test_world_correction_commutes_with_deferred_prediction():
    """T ⊕ compose(base, u) == compose(T ⊕ base, u): the pending controls stay valid."""
    base = np.array([[1.0, 2.0, 0.4], [-3.0, 0.5, -2.0]])
    u = np.array([0.7, -0.1, 0.2])
    poses = geometry.compose(base, u[None])
    lm = LandmarkSet.empty(2, 4)
    st = FilterState(poses, np.full((2, 3, 3), np.nan), np.log([0.5, 0.5]), lm,
                     pose_sqrt=np.zeros((2, 3, 3)), pending=('u',), base_poses=base)
    T = np.array([[0.5, -0.3, 0.1], [0.0, 0.0, 0.0]])
    out = apply_world_correction(st, T, np.array([True, False]))
    assert np.allclose(geometry.compose(out.base_poses, u[None]), out.poses)
    assert np.allclose(out.poses[1], poses[1]) and np.allclose(out.base_poses[1], base[1])
    assert not np.allclose(out.poses[0], poses[0])


def test_loop_config_validation():
    assert load_config(overrides=['frontend.loop_closure=true']).frontend.loop_closure
    with pytest.raises(ConfigError, match='loop_window_m'):
        load_config(overrides=['frontend.loop_window_m=0'])


def _two_drifted_particles_seen_at_90s(rng, distinct_seen: bool = False):
    """Two particles at the same drifted pose over the ROOM map, and a loop closer that saw
    them at t = 90 s (an empty update); ``distinct_seen`` gives particle 0 other seen counts.

    Returns (true pose, drifted pose, state, closer, observed lines z, their ends)."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    drift = _offset_pose(true, (0.9, -0.6, math.radians(7)))
    state = _state(np.stack((drift, drift)), means, extents)
    if distinct_seen:
        state.landmarks.seen[0] = np.arange(10, 10 + means.shape[0])    # particles tell apart
    z, ends = _observe(true, ROOM)
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, loop_min_age_s=30.0, **LOOSE)
    closer = LoopCloser(cfg)
    closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(90.0), rng)
    return true, drift, state, closer, z, ends


def test_bookkeeping_follows_particles_through_resampling(rng):
    """Last-associated stamps travel with a particle when resampling reorders particles."""
    true, drift, state, closer, z, ends = _two_drifted_particles_seen_at_90s(rng, distinct_seen=True)
    lm = state.landmarks
    seen = lm.seen.copy()
    seen[1] += 1                                   # the filter associated particle 1's landmarks
    lm = dataclasses.replace(lm, seen=seen).take(np.array([1, 0]))   # ... then resampled: swap
    out = closer.correct(None, dataclasses.replace(state, landmarks=lm), np.zeros(3),
                         _obs(100.0, z, ends), rng)
    assert np.array_equal(out.poses[0], drift)                      # its landmarks are recent
    assert np.allclose(out.poses[1, :2], true[:2], atol=1e-6)       # old ones: loop closed


def test_inlier_fraction_counts_lines_with_candidates(rng):
    """A spurious line near a mapped wall direction lowers the inlier share (6 of 7)."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    z, ends = _observe(true, ROOM)
    zs, es = _observe(true, [((0, 1.0), (8, 1.0))])        # no such wall in the map
    z, ends = np.vstack((z, zs)), np.concatenate((ends, es))
    pred = _offset_pose(true, (0.8, -0.5, math.radians(6)))
    ok = register_lines(pred, z, ends, means, extents, rng=rng, **dict(KW, min_inlier_fraction=0.8))
    assert ok.accepted and ok.inliers == 6
    strict = register_lines(pred, z, ends, means, extents, rng=rng,
                            **dict(KW, min_inlier_fraction=0.9))
    assert not strict.accepted and strict.reason == 'too few inliers'


def test_particles_sharing_old_landmarks_register_once(rng):
    """Descendants of one ancestor hold the same old landmarks: one registration serves all."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    u = np.array([0.3, 0.0, 0.05])
    prev_true = geometry.compose(true, geometry.inverse(u))
    base = geometry.compose(np.array([[0.9, -0.6, math.radians(7)]]), prev_true[None])[0]
    # four descendants with slightly different poses (the proposal's noise), same map
    poses = base[None] + np.array([[0, 0, 0], [0.03, -0.02, 0.004], [-0.02, 0.04, -0.003],
                                   [0.01, 0.01, 0.002]])
    state = _state(poses, means, extents)
    z, ends = _observe(true, ROOM)
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, **LOOSE)
    closer = LoopCloser(cfg)
    out = closer.correct(None, state, u, _obs(100.0, z, ends), rng)
    assert closer.checks == 1 and closer.corrections == 4
    pred = geometry.compose(out.poses, u[None])
    assert np.allclose(pred[:, :2], true[:2], atol=1e-6)
    # a particle with a different map (one landmark moved) is registered on its own
    state.landmarks.means[3, 0, 0] += 0.01
    closer2 = LoopCloser(cfg)
    closer2.correct(None, state, u, _obs(100.0, z, ends), rng)
    assert closer2.checks == 2
    assert len(closer.events) == 4 and all(e.update == 0 for e in closer.events)
    # loop_apply_per_cluster=1: one member moves per accepted registration; the rest keep the
    # uncorrected hypothesis
    state.landmarks.means[3, 0, 0] -= 0.01
    one = LoopCloser(dataclasses.replace(cfg, loop_apply_per_cluster=1))
    out = one.correct(None, state, u, _obs(100.0, z, ends), rng)
    assert one.checks == 1 and one.corrections == 1
    assert int((np.abs(out.poses - state.poses).sum(axis=1) > 0).sum()) == 1


def _drifted_path(n=101, length=20.0, heading_drift=math.radians(6.0)):
    """True path: straight along x; the estimate's heading error grows linearly to heading_drift."""
    s = np.linspace(0.0, length, n)
    true = np.stack((s, np.zeros(n), np.zeros(n)), axis=-1)
    err = np.linspace(0.0, heading_drift, n)
    est = np.zeros_like(true)
    step = length / (n - 1)
    for i in range(1, n):
        th = err[i - 1]
        est[i, :2] = est[i - 1, :2] + step * np.array([math.cos(th), math.sin(th)])
    est[:, 2] = err
    return true, est


def _event_for(est, true, k, anchor_stamp, particle=0):
    """The LoopEvent a registration would log when update k's prediction is moved onto truth."""
    from stsoslam_offline.frontend.loop_closure import LoopEvent
    pred, target = est[k - 1], true[k - 1]              # zero motion u between k-1 and k
    c = np.array([target[0] - pred[0], target[1] - pred[1], geometry.wrap_angle(target[2] - pred[2])])
    return LoopEvent(k, particle, pred[:2].copy(), c, anchor_stamp)


def test_smoothing_spreads_the_jump_and_lands_on_the_correction():
    from stsoslam_offline.frontend.loop_closure import smooth_path
    true, est = _drifted_path()
    n = est.shape[0]
    path = np.vstack((est, true[-1:]))                   # the filter's pose after the correction
    stamps = np.arange(n + 1, dtype=float)
    ev = _event_for(est, true, n, anchor_stamp=0.0)
    out = smooth_path(path, np.zeros(n + 1, np.intp), [ev], stamps)
    assert np.allclose(out[n - 1], true[n - 1], atol=1e-9)          # full correction at the end
    assert np.allclose(out[0], est[0]) and np.allclose(out[n], path[n])
    err_before = np.hypot(*(est[:, :2] - true[:, :2]).T)
    err_after = np.hypot(*(out[:n, :2] - true[:, :2]).T)
    assert err_before.max() > 1.0                         # ~2 m of drift at the end ...
    assert err_after.max() < 0.1 * err_before.max()       # ... spread: every pose much closer
    # the smoothed steps stay as long as the odometry's (no stretching)
    d_out = np.hypot(*np.diff(out[:n, :2], axis=0).T)
    assert np.allclose(d_out, 0.2, atol=0.01)


def test_smoothing_ignores_other_particles_and_respects_the_anchor():
    from stsoslam_offline.frontend.loop_closure import smooth_path
    true, est = _drifted_path()
    n = est.shape[0]
    path = np.vstack((est, true[-1:]))
    stamps = np.arange(n + 1, dtype=float)
    lineage = np.zeros(n + 1, np.intp)
    other = _event_for(est, true, n, 0.0, particle=1)
    assert np.array_equal(smooth_path(path, lineage, [other], stamps), path)
    ev = _event_for(est, true, n, anchor_stamp=50.0)       # landmarks last seen at update 50
    out = smooth_path(path, lineage, [ev], stamps)
    assert np.array_equal(out[:50], path[:50])             # before the anchor: untouched
    assert np.allclose(out[n - 1], true[n - 1], atol=1e-9)


def test_drift_bound_rejects_jumps_larger_than_the_travel_allows(rng):
    """A 1.1 m / 7° correction after 2 m of travel is a look-alike place; after 40 m, drift."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    drift = _offset_pose(true, (0.9, -0.6, math.radians(7)))
    z, ends = _observe(true, ROOM)
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, **dict(
        LOOSE, loop_drift_per_m=0.05, loop_drift_m=0.2, loop_drift_deg=2.0,
        loop_drift_deg_per_m=0.25))
    results = {}
    for travel in (2.0, 40.0):
        closer = LoopCloser(cfg)
        state = _state(drift[None], means, extents)
        # the landmarks' line: mapped at the start, then `travel` metres of odometry elsewhere
        closer.correct(None, state, np.zeros(3), LandmarkObservations.empty(0.0), rng)
        closer.correct(None, state, np.array([travel, 0.0, 0.0]),
                       LandmarkObservations.empty(50.0), rng)
        out = closer.correct(None, state, np.zeros(3), _obs(100.0, z, ends), rng)
        results[travel] = (closer.corrections, closer.rejected_drift, out.poses[0])
    assert results[2.0][:2] == (0, 1)
    assert results[40.0][:2] == (1, 0)
    assert np.allclose(results[40.0][2][:2], true[:2], atol=1e-6)


def test_confirmation_waits_for_a_repeated_registration(rng):
    """loop_confirmations=2: the first accepted registration is remembered, the repeat applied."""
    means, extents = _map(ROOM)
    true = np.array([2.0, 4.0, 0.3])
    drift = _offset_pose(true, (0.9, -0.6, math.radians(7)))
    z, ends = _observe(true, ROOM)
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True,
                              **dict(LOOSE, loop_confirmations=2, loop_confirm_updates=3))
    closer = LoopCloser(cfg)
    state = _state(drift[None], means, extents)
    out = closer.correct(None, state, np.zeros(3), _obs(100.0, z, ends), rng)
    assert np.array_equal(out.poses, state.poses) and closer.unconfirmed == 1
    out = closer.correct(None, state, np.zeros(3), _obs(101.0, z, ends), rng)
    assert np.allclose(out.poses[0, :2], true[:2], atol=1e-6) and closer.corrections == 1
    # a different correction does not confirm an old one
    other = LoopCloser(cfg)
    other.correct(None, state, np.zeros(3), _obs(100.0, z, ends), rng)
    state2 = _state(_offset_pose(true, (-0.8, 0.7, math.radians(-5)))[None], means, extents)
    out = other.correct(None, state2, np.zeros(3), _obs(101.0, z, ends), rng)
    assert np.array_equal(out.poses, state2.poses) and other.unconfirmed == 2


def test_told_parents_replace_the_inference(rng):
    """after_step(parents) gives the exact ancestry: a swap is followed without guessing."""
    true, drift, state, closer, z, ends = _two_drifted_particles_seen_at_90s(rng)
    lm = state.landmarks
    seen = lm.seen.copy()
    seen[1] += 1                                   # particle 1 associated all its landmarks ...
    lm = dataclasses.replace(lm, seen=seen).take(np.array([1, 1]))   # ... and was copied twice
    closer.after_step(np.array([1, 1]))
    out = closer.correct(None, dataclasses.replace(state, landmarks=lm), np.zeros(3),
                         _obs(100.0, z, ends), rng)
    assert np.array_equal(out.poses, state.poses)   # both descend from 1: landmarks are recent



def test_wrap_half_is_the_floored_modulo_bit_for_bit():
    """``_wrap_half``'s modulo-free paths give ``(a + pi/2) % pi - pi/2`` exactly, incl. the
    branch edges, signed zeros, non-finite values and large angles."""
    from stsoslam_offline.frontend.loop_closure import _wrap_half
    h = 0.5 * np.pi
    rng = np.random.default_rng(7)
    edges = np.array([0.0, -0.0, h, -h, np.pi, -np.pi, 2 * np.pi, -2 * np.pi, 1.5 * np.pi,
                      -1.5 * np.pi, np.nextafter(h, 0), np.nextafter(-h, 0),
                      np.nextafter(1.5 * np.pi, 0), np.nextafter(-2.5 * np.pi, 0), -2.5 * np.pi])
    cases = [rng.normal(0, s, 2000) for s in (0.2, 1.0, 3.0, 20.0)]
    cases += [np.concatenate([rng.normal(0, 0.2, 1000), edges]),
              np.concatenate([rng.uniform(-2.5 * np.pi, 1.5 * np.pi, 1000), edges]),
              np.concatenate([rng.normal(0, 0.2, 1000), [np.nan, np.inf]]),
              rng.normal(0, 0.2, (30, 5, 40)), edges]
    with np.errstate(invalid='ignore'):
        for a in cases:
            assert _wrap_half(a).tobytes() == ((a + h) % np.pi - h).tobytes()
