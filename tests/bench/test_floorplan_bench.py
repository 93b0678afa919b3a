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
