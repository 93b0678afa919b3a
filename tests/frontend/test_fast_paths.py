"""The fast paths give the reference implementations' results bit for bit.

``icp_point_to_line`` on a ``GridMap`` (one table gather per iteration) against the 5878d36 loop
through ``GridMap.query``; the split of ``lines.py`` against its 5878d36 version; and
``frontend_stream`` (batched extraction, read-ahead ICP) against the scan-by-scan front end of
``run_slam``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import frontend_reference as ref
from frontend_scenes import raycast, room
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend import lines
from stsoslam_offline.frontend.extract import FrontendItem, extract_observations, frontend_stream
from stsoslam_offline.frontend.scanmatch import (GridMap, IcpOdometry, icp_point_to_line,
                                                 scan_normals, scan_points)
from stsoslam_offline.geometry import between, compose, transform_points

WALLS = np.concatenate((room(10.0, 7.0), [[[4.0, 3.0], [5.0, 3.0]], [[5.0, 3.0], [5.0, 4.0]],
                                          [[5.0, 4.0], [4.0, 4.0]], [[4.0, 4.0], [4.0, 3.0]]],
                        [[[6.5, 1.0], [6.5, 2.5]], [[6.52, 2.5], [6.52, 1.0]]]))   # a thin wall


def _same_result(a, b) -> None:
    assert np.array_equal(a.pose, b.pose)
    assert (a.inliers, a.iterations, a.converged, a.weak_directions) == \
        (b.inliers, b.iterations, b.converged, b.weak_directions)
    assert a.rmse_m == b.rmse_m or (math.isnan(a.rmse_m) and math.isnan(b.rmse_m))
    if a.information is None:
        assert b.information is None
    else:
        assert np.array_equal(a.information, b.information)


@pytest.mark.parametrize('oriented', [False, True])
def test_icp_grid_fast_path_equals_reference(rng, oriented):
    n_cases = 0
    for trial in range(12):
        ref_pose = np.array([rng.uniform(1.5, 8.5), rng.uniform(1.0, 6.0), rng.uniform(-np.pi, np.pi)])
        sensor = (0.1, 0.02, 0.0) if trial % 2 else (0.0, 0.0, 0.0)
        m = GridMap(8, 0.1 + 0.05 * (trial % 3), oriented=oriented)
        for k in range(1 + trial % 3):                 # 1-3 keyframes
            p = compose(ref_pose, [0.3 * k, 0.1 * k, 0.05 * k])
            sc = raycast(WALLS, p, n_beams=181, sigma_r=0.01, rng=rng, sensor_pose=sensor)
            pts = scan_points(sc, 30.0)
            nrm, good = scan_normals(pts, viewpoint=sensor[:2])
            c, s = math.cos(p[2]), math.sin(p[2])
            m.add(transform_points(p, pts[good]), nrm[good] @ np.array([[c, s], [-s, c]]))
        true = compose(ref_pose, [rng.normal(0, 0.3), rng.normal(0, 0.2), rng.normal(0, 0.1)])
        scan = raycast(WALLS, true, n_beams=181 + 180 * (trial % 2), sigma_r=0.01, rng=rng,
                       sensor_pose=sensor)
        src = scan_points(scan, 30.0 if trial % 4 else 4.0)       # some with few points
        guess = compose(true, [rng.normal(0, 0.1), rng.normal(0, 0.1), rng.normal(0, 0.05)])
        for kw in ({}, {'max_iterations': 2}, {'min_information': None, 'prior': true},
                   {'max_correspondence_m': 0.2, 'min_correspondence_m': 0.05},
                   {'sensor_xy': np.array(sensor[:2])}):
            _same_result(icp_point_to_line(src, m, guess, **kw), ref.icp_point_to_line(src, m, guess, **kw))
            n_cases += 1
    assert n_cases == 60


def test_icp_odometry_equals_reference_loop(rng, monkeypatch):
    """A whole IcpOdometry run: the same refined poses with the reference ICP swapped in."""
    n = 60
    s = np.linspace(0, 1, n)
    truth = np.column_stack((2.0 + 5.0 * s, 1.5 + 0.5 * np.sin(3 * s), 0.3 * np.cos(5 * s)))
    scans = [raycast(WALLS, truth[k], n_beams=181, sigma_r=0.01, rng=rng, stamp=0.2 * k) for k in range(n)]
    odo = truth + rng.normal(0, [0.02, 0.02, 0.01], truth.shape)
    cfg = FrontendConfig(icp_keyframe_distance_m=0.3)
    fast = IcpOdometry(cfg)
    out_fast = np.array([fast.update(sc, p) for sc, p in zip(scans, odo)])
    import stsoslam_offline.frontend.scanmatch as sm
    monkeypatch.setattr(sm, 'icp_point_to_line', ref.icp_point_to_line)
    slow = IcpOdometry(cfg)
    out_slow = np.array([slow.update(sc, p) for sc, p in zip(scans, odo)])
    assert np.array_equal(out_fast, out_slow)
    assert fast.stats.as_dict() == slow.stats.as_dict()
    assert fast.stats.keyframes >= 3 and fast.stats.matched >= n - 3


def test_split_equals_reference(rng):
    for trial in range(40):
        K = int(rng.integers(10, 400))
        t = np.cumsum(rng.uniform(0.01, 0.05, K))
        # piecewise-linear polylines with noise, a few duplicated points (degenerate chords)
        x = np.cos(3 * t) * t + rng.normal(0, 0.01, K)
        y = np.sign(np.sin(5 * t)) * t + rng.normal(0, 0.01, K)
        if trial % 3 == 0:
            x[5:9] = x[5]
            y[5:9] = y[5]
        cuts = np.unique(rng.integers(1, K, int(rng.integers(0, 6))))
        starts = np.concatenate(([0], cuts))
        ends = np.concatenate((cuts, [K]))
        ok = (ends - starts) >= 2
        starts, ends = starts[ok], ends[ok]
        if starts.size == 0:
            continue
        for thr, min_pts in ((0.05, 8), (0.02, 3), (0.2, 2)):
            a = lines._split(x, y, starts, ends, thr, min_pts)
            b = ref.split_reference(x, y, starts, ends, thr, min_pts)
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def _trajectory(rng, n=80):
    s = np.linspace(0, 1, n)
    truth = np.column_stack((2.0 + 5.0 * s, 1.5 + 2.0 * s ** 2, 2.0 * np.sin(4 * s)))
    stamps = 0.1 * np.arange(n)
    stamps[10:14] = stamps[10] + 0.005 * np.arange(4)          # a burst of late stamps
    scans = [raycast(WALLS, truth[k], n_beams=181, sigma_r=0.01, rng=rng, stamp=float(stamps[k]))
             for k in range(n)]
    odo = truth + rng.normal(0, [0.02, 0.02, 0.01], truth.shape)
    odo[30:35] = odo[30]                                        # standing still
    return scans, odo


def _scan_by_scan(scans, odo, cfg, icp):
    """run_slam's front end, one scan at a time (pipeline.py as of 0a128e3)."""
    out, last, poor = [], None, 0
    for scan, raw in zip(scans, odo):
        raw = np.asarray(raw, float)
        pose = raw if icp is None else np.asarray(icp.update(scan, raw), float)
        poor += 0 if icp is None else icp.last_poor
        if last is None:
            upd, u = True, None
        else:
            d = between(last, pose)
            upd = math.hypot(d[0], d[1]) >= cfg.min_update_distance_m or \
                abs(d[2]) >= math.radians(cfg.min_update_angle_deg)
            u = d if upd else None
        if upd:
            last = pose
        out.append((raw, pose, upd, u, extract_observations(scan, cfg) if upd else None,
                    poor if upd else 0))
        if upd:
            poor = 0
    return out


