"""bench.icp_quality: the lap-consistency and match-quality figures on constructed rows, and a
whole run over a small CARMEN log."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stsoslam_offline.bench import icp_quality as q


def _lap(n, dt=0.1, turn_deg=1.0):
    t = np.arange(n) * dt
    th = np.radians(turn_deg) * np.arange(n)
    rows = np.zeros((n, 8))
    rows[:, 0] = t
    rows[:, 1] = np.cos(th)
    rows[:, 2] = np.sin(th)
    rows[:, 3] = th
    rows[:, 4] = 150
    rows[:, 5] = 0.01
    rows[:, 6] = q.MATCHED
    return rows


def test_identical_laps_agree():
    a = _lap(400)
    b = a.copy()
    b[:, 0] += 100.0
    lc = q.lap_consistency(np.vstack((a, b)), 2)
    assert lc['windows_gt'] == 0 and lc['scans_gt5'] == 0 and lc['abs_max_deg'] == 0.0


def test_a_heading_jump_in_lap_two_is_counted_once_per_second():
    a = _lap(400)
    b = a.copy()
    b[:, 0] += 100.0
    b[200:, 3] += math.radians(15.0)            # lap 2 turns 15 deg more at t = 20 s, for good
    lc = q.lap_consistency(np.vstack((a, b)), 2)
    # the windows starting within 1 s before the jump see it: seconds 19 (19.0..19.9 s)
    assert lc['windows_gt'] == 1
    assert lc['scans_gt5'] == 1
    assert lc['abs_max_deg'] == pytest.approx(15.0, abs=1e-6)
    assert lc['cum_deg']['500'] == pytest.approx(15.0, abs=1e-6)     # past the lap: the last
    with pytest.raises(ValueError, match='equal laps'):
        q.lap_consistency(np.vstack((a, b[:-1])), 2)


def test_match_quality_counts_only_accepted_matches():
    r = _lap(10)
    r[1, 5] = 0.05                      # poor by residual
    r[2, 5] = 0.035
    r[3, 4] = 60                        # poor by inliers
    r[4, 6] = q.REJECTED
    r[4, 5] = 0.09                      # a rejected match is not counted as an accepted poor one
    r[5, 7] = 1
    m = q.match_quality(r)
    assert m == {'matched': 9, 'rmse_gt_0.04': 1, 'rmse_gt_0.03': 2, 'inliers_lt_80': 1,
                 'rejected': 1, 'fired': 1}
    assert q.match_quality(np.vstack((r, r)), 2)['rmse_gt_0.03'] == 2


def test_run_on_the_corridor_sample(tmp_path, capsys):
    from pathlib import Path
    log = Path(__file__).resolve().parents[2] / 'sample_logs' / 'corridor.clf'
    out = tmp_path / 'q.csv'
    assert q.main(['run', str(log), '--label', 'x', '--csv', str(out), '--save',
                   str(tmp_path / 'rows.npy'), '--set', 'frontend.icp_turn_search=true']) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = np.load(tmp_path / 'rows.npy')
    assert d['scans'] == rows.shape[0] > 100
    assert d['matched'] == int((rows[:, 6] == q.MATCHED).sum()) > 0.9 * d['scans']
    assert d['cpu_s_per_copy'] > 0
    assert d['turn_searched_per_copy'] != ''
    assert out.read_text().splitlines()[0].startswith('label,log,copies')
