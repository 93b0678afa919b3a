"""The compiled EKF kernels (filters/ekf_kernels.py) against the numpy reference (filters/fastslam2.py).

Each kernel gets the reference's inputs — random, with headings and bearings near ±π, and
ill-conditioned or rank-deficient covariances — and must give its outputs to 1e-12 relative;
then whole runs with ``filter.kernels = 'numba'`` against 'numpy' (same seed, same path).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stsoslam_offline.config import Association, FilterConfig, Kernels
from stsoslam_offline.filters import ekf_kernels as ek
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.fastslam2 import (_rb_landmark_update, _rb_proposal, composed_shear_cov,
                                                shear_predict)
from stsoslam_offline.filters.resampling import effective_sample_size, normalise_log_weights
from stsoslam_offline.filters.sigma_points import psd_sqrt3
from stsoslam_offline.models.observation import RangeBearingModel
from stsoslam_offline.types import LandmarkKind

from . import toy_world as tw

RTOL = 1e-12


def close(a, b, rtol=RTOL, atol=0.0):
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol)


def _spd(rng, n, d, cond):
    """(n, d, d) SPD with condition numbers up to ``cond`` (random orientation)."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, d, d)))
    ev = np.exp(rng.uniform(0.0, np.log(cond), (n, d))) * 1e-3
    return (Q * ev[:, None, :]) @ Q.mT


def _inputs(seed=0, n=400, cond=1e9):
    rng = np.random.default_rng(seed)
    xbar = rng.standard_normal((n, 3)) * 3.0
    xbar[:, 2] = np.pi - rng.uniform(0.0, 1e-9, n) * rng.choice([-1, 1], n) - (rng.random(n) < 0.5) * 2 * np.pi + \
        (rng.random(n) < 0.5) * 1e-12
    xbar[:, 2] = (xbar[:, 2] + np.pi) % (2 * np.pi) - np.pi
    P = _spd(rng, n, 3, cond)
    mu = xbar[:, :2] + rng.uniform(1.0, 20.0, (n, 1)) * np.column_stack(
        [np.cos(a := rng.uniform(-np.pi, np.pi, n)), np.sin(a)])
    Sig = _spd(rng, n, 2, cond)
    return rng, xbar, P, mu, Sig


def test_rb_proposal_equals_the_reference():
    rng, xbar, P, mu, Sig = _inputs()
    R = np.array([[0.09, 0.001], [0.001, np.deg2rad(3.0) ** 2]])
    for zb in (np.pi - 1e-10, -np.pi + 1e-10, 0.3):        # bearings at the wrap
        z = np.array([7.0, zb])
        ref = _rb_proposal(xbar, P, mu, Sig, z, R)
        got = ek.rb_proposal(xbar, P, mu, Sig, z, R)
        for a, b in zip(got, ref):
            close(a, b, atol=1e-14)
        assert np.all(np.abs(got[0][:, 2]) <= np.pi)


def test_rb_proposal_with_a_zero_covariance():
    _, xbar, P, mu, Sig = _inputs(1, n=50)
    P[:] = 0.0                                               # sampled last step
    z, R = np.array([5.0, -3.1]), np.diag([0.1, 0.01])
    for a, b in zip(ek.rb_proposal(xbar, P, mu, Sig, z, R), _rb_proposal(xbar, P, mu, Sig, z, R)):
        close(a, b, atol=1e-15)


def test_rb_landmark_update_equals_the_reference():
    rng, xbar, _, mu, Sig = _inputs(2)
    n = xbar.shape[0]
    z = np.column_stack([rng.uniform(0.5, 20.0, n), rng.choice([np.pi - 1e-11, -np.pi + 1e-11, 1.0], n)])
    R = _spd(rng, n, 2, 1e6)
    ref = _rb_landmark_update(xbar, mu, Sig, z, R)
    got = ek.rb_landmark_update(xbar, mu, Sig, z, R)
    for a, b in zip(got, ref):
        close(a, b, atol=1e-15)
    assert np.array_equal(got[1], got[1].transpose(0, 2, 1))         # exactly symmetric


def _f2(kernels, **kw):
    from stsoslam_offline.models.motion import CarModel
    cfg = FilterConfig(algorithm=kw.pop('algorithm', 'fastslam2'), association=Association.KNOWN,
                       kernels=kernels, **kw)
    return make_filter(cfg, CarModel(tw.WHEELBASE, tw.SIGMA_V, tw.SIGMA_G))


