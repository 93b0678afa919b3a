"""TUM files, association, Umeyama alignment, ATE and RPE with evo's definitions."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.evaluation.trajectory import (associate, evaluate_groundtruth, format_tum,
                                                    read_tum, rpe_pairs, umeyama_2d, write_tum)
from stsoslam_offline.geometry import compose, wrap_angle
from stsoslam_offline.types import Trajectory


def _traj(n=300, seed=1):
    rng = np.random.default_rng(seed)
    th = np.cumsum(rng.normal(0, 0.05, n))
    xy = np.cumsum(np.column_stack((np.cos(th), np.sin(th))) * 0.2, axis=0)
    return Trajectory(100.0 + 0.1 * np.arange(n), np.column_stack((xy, wrap_angle(th))))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(-10, 10)),
                min_size=1, max_size=20))
def test_tum_round_trip(tmp_path_factory, rows):
    poses = np.array(rows, float)
    stamps = 1.6e9 + np.arange(len(rows)) * 0.05
    traj = Trajectory(stamps, poses)
    p = write_tum(traj, tmp_path_factory.mktemp('tum') / 'trajectory.tum')
    back = read_tum(p)
    np.testing.assert_allclose(back.stamps, stamps, atol=1e-6)
    np.testing.assert_allclose(back.poses[:, :2], poses[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(back.poses[:, 2] - poses[:, 2]), 0.0, atol=1e-7)


def test_tum_lines_are_evo_readable():
    text = format_tum(Trajectory(np.array([1.5]), np.array([[1.0, 2.0, np.pi / 2]])))
    row = text.splitlines()[1].split()
    assert len(row) == 8 and row[3] == '0'
    q = np.array(row[4:], float)
    np.testing.assert_allclose(q, [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], atol=1e-9)


def test_tum_read_errors_name_file_and_line(tmp_path):
    p = tmp_path / 'gt.tum'
    p.write_text('# header\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n')
    with pytest.raises(EvaluationError, match=r'gt\.tum:3: a TUM pose needs 8 fields'):
        read_tum(p)
    p.write_text('1 0 0 0 0 0 0 1\n2 0 zero 0 0 0 0 1\n')
    with pytest.raises(EvaluationError, match=r'gt\.tum:2: not a number'):
        read_tum(p)
    p.write_text('1 0 0 0 0 0 0 0\n')
    with pytest.raises(EvaluationError, match=r'gt\.tum:1: zero quaternion'):
        read_tum(p)
    p.write_text('# nothing\n')
    with pytest.raises(EvaluationError, match='no poses'):
        read_tum(p)


def test_association_respects_t_max_diff():
    ref = _traj(10)
    est = Trajectory(ref.stamps + np.r_[0.005, 0.02, np.zeros(8)], ref.poses)
    ri, ei = associate(ref, est, t_max_diff=0.01)
    assert 1 not in ri and 0 in ri
    assert len(ri) == 9
    np.testing.assert_array_equal(ri, ei)
    # one-to-one: two reference stamps close to one estimate stamp claim it once
    ref2 = Trajectory(np.array([1.0, 1.004]), np.zeros((2, 3)))
    est2 = Trajectory(np.array([1.003]), np.zeros((1, 3)))
    ri, ei = associate(ref2, est2, 0.01)
    np.testing.assert_array_equal(ri, [1])


def test_umeyama_recovers_similarity(rng):
    src = rng.normal(size=(50, 2))
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    dst = 2.5 * src @ R.T + [3.0, -1.0]
    R2, t2, s2 = umeyama_2d(src, dst, with_scale=True)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, [3.0, -1.0], atol=1e-12)
    assert s2 == pytest.approx(2.5)


def test_ate_zero_after_alignment_and_offset_without():
    gt = _traj()
    moved = compose(np.array([5.0, -2.0, 0.4]), gt.poses)       # rigidly moved copy
    est = Trajectory(gt.stamps, moved)
    res = evaluate_groundtruth(est, gt)
    assert res['associated'] == len(gt)
    assert res['ate']['translation_m']['rmse'] < 1e-9
    assert res['ate']['rotation_deg']['max'] < 1e-9
    assert res['alignment']['rotation_deg'] == pytest.approx(-np.degrees(0.4))
    assert res['rpe']['translation_m']['max'] < 1e-9
    # without alignment: a pure translation offset shows as a constant ATE
    shifted = Trajectory(gt.stamps, gt.poses + [0.3, 0.4, 0.0])
    res = evaluate_groundtruth(shifted, gt, align_trajectories=False)
    assert res['ate']['translation_m']['mean'] == pytest.approx(0.5)
    assert res['ate']['translation_m']['std'] == pytest.approx(0.0, abs=1e-12)
    assert res['ate']['translation_m']['sse'] == pytest.approx(0.25 * len(gt))


def test_rpe_frames_with_known_step_error():
    """Estimate moves 1.1x the reference per step along x: RPE(delta=1) = 0.1 x step."""
    n = 50
    gt = Trajectory(np.arange(n) * 0.1, np.column_stack((0.2 * np.arange(n), np.zeros(n), np.zeros(n))))
    est = Trajectory(gt.stamps, np.column_stack((0.22 * np.arange(n), np.zeros(n), np.zeros(n))))
    res = evaluate_groundtruth(est, gt, align_trajectories=False, rpe_delta=1)
    assert res['rpe']['pairs'] == n - 1
    assert res['rpe']['translation_m']['mean'] == pytest.approx(0.02)
    res = evaluate_groundtruth(est, gt, align_trajectories=False, rpe_delta=5)
    assert res['rpe']['pairs'] == len(range(0, n, 5)) - 1
    assert res['rpe']['translation_m']['mean'] == pytest.approx(0.1)
    # metres: evo's consecutive path pairs on the estimate (0.22 m per step)
    res = evaluate_groundtruth(est, gt, align_trajectories=False, rpe_delta=1.0, rpe_delta_unit='m')
    i, j = rpe_pairs(est.poses, 1.0, 'm')
    assert np.all(j - i == 5)                       # 5 steps of 0.22 m first exceed 1 m
    assert i[0] == 5
    assert res['rpe']['translation_m']['mean'] == pytest.approx(5 * 0.02)


def test_rpe_pairs_match_evo_index_rules():
    poses = np.zeros((10, 3))
    i, j = rpe_pairs(poses, 3)
    np.testing.assert_array_equal(np.column_stack((i, j)), [[0, 3], [3, 6], [6, 9]])
    i, j = rpe_pairs(poses, 3, all_pairs=True)
    assert len(i) == 7 and np.all(j - i == 3)
    with pytest.raises(EvaluationError, match='positive integer'):
        rpe_pairs(poses, 1.5)
    with pytest.raises(EvaluationError, match='unit'):
        rpe_pairs(poses, 1, 'furlongs')


def test_too_few_associated_poses_is_an_error():
    gt = _traj(10)
    est = Trajectory(gt.stamps + 5.0, gt.poses)
    with pytest.raises(EvaluationError, match='only 0 of 10 reference poses'):
        evaluate_groundtruth(est, gt)
