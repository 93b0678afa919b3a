"""Floor-plan parsing and distance checks (FLOORPLAN.md)."""
from __future__ import annotations

import copy
import dataclasses
import json
import math

import numpy as np
import pytest

from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.evaluation.floorplan import (
    check_floorplan, check_run_folder, floorplan_from_dict, load_map_yaml, parse_floorplan,
    summarise, write_check_outputs, CheckResult)
from stsoslam_offline.evaluation.registration import register_map_to_plan, sample_segments
from stsoslam_offline.geometry import inverse, transform_points
from stsoslam_offline.types import OccupancyGrid

RES = 0.05

# An L-shaped room with a partition and a pillar: no rotational symmetry.
PLAN = {"type": "FeatureCollection", "units": "m", "features": [
    {"type": "Feature", "properties": {"kind": "wall"},
     "geometry": {"type": "LineString",
                  "coordinates": [[0, 0], [20, 0], [20, 6], [12, 6], [12, 14], [0, 14], [0, 0]]}},
    {"type": "Feature", "properties": {"kind": "wall"},
     "geometry": {"type": "MultiLineString", "coordinates": [[[6, 0], [6, 3.5]], [[0, 9], [4, 9]]]}},
    {"type": "Feature", "properties": {"kind": "wall"},
     "geometry": {"type": "Polygon", "coordinates": [[[15, 2], [17, 2], [17, 3], [15, 3], [15, 2]]]}},
    {"type": "Feature", "properties": {"kind": "distance", "name": "A", "surveyed_mm": 6000},
     "geometry": {"type": "LineString", "coordinates": [[14, 0], [14, 6]]}},
    {"type": "Feature", "properties": {"kind": "distance", "name": "B", "surveyed_mm": 20000},
     "geometry": {"type": "LineString", "coordinates": [[0, 4.5], [20, 4.5]]}},
    {"type": "Feature", "properties": {"kind": "distance", "name": "C", "surveyed_mm": 14000,
                                       "tolerance_mm": 80},
     "geometry": {"type": "LineString", "coordinates": [[2, 0], [2, 14]]}},
    {"type": "Feature", "properties": {"kind": "distance", "name": "D", "surveyed_mm": 12000},
     "geometry": {"type": "LineString", "coordinates": [[0, 11], [12, 11]]}},
    {"type": "Feature", "properties": {"kind": "distance", "name": "E", "surveyed_mm": 6000},
     "geometry": {"type": "LineString", "coordinates": [[0, 2], [6, 2]]}},
    {"type": "Feature", "properties": {"kind": "distance", "name": "F", "surveyed_mm": 2000},
     "geometry": {"type": "LineString", "coordinates": [[17, 2.5], [20, 2.5]]}},
    {"type": "Feature", "properties": {"kind": "point", "name": "P1"},
     "geometry": {"type": "Point", "coordinates": [3, 3]}},
    {"type": "Feature", "properties": {"kind": "start", "heading_deg": 30},
     "geometry": {"type": "Point", "coordinates": [3, 5]}},
]}
PLAN["features"][8]["properties"]["surveyed_mm"] = 3000   # F: 17 -> 20 is 3 m


def _write(tmp_path, data, name='plan.geojson'):
    p = tmp_path / name
    p.write_text(json.dumps(data, indent=1))
    return p


def _raster(segs, res=RES):
    """Occupied cell centres of a perfect map: every cell a wall passes through."""
    pts = sample_segments(segs, res / 4)
    cells = np.unique(np.floor(pts / res).astype(int), axis=0)
    return (cells + 0.5) * res


@pytest.fixture
def plan():
    return floorplan_from_dict(copy.deepcopy(PLAN), 'plan.geojson')


# --------------------------------------------------------------------------- parsing

