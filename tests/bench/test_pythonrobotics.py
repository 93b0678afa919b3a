"""bench.pythonrobotics: the unicycle model, and the side-by-side run when a copy of
PythonRobotics' fast_slam2.py is given (env PYTHONROBOTICS_FASTSLAM2; skipped otherwise)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from stsoslam_offline.bench.pythonrobotics import UnicycleModel, load_pythonrobotics, side_by_side


def test_unicycle_jacobians_match_finite_differences():
    m = UnicycleModel(1.0, np.deg2rad(20.0))
    x = np.array([1.0, -2.0, 0.7])
    u = np.array([1.2, 0.1])
    dt, eps = 0.1, 1e-6
    Fx = m.jac_state(x, u, dt)
    Fv = m.jac_noise(x, u, dt)
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        np.testing.assert_allclose((m.f(x + e, u, None, dt) - m.f(x - e, u, None, dt)) / (2 * eps), Fx[:, i],
                                   atol=1e-7)
    for i in range(2):
        e = np.zeros(2)
        e[i] = eps
        np.testing.assert_allclose((m.f(x, u, e, dt) - m.f(x, u, -e, dt)) / (2 * eps), Fv[:, i], atol=1e-7)


def test_missing_source_is_reported(tmp_path):
    with pytest.raises(FileNotFoundError, match='fast_slam2.py not found'):
        load_pythonrobotics(tmp_path / 'fast_slam2.py')


@pytest.mark.skipif(not os.environ.get('PYTHONROBOTICS_FASTSLAM2')
                    or not Path(os.environ['PYTHONROBOTICS_FASTSLAM2']).is_file(),
                    reason="PYTHONROBOTICS_FASTSLAM2 does not name a copy of PythonRobotics' fast_slam2.py")
def test_side_by_side_on_a_short_scenario():
    rows = side_by_side(os.environ['PYTHONROBOTICS_FASTSLAM2'], particles=(5,), sim_time=6.0)
    assert [r['implementation'] for r in rows] == ['PythonRobotics FastSLAM 2.0', 'stsoslam-offline FastSLAM 2.0']
    assert rows[0]['steps'] == rows[1]['steps'] > 50 and rows[0]['sightings'] > 0
    assert all(r['cpu_s'] > 0 and np.isfinite(r['pos_rmse_m']) for r in rows)
    assert rows[1]['pos_rmse_m'] < 3.0                     # our filter tracks the toy route


@pytest.mark.skipif(not os.environ.get('PYTHONROBOTICS_FASTSLAM2')
                    or not Path(os.environ['PYTHONROBOTICS_FASTSLAM2']).is_file(),
                    reason="PYTHONROBOTICS_FASTSLAM2 does not name a copy of PythonRobotics' fast_slam2.py")
def test_side_by_side_both_folds():
    rows = side_by_side(os.environ['PYTHONROBOTICS_FASTSLAM2'], particles=(5,), sim_time=4.0,
                        algorithms=('fastslam2', 'stsoslam'), folds=('sequential', 'stacked'))
    assert [r['implementation'] for r in rows[1:]] == [
        'stsoslam-offline FastSLAM 2.0 [sequential]', 'stsoslam-offline FastSLAM 2.0 [stacked]',
        'stsoslam-offline STSOSLAM [sequential]', 'stsoslam-offline STSOSLAM [stacked]']
    assert all(r['cpu_s'] > 0 and r['pos_rmse_m'] < 3.0 for r in rows[1:])


@pytest.mark.skipif(not os.environ.get('PYTHONROBOTICS_FASTSLAM2')
                    or not Path(os.environ['PYTHONROBOTICS_FASTSLAM2']).is_file(),
                    reason="PYTHONROBOTICS_FASTSLAM2 does not name a copy of PythonRobotics' fast_slam2.py")
def test_side_by_side_both_kernels():
    timings = {}
    rows = side_by_side(os.environ['PYTHONROBOTICS_FASTSLAM2'], particles=(5,), sim_time=4.0,
                        algorithms=('fastslam2',), folds=('sequential', 'stacked'),
                        kernels=('numpy', 'numba'), timings=timings)
    assert [r['implementation'] for r in rows[1:]] == [
        'stsoslam-offline FastSLAM 2.0 [sequential, numpy]', 'stsoslam-offline FastSLAM 2.0 [sequential, numba]',
        'stsoslam-offline FastSLAM 2.0 [stacked, numpy]', 'stsoslam-offline FastSLAM 2.0 [stacked, numba]']
    assert timings['numba_warmup_s'] > 0
    # same recorded stream, same seed: the kernels follow the reference's path
    assert rows[1]['pos_rmse_m'] == pytest.approx(rows[2]['pos_rmse_m'], rel=1e-6)
    assert rows[3]['pos_rmse_m'] == pytest.approx(rows[4]['pos_rmse_m'], rel=1e-6)
