"""End-to-end behaviour of the four estimators on the toy world."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp

from stsoslam_offline.config import Association, FilterConfig
from stsoslam_offline.errors import ConfigError, FilterError
from stsoslam_offline.filters import FILTERS, best_particle_landmarks, make_filter
from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.models.motion import CarModel, OdometryModel
from stsoslam_offline.types import ControlInput, LandmarkKind, LandmarkObservations

from . import toy_world as tw

ALGS = list(FILTERS)


def _filter(alg, **kw):
    cfg = FilterConfig(algorithm=alg, **{'association': Association.KNOWN, **kw})
    return make_filter(cfg, tw.car())


@pytest.mark.parametrize('alg', ALGS)
@pytest.mark.parametrize('model', ['car', 'odometry'])
def test_zero_noise_no_observations_equals_dead_reckoning(alg, model):
    if model == 'car':
        mm = CarModel(2.0, 0.0, 0.0)
        us = [np.array([2.0, 0.1 * np.sin(0.1 * k)]) for k in range(60)]
    else:
        mm = OdometryModel(0, 0, 0, 0, 0, 0)
        us = [np.array([0.2, 0.01, 0.05 + 0.01 * np.cos(k)]) for k in range(60)]
    f = make_filter(FilterConfig(algorithm=alg), mm)
    x0 = np.array([1.0, -2.0, 3.0])
    state = f.initial_state(7, x0)
    rng = np.random.default_rng(0)
    dr = x0.copy()
    for k, u in enumerate(us):
        state, info = f.step(state, ControlInput(u, 0.1), LandmarkObservations.empty(k * 0.1), rng)
        dr = mm.f(dr, u, None, 0.1)
        assert not info.resampled
    state = f.materialise(state)
    np.testing.assert_allclose(state.poses, np.tile(dr, (7, 1)), atol=1e-9)
    np.testing.assert_allclose(state.pose_covs, 0.0, atol=1e-12)
    np.testing.assert_allclose(f.estimate(state), dr, atol=1e-9)


@pytest.mark.parametrize('alg', ALGS)
def test_known_association_tracks_the_toy_world(alg):
    run = tw.point_world(seed=1)
    f = _filter(alg)
    est, state, infos = tw.run_filter(f, run, P=20, seed=2)
    # dead reckoning with these controls drifts far more than the filters
    dr = [run.truth[0]]
    for u, _ in run.steps:
        dr.append(tw.car().f(dr[-1], u.u, None, u.dt))
    dr_ate = tw.ate(np.array(dr), run.truth)
    err = tw.ate(est, run.truth)
    assert err < 0.8, (alg, err, dr_ate)
    assert err < 0.5 * dr_ate
    assert abs(float(logsumexp(state.log_weights))) < 1e-9
    for info in infos:
        assert 0 < info.ess <= 20 + 1e-9
    lm = best_particle_landmarks(state)
    assert len(lm) == len(set(int(i) for i in np.concatenate([o.ids for _, o in run.steps])))
    true = run.landmarks[lm.ids]
    assert np.sqrt(np.mean(np.sum((lm.means - true) ** 2, axis=1))) < 1.0
    assert np.all(np.linalg.eigvalsh(lm.covs) > 0)


@pytest.mark.parametrize('alg', ['fastslam2', 'stsoslam'])
def test_unknown_association_points(alg):
    run = tw.point_world(seed=3, known=False)
    f = make_filter(FilterConfig(algorithm=alg, association=Association.UNKNOWN, landmark_min_seen=2,
                                 gate_reject=9.0, gate_augment=30.0), tw.car())
    est, state, infos = tw.run_filter(f, run, P=15, seed=4)
    assert tw.ate(est, run.truth) < 1.0
    lm = best_particle_landmarks(state)
    # no duplicated landmarks: each true landmark explained by one map landmark within 1 m
    d = np.linalg.norm(lm.means[:, None, :] - run.landmarks[None], axis=-1)
    assert np.all(d.min(axis=1) < 1.0)
    assert len(lm) <= len(run.landmarks)


@pytest.mark.parametrize('alg', ['fastslam2', 'cdfastslam', 'stsoslam'])
def test_unknown_association_lines_in_a_room(alg):
    run = tw.room_world(seed=5)
    f = make_filter(FilterConfig(algorithm=alg, association=Association.UNKNOWN,
                                 sensor_max_range_m=40.0, sensor_fov_deg=360.0), tw.car())
    est, state, infos = tw.run_filter(f, run, P=10, seed=6)
    assert tw.ate(est, run.truth) < 0.8
    lm = best_particle_landmarks(state)
    assert np.all(lm.kind == LandmarkKind.LINE)
    assert len(lm) == 4
    # normalised output: rho >= 0 and each wall found with its extent
    assert np.all(lm.means[:, 0] >= 0)
    for rho, alpha in run.landmarks:
        k = np.argmin(np.abs(wrap_angle(lm.means[:, 1] - alpha)))
        assert abs(lm.means[k, 0] - rho) < 0.5
        length = np.linalg.norm(lm.segments[k, 1] - lm.segments[k, 0])
        assert 20.0 < length < 40.0          # the walls are 32 m long; seen in full from inside


def test_state_handed_out_is_never_modified():
    run = tw.point_world(seed=7, T=40)
    f = _filter('stsoslam')
    rng = np.random.default_rng(0)
    state = f.initial_state(5, run.truth[0])
    snapshots = []
    for u, obs in run.steps:
        new, _ = f.step(state, u, obs, rng)
        snapshots.append((state, state.landmarks.means.copy(), state.poses.copy()))
        state = new
    for st, means, poses in snapshots:
        np.testing.assert_array_equal(st.landmarks.means, means)
        np.testing.assert_array_equal(st.poses, poses)


def test_composed_prediction_close_to_per_step_prediction():
    f1 = _filter('stsoslam', compose_max_steps=1)
    f16 = _filter('stsoslam', compose_max_steps=16)
    rng = np.random.default_rng(0)
    s1 = f1.initial_state(3, np.array([0.0, 0.0, 3.1]))
    s16 = f16.initial_state(3, np.array([0.0, 0.0, 3.1]))
    for k in range(10):
        u = ControlInput(np.array([3.0, 0.2 * np.sin(k)]), 0.1)
        s1, _ = f1.step(s1, u, LandmarkObservations.empty(), rng)
        s16, _ = f16.step(s16, u, LandmarkObservations.empty(), rng)
    assert len(s16.pending) == 10 and not s1.pending
    assert np.all(np.isnan(s16.pose_covs))
    m = f16.materialise(s16)
    np.testing.assert_allclose(wrap_angle(m.poses - s1.poses), 0, atol=2e-3)
    np.testing.assert_allclose(m.pose_covs, s1.pose_covs, rtol=0.05, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(m.pose_covs) > -1e-12)


def test_capacity_grows_and_keeps_landmarks():
    f = _filter('fastslam2', landmark_capacity=2)
    state = f.initial_state(3)
    rng = np.random.default_rng(0)
    z = np.column_stack((np.linspace(2, 10, 9), np.linspace(-1, 1, 9)))
    obs = LandmarkObservations.points(0.0, z, np.tile(np.diag([0.01, 1e-4]), (9, 1, 1)), np.arange(9))
    state, info = f.step(state, ControlInput(np.array([0.0, 0.0]), 0.1), obs, rng)
    assert state.landmarks.capacity >= 9
    assert info.num_new_landmarks == 9
    assert state.landmarks.active.sum(axis=1).tolist() == [9, 9, 9]
    lm = best_particle_landmarks(state)
    np.testing.assert_array_equal(np.sort(lm.ids), np.arange(9))


def test_errors():
    with pytest.raises(ConfigError, match='filter.algorithm'):
        make_filter(FilterConfig(algorithm='ekfslam'), tw.car())
    f = make_filter(FilterConfig(algorithm='stsoslam'), tw.car(),
                    observation_models={LandmarkKind.POINT: tw.RangeBearingModel()})
    state = f.initial_state(2)
    line_obs = LandmarkObservations(1.0, np.array([[1.0, 0.0]]), np.eye(2)[None] * 0.01,
                                    np.array([LandmarkKind.LINE], np.int8), np.array([-1]),
                                    np.full((1, 2, 2), np.nan))
    with pytest.raises(FilterError, match='LINE'):
        f.step(state, ControlInput(np.array([1.0, 0.0]), 0.1), line_obs, np.random.default_rng(0))


def test_clutter_landmark_stays_tentative_and_is_pruned():
    run = tw.point_world(seed=8, known=False, T=200)
    # one clutter sighting at step 40, 6 m ahead: nothing is there afterwards
    u, obs = run.steps[39]
    clutter = np.array([[6.0, 0.05]])
    z = np.vstack((obs.z, clutter))
    run.steps[39] = (u, LandmarkObservations.points(obs.stamp, z, np.tile(obs.R[:1], (z.shape[0], 1, 1))))
    f = make_filter(FilterConfig(algorithm='stsoslam', association=Association.UNKNOWN,
                                 gate_reject=9.0, gate_augment=30.0, landmark_min_seen=2,
                                 landmark_prune_missed=3, sensor_max_range_m=15.0,
                                 sensor_fov_deg=180.0), tw.car())
    rng = np.random.default_rng(0)
    state = f.initial_state(8, run.truth[0])
    for k, (u, o) in enumerate(run.steps):
        state, info = f.step(state, u, o, rng)
        if k == 39:
            pose = run.truth[40]
            world = pose[:2] + 6.0 * np.array([np.cos(pose[2] + 0.05), np.sin(pose[2] + 0.05)])
            lm = state.landmarks
            near = lm.active & (np.linalg.norm(lm.means - world, axis=-1) < 1.5)
            assert near.any(axis=1).all()                      # created in every particle ...
            assert np.all(lm.seen[near] == 1)                  # ... as tentative
    lm = state.landmarks
    near = lm.active & (np.linalg.norm(lm.means - world, axis=-1) < 1.5)
    assert not near.any()                                     # pruned after repeated misses
    assert len(best_particle_landmarks(state)) <= len(run.landmarks)


def test_fastslam1_weights_come_from_the_map():
    run = tw.point_world(seed=9, T=120)
    f = _filter('fastslam1')
    _, state, infos = tw.run_filter(f, run, P=30, seed=1)
    obs_infos = [i for i in infos if i.num_observations]
    assert any(i.ess < 30 - 1e-6 for i in obs_infos)          # observations change the weights
    assert all(i.fading_mean == 1.0 for i in obs_infos)
    assert np.allclose(state.pose_covs, 0)


def test_fading_rises_under_model_mismatch():
    """STSOSLAM's λ stays near 1 with matched noise and rises when the controls are 4× noisier
    than the filter assumes.

    With the literal eq. 7 (``stf_alpha=None``) λ is often > 1 even when matched: the trace ratio
    divides the fluctuation of εᵀε (of the order of tr R) by tr P_zzˣ, small next to R here. The
    default subtracts the sampling excess δ of V (ALGORITHM §3), so matched residuals give λ ≈ 1
    (measured: mean 1.02 here, literal 2.75; ×4 control noise: mean 2.83).
    """
    mean = {}
    for scale in (1.0, 4.0):
        lam = []
        for seed in (11, 12):
            run = tw.point_world(seed=seed, control_noise_scale=scale, obs_every=8)
            _, _, infos = tw.run_filter(_filter('stsoslam'), run, P=10, seed=seed)
            lam += [i.fading_mean for i in infos if i.num_observations]
        mean[scale] = float(np.mean(lam))
        assert max(lam) <= 10.0 and min(lam) >= 1.0
    assert mean[1.0] < 1.3, mean
    assert mean[4.0] > 2.0 * mean[1.0], mean


@pytest.mark.parametrize('order', [1, 2])
def test_cdfastslam_orders(order):
    f = _filter('cdfastslam', cd_order=order)
    assert f.order == order
    run = tw.point_world(seed=13, T=150)
    est, state, _ = tw.run_filter(f, run, P=10, seed=1)
    assert tw.ate(est, run.truth) < 0.8


def test_fused_composed_prediction_equals_the_plain_augmented_set():
    from stsoslam_offline.filters.sigma_points import (augmented_points, dd_moments, noise_points,
                                                       triag)
    for mm, us in ((tw.car(), [np.array([3.0, 0.1 * k]) for k in range(5)]),
                   (OdometryModel(), [np.array([0.3, 0.02 * k, 0.1]) for k in range(5)])):
        f = make_filter(FilterConfig(algorithm='stsoslam'), mm)
        rng = np.random.default_rng(0)
        x = rng.normal(size=(4, 3))
        S = np.linalg.cholesky(np.stack([np.diag(rng.uniform(0.01, 0.1, 3)) for _ in range(4)]))
        ctrl = tuple(ControlInput(u, 0.1) for u in us)
        mean, Sn = f._predict_many(x, S, ctrl)
        Qs = [mm.Q_sqrt(c.u, c.dt) for c in ctrl]
        N = 3 + Qs[0].shape[0] * len(ctrl)
        X, = augmented_points([x], [S], f.h, total_dims=N)
        for Vi, c in zip(noise_points(Qs, f.h, N, offset=3), ctrl):
            X = mm.f(X, c.u, Vi, c.dt)
        # the prefix propagation (points still at the centre are not pushed) is the plain
        # augmented set bit for bit
        X_prefix = f._propagate_prefix(x, S, ctrl, Qs, f.h, Qs[0].shape[0], N)
        np.testing.assert_array_equal(X_prefix, X)
        # ... also from a sampled pose (zero factor: the pose points stay at the centre)
        X0, = augmented_points([x], [np.zeros_like(S)], f.h, total_dims=N)
        for Vi, c in zip(noise_points(Qs, f.h, N, offset=3), ctrl):
            X0 = mm.f(X0, c.u, Vi, c.dt)
        np.testing.assert_array_equal(
            f._propagate_prefix(x, np.zeros_like(S), ctrl, Qs, f.h, Qs[0].shape[0], N), X0)
        # the models' closed-form k-step composition (what _predict_many uses): the same points
        # up to round-off (sums in another order, the heading wrapped once)
        X_cs = mm.compose_steps(augmented_points([x], [S], f.h, total_dims=N)[0],
                                np.array([c.u for c in ctrl]), noise_points(Qs, f.h, N, offset=3),
                                np.array([c.dt for c in ctrl]))
        dX = X_cs - X
        dX[..., 2] = wrap_angle(dX[..., 2])
        np.testing.assert_allclose(dX, 0.0, atol=1e-12)
        m_ref, Y1, Y2 = dd_moments(X, f.h, 2, (False, False, True))
        S_ref = triag(np.concatenate((Y1, Y2), axis=-1))
        np.testing.assert_allclose(mean, m_ref, atol=1e-12)
        np.testing.assert_allclose(Sn @ np.swapaxes(Sn, -1, -2), S_ref @ np.swapaxes(S_ref, -1, -2),
                                   atol=1e-12)


@pytest.mark.parametrize('prune_confirmed', [False, True])
def test_life_cycle_prunes_tentative_and_optionally_confirmed(prune_confirmed):
    from stsoslam_offline.types import LandmarkSet
    f = make_filter(FilterConfig(algorithm='fastslam2', landmark_min_seen=2, landmark_prune_missed=5,
                                 sensor_max_range_m=20.0, sensor_fov_deg=180.0,
                                 landmark_prune_confirmed=prune_confirmed), tw.car())
    lm = LandmarkSet.empty(1, 4)
    lm.active[0, :3] = True
    lm.means[0, :3] = [[5.0, 0.0], [6.0, 1.0], [-5.0, 0.0]]     # two ahead, one behind (not in view)
    lm.seen[0, :3] = [3, 1, 1]
    lm.missed[0, :3] = [7, 5, 5]
    has = np.zeros((1, 0), bool)
    f._life_cycle(lm, np.zeros((1, 3)), has, np.zeros((1, 0), np.intp))
    np.testing.assert_array_equal(lm.missed[0, :3], [8, 6, 5])      # only landmarks in view miss
    assert lm.active[0, 0] == (not prune_confirmed)                  # confirmed: 8 - 3 >= 5
    assert not lm.active[0, 1]                                       # tentative: 6 - 1 >= 5
    assert lm.active[0, 2]                               # not in view: no miss, 5 - 1 < 5, kept
