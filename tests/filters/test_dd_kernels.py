"""The compiled sigma-point kernels (filters/dd_kernels.py) against the numpy reference hooks.

Each hook of ``SigmaPointParticleFilter`` / ``STSOSLAM._fading`` is evaluated twice on the same
inputs — ``filter.kernels = 'numpy'`` (the reference) and ``'numba'`` — and the outputs must agree
to ~1e-12 relative: both observation kinds, DD1 (CDFastSLAM) and DD2 (STSOSLAM), ill-conditioned
and singular covariances, zero pose factors, headings and bearings near ±π, lines on both sides
of the robot. A short real-data replay checks the whole filter step.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stsoslam_offline.config import FilterConfig, MotionConfig
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.sigma_points import chol2
from stsoslam_offline.models.motion import make_motion_model
from stsoslam_offline.models.observation import LineModel, RangeBearingModel
from stsoslam_offline.types import ControlInput, LandmarkObservations, LandmarkSet

RTOL = 1e-12
SCANS = 1400          # the first Intel scans of the real-data replay (~300 filter steps)
MODELS = {'point': RangeBearingModel(), 'line': LineModel()}


def _filters(algorithm: str, **kw):
    cfg = FilterConfig(algorithm=algorithm, **kw)
    motion = make_motion_model(MotionConfig())
    return (make_filter(cfg, motion),
            make_filter(dataclasses.replace(cfg, kernels='numba'), motion))


def _pair(order: int):
    """(numpy filter, numba filter) with DD``order`` moments."""
    if order == 2:
        return _filters('stsoslam')
    return _filters('cdfastslam', cd_order=1)


def _close(a, b, rtol=RTOL):
    """|a − b| ≤ rtol · max(|a|, |b|, scale) elementwise, scale = the array's max magnitude
    (entries that cancel to ~0 are compared at the array's scale); NaN where both are NaN."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    assert a.shape == b.shape
    nan = np.isnan(a)
    assert np.array_equal(nan, np.isnan(b))
    scale = max(np.abs(a[~nan]).max(initial=0.0), 1e-300)
    err = np.abs(a - b)[~nan]
    assert (err <= rtol * np.maximum(np.abs(a[~nan]), scale)).all(), float(err.max() / scale)


def _close_factor(a, b):
    """Lower square-root factors (..., 3, 3): their products agree to RTOL of the scale, and the
    factors themselves — the same triangularisation, lower with a non-negative diagonal — to
    RTOL where well conditioned. A factor with a direction 1e-7 of the others is determined by
    the reference (the semi-definite Cholesky of the Gram matrix, ``sigma_points.triag``) only
    to ~eps / (its smallest pivot), so there the entries are compared at 1e-6 of the scale."""
    _close(a @ a.mT, b @ b.mT)
    assert np.all(np.triu(b, 1) == 0.0) and np.all(np.diagonal(b, axis1=-2, axis2=-1) >= 0.0)
    a2 = a.reshape(-1, 3, 3)
    b2 = b.reshape(-1, 3, 3)
    d = np.diagonal(a2, axis1=-2, axis2=-1)
    scale = np.abs(a2).max(axis=(1, 2), keepdims=True)
    good = (d.min(axis=1) > 1e-4 * scale[:, 0, 0]) | (scale[:, 0, 0] == 0)
    assert good.sum() >= good.size // 3                          # most rows are compared tightly
    _close(a2[good], b2[good])
    assert (np.abs(a2 - b2) <= 1e-6 * np.maximum(scale, 1e-300)).all()


def _angle(rng, n):
    """Angles with a third of them within 1e-9 of ±π."""
    a = rng.uniform(-np.pi, np.pi, n)
    k = n // 3
    a[:k] = np.pi - rng.uniform(0, 1e-9, k)
    a[k:2 * k] = -np.pi + rng.uniform(0, 1e-9, k)
    return rng.permutation(a)


def _lower3(rng, n):
    """(n, 3, 3) lower factors: random, ill-conditioned (one direction 1e-7 of the others),
    rank-deficient (a zero column) and zero (a sampled pose)."""
    S = np.tril(rng.normal(scale=0.05, size=(n, 3, 3)))
    S[:, range(3), range(3)] = np.abs(S[:, range(3), range(3)]) + 1e-3
    S[0::4, :, 1] *= 1e-7
    S[1::4, :, 2] = 0.0
    S[2::4] = 0.0
    S[3::8, :, 1:] = 0.0                 # rank one: the second pivot of the update is round-off
    return S


def _spd2(rng, n, scale=0.1):
    """(n, 2, 2) covariances: random SPD, nearly singular (condition 1e12), singular, zero."""
    A = rng.normal(scale=scale, size=(n, 2, 2))
    C = A @ A.mT + 1e-4 * scale * np.eye(2)
    v = rng.normal(size=(n, 2))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    thin = scale ** 2 * v[:, :, None] * v[:, None, :]
    C[0::5] = thin[0::5] + 1e-12 * scale ** 2 * np.eye(2)
    C[1::5] = thin[1::5]
    C[2::5] = 0.0
    return C


def _landmarks(rng, kind: str, poses):
    """Landmarks 0.5–12 m from the poses (points) or lines on either side, α near ±π for some."""
    n = poses.shape[0]
    if kind == 'point':
        r = rng.uniform(0.5, 12.0, n)
        b = rng.uniform(-np.pi, np.pi, n)
        return np.stack((poses[:, 0] + r * np.cos(b), poses[:, 1] + r * np.sin(b)), axis=-1)
    al = _angle(rng, n)
    rho = rng.uniform(-8.0, 8.0, n)
    return np.stack((rho, al), axis=-1)


def _obs_for(rng, kind: str, poses, mu):
    model = MODELS[kind]
    z = model.h(poses, mu) + rng.normal(scale=[0.05, 0.02], size=mu.shape)
    z[..., 1] = (z[..., 1] + np.pi) % (2 * np.pi) - np.pi
    return z


def _noise(rng, n):
    s = rng.uniform(0.01, 0.1, (n, 2))
    c = rng.uniform(-0.5, 0.5, n) * s[:, 0] * s[:, 1]
    R = np.empty((n, 2, 2))
    R[:, 0, 0] = s[:, 0] ** 2
    R[:, 1, 1] = s[:, 1] ** 2
    R[:, 0, 1] = R[:, 1, 0] = c
    return R


def _case(seed: int, kind: str, n: int = 40):
    rng = np.random.default_rng(seed)
    poses = np.column_stack((rng.uniform(-5, 5, (n, 2)), _angle(rng, n)))
    S = _lower3(rng, n)
    mu = _landmarks(rng, kind, poses)
    Sig = _spd2(rng, n)
    z = _obs_for(rng, kind, poses, mu)
    R = _noise(rng, n)
    return rng, poses, S, mu, Sig, z, R


@pytest.mark.parametrize('order', [1, 2])
@pytest.mark.parametrize('kind', ['point', 'line'])
def test_innovation_matches_numpy(kind, order):
    f_np, f_nb = _pair(order)
    _, poses, S, mu, Sig, _, _ = _case(1, kind)
    model = MODELS[kind]
    ref = f_np._innovation(poses, S, mu, Sig, model)
    out = f_nb._innovation(poses, S, mu, Sig, model)
    for a, b in zip(ref, out):
        _close(a, b)
    # broadcast leading shapes (the fading / association calls): (P, 1, …) against (P, K, …)
    mu2 = np.stack((mu, mu[::-1]), axis=1)
    Sig2 = np.stack((Sig, Sig[::-1]), axis=1)
    ref = f_np._innovation(poses[:, None, :], S[:, None], mu2, Sig2, model)
    out = f_nb._innovation(poses[:, None, :], S[:, None], mu2, Sig2, model)
    assert out[0].shape == (poses.shape[0], 2, 2) and out[1].shape == (poses.shape[0], 2, 2, 2)
    for a, b in zip(ref, out):
        _close(a, b)


@pytest.mark.parametrize('order', [1, 2])
@pytest.mark.parametrize('kind', ['point', 'line'])
def test_proposal_update_matches_numpy(kind, order):
    f_np, f_nb = _pair(order)
    _, poses, S, mu, Sig, z, R = _case(2, kind)
    model = MODELS[kind]
    # one observation for all particles (the sequential fold's call) and one per row
    for zz, RR in ((z[0], R[0]), (z, R)):
        ref = f_np._proposal_update(poses, S, mu, Sig, zz, RR, chol2(RR), model)
        out = f_nb._proposal_update(poses, S, mu, Sig, zz, RR, chol2(RR), model)
        _close(ref[0], out[0])
        _close_factor(ref[1], out[1])
        _close(ref[2], out[2])
        assert np.all(out[0][:, 2] >= -np.pi) and np.all(out[0][:, 2] < np.pi)


@pytest.mark.parametrize('order', [1, 2])
@pytest.mark.parametrize('kind', ['point', 'line'])
def test_landmark_update_matches_numpy(kind, order):
    f_np, f_nb = _pair(order)
    _, poses, _, mu, Sig, z, R = _case(3, kind)
    model = MODELS[kind]
    ref = f_np._landmark_update(poses, mu, Sig, z, R, chol2(R), model)
    out = f_nb._landmark_update(poses, mu, Sig, z, R, chol2(R), model)
    for a, b in zip(ref, out):
        _close(a, b)
    # broadcast shapes: poses (P, 1, 3) against (P, K, 2) landmarks and (1, K, 2) observations
    P = 8
    ref = f_np._landmark_update(poses[:P, None], mu[:2 * P].reshape(P, 2, 2), Sig[:2 * P].reshape(P, 2, 2, 2),
                                z[None, :2], R[None, :2], chol2(R[None, :2]), model)
    out = f_nb._landmark_update(poses[:P, None], mu[:2 * P].reshape(P, 2, 2), Sig[:2 * P].reshape(P, 2, 2, 2),
                                z[None, :2], R[None, :2], chol2(R[None, :2]), model)
    assert out[0].shape == (P, 2, 2) and out[2].shape == (P, 2)
    for a, b in zip(ref, out):
        _close(a, b)


@pytest.mark.parametrize('order', [1, 2])
@pytest.mark.parametrize('kind', ['point', 'line'])
def test_landmark_init_matches_numpy(kind, order):
    f_np, f_nb = _pair(order)
    _, poses, _, _, _, z, R = _case(4, kind)
    z[:, 0] = np.abs(z[:, 0])
    model = MODELS[kind]
    ref = f_np._landmark_init(poses, z, R, model)
    out = f_nb._landmark_init(poses, z, R, model)
    for a, b in zip(ref, out):
        _close(a, b)
    np.testing.assert_array_equal(out[1], out[1].mT)        # symmetric (sym)


def _fold_inputs(seed: int, P: int = 12, M: int = 7, L: int = 10):
    """A step with mixed kinds: landmark tables (P, L), slots, a partly confirmed mask."""
    rng = np.random.default_rng(seed)
    xbar = np.column_stack((rng.uniform(-3, 3, (P, 2)), _angle(rng, P)))
    S = _lower3(rng, P)
    kinds = np.array([0, 1, 1, 0, 1, 1, 0][:M], np.int8)
    means = np.empty((P, L, 2))
    means[:, :L // 2] = xbar[:, None, :2] + rng.uniform(-8, 8, (P, L // 2, 2))
    means[:, L // 2:, 0] = rng.uniform(-6, 6, (P, L - L // 2))
    means[:, L // 2:, 1] = rng.uniform(-np.pi, np.pi, (P, L - L // 2))
    covs = _spd2(rng, P * L).reshape(P, L, 2, 2)
    slot = np.where(kinds[None, :] == 0, rng.integers(0, L // 2, (P, M)),
                    rng.integers(L // 2, L, (P, M)))
    confirmed = rng.random((P, M)) < 0.7
    confirmed[:, 2] = True                                    # a column all particles have
    confirmed[3] = False                                      # a particle with none
    z = np.empty((M, 2))
    for j in range(M):
        z[j] = _obs_for(rng, 'point' if kinds[j] == 0 else 'line', xbar[0], means[0, slot[0, j]])
    R = _noise(rng, M)
    lm = LandmarkSet.empty(P, L)
    lm = dataclasses.replace(lm, means=means, covs=covs, kind=np.where(np.arange(L) < L // 2, 0, 1)
                             .astype(lm.kind.dtype)[None].repeat(P, 0),
                             active=np.ones((P, L), bool), seen=np.full((P, L), 3, lm.seen.dtype))
    obs = LandmarkObservations(0.0, z, R, kinds, np.arange(M), np.zeros((M, 2, 2)))
    return xbar, S, lm, obs, slot, confirmed


@pytest.mark.parametrize('order', [1, 2])
def test_sequential_fold_matches_numpy(order):
    f_np, f_nb = _pair(order)
    xbar, S, lm, obs, slot, confirmed = _fold_inputs(5)
    R_sqrt = chol2(obs.R)
    lw_np = np.linspace(-3.0, -1.0, xbar.shape[0])
    lw_nb = lw_np.copy()
    x_np, S_np = f_np._sequential_proposal(xbar, S, lm, obs, slot, confirmed, R_sqrt, lw_np)
    x_nb, S_nb = f_nb._sequential_proposal(xbar, S, lm, obs, slot, confirmed, R_sqrt, lw_nb)
    _close(x_np, x_nb)
    _close_factor(S_np, S_nb)
    _close(lw_np, lw_nb)
    np.testing.assert_array_equal(x_nb[3], xbar[3])          # no confirmed observation: the prior
    np.testing.assert_array_equal(S_nb[3], S[3])
    assert lw_nb[3] == np.linspace(-3.0, -1.0, xbar.shape[0])[3]


@pytest.mark.parametrize('alpha', [0.01, None])
def test_fading_matches_numpy(alpha):
    f_np, f_nb = _filters('stsoslam', stf_alpha=alpha)
    xbar, S, lm, obs, slot, confirmed = _fold_inputs(6)
    P = xbar.shape[0]
    stf_v = np.where(np.arange(P) % 2 == 0, np.nan, 0.3)      # first update and later ones
    lam_np, v_np = f_np._fading(xbar, S, lm, obs, slot, confirmed, stf_v)
    lam_nb, v_nb = f_nb._fading(xbar, S, lm, obs, slot, confirmed, stf_v)
    _close(lam_np, lam_nb)
    _close(v_np, v_nb)
    assert lam_nb[3] == 1.0 and np.isnan(v_nb[3]) == np.isnan(stf_v[3])
    # λ strictly inside (1, λ_max), so that every sum reaches the compared value (not the clip)
    f_np, f_nb = _filters('stsoslam', stf_alpha=alpha, stf_lambda_max=1e12)
    S_small = S * 1e-3
    lam_np, _ = f_np._fading(xbar, S_small, lm, obs, slot, confirmed, stf_v)
    lam_nb, _ = f_nb._fading(xbar, S_small, lm, obs, slot, confirmed, stf_v)
    inside = (lam_np > 1.0) & (lam_np < 1e12)
    assert inside.sum() >= P // 2
    _close(lam_np, lam_nb)


@pytest.mark.parametrize('order', [1, 2])
@pytest.mark.parametrize('k', [1, 5])
def test_predict_matches_numpy(order, k):
    f_np, f_nb = _pair(order)
    rng = np.random.default_rng(7)
    P = 9
    poses = np.column_stack((rng.uniform(-5, 5, (P, 2)), _angle(rng, P)))
    S = _lower3(rng, P)
    controls = tuple(ControlInput(np.array([rng.uniform(0, 0.3), rng.normal(0, 0.02),
                                            rng.normal(0, 0.2)]), 0.1) for _ in range(k))
    for S0 in (S, np.zeros_like(S)):
        ref = f_np._predict_many(poses, S0, controls)
        out = f_nb._predict_many(poses, S0, controls)
        _close(ref[0], out[0])
        _close_factor(ref[1], out[1])


def test_other_models_fall_back_to_numpy():
    """A model the kernels do not know is served by the numpy reference."""
    @dataclasses.dataclass(frozen=True)
    class Shifted(RangeBearingModel):
        def h(self, pose, m):
            return super().h(pose, m) + 0.25

    f_np, f_nb = _pair(2)
    _, poses, S, mu, Sig, _, _ = _case(8, 'point', n=6)
    ref = f_np._innovation(poses, S, mu, Sig, Shifted())
    out = f_nb._innovation(poses, S, mu, Sig, Shifted())
    for a, b in zip(ref, out):
        np.testing.assert_array_equal(a, b)


@pytest.mark.realdata
def test_replay_first_intel_steps_match(shared_data, tmp_path):
    """The whole filter step with both kernels on the first ~300 Intel filter steps (inputs
    recorded from the pipeline on the log's first scans): the same particle poses to 1e-9."""
    import stsoslam_offline.mapjob as mapjob
    from stsoslam_offline.bench.replay import load_inputs, record_inputs, replay

    whole = mapjob.paired_scans

    def first_scans(path, cfg, meta_out=None):
        for i, item in enumerate(whole(path, cfg, meta_out)):
            if i >= SCANS:
                return
            yield item

    mapjob.paired_scans = first_scans            # record_inputs imports it at call time
    try:
        record_inputs(shared_data / 'intel-lab' / 'intel.orig.bag', tmp_path / 'in.npz')
    finally:
        mapjob.paired_scans = whole
    d = load_inputs(tmp_path / 'in.npz')
    assert len(d["steps"]) > 250
    a = replay(tmp_path / 'in.npz', inputs=d, kernels='numpy')
    b = replay(tmp_path / 'in.npz', inputs=d, kernels='numba')
    np.testing.assert_allclose(b['poses'], a['poses'], rtol=0, atol=1e-9)
    np.testing.assert_allclose(b['log_weights'], a['log_weights'], rtol=0, atol=1e-9)
    best_a = a['poses'][np.arange(len(a['poses'])), a['log_weights'].argmax(axis=1)]
    best_b = b['poses'][np.arange(len(b['poses'])), b['log_weights'].argmax(axis=1)]
    np.testing.assert_allclose(best_b, best_a, rtol=0, atol=1e-9)
