"""bench.corridor_seeds: seed lists, the ATE (rigid 2-D alignment), the before/after table."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.bench.corridor_seeds import (
    FAIL_ATE_M, FAIL_SPAN_MM, ate_rmse, compare_table, parse_seeds, summary,
)
from stsoslam_offline.types import Trajectory


def test_parse_seeds():
    assert parse_seeds('0-3') == [0, 1, 2, 3]
    assert parse_seeds('4,11,13, 24') == [4, 11, 13, 24]
    assert parse_seeds('0-2,1,7') == [0, 1, 2, 7]


def _traj(xy: np.ndarray, t: np.ndarray) -> Trajectory:
    return Trajectory(t.copy(), np.column_stack((xy, np.zeros(len(t)))))


def test_ate_is_invariant_to_a_rigid_motion_and_measures_the_rest():
    t = np.linspace(0.0, 10.0, 101)
    gt_xy = np.column_stack((np.cos(t), 2.0 * np.sin(t)))
    gt = _traj(gt_xy, t)
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = gt_xy @ R.T + np.array([3.0, -1.0])
    assert ate_rmse(_traj(moved, t), gt) < 1e-12
    # a mirror image is not a rigid motion: it must not align to zero
    assert ate_rmse(_traj(gt_xy * np.array([1.0, -1.0]), t), gt) > 0.5
    # 5 cm of alternating sideways noise (zero mean, no rotation to absorb it): ATE about 5 cm
    noisy = gt_xy.copy()
    noisy[:, 0] += 0.05 * np.where(np.arange(t.size) % 2 == 0, 1.0, -1.0)
    assert abs(ate_rmse(_traj(noisy, t), gt) - 0.05) < 0.005


def test_compare_table_counts_failures_on_either_figure():
    def row(seed, span, ate, kept):
        return {'seed': str(seed), 'span_rmse_mm': str(span), 'ate_refined_m': str(ate),
                'loops_kept': str(kept), 'ate_unrefined_m': '0.25'}
    before = [row(0, 10, 0.02, 13), row(1, 250, 0.28, 1), row(2, 20, FAIL_ATE_M + 0.01, 12)]
    after = [row(0, 12, 0.02, 13), row(1, 15, 0.03, 13), row(2, FAIL_SPAN_MM + 1, 0.03, 12)]
    text = compare_table(before, after)
    assert '| 1 | **250** → 15 |' in text
    assert 'before: failures 2 of 3' in text and 'after: failures 1 of 3' in text
    assert summary(after).startswith('failures 1 of 3; span RMSE mean 29.3 / max 61.0 mm')