def test_parse_reads_walls_spans_points_and_start(tmp_path):
    fp = parse_floorplan(_write(tmp_path, PLAN))
    assert fp.walls.shape == (6 + 2 + 4, 2, 2)
    assert [s.name for s in fp.spans] == ['A', 'B', 'C', 'D', 'E', 'F']
    assert fp.spans[2].tolerance_mm == 80 and fp.spans[0].tolerance_mm is None
    assert fp.points['P1'].tolist() == [3.0, 3.0]
    assert fp.start[:2].tolist() == [3.0, 5.0]
    assert fp.start[2] == pytest.approx(math.radians(30))


def _bad(mutate):
    d = copy.deepcopy(PLAN)
    mutate(d)
    return d


@pytest.mark.parametrize('mutate, pattern', [
    (lambda d: d.pop('units'), r'plan\.geojson: missing top-level "units"'),
    (lambda d: d.update(units='ft'), r"plan\.geojson: units 'ft' are not supported"),
    (lambda d: d['features'][3]['geometry'].update(coordinates=[[14, 0], [14, 3], [14, 6]]),
     r"plan\.geojson: feature #3 \('A'\): a distance must be a LineString of exactly two positions"),
    (lambda d: d['features'][4]['properties'].update(name='A'),
     r"plan\.geojson: feature #4 \('A'\): duplicate name 'A' \(also feature #3\)"),
    (lambda d: d['features'][0]['properties'].update(kind='door'),
     r"plan\.geojson: feature #0: unknown kind 'door'"),
    (lambda d: d['features'][1]['geometry']['coordinates'][0].__setitem__(1, [6, 'x']),
     r'plan\.geojson: feature #1: position \[6, .x.\] is not a pair of numbers'),
    (lambda d: d['features'][5]['properties'].update(surveyed_mm='14 m'),
     r"plan\.geojson: feature #5 \('C'\): 'surveyed_mm' must be a number"),
    (lambda d: d['features'][6]['properties'].pop('surveyed_mm'),
     r"plan\.geojson: feature #6 \('D'\): missing 'surveyed_mm'"),
])
def test_malformed_plans_name_file_and_feature(tmp_path, mutate, pattern):
    with pytest.raises(EvaluationError, match=pattern):
        parse_floorplan(_write(tmp_path, _bad(mutate)))


def test_invalid_json_reports_line_and_column(tmp_path):
    p = tmp_path / 'plan.geojson'
    p.write_text('{"type": "FeatureCollection",\n "units": "m",\n "features": [,]}\n')
    with pytest.raises(EvaluationError, match=r'plan\.geojson:3:15: invalid JSON') as ei:
        parse_floorplan(p)
    assert ei.value.line == 3


def test_missing_file_is_an_evaluation_error(tmp_path):
    with pytest.raises(EvaluationError, match=r'nope\.geojson: cannot read floor plan'):
        parse_floorplan(tmp_path / 'nope.geojson')


# --------------------------------------------------------------------------- checks

def test_perfect_map_measures_surveyed_lengths_within_a_cell(plan):
    occ = _raster(plan.walls)
    rep = check_floorplan(np.zeros((0, 2, 2)), occ, np.zeros(3), dataclasses.replace(plan, start=None),
                          resolution_m=RES, transform=np.zeros(3))
    assert rep.found == rep.total == 6
    for c in rep.checks:
        assert abs(c.error_mm) <= RES * 1000 + 1e-6, c
    assert rep.rmse_mm <= RES * 1000
    assert rep.scale == pytest.approx(1.0, abs=0.003)


def test_start_pose_and_icp_bring_a_moved_map_into_the_plan(plan):
    T_true = np.array([3.0, -1.5, 0.4])                   # map frame in the plan frame
    start_map = transform_points(inverse(T_true), plan.start[None, :2])[0]
    start_pose = np.array([*start_map, plan.start[2] - 0.4 + 0.03])   # 1.7 deg heading error
    occ = transform_points(inverse(T_true), _raster(plan.walls))
    rep = check_floorplan(np.zeros((0, 2, 2)), occ, start_pose, plan, resolution_m=RES)
    assert np.allclose(rep.transform[:2], T_true[:2], atol=0.04)
    assert rep.transform[2] == pytest.approx(T_true[2], abs=0.003)
    assert rep.found == 6 and rep.max_abs_error_mm <= 60
    assert 'start pose' in rep.registration['method']


