"""Hand-made SLAM results for the map-product tests (fields as in stsoslam_offline.types)."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.types import LandmarkKind, MapLandmarks, SlamResult, Trajectory


def make_landmarks() -> MapLandmarks:
    """Three walls of a 10 m room (one of unknown extent) and two corners."""
    L, P = LandmarkKind.LINE, LandmarkKind.POINT
    kind = np.array([L, L, L, P, P], np.int8)
    # lines in Hessian normal form: x cos(a) + y sin(a) = rho
    means = np.array([[5.0, 0.0], [5.0, np.pi / 2], [5.0, np.pi], [5.0, 5.0], [-5.0, 5.0]])
    covs = np.array([[[0.01, 0.001], [0.001, 0.0004]]] * 3
                    + [[[0.04, 0.01], [0.01, 0.09]], [[0.0025, 0.0], [0.0, 0.0025]]])
    seen = np.array([12, 7, 3, 9, 4], np.int32)
    nan = [[np.nan, np.nan], [np.nan, np.nan]]
    segments = np.array([[[5.0, -5.0], [5.0, 5.0]], [[5.0, 5.0], [-5.0, 5.0]], nan, nan, nan])
    ids = np.array([0, 1, 2, 7, 8], np.int64)
    return MapLandmarks(kind, means, covs, seen, segments, ids)


def make_result(n: int = 50) -> SlamResult:
    t = np.linspace(100.0, 110.0, n)
    poses = np.column_stack((np.linspace(-3, 3, n), np.sin(np.linspace(0, 3, n)),
                             np.zeros(n)))
    odom = poses + np.column_stack((np.linspace(0, 0.8, n), np.zeros(n), np.zeros(n)))
    u = t[::2]
    return SlamResult(
        trajectory=Trajectory(t, poses), best_trajectory=Trajectory(t, poses.copy()),
        odometry=Trajectory(t, odom), landmarks=make_landmarks(),
        ess=np.linspace(30, 10, u.size), fading=np.ones(u.size), update_stamps=u,
        pose_std=np.linspace(0.01, 0.2, n), degenerate=[(103.0, 105.0)],
        counts={'scans': n}, timings_s={'filter': 1.0})


@pytest.fixture
def slam_result() -> SlamResult:
    return make_result()
