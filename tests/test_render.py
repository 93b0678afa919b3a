"""``render OUT``: the map products again from a finished run, and run.json agrees with them."""
from __future__ import annotations

import json

import numpy as np

from stsoslam_offline import cli
from stsoslam_offline.config import load_config
from stsoslam_offline.mapjob import run_map

from conftest import short_sample_copy


def test_rerender_refreshes_run_json_map_products_and_report(tmp_path, capsys):
    log = short_sample_copy(tmp_path / 'in', scans=40)
    out = tmp_path / 'out'
    run_map(log, out, load_config(None, ['map.cloud_voxel_m=0.05', 'frontend.odometry=raw']))
    before = json.loads((out / 'run.json').read_text())
    g0 = before['map_products']['grid']
    assert 'rendered' not in before

    assert cli.main(['render', str(out), '--resolution', '0.1']) == 0
    after = json.loads((out / 'run.json').read_text())
    mp, g1 = after['map_products'], after['map_products']['grid']
    # the grid at twice the cell side: about a quarter of the cells, and run.json says so
    assert g1['scans_rendered'] == g0['scans_rendered']
    assert 0.15 < g1['cells'] / g0['cells'] < 0.4
    h, w = g1['shape']
    pgm = (out / 'map.pgm').read_bytes()
    assert f'\n{w} {h}\n255\n'.encode() in pgm[:200]
    assert 'resolution: 0.1\n' in (out / 'map.yaml').read_text()
    assert after['rendered']['resolution_m'] == 0.1 and after['rendered']['render_s'] > 0
    assert mp['cloud']['points'] == before['map_products']['cloud']['points']
    # everything else in run.json is the first run's
    for key in ('input', 'counts', 'config_sha256', 'timings_s'):
        assert after[key] == before[key]
    assert (out / 'report.md').stat().st_mtime >= (out / 'map.pgm').stat().st_mtime


def test_a_grid_pass_and_a_cloud_pass_give_what_one_pass_of_both_gives():
    """mapping.render_pass.RenderPass(grid=, cloud=): mapjob renders the cloud in its helper
    process and the grid in the run's; each is the one-pass product bit for bit."""
    from conftest import REPO_ROOT

    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.mapping.render_pass import RenderPass
    log = REPO_ROOT / 'sample_logs' / 'corridor.clf'
    cfg = load_config(None, ['frontend.odometry=raw'])
    pairs = list(paired_scans(log, cfg))[:80]
    both, g_only, c_only = RenderPass(cfg.map), RenderPass(cfg.map, cloud=False), RenderPass(cfg.map, grid=False)
    for scan, pose in pairs:
        for rp in (both, g_only, c_only):
            rp.add(scan, pose)
    s_both, s_g, s_c = {}, {}, {}
    grid, pts = both.finish(s_both)
    grid2, none_pts = g_only.finish(s_g)
    none_grid, pts2 = c_only.finish(s_c)
    assert none_pts is None and none_grid is None
    assert np.array_equal(grid.log_odds, grid2.log_odds) and np.array_equal(grid.origin, grid2.origin)
    assert np.array_equal(pts, pts2) and pts.shape[0] > 100
    assert s_g == {'grid': s_both['grid']} and s_c == {'cloud': s_both['cloud']}
