"""run.json states how the map products were thinned; the files agree with it."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stsoslam_offline.config import load_config
from stsoslam_offline.mapjob import run_map

from conftest import short_sample_copy


def test_run_json_records_cloud_voxels_and_the_files_agree(tmp_path):
    log = short_sample_copy(tmp_path / 'in', scans=40)
    cfg = load_config(None, ['map.cloud_voxel_m=0.05', 'frontend.odometry=raw'])
    summary = run_map(log, tmp_path / 'out', cfg)
    run = json.loads((tmp_path / 'out' / 'run.json').read_text())
    mp = run['map_products']
    assert mp == json.loads(json.dumps(summary['map_products']))
    cloud, grid = mp['cloud'], mp['grid']
    assert cloud['voxel_m'] == 0.05 and 0 < cloud['points'] <= cloud['returns']
    assert grid['scans_seen'] == summary['counts']['scans'] and grid['scans_rendered'] > 0
    assert mp['cloud_points_written'] == cloud['points']
    assert mp['dxf_occupied_points'] >= 0 and mp['png_cells_per_pixel'] >= 1.0
    head = (tmp_path / 'out' / 'cloud.ply').read_bytes()[:300].decode('ascii', 'replace')
    assert f"element vertex {cloud['points']}\n" in head
    md = (tmp_path / 'out' / 'report.md').read_text()
    assert 'Map products' in md and 'voxel' in md
    o3d = pytest.importorskip('open3d')
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / 'out' / 'cloud.ply')).points)
    assert pts.shape == (cloud['points'], 3)
    # one point per 5 cm voxel: no two points share a voxel
    keys = np.floor(pts[:, :2] / 0.05).astype(np.int64)
    assert np.unique(keys, axis=0).shape[0] == pts.shape[0]
