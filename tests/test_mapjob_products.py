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


def test_figures_in_a_helper_process_are_the_inline_figures(tmp_path, monkeypatch):
    """map.helper_process / refine.helper_process: map.png and uncertainty.png drawn in a
    forked helper, refinement registrations split with one: every product byte-identical to
    the run without helpers (but the time-stamped DXF and the files quoting timings)."""
    import multiprocessing as mp
    import os

    from stsoslam_offline import helper
    if 'fork' not in mp.get_all_start_methods() or len(os.sched_getaffinity(0)) < 2:
        pytest.skip('this process may not fork a helper onto a second CPU')
    # earlier tests of the suite leave threads behind (test_batch: Dask's IO loop), which
    # makes helper.second_cpu_free refuse; the run's own checks are tested in test_helper
    monkeypatch.setattr(helper, 'second_cpu_free', lambda: True)
    log = short_sample_copy(tmp_path / 'in', scans=60)
    runs = {}
    for on in ('true', 'false'):
        cfg = load_config(None, [f'map.helper_process={on}', f'refine.helper_process={on}'])
        runs[on] = run_map(log, tmp_path / on, cfg)
    assert runs['true']['execution'].pop('plots_in_helper_process') is True
    assert 'plots_in_helper_process' not in runs['false']['execution']
    assert runs['true']['execution'] == runs['false']['execution']
    names = sorted(f.name for f in (tmp_path / 'true').iterdir())
    assert names == sorted(f.name for f in (tmp_path / 'false').iterdir())
    assert {'map.png', 'uncertainty.png', 'trajectory.tum', 'map.pgm', 'cloud.ply'} <= set(names)
    for name in names:
        if name in ('run.json', 'report.html', 'report.md', 'map.dxf', 'config.yaml'):
            continue
        assert (tmp_path / 'true' / name).read_bytes() == (tmp_path / 'false' / name).read_bytes(), name
    assert runs['true']['map_products'] == runs['false']['map_products']
    # the landmark re-fit ran in the helper, and moved the same landmarks
    assert 'landmarks_helper_cpu_s' in runs['true']['refine']['timings_s']
    assert 'landmarks_helper_cpu_s' not in runs['false']['refine']['timings_s']
    assert runs['true']['refine']['landmarks_moved'] == runs['false']['refine']['landmarks_moved']