def test_global_registration_recovers_rotation_and_translation_without_start(plan):
    no_start = dataclasses.replace(plan, start=None)
    T_true = np.array([-7.0, 4.0, 2.3])
    occ = transform_points(inverse(T_true), _raster(plan.walls))
    T, info = register_map_to_plan(occ, plan.walls, None)
    assert np.allclose(T[:2], T_true[:2], atol=0.04)
    assert T[2] == pytest.approx(T_true[2], abs=0.003)
    rep = check_floorplan(np.zeros((0, 2, 2)), occ, None, no_start, resolution_m=RES)
    assert rep.found == 6 and rep.max_abs_error_mm <= 60


def test_scaled_map_shows_as_scale_not_as_mapping_error(plan):
    # A 1 % odometry-scale error stretches the whole map about the start.
    occ = 1.01 * _raster(plan.walls)
    rep = check_floorplan(np.zeros((0, 2, 2)), occ, None, plan, resolution_m=RES)
    assert rep.found == 6
    assert rep.scale == pytest.approx(1.01, abs=0.002)
    errs = np.array([c.error_mm for c in rep.checks])
    assert np.all(errs > 0)                                 # every span too long, as in Table 1
    assert rep.mean_error_mm > 40
    assert rep.rmse_scale_removed_mm < 0.3 * rep.rmse_mm
    assert rep.rmse_scale_removed_mm < 40


def test_missing_wall_reports_not_found_and_keeps_the_check(plan):
    walls = plan.walls
    # drop the pillar's east face (x = 17), the first end of span F
    keep = ~(np.all(np.isclose(walls[:, :, 0], 17.0), axis=1))
    occ = _raster(walls[keep])
    rep = check_floorplan(np.zeros((0, 2, 2)), occ, np.zeros(3), plan, resolution_m=RES,
                          transform=np.zeros(3))
    f = next(c for c in rep.checks if c.name == 'F')
    assert not f.found and f.measured_mm is None and not f.passed
    assert 'first end' in f.note
    assert rep.total == 6 and rep.found == 5
    assert rep.to_dict()['checks'][5]['found'] is False


def test_line_landmarks_alone_measure_spans(plan):
    # Feature map only: segments shortened 0.2 m at each end, as a line extractor leaves them.
    segs = []
    for a, b in plan.walls:
        L = np.hypot(*(b - a))
        if L < 0.6:
            continue
        u = (b - a) / L
        segs.append([a + 0.2 * u, b - 0.2 * u])
    rep = check_floorplan(np.array(segs), np.zeros((0, 2)), np.zeros(3), plan, resolution_m=RES,
                          transform=np.zeros(3))
    assert rep.found == 6
    assert all(c.source == 'lines' for c in rep.checks)
    assert rep.max_abs_error_mm < 1.0


def test_clutter_near_an_end_does_not_replace_the_wall(plan):
    occ = _raster(plan.walls)
    # rubble 0.8 m inside span A's first end (y = 0): the wall at y = 0 is nearer the end
    rubble = np.column_stack((np.full(5, 13.9) + np.arange(5) * RES, np.full(5, 0.8)))
    rep = check_floorplan(np.zeros((0, 2, 2)), np.vstack([occ, rubble]), np.zeros(3), plan,
                          resolution_m=RES, transform=np.zeros(3))
    a = rep.checks[0]
    assert a.found and abs(a.error_mm) <= RES * 1000


