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
from stsoslam_offline.mapping.occupancy import (FREE, OCCUPIED, classify_cells, occupied_mask,
                                                occupied_points)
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
_DXF_CHUNK = 50_000            # bulk entities formatted per write


def _dxf_points_text(xy: F64, handles: NDArray[np.int64], owner: str, layer: str) -> str:
    """DXF tag text of one POINT entity per row of ``xy`` (K, 2) [m], the tags ezdxf writes
    for R2010 (handle, owner, AcDbEntity, layer, AcDbPoint, location at z = 0)."""
    head = f'\n330\n{owner}\n100\nAcDbEntity\n  8\n{layer}\n100\nAcDbPoint\n 10\n'
    return ''.join(f'  0\nPOINT\n  5\n{h:X}{head}{x!r}\n 20\n{y!r}\n 30\n0.0\n'
                   for h, (x, y) in zip(handles.tolist(), xy.tolist()))


def _dxf_lwpolyline_head(handle: int, owner: str, layer: str, n: int) -> str:
    return (f'  0\nLWPOLYLINE\n  5\n{handle:X}\n330\n{owner}\n100\nAcDbEntity\n  8\n{layer}\n'
            f'100\nAcDbPolyline\n 90\n{n}\n 70\n0\n')


def _dxf_vertices_text(xy: F64) -> str:
    return ''.join(f' 10\n{x!r}\n 20\n{y!r}\n' for x, y in xy.tolist())


