"""``map.cloud_counts``: the returns behind each cloud.ply point; off, every product is as before."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.config import MapConfig
from stsoslam_offline.evaluation.floorplan import load_cloud_ply
from stsoslam_offline.mapping import exports
from stsoslam_offline.mapping.cloud import PointCloudAccumulator
from stsoslam_offline.mapping.render_pass import RenderPass
from stsoslam_offline.types import Scan

from .conftest import make_result


def _scans(rng, n=40):
    ang = np.linspace(-2.0, 2.0, 181)
    out = []
    for k in range(n):
        r = 3.0 + 0.5 * np.cos(3 * ang) + rng.normal(0.0, 0.02, ang.size)
        r[::17] = np.inf                                     # some no-returns
        out.append(Scan(float(k), r, float(ang[0]), float(ang[1] - ang[0]), 0.05, 20.0))
    return out, np.column_stack((np.linspace(0, 2, n), np.zeros(n), np.linspace(0, 0.5, n)))


def test_counts_add_up_to_the_returns_and_follow_the_points(rng):
    scans, poses = _scans(rng)
    acc = PointCloudAccumulator(max_points=1_000_000, voxel_m=0.02)
    small = PointCloudAccumulator(max_points=500, voxel_m=0.02)       # coarsened to fit
    for s, p in zip(scans, poses):
        acc.add(s, p)
        small.add(s, p)
    for a in (acc, small):
        pts, cnt = a.points(), a.counts()
        assert cnt.shape == (pts.shape[0],) and np.all(cnt >= 1)
        assert cnt.sum() == a.total == sum(int(np.isfinite(s.ranges).sum()) for s in scans)
    assert small.voxel_m > acc.voxel_m


def test_render_pass_gives_counts_only_with_the_option(rng):
    scans, poses = _scans(rng, 10)
    outs = {}
    for on in (False, True):
        rp = RenderPass(MapConfig(cloud_counts=on))
        for s, p in zip(scans, poses):
            rp.add(s, p)
        outs[on] = rp.finish()
    (g0, p0), (g1, p1) = outs[False], outs[True]
    assert p0.shape[1] == 2 and p1.shape == (p0.shape[0], 3)
    assert np.array_equal(p1[:, :2], p0) and np.array_equal(g0.log_odds, g1.log_odds)


def test_map_products_unchanged_unless_the_option_is_on(tmp_path, rng):
    """map.pgm / map.yaml (map_server) and the rest byte for byte the same either way; cloud.ply
    the same as before without the option, with a ``count`` property (read back) with it."""
    scans, poses = _scans(rng, 15)
    res = make_result()
    files = {}
    for on in (False, True):
        cfg = MapConfig(cloud_counts=on, exports=('pgm', 'geojson', 'csv', 'ply'))
        rp = RenderPass(cfg)
        for s, p in zip(scans, poses):
            rp.add(s, p)
        grid, pts = rp.finish()
        out = tmp_path / str(on)
        out.mkdir()
        exports.write_map_products(out, res, grid, cfg, scan_points=pts)
        files[on] = {p.name: p.read_bytes() for p in out.iterdir()}
        if on:
            xy, cnt = load_cloud_ply(out / 'cloud.ply')
            np.testing.assert_array_equal(xy, pts[:, :2])
            np.testing.assert_array_equal(cnt, pts[:, 2])
            assert b'property uint count\n' in files[on]['cloud.ply'][:400]
        else:
            # the file the writer always wrote: x, y, z doubles, nothing else
            old = tmp_path / 'old.ply'
            exports.write_cloud_ply(old, pts, MapConfig(cloud_counts=False))
            assert files[on]['cloud.ply'] == old.read_bytes()
            assert b'count' not in files[on]['cloud.ply'][:400]
    assert sorted(files[False]) == sorted(files[True])
    for name in files[False]:
        if name != 'cloud.ply':
            assert files[False][name] == files[True][name], name
