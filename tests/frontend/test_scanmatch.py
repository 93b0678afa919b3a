"""ICP odometry: known transforms on ray-cast scans, drift correction, fallbacks, degeneracy."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from frontend_scenes import raycast, room
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend.scanmatch import (GridMap, IcpOdometry, LocalMap, icp_point_to_line,
                                                 scan_normals, scan_points)
from stsoslam_offline.geometry import between, compose, transform_points, wrap_angle

# an L-shaped room with a pillar: well constrained in every direction
WALLS = np.concatenate((room(10.0, 7.0), [[[4.0, 3.0], [5.0, 3.0]], [[5.0, 3.0], [5.0, 4.0]],
                                          [[5.0, 4.0], [4.0, 4.0]], [[4.0, 4.0], [4.0, 3.0]]]))


def _map_from(scan, pose, kind='grid', cell=0.1):
    pts = scan_points(scan, 30.0)
    nrm, good = scan_normals(pts)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    m = GridMap(8, cell) if kind == 'grid' else LocalMap(8)
    m.add(transform_points(pose, pts[good]), nrm[good] @ np.array([[c, s], [-s, c]]))
    return m


@pytest.mark.parametrize('kind', ['grid', 'kdtree'])
def test_icp_recovers_known_transform(rng, kind):
    ref_pose = np.array([2.0, 2.0, 0.2])
    ref = raycast(WALLS, ref_pose, n_beams=361, fov_deg=360 - 1e-9, sigma_r=0.005, rng=rng)
    local_map = _map_from(ref, ref_pose, kind)
    true = compose(ref_pose, [0.35, -0.12, np.deg2rad(6.0)])
    scan = raycast(WALLS, true, n_beams=361, fov_deg=360 - 1e-9, sigma_r=0.005, rng=rng)
    guess = compose(true, [0.15, -0.1, np.deg2rad(-4.0)])       # odometry-like error
    res = icp_point_to_line(scan_points(scan, 30.0), local_map, guess, max_iterations=30)
    err = between(true, res.pose)
    assert np.hypot(err[0], err[1]) < 0.01
    assert abs(np.degrees(err[2])) < 0.2
    assert res.inliers > 200
    assert res.rmse_m < 0.02
    assert res.weak_directions == 0


def test_icp_odometry_removes_odometry_drift(rng):
    # the robot drives a loop in the room; odometry over-reads distance by 5 % and drifts 2 deg/m
    n = 120
    s = np.linspace(0, 1, n)
    truth = np.column_stack((2.0 + 5.0 * s, 1.5 + 0.5 * np.sin(3 * s), 0.3 * np.cos(3 * s)))
    truth[:, 2] = np.arctan2(np.gradient(truth[:, 1]), np.gradient(truth[:, 0]))
    odo = [truth[0]]
    for k in range(1, n):
        inc = between(truth[k - 1], truth[k])
        d = np.hypot(inc[0], inc[1])
        odo.append(compose(odo[-1], [inc[0] * 1.05, inc[1] * 1.05, inc[2] + np.deg2rad(2.0) * d]))
    odo = np.array(odo)
    cfg = FrontendConfig(icp_min_distance_m=0.0, icp_min_angle_deg=0.0)
    icp = IcpOdometry(cfg)
    out = []
    for k in range(n):
        scan = raycast(WALLS, truth[k], n_beams=181, sigma_r=0.01, rng=rng, stamp=0.2 * k)
        out.append(icp.update(scan, odo[k]))
    out = np.array(out)
    err_odo = np.hypot(*(odo[-1, :2] - truth[-1, :2]))
    err_icp = np.hypot(*(out[-1, :2] - truth[-1, :2]))
    assert err_odo > 0.2
    assert err_icp < 0.05
    assert abs(np.degrees(wrap_angle(out[-1, 2] - truth[-1, 2]))) < 0.5
    assert icp.stats.matched >= n - 5
    assert icp.stats.keyframes >= 5
    # the first refined pose is the first odometry pose
    np.testing.assert_allclose(out[0], odo[0])


def test_small_motion_follows_odometry_and_bursts_are_matched(rng):
    cfg = FrontendConfig(icp_min_distance_m=0.5, icp_min_angle_deg=30.0, icp_burst_gap_s=0.02)
    icp = IcpOdometry(cfg)
    p0 = np.array([3.0, 2.0, 0.0])
    icp.update(raycast(WALLS, p0, n_beams=181, sigma_r=0.005, rng=rng, stamp=0.0), p0)
    # small odometry step, normal spacing: not matched, follows odometry exactly
    p1 = compose(p0, [0.05, 0.0, 0.01])
    out = icp.update(raycast(WALLS, p1, n_beams=181, stamp=0.2), p1)
    np.testing.assert_allclose(out, p1, atol=1e-12)
    assert icp.stats.skipped_small_motion == 1
    # a scan stamped 5 ms after the previous one: the odometry at its stamp says "no motion"
    # but the robot moved 20 cm; it is matched and corrected
    true2 = compose(p1, [0.2, 0.0, 0.0])
    out = icp.update(raycast(WALLS, true2, n_beams=181, sigma_r=0.005, rng=rng, stamp=0.205), p1)
    assert icp.stats.matched == 1
    assert np.hypot(*(out[:2] - true2[:2])) < 0.02


def test_too_few_points_falls_back_to_odometry(rng):
    cfg = FrontendConfig(icp_min_distance_m=0.0, icp_min_angle_deg=0.0)
    icp = IcpOdometry(cfg)
    p0 = np.array([3.0, 2.0, 0.0])
    icp.update(raycast(WALLS, p0, n_beams=181, sigma_r=0.005, rng=rng), p0)
    scan = raycast(WALLS, p0, n_beams=181, stamp=0.2)
    r = np.full_like(scan.ranges, np.nan)
    r[:10] = scan.ranges[:10]                           # 10 returns only
    p1 = compose(p0, [0.1, 0.0, 0.0])
    out = icp.update(dataclasses.replace(scan, ranges=r), p1)
    np.testing.assert_allclose(out, p1, atol=1e-12)
    assert icp.stats.rejected_inliers == 1
    assert icp.last_poor and icp.stats.poor == 1          # the scan kept the odometry guess


def test_poor_match_flag_follows_the_residual(rng):
    """``last_poor``: False after a clean match, True when the residual exceeds
    ``icp_poor_rmse_m`` (here: range noise of 8 cm against a threshold of 4 cm)."""
    p0 = np.array([3.0, 2.0, 0.0])
    p1 = compose(p0, [0.1, 0.0, 0.02])
    flags = {}
    for sigma in (0.005, 0.08):
        icp = IcpOdometry(FrontendConfig(icp_min_distance_m=0.0, icp_min_angle_deg=0.0,
                                         icp_gate=False))
        icp.update(raycast(WALLS, p0, n_beams=361, sigma_r=0.005, rng=rng), p0)
        icp.update(raycast(WALLS, p1, n_beams=361, sigma_r=sigma, rng=rng, stamp=0.2), p1)
        flags[sigma] = (icp.last_poor, icp.stats.poor, icp.last_result.rmse_m)
    assert flags[0.005][:2] == (False, 0) and flags[0.005][2] < 0.04
    assert flags[0.08][:2] == (True, 1) and flags[0.08][2] > 0.04


def test_corridor_keeps_odometry_along_the_axis(rng):
    corridor = np.array([[[-30.0, -1.5], [30.0, -1.5]], [[-30.0, 1.5], [30.0, 1.5]]])
    ref_pose = np.array([0.0, 0.0, 0.0])
    local_map = _map_from(raycast(corridor, ref_pose, n_beams=361, fov_deg=360 - 1e-9, sigma_r=0.005,
                                  rng=rng), ref_pose)
    true = np.array([0.3, 0.0, 0.0])
    scan = raycast(corridor, true, n_beams=361, fov_deg=360 - 1e-9, sigma_r=0.005, rng=rng)
    guess = np.array([0.5, 0.2, np.deg2rad(3.0)])      # wrong along, across and in heading
    res = icp_point_to_line(scan_points(scan, 30.0), local_map, guess)
    assert res.weak_directions >= 1
    assert res.pose[0] == pytest.approx(0.5, abs=0.02)   # along the corridor: the guess
    assert res.pose[1] == pytest.approx(0.0, abs=0.01)   # across: corrected
    assert abs(np.degrees(res.pose[2])) < 0.2           # heading: corrected


def test_scan_normals_on_a_wall(rng):
    scan = raycast(np.array([[[3.0, -5.0], [3.0, 5.0]]]), (0.0, 0.0, 0.0), n_beams=181)
    pts = scan_points(scan, 30.0)
    nrm, good = scan_normals(pts)
    assert good.sum() >= pts.shape[0] - 4
    np.testing.assert_allclose(np.abs(nrm[good, 0]), 1.0, atol=1e-9)


def _wall_points(x0, x1, y, n):
    xs = np.linspace(x0, x1, n)
    return np.column_stack((xs, np.full(n, y)))


@pytest.mark.parametrize('oriented', [False, True])
def test_thin_wall_far_face_is_not_matched(oriented):
    # A 15 cm partition: the local map holds its south face (y = 0, seen from the corridor
    # below) but not its north face (y = 0.15), which the robot now sees from the room above,
    # together with the room's north wall (y = 3) and east wall (x = 4), both in the map.
    # Unsigned normals match the north-face points to the south face (0.15 m < the final gate)
    # and pull the pose south; oriented normals (facing the sensor that saw them) do not.
    south = _wall_points(-3, 3, 0.0, 121)
    north = _wall_points(-3, 3, 3.0, 121)
    east = np.column_stack((np.full(121, 4.0), np.linspace(0.2, 2.8, 121)))
    m = GridMap(8, 0.1, oriented=oriented)
    for pts, view in ((south, (0.0, -1.5)), (np.vstack((north, east)), (0.0, 1.5))):
        nrm, good = scan_normals(pts, viewpoint=view) if oriented else scan_normals(pts)
        assert good.sum() > 0.9 * len(pts)
        m.add(pts[good], nrm[good])
    true = np.array([0.0, 1.5, 0.0])
    scan_world = np.vstack((_wall_points(-3, 3, 0.15, 121), north, east))
    src = scan_world - true[:2]                        # robot frame (heading 0)
    res = icp_point_to_line(src, m, true, max_iterations=30)
    err_y = res.pose[1] - true[1]
    if oriented:
        assert abs(err_y) < 0.005
    else:
        assert err_y < -0.02                         # the unsigned map is pulled toward y = 0


def test_oriented_normals_face_the_viewpoint():
    pts = _wall_points(-2, 2, 1.0, 41)
    for view, sign in (((0.0, 0.0), -1.0), ((0.0, 3.0), 1.0)):
        nrm, good = scan_normals(pts, viewpoint=view)
        assert good[2:-2].all()
        np.testing.assert_allclose(nrm[good, 1], sign, atol=1e-9)

