"""Duplicate-line merging (filters/landmarks.merge_duplicate_lines, ``filter.landmark_merge_*``)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stsoslam_offline.config import Association, FilterConfig, load_config
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.filters import best_particle_landmarks, make_filter
from stsoslam_offline.filters.landmarks import merge_duplicate_lines, mutable_copy
from stsoslam_offline.types import LandmarkKind, LandmarkSet

from . import toy_world as tw

KW = dict(reach_m=10.0, max_offset_m=0.15, max_angle_rad=math.radians(3.0), max_gap_m=0.5,
          min_seen=2)


def _put(lm, p, slot, rho, alpha, t0, t1, seen=5, sd=(0.01, 0.5), corr=0.0):
    s_r, s_a = sd[0], math.radians(sd[1])
    lm.means[p, slot] = [rho, alpha]
    lm.covs[p, slot] = [[s_r ** 2, corr * s_r * s_a], [corr * s_r * s_a, s_a ** 2]]
    lm.active[p, slot] = True
    lm.kind[p, slot] = int(LandmarkKind.LINE)
    lm.seen[p, slot] = seen
    lm.extents[p, slot] = [t0, t1]


def _scene(P=3):
    """Wall x = 2 (y in [-1, 1]) seen 20 times; its duplicate 8 cm off and 1° turned, stored on
    the other branch (ρ < 0, α + π: the extent flips) and extending it to y = 2; a parallel wall
    1 m behind; a perpendicular wall through the first one's end; a point at the duplicate's
    place. Particle 1 holds the duplicate 0.3 m off (too far); particle 2 far away (out of reach)."""
    lm = LandmarkSet.empty(P, 8)
    for p in range(P):
        _put(lm, p, 0, 2.0, 0.0, -1.0, 1.0, seen=20, corr=0.3)
        off = 0.3 if p == 1 else 0.08
        _put(lm, p, 1, -(2.0 + off), math.pi + math.radians(1.0), -2.0, -0.5, seen=3, sd=(0.05, 2.0))
        _put(lm, p, 2, 3.0, 0.0, -1.0, 1.0)
        _put(lm, p, 3, 1.0, math.pi / 2, 1.0, 3.0)
        lm.means[p, 4] = [2.0, 0.0]
        lm.covs[p, 4] = np.eye(2) * 0.01
        lm.active[p, 4] = True
        lm.kind[p, 4] = int(LandmarkKind.POINT)
        lm.seen[p, 4] = 9
    poses = np.zeros((P, 3))
    poses[2] = [50.0, 50.0, 0.0]
    return lm, poses


@pytest.mark.parametrize('kernel', [True, False])
def test_duplicate_on_the_other_branch_is_merged_spd_and_extents_joined(kernel):
    lm, poses = _scene()
    out = mutable_copy(lm)
    n = merge_duplicate_lines(out, poses, use_kernel=kernel, **KW)
    assert n.tolist() == [1, 0, 0]
    assert out.active[0].tolist() == [True, False, True, True, True, False, False, False]
    # untouched: the other particles, the other walls, the point
    for name in ('means', 'covs', 'active', 'seen', 'extents'):
        a, b = getattr(out, name), getattr(lm, name)
        assert np.array_equal(a[1:], b[1:], equal_nan=True)
        assert np.array_equal(a[0, 2:], b[0, 2:], equal_nan=True)
    m, c = out.means[0, 0], out.covs[0, 0]
    # survivor: the slot seen more often, pulled a little towards the duplicate
    assert out.seen[0, 0] == 23
    assert 2.0 < m[0] < 2.04 and 0.0 < m[1] < math.radians(0.5)
    assert np.allclose(c, c.T) and np.all(np.linalg.eigvalsh(c) > 0)
    # covariance intersection: no more confident than the better of the two inputs
    assert np.linalg.det(c) >= np.linalg.det(lm.covs[0, 0]) * (1 - 1e-9)
    # the extent covers both segments: y from -1 to 2 on the x = 2 wall
    assert out.extents[0, 0, 0] == pytest.approx(-1.0, abs=0.02)
    assert out.extents[0, 0, 1] == pytest.approx(2.0, abs=0.05)


def test_kernel_equals_python_loop_on_random_maps():
    rng = np.random.default_rng(3)
    P, L = 4, 40
    lm = LandmarkSet.empty(P, L)
    for p in range(P):
        for s in range(L):
            a = rng.choice([0.0, math.pi / 2]) + rng.normal(0, 0.03)
            r = rng.choice([-1, 1]) * (rng.integers(1, 6) + rng.normal(0, 0.1))
            t0 = rng.uniform(-4, 3)
            _put(lm, p, s, r, a, t0, t0 + rng.uniform(0.2, 3), seen=int(rng.integers(1, 20)),
                 sd=(rng.uniform(0.005, 0.05), rng.uniform(0.2, 2)), corr=rng.uniform(-0.5, 0.5))
        lm.active[p, rng.integers(0, L, 5)] = False
    poses = rng.normal(0, 2, (P, 3))
    a, b = mutable_copy(lm), mutable_copy(lm)
    na = merge_duplicate_lines(a, poses, use_kernel=True, **KW)
    nb = merge_duplicate_lines(b, poses, use_kernel=False, **KW)
    assert na.tolist() == nb.tolist() and na.sum() > 10
    for name in ('means', 'covs', 'active', 'seen', 'missed', 'extents'):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12, equal_nan=True)
    act = a.active
    assert np.all(np.linalg.eigvalsh(a.covs[act]) > 0)
    assert (act.sum(axis=1) == lm.active.sum(axis=1) - na).all()


def _room_cfg(**kw):
    return FilterConfig(algorithm='stsoslam', association=Association.UNKNOWN,
                        sensor_max_range_m=40.0, sensor_fov_deg=360.0, **kw)


def test_filter_merges_a_drifted_copy_of_a_wall():
    """A particle that mapped a wall twice (the second time 8 cm / 0.1° off over the 32 m wall, as
    a drifted revisit does) holds one landmark for it once one copy is seen again; SPD covariances."""
    run = tw.room_world(seed=5)
    cfg = _room_cfg(landmark_merge_every=1, landmark_merge_reach_m=40.0)
    f = make_filter(cfg, tw.car())
    rng = np.random.default_rng(6)
    state = f.initial_state(5, run.truth[0])
    for u, obs in run.steps[:40]:
        state, _ = f.step(state, u, obs, rng)
    n0 = int(state.landmarks.active.sum(axis=1).max())
    assert n0 == 4
    lm = mutable_copy(state.landmarks)
    for p in range(5):
        k = int(np.flatnonzero(lm.active[p])[0])
        s = int(np.flatnonzero(~lm.active[p])[0])
        lm.means[p, s] = lm.means[p, k] + [0.08, math.radians(0.1)]
        lm.covs[p, s] = lm.covs[p, k] * 4.0
        lm.extents[p, s] = lm.extents[p, k] + 2.0
        lm.active[p, s], lm.kind[p, s], lm.seen[p, s] = True, lm.kind[p, k], 3
    state = dataclasses.replace(state, landmarks=lm)
    assert int(state.landmarks.active.sum(axis=1).min()) == 5
    merged = f.merged
    for u, obs in run.steps[40:80]:
        state, _ = f.step(state, u, obs, rng)
    assert int(state.landmarks.active.sum(axis=1).max()) == 4
    assert f.merged - merged >= 5
    act = state.landmarks.active
    assert np.all(np.linalg.eigvalsh(state.landmarks.covs[act]) > 0)
    assert len(best_particle_landmarks(state)) == 4


def test_a_run_with_nothing_to_merge_is_unchanged():
    """The room's four walls are never duplicates: merging on or off gives the same run, bit for bit."""
    run = tw.room_world(seed=5, T=200)
    outs = []
    for every in (0, 1):
        f = make_filter(_room_cfg(landmark_merge_every=every), tw.car())
        est, state, _ = tw.run_filter(f, run, P=8, seed=6)
        outs.append((est, state))
        if every:
            assert f.merged == 0
    (e0, s0), (e1, s1) = outs
    assert np.array_equal(e0, e1)
    assert np.array_equal(s0.landmarks.means, s1.landmarks.means)
    assert np.array_equal(s0.landmarks.active, s1.landmarks.active)