@pytest.mark.parametrize('odometry,batch,max_buffer', [('raw', 64, 512), ('icp', 3, 512),
                                                       ('icp', 1, 1), ('raw', 50, 7)])
def test_frontend_stream_equals_scan_by_scan(rng, odometry, batch, max_buffer):
    scans, odo = _trajectory(rng)
    cfg = dataclasses.replace(FrontendConfig(), odometry=odometry)
    want = _scan_by_scan(scans, odo, cfg, IcpOdometry(cfg) if odometry == 'icp' else None)
    tm = {}
    got = list(frontend_stream(zip(scans, odo), cfg, IcpOdometry(cfg) if odometry == 'icp' else None,
                               batch=batch, max_buffer=max_buffer, timings=tm))
    assert len(got) == len(want) == len(scans)
    assert sum(w[2] for w in want) >= 10                        # the test sees many updates
    for g, w, sc in zip(got, want, scans):
        assert isinstance(g, FrontendItem) and g.scan is sc
        assert np.array_equal(g.raw_pose, w[0]) and np.array_equal(g.pose, w[1])
        assert g.update == w[2] and g.poor_matches == w[5]
        assert (g.control is None) == (w[3] is None)
        if w[3] is not None:
            assert np.array_equal(g.control, w[3])
        assert (g.observations is None) == (w[4] is None)
        if w[4] is not None:
            o, e = g.observations, w[4]
            assert o.stamp == e.stamp
            for f in ('z', 'R', 'kind', 'ids'):
                assert np.array_equal(getattr(o, f), getattr(e, f))
            assert np.array_equal(o.endpoints, e.endpoints, equal_nan=True)
    assert tm['extraction_cpu_s'] > 0
    assert (tm['scan_matching_s'] > 0) == (odometry == 'icp')


