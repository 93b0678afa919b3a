"""posegraph.refine / keyframes: every scan gets a pose, landmarks move with the path, and on
the corridor sample (one loop) the refinement does not worsen the known-trajectory error."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stsoslam_offline.config import load_config
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.geometry import between, compose, transform_points
from stsoslam_offline.posegraph.keyframes import path_travel, select_keyframes
from stsoslam_offline.posegraph.refine import move_landmarks, propagate_to_scans
from stsoslam_offline.types import LandmarkKind, MapLandmarks

SAMPLES = Path(__file__).resolve().parents[2] / 'sample_logs'


def test_keyframes_by_distance_and_turn():
    T = 50
    path = np.zeros((T, 3))
    path[:, 0] = np.arange(T) * 0.101                   # 0.101 m per scan ...
    path[30:, 2] = np.deg2rad(20.0)                     # ... and a 20 deg turn at scan 30
    kf = select_keyframes(path, 0.4, 15.0)
    assert kf[0] == 0 and np.all(np.diff(kf) > 0)
    assert 30 in kf
    assert np.all(np.diff(kf[kf < 30]) == 4)            # every 0.4 m before the turn
    assert np.allclose(path_travel(path)[-1], 49 * 0.101)


def test_every_scan_follows_its_keyframe():
    rng = np.random.default_rng(0)
    T = 40
    steps = np.column_stack((np.full(T, 0.1), rng.normal(0, 0.01, T), rng.normal(0, 0.02, T)))
    path = [np.zeros(3)]
    for s in steps[1:]:
        path.append(compose(path[-1], s))
    path = np.array(path)
    kf = np.array([0, 7, 15, 30])
    after = compose(path[kf], np.array([0.3, -0.2, 0.1]))       # a rigid-ish correction
    out = propagate_to_scans(path, kf, path[kf], after)
    assert out.shape == (T, 3) and np.all(np.isfinite(out))
    assert np.allclose(out[kf], after)
    owner = np.searchsorted(kf, np.arange(T), side='right') - 1
    assert np.allclose(between(out[kf[owner]], out), between(path[kf[owner]], path))
    # the identity correction gives the path back
    assert np.allclose(propagate_to_scans(path, kf, path[kf], path[kf]), path)


def test_landmarks_move_with_their_keyframe_rigidly():
    kf_before = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    corr = np.array([0.5, -0.3, np.deg2rad(10.0)])               # correction of keyframe 1 (world)
    kf_after = np.array([kf_before[0], compose(corr, kf_before[1])])
    # a point and a wall segment near keyframe 1; a point near keyframe 0
    seg = np.array([[21.0, -2.0], [21.0, 2.0]])                 # x = 21: rho 21, alpha 0
    lm = MapLandmarks(kind=np.array([LandmarkKind.POINT, LandmarkKind.LINE, LandmarkKind.POINT], np.int8),
                      means=np.array([[22.0, 1.0], [21.0, 0.0], [1.0, 1.0]]),
                      covs=np.array([np.diag([0.01, 0.04]), np.diag([0.001, 0.0004]), np.eye(2) * 0.01]),
                      seen=np.ones(3, np.int32),
                      segments=np.array([np.full((2, 2), np.nan), seg, np.full((2, 2), np.nan)]),
                      ids=np.arange(3))
    out, moved = move_landmarks(lm, kf_before, kf_after, radius_m=5.0)
    assert moved == 3
    assert np.allclose(out.means[0], transform_points(corr, lm.means[0][None])[0])
    assert np.allclose(out.means[2], lm.means[2])                # keyframe 0 did not move
    new_seg = transform_points(corr, seg)
    assert np.allclose(out.segments[1], new_seg)
    rho, al = out.means[1]
    assert rho >= 0
    # both moved segment ends lie on the moved (rho, alpha) line
    assert np.allclose(new_seg @ np.array([np.cos(al), np.sin(al)]), rho)
    for c in out.covs:
        assert np.all(np.linalg.eigvalsh(c) > 0) and np.allclose(c, c.T)


def test_refine_config_is_reachable_and_validated():
    cfg = load_config(overrides=['refine.posegraph=true', 'refine.keyframe_distance_m=0.5'])
    assert cfg.refine.posegraph and cfg.refine.keyframe_distance_m == 0.5
    assert load_config().refine.posegraph is True          # on by default since session 4
    assert load_config(overrides=['refine.posegraph=false']).refine.posegraph is False
    with pytest.raises(ConfigError, match='refine.loop_rounds'):
        load_config(overrides=['refine.loop_rounds=0'])
    with pytest.raises(ConfigError, match='refine.keyframe_distanc'):
        load_config(overrides=['refine.keyframe_distanc=1'])


@pytest.fixture(scope='module')
def corridor_run():
    log = SAMPLES / 'corridor.clf'
    if not log.is_file():
        pytest.skip(f'{log} not found')
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.pipeline import run_slam
    cfg = load_config(overrides=['refine.posegraph=true'])
    return cfg, log, run_slam(paired_scans(log, cfg), cfg)


def test_corridor_refinement_does_not_worsen_the_trajectory(corridor_run):
    from stsoslam_offline.evaluation.trajectory import evaluate_groundtruth, read_tum
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.posegraph import refine_result
    cfg, log, result = corridor_run
    gt = read_tum(SAMPLES / 'corridor.groundtruth.tum')
    out = refine_result(result, paired_scans(log, cfg), cfg.refine, cfg.frontend.max_range_m)
    assert len(out.trajectory) == len(result.best_trajectory)
    assert np.array_equal(out.trajectory.stamps, result.best_trajectory.stamps)
    st = out.stats
    assert st['nodes'] == len(out.keyframe_index) > 50
    assert st['loop_edges_kept'] >= 3                    # the corridor's loop was closed
    before = evaluate_groundtruth(result.best_trajectory, gt)['ate']['translation_m']['rmse']
    after = evaluate_groundtruth(out.trajectory, gt)['ate']['translation_m']['rmse']
    # measured: 0.214 m -> 0.020 m (filter path -> refined, defaults; 0.201 m before the
    # path-jump handling of session 4: the filter path stuck 0.9 m at the start, see
    # benchmarks/intel/REFINE.md); it must at least halve
    assert after <= 0.5 * before, (before, after)
    # deterministic: the same input gives the same output, bit for bit
    again = refine_result(result, paired_scans(log, cfg), cfg.refine, cfg.frontend.max_range_m)
    assert np.array_equal(again.trajectory.poses, out.trajectory.poses)
    assert np.array_equal(again.landmarks.means, out.landmarks.means)


def test_landmark_refit_picks_the_keyframe_whose_scans_it_matches():
    from stsoslam_offline.posegraph.keyframes import KeyframeScans
    from stsoslam_offline.posegraph.refine import landmark_owners
    kf_before = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    c0 = np.array([0.0, 0.4, 0.0])                      # keyframe 0 moved 0.4 m sideways ...
    kf_after = np.array([compose(c0, kf_before[0]), kf_before[1]])   # ... keyframe 1 not at all
    seg = np.array([[2.0, -1.0], [2.0, 1.0]])           # a wall at x = 2 m
    # keyframe 0's scan sees the wall where its correction puts it (shifted by +0.4 m in y:
    # the same wall, so its points lie on x = 2); keyframe 1 sees a different wall at x = 3
    wall0 = np.column_stack((np.full(30, 2.0), np.linspace(-0.6, 1.4, 30)))
    wall1 = np.column_stack((np.full(30, 3.0), np.linspace(-1.0, 1.0, 30)))
    lm = MapLandmarks(kind=np.array([LandmarkKind.LINE], np.int8), means=np.array([[2.0, 0.0]]),
                      covs=np.array([np.eye(2) * 1e-3]), seen=np.ones(1, np.int32),
                      segments=seg[None], ids=np.zeros(1, np.int64))
    kfs = KeyframeScans(np.array([0, 5]),
                        [(wall0 - kf_after[0, :2]).astype(np.float32),       # zero headings
                         (wall1 - kf_after[1, :2]).astype(np.float32)],
                        [np.zeros((30, 2), np.float32)] * 2, [np.ones(30, bool)] * 2)
    assert landmark_owners(lm, kf_before, kf_after, 5.0).tolist() == [1]        # latest
    assert landmark_owners(lm, kf_before, kf_after, 5.0, kfs).tolist() == [0]   # re-fit


def test_fallback_odometry_edge_takes_the_wheels_not_the_filter_path():
    """Where no registration succeeds (here: keyframes without points) the edge carries the
    raw odometry's relative pose by default: on the corridor sample the filter path stuck for
    0.9 m at the start while the wheels were right, and the path's fallback edges bent the ring."""
    from dataclasses import replace
    from stsoslam_offline.posegraph.constraints import EdgeStats, MatchSettings, odometry_edges
    from stsoslam_offline.posegraph.keyframes import KeyframeScans
    K = 4
    raw = np.column_stack((np.arange(K) * 0.5, np.zeros(K), np.zeros(K)))
    path = raw.copy()
    path[2:, 0] -= 0.9                                   # the filter path stuck between 1 and 2
    empty = [np.zeros((0, 2), np.float32)] * K
    kfs = KeyframeScans(np.arange(K), empty, empty, [np.zeros(0, bool)] * K)
    st = MatchSettings()
    stats = EdgeStats()
    edges = odometry_edges(kfs, path, raw, st, stats)
    assert stats.odometry_fallback == K - 1
    for i, j, z, om in edges:
        np.testing.assert_allclose(z, between(raw[i], raw[j]))
        assert np.all(np.linalg.eigvalsh(om) > 0)
    old = odometry_edges(kfs, path, raw, replace(st, fallback_guess='path'), EdgeStats())
    np.testing.assert_allclose(old[1][2], between(path[1], path[2]))
    with pytest.raises(ConfigError, match='refine.fallback_guess'):
        load_config(overrides=['refine.fallback_guess=wheels'])


