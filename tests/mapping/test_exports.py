"""Map products: each written atomically and read back with an independent parser."""
from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from stsoslam_offline.config import MapConfig
from stsoslam_offline.errors import OutputError
from stsoslam_offline.mapping import exports
from stsoslam_offline.mapping.occupancy import occupied_points
from stsoslam_offline.atomic import atomic_open
from stsoslam_offline.types import LandmarkKind, OccupancyGrid

from .conftest import make_landmarks, make_result


def known_grid() -> OccupancyGrid:
    """6 rows x 8 cols at 0.1 m, origin (-0.4, -0.2): known free / occupied / unknown cells."""
    lo = np.zeros((6, 8))
    lo[0, :] = -3.0         # bottom row free
    lo[5, 0] = 4.0          # top-left corner occupied
    lo[2, 6] = 2.0          # occupied, p = 0.88
    lo[3, 3] = 0.3          # observed but in between: unknown (p = 0.57)
    obs = lo != 0
    obs[4, 4] = True        # observed with log-odds 0: unknown
    return OccupancyGrid(lo, 0.1, np.array([-0.4, -0.2, 0.0]), obs)


# ---------------------------------------------------------------- map_server round trip

def read_map_server(yaml_path: Path) -> tuple[dict, np.ndarray]:
    """Read a map the way ROS map_server does: YAML keys, PGM P5, p = (255 - v) / 255 with
    negate 0, trinary: 100 occupied, 0 free, -1 unknown; returns rows bottom-up."""
    import yaml
    meta = yaml.safe_load(yaml_path.read_text())
    for key in ('image', 'resolution', 'origin', 'negate', 'occupied_thresh', 'free_thresh'):
        assert key in meta, key
    assert meta['mode'] == 'trinary' and meta['negate'] == 0
    data = (yaml_path.parent / meta['image']).read_bytes()
    m = re.match(rb'P5\s+(?:#[^\n]*\n\s*)*(\d+)\s+(\d+)\s+(\d+)\s', data)
    assert m, 'not a binary PGM'
    w, h, maxval = (int(g) for g in m.groups())
    assert maxval == 255
    pix = np.frombuffer(data[m.end():], np.uint8)
    assert pix.size == w * h
    p = (255.0 - pix.reshape(h, w).astype(float)) / 255.0
    occ = np.full((h, w), -1, int)
    occ[p > meta['occupied_thresh']] = 100
    occ[p < meta['free_thresh']] = 0
    return meta, occ[::-1]          # map_server's cell (0, 0) is the image's bottom-left


def test_pgm_yaml_round_trip_with_map_server_schema(tmp_path):
    grid, cfg = known_grid(), MapConfig()
    pgm, yml = exports.write_pgm_yaml(tmp_path, grid, cfg)
    meta, occ = read_map_server(yml)
    assert meta['image'] == 'map.pgm' and pgm.name == 'map.pgm'
    assert meta['resolution'] == pytest.approx(0.1)
    assert meta['origin'] == pytest.approx([-0.4, -0.2, 0.0])
    assert occ.shape == (6, 8)
    assert np.all(occ[0] == 0)
    assert occ[5, 0] == 100 and occ[2, 6] == 100
    assert occ[3, 3] == -1 and occ[4, 4] == -1 and occ[1, 1] == -1
    assert (occ == 100).sum() == 2 and (occ == 0).sum() == 8
    # the world position of the occupied cell from the YAML origin
    x = meta['origin'][0] + (6 + 0.5) * meta['resolution']
    y = meta['origin'][1] + (2 + 0.5) * meta['resolution']
    assert (x, y) == pytest.approx((0.25, 0.05))


def test_pgm_yaml_keeps_unknown_decodable_with_loose_free_thresh(tmp_path):
    cfg = MapConfig(free_thresh=0.3)
    _, yml = exports.write_pgm_yaml(tmp_path, known_grid(), cfg)
    meta, occ = read_map_server(yml)
    assert meta['free_thresh'] < (255 - 205) / 255
    assert occ[3, 3] == -1 and occ[1, 1] == -1


# ---------------------------------------------------------------- GeoJSON / CSV