def test_config_validation():
    with pytest.raises(ConfigError, match='landmark_merge_every'):
        FilterConfig(landmark_merge_every=-1)
    with pytest.raises(ConfigError, match='landmark_merge_offset_m'):
        FilterConfig(landmark_merge_offset_m=0.0)
    cfg = load_config(None, ['filter.landmark_merge_every=5'])
    assert cfg.filter.landmark_merge_every == 5


@pytest.mark.parametrize('kernel', [True, False])
def test_veto_finds_repeats_of_confirmed_landmarks_only(kernel):
    from stsoslam_offline.filters.landmarks import duplicate_of_confirmed
    lm, _ = _scene()
    lm.seen[:, 2] = 1                              # the wall at x = 3: tentative
    kinds = np.full(6, int(LandmarkKind.LINE), np.int8)
    kinds[5] = int(LandmarkKind.POINT)
    pp = np.zeros(6, np.intp)
    # observed segments in the world: x = 2.1 (y 0..2: repeats slot 0, seen on the other branch);
    # x = 2.4 (0.4 m off: a new wall); x = 3 (only a tentative landmark there); x = 2 but y 5..6
    # (beyond the extent + gap); x = 2 rotated by 5°; a point 0.1 m from the confirmed point
    ends = np.array([[[2.1, 0.0], [2.1, 2.0]], [[2.4, 0.0], [2.4, 1.0]], [[3.0, 0.0], [3.0, 1.0]],
                     [[2.0, 5.0], [2.0, 6.0]], [[2.0, 0.0], [2.0 - 2 * math.sin(math.radians(5)),
                                                              2 * math.cos(math.radians(5))]],
                     [[np.nan, np.nan], [np.nan, np.nan]]])
    world = np.array([[-2.1, math.pi], [2.4, 0.0], [3.0, 0.0], [2.0, 0.0],
                      [2.0, math.radians(5)], [2.1, 0.0]])
    dup = duplicate_of_confirmed(lm, pp, kinds, world, ends, max_offset_m=0.15,
                                 max_angle_rad=math.radians(3), max_gap_m=0.5, min_seen=2,
                                 use_kernel=kernel)
    assert dup.tolist() == [True, False, False, False, False, True]


