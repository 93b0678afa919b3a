"""bench.occlusion: one CSV row per map run folder, with the run's non-default occlusion / gate
settings read from the effective config in run.json."""
from __future__ import annotations

import csv
import json

from stsoslam_offline.bench.occlusion import COLUMNS, main, row_of


def _run_dir(tmp_path, name, filter_cfg, relations=None):
    d = tmp_path / name
    d.mkdir()
    j = {'seed': 1, 'config': {'filter': filter_cfg}, 'counts': {'landmarks': 374},
         'timings_s': {'slam.filter_s': 11.0, 'total_s': 25.5}}
    if relations is not None:
        j['relations'] = {'translational_m': {'mean': relations, 'std': 0.1}}
    (d / 'run.json').write_text(json.dumps(j), encoding='utf-8')
    return d


def test_rows_name_only_the_settings_that_differ_from_the_defaults(tmp_path):
    d = _run_dir(tmp_path, 'a', {'landmark_occlusion': False, 'landmark_occlusion_cap': 20,
                                 'landmark_occlusion_margin_m': 0.3, 'gate_augment': 25.0},
                 relations=0.0385)
    r = row_of('occ', d)
    assert r['settings'] == 'landmark_occlusion=False landmark_occlusion_cap=20'
    assert r['landmarks'] == 374 and r['relations_mean_m'] == 0.0385 and r['seed'] == 1
    b = _run_dir(tmp_path, 'b', {'landmark_occlusion': True})
    out = tmp_path / 'rows.csv'
    assert main(['collect', str(out), f'x={d}', f'y={b}']) == 0
    rows = list(csv.DictReader(out.open()))
    assert [r['label'] for r in rows] == ['x', 'y'] and tuple(rows[0]) == COLUMNS
    assert rows[1]['settings'] == '' and rows[1]['relations_mean_m'] == ''