def test_geojson_parses_back(tmp_path):
    lms = make_landmarks()
    path = exports.write_landmarks_geojson(tmp_path / 'landmarks.geojson', lms)
    doc = json.loads(path.read_text())
    assert doc['type'] == 'FeatureCollection' and doc['units'] == 'm'
    feats = doc['features']
    assert len(feats) == len(lms)
    by_id = {f['properties']['id']: f for f in feats}
    wall = by_id[0]
    assert wall['properties']['kind'] == 'line'
    assert wall['geometry'] == {'type': 'LineString', 'coordinates': [[5.0, -5.0], [5.0, 5.0]]}
    assert wall['properties']['rho'] == 5.0 and wall['properties']['alpha'] == 0.0
    assert wall['properties']['covariance'] == [[0.01, 0.001], [0.001, 0.0004]]
    assert wall['properties']['seen'] == 12
    assert by_id[2]['geometry'] is None                      # extent unknown
    corner = by_id[7]
    assert corner['geometry'] == {'type': 'Point', 'coordinates': [5.0, 5.0]}
    assert corner['properties']['kind'] == 'corner'
    assert (corner['properties']['x'], corner['properties']['y']) == (5.0, 5.0)
    assert corner['properties']['covariance'] == [[0.04, 0.01], [0.01, 0.09]]


def test_csv_parses_back(tmp_path):
    lms = make_landmarks()
    path = exports.write_landmarks_csv(tmp_path / 'landmarks.csv', lms)
    rows = list(csv.DictReader(path.open(newline='')))
    assert list(rows[0]) == list(exports.CSV_COLUMNS)
    assert len(rows) == len(lms)
    for i, row in enumerate(rows):
        assert int(row['id']) == lms.ids[i]
        assert row['type'] == ('line' if lms.kind[i] == LandmarkKind.LINE else 'corner')
        assert float(row['p1']) == lms.means[i, 0] and float(row['p2']) == lms.means[i, 1]
        assert float(row['cov_12']) == lms.covs[i, 0, 1]
        assert float(row['cov_22']) == lms.covs[i, 1, 1]
        assert int(row['seen']) == lms.seen[i]
    assert [float(rows[1][k]) for k in ('x1', 'y1', 'x2', 'y2')] == [5.0, 5.0, -5.0, 5.0]
    assert rows[2]['x1'] == ''                                # line of unknown extent
    assert (float(rows[4]['x1']), rows[4]['x2']) == (-5.0, '')


# ---------------------------------------------------------------- DXF

def test_dxf_reopens_with_layers_and_counts(tmp_path):
    import ezdxf
    res = make_result()
    grid, cfg = known_grid(), MapConfig()
    path = exports.write_dxf(tmp_path / 'map.dxf', res.landmarks, res.trajectory, grid, cfg)
    doc = ezdxf.readfile(path)
    names = {layer.dxf.name for layer in doc.layers}
    assert {'WALLS', 'CORNERS', 'TRAJECTORY', 'OCCUPIED'} <= names
    msp = doc.modelspace()
    walls = msp.query('LINE[layer=="WALLS"]')
    assert len(walls) == 2                                   # the third wall has no extent
    starts = sorted(tuple(round(v, 9) for v in e.dxf.start)[:2] for e in walls)
    assert starts == [(5.0, -5.0), (5.0, 5.0)]
    assert len(msp.query('POINT[layer=="CORNERS"]')) == 2
    circles = msp.query('CIRCLE[layer=="CORNERS"]')
    assert len(circles) == 2
    assert sorted(round(c.dxf.radius, 9) for c in circles) == [0.1, round(2 * np.sqrt(
        np.linalg.eigvalsh(res.landmarks.covs[3]).max()), 9)]
    poly = msp.query('LWPOLYLINE[layer=="TRAJECTORY"]')
    assert len(poly) == 1 and len(poly[0]) == len(res.trajectory)
    occ = msp.query('POINT[layer=="OCCUPIED"]')
    assert len(occ) == 2
    assert sorted((round(e.dxf.location.x, 9), round(e.dxf.location.y, 9)) for e in occ) == \
        [(-0.35, 0.35), (0.25, 0.05)]
    assert doc.units == ezdxf.units.M


# ---------------------------------------------------------------- PLY

def test_ply_cloud_and_walls_reopen_in_open3d(tmp_path):
    o3d = pytest.importorskip('open3d')
    lms = make_landmarks()
    cfg = MapConfig(cloud_max_points=1000, wall_height_m=3.0)
    pts = np.random.default_rng(0).uniform(-5, 5, (2500, 2))
    cpath = exports.write_cloud_ply(tmp_path / 'cloud.ply', pts, cfg)
    pc = o3d.io.read_point_cloud(str(cpath))
    xyz = np.asarray(pc.points)
    assert xyz.shape == (1000, 3)
    assert np.all(xyz[:, 2] == 0.0)
    np.testing.assert_allclose(xyz[0, :2], pts[0])
    np.testing.assert_allclose(xyz[-1, :2], pts[-1])
    wpath = exports.write_walls_ply(tmp_path / 'walls.ply', lms, cfg)
    mesh = o3d.io.read_triangle_mesh(str(wpath))
    v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    assert t.shape == (4, 3) and v.shape == (8, 3)            # two walls with extents
    assert sorted(set(np.round(v[:, 2], 9))) == [0.0, 3.0]
    # every triangle is vertical and lies on its wall's line
    assert np.allclose(v[t[:2]].reshape(-1, 3)[:, 0], 5.0)
    assert np.allclose(v[t[2:]].reshape(-1, 3)[:, 1], 5.0)