def test_veto_in_the_filter_keeps_fewer_copies_of_the_walls():
    """Walls already mapped (confirmed) and re-observed 0.5 m off with tiny landmark covariances
    (beyond gate_augment) are mapped a second time without the veto (8 landmarks) and mostly
    ignored with it (offset bound 1 m; the pose takes up part of the offset, which moves the
    opposite wall further, so not every repeat is caught)."""
    run = tw.room_world(seed=5)
    counts = []
    for veto in (False, True):
        f = make_filter(_room_cfg(landmark_new_veto=veto, landmark_merge_offset_m=1.0), tw.car())
        rng = np.random.default_rng(6)
        state = f.initial_state(5, run.truth[0])
        for u, obs in run.steps[:40]:
            state, _ = f.step(state, u, obs, rng)
        lm = mutable_copy(state.landmarks)
        act = lm.active & (lm.kind == int(LandmarkKind.LINE))
        # shrink the covariances and move each wall 0.5 m outwards (the room grows: not a rigid motion
        # the pose could absorb)
        lm.covs[act] = np.diag([1e-6, 1e-8])
        lm.means[act, 0] += 0.5 * np.sign(lm.means[act, 0])
        state = dataclasses.replace(state, landmarks=lm)
        for u, obs in run.steps[40:60]:
            state, _ = f.step(state, u, obs, rng)
        counts.append(int(state.landmarks.active.sum(axis=1).max()))
        if veto:
            assert f.vetoed > 0
    assert counts[0] == 8 and counts[1] < counts[0], counts
