"""Streaming voxel-filtered point cloud: bounded by the map, not the log; exact centroids."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.mapping.cloud import PointCloudAccumulator
from stsoslam_offline.mapping.occupancy import scan_points_world
from stsoslam_offline.types import Scan


def line_scan(k: int) -> Scan:
    # 10 valid beams per scan + 1 invalid
    r = np.r_[np.full(10, 1.0 + k * 1e-3), 99.0]
    return Scan(float(k), r, -0.5, 0.1, 0.05, 30.0)


def _voxel_centroids(pts: np.ndarray, v: float) -> np.ndarray:
    """Reference: centroid of the points in every voxel, by a plain dict (sorted by voxel)."""
    groups: dict = {}
    for x, y in pts:
        groups.setdefault((int(np.floor(x / v)), int(np.floor(y / v))), []).append((x, y))
    return np.array([np.mean(groups[k], axis=0) for k in sorted(groups)])


def test_small_voxels_keep_every_point_and_centroids_are_exact():
    poses = np.column_stack((np.arange(20.0), np.zeros(20), np.linspace(-3, 3, 20)))
    scans = [line_scan(k) for k in range(20)]
    acc = PointCloudAccumulator(max_points=10_000, voxel_m=1e-4)
    for s, p in zip(scans, poses):
        acc.add(s, p)
    got = acc.points()
    want = scan_points_world(scans, poses)
    assert acc.total == 200 and got.shape == (200, 2)        # all points in distinct voxels
    order = np.lexsort((want[:, 1], want[:, 0]))
    np.testing.assert_allclose(got[np.lexsort((got[:, 1], got[:, 0]))], want[order], atol=1e-12)


def test_centroids_match_a_reference_voxel_filter(rng):
    acc = PointCloudAccumulator(max_points=100_000, voxel_m=0.1)
    robot = rng.uniform(-2, 2, (3000, 2))
    pose = np.array([1.0, -2.0, 0.7])
    for part in np.array_split(robot, 7):
        acc.add_points_robot(part, pose)
    c, s = np.cos(0.7), np.sin(0.7)
    world = np.column_stack((1.0 + c * robot[:, 0] - s * robot[:, 1],
                             -2.0 + s * robot[:, 0] + c * robot[:, 1]))
    ref = _voxel_centroids(world, 0.1)
    got = acc.points()
    assert got.shape == ref.shape
    np.testing.assert_allclose(got[np.lexsort((got[:, 1], got[:, 0]))],
                               ref[np.lexsort((ref[:, 1], ref[:, 0]))], atol=1e-9)


def test_repeating_the_log_does_not_grow_the_cloud():
    """Driving the same place ten times touches the same voxels: same size, same points."""
    poses = np.column_stack((np.linspace(0, 3, 50), np.zeros(50), np.zeros(50)))
    one = PointCloudAccumulator(max_points=10_000, voxel_m=0.05)
    ten = PointCloudAccumulator(max_points=10_000, voxel_m=0.05)
    for k in range(50):
        one.add(line_scan(0), poses[k])
    peak = 0
    for _ in range(10):
        for k in range(50):
            ten.add(line_scan(0), poses[k])
            peak = max(peak, ten.held)
    assert ten.total == 10 * one.total
    np.testing.assert_allclose(ten.points(), one.points(), atol=1e-12)
    assert peak <= one.points().shape[0] + 262_144


def test_cap_coarsens_the_voxels_and_covers_the_whole_log():
    acc = PointCloudAccumulator(max_points=100, voxel_m=0.01)
    poses = np.column_stack((np.arange(5000.0), np.zeros(5000), np.zeros(5000)))
    peak = 0
    for k in range(5000):
        acc.add(line_scan(k), poses[k])
        peak = max(peak, acc.held)
    pts = acc.points()
    assert acc.total == 50_000 and 0 < pts.shape[0] <= 100
    assert peak <= 3 * 100 + 30                     # voxels + points + queued beams near the cap
    assert acc.voxel_m > 0.01 and np.log2(acc.voxel_m / 0.01) % 1 == 0   # doubled k times
    # spread over the whole drive (x = scan index + ~1 m), not just its beginning
    assert pts[:, 0].min() < 200 and pts[:, 0].max() > 4800
    assert np.all(np.diff(np.sort(pts[:, 0])) < 300)
    s = acc.summary()
    assert s['returns'] == 50_000 and s['points'] == pts.shape[0] and s['voxel_m'] == acc.voxel_m


def test_deterministic_and_independent_of_batching():
    poses = np.column_stack((np.arange(300.0) * 0.01, np.zeros(300), np.zeros(300)))
    a = PointCloudAccumulator(max_points=50, voxel_m=0.01)
    b = PointCloudAccumulator(max_points=50, voxel_m=0.01)
    for k in range(300):
        a.add(line_scan(k), poses[k])
        b.add(line_scan(k), poses[k])
        if k % 7 == 0:
            b._merge()                               # merging at other moments: same result
    np.testing.assert_allclose(a.points(), b.points(), atol=1e-12)
    assert a.voxel_m == b.voxel_m
