"""bench.repeated_log: the per-lap summary of a loop-closer trace and the CSV rows."""
from __future__ import annotations

import csv
import json

import pytest

from stsoslam_offline.bench.repeated_log import RUN_COLUMNS, append_csv, trace_summary


def _row(stamp, nlm, pose, regs=(), conf=(), drift=(), moved=0):
    return {'stamp': stamp, 'lines': 5, 'nlm': nlm, 'pose': pose, 'moved': moved,
            'regs': [list(r) for r in regs], 'conf': list(conf), 'drift': [list(d) for d in drift],
            'tries': 3 if regs else 0}


def test_trace_summary_counts_per_lap_and_compares_the_laps(tmp_path):
    copy = 100.0
    rows = [_row(0.0, 0, [0, 0, 0]), _row(10.0, 5, [1.0, 0, 0]),
            _row(20.0, 8, [2.0, 0, 0], regs=[('too few inliers', 2, 1, 0, [0, 0, 0], 9, 5)]),
            # lap 2: the same times + copy; one accepted, confirmed, drift refused once
            _row(copy + 0.5, 8, [5.0, 4.0, 0]),
            _row(copy + 10.0, 9, [1.0, 0.0, 0], moved=3,
                 regs=[('accepted', 6, 2, 0, [0.1, 0, 0], 9, 6), ('ambiguous', 4, 3, 0, [0, 0, 0], 9, 6)],
                 conf=[True], drift=[(True, 5.0), (False, 2.0)]),
            _row(copy + 20.0, 12, [2.0, 3.0, 0])]
    p = tmp_path / 't.jsonl'
    p.write_text('\n'.join(json.dumps(r) for r in rows) + '\n', encoding='utf-8')
    s = trace_summary(p, copy, 2, marks_s=(10.0, 20.0))
    l1, l2 = s['laps']
    assert (l1['calls'], l1['registrations'], l1['updates_moved']) == (3, {'too few inliers': 1}, 0)
    assert (l2['calls'], l2['calls_tried'], l2['updates_moved']) == (3, 1, 1)
    assert l2['registrations'] == {'accepted': 1, 'ambiguous': 1}
    assert (l2['confirmed'], l2['unconfirmed'], l2['drift_ok'], l2['drift_rejected']) == (1, 0, 1, 1)
    rv = {r['t_s']: r for r in s['revisit']}
    assert rv[10.0]['pose_diff_m'] == 0.0 and rv[10.0]['landmarks_lapk'] == 9
    assert rv[20.0]['pose_diff_m'] == pytest.approx(3.0) and rv[20.0]['landmarks_lap1'] == 8


def test_append_csv_writes_the_header_once(tmp_path):
    p = tmp_path / 'r.csv'
    append_csv(p, {'label': 'a', 'landmarks': 5})
    append_csv(p, {'label': 'b', 'landmarks': 7, 'not_a_column': 1})
    rows = list(csv.DictReader(p.open(encoding='utf-8')))
    assert [r['label'] for r in rows] == ['a', 'b'] and rows[1]['landmarks'] == '7'
    assert list(rows[0]) == list(RUN_COLUMNS)