def test_summary_statistics_by_hand():
    nan = np.full((2, 2), np.nan)
    rs = [CheckResult('a', 1000.0, 1010.0, 10.0, 0.01, 50, True, True, 'grid', nan, nan),
          CheckResult('b', 2000.0, 1980.0, -20.0, -0.01, 50, True, True, 'grid', nan, nan),
          CheckResult('c', 500.0, None, None, None, 50, False, False, '', nan, nan)]
    s = summarise(rs)
    assert s['found'] == 2 and s['total'] == 3
    assert s['rmse_mm'] == pytest.approx(math.sqrt((100 + 400) / 2))
    assert s['mae_mm'] == pytest.approx(15.0)
    assert s['max_abs_error_mm'] == pytest.approx(20.0)
    assert s['mean_error_mm'] == pytest.approx(-5.0)
    scale = (1010 * 1000 + 1980 * 2000) / (1000 ** 2 + 2000 ** 2)
    assert s['scale'] == pytest.approx(scale)


# --------------------------------------------------------------------------- run folders and outputs

def _write_run_folder(out, occ_pts, res=RES, origin=(-2.0, -3.0), first_pose=(0.0, 0.0, 0.0),
                      size=(500, 400)):
    """map.pgm/map.yaml (ROS map_server), trajectory.tum and a landmarks.geojson without lines."""
    out.mkdir(parents=True, exist_ok=True)
    W, H = size
    img = np.full((H, W), 205, np.uint8)
    img[150:250, 100:300] = 254
    ij = np.floor((occ_pts - np.asarray(origin)) / res).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
    img[H - 1 - ij[ok, 1], ij[ok, 0]] = 0          # PGM row 0 is the top
    (out / 'map.pgm').write_bytes(f'P5\n# test\n{W} {H}\n255\n'.encode() + img.tobytes())
    (out / 'map.yaml').write_text(f'image: map.pgm\nresolution: {res}\norigin: [{origin[0]}, {origin[1]}, 0.0]\n'
                                  'negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n')
    x, y, th = first_pose
    (out / 'trajectory.tum').write_text(f'# t x y z qx qy qz qw\n100.0 {x} {y} 0 0 0 {math.sin(th / 2)} '
                                        f'{math.cos(th / 2)}\n')
    (out / 'landmarks.geojson').write_text(json.dumps({'type': 'FeatureCollection', 'features': [
        {'type': 'Feature', 'properties': {'kind': 'corner'},
         'geometry': {'type': 'Point', 'coordinates': [1.0, 1.0]}}]}))


def test_map_yaml_reader_puts_cells_where_the_origin_says(tmp_path):
    pts = np.array([[0.025, 0.025], [1.025, 2.525]])
    _write_run_folder(tmp_path, pts)
    grid, occ = load_map_yaml(tmp_path / 'map.yaml')
    assert grid.log_odds.shape == (400, 500) and grid.resolution == RES
    got = occ[np.lexsort(occ.T[::-1])]
    assert np.allclose(got, pts)
    assert grid.log_odds[int(3.0 / RES), int(2.0 / RES)] > 0          # row 0 = bottom
    assert (grid.log_odds < 0).sum() == 100 * 200 - 0


