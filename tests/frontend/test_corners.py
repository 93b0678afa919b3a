"""Corners: positions on ray-cast rooms, covariance vs Monte Carlo, no phantom corners."""
from __future__ import annotations

import numpy as np

from frontend_scenes import raycast, room
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend.corners import extract_corners, intersect_lines
from stsoslam_offline.frontend.extract import extract_features, extract_observations
from stsoslam_offline.frontend.lines import extract_lines
from stsoslam_offline.types import LandmarkKind

CFG = FrontendConfig(range_sigma_m=0.01)


def _room_corners_robot(pose, w=8.0, h=6.0):
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    p = np.array([[0, 0], [w, 0], [w, h], [0, h]], float) - [x, y]
    return p @ np.array([[c, -s], [s, c]])


def test_room_corners_within_noise(rng):
    pose = (3.0, 2.5, 0.1)
    scan = raycast(room(), pose, n_beams=721, fov_deg=360.0 - 1e-9, sigma_r=0.01, rng=rng)
    feat = extract_features(scan, CFG)
    truth = _room_corners_robot(pose)
    assert len(feat.corners) == 4
    for p, cov in zip(feat.corners.xy, feat.corners.cov_xy):
        d = np.hypot(*(truth - p).T)
        k = int(np.argmin(d))
        err = p - truth[k]
        # Mahalanobis distance of the error under the predicted covariance (chi2, 2 dof, 99.9%)
        assert err @ np.linalg.solve(cov, err) < 13.8
        assert d[k] < 0.05
    # observations: corners as range-bearing in the robot frame
    obs = extract_observations(scan, CFG)
    pts = obs.z[obs.kind == LandmarkKind.POINT]
    xy = np.column_stack((pts[:, 0] * np.cos(pts[:, 1]), pts[:, 0] * np.sin(pts[:, 1])))
    np.testing.assert_allclose(np.sort(xy[:, 0]), np.sort(feat.corners.xy[:, 0]))
    assert np.all(np.isnan(obs.endpoints[obs.kind == LandmarkKind.POINT]))
    assert np.all(obs.ids == -1)


def test_corner_covariance_matches_monte_carlo():
    rng = np.random.default_rng(3)
    walls = np.array([[[4.0, -3.0], [4.0, 1.0]], [[4.0, 1.0], [0.0, 3.0]]])   # a 63-degree corner
    pose = (0.0, 0.0, 0.0)
    cfg = FrontendConfig(range_sigma_m=0.02, corner_min_angle_deg=30.0)
    xy, covs = [], []
    for _ in range(300):
        feat = extract_features(raycast(walls, pose, n_beams=181, sigma_r=0.02, rng=rng), cfg)
        assert len(feat.corners) == 1
        xy.append(feat.corners.xy[0])
        covs.append(feat.corners.cov_xy[0])
    sample = np.cov(np.array(xy).T)
    pred = np.mean(covs, axis=0)
    for i in range(2):
        assert 0.7 < sample[i, i] / pred[i, i] < 1.4, (sample, pred)
    np.testing.assert_allclose(np.mean(xy, 0), [4.0, 1.0], atol=0.01)


def test_intersection_jacobian_matches_finite_differences():
    rho1, a1, rho2, a2 = 2.0, 0.3, 3.0, 1.6
    eps = 1e-7
    base, _ = intersect_lines(np.array([rho1]), np.array([a1]), np.zeros((1, 2, 2)),
                              np.array([rho2]), np.array([a2]), np.zeros((1, 2, 2)))
    # unit variance on one parameter at a time reproduces the squared column of the Jacobian
    for k in range(4):
        v = [rho1, a1, rho2, a2]
        v[k] += eps
        p, _ = intersect_lines(*(np.array([q]) for q in v[:2]), np.zeros((1, 2, 2)),
                               *(np.array([q]) for q in v[2:]), np.zeros((1, 2, 2)))
        col = (p[0] - base[0]) / eps
        C1 = np.zeros((1, 2, 2))
        C2 = np.zeros((1, 2, 2))
        (C1 if k < 2 else C2)[0, k % 2, k % 2] = 1.0
        _, cov = intersect_lines(np.array([rho1]), np.array([a1]), C1, np.array([rho2]),
                                 np.array([a2]), C2)
        np.testing.assert_allclose(cov[0], np.outer(col, col), rtol=1e-5, atol=1e-9)


def test_no_corner_at_shallow_angle_or_occlusion():
    pose = (0.0, 0.0, 0.0)
    # two walls meeting at 20 degrees: too flat for a corner (min angle 45)
    shallow = np.array([[[3.0, -3.0], [3.0, 0.0]], [[3.0, 0.0], [3.0 - 3 * np.sin(np.radians(20)), 3.0]]])
    lines = extract_lines(raycast(shallow, pose, n_beams=361), CFG)
    assert len(lines) == 2
    assert len(extract_corners(lines, CFG)) == 0
    # a near wall ending in front of a far perpendicular-ish wall: the lines' intersection is
    # nowhere near both facing ends (occlusion edge), so no corner
    occl = np.array([[[2.0, -3.0], [2.0, 0.0]], [[6.0, 0.5], [4.0, 4.0]]])
    lines = extract_lines(raycast(occl, pose, n_beams=361), CFG)
    assert len(lines) == 2
    assert len(extract_corners(lines, CFG)) == 0
    # the same geometry with the walls actually meeting gives the corner
    meet = np.array([[[2.0, -3.0], [2.0, 0.5]], [[2.0, 0.5], [-1.0, 3.0]]])
    lines = extract_lines(raycast(meet, pose, n_beams=361), CFG)
    c = extract_corners(lines, CFG)
    assert len(c) == 1
    np.testing.assert_allclose(c.xy[0], [2.0, 0.5], atol=1e-6)
