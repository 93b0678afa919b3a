"""The ACFR simulator: route following, sensor limits, seeding, pairing, mismatch variants."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stsoslam_offline.errors import ConfigError
from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.simulation.acfr import (SimConfig, SimulationError, World, car_model, drive,
                                              generated_world, load_webmap, paper_config, range_bearing,
                                              simulate)

WORLD = generated_world(0)
SHORT = paper_config(max_steps=2400)          # 60 s of driving, 300 observation updates


def test_generated_world_has_the_webmap_size():
    assert WORLD.landmarks.shape == (35, 2) and WORLD.waypoints.shape == (17, 2)
    assert WORLD.generated and 'generated' in WORLD.source
    ext = np.ptp(np.vstack((WORLD.landmarks, WORLD.waypoints)), axis=0)
    assert np.all(ext > 150) and np.all(ext < 260)
    d = np.linalg.norm(WORLD.landmarks[:, None] - WORLD.landmarks[None], axis=-1)
    assert d[np.triu_indices(35, 1)].min() > 8.0


def test_vehicle_reaches_every_waypoint_in_order_for_two_laps():
    route = drive(WORLD, paper_config())
    assert route.laps_completed == 2
    for j, w in enumerate(WORLD.waypoints):
        d = np.hypot(*(route.poses[:, :2] - w).T)
        assert d.min() < 1.0 + 3.0 * 0.025, f'waypoint {j} never reached'
    # waypoint index steps 0..16, 0..16 and never skips one
    wp = route.waypoint
    jumps = np.diff(wp)
    assert set(np.unique(jumps)) <= {0, 1, -16}
    assert np.sum(jumps == -16) == 1
    # steering and steering-rate limits hold
    G = route.controls[:, 1]
    assert np.abs(G).max() <= np.radians(30) + 1e-12
    assert np.abs(np.diff(G)).max() <= np.radians(20) * 0.025 + 1e-12


def test_truth_follows_the_car_model():
    route = drive(WORLD, SHORT)
    V, G = route.controls.T
    pred = car_model(route.poses[:-1], V, G, 0.025, 4.0)
    np.testing.assert_allclose(pred[:, :2], route.poses[1:, :2], atol=1e-9)
    assert np.abs(wrap_angle(pred[:, 2] - route.poses[1:, 2])).max() < 1e-9


def test_observations_respect_range_and_field_of_view():
    cfg = replace(SHORT, max_range_m=25.0, fov_deg=120.0)
    run = simulate(WORLD, cfg, 3)
    for k, t in enumerate(run.obs_steps):
        ids = run.obs_ids[run.obs_offsets[k]:run.obs_offsets[k + 1]]
        z = range_bearing(run.true_poses[t + 1], WORLD.landmarks)
        inside = (z[:, 0] < 25.0) & (np.abs(z[:, 1]) < np.radians(60.0))
        assert set(ids.tolist()) == set(np.flatnonzero(inside).tolist())
    assert run.obs_z.shape[0] > 0


def test_observation_counts_and_noise_are_plausible():
    run = simulate(WORLD, SHORT, 1)
    assert run.num_observation_updates == 2400 // 8
    assert np.all(run.obs_steps == np.arange(7, 2400, 8))
    per_update = np.diff(run.obs_offsets)
    assert per_update.max() <= 35 and per_update.mean() > 0.5
    # residuals against the truth have the configured spread
    res = []
    for k, t in enumerate(run.obs_steps):
        a, b = run.obs_offsets[k], run.obs_offsets[k + 1]
        z = range_bearing(run.true_poses[t + 1], WORLD.landmarks[run.obs_ids[a:b]])
        res.append(np.column_stack((run.obs_z[a:b, 0] - z[:, 0], wrap_angle(run.obs_z[a:b, 1] - z[:, 1]))))
    res = np.vstack(res)
    assert res.shape[0] > 200
    assert abs(res[:, 0].std() / 0.4 - 1) < 0.15
    assert abs(res[:, 1].std() / np.radians(5) - 1) < 0.15
    ctrl = run.controls - run.true_controls
    assert abs(ctrl[:, 0].std() / 0.3 - 1) < 0.1 and abs(ctrl[:, 1].std() / np.radians(3) - 1) < 0.1


def test_float_timer_observes_every_ninth_step_like_octave():
    run = simulate(WORLD, replace(SHORT, observe_timer='float'), 0)
    assert np.all(np.diff(run.obs_steps) == 9)


def test_same_seed_identical_run_other_seed_differs():
    a, b, c = simulate(WORLD, SHORT, 5), simulate(WORLD, SHORT, 5), simulate(WORLD, SHORT, 6)
    np.testing.assert_array_equal(a.controls, b.controls)
    np.testing.assert_array_equal(a.obs_z, b.obs_z)
    assert not np.allclose(a.controls, c.controls)
    # the truth is driven by the noise-free control: identical across seeds (Bailey's scheme)
    np.testing.assert_array_equal(a.true_poses, c.true_poses)


def test_paired_noise_levels_share_the_standard_draws():
    lo = simulate(WORLD, paper_config(0.1, 3.0, max_steps=800), 2)
    hi = simulate(WORLD, paper_config(0.4, 8.0, max_steps=800), 2)
    np.testing.assert_array_equal(lo.obs_ids, hi.obs_ids)
    np.testing.assert_array_equal(lo.controls, hi.controls)
    truth = np.vstack([range_bearing(lo.true_poses[t + 1],
                                     WORLD.landmarks[lo.obs_ids[lo.obs_offsets[k]:lo.obs_offsets[k + 1]]])
                       for k, t in enumerate(lo.obs_steps)])
    e_lo = (lo.obs_z[:, 0] - truth[:, 0]) / 0.1
    e_hi = (hi.obs_z[:, 0] - truth[:, 0]) / 0.4
    np.testing.assert_allclose(e_lo, e_hi, atol=1e-9)


def test_steps_iterator_yields_every_control_and_the_observation_updates():
    run = simulate(WORLD, paper_config(max_steps=100), 0)
    items = list(run.steps())
    assert len(items) == 100
    with_obs = [t for t, (_, o) in enumerate(items) if o.count]
    assert with_obs == [t for t in run.obs_steps if np.diff(run.obs_offsets)[list(run.obs_steps).index(t)] > 0]
    u, obs = items[run.obs_steps[0]]
    assert u.dt == 0.025 and u.u.shape == (2,)
    if obs.count:
        np.testing.assert_allclose(obs.R[0], run.R)
        assert np.all(obs.ids >= 0)


def test_noise_scale_makes_true_noise_larger_than_assumed():
    run = simulate(WORLD, replace(SHORT, control_noise_scale=2.0), 1)
    np.testing.assert_allclose(run.Q, paper_config().Q)      # the filters are told the nominal noise
    d = run.controls - run.true_controls
    assert abs(d[:, 0].std() / 0.6 - 1) < 0.1


def test_wheel_slip_over_reports_distance_in_bursts():
    cfg = replace(SHORT, slip_bursts_per_min=6.0)
    run = simulate(WORLD, cfg, 4)
    assert run.slip.any() and not run.slip.all()
    ratio = 3.0 / run.true_controls[run.slip, 0]           # reported / true speed
    assert ratio.min() >= 1.1 - 1e-9 and ratio.max() <= 1.4 + 1e-9
    np.testing.assert_allclose(run.true_controls[~run.slip, 0], 3.0)
    # the truth really moved less while slipping
    step_len = np.hypot(*np.diff(run.true_poses[:, :2], axis=0).T)
    assert step_len[run.slip].mean() < step_len[~run.slip].mean()


def test_outliers_are_flagged_and_rare():
    run = simulate(WORLD, replace(SHORT, outlier_prob=0.05), 2)
    frac = run.obs_outlier.mean()
    assert 0.01 < frac < 0.12
    assert np.all(run.obs_z[:, 0] >= 0) and np.all(run.obs_z[:, 0] <= 40.0 + 5.0)


def test_webmap_parser(tmp_path):
    p = tmp_path / 'map.mat'
    p.write_text('#type columns rows\nlm 2 2\n1 2\n3 4\n\nwp 2 1\n5 6\n')
    w = load_webmap(p)
    np.testing.assert_array_equal(w.landmarks, [[1, 2], [3, 4]])
    np.testing.assert_array_equal(w.waypoints, [[5, 6]])
    p.write_text('lm 2 2\n1 2\n3 4\nwp 2 10\n5 6\n')
    with pytest.raises(SimulationError, match=r"map\.mat:4: block 'wp' declares 10 columns but lists 1"):
        load_webmap(p)
    p.write_text('lm 2 1\n1 x\n')
    with pytest.raises(SimulationError, match=r'map\.mat:2: expected numbers'):
        load_webmap(p)


def test_unreachable_route_is_an_error():
    w = World(np.zeros((1, 2)), np.array([[0.0, 5.0]]), "tiny")      # inside the turning circle
    with pytest.raises(SimulationError, match='route not finished'):
        drive(w, replace(paper_config(), step_limit=4000))


def test_bad_config_is_rejected():
    with pytest.raises(ConfigError, match='observe_timer'):
        SimConfig(observe_timer='octave')
    with pytest.raises(ConfigError, match='outlier_prob'):
        SimConfig(outlier_prob=2.0)


@pytest.mark.realdata
def test_webmap_run_matches_the_octave_counts(shared_data):
    w = load_webmap(shared_data / 'acfr-sim-example-webmap' / 'example_webmap.mat')
    assert w.landmarks.shape == (35, 2) and w.waypoints.shape == (17, 2)
    run = simulate(w, paper_config(observe_timer='float', max_range_m=40.0), 0)
    # ALGORITHM §6: Bailey's code under Octave gives 17,382 steps, 1,931 updates, 32 of 35 seen
    assert run.num_steps == 17382
    assert run.num_observation_updates == 1931
    assert run.landmarks_seen == 32
    assert simulate(w, paper_config(max_range_m=40.0), 0).num_observation_updates == 17382 // 8
