"""The wall-surface estimate from the scan returns (evaluation.floorplan, step 2b) and cloud.ply."""
from __future__ import annotations

import math

import numpy as np
import pytest

from stsoslam_offline.config import MapConfig
from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.evaluation.floorplan import (
    SurveySpan, _refine_on_hits, check_floorplan, check_run_folder, floorplan_from_dict,
    floorplan_to_geojson, load_cloud_ply, occupied_cell_centres, write_check_outputs)
from stsoslam_offline.mapping.render_pass import RenderPass
from stsoslam_offline.types import Scan

RES = 0.05
FOV = 0.75 * math.pi


def _corridor_log(width: float, y0: float, sigma: float, rng: np.random.Generator,
                  n_scans: int = 80, beams: int = 271):
    """Scans of a straight corridor (walls y = y0 and y = y0 + width, x in [-1, 13] m) driven
    along its middle; every range gets N(0, sigma) noise (symmetric about the surface)."""
    ang = np.linspace(-FOV, FOV, beams)
    scans, poses = [], []
    for i in range(n_scans):
        x = 0.5 + 11.0 * i / (n_scans - 1)
        y = y0 + width / 2 + 0.3 * math.sin(i / 7)
        th = 0.1 * math.sin(i / 5)
        s = np.sin(th + ang)
        r = np.full(beams, np.inf)
        up, dn = s > 1e-6, s < -1e-6
        r[up] = (y0 + width - y) / s[up]
        r[dn] = (y0 - y) / s[dn]
        r = r + rng.normal(0.0, sigma, beams)
        r[r > 20.0] = np.inf
        scans.append(Scan(float(i), r, -FOV, float(ang[1] - ang[0]), 0.05, 25.0))
        poses.append((x, y, th))
    return scans, np.array(poses)


def _corridor_plan(width: float, y0: float):
    walls = np.array([[[-1.0, y0], [13.0, y0]], [[-1.0, y0 + width], [13.0, y0 + width]]])
    spans = [SurveySpan(f'S{j}', np.array([x, y0]), np.array([x, y0 + width]), width * 1000.0)
             for j, x in enumerate(np.linspace(2.0, 10.0, 9))]
    return floorplan_from_dict(floorplan_to_geojson(walls, spans))


def _products(scans, poses, cfg):
    rp = RenderPass(cfg)
    for sc, p in zip(scans, poses):
        rp.add(sc, p)
    return rp.finish()


@pytest.mark.parametrize('sigma', [0.01, 0.03])
def test_returns_place_a_noisy_wall_without_bias_where_the_grid_rule_is_biased(sigma):
    """Synthetic corridors (walls at random phases against the 5 cm lattice), symmetric range
    noise: the returns' centre is unbiased to well under a millimetre per span; the grid rule
    (a quarter cell inside the occupied layer) is biased by millimetres, with the sign of the
    noise level (session 5's finding: +27 / +0.5 mm per end modelled at 3 / 1 cm)."""
    rng = np.random.default_rng(7)
    cfg = MapConfig(resolution_m=RES, cloud_counts=True)
    err = {'grid': [], 'cloud': [], 'unweighted': []}
    for _ in range(6):
        width, y0 = 4.0 + rng.uniform(0.0, RES), rng.uniform(0.0, RES)
        scans, poses = _corridor_log(width, y0, sigma, rng)
        grid, cloud = _products(scans, poses, cfg)
        plan = _corridor_plan(width, y0)
        occ = occupied_cell_centres(grid)
        kw = dict(resolution_m=RES, transform=np.zeros(3))
        for name, extra in (('grid', {}),
                            ('cloud', dict(surface_points=cloud[:, :2], surface_weights=cloud[:, 2])),
                            ('unweighted', dict(surface_points=cloud[:, :2]))):
            rep = check_floorplan(np.zeros((0, 2, 2)), occ, None, plan, **kw, **extra)
            assert rep.found == rep.total == 9
            assert {c.source for c in rep.checks} == ({'grid'} if name == 'grid' else {'cloud'})
            err[name] += [c.error_mm for c in rep.checks]
    e = {k: np.array(v) for k, v in err.items()}
    assert abs(e['cloud'].mean()) < 0.6                 # mm per span (two ends)
    assert e['cloud'].std() < 0.5 * e['grid'].std()
    assert abs(e['unweighted'].mean()) < 1.5
    assert abs(e['grid'].mean()) > 4.0                  # the bias the new estimate removes


