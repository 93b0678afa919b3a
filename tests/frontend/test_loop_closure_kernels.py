"""The loop closer's compiled kernels against the numpy reference (bit for bit, random inputs)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stsoslam_offline.config import load_config
from stsoslam_offline.frontend import loop_closure as lc
from stsoslam_offline.frontend import loop_closure_kernels as kern
from stsoslam_offline.frontend.loop_closure import LoopCloser, register_lines

KW = dict(window_m=3.0, window_rad=math.radians(30), inlier_m=0.1, inlier_rad=math.radians(3),
          extent_gap_m=0.5, min_inliers=3, margin=2, min_spread=0.25, max_hypotheses=400,
          min_correction_m=0.05, min_correction_rad=math.radians(0.5))


def _scene(rng, M, K, nan_extents=0.2, noise=0.05):
    """Random map lines (some NaN extents, either ρ sign) and observations of some of them from
    a pose near the true one, plus clutter: candidate pairs, hypotheses and rejections of every
    kind occur across seeds."""
    true = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
    rho = rng.uniform(-8, 8, K)
    alpha = rng.uniform(-np.pi, np.pi, K)
    means = np.stack((rho, alpha), -1)
    t0 = rng.uniform(-6, 2, K)
    ext = np.stack((t0, t0 + rng.uniform(0.5, 6, K)), -1)
    ext[rng.random(K) < nan_extents] = np.nan
    pick = rng.choice(K, size=min(M, K), replace=False)
    z = np.empty((M, 2))
    ends = np.empty((M, 2, 2))
    for m in range(M):
        if m < pick.size and rng.random() < 0.8:
            r, a = means[pick[m]]
            # the line seen from the true pose, robot frame (ρ' ≥ 0)
            rr = r - true[0] * math.cos(a) - true[1] * math.sin(a)
            aa = a - true[2]
            if rr < 0:
                rr, aa = -rr, aa + np.pi
            z[m] = (rr + rng.normal(0, noise), (aa + np.pi) % (2 * np.pi) - np.pi)
        else:
            z[m] = (rng.uniform(0, 8), rng.uniform(-np.pi, np.pi))
        ends[m] = rng.uniform(-6, 6, (2, 2))
    if rng.random() < 0.3:
        ends[0, 1] = np.nan                                  # a segment end unknown
    pred = true + np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), rng.normal(0, 0.05)])
    return pred, z, ends, means, ext


def _same(a, b):
    assert a.accepted == b.accepted and a.reason == b.reason
    assert (a.inliers, a.runner_up, a.identity) == (b.inliers, b.runner_up, b.identity)
    np.testing.assert_array_equal(a.correction, b.correction)      # bit for bit
    if a.matched is None:
        assert b.matched is None
    else:
        np.testing.assert_array_equal(a.matched, b.matched)


@pytest.mark.parametrize('seed', range(40))
def test_register_lines_kernels_equal_numpy(seed):
    rng = np.random.default_rng(seed)
    M, K = int(rng.integers(2, 12)), int(rng.integers(2, 60))
    pred, z, ends, means, ext = _scene(rng, M, K)
    hyp = int(rng.choice([5, 40, 400]))                 # few: the random hypothesis draw
    kw = dict(KW, max_hypotheses=hyp)
    a = register_lines(pred, z, ends, means, ext, rng=np.random.default_rng(seed), **kw,
                       use_kernels=False)
    b = register_lines(pred, z, ends, means, ext, rng=np.random.default_rng(seed), **kw,
                       use_kernels=True)
    _same(a, b)


def test_register_lines_kernels_cover_acceptance_and_rejections():
    """Across the random scenes both paths accept some registrations and reject others for
    several reasons (so the equality above is not only of early exits)."""
    reasons = set()
    for seed in range(40):
        rng = np.random.default_rng(seed)
        M, K = int(rng.integers(2, 12)), int(rng.integers(2, 60))
        pred, z, ends, means, ext = _scene(rng, M, K)
        reasons.add(register_lines(pred, z, ends, means, ext, rng=np.random.default_rng(0),
                                   **KW).reason)
    assert 'accepted' in reasons and len(reasons) >= 3, reasons


def test_candidate_pairs_degenerate_inputs():
    """No landmark, no observation, and angles exactly at the flip (±π/2) and wrap (±π)."""
    e = np.zeros(0)
    out = kern.candidate_pairs_kernel(0.0, 0.0, e, e, e, e, e, e, e, e, 1.0, 1.0)
    assert all(o.size == 0 for o in out)
    a_obs = np.array([0.0, np.pi / 2, -np.pi])
    lm_a = np.array([np.pi / 2, -np.pi / 2, np.pi, 0.0])
    lm_r = np.array([1.0, -1.0, 0.5, 0.0])
    z_r = np.array([1.0, 0.0, 0.5])
    f = lm_a - np.pi
    got = kern.candidate_pairs_kernel(0.1, -0.2, a_obs, z_r, lm_r, lm_a, np.cos(lm_a),
                                      np.sin(lm_a), np.cos(f), np.sin(f), 10.0, np.pi)
    # the reference expressions of register_lines
    d_raw = ((lm_a[None] - a_obs[:, None]) + np.pi) % (2 * np.pi) - np.pi
    flip = np.abs(d_raw) > np.pi / 2
    a_lm = np.where(flip, lm_a[None] - np.pi, lm_a[None])
    r_lm = np.where(flip, -lm_r[None], lm_r[None])
    d_a = lc._wrap_half(d_raw)
    ca, sa = np.cos(a_lm), np.sin(a_lm)
    b = r_lm - z_r[:, None] - 0.1 * ca - (-0.2) * sa
    ii, jj = np.nonzero((np.abs(d_a) <= np.pi) & (np.abs(b) <= 10.0))
    for g, r in zip(got, (ii, jj, d_a[ii, jj], ca[ii, jj], sa[ii, jj], b[ii, jj])):
        np.testing.assert_array_equal(g, r)


def _closer_inputs(rng, P, M, L):
    xbar = np.stack((rng.uniform(-10, 10, P), rng.uniform(-10, 10, P),
                     rng.uniform(-np.pi, np.pi, P)), -1)
    z = np.stack((rng.uniform(0, 8, M), rng.uniform(-np.pi, np.pi, M)), -1)
    means = np.stack((rng.uniform(-10, 10, (P, L)), rng.uniform(-np.pi, np.pi, (P, L))), -1)
    t0 = rng.uniform(-10, 5, (P, L))
    ext = np.stack((t0, t0 + rng.uniform(0, 8, (P, L))), -1)
    ext[rng.random((P, L)) < 0.2] = np.nan
    ext[rng.random((P, L)) < 0.05, 1] = np.nan                # one end unknown only
    near = rng.random((P, L)) < 0.7
    return xbar, z, means, ext, near


@pytest.mark.parametrize('seed', range(10))
def test_worth_trying_and_in_reach_kernels_equal_numpy(seed):
    rng = np.random.default_rng(seed)
    P, M, L = int(rng.integers(1, 40)), int(rng.integers(0, 10)), int(rng.integers(0, 80))
    xbar, z, means, ext, near = _closer_inputs(rng, P, M, L)
    cfg = load_config(None, overrides=[f'frontend.loop_min_inliers={int(rng.integers(1, 4))}',
                                       'frontend.loop_margin=1', 'frontend.loop_window_m=4',
                                       'frontend.max_range_m=8']).frontend
    ref = LoopCloser(dataclasses.replace(cfg, loop_kernels='numpy'))
    fast = LoopCloser(cfg)
    assert fast._kernels and not ref._kernels
    np.testing.assert_array_equal(ref._worth_trying(xbar, z, means, near),
                                  fast._worth_trying(xbar, z, means, near))
    np.testing.assert_array_equal(ref._in_reach(xbar, means, ext), fast._in_reach(xbar, means, ext))
    # with the normals' cos and sin given (as LoopCloser.correct shares them): the same
    trig = (np.cos(means[..., 1]), np.sin(means[..., 1]))
    np.testing.assert_array_equal(ref._worth_trying(xbar, z, means, near),
                                  fast._worth_trying(xbar, z, means, near, trig))
    np.testing.assert_array_equal(ref._in_reach(xbar, means, ext),
                                  fast._in_reach(xbar, means, ext, trig))


def test_worth_trying_kernel_finds_true_matches():
    """A particle whose predicted lines match shifted landmarks is worth trying; one whose
    landmarks are all masked out (``near`` False) is not."""
    xbar = np.zeros((2, 3))
    z = np.array([[2.0, 0.0], [3.0, np.pi / 2], [1.5, np.pi], [4.0, -np.pi / 2]])
    means = np.tile(np.array([[2.5, 0.0], [3.5, np.pi / 2], [2.0, np.pi], [4.5, -np.pi / 2]]),
                    (2, 1, 1))
    near = np.array([[True] * 4, [False] * 4])
    got = kern.worth_trying_kernel(xbar, z[:, 0].copy(), z[:, 1].copy(), means,
                                   np.cos(means[..., 1]), np.sin(means[..., 1]), near,
                                   np.arange(4, dtype=np.int64), 1.0, math.radians(10), 0.1,
                                   math.radians(3), 4, 3)
    np.testing.assert_array_equal(got, [True, False])


def test_loop_kernels_config_switch():
    assert load_config(None).frontend.loop_kernels.value == 'numba'
    assert not LoopCloser(load_config(None, overrides=['frontend.loop_kernels=numpy'])
                          .frontend)._kernels
    from stsoslam_offline.errors import ConfigError
    with pytest.raises(ConfigError):
        load_config(None, overrides=['frontend.loop_kernels=fortran'])


@pytest.mark.parametrize('seed', range(6))
def test_correct_kernels_equal_numpy(seed):
    """LoopCloser.correct end to end on particles with drifted poses, per-particle map changes
    (so clusters differ), inactive and young slots and NaN extents: the same poses, counts and
    events with either setting."""
    from tests.frontend.test_loop_closure import LOOSE, ROOM, _map, _obs, _observe, _state
    from stsoslam_offline import geometry
    from stsoslam_offline.config import FrontendConfig
    rng = np.random.default_rng(seed)
    means, extents = _map(ROOM)
    extra = np.stack((rng.uniform(-8, 8, 20), rng.uniform(-np.pi, np.pi, 20)), -1)
    ext_extra = np.sort(rng.uniform(-5, 5, (20, 2)), axis=1)
    ext_extra[rng.random(20) < 0.3] = np.nan
    means = np.vstack((means, extra))
    extents = np.vstack((extents, ext_extra))
    true = np.array([2.0, 4.0, 0.3])
    u = np.array([0.3, 0.0, 0.05])
    prev_true = geometry.compose(true, geometry.inverse(u))
    P = 12
    offs = np.stack((rng.normal(0, 0.6, P), rng.normal(0, 0.6, P), rng.normal(0, 0.08, P)), -1)
    poses = geometry.compose(offs, prev_true[None])
    state = _state(poses, means, extents)
    lm = state.landmarks
    lm.means[rng.random(lm.active.shape) < 0.1, 0] += 0.02          # particles' maps differ
    lm.active[rng.random(lm.active.shape) < 0.1] = False
    lm.seen[rng.random(lm.active.shape) < 0.1] = 1                   # not old
    z, ends = _observe(true, ROOM)
    cfg = dataclasses.replace(FrontendConfig(), loop_closure=True, loop_min_age_s=30.0, **LOOSE)
    outs = []
    for k in ('numpy', 'numba'):
        closer = LoopCloser(dataclasses.replace(cfg, loop_kernels=k))
        out = closer.correct(None, state, u, _obs(100.0, z, ends), np.random.default_rng(seed))
        outs.append((out, closer))
    (a, ca), (b, cb) = outs
    np.testing.assert_array_equal(a.poses, b.poses)
    assert (ca.checks, ca.clusters, ca.corrections) == (cb.checks, cb.clusters, cb.corrections)
    assert ca.checks > 1
    assert [(e.particle, tuple(e.correction)) for e in ca.events] == \
        [(e.particle, tuple(e.correction)) for e in cb.events]


def test_cluster_rows_kernel_equals_the_masked_gather():
    """The cluster keys' values: bytes of np.where(near, x[np.ix_(tries, cols)], 0.0), NaN
    extents included (so the same particles group together)."""
    rng = np.random.default_rng(5)
    P, L = 9, 30
    means = rng.normal(size=(P, L, 2))
    ext = rng.normal(size=(P, L, 2))
    ext[rng.random((P, L)) < 0.3] = np.nan
    near = rng.random((P, L)) < 0.5
    tries = np.array([0, 3, 4, 8], np.int64)
    cols = np.flatnonzero(near.any(axis=0)).astype(np.int64)
    got = kern.cluster_rows_kernel(tries, cols, near, means, ext)
    keep = near[np.ix_(tries, cols)][:, :, None]
    ref_m = np.where(keep, means[np.ix_(tries, cols)], 0.0).reshape(tries.size, -1)
    ref_e = np.where(keep, ext[np.ix_(tries, cols)], 0.0).reshape(tries.size, -1)
    assert got.view(np.uint8).tobytes() == np.concatenate((ref_m, ref_e), axis=1).view(
        np.uint8).tobytes()
