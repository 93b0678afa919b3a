"""Ray-cast floor-plan worlds: geometry, determinism, sensor models, outputs."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from stsoslam_offline.errors import StsoslamError
from stsoslam_offline.evaluation.floorplan import check_floorplan, floorplan_from_dict, parse_floorplan
from stsoslam_offline.evaluation.registration import point_segment_closest
from stsoslam_offline.geometry import between, transform_points
from stsoslam_offline.simulation.floorplan_world import (
    raycast, simulate, simulate_world, span_from_probe, polylines_to_segments)
from stsoslam_offline.simulation.worlds import WORLDS, make_world
from stsoslam_offline.types import OdometryPose, Scan

SQUARE = polylines_to_segments([np.array([[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]], float)])


def test_raycast_in_a_square_room():
    ang = np.deg2rad([0, 90, 180, 270, 45, -45])
    r = raycast(np.array([5.0, 5.0]), ang, SQUARE, 40.0)
    assert np.allclose(r, [5, 5, 5, 5, 5 * math.sqrt(2), 5 * math.sqrt(2)])
    r = raycast(np.array([2.0, 3.0]), np.deg2rad([0, 90, 180, 270, 30]), SQUARE, 40.0)
    assert np.allclose(r, [8, 7, 2, 3, 8 / math.cos(math.radians(30))])
    # beyond max range: no return
    r = raycast(np.array([2.0, 3.0]), np.array([0.0, math.pi]), SQUARE, 5.0)
    assert r[0] == np.inf and r[1] == pytest.approx(2.0)


def test_raycast_nearest_of_several_walls():
    walls = np.vstack([SQUARE, [[[4, 0], [4, 10]]]])      # a partition at x = 4
    r = raycast(np.array([1.0, 5.0]), np.array([0.0]), walls, 40.0)
    assert r[0] == pytest.approx(3.0)


def test_span_from_probe_ends_on_walls():
    sp = span_from_probe('X', SQUARE, (3.0, 4.0), 90.0)
    assert sp.a.tolist() == [3.0, 0.0] and sp.b.tolist() == [3.0, 10.0]
    assert sp.surveyed_mm == 10000.0
    with pytest.raises(StsoslamError, match='does not hit walls'):
        span_from_probe('Y', SQUARE, (20.0, 4.0), 0.0)


@pytest.mark.parametrize('name', sorted(WORLDS))
def test_world_plans_are_valid_and_spans_lie_on_walls(name):
    w = make_world(name)
    plan = floorplan_from_dict(json.loads(json.dumps(w.floorplan_geojson())), f'{name}.geojson')
    assert 6 <= len(plan.spans) <= 10
    assert len({s.name for s in plan.spans}) == len(plan.spans)
    ends = np.vstack([np.stack([s.a, s.b]) for s in plan.spans])
    d, _, _ = point_segment_closest(ends, plan.walls)
    assert d.max() < 2e-4                                  # 4-decimal rounding of the file
    assert np.allclose(plan.start, w.start_pose, atol=1e-4)
    d0, _, _ = point_segment_closest(w.path, plan.walls)
    assert d0.min() > 0.5                                  # the drive loop keeps off the walls


def test_same_seed_same_log_and_different_seed_differs():
    w = make_world('corridor')
    a, b, c = simulate(w, 7, 12.0), simulate(w, 7, 12.0), simulate(w, 8, 12.0)
    assert len(a.records) == len(b.records)
    for ra, rb in zip(a.records, b.records):
        assert type(ra) is type(rb) and ra.stamp == rb.stamp
        if isinstance(ra, Scan):
            assert np.array_equal(ra.ranges, rb.ranges)
        else:
            assert np.array_equal(ra.pose, rb.pose)
    assert np.array_equal(a.truth.poses, b.truth.poses)
    sa = np.vstack([r.ranges for r in a.scans])
    sc = np.vstack([r.ranges for r in c.scans])
    assert not np.array_equal(sa, sc)


def test_stream_is_time_ordered_with_the_configured_rates():
    w = make_world('corridor')
    log = simulate(w, 1, 20.0)
    stamps = np.array([r.stamp for r in log.records])
    assert np.all(np.diff(stamps) >= 0)
    scans, odo = log.scans, log.odometry
    assert np.median(np.diff([s.stamp for s in scans])) == pytest.approx(1 / w.laser.rate_hz, rel=1e-6)
    assert np.median(np.diff([o.stamp for o in odo])) == pytest.approx(1 / w.odometry.rate_hz, rel=1e-6)
    assert len(log.truth) == len(scans) and np.array_equal(log.truth.stamps, [s.stamp for s in scans])
    s = scans[0]
    assert s.ranges.shape == (181,) and s.angle_min == pytest.approx(-math.pi / 2)
    assert s.angle_max == pytest.approx(math.pi / 2)
    assert s.source.path == '<sim>' and odo[0].source.path == '<sim>'
    speed = np.hypot(*np.diff(log.truth.poses[:, :2], axis=0).T) * w.laser.rate_hz
    assert 0.3 < np.median(speed) <= w.speed_mps + 1e-9


def test_noise_free_scans_land_on_the_walls():
    w = make_world('office')
    quiet = dataclasses.replace(w, laser=dataclasses.replace(w.laser, sigma_range_m=0.0, dropout_prob=0.0))
    log = simulate(quiet, 3, 30.0)
    pts = np.vstack([transform_points(p, s.points('robot')) for s, p in zip(log.scans, log.truth.poses)])
    d, _, _ = point_segment_closest(pts, w.walls)
    assert d.max() < 0.0011                               # 1 mm range quantisation


def test_laser_noise_dropouts_and_dust():
    w = make_world('mine')
    log = simulate(w, 5, 30.0)
    R = np.vstack([s.ranges for s in log.scans])
    exact = np.vstack([raycast(p[:2], p[2] + s.angles, w.walls, w.laser.range_max_m)
                       for s, p in zip(log.scans, log.truth.poses)])
    noret = R >= w.laser.range_max_m
    hit = np.isfinite(exact) & ~noret
    resid = (R - exact)[hit]
    core = resid[np.abs(resid) < 0.2]
    assert np.std(core) == pytest.approx(w.laser.sigma_range_m, rel=0.15)
    short = np.mean(resid < -0.2)                         # dust: spurious short returns
    assert 0.3 * w.laser.dust_prob < short < 3 * w.laser.dust_prob
    drop = np.mean(noret[np.isfinite(exact)])
    assert 0.5 * w.laser.dropout_prob < drop < 2 * w.laser.dropout_prob


def test_mine_odometry_over_reports_distance_during_slip():
    w = make_world('mine')
    log = simulate(w, 11, 80.0)
    assert log.slip_stretches, 'the mine should have wheel-slip stretches'
    odo = np.array([o.pose for o in log.odometry])
    t = np.array([o.stamp for o in log.odometry]) - w.t0
    # true robot path at the odometry stamps: interpolate the truth (scan stamps) linearly
    tt = log.truth.stamps - w.t0
    true_xy = np.column_stack([np.interp(t, tt, log.truth.poses[:, i]) for i in (0, 1)])
    ratios = []
    for a, b, f in log.slip_stretches:
        m = (t >= a + 0.5) & (t <= b - 0.5)
        if m.sum() < 20:
            continue
        d_odo = np.sum(np.hypot(*np.diff(odo[m, :2], axis=0).T))
        d_true = np.sum(np.hypot(*np.diff(true_xy[m], axis=0).T))
        if d_true > 2.0:
            ratios.append((d_odo / d_true, f))
    assert ratios
    for r, f in ratios:
        assert r == pytest.approx(1 + f, abs=0.06)
    # outside slip the odometry scale is right on average
    slip = np.zeros(t.shape, bool)
    for a, b, _ in log.slip_stretches:
        slip |= (t >= a - 0.1) & (t <= b + 0.1)
    inc = np.hypot(*np.diff(odo[:, :2], axis=0).T)[~slip[1:]]
    tinc = np.hypot(*np.diff(true_xy, axis=0).T)[~slip[1:]]
    assert inc.sum() / tinc.sum() == pytest.approx(1.0, abs=0.03)


def test_map_from_true_poses_passes_the_floorplan_check():
    """Occupied cells from the simulated scans at the true poses: every span measured within 2 cells."""
    w = make_world('corridor')
    log = simulate(w, 2)
    res = 0.05
    pts = np.vstack([transform_points(p, s.points('robot')) for s, p in zip(log.scans, log.truth.poses)])
    cells, counts = np.unique(np.floor(pts / res).astype(int), axis=0, return_counts=True)
    occ = (cells[counts >= 3] + 0.5) * res
    rep = check_floorplan(np.zeros((0, 2, 2)), occ, log.truth.poses[0], w.floorplan(), resolution_m=res)
    assert rep.found == rep.total == len(w.spans)
    assert rep.max_abs_error_mm <= 2 * res * 1000
    assert abs(rep.scale - 1.0) < 0.002


def test_simulate_world_writes_plan_truth_and_readme(tmp_path):
    res = simulate_world('office', 4, tmp_path / 'sim', formats=(), duration_s=15.0)
    out = tmp_path / 'sim'
    plan = parse_floorplan(out / 'floorplan.geojson')
    assert len(plan.spans) == 8 and plan.start is not None
    rows = [ln.split() for ln in (out / 'groundtruth.tum').read_text().splitlines()
            if ln.strip() and not ln.startswith('#')]
    assert len(rows) == res['scans'] and all(len(r) == 8 for r in rows)
    assert float(rows[0][1]) == pytest.approx(plan.start[0], abs=1e-4)
    readme = (out / 'README.txt').read_text()
    assert 'seed 4' in readme and 'laser:' in readme and 'stsoslam-offline simulate --world office' in readme
    with pytest.raises(StsoslamError, match="unknown world 'cave'"):
        simulate_world('cave', 1, tmp_path / 'x', formats=())
    with pytest.raises(StsoslamError, match='unknown log format'):
        simulate_world('office', 1, tmp_path / 'x', formats=('csv',))


def test_simulated_carmen_log_reads_back(tmp_path):
    formats = pytest.importorskip('formats')
    if not hasattr(formats, 'open_writer') or not hasattr(formats, 'open_log'):
        pytest.skip('formats.open_writer/open_log not available yet')
    res = simulate_world('corridor', 3, tmp_path, formats=('carmen',), duration_s=10.0, stem='c')
    log = simulate(make_world('corridor'), 3, 10.0)
    with formats.open_log(res['carmen'], odometry='odom') as rd:   # ODOM lines only
        scans = list(rd.scans())
        odo = list(rd.odometry())
    assert len(scans) == len(log.scans) and len(odo) == len(log.odometry)
    assert np.allclose(scans[5].ranges, log.scans[5].ranges)
    assert scans[5].range_max == log.scans[5].range_max
    assert np.array_equal(scans[5].valid, log.scans[5].valid)        # no-returns stay no-returns
    assert scans[5].stamp == pytest.approx(log.scans[5].stamp, abs=1e-6)
    rel = between(odo[0].pose, odo[-1].pose)
    ref = between(log.odometry[0].pose, log.odometry[-1].pose)
    assert np.allclose(rel, ref, atol=1e-5)