def test_refine_on_hits_recovers_an_oblique_wall_and_ignores_a_neighbour():
    """Returns of a wall crossing the span's line at 30° (symmetric noise), a second wall 0.2 m
    further out: the weighted mean shift from the layer's centre finds the first wall's crossing
    with the line; too few returns give None (the caller keeps the grid rule)."""
    rng = np.random.default_rng(3)
    n = 20000
    lat = rng.uniform(-RES, RES, n)
    k = math.tan(math.radians(30.0))
    s_true = 1.2345
    s = s_true + k * lat + rng.normal(0.0, 0.02, n)
    far = np.column_stack((s_true + 0.2 + rng.normal(0.0, 0.02, 4000), rng.uniform(-RES, RES, 4000)))
    pts = np.vstack([np.column_stack((s, lat)), far])
    w = rng.integers(1, 5, pts.shape[0]).astype(float)
    origin, u, nrm = np.zeros(2), np.array([1.0, 0.0]), np.array([0.0, 1.0])
    got = _refine_on_hits(pts, w, origin, u, nrm, s_true + 0.03, RES, RES, 1.5 * RES)
    assert got == pytest.approx(s_true, abs=1e-3)
    few = pts[:2]
    assert _refine_on_hits(few, None, origin, u, nrm, s_true, RES, RES, 1.5 * RES) is None


def test_no_returns_near_an_end_falls_back_to_the_grid_rule():
    rng = np.random.default_rng(11)
    width, y0 = 4.02, 0.013
    scans, poses = _corridor_log(width, y0, 0.02, rng, n_scans=30)
    grid, cloud = _products(scans, poses, MapConfig(resolution_m=RES, cloud_counts=False))
    plan = _corridor_plan(width, y0)
    occ = occupied_cell_centres(grid)
    kw = dict(resolution_m=RES, transform=np.zeros(3))
    ref = check_floorplan(np.zeros((0, 2, 2)), occ, None, plan, **kw)
    lower = cloud[cloud[:, 1] < y0 + width / 2]           # returns of the lower wall only
    rep = check_floorplan(np.zeros((0, 2, 2)), occ, None, plan, surface_points=lower, **kw)
    assert [c.source for c in rep.checks] == ['cloud+grid'] * 9
    empty = check_floorplan(np.zeros((0, 2, 2)), occ, None, plan, surface_points=np.zeros((0, 2)), **kw)
    assert [c.measured_mm for c in empty.checks] == [c.measured_mm for c in ref.checks]
    with pytest.raises(EvaluationError, match='surface weights'):
        check_floorplan(np.zeros((0, 2, 2)), occ, None, plan, surface_points=lower,
                        surface_weights=np.ones(3), **kw)


# --------------------------------------------------------------------------- run folders

def _run_folder(tmp_path, counts: bool | None):
    """A run folder written by the map products' own writers; ``counts`` None: no cloud.ply."""
    from stsoslam_offline.mapping.exports import write_cloud_ply, write_pgm_yaml
    rng = np.random.default_rng(5)
    width, y0 = 4.03, 0.021
    scans, poses = _corridor_log(width, y0, 0.03, rng, n_scans=40)
    cfg = MapConfig(resolution_m=RES, cloud_counts=bool(counts))
    grid, cloud = _products(scans, poses, cfg)
    out = tmp_path / 'run'
    out.mkdir()
    write_pgm_yaml(out, grid, cfg)
    if counts is not None:
        write_cloud_ply(out / 'cloud.ply', cloud, cfg)
    plan_path = tmp_path / 'plan.geojson'
    import json
    plan_path.write_text(json.dumps(floorplan_to_geojson(_corridor_plan(width, y0).walls,
                                                         _corridor_plan(width, y0).spans,
                                                         start=np.zeros(3))))
    return out, plan_path


