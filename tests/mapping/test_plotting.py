"""map.png: the grid drawn at most at the axes' resolution, thin walls kept."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.config import MapConfig
from stsoslam_offline.mapping.occupancy import FREE, OCCUPIED, UNKNOWN
from stsoslam_offline.plotting import plot_map, reduce_classes
from stsoslam_offline.types import OccupancyGrid

from .conftest import make_result


def test_reduce_classes_keeps_one_cell_walls_and_priorities():
    cls = np.full((100, 90), FREE, np.int8)
    cls[:, 37] = OCCUPIED                     # a wall one cell thick
    cls[:10, :] = UNKNOWN
    out = reduce_classes(cls, 33, 30)
    assert out.shape == (33, 30)
    assert (out == OCCUPIED).any(axis=0).sum() == 1           # the wall survives, as one column
    assert (out[4:, 37 * 30 // 90] == OCCUPIED).all()           # rows below the unknown band
    assert (out[:3] != UNKNOWN).sum() <= 30                  # unknown rows stay unknown...
    assert (out[4:] != UNKNOWN).all()                        # ...and known ones known
    np.testing.assert_array_equal(reduce_classes(cls, 100, 90), cls)   # no reduction: same
    # a pixel is UNKNOWN only when all its cells are
    rng = np.random.default_rng(0)
    r = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], np.int8), size=(64, 64), p=[0.9, 0.08, 0.02])
    red = reduce_classes(r, 16, 16)
    blocks = r.reshape(16, 4, 16, 4)
    np.testing.assert_array_equal(red == OCCUPIED, (blocks == OCCUPIED).any(axis=(1, 3)))
    np.testing.assert_array_equal(red == UNKNOWN, (blocks == UNKNOWN).all(axis=(1, 3)))


def test_large_grid_is_reduced_and_the_wall_is_drawn(tmp_path):
    import matplotlib.image as mpimg
    h, w = 400, 4000                          # 200 m x 20 m corridor at 5 cm: more cells than pixels
    lo = np.full((h, w), -3.0)
    lo[200, :] = 4.0                          # a one-cell wall along the corridor
    grid = OccupancyGrid(lo, 0.05, np.array([-100.0, -10.0, 0.0]), np.ones((h, w), bool))
    res = make_result()
    stats: dict = {}
    out = plot_map(tmp_path / 'map.png', grid, res, MapConfig(), stats_out=stats)
    assert stats['png_cells_per_pixel'] > 2.0
    img = mpimg.imread(out)[..., :3]
    black = (img.max(axis=2) < 0.1)
    # the wall is a long horizontal run of black pixels (walls of one cell kept by the reduction)
    assert black.sum(axis=1).max() > 0.8 * 0.9 * 10 * 150 * 0.8


def test_small_grid_is_not_reduced(tmp_path):
    lo = np.zeros((50, 60))
    lo[10:20, 10:20] = 3.0
    grid = OccupancyGrid(lo, 0.05, np.zeros(3), np.ones((50, 60), bool))
    stats: dict = {}
    plot_map(tmp_path / 'map.png', grid, make_result(), MapConfig(), stats_out=stats)
    assert stats['png_cells_per_pixel'] == 1.0


def test_envelope_indices_keep_each_columns_extremes():
    from stsoslam_offline.plotting import envelope_indices
    rng = np.random.default_rng(5)
    t = np.sort(rng.uniform(0, 100, 20_000))
    y = rng.normal(size=t.size)
    y[777] = 50.0                                      # a spike must survive
    y[5000:5003] = np.nan                              # a gap must stay a gap
    k = envelope_indices(t, y, 500)
    assert k.size < 2_600 and np.all(np.diff(k) > 0)
    assert {0, t.size - 1, 777, 5000} <= set(k.tolist())
    bins = np.minimum(((t - t[0]) / (t[-1] - t[0]) * 500).astype(int), 499)
    for b in (0, 123, 499):
        sel = np.flatnonzero(bins == b)
        kk = np.intersect1d(k, sel)
        assert np.nanmax(y[kk]) == np.nanmax(y[sel]) and np.nanmin(y[kk]) == np.nanmin(y[sel])
    short = envelope_indices(t[:100], y[:100], 500)
    np.testing.assert_array_equal(short, np.arange(100))


def test_thin_polyline_keeps_ends_and_stays_within_a_cell():
    from stsoslam_offline.plotting import thin_polyline
    s = np.linspace(0, 20, 50_001)
    xy = np.column_stack((s, np.sin(s)))
    th = thin_polyline(xy, 0.01)
    assert th.shape[0] < xy.shape[0] // 5
    np.testing.assert_array_equal(th[0], xy[0])
    np.testing.assert_array_equal(th[-1], xy[-1])
    # every dropped vertex shares a 0.01 m cell with a kept one before it
    q = np.floor(xy / 0.01)
    kept = {tuple(v) for v in np.floor(th / 0.01)}
    assert all(tuple(v) in kept for v in q[::997])