def write_dxf(path: Path, lms: MapLandmarks, trajectory: Trajectory | None,
              grid: OccupancyGrid | None, cfg: MapConfig) -> Path:
    """Write ``map.dxf`` (R2010, metres) for mine CAD packages.

    Layers: WALLS (one LINE per line landmark with a known extent), CORNERS (a POINT and a
    CIRCLE of radius 2σ — at least 5 cm — per corner), TRAJECTORY (one LWPOLYLINE through
    the estimated poses), OCCUPIED (a POINT at the centre of every occupied grid cell, when
    ``cfg.dxf_occupied``).

    The landmark layers are built with ezdxf. The two layers whose size follows the log and
    the grid — the trajectory's vertices and the occupied cells — are written as DXF tags
    straight into the ENTITIES section, formatted in bulk from the arrays, with handles
    reserved from ezdxf's handle generator (so ``$HANDSEED`` stays above every handle and
    ezdxf reads the file back as if it had written them itself); building one ezdxf entity
    per cell cost ~0.1 ms each and their Python objects held the memory.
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
    traj = None
    if trajectory is not None and len(trajectory) >= 2:
        traj = np.asarray(trajectory.poses[:, :2], float)
    occ = (occupied_points(grid, cfg.occupied_thresh) if grid is not None and cfg.dxf_occupied
           else np.zeros((0, 2)))
    owner = msp.layout_key                     # the model space's BLOCK_RECORD handle
    handles = doc.entitydb.handles
    first = int(str(handles), 16)
    n_bulk = (traj is not None) + occ.shape[0]
    handles.reset('%X' % (first + n_bulk))     # ezdxf's own handles continue after ours
    text = io.StringIO()
    doc.write(text)
    text = text.getvalue()
    start = text.index('  2\nENTITIES\n')
    end = text.index('  0\nENDSEC\n', start)
    with atomic_open(path, 'w', newline='\n') as fh:
        fh.write(text[:end])
        h = first
        if traj is not None:
            fh.write(_dxf_lwpolyline_head(h, owner, 'TRAJECTORY', traj.shape[0]))
            for a in range(0, traj.shape[0], _DXF_CHUNK):
                fh.write(_dxf_vertices_text(traj[a:a + _DXF_CHUNK]))
            h += 1
        for a in range(0, occ.shape[0], _DXF_CHUNK):
            part = occ[a:a + _DXF_CHUNK]
            fh.write(_dxf_points_text(part, np.arange(h + a, h + a + part.shape[0]), owner,
                                      'OCCUPIED'))
        fh.write(text[end:])
    return Path(path)


# --------------------------------------------------------------------------- PLY

def _write_ply(path: Path, vertices: np.ndarray, faces: NDArray[np.uint32] | None = None,
               block_rows: int = 1 << 20, count: int | None = None, blocks=None) -> Path:
    """Write a binary little-endian PLY (the layout open3d writes) with numpy, no open3d.

    Args:
        path: file to write (atomically).
        vertices: structured array of the vertex properties (little-endian float64 fields,
            e.g. x, y, z or x, y, z, nx, ny, nz).
        faces: (F, 3) triangle vertex indices, or None for a point cloud.
        block_rows: rows written per ``tofile`` call (bounded temporary memory).
        count, blocks: instead of ``vertices`` (then only its dtype is used), ``count`` rows
            arriving as structured arrays from the iterable ``blocks``.
    """
    names = {'<f8': 'double', '<f4': 'float', '<u4': 'uint'}
    props = ''.join(f'property {names[vertices.dtype[n].str]} {n}\n' for n in vertices.dtype.names)
    header = ('ply\nformat binary_little_endian 1.0\ncomment Created by stsoslam-offline\n'
              f'element vertex {vertices.shape[0] if count is None else count}\n{props}')
    if faces is not None:
        header += f'element face {faces.shape[0]}\nproperty list uchar uint vertex_indices\n'
    header += 'end_header\n'
    with atomic_open(path, 'wb') as fh:
        fh.write(header.encode('ascii'))
        if blocks is not None:
            written = 0
            for b in blocks:
                fh.write(b.astype(vertices.dtype, copy=False).tobytes())
                written += b.shape[0]
            if written != count:
                raise ValueError(f'{path}: {written} vertex rows for a header of {count}')
        for a in range(0, vertices.shape[0], block_rows):
            fh.write(vertices[a:a + block_rows].tobytes())
        if faces is not None and faces.shape[0]:
            rec = np.empty(faces.shape[0], dtype=[('n', 'u1'), ('v', '<u4', (3,))])
            rec['n'] = 3
            rec['v'] = faces
            fh.write(rec.tobytes())
    return Path(path)


def decimate_points(points: F64, max_points: int) -> F64:
    """At most ``max_points`` rows of ``points``, evenly strided (deterministic, no rng)."""
    n = points.shape[0]
    if n <= max_points:
        return points
    return points[np.linspace(0, n - 1, max_points).round().astype(np.int64)]


_CLOUD_BLOCK = 1 << 16          # cloud.ply rows built and written at a time


def write_cloud_ply(path: Path, points_xy: F64, cfg: MapConfig) -> Path:
    """Write scan points (K, 2) in the map frame as a PLY point cloud at z = 0 [m]
    (binary, x/y/z as float64; opens in open3d, CloudCompare, MeshLab).

    The points normally come voxel-filtered from ``mapping.cloud.PointCloudAccumulator``;
    more than ``cfg.cloud_max_points`` are thinned here (evenly strided). The vertex rows
    are built block by block (``_CLOUD_BLOCK`` rows), never as one K-row array.

    With ``cfg.cloud_counts`` the points are (K, 3), x, y and the returns behind each voxel
    centroid (``RenderPass.finish``), written as a ``uint count`` vertex property after x/y/z
    (viewers ignore it; ``evaluation.floorplan`` weights the wall-surface estimate by it).
    Without it the file is what it always was (x, y, z only).
    """
    arr = np.asarray(points_xy, float)
    if arr.ndim == 2 and arr.shape[1] == 3:           # x, y, count (RenderPass with counts)
        with_counts = bool(cfg.cloud_counts)
        arr = arr if with_counts else arr[:, :2]
    else:
        with_counts = False
        arr = arr.reshape(-1, 2)
    pts = decimate_points(arr, cfg.cloud_max_points)
    fields = [('x', '<f8'), ('y', '<f8'), ('z', '<f8')]                # sensor height 0
    dtype = np.dtype(fields + [('count', '<u4')] if with_counts else fields)

    def blocks():
        for a in range(0, pts.shape[0], _CLOUD_BLOCK):
            part = pts[a:a + _CLOUD_BLOCK]
            v = np.zeros(part.shape[0], dtype=dtype)
            v['x'], v['y'] = part[:, 0], part[:, 1]
            if with_counts:
                v['count'] = np.rint(part[:, 2]).astype(np.uint32)
            yield v

    return _write_ply(path, np.zeros(0, dtype), count=pts.shape[0], blocks=blocks())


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
    """Write the line landmarks extruded to ``cfg.wall_height_m`` as a PLY triangle mesh
    (binary; vertex normals: every quad's horizontal unit normal, (dy, -dx, 0) / length)."""
    verts, tris = walls_mesh_arrays(lms, cfg.wall_height_m)
    v = np.zeros(verts.shape[0], dtype=[(n, '<f8') for n in ('x', 'y', 'z', 'nx', 'ny', 'nz')])
    v['x'], v['y'], v['z'] = verts[:, 0], verts[:, 1], verts[:, 2]
    if verts.shape[0]:
        q = verts.reshape(-1, 4, 3)
        d = q[:, 1, :2] - q[:, 0, :2]                              # (W, 2) along the wall
        length = np.hypot(d[:, 0], d[:, 1])
        with np.errstate(invalid='ignore', divide='ignore'):
            nrm = np.where(length[:, None] > 0, np.column_stack((d[:, 1], -d[:, 0])) /
                           length[:, None], 0.0)
        v['nx'], v['ny'] = np.repeat(nrm[:, 0], 4), np.repeat(nrm[:, 1], 4)
    return _write_ply(path, v, tris.astype(np.uint32))


# --------------------------------------------------------------------------- all products

def release_free_memory() -> None:
    """Collect garbage and hand freed heap pages back to the OS (glibc ``malloc_trim``).

    Between the stages of a run and between big products: numpy arrays below glibc's
    (adaptive) mmap threshold, the grid's tiles, matplotlib's and ezdxf's many objects are
    freed into the heap, which glibc keeps mapped; later large arrays are fresh mmaps, so
    without the trim the two add up in the peak RSS. A no-op where ``malloc_trim`` does
    not exist (not glibc).
    """
    import ctypes
    import ctypes.util
    import gc

    gc.collect()
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            _MALLOC_TRIM = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6').malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM = None


def write_map_products(out_dir: Path, result: SlamResult, grid: OccupancyGrid, cfg: MapConfig,
                       scan_points: np.ndarray | None = None, title: str | None = None,
                       stats_out: dict | None = None, png_elsewhere: bool = False,
                       cloud_elsewhere: bool = False) -> list[Path]:
    """Write every product named in ``cfg.exports`` (except 'report') into ``out_dir``.

    Args:
        out_dir: existing output folder.
        result: the run (trajectory, raw odometry, landmarks).
        grid: the occupancy grid (``OccupancyBuilder.grid()``).
        cfg: the ``map`` config section.
        scan_points: (K, 2) scan points in the map frame for ``cloud.ply`` (voxel-filtered
            by ``mapping.cloud.PointCloudAccumulator``); without them ``cloud.ply`` is skipped.
        title: headline of ``map.png`` (default: 'stsoslam-offline map').
        stats_out: if given, receives what run.json records about the products
            (``png_cells_per_pixel``, ``dxf_occupied_points``, ``cloud_points_written``).
        png_elsewhere: ``map.png`` is drawn by someone else (``mapjob``'s plot helper
            process): skip it here.
        cloud_elsewhere: ``cloud.ply`` is written by someone else (the same helper, from the
            cloud it rendered): skip it here (``walls.ply`` is still written).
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
    if 'png' in ex and cfg.render_png and not png_elsewhere:
        from stsoslam_offline.plotting import plot_map
        written.append(plot_map(out_dir / 'map.png', grid, result, cfg, title=title,
                                stats_out=stats_out))
        release_free_memory()    # matplotlib's drawing temporaries: fragmented heap
    if 'geojson' in ex:
        written.append(write_landmarks_geojson(out_dir / 'landmarks.geojson', result.landmarks))
    if 'csv' in ex:
        written.append(write_landmarks_csv(out_dir / 'landmarks.csv', result.landmarks))
    if 'dxf' in ex:
        written.append(write_dxf(out_dir / 'map.dxf', result.landmarks, result.trajectory,
                                 grid, cfg))
        if stats_out is not None and cfg.dxf_occupied:
            stats_out['dxf_occupied_points'] = int(occupied_mask(grid, cfg.occupied_thresh).sum())
        release_free_memory()    # ezdxf's entity objects
    if 'ply' in ex:
        if scan_points is not None and not cloud_elsewhere:
            written.append(write_cloud_ply(out_dir / 'cloud.ply', scan_points, cfg))
            if stats_out is not None:
                stats_out['cloud_points_written'] = int(min(len(scan_points), cfg.cloud_max_points))
        written.append(write_walls_ply(out_dir / 'walls.ply', result.landmarks, cfg))
    return written
