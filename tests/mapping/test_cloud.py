"""Streaming point-cloud accumulator: bounded memory, even coverage, exact transform."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.mapping.cloud import PointCloudAccumulator
from stsoslam_offline.mapping.occupancy import scan_points_world
from stsoslam_offline.types import Scan


def line_scan(k: int) -> Scan:
    # 10 valid beams per scan + 1 invalid
    r = np.r_[np.full(10, 1.0 + k * 1e-3), 99.0]
    return Scan(float(k), r, -0.5, 0.1, 0.05, 30.0)


def test_below_cap_equals_all_points():
    poses = np.column_stack((np.arange(20.0), np.zeros(20), np.linspace(-3, 3, 20)))
    scans = [line_scan(k) for k in range(20)]
    acc = PointCloudAccumulator(max_points=10_000)
    for s, p in zip(scans, poses):
        acc.add(s, p)
    np.testing.assert_allclose(acc.points(), scan_points_world(scans, poses))
    assert acc.total == 200


def test_cap_is_exact_memory_bounded_and_covers_the_whole_log():
    acc = PointCloudAccumulator(max_points=100)
    poses = np.column_stack((np.arange(5000.0), np.zeros(5000), np.zeros(5000)))
    peak = 0
    for k in range(5000):
        acc.add(line_scan(k), poses[k])
        peak = max(peak, acc._held)
    pts = acc.points()
    assert acc.total == 50_000 and pts.shape == (100, 2)
    assert peak <= 2 * 100 + 10                     # never more than twice the cap (+ one scan)
    # spread over the whole drive (x = scan index + ~1 m), not just its beginning
    assert pts[:, 0].min() < 100 and pts[:, 0].max() > 4900
    assert np.all(np.diff(np.sort(pts[:, 0])) < 200)
