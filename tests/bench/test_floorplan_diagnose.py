"""The span-error diagnosis renders every reference map and checks it against the plan."""
from __future__ import annotations

from stsoslam_offline.bench.floorplan_diagnose import diagnose_one, diagnosis_markdown


def test_diagnosis_rows_and_markdown():
    rows = diagnose_one('office', 2, filters=('fastslam2',), particles=5, duration_s=15.0)
    maps = {r['map'] for r in rows}
    assert maps == {'truth', 'odometry', 'icp_unoriented', 'icp', 'fastslam2_truth_control'}
    assert len(rows) == 5 * 8
    truth = [r for r in rows if r['map'] == 'truth']
    assert all(r['ate_m'] == 0.0 for r in truth)
    assert all(r['error_mm'] is None or abs(r['error_mm']) < 50 for r in truth)
    odo = [r for r in rows if r['map'] == 'odometry']
    assert odo[0]['ate_m'] > 0.0                  # noisy wheel odometry is not the truth
    md = diagnosis_markdown(rows, 'cmd')
    assert '### office' in md and '| 2 | icp |' in md and '| 2 | fastslam2_truth_control |' in md