def test_no_path_edge_spans_a_jump_of_the_filter_path():
    """Path edges hold the filter path's shape, but not across a place where the path jumps
    against the registered odometry edge (the filter's own loop correction)."""
    from stsoslam_offline.posegraph.refine import path_edges, path_jumps
    cfg = load_config().refine                           # span 5
    K = 12
    truth = np.column_stack((np.arange(K) * 0.4, np.zeros(K), np.zeros(K)))
    path = truth.copy()
    path[7:, 0] -= 0.66                                  # jump between keyframes 6 and 7
    path[4, 2] += np.deg2rad(1.0)                        # a small wobble is no jump
    odo = [(k, k + 1, between(truth[k], truth[k + 1]), np.eye(3)) for k in range(K - 1)]
    jumps = path_jumps(path, odo, cfg.path_jump_m, cfg.path_jump_deg)
    assert np.flatnonzero(jumps).tolist() == [6]
    # refine.path_jump_wheels: only where the wheels agree with the edge (here: they slipped)
    slip = truth.copy()
    slip[7:, 0] += 0.5
    assert not path_jumps(path, odo, cfg.path_jump_m, cfg.path_jump_deg, slip).any()
    assert path_jumps(path, odo, cfg.path_jump_m, cfg.path_jump_deg, truth).tolist() == jumps.tolist()
    kept = [(i, j) for i, j, _z, _om in path_edges(path, cfg, jumps)]
    # spans k .. k+5 that contain the edge 6 -> 7 are k = 2 .. 6
    assert kept == [(0, 5), (1, 6)]
    assert len(path_edges(path, cfg)) == K - 5           # without jumps: every span
    for i, j, z, _om in path_edges(path, cfg, jumps):
        np.testing.assert_allclose(z, between(path[i], path[j]))


