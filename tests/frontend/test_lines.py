"""Line extraction on ray-cast scans of known geometry."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from frontend_scenes import line_in_robot_frame, raycast, room
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend.extract import extract_features, extract_features_batch
from stsoslam_offline.frontend.lines import breakpoints, extract_lines, extract_lines_batch
from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.types import Scan

CFG = FrontendConfig(range_sigma_m=0.01)
POSE = (2.5, 2.0, 0.4)


def _match(lines, truth):
    """For each extracted line, the index of the closest true line (rho, alpha)."""
    out = []
    for rho, alpha in zip(lines.rho, lines.alpha):
        d = [abs(rho - r) + abs(float(wrap_angle(alpha - a))) for r, a in truth]
        out.append(int(np.argmin(d)))
    return out


def test_room_walls_recovered_within_noise(rng):
    walls = room()
    scan = raycast(walls, POSE, n_beams=361, fov_deg=360.0 - 1e-9, sigma_r=0.01, rng=rng)
    lines = extract_lines(scan, CFG)
    truth = [line_in_robot_frame(w, POSE) for w in walls]
    idx = _match(lines, truth)
    assert sorted(set(idx)) == [0, 1, 2, 3]          # every wall found
    for k, i in enumerate(idx):
        r_true, a_true = truth[i]
        sd_r, sd_a = np.sqrt(np.diag(lines.cov[k]))
        assert abs(lines.rho[k] - r_true) < 5 * sd_r + 2e-3
        assert abs(float(wrap_angle(lines.alpha[k] - a_true))) < 5 * sd_a + 2e-3
        assert lines.rho[k] >= 0
        assert lines.n_points[k] >= CFG.min_line_points
        assert lines.length[k] >= CFG.min_line_length_m
        # end points lie on the true wall line (robot frame)
        n = np.array([np.cos(a_true), np.sin(a_true)])
        assert np.all(np.abs(lines.endpoints[k] @ n - r_true) < 0.03)
    # a 360-degree scan of a convex room gives one segment per wall, plus at most the one
    # split where the scan starts and ends on the same wall
    assert 4 <= len(lines) <= 5


def test_noise_free_lines_are_exact():
    walls = room()
    scan = raycast(walls, POSE, n_beams=361, fov_deg=180.0)
    lines = extract_lines(scan, CFG)
    truth = [line_in_robot_frame(w, POSE) for w in walls]
    assert len(lines) >= 2
    for k, i in enumerate(_match(lines, truth)):
        assert lines.rho[k] == pytest.approx(truth[i][0], abs=1e-9)
        assert float(wrap_angle(lines.alpha[k] - truth[i][1])) == pytest.approx(0.0, abs=1e-9)
        assert lines.rms[k] < 1e-9


def test_clutter_gives_no_lines(rng):
    for _ in range(20):
        r = rng.uniform(0.5, 10.0, 181)
        scan = Scan(0.0, r, -np.pi / 2, np.pi / 180, 0.05, 30.0)
        assert len(extract_lines(scan, CFG)) == 0


def test_invalid_beams_break_a_wall(rng):
    walls = np.array([[[3.0, -5.0], [3.0, 5.0]]])        # one long wall in front
    scan = raycast(walls, (0.0, 0.0, 0.0), n_beams=181, sigma_r=0.005, rng=rng)
    whole = extract_lines(scan, CFG)
    assert len(whole) == 1
    r = scan.ranges.copy()
    r[88:93] = np.nan                                    # a hole in the middle of the wall
    cut = extract_lines(dataclasses.replace(scan, ranges=r), CFG)
    assert len(cut) == 2
    assert cut.last_beam[0] < 88 and cut.first_beam[1] > 92
    r = scan.ranges.copy()
    r[88:93] = scan.range_max                            # no-returns behave the same
    assert len(extract_lines(dataclasses.replace(scan, ranges=r), CFG)) == 2


def test_beams_beyond_max_range_are_not_used():
    walls = np.array([[[12.0, -3.0], [12.0, 3.0]]])
    scan = raycast(walls, (0.0, 0.0, 0.0), n_beams=181)
    assert len(extract_lines(scan, dataclasses.replace(CFG, max_range_m=30.0))) == 1
    assert len(extract_lines(scan, dataclasses.replace(CFG, max_range_m=10.0))) == 0


def test_adaptive_breakpoint_grows_with_range():
    cfg = FrontendConfig()
    inc = np.deg2rad(1.0)
    a = np.array([0.0, inc])
    # a 40 cm range jump: D_max = r sin(1 deg) / sin(10 deg - 1 deg) + 3 sigma is 0.20 m at 1 m
    # (a break) but 0.98 m at 8 m, where neighbouring beams are already 14 cm apart
    near = np.array([1.0, 1.0])
    far = np.array([8.0, 8.0])
    assert breakpoints(near + [0, 0.4], a, np.array([0, 1]), cfg)[0]
    assert not breakpoints(far + [0, 0.4], a, np.array([0, 1]), cfg)[0]
    assert breakpoints(far, a, np.array([0, 2]), cfg)[0]   # invalid beam between


def test_sensor_pose_maps_lines_to_robot_frame(rng):
    walls = room()
    sensor = (0.3, -0.1, 0.2)
    scan = raycast(walls, POSE, n_beams=361, sensor_pose=sensor)
    lines = extract_lines(scan, CFG)
    truth = [line_in_robot_frame(w, POSE) for w in walls]
    for k, i in enumerate(_match(lines, truth)):
        assert lines.rho[k] == pytest.approx(truth[i][0], abs=1e-6)
        assert float(wrap_angle(lines.alpha[k] - truth[i][1])) == pytest.approx(0.0, abs=1e-6)


def test_covariance_matches_monte_carlo():
    """Closed-form (rho, alpha) covariance vs the spread over 400 noisy scans of one wall."""
    rng = np.random.default_rng(7)
    walls = np.array([[[1.0, 4.0], [5.0, 1.5]]])         # oblique wall, off-centre
    pose = (0.0, 0.0, 0.0)
    sigma = 0.02
    cfg = FrontendConfig(range_sigma_m=sigma, split_threshold_m=0.2)
    est, covs = [], []
    for _ in range(400):
        lines = extract_lines(raycast(walls, pose, n_beams=181, sigma_r=sigma, rng=rng), cfg)
        assert len(lines) == 1
        est.append((lines.rho[0], lines.alpha[0]))
        covs.append(lines.cov[0])
    est = np.array(est)
    sample = np.cov(est.T)
    pred = np.mean(covs, axis=0)
    for i in range(2):
        assert 0.75 < sample[i, i] / pred[i, i] < 1.33, (sample, pred)
    corr_s = sample[0, 1] / np.sqrt(sample[0, 0] * sample[1, 1])
    corr_p = pred[0, 1] / np.sqrt(pred[0, 0] * pred[1, 1])
    assert abs(corr_s - corr_p) < 0.15
    assert np.all(np.linalg.eigvalsh(pred) > 0)


def test_batch_equals_single(rng):
    walls = room()
    scans = [raycast(walls, (1.0 + 0.5 * k, 2.0, 0.3 * k), n_beams=181 + 90 * (k % 2), sigma_r=0.01,
                     rng=rng, sensor_pose=(0.1 * k, 0.0, 0.0)) for k in range(6)]
    scans.insert(2, Scan(0.0, np.full(181, np.nan), -np.pi / 2, np.pi / 180, 0.05, 30.0))
    batch = extract_lines_batch(scans, CFG)
    fb = extract_features_batch(scans, CFG)
    for s, b, f in zip(scans, batch, fb):
        one = extract_lines(s, CFG)
        assert len(one) == len(b) == len(f.lines)
        np.testing.assert_allclose(one.rho, b.rho)
        np.testing.assert_allclose(one.cov, b.cov)
        np.testing.assert_array_equal(one.first_beam, b.first_beam)
        single = extract_features(s, CFG)
        assert len(single.corners) == len(f.corners)
        np.testing.assert_allclose(single.corners.xy, f.corners.xy)
        np.testing.assert_array_equal(single.corners.lines, f.corners.lines)
    assert len(batch[2]) == 0
    assert extract_lines_batch([], CFG) == [] and extract_features_batch([], CFG) == []
