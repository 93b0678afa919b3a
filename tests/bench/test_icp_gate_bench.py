"""bench.icp_gate: acceptance rows scored from a map output folder (synthetic folder, known errors)."""
from __future__ import annotations

import json

import numpy as np

from stsoslam_offline.bench.icp_gate import ACCEPTANCE_FIELDS, run_folder_row


def _tum(path, stamps, xy):
    path.write_text(''.join(f'{t:.6f} {x:.6f} {y:.6f} 0 0 0 0 1\n' for t, (x, y) in zip(stamps, xy)))


def test_run_folder_row_scores_best_and_mean(tmp_path):
    stamps = np.arange(0.0, 100.0, 1.0) + 1000.0
    truth = np.column_stack((0.1 * (stamps - 1000.0), np.zeros_like(stamps)))
    _tum(tmp_path / 'trajectory.tum', stamps, truth)                    # exact
    _tum(tmp_path / 'trajectory_filtered.tum', stamps, truth * 1.1)     # 10 % long
    (tmp_path / 'run.json').write_text(json.dumps({
        'seed': 3, 'timings_s': {'slam.loop_closure_s': 1.234, 'slam.loop_closure_cpu_s': 0.5},
        'counts': {'landmarks': 7, 'updates': 9, 'loop_checks': 4, 'loop_corrections': 2,
                   'loop_corrections_best_path': 1}}))
    # one short (10 s, 1 m) and one long (50 s, 5 m) relation along x
    rel = tmp_path / 'r.relations'
    rel.write_text('1010 1020 1.0 0 0 0 0 0\n1020 1070 5.0 0 0 0 0 0\n')
    row = run_folder_row(tmp_path, rel, 'spec', 'here')
    assert set(row) <= set(ACCEPTANCE_FIELDS)
    assert row['best_all_trans_m'] == 0.0
    assert abs(row['mean_short_trans_m'] - 0.1) < 1e-6
    assert abs(row['mean_long_trans_m'] - 0.5) < 1e-6
    assert abs(row['mean_all_trans_m'] - 0.3) < 1e-6
    assert row['seed'] == 3 and row['loop_corrections'] == 2 and row['loop_closure_s'] == 1.23