@pytest.mark.parametrize('counts', [None, False, True])
def test_check_run_folder_uses_cloud_ply_and_says_which_evidence(tmp_path, counts):
    out, plan_path = _run_folder(tmp_path, counts)
    rep = check_run_folder(out, plan_path)
    assert rep.found == rep.total == 9
    write_check_outputs(out, rep)
    md = (out / 'distance_checks.md').read_text()
    if counts is None:
        assert {c.source for c in rep.checks} == {'grid'}
        assert 'no cloud.ply in the run folder (fallback' in md
    else:
        assert {c.source for c in rep.checks} == {'cloud'}
        assert ('weighted by their return counts' if counts else 'unweighted') in md
        assert abs(rep.mean_error_mm) < (2.0 if counts else 6.0)
    grid_rule = check_run_folder(out, plan_path, surface='grid')
    assert {c.source for c in grid_rule.checks} == {'grid'}
    assert 'cloud.ply not used' in grid_rule.surface_evidence
    with pytest.raises(EvaluationError, match='surface must be one of'):
        check_run_folder(out, plan_path, surface='lines')


def test_load_cloud_ply_reads_counts_and_names_bad_files(tmp_path):
    from stsoslam_offline.mapping.exports import write_cloud_ply
    pts = np.array([[1.0, 2.0, 3.0], [-0.5, 0.25, 7.0]])
    p = tmp_path / 'cloud.ply'
    write_cloud_ply(p, pts, MapConfig(cloud_counts=True))
    xy, cnt = load_cloud_ply(p)
    assert np.array_equal(xy, pts[:, :2]) and np.array_equal(cnt, pts[:, 2])
    write_cloud_ply(p, pts[:, :2], MapConfig())
    xy, cnt = load_cloud_ply(p)
    assert np.array_equal(xy, pts[:, :2]) and cnt is None
    (tmp_path / 'ascii.ply').write_text('ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n'
                                        'property float y\nproperty uchar count\nend_header\n'
                                        '1 2 3\n4 5 6\n')
    xy, cnt = load_cloud_ply(tmp_path / 'ascii.ply')
    assert xy.tolist() == [[1, 2], [4, 5]] and cnt.tolist() == [3, 6]
    data = p.read_bytes()
    (tmp_path / 'short.ply').write_bytes(data[:-5])
    with pytest.raises(EvaluationError, match=r'short\.ply: offset \d+: .* bytes of vertex data'):
        load_cloud_ply(tmp_path / 'short.ply')
    (tmp_path / 'noy.ply').write_text('ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n'
                                      'end_header\n1\n')
    with pytest.raises(EvaluationError, match=r'noy\.ply:3: .*no x / y'):
        load_cloud_ply(tmp_path / 'noy.ply')
    (tmp_path / 'bad.ply').write_text('ply\nformat ascii 1.0\nelement vertex one\nend_header\n')
    with pytest.raises(EvaluationError, match=r'bad\.ply:3: bad PLY header line'):
        load_cloud_ply(tmp_path / 'bad.ply')
    (tmp_path / 'not.ply').write_text('hello')
    with pytest.raises(EvaluationError, match='not a PLY file'):
        load_cloud_ply(tmp_path / 'not.ply')


@pytest.mark.parametrize('rot', [0.0, 0.5])
def test_true_pose_corridor_measured_from_the_returns(rot):
    """The simulator's corridor from its true poses, map frame turned against the plan: with the
    returns (counts) every span within 5 mm and the mean within 1.5 mm, where the grid rule's
    largest error is several times that (18 / 24 mm measured at 0 / 0.5 rad)."""
    from stsoslam_offline.geometry import compose
    from stsoslam_offline.simulation.floorplan_world import simulate
    from stsoslam_offline.simulation.worlds import make_world
    w = make_world('corridor')
    log = simulate(w, 1)
    poses = compose(np.array([0.37, -0.21, rot]), log.truth.poses)
    grid, cloud = _products(log.scans, poses, MapConfig(resolution_m=RES, cloud_counts=True))
    occ = occupied_cell_centres(grid)
    kw = dict(resolution_m=RES)
    old = check_floorplan(np.zeros((0, 2, 2)), occ, poses[0], w.floorplan(), **kw)
    new = check_floorplan(np.zeros((0, 2, 2)), occ, poses[0], w.floorplan(), **kw,
                          surface_points=cloud[:, :2], surface_weights=cloud[:, 2])
    assert new.found == new.total == 7 and {c.source for c in new.checks} == {'cloud'}
    assert abs(new.mean_error_mm) < 1.5 and new.max_abs_error_mm < 5.0
    assert old.max_abs_error_mm > 3 * new.max_abs_error_mm