def test_scans_inside_a_path_jump_follow_the_wheels():
    """Between two keyframes where the filter path jumps, the scans follow the earlier
    keyframe by the raw odometry (the path's relative pose there is the jump itself)."""
    T = 10
    raw = np.column_stack((np.arange(T) * 0.2, np.zeros(T), np.zeros(T)))
    path = raw.copy()
    path[3:7, 0] = path[3, 0]                            # stuck for scans 3..6 ...
    path[7:, 0] -= 0.6                                   # ... and 0.6 m short from then on
    kf = np.array([0, 3, 7, 9])
    before = path[kf]
    after = raw[kf]                                      # the graph put the keyframes right
    jumps = np.array([False, True, False])
    got = propagate_to_scans(path, kf, before, after, raw, jumps)
    np.testing.assert_allclose(got, raw, atol=1e-12)
    plain = propagate_to_scans(path, kf, before, after)  # without: the stuck scans stay stuck
    assert np.abs(plain[4:7, 0] - raw[4:7, 0]).max() > 0.3
    np.testing.assert_allclose(plain[kf], after, atol=1e-12)


def test_registrations_split_with_a_helper_process_give_the_same_graph(corridor_run, monkeypatch):
    """refine.helper_process: half of the odometry edges and of each round's loop
    registrations in a forked helper: the same edges, stats and refined poses bit for bit
    (parts of at least 2 items here, so the corridor's graph is split in every phase)."""
    import dataclasses

    import multiprocessing as mp
    import os

    from stsoslam_offline import helper
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.posegraph import refine as refine_mod
    from stsoslam_offline.posegraph import refine_result
    if 'fork' not in mp.get_all_start_methods() or len(os.sched_getaffinity(0)) < 2:
        pytest.skip('this process may not fork a helper onto a second CPU')
    # threads other tests left behind (Dask's IO loop) would make second_cpu_free refuse
    monkeypatch.setattr(helper, 'second_cpu_free', lambda: True)
    cfg, log, result = corridor_run
    monkeypatch.setattr(refine_mod, '_HELPER_MIN_ITEMS', 2)
    outs = {}
    for on in (False, True):
        rcfg = dataclasses.replace(cfg.refine, helper_process=on)
        outs[on] = refine_result(result, paired_scans(log, cfg), rcfg, cfg.frontend.max_range_m)
    a, b = outs[False], outs[True]
    assert b.stats['timings_s']['helper_parts'] >= 2     # odometry edges and a loop round
    assert 'helper_parts' not in a.stats['timings_s']
    assert np.array_equal(a.keyframe_poses, b.keyframe_poses)
    assert np.array_equal(a.trajectory.poses, b.trajectory.poses)
    assert np.array_equal(a.landmarks.means, b.landmarks.means)
    for key in ('odometry_edges_icp', 'odometry_edges_fallback', 'loop_edges_proposed',
                'loop_edges_accepted', 'loop_edges_rejected', 'loop_edges_kept', 'rounds',
                'optimizer_iterations'):
        assert a.stats[key] == b.stats[key], key
    assert a.stats['loop_edges_accepted'] > 0


