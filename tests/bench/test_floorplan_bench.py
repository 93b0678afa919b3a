"""The simulated Table-1 study writes measured rows for every algorithm and reference."""
from __future__ import annotations

import csv

import pytest

from stsoslam_offline.bench.floorplan import run_floorplan_bench


def test_floorplan_bench_rows_and_files(tmp_path):
    res = run_floorplan_bench(tmp_path, worlds=('office',), seeds=(2,), algorithms=('fastslam2',),
                              particles=5, duration_s=15.0)
    rows = res['rows']
    assert {r['algorithm'] for r in rows} == {'fastslam2', 'odometry', 'icp_odometry', 'truth'}
    assert len(rows) == 4 * 8                                  # 8 office spans per map, none dropped
    truth = [r for r in rows if r['algorithm'] == 'truth' and r['span_found']]
    assert truth and all(abs(r['error_mm']) < 50 for r in truth)
    assert all(r['measured_mm'] is None for r in rows if not r['span_found'])
    with open(tmp_path / 'spans.csv') as fh:
        assert len(list(csv.DictReader(fh))) == len(rows)
    summary = list(csv.DictReader(open(tmp_path / 'summary.csv')))
    assert [s['algorithm'] for s in summary] == ['fastslam2', 'odometry', 'icp_odometry', 'truth']
    for s in summary:                      # relative errors recomputed from the span rows
        rel = [abs(r['error_mm']) / r['surveyed_mm'] * 100 for r in rows
               if r['algorithm'] == s['algorithm'] and r['span_found']]
        assert float(s['rel_max_pct']) == pytest.approx(max(rel), abs=1e-3)
        assert float(s['rel_mean_pct']) == pytest.approx(sum(rel) / len(rel), abs=1e-3)
        assert float(s['rel_mean_pct']) <= float(s['rel_max_pct'])
    md = (tmp_path / 'SECTION.md').read_text()
    assert '| surveyed | 3970 | 8800 |' in md and '| truth |' in md
    assert '### Targets (issue 5)' in md


def test_targets_statement_says_met_or_not():
    from stsoslam_offline.bench.floorplan import summarise_rows, targets_markdown

    def run(world, alg, errs, surveyed):
        return [{'world': world, 'algorithm': alg, 'seed': 1, 'found': len(errs), 'total': len(errs),
                 'rmse_mm': (sum(e * e for e in errs) / len(errs)) ** 0.5,
                 'mae_mm': sum(abs(e) for e in errs) / len(errs), 'mean_error_mm': 0.0,
                 'max_abs_error_mm': max(abs(e) for e in errs), 'scale': 1.0,
                 'rmse_scale_removed_mm': 0.0, 'ate_m': 0.0, 'wall_s': 0.0, 'cpu_s': 0.0,
                 'span': str(i), 'surveyed_mm': s, 'measured_mm': s + e, 'error_mm': e,
                 'span_found': True} for i, (e, s) in enumerate(zip(errs, surveyed))]
    rows = run('office', 'stsoslam', [30.0, -30.0], [4000, 9000]) \
        + run('mine', 'stsoslam', [10.0, 40.0], [5000, 5000]) + run('mine', 'truth', [5.0, 5.0], [5000, 5000])
    md = '\n'.join(targets_markdown(summarise_rows(rows)))
    assert '≤ 40 mm RMSE: **met** — 30.0 mm' in md
    # mine: 0.2 % and 0.8 % -> mean 0.5 % met as a mean, not for every span; half within
    assert 'mean 0.50 % (**met** as a mean), max 0.80 % (**not met** for every span); 50 %' in md
    rows[0]['rmse_mm'] = rows[1]['rmse_mm'] = 41.0
    assert '**not met** — 41.0 mm' in '\n'.join(targets_markdown(summarise_rows(rows)))


def test_wall_labels_name_the_rectangle_side_a_segment_lies_on():
    import numpy as np
    from stsoslam_offline.bench.floorplan_diagnose import _wall_rects, corner_label, wall_label
    from stsoslam_offline.simulation.worlds import make_world
    rects = _wall_rects(make_world('mine'))
    assert len(rects) == 7                                   # the boundary and six pillars
    k, x0, y0, x1, y1 = rects[1]                             # the first pillar, 20 m x 30 m
    assert (x1 - x0, y1 - y0) == pytest.approx((20.0, 30.0))
    west = np.array([[x0 - 0.05, y0 + 5.0], [x0 + 0.05, y0 + 9.0]])
    south = np.array([[x0 + 3.0, y0], [x0 + 8.0, y0 + 0.1]])
    assert wall_label(rects, west) == 4 * k + 3
    assert wall_label(rects, south) == 4 * k + 0
    assert wall_label(rects, west + [2.0, 0.0]) == -1        # 2 m off any wall
    assert wall_label(rects, np.array([[x0, y0], [x0 + 3.0, y0 + 3.0]])) == -1   # diagonal
    assert corner_label(rects, np.array([x1 + 0.1, y1 - 0.1])) == 10000 + 4 * k + 2