def test_landmark_hooks_with_broadcast_shapes():
    """The hooks flatten broadcast leading shapes (FastSLAM 1.0's (P, M) pairs) for the kernels."""
    rng, xbar, _, mu, Sig = _inputs(3, n=24)
    f_np, f_nb = _f2(Kernels.NUMPY), _f2(Kernels.NUMBA)
    model = RangeBearingModel()
    pose = xbar[:6, None, :]                                             # (6, 1, 3)
    m = mu.reshape(6, 4, 2)
    S = Sig.reshape(6, 4, 2, 2)
    z = np.column_stack([rng.uniform(1, 9, 4), rng.uniform(-np.pi, np.pi, 4)])[None]   # (1, 4, 2)
    R = _spd(rng, 4, 2, 1e4)[None]
    for a, b in zip(f_nb._landmark_update(pose, m, S, z, R, None, model),
                    f_np._landmark_update(pose, m, S, z, R, None, model)):
        assert a.shape == b.shape
        close(a, b, atol=1e-15)
    zz = np.column_stack([rng.uniform(0.1, 30, 24), rng.uniform(-np.pi, np.pi, 24)])
    RR = _spd(rng, 24, 2, 1e8)
    for a, b in zip(f_nb._landmark_init(xbar, zz, RR, model), f_np._landmark_init(xbar, zz, RR, model)):
        close(a, b, atol=1e-15)
        assert np.isfinite(a).all()


def test_shear_predict_equals_the_reference_and_keeps_zero_shortcut():
    rng, _, P, _, _ = _inputs(4, n=100)
    w = rng.standard_normal((100, 3))
    w[:, 2] = 0.0
    Fq = rng.standard_normal((100, 3, 2)) * 1e-2
    close(ek.shear_predict(P, w, Fq), shear_predict(P, w, Fq), atol=1e-17)
    Z = np.zeros_like(P)
    assert np.array_equal(ek.shear_predict(Z, w, Fq), shear_predict(Z, w, Fq))   # = Fq Fqᵀ bitwise


@pytest.mark.parametrize('k', [1, 2, 16])
def test_composed_shear_cov_equals_the_reference(k):
    rng = np.random.default_rng(k)
    W = rng.standard_normal((k, 30, 3)) * np.array([1.0, 1e-6, 0.0])       # w₂ = 0; badly scaled
    Fq = rng.standard_normal((k, 30, 3, 2)) * 1e-3
    got = ek.composed_shear_cov(W, Fq)
    close(got, composed_shear_cov(W, Fq), atol=1e-20)
    assert np.array_equal(got, got.transpose(0, 2, 1))


def test_sample_equals_psd_sqrt3_sampling_on_degenerate_covariances():
    rng, xbar, P, _, _ = _inputs(5, n=60)
    P[:10] = 0.0                                                         # zero
    v = rng.standard_normal((10, 3))
    P[10:20] = v[:, :, None] * v[:, None, :]                             # rank 1
    A = rng.standard_normal((10, 3, 2))
    P[20:30] = A @ A.mT                                                  # rank 2 (car model)
    P[30:40, 0, :] = P[30:40, :, 0] = 0.0                                # a zero first pivot
    P[30:40, 0, 0] = 0.0
    xi = rng.standard_normal((60, 3))
    F = psd_sqrt3(P)
    ref = xbar + (F * xi[:, None, :]).sum(axis=-1)
    ref[:, 2] = (ref[:, 2] + np.pi) % (2 * np.pi) - np.pi
    got = ek.sample_psd(xbar, P, xi)
    assert np.isfinite(got).all()
    close(got, ref, atol=1e-14)