def test_odometry_edges_of_split_ranges_are_those_of_the_whole(corridor_run):
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.posegraph.constraints import EdgeStats, odometry_edges
    from stsoslam_offline.posegraph.keyframes import collect_keyframe_scans
    cfg, log, result = corridor_run
    path = result.best_trajectory.poses
    kf = select_keyframes(path, cfg.refine.keyframe_distance_m, cfg.refine.keyframe_angle_deg)
    kfs = collect_keyframe_scans(paired_scans(log, cfg), kf, cfg.frontend.max_range_m,
                                 cfg.refine.max_points)
    pn, rn = path[kfs.index], result.odometry.poses[kfs.index]
    K = len(kfs.index)
    whole_stats, s1, s2 = EdgeStats(), EdgeStats(), EdgeStats()
    whole = odometry_edges(kfs, pn, rn, cfg.refine, whole_stats)
    parts = (odometry_edges(kfs, pn, rn, cfg.refine, s1, (0, K // 3))
             + odometry_edges(kfs, pn, rn, cfg.refine, s2, (K // 3, K + 5)))
    assert len(whole) == len(parts) == K - 1
    for e, f in zip(whole, parts):
        assert e[:2] == f[:2] and np.array_equal(e[2], f[2]) and np.array_equal(e[3], f[3])
    s1.merge(s2)
    assert s1 == whole_stats
