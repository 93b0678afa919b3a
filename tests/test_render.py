"""``render OUT``: the map products again from a finished run, and run.json agrees with them."""
from __future__ import annotations

import json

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
