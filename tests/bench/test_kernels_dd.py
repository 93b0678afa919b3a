"""bench.kernels_dd: the whole-run rows and the Markdown tables (timings themselves are not asserted)."""
from __future__ import annotations

import csv

from stsoslam_offline.bench.kernels_dd import COLUMNS, _append, map_rows, table
from tests.conftest import short_sample_copy


def test_map_rows_and_table(tmp_path):
    log = short_sample_copy(tmp_path / 'log', scans=40)
    out_csv = tmp_path / 'k.csv'
    rows = map_rows(log, tmp_path / 'run', 'numpy', 0)
    items = {r['item'] for r in rows}
    assert 'process' in items and 'sha256_trajectory.tum' in items
    proc = [r for r in rows if r['item'] == 'process'][0]
    assert proc['cpu_s'] > 0 and proc['wall_s'] > 0 and proc['code'] == 'numpy'
    _append(out_csv, rows)
    _append(out_csv, [{'measure': 'replay', 'code': c, 'repeat': 0, 'item': st, 'calls': 10,
                       'cpu_s': v, 'wall_s': v} for c, st, v in
                      (('numpy', 'filter_step', 2.0), ('numba', 'filter_step', 1.0),
                       ('numpy', 'fading', 0.8), ('numba', 'fading', 0.2))])
    with open(out_csv) as fh:
        read = list(csv.DictReader(fh))
    assert list(read[0]) == COLUMNS and len(read) == len(rows) + 4
    md = table(out_csv)
    assert '| **filter_step** | 10 | 10 | 2.00 | 1.00 | 2.0× |' in md
    assert '| fading | 10 | 10 | 0.80 | 0.20 | 4.0× |' in md
    assert f'| {log.name} | 0 | numpy | {proc["cpu_s"]} CPU / {proc["wall_s"]} wall |' in md
