"""The simulated Table-1 study writes measured rows for every algorithm and reference."""
from __future__ import annotations

import csv

import pytest

from stsoslam_offline.bench.floorplan import run_floorplan_bench


def test_floorplan_bench_rows_and_files(tmp_path):
    res = run_floorplan_bench(tmp_path, worlds=('office',), seeds=(2,), algorithms=('fastslam2',),
                              particles=5, duration_s=15.0)
    rows = res['rows']
    assert {r['algorithm'] for r in rows} == {'fastslam2', 'odometry', 'truth'}
    assert len(rows) == 3 * 8                                  # 8 office spans per map, none dropped
    truth = [r for r in rows if r['algorithm'] == 'truth' and r['span_found']]
    assert truth and all(abs(r['error_mm']) < 50 for r in truth)
    assert all(r['measured_mm'] is None for r in rows if not r['span_found'])
    with open(tmp_path / 'spans.csv') as fh:
        assert len(list(csv.DictReader(fh))) == len(rows)
    summary = list(csv.DictReader(open(tmp_path / 'summary.csv')))
    assert [s['algorithm'] for s in summary] == ['fastslam2', 'odometry', 'truth']
    md = (tmp_path / 'SECTION.md').read_text()
    assert '| surveyed | 3970 | 8800 |' in md and '| truth |' in md