def test_check_run_folder_and_outputs(tmp_path):
    plan_path = _write(tmp_path, PLAN)
    plan = parse_floorplan(plan_path)
    # map frame = robot's first pose: the plan's start pose; the map's walls in that frame
    occ = transform_points(inverse(plan.start), _raster(plan.walls))
    run = tmp_path / 'run'
    _write_run_folder(run, occ, origin=(-20.0, -20.0), size=(800, 800))
    rep = check_run_folder(run, plan_path, tolerance_mm=60)
    assert rep.found == 6 and rep.max_abs_error_mm <= 60 and rep.passed == 6
    paths = write_check_outputs(run, rep)
    names = sorted(p.name for p in paths)
    assert names == ['distance_checks.csv', 'distance_checks.json', 'distance_checks.md',
                     'floorplan_overlay.png']
    d = json.loads((run / 'distance_checks.json').read_text())
    assert d['found'] == 6 and len(d['checks']) == 6 and d['checks'][0]['name'] == 'A'
    csv_lines = (run / 'distance_checks.csv').read_text().splitlines()
    assert csv_lines[0].startswith('name,surveyed_mm,measured_mm,error_mm') and len(csv_lines) == 7
    md = (run / 'distance_checks.md').read_text()
    assert '| A | 6000 |' in md and 'RMSE (mm)' in md
    assert (run / 'floorplan_overlay.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert not list(run.glob('.*.tmp'))


def test_check_run_folder_without_map_names_the_folder(tmp_path):
    plan_path = _write(tmp_path, PLAN)
    with pytest.raises(EvaluationError, match=r'no map\.yaml in the run folder'):
        check_run_folder(tmp_path / 'empty', plan_path)


@pytest.mark.parametrize('rot', [0.0, 0.5])
def test_true_pose_grid_is_unbiased(rot):
    """The project's own occupancy grid from the simulator's true poses: spans measured without bias.

    This is the measurement that fixes the quarter-cell surface offset (module docstring).
    """
    from stsoslam_offline.config import MapConfig
    from stsoslam_offline.evaluation.floorplan import occupied_cell_centres
    from stsoslam_offline.geometry import compose
    from stsoslam_offline.mapping.occupancy import render_occupancy
    from stsoslam_offline.simulation.floorplan_world import simulate
    from stsoslam_offline.simulation.worlds import make_world
    w = make_world('corridor')
    log = simulate(w, 1)
    poses = compose(np.array([0.37, -0.21, rot]), log.truth.poses)    # map frame != plan frame
    grid = render_occupancy(log.scans, poses, MapConfig(resolution_m=RES))
    rep = check_floorplan(np.zeros((0, 2, 2)), occupied_cell_centres(grid), poses[0], w.floorplan(),
                          resolution_m=grid.resolution)
    assert rep.found == rep.total == 7
    assert abs(rep.mean_error_mm) < 0.25 * RES * 1000
    assert rep.max_abs_error_mm < 0.6 * RES * 1000


@pytest.mark.parametrize('rot', [0.0, 0.6])
def test_isolated_cell_is_not_a_wall_with_min_neighbours(plan, rot):
    """``min_neighbours``: a lone occupied cell nearer the expected end than the wall layer takes
    the end under the default rule, not when a wall cell must have two occupied 8-neighbours."""
    T = np.array([1.3, -0.7, rot])                          # map frame in the plan frame
    # the map lies 0.2 m north of where the given transform puts it (a displaced map) ...
    occ_plan = _raster(plan.walls) + np.array([0.0, 0.2])
    # ... and span A (x = 14, y = 0 -> 6) has a stray cell at its expected first end, 0.2 m
    # inside the wall layer that end should find
    stray = np.array([[14.025, 0.025]])
    occ = transform_points(inverse(T), np.vstack([occ_plan, stray]))
    kw = dict(resolution_m=RES, transform=T)
    plain = check_floorplan(np.zeros((0, 2, 2)), occ, np.zeros(3), plan, **kw)
    strict = check_floorplan(np.zeros((0, 2, 2)), occ, np.zeros(3), plan, min_neighbours=2, **kw)
    a0, a2 = plain.checks[0], strict.checks[0]
    assert a0.found and a0.error_mm > 150                   # the stray cell took the end
    assert a2.found and abs(a2.error_mm) <= RES * 1000      # the wall did
    # the walls themselves keep their support: every other span reads the same either way
    for c0, c2 in zip(plain.checks[1:], strict.checks[1:]):
        assert c0.found and c2.found
        assert c2.error_mm == pytest.approx(c0.error_mm, abs=1e-6)


def test_wall_support_counts_eight_neighbours():
    from stsoslam_offline.evaluation.floorplan import _wall_support
    line = np.column_stack((np.arange(5) * RES, np.zeros(5)))          # a 5-cell wall
    lone = np.array([[1.0, 1.0]])
    diag = np.array([[2.0, 2.0], [2.0 + RES, 2.0 + RES]])               # corner neighbours
    c, s = math.cos(0.4), math.sin(0.4)
    pts = np.vstack([line, lone, diag]) @ np.array([[c, s], [-s, c]])  # any grid orientation
    assert _wall_support(pts, RES).tolist() == [1, 2, 2, 2, 1, 0, 1, 1]
