"""Map products: PGM/YAML (ROS map_server), PNG, GeoJSON, CSV, DXF, PLY.

Every writer is atomic (``stsoslam_offline.atomic``: temp file in the same folder, then
``os.replace``) and raises ``OutputError`` naming the file when it cannot write.
``write_map_products`` writes whichever of ``cfg.exports`` are enabled.

Frames: everything is in the map (world) frame of the run, metres; the robot starts at
the origin heading along +x unless the front end says otherwise. Landmarks come from
``types.MapLandmarks`` (the best particle's map): lines in Hessian normal form
(rho [m], alpha [rad]) with their observed extent as a world segment, corners as (x, y).
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.config import MapConfig
from stsoslam_offline.errors import OutputError
from stsoslam_offline.atomic import atomic_open, atomic_path
from stsoslam_offline.mapping.occupancy import FREE, OCCUPIED, classify_cells, occupied_points
from stsoslam_offline.types import LandmarkKind, MapLandmarks, OccupancyGrid, SlamResult, Trajectory

F64 = NDArray[np.float64]

# ROS map_saver's trinary pixel values (negate: 0): p = (255 - v) / 255
PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 205
_PGM_UNKNOWN_P = (255 - PGM_UNKNOWN) / 255.0      # 0.19608: free_thresh must stay below it

CSV_COLUMNS = ('id', 'type', 'p1', 'p2', 'cov_11', 'cov_12', 'cov_22', 'seen',
               'x1', 'y1', 'x2', 'y2')


def _kind_name(kind: int) -> str:
    return 'line' if int(kind) == LandmarkKind.LINE else 'corner'


def _json_num(v: float) -> float | None:
    """A float for JSON, None for NaN/inf (JSON has neither)."""
    f = float(v)
    return f if math.isfinite(f) else None


def _finite_segment(seg: F64) -> bool:
    return bool(np.all(np.isfinite(seg)))


# --------------------------------------------------------------------------- PGM + YAML

def grid_to_pgm_pixels(grid: OccupancyGrid, cfg: MapConfig) -> NDArray[np.uint8]:
    """(H, W) uint8 map_server pixels, rows top-down (row 0 = the grid's top row).

    254 free (p < ``cfg.free_thresh``), 0 occupied (p > ``cfg.occupied_thresh``), 205
    unknown (in between, or never observed).
    """
    cls = classify_cells(grid, cfg.occupied_thresh, cfg.free_thresh)
    img = np.full(cls.shape, PGM_UNKNOWN, np.uint8)
    img[cls == FREE] = PGM_FREE
    img[cls == OCCUPIED] = PGM_OCCUPIED
    return img[::-1].copy()      # the grid's row 0 is the bottom; images start at the top


def write_pgm_yaml(out_dir: Path, grid: OccupancyGrid, cfg: MapConfig,
                   stem: str = 'map') -> tuple[Path, Path]:
    """Write ``<stem>.pgm`` (P5, 8 bit) and ``<stem>.yaml`` in the ROS map_server format.

    Returns:
        (pgm path, yaml path).
    """
    out_dir = Path(out_dir)
    pgm, yml = out_dir / f'{stem}.pgm', out_dir / f'{stem}.yaml'
    img = grid_to_pgm_pixels(grid, cfg)
    h, w = img.shape
    header = (f'P5\n# stsoslam-offline occupancy map, {grid.resolution:g} m/cell\n'
              f'{w} {h}\n255\n').encode('ascii')
    with atomic_open(pgm, 'wb') as fh:
        fh.write(header)
        fh.write(img.tobytes())
    # The pixels are trinary, so the YAML thresholds only have to decode 254/205/0 back to
    # free/unknown/occupied: free_thresh must lie below 205's p = 0.196.
    free_yaml = min(float(cfg.free_thresh), math.floor(_PGM_UNKNOWN_P * 1000) / 1000)
    note = ''
    if free_yaml != cfg.free_thresh:
        note = (f'# map.free_thresh = {cfg.free_thresh} classified the cells; the trinary '
                f'pixels need free_thresh < {_PGM_UNKNOWN_P:.4f} to decode 205 as unknown\n')
    x0, y0, yaw = (float(v) for v in grid.origin)
    text = (f'image: {pgm.name}\n'
            f'resolution: {float(grid.resolution)!r}\n'
            f'origin: [{x0!r}, {y0!r}, {yaw!r}]\n'
            f'negate: 0\n'
            f'occupied_thresh: {float(cfg.occupied_thresh)!r}\n'
            f'{note}free_thresh: {free_yaml!r}\n'
            f'mode: trinary\n')
    with atomic_open(yml, 'w') as fh:
        fh.write(text)
    return pgm, yml


# --------------------------------------------------------------------------- GeoJSON + CSV

def landmarks_geojson(lms: MapLandmarks) -> dict:
    """The landmark map as a GeoJSON FeatureCollection (``"units": "m"``, map frame).

    Lines are LineStrings over their observed extent (geometry ``null`` when the extent is
    unknown), corners Points. Properties: ``id``, ``kind`` ('line' | 'corner'), ``rho`` [m]
    and ``alpha`` [rad] or ``x``/``y`` [m], ``covariance`` (2×2 nested list, same units),
    ``seen`` (times associated).
    """
    feats = []
    for i in range(len(lms)):
        kind = _kind_name(lms.kind[i])
        p1, p2 = (_json_num(v) for v in lms.means[i])
        props: dict = {'id': int(lms.ids[i]), 'kind': kind}
        if kind == 'line':
            props.update(rho=p1, alpha=p2)
            seg = lms.segments[i]
            geom = ({'type': 'LineString', 'coordinates': seg.tolist()}
                    if _finite_segment(seg) else None)
        else:
            props.update(x=p1, y=p2)
            geom = ({'type': 'Point', 'coordinates': [p1, p2]}
                    if p1 is not None and p2 is not None else None)
        props['covariance'] = [[_json_num(v) for v in row] for row in np.asarray(lms.covs[i], float)]
        props['seen'] = int(lms.seen[i])
        feats.append({'type': 'Feature', 'id': int(lms.ids[i]), 'geometry': geom,
                      'properties': props})
    return {'type': 'FeatureCollection', 'units': 'm', 'features': feats}


def write_landmarks_geojson(path: Path, lms: MapLandmarks) -> Path:
    """Write ``landmarks_geojson(lms)`` to ``path``."""
    with atomic_open(path, 'w') as fh:
        json.dump(landmarks_geojson(lms), fh, indent=1, allow_nan=False)
        fh.write('\n')
    return Path(path)


def write_landmarks_csv(path: Path, lms: MapLandmarks) -> Path:
    """Write the landmarks as CSV with columns ``CSV_COLUMNS``.

    ``type`` is 'line' or 'corner'; ``p1, p2`` = (rho [m], alpha [rad]) or (x, y) [m];
    ``cov_*`` the 2×2 covariance of (p1, p2); ``x1, y1, x2, y2`` the line's world segment
    (empty when unknown), and for a corner ``x1, y1`` = its position and ``x2, y2`` empty.
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(CSV_COLUMNS)
    fmt = lambda v: repr(float(v))   # noqa: E731  (round-trips exactly)
    for i in range(len(lms)):
        kind = _kind_name(lms.kind[i])
        c = lms.covs[i]
        row = [int(lms.ids[i]), kind, fmt(lms.means[i, 0]), fmt(lms.means[i, 1]),
               fmt(c[0, 0]), fmt(c[0, 1]), fmt(c[1, 1]), int(lms.seen[i])]
        if kind == 'line':
            seg = lms.segments[i]
            row += ([fmt(v) for v in seg.reshape(4)] if _finite_segment(seg) else [''] * 4)
        else:
            row += [fmt(lms.means[i, 0]), fmt(lms.means[i, 1]), '', '']
        w.writerow(row)
    with atomic_open(path, 'w', newline='') as fh:
        fh.write(buf.getvalue())
    return Path(path)


# --------------------------------------------------------------------------- DXF

DXF_LAYERS = {'WALLS': 1, 'CORNERS': 3, 'TRAJECTORY': 5, 'OCCUPIED': 8}   # name -> ACI colour


def write_dxf(path: Path, lms: MapLandmarks, trajectory: Trajectory | None,
              grid: OccupancyGrid | None, cfg: MapConfig) -> Path:
    """Write ``map.dxf`` (R2010, metres) for mine CAD packages.

    Layers: WALLS (one LINE per line landmark with a known extent), CORNERS (a POINT and a
    CIRCLE of radius 2σ — at least 5 cm — per corner), TRAJECTORY (one LWPOLYLINE through
    the estimated poses), OCCUPIED (a POINT at the centre of every occupied grid cell, when
    ``cfg.dxf_occupied``).
    """
    import ezdxf   # heavy-ish; only when a DXF is wanted
    from ezdxf import units

    doc = ezdxf.new('R2010')
    doc.units = units.M
    doc.header['$MEASUREMENT'] = 1           # metric
    for name, colour in DXF_LAYERS.items():
        doc.layers.add(name, color=colour)
    msp = doc.modelspace()
    for i in range(len(lms)):
        if int(lms.kind[i]) == LandmarkKind.LINE:
            seg = lms.segments[i]
            if _finite_segment(seg):
                msp.add_line(tuple(seg[0]), tuple(seg[1]), dxfattribs={'layer': 'WALLS'})
        else:
            x, y = (float(v) for v in lms.means[i])
            sigma = math.sqrt(max(float(np.linalg.eigvalsh(lms.covs[i]).max()), 0.0))
            msp.add_point((x, y), dxfattribs={'layer': 'CORNERS'})
            msp.add_circle((x, y), radius=max(2.0 * sigma, 0.05), dxfattribs={'layer': 'CORNERS'})
    if trajectory is not None and len(trajectory) >= 2:
        msp.add_lwpolyline(trajectory.poses[:, :2].tolist(), dxfattribs={'layer': 'TRAJECTORY'})
    if grid is not None and cfg.dxf_occupied:
        for x, y in occupied_points(grid, cfg.occupied_thresh):
            msp.add_point((float(x), float(y)), dxfattribs={'layer': 'OCCUPIED'})
    with atomic_path(path) as tmp:
        doc.saveas(tmp)
    return Path(path)


# --------------------------------------------------------------------------- PLY (open3d)

def _open3d():
    try:
        import open3d as o3d
    except ImportError as err:        # includes a missing system library (OSError is wrapped)
        raise OutputError(f'PLY export needs open3d, which cannot be imported: {err} '
                          "(install it with 'pip install open3d', or drop 'ply' from "
                          'map.exports)') from err
    except OSError as err:
        raise OutputError(f'PLY export needs open3d, whose shared library cannot load: {err} '
                          "(a system library is missing, e.g. libGL / libgomp; or drop 'ply' "
                          'from map.exports)') from err
    return o3d


def decimate_points(points: F64, max_points: int) -> F64:
    """At most ``max_points`` rows of ``points``, evenly strided (deterministic, no rng)."""
    n = points.shape[0]
    if n <= max_points:
        return points
    return points[np.linspace(0, n - 1, max_points).round().astype(np.int64)]


def write_cloud_ply(path: Path, points_xy: F64, cfg: MapConfig) -> Path:
    """Write all scan points (K, 2) in the map frame as a PLY point cloud at z = 0 [m].

    Decimated (evenly strided) to ``cfg.cloud_max_points``.
    """
    o3d = _open3d()
    pts = decimate_points(np.asarray(points_xy, float).reshape(-1, 2), cfg.cloud_max_points)
    xyz = np.column_stack((pts, np.zeros(pts.shape[0])))     # sensor height 0
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(xyz)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pc, write_ascii=False):
            raise OutputError(f'{path}: open3d could not write the point cloud', path=str(path))
    return Path(path)