def test_frontend_stream_update_decision_at_the_thresholds(rng):
    """Raw-odometry steps of exactly the update distance / angle and a few ulps either side: the
    decision (taken on Python floats unless near a threshold) and the controls are the
    scan-by-scan front end's, bit for bit."""
    cfg = FrontendConfig()
    min_d, min_a = cfg.min_update_distance_m, math.radians(cfg.min_update_angle_deg)
    scans, _ = _trajectory(rng, n=60)
    odo = [np.array([2.0, 1.5, 0.3])]
    for k in range(1, 60):
        eps = (k % 5 - 2) * 1e-15
        if k % 3 == 0:          # turn on the spot by the angle threshold (+- a few ulps)
            step = [0.0, 0.0, min_a * (1 + eps) * (1 if k % 2 else -1)]
        elif k % 3 == 1:        # drive the distance threshold at some heading
            h = rng.uniform(-np.pi, np.pi)
            step = [min_d * (1 + eps) * math.cos(h), min_d * (1 + eps) * math.sin(h), 0.0]
        else:                   # small steps that add up
            step = [0.3 * min_d, 0.0, 0.0]
        odo.append(compose(odo[-1], step))
    odo = np.array(odo)
    want = _scan_by_scan(scans, odo, cfg, None)
    got = list(frontend_stream(zip(scans, odo), cfg, None))
    assert 10 <= sum(w[2] for w in want) < 59
    for g, w in zip(got, want):
        assert g.update == w[2]
        assert (g.control is None) == (w[3] is None)
        if w[3] is not None:
            assert g.control.tobytes() == w[3].tobytes()


def test_frontend_stream_rejects_bad_sizes():
    with pytest.raises(ValueError):
        list(frontend_stream([], FrontendConfig(), batch=0))
    assert list(frontend_stream([], FrontendConfig())) == []


@pytest.mark.parametrize('oriented', [False, True])
def test_grid_map_build_equals_reference(rng, oriented):
    fast, slow = GridMap(3, 0.1, oriented), ref.GridMapReference(3, 0.1, oriented)
    for k in range(6):
        pose = np.array([rng.uniform(1.5, 8.5), rng.uniform(1.0, 6.0), rng.uniform(-np.pi, np.pi)])
        pts = scan_points(raycast(WALLS, pose, n_beams=181, sigma_r=0.01, rng=rng), 30.0)
        nrm, good = scan_normals(pts, viewpoint=(0.0, 0.0))
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pw, nw = transform_points(pose, pts[good]), nrm[good] @ np.array([[c, s], [-s, c]])
        if k == 4:
            # a far-away keyframe: a large, sparse grid (the np.unique branch)
            pw = np.concatenate((pw, pw[:20] + 60.0))
            nw = np.concatenate((nw, nw[:20]))
        fast.add(pw, nw)
        slow.add(pw, nw)
        assert fast._shape == slow._shape
        assert np.array_equal(fast._grid, slow._grid)
        assert np.array_equal(fast.points, slow.points) and np.array_equal(fast.normals, slow.normals)
        assert np.array_equal(fast._origin, slow._origin)
        q = pw[::7] + rng.normal(0, 0.1, pw[::7].shape)
        for a, b in zip(fast.query(q, 0.3), slow.query(q, 0.3)):
            assert np.array_equal(a, b)


def test_max_residual_equals_moments_residuals(rng):
    # the merge test's lean residual against the full fit's (5878d36 computed it from _moments)
    for trial in range(30):
        K = int(rng.integers(20, 300))
        t = np.cumsum(rng.uniform(0.01, 0.05, K))
        ang = rng.uniform(-np.pi, np.pi)
        x = 3.0 * np.cos(ang) + t * np.cos(ang + 1.3) + rng.normal(0, 0.02, K) * (trial % 3)
        y = 3.0 * np.sin(ang) + t * np.sin(ang + 1.3) + rng.normal(0, 0.02, K)
        cuts = np.unique(rng.integers(2, K - 2, int(rng.integers(1, 8))))
        starts = np.concatenate(([0], cuts))
        ends = np.concatenate((cuts, [K]))
        ok = (ends - starts) >= 2
        starts, ends = starts[ok], ends[ok]
        *_, offsets, _n, _mx, _my, _dx, _dy, _a, _ca, _sa, _rho, e = lines._moments(x, y, starts, ends)
        want = np.maximum.reduceat(np.abs(e), offsets)
        assert np.array_equal(lines._max_residual(x, y, starts, ends), want)