def test_ply_written_without_open3d(monkeypatch, tmp_path):
    """The PLY writers are plain numpy: a machine whose open3d cannot load still gets them."""
    import builtins
    real_import = builtins.__import__

    def fake_import(name, *a, **kw):
        if name == 'open3d' or name.startswith('open3d.'):
            raise ImportError('libGL.so.1: cannot open shared object file')
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, '__import__', fake_import)
    w = exports.write_walls_ply(tmp_path / 'walls.ply', make_landmarks(), MapConfig())
    c = exports.write_cloud_ply(tmp_path / 'cloud.ply', np.zeros((3, 2)), MapConfig())
    assert w.read_bytes().startswith(b'ply\nformat binary_little_endian 1.0\n')
    head = c.read_bytes()
    assert b'element vertex 3\n' in head and head.endswith(b'\x00' * 72)   # 3 x (x, y, z) zeros
    assert sorted(p.name for p in tmp_path.iterdir()) == ['cloud.ply', 'walls.ply']


def test_walls_ply_normals_match_open3d(tmp_path):
    o3d = pytest.importorskip('open3d')
    lms = make_landmarks()
    path = exports.write_walls_ply(tmp_path / 'walls.ply', lms, MapConfig())
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert mesh.has_vertex_normals()
    ours = np.asarray(mesh.vertex_normals).copy()
    mesh.compute_vertex_normals()                  # open3d's own, from the triangles
    np.testing.assert_allclose(np.abs(ours), np.abs(np.asarray(mesh.vertex_normals)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0)


def test_empty_walls_ply_reopens(tmp_path):
    o3d = pytest.importorskip('open3d')
    lms = make_landmarks()
    none = type(lms)(lms.kind[:0], lms.means[:0], lms.covs[:0], lms.seen[:0], lms.segments[:0],
                     lms.ids[:0])
    path = exports.write_walls_ply(tmp_path / 'walls.ply', none, MapConfig())
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert np.asarray(mesh.triangles).shape[0] == 0


# ---------------------------------------------------------------- atomicity, all products

def test_atomic_write_leaves_no_temp_file_on_failure(tmp_path):
    target = tmp_path / 'map.yaml'
    target.write_text('old\n')
    with pytest.raises(RuntimeError, match='disk on fire'):
        with atomic_open(target, 'w') as fh:
            fh.write('half a ')
            raise RuntimeError('disk on fire')
    assert [p.name for p in tmp_path.iterdir()] == ['map.yaml']
    assert target.read_text() == 'old\n'                       # previous product intact


def test_writer_failure_mid_write_leaves_nothing(tmp_path, monkeypatch):
    lms = make_landmarks()
    def boom(*a, **kw):
        raise ValueError('simulated failure while serialising')
    monkeypatch.setattr(exports.json, 'dump', boom)
    with pytest.raises(ValueError, match='simulated'):
        exports.write_landmarks_geojson(tmp_path / 'landmarks.geojson', lms)
    assert list(tmp_path.iterdir()) == []


def test_unwritable_folder_is_output_error(tmp_path):
    with pytest.raises(OutputError, match=r'missing.*map\.pgm'):
        exports.write_pgm_yaml(tmp_path / 'missing', known_grid(), MapConfig())


def test_write_map_products_writes_enabled_exports(tmp_path):
    res = make_result()
    pts = np.random.default_rng(1).uniform(-5, 5, (300, 2))
    cfg = MapConfig()
    paths = exports.write_map_products(tmp_path, res, known_grid(), cfg, scan_points=pts)
    names = [p.name for p in paths]
    assert names == ['map.pgm', 'map.yaml', 'map.png', 'landmarks.geojson', 'landmarks.csv',
                     'map.dxf', 'cloud.ply', 'walls.ply']
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)
    assert (tmp_path / 'map.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    only = MapConfig(exports=('geojson', 'csv'))
    out2 = tmp_path / 'two'
    out2.mkdir()
    assert [p.name for p in exports.write_map_products(out2, res, known_grid(), only)] == \
        ['landmarks.geojson', 'landmarks.csv']


def test_atomic_files_get_umask_permissions(tmp_path):
    import os
    from stsoslam_offline import atomic
    plain = tmp_path / 'plain.txt'
    plain.write_text('x')
    with atomic_open(tmp_path / 'atomic.txt') as fh:
        fh.write('x')
    assert os.stat(tmp_path / 'atomic.txt').st_mode & 0o777 == \
        os.stat(plain).st_mode & 0o777 == 0o666 & ~atomic._UMASK


def test_geojson_non_finite_values_become_null(tmp_path):
    import dataclasses
    lms = make_landmarks()
    covs = lms.covs.copy()
    covs[3, 0, 0] = np.nan
    means = lms.means.copy()
    means[4] = np.inf
    bad = dataclasses.replace(lms, covs=covs, means=means)
    doc = json.loads(exports.write_landmarks_geojson(tmp_path / 'l.geojson', bad).read_text())
    assert doc['features'][3]['properties']['covariance'][0][0] is None
    assert doc['features'][4]['geometry'] is None


def test_library_writer_failure_mid_write_leaves_no_temp(tmp_path, monkeypatch):
    def fail(*a, **kw):                 # the header is written, then the disk fills
        raise OSError(28, 'No space left on device')
    monkeypatch.setattr(exports, '_dxf_vertices_text', fail)
    res = make_result()
    with pytest.raises(OutputError, match=r'map\.dxf: cannot write output file: No space left'):
        exports.write_dxf(tmp_path / 'map.dxf', res.landmarks, res.trajectory, None, MapConfig())
    assert list(tmp_path.iterdir()) == []


def test_dxf_bulk_layers_equal_ezdxf_entities(tmp_path):
    """The OCCUPIED points and the TRAJECTORY polyline, written as bulk tags, read back in
    ezdxf exactly like entities ezdxf builds itself: same values, unique handles below
    $HANDSEED, no audit errors."""
    ezdxf = pytest.importorskip('ezdxf')
    rng = np.random.default_rng(3)
    res = make_result(300)
    lo = np.where(rng.random((40, 60)) < 0.2, 3.0, -2.0)
    grid = OccupancyGrid(lo, 0.05, np.array([-1.234, 5.678, 0.0]), np.ones((40, 60), bool))
    cfg = MapConfig()
    path = exports.write_dxf(tmp_path / 'map.dxf', res.landmarks, res.trajectory, grid, cfg)
    doc = ezdxf.readfile(path)
    assert not doc.audit().has_errors
    msp = doc.modelspace()
    got = np.array([(e.dxf.location.x, e.dxf.location.y, e.dxf.location.z)
                    for e in msp.query('POINT[layer=="OCCUPIED"]')])
    want = occupied_points(grid, cfg.occupied_thresh)
    assert got.shape == (int((lo > 0).sum()), 3)
    np.testing.assert_array_equal(got[:, :2], want)          # repr round-trips exactly
    assert np.all(got[:, 2] == 0.0)
    (poly,) = msp.query('LWPOLYLINE[layer=="TRAJECTORY"]')
    np.testing.assert_array_equal(np.array(poly.get_points('xy')), res.trajectory.poses[:, :2])
    handles = [int(e.dxf.handle, 16) for e in doc.entitydb.values()]
    assert len(handles) == len(set(handles))
    assert int(doc.header['$HANDSEED'], 16) > max(handles)
    # the same entities built by ezdxf itself, for comparison
    ref = ezdxf.new('R2010')
    ref.layers.add('OCCUPIED')
    for x, y in want[:3]:
        ref.modelspace().add_point((x, y), dxfattribs={'layer': 'OCCUPIED'})
    ref.saveas(tmp_path / 'ref.dxf')
    ref_pts = ezdxf.readfile(tmp_path / 'ref.dxf').modelspace().query('POINT')
    assert [tuple(e.dxf.location) for e in ref_pts] == [tuple(r) for r in got[:3]]


def test_pgm_round_trip_property(tmp_path_factory):
    from hypothesis import given, settings, strategies as st
    from hypothesis.extra.numpy import arrays
    from stsoslam_offline.mapping.occupancy import OCCUPIED, FREE, classify_cells

    @settings(max_examples=25, deadline=None)
    @given(arrays(np.float64, st.tuples(st.integers(1, 12), st.integers(1, 12)),
                  elements=st.floats(-10, 10)),
           st.floats(0.01, 1.0))
    def check(lo, res):
        out = tmp_path_factory.mktemp('pgm')
        grid = OccupancyGrid(lo, res, np.array([1.5, -2.0, 0.0]), None)
        cfg = MapConfig()
        _, yml = exports.write_pgm_yaml(out, grid, cfg)
        meta, occ = read_map_server(yml)
        cls = classify_cells(grid, cfg.occupied_thresh, cfg.free_thresh)
        expect = np.where(cls == OCCUPIED, 100, np.where(cls == FREE, 0, -1))
        np.testing.assert_array_equal(occ, expect)
        assert meta['resolution'] == res
    check()
