"""ICP odometry at fast in-place turns (session 8, issue 6): the coarse rotation search that
checks a poor match (``frontend.icp_turn_search``), the catch-up guess for a burst's late
odometry (``frontend.icp_catchup_guess``), the per-scan quality signal (``last_quality``)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from frontend_scenes import raycast, room
from stsoslam_offline.config import ConfigError, FrontendConfig
from stsoslam_offline.frontend import scanmatch as sm
from stsoslam_offline.frontend.scanmatch import (GridMap, IcpOdometry, IcpResult, pose_scores,
                                                 scan_normals, scan_points, turn_candidates)
from stsoslam_offline.geometry import between, transform_points, wrap_angle

# the L-shaped room with a pillar of test_scanmatch.py
WALLS = np.concatenate((room(10.0, 7.0), [[[4.0, 3.0], [5.0, 3.0]], [[5.0, 3.0], [5.0, 4.0]],
                                          [[5.0, 4.0], [4.0, 4.0]], [[4.0, 4.0], [4.0, 3.0]]]))


def _map(pose, oriented=False):
    pts = scan_points(raycast(WALLS, pose, n_beams=361, fov_deg=360 - 1e-9), 30.0)
    nrm, good = scan_normals(pts, viewpoint=(0.0, 0.0) if oriented else None)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    m = GridMap(8, 0.1, oriented=oriented)
    m.add(transform_points(pose, pts[good]), nrm[good] @ np.array([[c, s], [-s, c]]))
    return m


def test_defaults_are_on_and_stats_unchanged_when_off():
    assert FrontendConfig().icp_turn_search and FrontendConfig().icp_catchup_guess   # session 8
    cfg = FrontendConfig(icp_turn_search=False, icp_catchup_guess=False)
    keys = set(IcpOdometry(cfg).stats.as_dict())
    assert 'turn_fired' not in keys and 'catchup_accepted' not in keys
    on = IcpOdometry(FrontendConfig(icp_turn_search=True, icp_catchup_guess=False)).stats.as_dict()
    assert {'poor', 'turn_searched', 'turn_retried', 'turn_fired', 'catchup_accepted'} <= set(on)


@pytest.mark.parametrize('key,value', [('icp_turn_search_deg', 0.0), ('icp_turn_search_step_deg', -1.0),
                                       ('icp_turn_search_gate_m', 0.0), ('icp_turn_search_gain', 0.0),
                                       ('icp_poor_rmse_m', 0.0), ('icp_poor_inliers', 0),
                                       ('icp_turn_search_stride', 0)])
def test_bad_settings_are_refused(key, value):
    with pytest.raises(ConfigError, match=key):
        FrontendConfig(**{key: value})


def test_turn_candidates_layout():
    c = turn_candidates((1.0, 2.0, math.radians(175.0)), (1.1, 2.1, 0.5), 20.0, 5.0)
    assert c.shape == (10, 3)
    np.testing.assert_array_equal(c[0], (1.1, 2.1, 0.5))
    np.testing.assert_array_equal(c[1:, :2], np.tile((1.0, 2.0), (9, 1)))
    deg = np.degrees(wrap_angle(c[1:, 2] - math.radians(175.0)))
    np.testing.assert_allclose(deg, np.arange(-20.0, 20.1, 5.0), atol=1e-9)
    assert np.all(np.abs(c[:, 2]) <= math.pi)                    # wrapped (175 + 20 deg)


@pytest.mark.parametrize('oriented', [False, True])
def test_pose_scores_kernel_equals_numpy_and_peaks_at_the_truth(rng, oriented):
    ref = np.array([2.0, 2.0, 0.3])
    m = _map(ref, oriented)
    true = np.array([2.3, 1.9, 0.5])
    pts = scan_points(raycast(WALLS, true, n_beams=181, sigma_r=0.005, rng=rng), 30.0)
    poses = np.column_stack((true[0] + rng.normal(0, 0.3, 200), true[1] + rng.normal(0, 0.3, 200),
                             true[2] + rng.normal(0, 0.4, 200)))
    poses = np.vstack((true, poses, [[50.0, -40.0, 1.0]]))      # and one far off the grid
    a = pose_scores(pts, m, poses, 0.05, sensor_xy=(0.1, 0.0), kernel='numpy')
    b = pose_scores(pts, m, poses, 0.05, sensor_xy=(0.1, 0.0), kernel='numba')
    assert a.dtype == np.int64 and a.tobytes() == b.tobytes()
    assert a[-1] == 0
    assert a[0] == a.max() and a[0] > 0.8 * pts.shape[0]
    # the rotation search's profile: the truth wins over a 15 deg offset by far
    prof = pose_scores(pts, m, turn_candidates(tuple(true), tuple(true), 20.0, 1.0)[1:], 0.05)
    assert int(np.argmax(prof)) == 20 and prof[20] > 2 * prof[5]


def _icp_with_map(cfg, ref):
    icp = IcpOdometry(cfg)
    icp.map = _map(ref)
    return icp


def test_turn_search_replaces_a_wrong_minimum(rng):
    cfg = FrontendConfig(icp_turn_search=True)
    ref = np.array([2.5, 2.0, 0.0])
    icp = _icp_with_map(cfg, ref)
    true = np.array([2.5, 2.0, math.radians(4.0)])
    pts = scan_points(raycast(WALLS, true, n_beams=181, sigma_r=0.01, rng=rng), 30.0)
    guess = (2.5, 2.0, math.radians(19.0))                     # 15 deg off, as at Intel 1,527 s
    poor = IcpResult(np.array(guess), 50, 0.064, 6, True)      # what lap 2's match looked like
    res, retried, fired = icp._turn_search(pts, guess, poor, 1.0 / 0.05 ** 2)
    assert retried and fired
    err = between(true, res.pose)
    assert abs(math.degrees(err[2])) < 0.3 and math.hypot(err[0], err[1]) < 0.02
    assert res.inliers > 150 and res.rmse_m < 0.02
    # a good match is left alone: no rotation scores the gain over it
    res2, retried2, fired2 = icp._turn_search(pts, guess, res, 1.0 / 0.05 ** 2)
    assert (res2, retried2, fired2) == (res, False, False)


def test_turn_search_keeps_the_first_match_when_the_retry_is_not_better(rng, monkeypatch):
    cfg = FrontendConfig(icp_turn_search=True)
    icp = _icp_with_map(cfg, np.array([2.5, 2.0, 0.0]))
    pts = scan_points(raycast(WALLS, (2.5, 2.0, 0.0), n_beams=181, sigma_r=0.01, rng=rng), 30.0)
    guess = (2.5, 2.0, math.radians(15.0))
    poor = IcpResult(np.array(guess), 50, 0.064, 6, True)
    worse = IcpResult(np.array((2.5, 2.0, 0.0)), 40, 0.01, 3, True)
    monkeypatch.setattr(sm, 'icp_point_to_line', lambda *a, **k: worse)
    assert icp._turn_search(pts, guess, poor, 1.0) == (poor, True, False)


def test_catchup_without_retry_cannot_recover_a_lost_first_match():
    _, _, st = _turn_in_place(FrontendConfig(icp_catchup_guess=True, icp_catchup_retry=False),
                              np.random.default_rng(1))
    assert st['rejected_correction'] == 1 and st['catchup_accepted'] == 0


def _turn_in_place(cfg, rng, lag_deg=19.5, lead_deg=1.5):
    """An in-place turn of 5 deg per scan; the odometry at scan 6 lags ``lag_deg`` and at scan 7
    has caught up and leads by ``lead_deg`` (a burst of late stamps). Heading errors [deg]."""
    icp = IcpOdometry(cfg)
    err, qual = [], []
    for k, h in enumerate(np.radians(np.arange(0.0, 60.0, 5.0))):
        true = np.array([2.5, 2.0, h])
        odo = true.copy()
        odo[2] += math.radians(-lag_deg if k == 6 else lead_deg if k == 7 else 0.0)
        scan = raycast(WALLS, true, n_beams=181, sigma_r=0.01, rng=rng, stamp=0.1 * k)
        err.append(math.degrees(wrap_angle(icp.update(scan, odo)[2] - h)))
        qual.append(icp.last_quality)
    return np.array(err), qual, icp.stats.as_dict()


@pytest.mark.parametrize('search,retry,seed', [(False, True, 1), (True, True, 1),
                                                (False, False, 2), (True, False, 2)])
def test_catchup_guess_undoes_the_double_counted_correction(search, retry, seed):
    # today: the guess at scan 7 counts scan 6's 19.5 deg correction twice (21 deg off), the
    # match is refused as too large and the heading keeps the 21 deg error for good
    err, _, st = _turn_in_place(FrontendConfig(icp_turn_search=search, icp_catchup_guess=False),
                                np.random.default_rng(seed))
    assert st['rejected_correction'] == 1
    assert np.all(np.abs(err[7:] - 21.0) < 0.5)
    # seed 1: ICP from the guess lands beyond the limits of both guesses, only a match from the
    # catch-up guess (retry) recovers; seed 2: the first match is right and only kept
    err, qual, st = _turn_in_place(FrontendConfig(icp_turn_search=search, icp_catchup_guess=True,
                                                  icp_catchup_retry=retry),
                                   np.random.default_rng(seed))
    assert st['rejected_correction'] == 0 and st['catchup_accepted'] == 1
    assert st['catchup_retried'] == (1 if seed == 1 else 0)
    assert np.all(np.abs(err) < 0.5)
    # measured against the catch-up guess (1.5 deg ahead), not the guess (21 deg ahead)
    assert qual[7].matched and qual[7].catchup and abs(qual[7].correction_deg + 1.5) < 0.5
    assert not any(q.catchup for k, q in enumerate(qual) if k != 7)


def test_quality_signal():
    rng = np.random.default_rng(2)
    _, qual, _ = _turn_in_place(FrontendConfig(), rng, lag_deg=0.0, lead_deg=0.0)
    assert not qual[0].matched and qual[0].poor                 # the first scan: no match
    assert all(q.matched and not q.poor and q.inliers >= 80 and q.rmse_m < 0.04 for q in qual[1:])
    # a scan with 10 returns: refused, follows odometry, poor
    icp = IcpOdometry(FrontendConfig(icp_turn_search=True))
    p0 = np.array([3.0, 2.0, 0.0])
    icp.update(raycast(WALLS, p0, n_beams=181), p0)
    scan = raycast(WALLS, p0, n_beams=181, stamp=0.2)
    r = np.full_like(scan.ranges, np.nan)
    r[:10] = scan.ranges[:10]
    icp.update(dataclasses.replace(scan, ranges=r), p0)
    q = icp.last_quality
    assert not q.matched and q.poor and q.inliers == 0 and math.isnan(q.rmse_m)
    assert icp.stats.as_dict()['poor'] == 1


def test_turn_options_give_the_same_poses_with_either_kernel(monkeypatch):
    cfg = FrontendConfig(icp_turn_search=True, icp_catchup_guess=True)
    out = {}
    for kernel in ('numpy', 'numba'):
        monkeypatch.setattr(sm, 'ICP_KERNEL', kernel)
        err, _, st = _turn_in_place(cfg, np.random.default_rng(1))
        out[kernel] = (err, st)
    assert out['numpy'][0].tobytes() == out['numba'][0].tobytes()
    assert out['numpy'][1] == out['numba'][1]


@pytest.mark.realdata
def test_intel_turn_options_identical_with_either_kernel_and_deterministic(shared_data, monkeypatch):
    # Intel's first 700 scans: the search fires at 104 s (scan 530)
    from conftest import intel_head
    scans, _stamps, odo, ok = intel_head(shared_data, 700)
    cfg = FrontendConfig(icp_turn_search=True, icp_catchup_guess=True)
    out = []
    for kernel in ('numpy', 'numba', 'numba'):
        monkeypatch.setattr(sm, 'ICP_KERNEL', kernel)
        icp = IcpOdometry(cfg)
        poses = np.array([icp.update(s, p) for s, p, g in zip(scans, odo, ok) if g])
        out.append((poses.tobytes(), icp.stats.as_dict()))
    assert out[0][1]['turn_fired'] >= 1
    assert out[0] == out[1] == out[2]
