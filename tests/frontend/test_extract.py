"""extract_observations packing (kinds, order, noise floors) and the debug view."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from frontend_scenes import raycast, room
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.errors import ConfigError, OutputError
from stsoslam_offline.frontend.debug_view import render_features
from stsoslam_offline.frontend.extract import (extract_features, extract_observations,
                                               extract_observations_batch)
from stsoslam_offline.types import LandmarkKind

CFG = FrontendConfig(range_sigma_m=0.01)
POSE = (3.0, 2.5, 0.1)


def _scan(rng):
    return raycast(room(), POSE, n_beams=721, fov_deg=360.0 - 1e-9, sigma_r=0.01, rng=rng)


def test_observations_lines_then_corners_with_floors(rng):
    scan = _scan(rng)
    feat = extract_features(scan, CFG)
    obs = extract_observations(scan, CFG)
    L, C = len(feat.lines), len(feat.corners)
    assert obs.count == L + C and L >= 4 and C == 4
    np.testing.assert_array_equal(obs.kind[:L], LandmarkKind.LINE)
    np.testing.assert_array_equal(obs.kind[L:], LandmarkKind.POINT)
    np.testing.assert_allclose(obs.z[:L, 0], feat.lines.rho)
    np.testing.assert_allclose(obs.endpoints[:L], feat.lines.endpoints)
    # floors added in quadrature on the diagonal, off-diagonals untouched
    np.testing.assert_allclose(obs.R[:L, 0, 0], feat.lines.cov[:, 0, 0] + CFG.line_rho_floor_m ** 2)
    np.testing.assert_allclose(obs.R[:L, 1, 1],
                               feat.lines.cov[:, 1, 1] + np.deg2rad(CFG.line_alpha_floor_deg) ** 2)
    np.testing.assert_allclose(obs.R[:L, 0, 1], feat.lines.cov[:, 0, 1])
    np.testing.assert_allclose(obs.R[L:, 0, 0], feat.corners.R[:, 0, 0] + CFG.corner_range_floor_m ** 2)
    assert np.all(np.linalg.eigvalsh(obs.R) > 0)
    assert np.all(obs.z[:, 1] >= -np.pi) and np.all(obs.z[:, 1] < np.pi)


def test_switches_for_lines_and_corners(rng):
    scan = _scan(rng)
    only_lines = extract_observations(scan, dataclasses.replace(CFG, use_corners=False))
    assert np.all(only_lines.kind == LandmarkKind.LINE) and only_lines.count >= 4
    only_corners = extract_observations(scan, dataclasses.replace(CFG, use_lines=False))
    assert np.all(only_corners.kind == LandmarkKind.POINT) and only_corners.count == 4
    none = extract_observations(scan, dataclasses.replace(CFG, use_lines=False, use_corners=False))
    assert none.count == 0


def test_batch_observations_equal_single(rng):
    scans = [_scan(rng) for _ in range(3)]
    for s, b in zip(scans, extract_observations_batch(scans, CFG)):
        one = extract_observations(s, CFG)
        np.testing.assert_allclose(one.z, b.z)
        np.testing.assert_allclose(one.R, b.R)
        np.testing.assert_array_equal(one.kind, b.kind)


def test_render_features_writes_png(tmp_path, rng):
    scan = _scan(rng)
    out = render_features(scan, extract_features(scan, CFG), tmp_path / 'scan.png', title='room')
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert [p.name for p in tmp_path.iterdir()] == ['scan.png']     # no temp file left
    with pytest.raises(OutputError, match='folder does not exist'):
        render_features(scan, extract_features(scan, CFG), tmp_path / 'nope' / 'scan.png')


def test_frontend_config_validation():
    with pytest.raises(ConfigError, match="frontend.odometry must be 'raw' or 'icp'"):
        FrontendConfig(odometry='lidar')
    with pytest.raises(ConfigError, match='frontend.min_line_points'):
        FrontendConfig(min_line_points=1)
    with pytest.raises(ConfigError, match='frontend.icp_map'):
        FrontendConfig(icp_map='octree')
