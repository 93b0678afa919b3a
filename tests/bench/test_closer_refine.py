"""bench.closer_refine: the record -> closer -> refine replays on the corridor sample, and the
CSV writer."""
from __future__ import annotations

import csv
from pathlib import Path

import pytest

from stsoslam_offline.bench import closer_refine as cr

SAMPLES = Path(__file__).resolve().parents[2] / 'sample_logs'


def test_replays_are_deterministic_on_the_corridor_sample(tmp_path):
    log = SAMPLES / 'corridor.clf'
    if not log.is_file():
        pytest.skip(f'{log} not found')
    cache, res = tmp_path / 'items.pkl', tmp_path / 'result.pkl'
    info = cr.record(log, cache, [])
    assert info['items'] > 100
    a = cr.replay_closer(cache, res, [])
    b = cr.replay_closer(cache, None, ['frontend.loop_kernels=numpy'])
    # the closer's kernels leave the filter's result unchanged, bit for bit
    for key in ('best_path_sha', 'mean_path_sha', 'landmarks_sha', 'loop_registrations'):
        assert a[key] == b[key]
    r = cr.replay_refine(res, log, [])
    assert set(r['phases_cpu_s']) >= {'keyframes', 'odometry_edges', 'loop_search_0', 'optimize_0',
                                      'landmarks'}
    assert r['trajectory_sha'] == cr.replay_refine(res, log, [])['trajectory_sha']


def test_write_rows_keeps_the_union_of_columns(tmp_path):
    out = tmp_path / 'x.csv'
    cr._write_rows(out, [{'part': 'a', 'cpu_s': 1.23456}, {'part': 'b', 'extra': 2}])
    rows = list(csv.DictReader(open(out, newline='')))
    assert rows[0]['cpu_s'] == '1.2346' and rows[1]['extra'] == '2' and rows[0]['extra'] == ''
