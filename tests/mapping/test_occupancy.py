"""Occupancy grid: synthetic rooms with known geometry, DDA ray casting, streaming."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import MapConfig
from stsoslam_offline.errors import StsoslamError
from stsoslam_offline.mapping.occupancy import (FREE, OCCUPIED, UNKNOWN, OccupancyBuilder,
                                                classify_cells, occupied_points, render_occupancy,
                                                scan_points_world)
from stsoslam_offline.types import OccupancyGrid, Scan

HALF = 5.02   # square room ~10 m x 10 m centred on the origin; walls inside a 5 cm cell


def room_scan(pose, n=720, half=HALF, sensor_pose=(0.0, 0.0, 0.0), range_max=30.0) -> Scan:
    """A 360-degree scan of the square room |x|, |y| <= half from robot ``pose``."""
    x, y, th = pose
    sx, sy, sth = sensor_pose
    c, s = np.cos(th), np.sin(th)
    ox, oy = x + c * sx - s * sy, y + s * sx + c * sy
    inc = 2 * np.pi / n
    a = th + sth - np.pi + inc * np.arange(n)
    ca, sa = np.cos(a), np.sin(a)
    with np.errstate(divide='ignore'):
        tx = np.where(ca > 0, (half - ox) / ca, np.where(ca < 0, (-half - ox) / ca, np.inf))
        ty = np.where(sa > 0, (half - oy) / sa, np.where(sa < 0, (-half - oy) / sa, np.inf))
    r = np.minimum(tx, ty)
    return Scan(0.0, r, -np.pi, inc, 0.05, range_max, np.asarray(sensor_pose, float))


def cell_of(grid: OccupancyGrid, x: float, y: float) -> tuple[int, int]:
    col = int(np.floor((x - grid.origin[0]) / grid.resolution))
    row = int(np.floor((y - grid.origin[1]) / grid.resolution))
    return row, col


def test_square_room_walls_occupied_interior_free_outside_unknown():
    cfg = MapConfig(resolution_m=0.05)
    # a walk through the room: far cells need a few misses (log-odds -0.4 each) to pass
    # free_thresh = 0.196, i.e. log-odds < -1.41
    rng = np.random.default_rng(3)
    poses = np.column_stack((rng.uniform(-3, 3, (12, 2)), rng.uniform(-np.pi, np.pi, 12)))
    grid = render_occupancy([room_scan(p) for p in poses], poses, cfg)
    cls = classify_cells(grid, cfg.occupied_thresh, cfg.free_thresh)
    # the cells holding the walls
    for x, y in [(HALF, 0.3), (-HALF, -1.2), (2.1, HALF), (-3.3, -HALF)]:
        assert cls[cell_of(grid, x, y)] == OCCUPIED, (x, y)
    # interior free, including far from every robot position
    for x, y in [(0.5, 0.5), (-4.0, -4.0), (4.0, 3.0), (-1.0, 4.5)]:
        assert cls[cell_of(grid, x, y)] == FREE, (x, y)
    # nothing beyond the walls was seen: the crop keeps at most one margin cell outside
    assert grid.origin[0] >= -HALF - 2 * cfg.resolution_m
    assert grid.origin[0] + grid.log_odds.shape[1] * cfg.resolution_m <= HALF + 2 * cfg.resolution_m
    row, col = cell_of(grid, HALF + 0.06, 0.3)
    if 0 <= col < grid.log_odds.shape[1]:
        assert cls[row, col] == UNKNOWN
    # the occupied cells trace the room's outline
    occ = occupied_points(grid, cfg.occupied_thresh)
    dist_to_wall = HALF - np.maximum(np.abs(occ[:, 0]), np.abs(occ[:, 1]))
    assert occ.shape[0] > 700          # four 10 m walls at 5 cm: 800 cells
    assert np.all(np.abs(dist_to_wall) < 2 * cfg.resolution_m)


def test_single_ray_marks_crossed_cells_once_and_endpoint_as_hit():
    cfg = MapConfig(resolution_m=0.1, log_odds_hit=0.9, log_odds_miss=-0.3)
    # robot at a cell centre, one beam along +x of 1.0 m: cells 0..9 crossed, cell 10 hit
    scan = Scan(0.0, np.array([1.0]), 0.0, 0.01, 0.05, 30.0)
    b = OccupancyBuilder(cfg)
    b.add(scan, [0.05, 0.05, 0.0])
    g = b.grid(crop=False)
    row, c_hit = cell_of(g, 1.05, 0.05)
    line = g.log_odds[row]
    _, c0 = cell_of(g, 0.05, 0.05)
    np.testing.assert_allclose(line[c0:c_hit], -0.3)        # every crossed cell exactly once
    assert line[c_hit] == pytest.approx(0.9)
    assert np.count_nonzero(g.log_odds) == c_hit - c0 + 1    # nothing else touched


def test_diagonal_ray_visits_one_cell_per_column():
    cfg = MapConfig(resolution_m=0.1)
    scan = Scan(0.0, np.array([2.0]), np.deg2rad(30.0), 0.01, 0.05, 30.0)
    b = OccupancyBuilder(cfg)
    b.add(scan, [0.0, 0.0, 0.0])
    g = b.grid()
    rows, cols = np.nonzero(g.log_odds < 0)
    assert np.unique(cols).size == cols.size                 # x-major: one cell per column
    # every visited cell lies within half a cell (plus rounding) of the true ray
    xc = g.origin[0] + (cols + 0.5) * 0.1
    yc = g.origin[1] + (rows + 0.5) * 0.1
    d = np.abs(-np.sin(np.deg2rad(30)) * xc + np.cos(np.deg2rad(30)) * yc)
    assert d.max() < 0.1 * 0.75


def test_no_return_clears_to_max_range_without_hit():
    cfg = MapConfig(resolution_m=0.1, max_range_m=3.0)
    # range_max = 8: the 9.0 reading is a no-return, the 5.0 reading is beyond map.max_range_m
    scan = Scan(0.0, np.array([9.0, 5.0, np.inf]), -0.5, 0.5, 0.05, 8.0)
    b = OccupancyBuilder(cfg)
    b.add(scan, [0.05, 0.05, 0.0])
    g = b.grid()
    assert g.log_odds.max() <= 0.0                           # no hit anywhere
    row, col = cell_of(g, 2.95, 0.05)
    assert g.log_odds[row, col] < 0                          # cleared to 3 m ...
    assert g.origin[0] + g.log_odds.shape[1] * 0.1 < 3.0 + 0.25   # ... and not further


def test_invalid_beams_clear_or_ignore():
    scan = Scan(0.0, np.array([np.nan, 0.01]), 0.0, 1.0, 0.05, 8.0)
    clear = OccupancyBuilder(MapConfig(resolution_m=0.1, max_range_m=2.0))
    clear.add(scan, [0.0, 0.0, 0.0])
    g = clear.grid()
    rows, cols = np.nonzero(g.log_odds < 0)
    xc, yc = g.origin[0] + (cols + 0.5) * 0.1, g.origin[1] + (rows + 0.5) * 0.1
    ang, rad = np.arctan2(yc, xc), np.hypot(xc, yc)
    for a in (0.0, 1.0):                                     # both beams cleared to ~2 m
        near = np.abs(ang - a) < 0.1
        assert 1.9 < rad[near].max() < 2.1
    assert g.log_odds.max() == 0.0
    ignore = OccupancyBuilder(MapConfig(resolution_m=0.1, max_range_m=2.0, invalid_beams='ignore'))
    ignore.add(scan, [0.0, 0.0, 0.0])
    assert np.count_nonzero(ignore.grid().log_odds) == 0
    assert ignore.beams_used == 0


def test_sensor_pose_is_applied():
    cfg = MapConfig(resolution_m=0.05)
    # sensor mounted 0.5 m ahead of the robot, turned to look backwards
    sensor = (0.5, 0.0, np.pi)
    pose = (1.0, 0.0, np.pi / 2)
    grid = render_occupancy([room_scan(pose, sensor_pose=sensor)], [pose], cfg)
    cls = classify_cells(grid, cfg.occupied_thresh, cfg.free_thresh)
    assert cls[cell_of(grid, HALF, 0.0)] == OCCUPIED
    assert cls[cell_of(grid, -HALF, 0.0)] == OCCUPIED


def test_log_odds_clamped_and_streaming_matches_batches(monkeypatch):
    cfg = MapConfig(resolution_m=0.1, log_odds_clamp=3.0)
    poses = np.tile([0.2, -0.1, 0.3], (60, 1))
    scans = [room_scan(p, n=360) for p in poses]
    g = render_occupancy(scans, poses, cfg)
    assert g.log_odds.max() == pytest.approx(3.0)
    assert g.log_odds.min() == pytest.approx(-3.0)
    # tiny flush batches and tiles (many tiles per batch) give the same map when nothing
    # saturates
    cfg2 = MapConfig(resolution_m=0.1, log_odds_clamp=100.0)
    poses2 = np.array([[0.0, 0.0, 0.0], [3.0, 3.0, 1.0], [-4.0, 2.0, 2.0], [2.0, -4.0, -1.0]])
    scans2 = [room_scan(p, n=360) for p in poses2]
    ref = render_occupancy(scans2, poses2, cfg2)
    import stsoslam_offline.mapping.occupancy as occ
    monkeypatch.setattr(occ, '_FLUSH_BEAMS', 100)
    monkeypatch.setattr(occ, '_TILE_SHIFT', 3)
    monkeypatch.setattr(occ, '_TILE', 8)
    monkeypatch.setattr(occ, '_TILE_BITS', 6)
    b = occ.OccupancyBuilder(cfg2)
    b.add_many(scans2, poses2)
    small = b.grid()
    assert b.tiles > 50
    np.testing.assert_array_equal(small.origin, ref.origin)
    np.testing.assert_allclose(small.log_odds, ref.log_odds, atol=1e-5)
    np.testing.assert_array_equal(small.observed, ref.observed)


def test_every_k_renders_subset():
    cfg = MapConfig(resolution_m=0.1, render_every_k=3)
    poses = np.zeros((10, 3))
    b = OccupancyBuilder(cfg)
    b.add_many([room_scan(p, n=90) for p in poses], poses)
    assert b.scans_seen == 10 and b.scans_used == 4        # scans 0, 3, 6, 9


def test_empty_builder_and_bad_pose():
    g = OccupancyBuilder(MapConfig()).grid()
    assert g.log_odds.shape == (1, 1) and not g.observed.any()
    with pytest.raises(StsoslamError, match='not finite'):
        OccupancyBuilder(MapConfig()).add(room_scan((0, 0, 0)), [np.nan, 0, 0])


def test_scan_points_world_transforms_and_decimates(rng):
    poses = np.array([[1.0, 2.0, np.pi / 2]])
    scan = Scan(0.0, np.array([1.0, 50.0]), 0.0, 0.1, 0.05, 30.0)   # second beam invalid
    pts = scan_points_world([scan], poses)
    np.testing.assert_allclose(pts, [[1.0, 3.0]], atol=1e-12)
    many = scan_points_world([room_scan((0, 0, 0))] * 3, np.zeros((3, 3)), max_points=100, rng=rng)
    assert many.shape == (100, 2)
    assert np.all(np.abs(np.maximum(np.abs(many[:, 0]), np.abs(many[:, 1])) - HALF) < 1e-9)


def test_noreturn_beams_can_be_ignored():
    scan = Scan(0.0, np.array([9.0, 1.0]), 0.0, 1.0, 0.05, 8.0)     # a no-return and a hit
    b = OccupancyBuilder(MapConfig(resolution_m=0.1, noreturn_beams='ignore'))
    b.add(scan, [0.0, 0.0, 0.0])
    g = b.grid()
    assert b.beams_used == 1
    rows, cols = np.nonzero(g.log_odds < 0)
    xc, yc = g.origin[0] + (cols + 0.5) * 0.1, g.origin[1] + (rows + 0.5) * 0.1
    assert np.hypot(xc, yc).max() < 1.1        # only the 1 m hit beam's ray, no 8 m clearing


def test_wild_pose_is_a_clear_error_not_a_memory_blowup():
    b = OccupancyBuilder(MapConfig(resolution_m=0.05))
    b.add(room_scan((0.0, 0.0, 0.0), n=90), [0.0, 0.0, 0.0])
    b.grid()
    b.add(room_scan((0.0, 0.0, 0.0), n=90), [2.0e5, 0.0, 0.0])        # 200 km away
    with pytest.raises(StsoslamError, match=r'map would span .* robot pose is probably far off'):
        b.grid()


def test_wild_pose_in_first_batch_is_a_clear_error():
    b = OccupancyBuilder(MapConfig(resolution_m=0.05))
    b.add(room_scan((0.0, 0.0, 0.0), n=90), [0.0, 0.0, 0.0])
    b.add(room_scan((0.0, 0.0, 0.0), n=90), [0.0, -3.0e5, 0.0])
    with pytest.raises(StsoslamError, match=r'map would span'):
        b.grid()


def test_tiles_follow_the_observed_area_not_the_paths_box():
    """Two rooms 400 m apart: only the tiles their rays touch are allocated (a dense grid
    over both would be 8000 x 200+ cells); each room's cells equal its grid alone."""
    cfg = MapConfig(resolution_m=0.05)
    far = np.array([400.0, 0.0, 0.0])
    b = OccupancyBuilder(cfg)
    b.add(room_scan((0.0, 0.0, 0.0), n=360), [0.0, 0.0, 0.0])
    b.add(room_scan((0.0, 0.0, 0.0), n=360), far)
    room_cells = (2 * HALF / 0.05 + 2) ** 2
    one_room_tiles = int(np.ceil(room_cells ** 0.5 / 128) + 1) ** 2
    assert b.tiles <= 2 * one_room_tiles
    g = b.grid()
    alone = render_occupancy([room_scan((0.0, 0.0, 0.0), n=360)], np.zeros((1, 3)), cfg)
    r, c = cell_of(g, alone.origin[0] + 0.025, alone.origin[1] + 0.025)
    h, w = alone.log_odds.shape
    np.testing.assert_array_equal(g.log_odds[r:r + h, c:c + w], alone.log_odds)
    np.testing.assert_array_equal(g.observed[r:r + h, c:c + w], alone.observed)