def walls_mesh_arrays(lms: MapLandmarks, height_m: float) -> tuple[F64, NDArray[np.int32]]:
    """Vertices (4W, 3) and triangles (2W, 3) of every line landmark with a known extent,
    extruded from z = 0 to ``height_m`` as a vertical quad (two triangles)."""
    segs = [lms.segments[i] for i in range(len(lms))
            if int(lms.kind[i]) == LandmarkKind.LINE and _finite_segment(lms.segments[i])]
    if not segs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    s = np.asarray(segs, float)                                  # (W, 2, 2)
    n = s.shape[0]
    v = np.empty((n, 4, 3))
    v[:, 0, :2], v[:, 1, :2], v[:, 2, :2], v[:, 3, :2] = s[:, 0], s[:, 1], s[:, 1], s[:, 0]
    v[:, :2, 2], v[:, 2:, 2] = 0.0, height_m
    base = (4 * np.arange(n, dtype=np.int32))[:, None, None]
    tri = base + np.array([[0, 1, 2], [0, 2, 3]], np.int32)      # (W, 2, 3)
    return v.reshape(-1, 3), tri.reshape(-1, 3)


def write_walls_ply(path: Path, lms: MapLandmarks, cfg: MapConfig) -> Path:
    """Write the line landmarks extruded to ``cfg.wall_height_m`` as a PLY triangle mesh."""
    o3d = _open3d()
    verts, tris = walls_mesh_arrays(lms, cfg.wall_height_m)
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(verts)
    mesh.triangles = o3d.utility.Vector3iVector(tris)
    if tris.shape[0]:
        mesh.compute_vertex_normals()
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):
            raise OutputError(f'{path}: open3d could not write the wall mesh', path=str(path))
    return Path(path)


