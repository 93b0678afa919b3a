"""Relations metric (Kümmerle et al. 2009) on synthetic trajectories with known errors, and
the raw-odometry score of the Intel log."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.evaluation.relations import evaluate_relations, match_stamps, read_relations
from stsoslam_offline.geometry import between
from stsoslam_offline.types import Scan, Trajectory


def _truth(n=200, seed=0):
    rng = np.random.default_rng(seed)
    stamps = 1000.0 + 0.2 * np.arange(n) + rng.uniform(0, 0.01, n)
    th = np.cumsum(rng.normal(0, 0.1, n))
    xy = np.cumsum(np.column_stack((np.cos(th), np.sin(th))) * 0.3, axis=0)
    return Trajectory(stamps, np.column_stack((xy, np.angle(np.exp(1j * th)))))


def _write_relations(path, traj, pairs):
    lines = []
    for i, j in pairs:
        d = between(traj.poses[i], traj.poses[j])
        lines.append(f'{traj.stamps[i]:.6f} {traj.stamps[j]:.6f} {d[0]:.9f} {d[1]:.9f} 0 0 0 {d[2]:.9f}')
    path.write_text('\n'.join(lines) + '\n')
    return path


def _pairs(n):
    short = [(i, i + 5) for i in range(0, n - 5, 3)]          # 1 s apart
    long = [(i, i + 180) for i in range(0, n - 180, 7)]       # 36 s apart
    return short + long


def test_perfect_estimate_scores_zero(tmp_path):
    truth = _truth()
    p = _write_relations(tmp_path / 'r.relations', truth, _pairs(len(truth)))
    res = evaluate_relations(truth, p)
    assert res['relations_used'] == res['relations_total'] == len(_pairs(len(truth)))
    assert res['translational_m']['mean'] < 1e-6
    assert res['rotational_deg']['mean'] < 1e-5
    assert res['unmatched'] == 0


def test_known_scale_error(tmp_path):
    """Positions scaled by 1.1 (headings kept): each relation's error is 0.1 |d_ij|."""
    truth = _truth()
    pairs = _pairs(len(truth))
    p = _write_relations(tmp_path / 'r.relations', truth, pairs)
    est = Trajectory(truth.stamps, np.column_stack((1.1 * truth.poses[:, :2], truth.poses[:, 2])))
    res = evaluate_relations(est, p)
    d = np.array([np.hypot(*between(truth.poses[i], truth.poses[j])[:2]) for i, j in pairs])
    assert res['translational_m']['mean'] == pytest.approx(0.1 * d.mean(), rel=1e-6)
    assert res['translational_m']['std'] == pytest.approx(0.1 * d.std(), rel=1e-6)
    assert res['translational_sq_m2']['mean'] == pytest.approx(np.mean((0.1 * d) ** 2), rel=1e-6)
    assert res['rotational_deg']['mean'] < 1e-5
    n_short = sum(1 for i, j in pairs if j - i == 5)
    assert res['short']['relations_used'] == n_short
    assert res['long']['relations_used'] == len(pairs) - n_short
    d_short = d[:n_short]
    assert res['short']['translational_m']['mean'] == pytest.approx(0.1 * d_short.mean(), rel=1e-6)


def test_known_heading_error(tmp_path):
    """One pose turned by 2 deg: exactly the relations touching it have 2 deg error."""
    truth = _truth()
    pairs = _pairs(len(truth))
    p = _write_relations(tmp_path / 'r.relations', truth, pairs)
    poses = truth.poses.copy()
    poses[30, 2] += np.deg2rad(2.0)
    res = evaluate_relations(Trajectory(truth.stamps, poses), p)
    touching = sum(1 for i, j in pairs if 30 in (i, j))
    assert touching > 0
    assert res['rotational_deg']['mean'] == pytest.approx(2.0 * touching / len(pairs), rel=1e-6)
    assert res['rotational_deg']['max'] == pytest.approx(2.0, rel=1e-6)


def test_unmatched_relations_are_counted_and_located(tmp_path):
    truth = _truth()
    pairs = _pairs(len(truth))
    p = _write_relations(tmp_path / 'r.relations', truth, pairs)
    est = Trajectory(truth.stamps[:100], truth.poses[:100])
    res = evaluate_relations(est, p)
    expected_used = sum(1 for i, j in pairs if j < 100)
    assert res['relations_used'] == expected_used
    assert res['unmatched'] == len(pairs) - expected_used
    assert res['unmatched_first'][0].startswith(f'{p}:')
    # a stamp 2 ms off does not match with the default 1 ms tolerance
    shifted = Trajectory(truth.stamps + 0.002, truth.poses)
    with pytest.raises(EvaluationError, match='none of the'):
        evaluate_relations(shifted, p)
    assert evaluate_relations(shifted, p, tol_s=0.005)['relations_used'] == len(pairs)


def test_malformed_lines_name_file_and_line(tmp_path):
    p = tmp_path / 'bad.relations'
    p.write_text('1 2 0 0 0 0 0 0\n\n3 4 0 0 0 0 0\n')
    with pytest.raises(EvaluationError, match=r'bad\.relations:3: a relation needs 8 fields'):
        read_relations(p)
    p.write_text('1 2 0 0 0 0 0 0\n1 2 x 0 0 0 0 0\n')
    with pytest.raises(EvaluationError, match=r'bad\.relations:2: not a number'):
        read_relations(p)
    with pytest.raises(EvaluationError, match='cannot read'):
        read_relations(tmp_path / 'missing.relations')


def test_match_stamps_nearest_within_tolerance():
    st = np.array([3.0, 1.0, 2.0])
    idx = match_stamps(st, np.array([1.0004, 2.9995, 2.5, 0.0]), 1e-3)
    np.testing.assert_array_equal(idx, [1, 0, -1, -1])


@pytest.mark.realdata
def test_intel_raw_odometry_score(shared_data):
    """Raw odometry interpolated at the scan stamps; the issue reports 7.4 +- 14.3 m."""
    from formats import open_log
    bag = shared_data / 'intel-lab' / 'intel.orig.bag'
    rel_path = shared_data / 'intel-lab' / 'intel.relations'
    if not bag.is_file() or not rel_path.is_file():
        pytest.skip('Intel bag or relations not in ../shared/data')
    scan_t, odo_t, odo_p = [], [], []
    with open_log(bag) as reader:
        for rec in reader.records():
            if isinstance(rec, Scan):
                scan_t.append(rec.stamp)
            else:
                odo_t.append(rec.stamp)
                odo_p.append(rec.pose)
    scan_t = np.asarray(scan_t)
    odo_t = np.asarray(odo_t)
    odo_p = np.asarray(odo_p)
    th = np.unwrap(odo_p[:, 2])
    poses = np.column_stack([np.interp(scan_t, odo_t, v) for v in (odo_p[:, 0], odo_p[:, 1], th)])
    res = evaluate_relations(Trajectory(scan_t, poses), rel_path)
    assert res['relations_total'] == 2984
    assert res['relations_used'] == 2984
    assert res['translational_m']['mean'] == pytest.approx(7.4, abs=0.1)
    assert res['translational_m']['std'] == pytest.approx(14.3, abs=0.1)
    assert res['short']['translational_m']['mean'] < 0.1
    assert res['long']['translational_m']['mean'] > 5.0
