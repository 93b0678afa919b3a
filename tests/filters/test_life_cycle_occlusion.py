"""The occlusion-aware landmark life cycle (``filter.landmark_occlusion``, issue 6): the scan's
beam towards a landmark expected in view decides whether its not being associated is a miss —
an occluded landmark is never pruned, a duplicate in view that keeps losing the association is,
within cap + prune_missed views even when confirmed, a free-space violation counts (with its
weight, and a no-return too) — and the compiled kernel gives the numpy reference's scores and
pruning exactly."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.filters import association_kernels as ak
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.framework import beam_evidence
from stsoslam_offline.filters.landmarks import mutable_copy
from stsoslam_offline.models.motion import OdometryModel
from stsoslam_offline.types import LandmarkKind, LandmarkSet, ScanBeams

from .test_association_fast import _scene

AMIN, INC, N = -math.pi / 2, math.radians(1.0), 181          # a 180° scanner, 1° beams
RMAX = 30.0


def _filter(kernels='numpy', **kw):
    # the rule's unit settings (the defaults are hit weight 5, cap 50 since session 8)
    # (and 8 m since session 9: the scenes reach further, so the unit filter has no cap)
    kw = {'num_particles': 1, 'sensor_max_range_m': 20.0, 'sensor_fov_deg': 180.0,
          'landmark_occlusion_cap': 5, 'landmark_occlusion_hit_weight': 1,
          'landmark_occlusion_max_range_m': None, **kw}
    cfg = FilterConfig(landmark_occlusion=True, kernels=kernels, **kw)
    return make_filter(cfg, OdometryModel())


def _beam(x, y, pose=(0.0, 0.0, 0.0)):
    """The index of the beam towards world (x, y) from ``pose`` (sensor = robot)."""
    a = math.atan2(y - pose[1], x - pose[0]) - pose[2]
    return int(math.floor((a - AMIN) / INC + 0.5))


def _points_scene(points, seen, missed):
    lm = LandmarkSet.empty(1, 8)
    for s, (x, y) in enumerate(points):
        lm.means[0, s] = (x, y)
        lm.kind[0, s] = LandmarkKind.POINT
        lm.active[0, s] = True
        lm.covs[0, s] = np.eye(2) * 0.01
        lm.seen[0, s] = seen[s]
        lm.missed[0, s] = missed[s]
    return lm


def _run(filt, lm, beams, hits=(), steps=1):
    """``steps`` life-cycle calls at the origin; the slots ``hits`` associated each time.
    Returns the (steps + 1, L) scores and active flags after each call (row 0: before)."""
    poses = np.zeros((1, 3))
    M = max(len(hits), 1)
    has = np.zeros((1, M), bool)
    slot = np.zeros((1, M), np.int64)
    for j, s in enumerate(hits):
        has[0, j], slot[0, j] = True, s
    scores, act = [lm.missed[0].copy()], [lm.active[0].copy()]
    for _ in range(steps):
        filt._life_cycle(lm, poses, has, slot, beams)
        scores.append(lm.missed[0].copy())
        act.append(lm.active[0].copy())
    return np.array(scores), np.array(act)


# the scene: 0 occluded (a box at 3 m in front of it), 1 a duplicate in view (the beam returns
# at its distance), 2 free space behind it (the beam returns at 12 m), 3 its associated twin,
# 4 behind the scanner (out of view), 5 free space with no return at all
PTS = [(6.0, 0.0), (4.0, 3.0), (4.0, -3.0), (4.05, 3.0), (-3.0, 0.5), (3.0, 1.0)]


def _beams():
    r = np.full(N, 8.0)
    r[_beam(6.0, 0.0)] = 3.0
    r[_beam(4.0, 3.0)] = 5.0
    r[_beam(4.0, -3.0)] = 12.0
    r[_beam(3.0, 1.0)] = RMAX                     # no return
    return ScanBeams(r, AMIN, INC, 0.1, RMAX, np.zeros(3))


@pytest.mark.parametrize('kernels', ['numpy', 'numba'])
def test_an_occluded_landmark_is_never_pruned_a_duplicate_in_view_is(kernels):
    filt = _filter(kernels)
    cap, need = filt.cfg.landmark_occlusion_cap, filt.cfg.landmark_prune_missed
    # a long history: confirmed, the score at its floor
    lm = _points_scene(PTS, seen=[90] * 6, missed=[-cap] * 6)
    scores, act = _run(filt, lm, _beams(), hits=[3], steps=60)
    assert act[:, 0].all() and (scores[:, 0] == -cap).all()         # occluded: no evidence
    assert act[:, 4].all() and (scores[:, 4] == -cap).all()         # out of view
    assert act[:, 3].all() and (scores[:, 3] == -cap).all()         # the twin that wins
    # the duplicate: one miss per view, pruned after exactly cap + prune_missed views
    k = cap + need
    assert act[:k, 1].all() and not act[k:, 1].any()
    np.testing.assert_array_equal(scores[:k + 1, 1], np.arange(-cap, need + 1))


@pytest.mark.parametrize('kernels', ['numpy', 'numba'])
def test_free_space_violations_count_with_their_weight_no_return_too(kernels):
    filt = _filter(kernels, landmark_occlusion_free_weight=2, landmark_occlusion_cap=0)
    lm = _points_scene(PTS, seen=[90] * 6, missed=[0] * 6)
    scores, act = _run(filt, lm, _beams(), hits=[3], steps=5)
    for s in (2, 5):                               # beam beyond it; no return
        np.testing.assert_array_equal(scores[:4, s], [0, 2, 4, 6])
        assert act[:3, s].all() and not act[3:, s].any()           # 6 >= 5 at the third view
    np.testing.assert_array_equal(scores[:, 1], [0, 1, 2, 3, 4, 5])  # a return there: weight 1
    assert not act[5, 1] and act[4, 1]


@pytest.mark.parametrize('kernels', ['numpy', 'numba'])
def test_association_lowers_the_score_to_the_clamp(kernels):
    filt = _filter(kernels, landmark_occlusion_cap=3)
    lm = _points_scene(PTS, seen=[1] * 6, missed=[4] * 6)
    scores, act = _run(filt, lm, _beams(), hits=[1, 2], steps=10)
    # hit each time: 4, 3, ..., -3 and no lower, never pruned though in view
    np.testing.assert_array_equal(scores[:, 1], [4, 3, 2, 1, 0, -1, -2, -3, -3, -3, -3])
    assert act[:, 1].all() and act[:, 2].all()


def test_line_landmarks_use_the_extent_midpoint_occluded_or_missed():
    # the wall y = 2 (ρ = 2, α = π/2), extent t ∈ [-5, -1] along (−sin α, cos α) = (−1, 0):
    # the stretch x ∈ [1, 5], midpoint (3, 2) at 3.61 m
    for r_mid, expect_miss in [(3.6, True), (2.0, False), (9.0, True)]:
        for kernels in ('numpy', 'numba'):
            filt = _filter(kernels, landmark_occlusion_cap=0)
            lm = LandmarkSet.empty(1, 4)
            lm.means[0, 0] = (2.0, math.pi / 2)
            lm.kind[0, 0] = LandmarkKind.LINE
            lm.active[0, 0] = True
            lm.covs[0, 0] = np.eye(2) * 1e-3
            lm.extents[0, 0] = (-5.0, -1.0)
            lm.seen[0, 0] = 50
            r = np.full(N, 8.0)
            r[_beam(3.0, 2.0)] = r_mid
            scores, _ = _run(filt, lm, ScanBeams(r, AMIN, INC, 0.1, RMAX, np.zeros(3)), steps=1)
            assert scores[1, 0] == (1 if expect_miss else 0), (r_mid, kernels)


def test_the_sensor_pose_in_the_robot_frame_is_used():
    # the scanner 1 m ahead of the robot, turned by 90°: the robot at the origin heading 0 has
    # its sensor at (1, 0) heading +90°; a point at (1, 4) is straight ahead of the sensor, 4 m
    for kernels in ('numpy', 'numba'):
        filt = _filter(kernels, landmark_occlusion_cap=0, sensor_fov_deg=360.0)
        lm = _points_scene([(1.0, 4.0)], seen=[50], missed=[0])
        r = np.full(N, 8.0)
        r[90] = 2.0                                 # the sensor's 0° beam: a box at 2 m
        sp = np.array([1.0, 0.0, math.pi / 2])
        scores, _ = _run(filt, lm, ScanBeams(r, AMIN, INC, 0.1, RMAX, sp), steps=1)
        assert scores[1, 0] == 0                   # occluded
        r[90] = 4.1
        scores, _ = _run(filt, lm, ScanBeams(r, AMIN, INC, 0.1, RMAX, sp), steps=1)
        assert scores[1, 0] == 1                   # a return at its distance


def test_without_beams_the_old_rule_keeps_confirmed_landmarks():
    filt = _filter('numpy')
    lm = _points_scene(PTS, seen=[90] * 6, missed=[0] * 6)
    scores, act = _run(filt, lm, None, hits=[3], steps=200)
    assert act[:, :6].all()                        # confirmed: never pruned by the old rule
    assert scores[-1, 1] == 200 and scores[-1, 0] == 200     # every view in range is a miss


def test_beam_evidence_numpy_equals_kernel_on_random_points():
    rng = np.random.default_rng(3)
    K = 4000
    r = rng.uniform(0.0, 40.0, N)
    r[rng.random(N) < 0.1] = np.nan
    r[rng.random(N) < 0.1] = np.inf
    r[rng.random(N) < 0.05] = 0.05                 # below range_min
    beams = ScanBeams(r, AMIN, INC, 0.1, RMAX, np.zeros(3))
    qx, qy = rng.uniform(-35, 35, K), rng.uniform(-35, 35, K)
    qx[:5] = np.nan
    xs, ys, ts = rng.normal(0, 1, K), rng.normal(0, 1, K), rng.uniform(-4, 4, K)
    code = beam_evidence(qx, qy, xs, ys, ts, beams, 0.3)
    ref = np.array([ak.beam_evidence(qx[k], qy[k], xs[k], ys[k], ts[k], r, AMIN, INC, 0.1, RMAX, 0.3)
                    for k in range(K)])
    np.testing.assert_array_equal(code, ref)
    assert set(np.unique(code)) == {0, 1, 2}


@pytest.mark.parametrize('fov_deg, explained', [(180.0, False), (360.0, False), (180.0, True),
                                               (360.0, True)])
def test_numba_occlusion_life_cycle_equals_numpy_on_random_scenes(fov_deg, explained):
    rng = np.random.default_rng(int(fov_deg) + 7 + explained)
    cfg = FilterConfig(num_particles=12, sensor_max_range_m=12.0, sensor_fov_deg=fov_deg,
                       landmark_occlusion_explained=explained,
                       landmark_occlusion=True, landmark_occlusion_free_weight=2,
                       landmark_occlusion_surface_weight=3, landmark_occlusion_hit_weight=2,
                       landmark_occlusion_cap=5,
                       landmark_occlusion_min_incidence_deg=15.0 if fov_deg < 360 else 0.0,
                       landmark_occlusion_margin_m=1.0 if explained else 0.5, kernels='numpy')
    f_np = make_filter(cfg, OdometryModel())
    f_nb = make_filter(dataclasses.replace(cfg, kernels='numba'), OdometryModel())
    moved_up = moved_down = pruned = 0
    for trial in range(12):
        xbar, lm, obs = _scene(rng)
        lm.seen[:] = rng.integers(0, 40, lm.seen.shape)
        lm.missed[:] = rng.integers(-5, 5, lm.missed.shape)
        lm.active[:, -3:] = False
        P, M = 12, obs.count
        has = rng.random((P, M)) < 0.5
        slot = np.where(has, rng.integers(0, lm.capacity - 3, (P, M)), 0)
        r = rng.uniform(0.5, 14.0, 360)
        r[rng.random(360) < 0.1] = np.nan
        r[rng.random(360) < 0.1] = 25.0            # no return
        beams = ScanBeams(r, -math.pi, math.radians(1.0), 0.1, 25.0,
                          np.array([rng.normal(0, 0.2), rng.normal(0, 0.1), rng.normal(0, 0.1)]))
        out = []
        for f in (f_np, f_nb):
            lmc = mutable_copy(lm)
            f._life_cycle(lmc, xbar, has, slot, beams)
            out.append(lmc)
        for name in ('missed', 'active', 'seen', 'means'):
            np.testing.assert_array_equal(getattr(out[1], name), getattr(out[0], name))
        d = out[0].missed - lm.missed
        moved_up += int((d > 0).sum())
        moved_down += int((d < 0).sum())
        pruned += int((out[0].active != lm.active).sum())
    assert moved_up > 30 and moved_down > 30 and pruned > 5


def test_config_checks_the_occlusion_fields():
    with pytest.raises(ConfigError, match='margin'):
        FilterConfig(landmark_occlusion_margin_m=0.0)
    with pytest.raises(ConfigError, match='cap'):
        FilterConfig(landmark_occlusion_cap=-1)


@pytest.mark.parametrize('kernels', ['numpy', 'numba'])
def test_a_grazing_beam_gives_no_evidence_and_the_surface_weight_applies(kernels):
    # the wall x = 4 (ρ = 4, α = 0), extent t ∈ [1, 3]: midpoint (4, 2), met at 63° by the
    # beam; the wall y = 1 (ρ = 1, α = π/2), extent t ∈ [-9, -7]: midpoint (8, 1), met at 7°
    lm = LandmarkSet.empty(1, 4)
    for s, (m, ext) in enumerate([((4.0, 0.0), (1.0, 3.0)), ((1.0, math.pi / 2), (-9.0, -7.0))]):
        lm.means[0, s] = m
        lm.kind[0, s] = LandmarkKind.LINE
        lm.active[0, s] = True
        lm.covs[0, s] = np.eye(2) * 1e-3
        lm.extents[0, s] = ext
        lm.seen[0, s] = 50
    r = np.full(N, 20.0)
    r[_beam(4.0, 2.0)] = math.hypot(4.0, 2.0)
    r[_beam(8.0, 1.0)] = math.hypot(8.0, 1.0)
    beams = ScanBeams(r, AMIN, INC, 0.1, RMAX, np.zeros(3))
    for min_inc, surf, expect in [(0.0, 1, [1, 1]), (20.0, 1, [1, 0]), (20.0, 3, [3, 0]),
                                  (70.0, 1, [0, 0]), (0.0, 0, [0, 0])]:
        filt = _filter(kernels, landmark_occlusion_cap=0, landmark_occlusion_min_incidence_deg=min_inc,
                       landmark_occlusion_surface_weight=surf)
        lmc = mutable_copy(lm)
        scores, _ = _run(filt, lmc, beams, steps=1)
        assert list(scores[1, :2]) == expect, (min_inc, surf)


@pytest.mark.parametrize('kernels', ['numpy', 'numba'])
def test_explained_mode_counts_a_miss_only_when_a_twin_won_the_return(kernels):
    # slot 1 (4, 3) and its twin slot 3 (4.05, 3.0) share the beam that returns at 5 m: the
    # return lies on slot 3, associated this step, so slot 1 lost to it; slot 2's beam passes it
    # and returns at 12 m on nothing associated; slot 5's beam has no return
    filt = _filter(kernels, landmark_occlusion_explained=True, landmark_occlusion_cap=0)
    lm = _points_scene(PTS, seen=[90] * 6, missed=[0] * 6)
    scores, act = _run(filt, lm, _beams(), hits=[3], steps=3)
    np.testing.assert_array_equal(scores[:, 1], [0, 1, 2, 3])
    assert (scores[:, [0, 2, 4, 5]] == 0).all() and act[:, [0, 2, 4, 5]].all()
    # the same return explained by an associated line: the wall y = 3 through the return
    lm = _points_scene(PTS, seen=[90] * 6, missed=[0] * 6)
    lm.active[0, 3] = False
    lm.means[0, 6] = (3.0, math.pi / 2)
    lm.kind[0, 6] = LandmarkKind.LINE
    lm.active[0, 6] = True
    lm.extents[0, 6] = (-5.0, -3.5)                 # x ∈ [3.5, 5]
    lm.seen[0, 6] = 90
    scores, _ = _run(filt, lm, _beams(), hits=[6], steps=1)
    assert scores[1, 1] == 1 and scores[1, 2] == 0
    lm.extents[0, 6] = (-2.0, -1.0)                 # x ∈ [1, 2]: the return is off its extent
    lm.missed[0] = 0
    scores, _ = _run(filt, lm, _beams(), hits=[6], steps=1)
    assert scores[1, 1] == 0


@pytest.mark.parametrize('kernels', ['numpy', 'numba'])
def test_landmarks_beyond_the_occlusion_range_give_no_evidence(kernels):
    # 2 (free space behind it) is 5.0 m away, 1 (a return at it) 5.0 m, 5 (no return) 3.2 m
    filt = _filter(kernels, landmark_occlusion_cap=0, landmark_occlusion_max_range_m=4.0)
    lm = _points_scene(PTS, seen=[90] * 6, missed=[0] * 6)
    scores, act = _run(filt, lm, _beams(), hits=[3], steps=6)
    assert (scores[:, 1] == 0).all() and (scores[:, 2] == 0).all() and act[:, [1, 2]].all()
    np.testing.assert_array_equal(scores[:3, 5], [0, 1, 2])       # within range: as before
    assert not act[-1, 5]
    with pytest.raises(ConfigError, match='max_range'):
        FilterConfig(landmark_occlusion_max_range_m=0.0)
