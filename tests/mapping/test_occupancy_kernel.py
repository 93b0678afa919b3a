"""The occupancy grid's compiled ray-sample count (``_count_ray_samples``) against its numpy
reference (``_count_ray_samples_numpy``): the same counts per batch and the same grid bit for
bit, on synthetic scans (invalid beams, 45-degree rays, negative coordinates, several batches)
and on real Intel scans."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import MapConfig
from stsoslam_offline.mapping import occupancy as occ
from stsoslam_offline.mapping.occupancy import OccupancyBuilder
from stsoslam_offline.types import Scan

from .test_occupancy import room_scan


def _grid(scans, poses, cfg, kernel, monkeypatch, flush=None):
    monkeypatch.setattr(occ, '_RAY_KERNEL', kernel)
    if flush is not None:
        monkeypatch.setattr(occ, '_FLUSH_BEAMS', flush)
    b = OccupancyBuilder(cfg)
    for s, p in zip(scans, poses):
        b.add(s, p)
    return b.grid()


def _same_grid(a, b):
    assert a.log_odds.shape == b.log_odds.shape
    assert a.log_odds.tobytes() == b.log_odds.tobytes()
    assert a.observed.tobytes() == b.observed.tobytes()
    assert a.origin.tobytes() == b.origin.tobytes()


def _noisy_scans(rng, n_scans, centre=(0.0, 0.0)):
    scans, poses = [], []
    for _ in range(n_scans):
        pose = np.array([centre[0] + rng.uniform(-3, 3), centre[1] + rng.uniform(-3, 3),
                         rng.uniform(-np.pi, np.pi)])
        s = room_scan(pose - (*centre, 0.0), n=int(rng.integers(90, 400)),
                      sensor_pose=(0.1, -0.05, 0.02))
        r = s.ranges + rng.normal(0, 0.02, s.ranges.shape)
        bad = rng.random(r.shape[0])
        r[bad < 0.03] = np.inf            # no return
        r[(bad >= 0.03) & (bad < 0.05)] = np.nan
        r[(bad >= 0.05) & (bad < 0.07)] = 0.01      # below range_min
        r[(bad >= 0.07) & (bad < 0.09)] = 40.0      # beyond range_max
        scans.append(Scan(0.0, r, s.angle_min, s.angle_increment, s.range_min, s.range_max,
                          s.sensor_pose))
        poses.append(pose)
    return scans, poses


def test_counts_equal_numpy_per_batch(rng, monkeypatch):
    # every batch: the kernel's counts equal the reference's, element for element
    calls = []
    ref, ker = occ._count_ray_samples_numpy, occ._count_ray_samples

    def both(sx0, sy0, dx32, dy32, n_samp, di, dj, ntx, rank, tile_shift, n_miss):
        assert n_miss.dtype == np.uint16 and not n_miss.any()    # < 65,536 beams a batch
        ker(sx0, sy0, dx32, dy32, n_samp, di, dj, ntx, rank, tile_shift, n_miss)
        b = ref(sx0, sy0, dx32, dy32, n_samp, di, dj, ntx, rank, n_miss.shape[0])
        assert np.array_equal(n_miss, b)
        wide = np.zeros(n_miss.shape[0], np.int32)              # the type for larger batches
        ker(sx0, sy0, dx32, dy32, n_samp, di, dj, ntx, rank, tile_shift, wide)
        assert np.array_equal(wide, b)
        calls.append(int(b.sum()))

    monkeypatch.setattr(occ, '_count_ray_samples', both)
    scans, poses = _noisy_scans(rng, 40)
    _grid(scans, poses, MapConfig(resolution_m=0.05), 'numba', monkeypatch, flush=2000)
    assert len(calls) >= 4 and min(calls) > 0


@pytest.mark.parametrize('invalid,noreturn,clamp', [('clear', 'clear', None),
                                                    ('ignore', 'ignore', None),
                                                    ('clear', 'clear', 1.3)])
def test_grid_identical_with_either_kernel(rng, monkeypatch, invalid, noreturn, clamp):
    extra = {} if clamp is None else {'log_odds_clamp': clamp}     # clamped cells too
    cfg = MapConfig(resolution_m=0.05, invalid_beams=invalid, noreturn_beams=noreturn, **extra)
    # far into negative coordinates: tiles on both sides of the world origin
    scans, poses = _noisy_scans(rng, 30, centre=(-317.3, -52.9))
    a = _grid(scans, poses, cfg, 'numpy', monkeypatch, flush=3000)
    b = _grid(scans, poses, cfg, 'numba', monkeypatch, flush=3000)
    _same_grid(a, b)
    assert (a.log_odds > 0).sum() > 100 and (a.log_odds < 0).sum() > 1000
    if clamp is not None:
        assert (np.abs(a.log_odds) == np.float32(clamp)).sum() > 100


def test_degenerate_rays_identical(monkeypatch):
    cfg = MapConfig(resolution_m=0.05)
    # exactly 45-degree rays (the major axis is a tie), axis-aligned rays, a hit inside the
    # origin's own cell (no miss sample), and a single-beam scan
    a45 = np.pi / 4
    scans = [Scan(0.0, np.array([2.0, 3.0, 1.5, 0.04, 0.051, np.inf]), -a45, a45 * 2 / 5 * 2,
                  0.01, 10.0, np.zeros(3)),
             Scan(0.0, np.array([1.0, 2.0, 3.0, 4.0]), 0.0, np.pi / 2, 0.01, 10.0, np.zeros(3)),
             Scan(0.0, np.array([0.02]), a45, 0.0, 0.01, 10.0, np.zeros(3))]
    poses = [np.array([0.025, 0.025, 0.0]), np.array([-1.0, 2.0, a45]), np.array([0.0, 0.0, 0.0])]
    a = _grid(scans, poses, cfg, 'numpy', monkeypatch)
    b = _grid(scans, poses, cfg, 'numba', monkeypatch)
    _same_grid(a, b)


def test_sample_outside_the_tiles_is_an_error():
    # a slot-less tile (rank -1) must not wrap around into another tile's counts
    one = np.zeros(1, np.float32)
    with pytest.raises(ValueError, match='outside the batch tiles'):
        occ._count_ray_samples(one, one, one + 1, one, np.array([3], np.int64), 0, 0, 1,
                               np.full(1, -1, np.int32), occ._TILE_SHIFT,
                               np.zeros(occ._TILE * occ._TILE, np.uint16))


@pytest.mark.realdata
def test_intel_grid_identical_with_either_kernel(shared_data, monkeypatch):
    from conftest import intel_head
    scans, _stamps, odo, ok = intel_head(shared_data, 1500)
    scans = [s for s, g in zip(scans, ok) if g]
    odo = odo[ok]
    cfg = MapConfig()
    a = _grid(scans, odo, cfg, 'numpy', monkeypatch)
    b = _grid(scans, odo, cfg, 'numba', monkeypatch)
    _same_grid(a, b)
    assert a.log_odds.size > 10_000