# --------------------------------------------------------------------------- all products

def write_map_products(out_dir: Path, result: SlamResult, grid: OccupancyGrid, cfg: MapConfig,
                       scan_points: np.ndarray | None = None, title: str | None = None
                       ) -> list[Path]:
    """Write every product named in ``cfg.exports`` (except 'report') into ``out_dir``.

    Args:
        out_dir: existing output folder.
        result: the run (trajectory, raw odometry, landmarks).
        grid: the occupancy grid (``OccupancyBuilder.grid()``).
        cfg: the ``map`` config section.
        scan_points: (K, 2) all scan points in the map frame for ``cloud.ply``
            (``occupancy.scan_points_world``); without them ``cloud.ply`` is skipped.
        title: headline of ``map.png`` (default: 'stsoslam-offline map').
    Returns:
        The paths written, in this order: map.pgm, map.yaml, map.png, landmarks.geojson,
        landmarks.csv, map.dxf, cloud.ply, walls.ply (those enabled).
    Raises:
        OutputError: a product cannot be written (names the file and why).
    """
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise OutputError(f'{out_dir}: output folder does not exist', path=str(out_dir))
    ex = set(cfg.exports)
    written: list[Path] = []
    if 'pgm' in ex:
        written += list(write_pgm_yaml(out_dir, grid, cfg))
    if 'png' in ex and cfg.render_png:
        from stsoslam_offline.plotting import plot_map
        written.append(plot_map(out_dir / 'map.png', grid, result, cfg, title=title))
    if 'geojson' in ex:
        written.append(write_landmarks_geojson(out_dir / 'landmarks.geojson', result.landmarks))
    if 'csv' in ex:
        written.append(write_landmarks_csv(out_dir / 'landmarks.csv', result.landmarks))
    if 'dxf' in ex:
        written.append(write_dxf(out_dir / 'map.dxf', result.landmarks, result.trajectory,
                                 grid, cfg))
    if 'ply' in ex:
        if scan_points is not None:
            written.append(write_cloud_ply(out_dir / 'cloud.ply', scan_points, cfg))
        written.append(write_walls_ply(out_dir / 'walls.ply', result.landmarks, cfg))
    return written
