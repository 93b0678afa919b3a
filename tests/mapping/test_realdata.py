"""The occupancy grid and products on a real log (Intel lab, SLAM-corrected poses)."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import MapConfig
from stsoslam_offline.mapping.exports import write_pgm_yaml
from stsoslam_offline.mapping.occupancy import FREE, OCCUPIED, OccupancyBuilder, classify_cells
from stsoslam_offline.bench.mapping import _corrected, map_consistency

pytestmark = pytest.mark.realdata


@pytest.fixture(scope='module')
def intel_corrected(request):
    shared = request.getfixturevalue('shared_data')
    return _corrected(shared / 'intel-lab' / 'intel-corrected.log.gz')


def test_intel_corrected_map_is_consistent_with_its_scans(intel_corrected, tmp_path):
    scans, poses = intel_corrected
    assert len(scans) > 850
    cfg = MapConfig()
    b = OccupancyBuilder(cfg)
    for s, p in zip(scans, poses):
        b.add(s, p)
    grid = b.grid()
    cls = classify_cells(grid, cfg.occupied_thresh, cfg.free_thresh)
    res, (x0, y0) = grid.resolution, grid.origin[:2]
    # the robot drove through free space: its own cells are free
    r = np.floor((poses[:, 1] - y0) / res).astype(int)
    c = np.floor((poses[:, 0] - x0) / res).astype(int)
    assert np.mean(cls[r, c] == FREE) > 0.95
    # the scans' returns land on walls: within one cell of an occupied cell
    cons = map_consistency(grid, scans, poses, cfg)
    assert cons['returns_within_1_cell'] > 0.9
    occ = cls == OCCUPIED
    # the Intel lab is about 39 m x 29 m: occupied cells span that, not the 80 m sensor range
    rows, cols = np.nonzero(occ)
    span = (np.ptp(cols) * res, np.ptp(rows) * res)
    assert 33 < span[0] < 45 and 24 < span[1] < 35
    pgm, yml = write_pgm_yaml(tmp_path, grid, cfg)
    h, w = grid.log_odds.shape
    assert pgm.stat().st_size > h * w


@pytest.mark.slow
def test_full_intel_bag_streams_into_a_map_sized_grid(shared_data):
    from stsoslam_offline.bench.mapping import load_scans_with_odometry
    scans, poses = load_scans_with_odometry(shared_data / 'intel-lab' / 'intel.orig.bag')
    assert len(scans) == 13631
    b = OccupancyBuilder(MapConfig())
    for s, p in zip(scans, poses):
        b.add(s, p)
    grid = b.grid()
    assert b.scans_used == 13631 and b.beams_used == 13631 * 180
    # bounded by the (drifting raw-odometry) map's extent plus the 30 m clearing range,
    # not by the log: 2.45 M beams went into a few million cells
    h, w = grid.log_odds.shape
    assert h * w < 12_000_000
    assert np.abs(grid.log_odds).max() <= MapConfig().log_odds_clamp
    occ = classify_cells(grid, 0.65, 0.196) == OCCUPIED
    assert occ.sum() > 10_000
