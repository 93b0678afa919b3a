"""The refinement's memory-bounded paths give the same answers as the direct ones: the
landmark re-fit in batches (a tree over the batch's box only), loop candidates from a k-d
tree, the graph built from arrays at once."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from stsoslam_offline.config import RefineConfig
from stsoslam_offline.geometry import compose
from stsoslam_offline.posegraph.constraints import loop_candidates
from stsoslam_offline.posegraph.graph import LOOP, ODOMETRY, PoseGraph
from stsoslam_offline.posegraph.keyframes import KeyframeScans, path_travel
from stsoslam_offline.posegraph.refine import landmark_owners
from stsoslam_offline.types import LandmarkKind, MapLandmarks


def _loop_world(rng, laps: int = 3, per_lap: int = 120, correct=None):
    """A robot driving ``laps`` times around a 12 m x 8 m rectangle (keyframe poses), with
    per-lap drift; walls of the rectangle as landmarks; wall points seen by every keyframe
    (from its pose corrected by ``correct(poses)``, if given: the refined poses)."""
    t = np.linspace(0.0, 1.0, per_lap, endpoint=False)
    per = 40.0
    s = t * per
    x = np.where(s < 12, s, np.where(s < 20, 12, np.where(s < 32, 32 - s, 0)))
    y = np.where(s < 12, 0, np.where(s < 20, s - 12, np.where(s < 32, 8, 40 - s)))
    lap = np.column_stack((x, y, np.zeros_like(x)))
    poses = np.concatenate([lap + [0.05 * k, -0.04 * k, 0.0] for k in range(laps)])
    poses[:, :2] += rng.normal(0, 0.02, (poses.shape[0], 2))
    poses[:, 2] = rng.normal(0, 0.02, poses.shape[0])
    walls = [((-1.0, -1.0), (13.0, -1.0)), ((13.0, -1.0), (13.0, 9.0)),
             ((13.0, 9.0), (-1.0, 9.0)), ((-1.0, 9.0), (-1.0, -1.0))]
    K = poses.shape[0]
    seen_from = poses if correct is None else correct(poses)
    pts, nrm, good = [], [], []
    for k in range(K):
        w = []
        for a, b in walls:
            f = rng.uniform(0, 1, 40)[:, None]
            w.append(np.asarray(a) + f * (np.asarray(b) - np.asarray(a)))
        w = np.concatenate(w)
        w = w[np.hypot(*(w - seen_from[k, :2]).T) < 8.0]
        c, s_ = np.cos(seen_from[k, 2]), np.sin(seen_from[k, 2])
        d = w - seen_from[k, :2]
        local = np.column_stack((c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1]))
        pts.append(local.astype(np.float32))
        nrm.append(np.zeros_like(local, np.float32))
        g = rng.uniform(size=local.shape[0]) > 0.1
        good.append(g)
    kfs = KeyframeScans(np.arange(K) * 3, pts, nrm, good)
    segs = np.array([[a, b] for a, b in walls] + [[(2.0, -1.0), (6.0, -1.0)]] * 20, float)
    segs[4:, :, 0] += rng.uniform(0, 6, (20, 1))
    L = segs.shape[0]
    mid = segs.mean(axis=1)
    lm = MapLandmarks(kind=np.full(L, LandmarkKind.LINE, np.int8), means=np.column_stack(
                          (np.hypot(*mid.T), np.arctan2(mid[:, 1], mid[:, 0]))),
                      covs=np.repeat(np.eye(2)[None] * 1e-3, L, 0), seen=np.ones(L, np.int32),
                      segments=segs, ids=np.arange(L))
    return poses, kfs, lm


def test_landmark_refit_in_batches_matches_one_batch():
    rng = np.random.default_rng(3)
    def correct(p):        # a correction that differs per lap: the choice of keyframe matters
        lap = np.arange(p.shape[0]) // 120
        return compose(np.column_stack((0.05 * lap, -0.1 * lap, 0.01 * lap)), p)
    before, kfs, lm = _loop_world(rng, correct=correct)
    after = correct(before)
    one = landmark_owners(lm, before, after, 6.0, kfs, batch=10_000)
    assert (one >= 0).all()
    for batch in (2, 7):
        assert np.array_equal(landmark_owners(lm, before, after, 6.0, kfs, batch=batch), one)
    # the re-fit is not simply the latest keyframe in reach (the test can fail)
    assert not np.array_equal(one, landmark_owners(lm, before, after, 6.0, None))


def test_loop_candidates_from_the_tree_match_the_scan():
    rng = np.random.default_rng(5)
    poses, _kfs, _lm = _loop_world(rng, laps=4)
    travel = path_travel(poses)
    st = RefineConfig()
    tree = cKDTree(poses[:, :2])
    found = 0
    for k in range(poses.shape[0]):
        a = loop_candidates(poses, travel, k, st)
        b = loop_candidates(poses, travel, k, st, tree)
        assert a == b
        found += len(a)
    assert found > 100


def test_add_edges_equals_one_by_one():
    rng = np.random.default_rng(1)
    N, E = 30, 50
    i = rng.integers(0, N - 1, E)
    j = i + 1 + rng.integers(0, 2, E)
    j = np.minimum(j, N - 1)
    ok = i != j
    i, j = i[ok], j[ok]
    z = rng.normal(size=(i.size, 3)) * [1, 1, 4]
    A = rng.normal(size=(i.size, 3, 3))
    info = A @ A.transpose(0, 2, 1) + np.eye(3)
    kinds = rng.integers(0, 2, i.size)
    g1, g2 = PoseGraph(np.zeros((N, 3))), PoseGraph(np.zeros((N, 3)))
    for e in range(i.size):
        g1.add_edge(i[e], j[e], z[e], info[e], int(kinds[e]))
    g2.add_edges(i[kinds == ODOMETRY], j[kinds == ODOMETRY], z[kinds == ODOMETRY],
                 info[kinds == ODOMETRY], ODOMETRY)
    g2.add_edges(i[kinds == LOOP], j[kinds == LOOP], z[kinds == LOOP], info[kinds == LOOP], LOOP)
    order = np.concatenate((np.flatnonzero(kinds == ODOMETRY), np.flatnonzero(kinds == LOOP)))
    for a, b in zip(g1.arrays(), g2.arrays()):
        assert np.array_equal(a[order], b)
    assert g2.num_edges == i.size
    assert np.all(np.abs(g2.arrays()[2][:, 2]) <= np.pi)
    with pytest.raises(ValueError):
        g2.add_edges([0, 1], [1, 1], np.zeros((2, 3)), np.repeat(np.eye(3)[None], 2, 0))
    with pytest.raises(ValueError):
        g2.add_edges([0], [1], np.zeros((1, 3)), -np.eye(3)[None])


def test_windowed_optimisation_of_a_long_graph():
    from stsoslam_offline.posegraph.optimize import optimize, optimize_windowed
    from tests.posegraph.test_optimize import max_position_error, noisy_graph, square_laps
    truth = square_laps(laps=8)                       # 321 nodes, each place seen 8 times
    g_whole, n_loops = noisy_graph(truth, np.random.default_rng(4))
    g_small, _ = noisy_graph(truth, np.random.default_rng(4))
    g_win, _ = noisy_graph(truth, np.random.default_rng(4))
    before = max_position_error(g_win.nodes, truth)
    rep_whole = optimize(g_whole)
    # a window at least the graph's size: one solve, the same result as optimize
    rep_small = optimize_windowed(g_small, 10_000)
    assert np.array_equal(g_small.nodes, g_whole.nodes)
    assert rep_small.iterations == rep_whole.iterations
    # windows of 200 nodes (stride 100): each lap (40 nodes) closes against fixed earlier laps
    bad = g_win.add_edge(5, 285, np.array([3.0, -2.0, 0.5]), np.diag([1e4, 1e4, 1e4]), LOOP)
    rep = optimize_windowed(g_win, 200)
    after = max_position_error(g_win.nodes, truth)
    assert before > 0.5 and after < 0.1 and after < before / 5
    assert not rep.active[bad] and rep.loop_edges_pruned >= 1     # the false loop switched off
    assert rep.active.sum() >= rep.active.size - 3
    assert np.array_equal(g_win.nodes[0], truth[0])
    assert np.all((g_win.nodes[:, 2] >= -np.pi) & (g_win.nodes[:, 2] < np.pi))
    assert max_position_error(g_win.nodes, g_whole.nodes) < 0.1
