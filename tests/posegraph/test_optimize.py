"""posegraph.optimize: a noisy square loop recovered by exact loops; false loops switched off."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.geometry import between, compose
from stsoslam_offline.posegraph.graph import LOOP, PoseGraph, edge_residuals
from stsoslam_offline.posegraph.optimize import optimize

ODO_SIGMA = np.array([0.02, 0.02, 0.01])


def square_laps(laps: int = 3, side: int = 10) -> np.ndarray:
    """Poses of a robot driving ``laps`` times around a 10 m square in 1 m steps."""
    poses = [np.zeros(3)]
    for _ in range(laps * 4):
        for k in range(side):
            step = np.array([1.0, 0.0, np.pi / 2 if k == side - 1 else 0.0])
            poses.append(compose(poses[-1], step))
    return np.array(poses)


def noisy_graph(truth: np.ndarray, rng: np.random.Generator, loops: bool = True):
    meas = between(truth[:-1], truth[1:]) + rng.normal(0.0, ODO_SIGMA, (len(truth) - 1, 3))
    init = [truth[0]]
    for m in meas:
        init.append(compose(init[-1], m))
    g = PoseGraph(np.array(init))
    info = np.diag(1.0 / ODO_SIGMA ** 2)
    for k, m in enumerate(meas):
        g.add_edge(k, k + 1, m, info)
    n = 0
    if loops:
        for i in range(len(truth)):
            for j in range(i + 40, len(truth), 40):         # the same place, one lap later
                g.add_edge(i, j, between(truth[i], truth[j]), np.diag([1e4, 1e4, 1e4]), LOOP)
                n += 1
    return g, n


def max_position_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.hypot(*(a[:, :2] - b[:, :2]).T).max())


def test_square_loop_is_recovered_from_noisy_odometry():
    truth = square_laps()
    g, n_loops = noisy_graph(truth, np.random.default_rng(3))
    before = max_position_error(g.nodes, truth)
    rep = optimize(g)
    after = max_position_error(g.nodes, truth)
    assert n_loops > 50 and before > 0.5            # the open-loop chain has drifted
    assert after < 0.1 and after < before / 5
    assert rep.loop_edges_pruned == 0 and rep.active.all()
    assert rep.final_cost < rep.initial_cost
    assert np.all((g.nodes[:, 2] >= -np.pi) & (g.nodes[:, 2] < np.pi))
    assert np.array_equal(g.nodes[0], truth[0])     # the gauge node stays put


def test_a_false_loop_is_switched_off_and_does_not_bend_the_map():
    truth = square_laps()
    clean, _ = noisy_graph(truth, np.random.default_rng(4))
    dirty, _ = noisy_graph(truth, np.random.default_rng(4))
    # a confident, wrong loop: node 5 "seen" 3 m and 30 deg away from node 85
    bad = compose(between(truth[5], truth[85]), np.array([3.0, 0.0, np.deg2rad(30)]))
    k_bad = dirty.add_edge(5, 85, bad, np.diag([1e4, 1e4, 1e4]), LOOP)
    optimize(clean)
    rep = optimize(dirty)
    assert not rep.active[k_bad]
    assert rep.loop_edges_pruned >= 1
    assert max_position_error(dirty.nodes, clean.nodes) < 0.02
    # without the kernel and the pruning the same edge wrecks the map
    plain, _ = noisy_graph(truth, np.random.default_rng(4))
    plain.add_edge(5, 85, bad, np.diag([1e4, 1e4, 1e4]), LOOP)
    optimize(plain, cauchy_c=1e6, prune_chi2=None)
    assert max_position_error(plain.nodes, truth) > 0.3


def test_optimize_is_deterministic():
    truth = square_laps(2)
    a, _ = noisy_graph(truth, np.random.default_rng(5))
    b, _ = noisy_graph(truth, np.random.default_rng(5))
    optimize(a)
    optimize(b)
    assert np.array_equal(a.nodes, b.nodes)


def test_residual_is_zero_at_the_measurement_and_wrapped():
    x = np.array([[1.0, 2.0, 3.1], [1.5, 1.0, -3.1]])
    z = between(x[0], x[1])[None]
    e = edge_residuals(x, np.array([0]), np.array([1]), z)
    assert np.allclose(e, 0.0, atol=1e-12)
    e2 = edge_residuals(x, np.array([0]), np.array([1]), z + [[0.0, 0.0, 2 * np.pi - 0.1]])
    assert -np.pi <= e2[0, 2] < np.pi and np.isclose(e2[0, 2], 0.1)


def test_add_edge_rejects_bad_information_and_nodes():
    g = PoseGraph(np.zeros((3, 3)))
    with pytest.raises(ValueError):
        g.add_edge(0, 1, np.zeros(3), -np.eye(3))
    with pytest.raises(ValueError):
        g.add_edge(0, 3, np.zeros(3), np.eye(3))
    with pytest.raises(ValueError):
        g.add_edge(1, 1, np.zeros(3), np.eye(3))