def test_floorplan_bench_with_posegraph_refinement(tmp_path, monkeypatch):
    """With refine.posegraph on, the filters' maps are drawn along the refined path (as the map
    job draws them) and the section says so; the references are untouched."""
    import dataclasses
    import stsoslam_offline.bench.floorplan as fb
    import stsoslam_offline.posegraph.refine as pr
    from stsoslam_offline.config import SlamConfig
    calls = []
    real = pr.refine_result

    def counting(result, pairs, cfg, max_range_m, should_stop=None):
        out = real(result, pairs, cfg, max_range_m, should_stop)
        calls.append((result.best_trajectory.poses.copy(), out.trajectory.poses.copy()))
        return out
    monkeypatch.setattr(pr, 'refine_result', counting)
    base = SlamConfig()
    base = dataclasses.replace(base, refine=dataclasses.replace(base.refine, posegraph=True))
    res = fb.run_floorplan_bench(tmp_path, worlds=('office',), seeds=(2,), algorithms=('fastslam2',),
                                 particles=5, duration_s=15.0, base=base,
                                 overrides=('refine.posegraph=true',))
    assert len(calls) == 1                                  # the filter run only
    before, after = calls[0]
    assert before.shape == after.shape
    assert len(res['rows']) == 4 * 8
    assert 'pose-graph refinement on' in (tmp_path / 'SECTION.md').read_text()


def test_floorplan_bench_without_references(tmp_path):
    res = run_floorplan_bench(tmp_path, worlds=('office',), seeds=(2,), algorithms=('fastslam2',),
                              particles=5, duration_s=15.0, references=())
    assert {r['algorithm'] for r in res['rows']} == {'fastslam2'} and len(res['rows']) == 8
    assert [s['algorithm'] for s in res['summary']] == ['fastslam2']
    assert '| truth |' not in (tmp_path / 'SECTION.md').read_text()


def test_per_span_table_and_csv_round_trip(tmp_path):
    """``per_span_markdown`` gives each span's mean / largest |relative error| per algorithm, and
    ``--from-csv`` rebuilds the same summary from ``spans.csv``."""
    from stsoslam_offline.bench.floorplan import (
        _csv, main, per_span_markdown, rows_from_csv, summarise_rows)

    def row(alg, seed, span, err, found=True):
        return {'world': 'mine', 'seed': seed, 'algorithm': alg, 'scans': 10, 'found': 2, 'total': 2,
                'rmse_mm': 1.0, 'mae_mm': 1.0, 'mean_error_mm': 0.0, 'max_abs_error_mm': 1.0,
                'scale': 1.0, 'rmse_scale_removed_mm': 1.0, 'ate_m': 0.1, 'wall_s': 1.0, 'cpu_s': 1.0,
                'span': span, 'surveyed_mm': 5000.0, 'measured_mm': 5000.0 + err if found else None,
                'error_mm': err if found else None, 'span_found': found}
    rows = [row('stsoslam', 1, 'A', 50.0), row('stsoslam', 2, 'A', -150.0),
            row('stsoslam', 1, 'B', 10.0), row('stsoslam', 2, 'B', 0.0, found=False),
            row('truth', 1, 'A', 20.0), row('truth', 2, 'A', 20.0),
            row('truth', 1, 'B', -5.0), row('truth', 2, 'B', 5.0)]
    md = '\n'.join(per_span_markdown(rows))
    assert '| A | 5000 | 2.00 (3.00, s2) | 0.40 (0.40, s2) |' in md     # (1 + 3) / 2 %, max 3 % on seed 2
    assert '| B | 5000 | 0.20 (0.20, s1, 1 not found) | 0.10 (0.10, s2) |' in md
    (tmp_path / 'spans.csv').write_text(_csv(rows))
    back = rows_from_csv(tmp_path / 'spans.csv')
    assert [r['span_found'] for r in back] == [r['span_found'] for r in rows]
    assert back[3]['measured_mm'] is None and back[1]['error_mm'] == -150.0 and back[1]['seed'] == 2
    assert main([str(tmp_path), '--seeds', '2', '--from-csv']) == 0
    summary = list(csv.DictReader(open(tmp_path / 'summary.csv')))
    want = summarise_rows(rows)
    assert [s['algorithm'] for s in summary] == [s['algorithm'] for s in want]
    assert float(summary[0]['rel_mean_pct']) == pytest.approx(want[0]['rel_mean_pct'], abs=1e-4)
    assert '| A | 5000 |' in (tmp_path / 'SECTION.md').read_text()


def test_floorplan_bench_in_chunks_appends_and_measures_from_the_cloud(tmp_path, monkeypatch):
    """``append``: a second chunk's runs join the first's in spans.csv (neither lost); the surface
    rule reaches the check (cloud: the returns place the surfaces; grid: the grid rule alone)."""
    import stsoslam_offline.bench.floorplan as fb
    seen = []
    real = fb.check_floorplan

    def spy(*a, **kw):
        seen.append(kw.get('surface_points') is not None)
        return real(*a, **kw)
    monkeypatch.setattr(fb, 'check_floorplan', spy)
    kw = dict(worlds=('office',), algorithms=(), particles=5, duration_s=8.0, references=('truth',))
    run_floorplan_bench(tmp_path, seeds=(1,), **kw)
    assert seen == [True]
    res = run_floorplan_bench(tmp_path, seeds=(2,), surface='grid', append=True, **kw)
    assert seen == [True, False]
    assert sorted({(r['seed'], r['algorithm']) for r in res['rows']}) == [(1, 'truth'), (2, 'truth')]
    assert len(fb.rows_from_csv(tmp_path / 'spans.csv')) == 16
    again = run_floorplan_bench(tmp_path, seeds=(2,), append=True, **kw)     # a rerun replaces
    assert len(again['rows']) == 16