def test_normalise_equals_the_reference():
    rng = np.random.default_rng(6)
    lw = rng.standard_normal(30) * 50
    lw[[2, 5]] = -np.inf
    lw[7] = np.nan
    out, ess, ok = ek.normalise_ess(lw)
    ref = normalise_log_weights(np.where(np.isfinite(lw), lw, -np.inf))
    assert ok
    close(out[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-12)
    assert np.array_equal(np.isfinite(out), np.isfinite(ref))
    assert ess == pytest.approx(effective_sample_size(ref), rel=1e-12)
    assert not ek.normalise_ess(np.full(4, -np.inf))[2]


def _one_step_case(seed=7, P=12):
    """A state with a few landmarks per particle (some known ids, varying by particle) and a step
    whose observations hit known, new and ignored (id < 0) landmarks."""
    rng = np.random.default_rng(seed)
    f = _f2(Kernels.NUMPY)
    run = tw.point_world(seed=seed, T=40, obs_every=4, max_range=40.0)
    state = f.initial_state(P, run.truth[0])
    r = np.random.default_rng(0)
    for u, obs in run.steps[:20]:
        state, _ = f.step(state, u, obs, r)
    state = f.materialise(state)
    state = replace(state, pose_covs=_spd(rng, P, 3, 1e6),
                    log_weights=normalise_log_weights(rng.standard_normal(P)))
    lm = state.landmarks
    lm.active[::3, 0] = False                                            # some particles lack one id
    u, obs = run.steps[23]
    ids = obs.ids.copy()
    ids[0] = -1
    ids[-1] = 97                                                         # new everywhere
    obs = replace(obs, ids=ids)
    return state, u, obs


@pytest.mark.parametrize('alg, fold, empty', [('fastslam2', 'sequential', False), ('fastslam1', 'sequential', False),
                                              ('fastslam2', 'stacked', False), ('fastslam2', 'stacked', True)])
def test_fused_known_association_step_equals_the_reference(alg, fold, empty):
    """``empty``: particle 0 holds no landmark, so it has no associated observation (the stacked
    fold keeps its prior and the reference samples every particle from psd_sqrt3(P⁺))."""
    state, u, obs = _one_step_case()
    if empty:
        state.landmarks.active[0] = False
    f_np = _f2(Kernels.NUMPY, algorithm=alg, proposal_fold=fold)
    f_nb = _f2(Kernels.NUMBA, algorithm=alg, proposal_fold=fold)
    before = (state.poses.copy(), state.landmarks.means.copy(), state.landmarks.seen.copy())
    for ratio in (1e-9, 1.0):                                             # without and with resampling
        f_np.cfg = replace(f_np.cfg, resample_ess_ratio=ratio)
        f_nb.cfg = replace(f_nb.cfg, resample_ess_ratio=ratio)
        a, ia = f_np.step(state, u, obs, np.random.default_rng(3))
        b, ib = f_nb.step(state, u, obs, np.random.default_rng(3))
        assert ia.resampled == ib.resampled == (ratio > 0.5)
        assert (ia.num_associated, ia.num_new_landmarks, ia.num_observations) == \
            (ib.num_associated, ib.num_new_landmarks, ib.num_observations)
        assert ia.ess == pytest.approx(ib.ess, rel=1e-12)
        if ia.parents is not None:
            assert np.array_equal(ia.parents, ib.parents)
        close(b.poses, a.poses, atol=1e-13)
        close(b.log_weights, a.log_weights, atol=1e-12)
        for name in ('means', 'covs'):
            close(getattr(b.landmarks, name), getattr(a.landmarks, name), atol=1e-13)
        for name in ('active', 'kind', 'ids', 'seen', 'missed'):
            assert np.array_equal(getattr(b.landmarks, name), getattr(a.landmarks, name)), name
        assert np.array_equal(np.isnan(b.landmarks.extents), np.isnan(a.landmarks.extents))
        assert not b.pose_covs.any()
    # the state handed in is never modified (the kernel works on the step's private copy)
    for x, y in zip(before, (state.poses, state.landmarks.means, state.landmarks.seen)):
        assert np.array_equal(x, y)


def test_repeated_ids_and_lines_take_the_reference_path():
    state, u, obs = _one_step_case(seed=8)
    ids = obs.ids.copy()
    ids[1] = ids[2]
    rep = replace(obs, ids=ids)
    f_np, f_nb = _f2(Kernels.NUMPY), _f2(Kernels.NUMBA)
    a, _ = f_np.step(state, u, rep, np.random.default_rng(1))
    b, _ = f_nb.step(state, u, rep, np.random.default_rng(1))
    close(b.poses, a.poses, atol=1e-13)
    close(b.landmarks.means, a.landmarks.means, atol=1e-13)
    kind = obs.kind.copy()
    kind[0] = LandmarkKind.LINE                                          # a mixed step: not fused
    assert f_nb._fused_ok(obs) and not f_nb._fused_ok(replace(obs, kind=kind))


@pytest.mark.parametrize('alg, fold', [('fastslam2', 'sequential'), ('fastslam1', 'sequential'),
                                       ('fastslam2', 'stacked')])
def test_seeded_run_follows_the_same_path(alg, fold):
    """Whole toy run (deferred prediction, resampling): the numba path stays on the numpy path.
    The landmark initialisation's G_z R G_zᵀ differs from numpy's BLAS product in the last bit,
    so poses are compared to 1e-7 m, not bitwise; the resampling steps and ancestors must agree."""
    run = tw.point_world(seed=1, T=300)
    out = {}
    for k in (Kernels.NUMPY, Kernels.NUMBA):
        f = _f2(k, algorithm=alg, proposal_fold=fold)
        est, state, infos = tw.run_filter(f, run, P=20, seed=2)
        out[k] = est, state, [i.parents for i in infos if i.resampled]
    (ea, sa, pa), (eb, sb, pb) = out[Kernels.NUMPY], out[Kernels.NUMBA]
    assert len(pa) == len(pb) > 0
    assert all(np.array_equal(x, y) for x, y in zip(pa, pb))
    close(eb, ea, rtol=0, atol=1e-7)
    close(sb.landmarks.means, sa.landmarks.means, rtol=0, atol=1e-7)


def test_unknown_association_hooks_follow_the_reference():
    """Unknown association is not fused: the generic step calls the kernel hooks (prediction,
    proposal, sampler, landmark update / init); the run stays on the reference's path."""
    run = tw.point_world(seed=3, T=160, known=False)
    out = []
    for k in (Kernels.NUMPY, Kernels.NUMBA):
        f = make_filter(FilterConfig(algorithm='fastslam2', association=Association.UNKNOWN,
                                     landmark_min_seen=2, kernels=k),
                        tw.car())
        est, state, infos = tw.run_filter(f, run, P=10, seed=4)
        out.append((est, state, sum(i.resampled for i in infos)))
    (ea, sa, ra), (eb, sb, rb) = out
    assert ra == rb
    close(eb, ea, rtol=0, atol=1e-7)
    assert np.array_equal(sa.landmarks.active, sb.landmarks.active)
