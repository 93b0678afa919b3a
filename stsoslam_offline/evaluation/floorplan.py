"""Floor plans (GeoJSON, /work/shared/FLOORPLAN.md) and surveyed-distance checks of a built map.

A check reproduces the paper's Table 1 (section 5: eight surveyed spans A–H measured in the
built map): the map is brought into the plan's frame (start pose and/or a global search, then a
robust rigid registration, see :mod:`stsoslam_offline.evaluation.registration`), and each surveyed
span is then *measured in the map itself*: along the span's line (mapped into the map frame), the
wall surface nearest each end is located within a search window from the map's own evidence, and
the distance between the two located surfaces is the measured length. The registration only says
where to look.

Wall-surface location (the documented choice, tested in tests/evaluation/test_floorplan.py):

1. Evidence = occupied cell centres of the occupancy grid (primary, it is what a surveyor sees
   in the drawing); when the grid has no evidence at an end, intersections of the span's line with
   the map's line-landmark segments are used instead (``source`` says which).
2. Grid: the occupied points within a lateral band (± ``band_m``, default one cell) of the span's
   line and within ± ``window_m`` (default 1 m, at most 45 % of the span) along it around the
   expected end are candidates. Optionally (``min_neighbours`` > 0, default 0 = off) a candidate
   must be part of a wall: at least that many occupied cells among its 8 grid neighbours, so
   an isolated cell (a stray return, a few beams of a pass mapped elsewhere) cannot take an end
   the real wall layer a few cells further out should have. Measured on the simulated mine it
   removed two such picks (seed 10 span D, seed 5 span F), but it also rejected a real, sparsely
   seen wall on the corridor sample (span G +25 -> +40 mm); the effect of such rules is within
   their own choice (benchmarks/floorplan/FINDINGS.md, session 5), so it is not the default.
   The candidate nearest the expected end picks the wall; the points of that wall layer
   (within 1.5 cells along the line of that candidate) are fitted with
   ``s = s0 + k * l`` (along-line position ``s`` against lateral offset ``l``) so an oblique wall
   gives a sub-cell position ``s0`` of the layer's centre on the line itself. The surface is then
   taken ``surface_offset_cells`` (default 0.25 cell) from that centre towards the span's inside:
   in a ray-cast occupancy grid the cell holding a surface ends up occupied mostly when the surface
   lies in its inner part (when it lies in the outer part, beams pass through the cell and the
   next one becomes the first occupied), so the surface sits on average a quarter cell inside the
   first occupied cell's centre. Measured on this project's own grids built from true poses
   (tests/evaluation/test_floorplan.py::test_true_pose_grid_is_unbiased) this removes a +25 mm
   per-span bias at 5 cm cells; on a map whose walls are rasterised lines the estimate is then
   a quarter cell short at each end, still within one cell.
2b. Surface from the scan returns (``surface_points``; on a run folder ``cloud.ply``, the
   default of :func:`check_run_folder`): the grid still picks the wall layer as in step 2 (the
   candidate nearest the expected end, FLOORPLAN.md's rule), and the returns then place the
   surface inside it: the centre of the returns' density along the line, found by a weighted
   mean shift with a flat window of ± ``surface_window_m`` (default 0.075 m) started at the
   layer's centre, fitting ``s = s0 + k l`` for an oblique wall (:func:`_refine_on_hits`).
   Why: range noise is symmetric about the surface and so is the density of the returns, but
   the occupied layer of a log-odds grid grows outwards (cells behind a surface collect hits and
   few misses; cells in front of it are cleared), so the quarter-cell rule of step 2 is biased by
   an amount that depends on the noise (session 5: +17–22 mm per span in the simulated mine at
   σ = 3 cm, −8 mm in the office at 1 cm). The returns are voxel centroids (``map.cloud_voxel_m``,
   2 cm); with ``map.cloud_counts`` the file carries the returns behind each centroid and the
   centre is their weighted mean (exactly the mean of the raw returns in the window); without
   the counts every centroid weighs one (still symmetric, noisier). Where fewer than 3 returns
   lie in the window, or the centre wanders more than two cells from the layer, the end keeps
   the grid rule (source ``grid``); the report says which evidence placed the surfaces.
3. A check with no evidence at an end is reported with ``found = False``, never dropped.

Summary statistics are over found checks: RMSE, MAE, largest |error|, mean (bias) error, the
least-squares scale ``s = Σ m·t / Σ t²`` (measured m, surveyed t) and the RMSE after removing that
scale — so a calibration error (all errors positive, growing with length, as in Table 1) can be
told apart from a mapping error.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.geometry import compose, inverse, transform_points, wrap_angle
from stsoslam_offline.types import OccupancyGrid

F64 = NDArray[np.float64]

DEFAULT_TOLERANCE_MM = 50.0
DEFAULT_WINDOW_M = 1.0
DEFAULT_SURFACE_OFFSET_CELLS = 0.25
DEFAULT_MIN_NEIGHBOURS = 0           # off: measured, not kept (module docstring, step 2)
DEFAULT_SURFACE_WINDOW_M = 0.075     # returns' window about the surface, ± m (step 2b)
DEFAULT_SURFACE = 'cloud'            # check_run_folder: cloud.ply places the surfaces (step 2b)
KINDS = ('wall', 'distance', 'point', 'start')


# --------------------------------------------------------------------------- plan types

@dataclass(frozen=True)
class SurveySpan:
    """One surveyed span (``kind: distance``): both ends lie on wall surfaces (plan frame, m)."""
    name: str
    a: F64                        # (2,) first end [m]
    b: F64                        # (2,) second end [m]
    surveyed_mm: float
    tolerance_mm: float | None = None
    feature_index: int = -1

    @property
    def length_m(self) -> float:
        return float(np.hypot(*(self.b - self.a)))


@dataclass(frozen=True)
class FloorPlan:
    """A parsed floor plan; wall segments and spans in the plan's metric frame."""
    walls: F64                                    # (K, 2, 2) wall segments [m]
    spans: tuple[SurveySpan, ...]
    points: dict[str, F64] = field(default_factory=dict)   # named survey points (2,)
    start: F64 | None = None                      # (3,) robot pose at the first scan, or None
    path: str = '<memory>'


# --------------------------------------------------------------------------- parsing

def _where(path: str, index: int | None, name: str | None = None) -> str:
    if index is None:
        return f'{path}'
    s = f'{path}: feature #{index}'
    if name is not None:
        s += f" ('{name}')"
    return s


def _position(value: Any, where: str) -> F64:
    if (not isinstance(value, (list, tuple)) or len(value) < 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value[:2])):
        raise EvaluationError(f'{where}: position {value!r} is not a pair of numbers')
    p = np.array([float(value[0]), float(value[1])])
    if not np.all(np.isfinite(p)):
        raise EvaluationError(f'{where}: position {value!r} is not finite')
    return p


def _line(coords: Any, where: str) -> F64:
    if not isinstance(coords, (list, tuple)) or len(coords) < 2:
        raise EvaluationError(f'{where}: a line needs at least two positions, got {coords!r}')
    return np.stack([_position(c, where) for c in coords])


def _wall_segments(geom: dict, where: str) -> F64:
    gtype = geom.get('type')
    coords = geom.get('coordinates')
    if gtype == 'LineString':
        lines = [_line(coords, where)]
    elif gtype == 'MultiLineString':
        if not isinstance(coords, list):
            raise EvaluationError(f'{where}: MultiLineString coordinates must be a list')
        lines = [_line(c, where) for c in coords]
    elif gtype == 'Polygon':
        if not isinstance(coords, list):
            raise EvaluationError(f'{where}: Polygon coordinates must be a list of rings')
        lines = []
        for ring in coords:
            pts = _line(ring, where)
            if not np.allclose(pts[0], pts[-1]):
                pts = np.vstack([pts, pts[:1]])
            lines.append(pts)
    else:
        raise EvaluationError(f"{where}: a wall needs a LineString, MultiLineString or Polygon, "
                              f"got {gtype!r}")
    segs = [np.stack([ln[:-1], ln[1:]], axis=1) for ln in lines]
    out = np.concatenate(segs, axis=0) if segs else np.zeros((0, 2, 2))
    return out[np.hypot(*(out[:, 1] - out[:, 0]).T) > 0]


def _number(props: dict, key: str, where: str, required: bool) -> float | None:
    if key not in props or props[key] is None:
        if required:
            raise EvaluationError(f"{where}: missing '{key}'")
        return None
    v = props[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise EvaluationError(f"{where}: '{key}' must be a number, got {v!r}")
    return float(v)


def floorplan_from_dict(data: Any, path: str = '<memory>') -> FloorPlan:
    """Validate a GeoJSON FeatureCollection (FLOORPLAN.md) and build a :class:`FloorPlan`.

    Raises:
        EvaluationError: naming ``path``, the feature index and (for spans) the name.
    """
    if not isinstance(data, dict) or data.get('type') != 'FeatureCollection':
        raise EvaluationError(f'{path}: a floor plan must be a GeoJSON FeatureCollection')
    if 'units' not in data:
        raise EvaluationError(f'{path}: missing top-level "units" (floor plans must say "units": "m")')
    if data['units'] != 'm':
        raise EvaluationError(f'{path}: units {data["units"]!r} are not supported; '
                              'floor plans must be in metres ("units": "m")')
    feats = data.get('features')
    if not isinstance(feats, list):
        raise EvaluationError(f'{path}: "features" must be a list')
    walls: list[F64] = []
    spans: list[SurveySpan] = []
    points: dict[str, F64] = {}
    start: F64 | None = None
    names: dict[str, int] = {}
    for i, feat in enumerate(feats):
        if not isinstance(feat, dict):
            raise EvaluationError(f'{_where(path, i)}: not a GeoJSON Feature')
        props = feat.get('properties') or {}
        geom = feat.get('geometry')
        if not isinstance(props, dict):
            raise EvaluationError(f'{_where(path, i)}: "properties" must be an object')
        kind = props.get('kind')
        name = props.get('name')
        where = _where(path, i, name if isinstance(name, str) else None)
        if kind not in KINDS:
            raise EvaluationError(f"{where}: unknown kind {kind!r}; expected one of "
                                  + ', '.join(repr(k) for k in KINDS))
        if not isinstance(geom, dict):
            raise EvaluationError(f'{where}: missing geometry')
        if kind == 'wall':
            walls.append(_wall_segments(geom, where))
        elif kind == 'distance':
            if not isinstance(name, str) or not name:
                raise EvaluationError(f"{where}: a distance needs a non-empty 'name'")
            if name in names:
                raise EvaluationError(f"{where}: duplicate name '{name}' "
                                      f'(also feature #{names[name]})')
            names[name] = i
            coords = geom.get('coordinates')
            if geom.get('type') != 'LineString' or not isinstance(coords, list) or len(coords) != 2:
                n = len(coords) if isinstance(coords, list) else 'no'
                raise EvaluationError(f'{where}: a distance must be a LineString of exactly two '
                                      f'positions, got {geom.get("type")} with {n} positions')
            a, b = _position(coords[0], where), _position(coords[1], where)
            if np.allclose(a, b):
                raise EvaluationError(f'{where}: the two ends of a distance coincide')
            surveyed = _number(props, 'surveyed_mm', where, True)
            if surveyed <= 0:
                raise EvaluationError(f"{where}: 'surveyed_mm' must be positive, got {surveyed}")
            tol = _number(props, 'tolerance_mm', where, False)
            if tol is not None and tol <= 0:
                raise EvaluationError(f"{where}: 'tolerance_mm' must be positive, got {tol}")
            spans.append(SurveySpan(name, a, b, surveyed, tol, i))
        elif kind == 'point':
            if geom.get('type') != 'Point':
                raise EvaluationError(f'{where}: a point must be a Point geometry')
            key = name if isinstance(name, str) and name else f'#{i}'
            points[key] = _position(geom.get('coordinates'), where)
        else:  # start
            if start is not None:
                raise EvaluationError(f'{where}: more than one start pose')
            if geom.get('type') != 'Point':
                raise EvaluationError(f'{where}: a start pose must be a Point geometry')
            p = _position(geom.get('coordinates'), where)
            heading = _number(props, 'heading_deg', where, True)
            start = np.array([p[0], p[1], float(wrap_angle(math.radians(heading)))])
    all_walls = np.concatenate(walls, axis=0) if walls else np.zeros((0, 2, 2))
    if all_walls.shape[0] == 0:
        raise EvaluationError(f'{path}: the floor plan has no walls')
    return FloorPlan(all_walls, tuple(spans), points, start, path)


def parse_floorplan(path: str | os.PathLike) -> FloorPlan:
    """Read and validate a floor-plan GeoJSON file.

    Raises:
        EvaluationError: unreadable file, invalid JSON (with line and column) or a malformed plan.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding='utf-8')
    except OSError as err:
        raise EvaluationError(f'{p}: cannot read floor plan: {err.strerror or err}', path=str(p)) from err
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise EvaluationError(f'{p}:{err.lineno}:{err.colno}: invalid JSON: {err.msg}',
                              path=str(p), line=err.lineno) from err
    return floorplan_from_dict(data, str(p))


load_floorplan = parse_floorplan


def floorplan_to_geojson(walls: Sequence[F64] | F64, spans: Sequence[SurveySpan],
                         start: F64 | None = None, points: dict[str, F64] | None = None,
                         wall_polylines: Sequence[F64] | None = None) -> dict:
    """A FLOORPLAN.md FeatureCollection.

    Args:
        walls: (K, 2, 2) wall segments (each written as a 2-point LineString), ignored when
            ``wall_polylines`` is given.
        spans: surveyed spans.
        start: (3,) start pose [m, m, rad] or None.
        wall_polylines: optional list of (n_i, 2) polylines (closed ones are written as Polygons).
    """
    feats: list[dict] = []
    if wall_polylines is not None:
        for pl in wall_polylines:
            pl = np.asarray(pl, float)
            coords = [[round(float(x), 4), round(float(y), 4)] for x, y in pl]
            if len(pl) >= 4 and np.allclose(pl[0], pl[-1]):
                geom = {'type': 'Polygon', 'coordinates': [coords]}
            else:
                geom = {'type': 'LineString', 'coordinates': coords}
            feats.append({'type': 'Feature', 'properties': {'kind': 'wall'}, 'geometry': geom})
    else:
        for seg in np.asarray(walls, float):
            feats.append({'type': 'Feature', 'properties': {'kind': 'wall'},
                          'geometry': {'type': 'LineString',
                                       'coordinates': [[round(float(x), 4), round(float(y), 4)]
                                                       for x, y in seg]}})
    for sp in spans:
        props: dict[str, Any] = {'kind': 'distance', 'name': sp.name,
                                 'surveyed_mm': round(float(sp.surveyed_mm), 1)}
        if sp.tolerance_mm is not None:
            props['tolerance_mm'] = sp.tolerance_mm
        feats.append({'type': 'Feature', 'properties': props,
                      'geometry': {'type': 'LineString',
                                   'coordinates': [[round(float(v), 4) for v in sp.a],
                                                   [round(float(v), 4) for v in sp.b]]}})
    for name, p in (points or {}).items():
        feats.append({'type': 'Feature', 'properties': {'kind': 'point', 'name': name},
                      'geometry': {'type': 'Point', 'coordinates': [float(p[0]), float(p[1])]}})
    if start is not None:
        feats.append({'type': 'Feature',
                      'properties': {'kind': 'start',
                                     'heading_deg': round(math.degrees(float(start[2])), 6)},
                      'geometry': {'type': 'Point',
                                   'coordinates': [round(float(start[0]), 4),
                                                   round(float(start[1]), 4)]}})
    return {'type': 'FeatureCollection', 'units': 'm', 'features': feats}


# --------------------------------------------------------------------------- report types

@dataclass(frozen=True)
class CheckResult:
    """One surveyed span measured in the map."""
    name: str
    surveyed_mm: float
    measured_mm: float | None          # None when a wall was not found
    error_mm: float | None             # signed: measured - surveyed
    relative_error: float | None       # error / surveyed
    tolerance_mm: float
    passed: bool
    found: bool
    source: str                        # 'grid', 'lines', 'grid+lines' or '' when not found
    ends_map: F64                      # (2, 2) located wall points in the MAP frame (NaN if not found)
    ends_plan: F64                     # (2, 2) the same in the plan frame
    note: str = ''

    def to_dict(self) -> dict:
        def r(v: float | None, nd: int = 1) -> float | None:
            return None if v is None else round(float(v), nd)
        return {'name': self.name, 'surveyed_mm': r(self.surveyed_mm), 'measured_mm': r(self.measured_mm),
                'error_mm': r(self.error_mm), 'relative_error': r(self.relative_error, 6),
                'tolerance_mm': r(self.tolerance_mm), 'passed': self.passed, 'found': self.found,
                'source': self.source, 'note': self.note,
                'ends_map': None if not self.found else np.round(self.ends_map, 4).tolist(),
                'ends_plan': None if not self.found else np.round(self.ends_plan, 4).tolist()}


@dataclass(frozen=True)
class CheckReport:
    """All checks of one map against one plan, with summary statistics over found checks [mm]."""
    checks: tuple[CheckResult, ...]
    rmse_mm: float | None
    mae_mm: float | None
    max_abs_error_mm: float | None
    mean_error_mm: float | None
    scale: float | None                 # least-squares measured / surveyed
    rmse_scale_removed_mm: float | None
    found: int
    total: int
    passed: int
    transform: F64                      # (3,) pose of the map frame in the plan frame
    registration: dict
    plan_path: str = '<memory>'
    plan: FloorPlan | None = field(default=None, repr=False, compare=False)        # for the writers
    grid: OccupancyGrid | None = field(default=None, repr=False, compare=False)    # for the overlay
    surface_evidence: str = ''          # what placed the wall surfaces (run folders: which file)

    def to_dict(self) -> dict:
        def r(v: float | None, nd: int = 2) -> float | None:
            return None if v is None else round(float(v), nd)
        return {'plan': self.plan_path, 'total': self.total, 'found': self.found, 'passed': self.passed,
                'rmse_mm': r(self.rmse_mm), 'mae_mm': r(self.mae_mm),
                'max_abs_error_mm': r(self.max_abs_error_mm), 'mean_error_mm': r(self.mean_error_mm),
                'scale': r(self.scale, 6), 'rmse_scale_removed_mm': r(self.rmse_scale_removed_mm),
                'transform_map_to_plan': {'x_m': round(float(self.transform[0]), 4),
                                          'y_m': round(float(self.transform[1]), 4),
                                          'theta_deg': round(math.degrees(float(self.transform[2])), 4)},
                'registration': self.registration, 'surface_evidence': self.surface_evidence,
                'checks': [c.to_dict() for c in self.checks]}


def summarise(results: Sequence[CheckResult]) -> dict:
    """Summary statistics over found checks (None when no check was found)."""
    found = [c for c in results if c.found]
    out: dict[str, Any] = {'found': len(found), 'total': len(results),
                           'passed': sum(c.passed for c in results)}
    if not found:
        out.update(rmse_mm=None, mae_mm=None, max_abs_error_mm=None, mean_error_mm=None,
                   scale=None, rmse_scale_removed_mm=None)
        return out
    m = np.array([c.measured_mm for c in found])
    t = np.array([c.surveyed_mm for c in found])
    e = m - t
    s = float(np.dot(m, t) / np.dot(t, t))
    out.update(rmse_mm=float(np.sqrt(np.mean(e ** 2))), mae_mm=float(np.mean(np.abs(e))),
               max_abs_error_mm=float(np.max(np.abs(e))), mean_error_mm=float(np.mean(e)),
               scale=s, rmse_scale_removed_mm=float(np.sqrt(np.mean((m / s - t) ** 2))))
    return out


# --------------------------------------------------------------------------- measuring

def _estimate_resolution(points: F64) -> float:
    """Median nearest-neighbour spacing of occupied cell centres (= the grid resolution)."""
    from scipy.spatial import cKDTree
    if points.shape[0] < 2:
        return 0.05
    sample = points[:: max(1, points.shape[0] // 2000)]
    d, _ = cKDTree(points).query(sample, k=2)
    d = d[:, 1]
    d = d[np.isfinite(d) & (d > 1e-9)]
    return float(np.median(d)) if d.size else 0.05


def _wall_support(pts: F64, res: float) -> NDArray[np.int64]:
    """(N,) number of other occupied cells among each cell's 8 grid neighbours.

    ``pts`` are cell centres of one grid (any orientation of its axes): neighbours are the
    centres within 1.5 cells (the 4 edge neighbours at 1 cell, the 4 corner ones at √2 cells).
    """
    from scipy.spatial import cKDTree
    if pts.shape[0] < 2:
        return np.zeros(pts.shape[0], np.int64)
    tree = cKDTree(pts)
    counts = tree.query_ball_point(pts, r=1.5 * res, return_length=True)
    return np.asarray(counts, np.int64) - 1


def _locate_on_grid(pts: F64, origin: F64, u: F64, n: F64, s_expect: float, lo: float, hi: float,
                    band: float, res: float, min_neighbours: int = 0) -> float | None:
    """Along-line position of the wall surface nearest ``s_expect`` from occupied points.

    The same as :func:`_grid_layer`'s first value (its arguments and rule).
    """
    got = _grid_layer(pts, origin, u, n, s_expect, lo, hi, band, res, min_neighbours)
    return None if got is None else got[0]


def _grid_layer(pts: F64, origin: F64, u: F64, n: F64, s_expect: float, lo: float, hi: float,
                band: float, res: float, min_neighbours: int = 0
                ) -> tuple[float, float, float] | None:
    """The wall layer nearest ``s_expect`` among occupied points: its position and extent.

    Args:
        pts: (N, 2) occupied cell centres (map frame).
        origin, u, n: the line's origin, unit direction and unit normal (map frame).
        s_expect: expected along-line position of the end [m]; candidates in [lo, hi].
        band: lateral half-width [m]; res: cell size [m].
        min_neighbours: a candidate cell must have at least this many occupied cells among its 8
            grid neighbours (counted over all of ``pts``, not only the band): a wall surface is a
            connected run of cells, an isolated cell (a stray return, one beam of a displaced
            pass) is not (module docstring, step 2).
    Returns:
        ``(s0, run_lo, run_hi)`` [m] or None: the along-line position s0 of the layer's centre
        (the module docstring, step 2), and the extent of the contiguous run of occupied
        candidate cells along the line that holds the picked cell (cell edges; neighbouring
        cells less than 1.5 cells apart along the line belong to one run) — where the wall's
        surface can be when the returns place it (:func:`_refine_on_hits`).
    """
    d = pts - origin
    s = d @ u
    lat = d @ n
    if min_neighbours > 0:
        # neighbours are counted within a box 1.5 cells wider than the search region
        m = 1.5 * res
        wide = (np.abs(lat) <= band + m) & (s >= lo - m) & (s <= hi + m)
        if not np.any(wide):
            return None
        support = _wall_support(pts[wide], res)
        s, lat = s[wide], lat[wide]
        sel = (np.abs(lat) <= band) & (s >= lo) & (s <= hi) & (support >= min_neighbours)
    else:
        sel = (np.abs(lat) <= band) & (s >= lo) & (s <= hi)
    if not np.any(sel):
        return None
    s, lat = s[sel], lat[sel]
    j = int(np.argmin(np.abs(s - s_expect)))
    # the contiguous run of candidate cells along the line through the picked one
    ss = np.sort(s)
    i = int(np.searchsorted(ss, s[j]))
    gaps = np.flatnonzero(np.diff(ss) > 1.5 * res)          # run breaks: after index g
    first = int(gaps[gaps < i].max() + 1) if np.any(gaps < i) else 0
    last = int(gaps[gaps >= i].min()) if np.any(gaps >= i) else ss.size - 1
    run = (float(ss[first] - 0.5 * res), float(ss[last] + 0.5 * res))
    layer = np.abs(s - s[j]) <= 1.5 * res
    sl, ll = s[layer], lat[layer]
    if np.ptp(ll) > 0.5 * res and sl.size >= 3:
        # Oblique wall: fit s = s0 + k l and read the crossing with the line (l = 0).
        A = np.column_stack((np.ones_like(ll), ll))
        coef, *_ = np.linalg.lstsq(A, sl, rcond=None)
        s0 = float(coef[0])
        if abs(s0 - s[j]) > 2.0 * res:    # a poor fit (corner, clutter): keep the plain mean
            s0 = float(np.mean(sl))
        return s0, run[0], run[1]
    return float(np.mean(sl)), run[0], run[1]


def _refine_on_hits(hp: F64, hw: F64 | None, origin: F64, u: F64, n: F64, s_layer: float,
                    band: float, res: float, half_window: float,
                    run: tuple[float, float] | None = None) -> float | None:
    """Along-line position of a wall surface from the scan returns around its grid layer.

    The grid picks the wall layer (``s_layer``, the layer's centre from :func:`_locate_on_grid`);
    the returns say where its surface is inside that layer. Range noise is symmetric about the
    surface, and so is the density of the returns that hit it, whereas the occupied layer of a
    log-odds grid grows outwards (cells behind the surface collect hits but few misses, cells in
    front of it are cleared): the centre of the return density is an unbiased estimate of the
    surface where the layer is not (module docstring, step 2b; tested on synthetic walls with
    symmetric noise in tests/evaluation/test_floorplan.py).

    The centre is found by a weighted mean shift with a flat window: starting at ``s_layer``, the
    returns within ``half_window`` (along the line, of the current line ``s = s0 + k l``) and the
    lateral band are fitted with ``s = s0 + k l`` (weighted least squares; ``k`` only when they
    spread across the band, so an oblique wall crosses the line at ``s0``), until ``s0`` stops
    moving. For a density symmetric about the surface the fixed point is the surface whatever the
    window; the window only keeps other walls and clutter out.

    Args:
        hp: (M, 2) return positions in the map frame [m] (e.g. ``cloud.ply``'s voxel centroids).
        hw: (M,) weights (returns behind each point, ``cloud.ply``'s ``count``), or None (1 each).
        origin, u, n: the span line's origin, unit direction and unit normal (map frame).
        s_layer: the grid layer's centre along the line [m] (where to start).
        band: lateral half-width [m]; res: grid cell size [m].
        half_window: half-width of the window along the line [m].
        run: ``(lo, hi)`` extent of the layer's occupied run along the line [m]
            (:func:`_grid_layer`); the surface may lie up to a cell outside it (a surface in
            the outer part of a cell leaves that cell free); default: two cells either side of
            ``s_layer``.
    Returns:
        ``s0`` [m], or None when fewer than 3 returns lie in the window or the centre left the
        layer's run (then the grid rule applies): the returns place the surface of the wall the
        grid picked, they do not pick another one.
    """
    d = hp - origin
    s = d @ u
    reach = 2.0 * res if run is None else max(s_layer - run[0], run[1] - s_layer) + res
    near = np.abs(s - s_layer) <= half_window + reach
    lat = d[near] @ n
    keep = np.abs(lat) <= band
    s, lat = s[near][keep], lat[keep]
    w = np.ones_like(s) if hw is None else np.asarray(hw, float)[near][keep]
    if s.size < 3:
        return None
    s0, k = float(s_layer), 0.0
    for _ in range(50):
        win = np.abs(s - (s0 + k * lat)) <= half_window
        if np.count_nonzero(win) < 3:
            return None
        sw, lw, ww = s[win], lat[win], w[win]
        wsum = float(ww.sum())
        lm = float(ww @ lw) / wsum
        sm = float(ww @ sw) / wsum
        var_l = float(ww @ (lw - lm) ** 2) / wsum
        if np.ptp(lw) > 0.5 * res and var_l > 1e-12:
            k_new = float(ww @ ((lw - lm) * (sw - sm))) / (wsum * var_l)
            if abs(k_new) > 1.0:          # steeper than 45° to the line: not this wall's face
                k_new = 0.0
        else:
            k_new = 0.0
        s_new = sm - k_new * lm
        done = abs(s_new - s0) < 1e-6 and abs(k_new - k) < 1e-6
        s0, k = s_new, k_new
        if done:
            break
    # a surface in the outer part of its cell leaves that cell free (beams cross it) and the
    # next one occupied: the surface may lie up to a cell outside the run's cells
    lo, hi = (s_layer - 2.0 * res, s_layer + 2.0 * res) if run is None else \
        (run[0] - res, run[1] + res)
    if not lo <= s0 <= hi:
        return None
    return s0


def _locate_on_lines(segs: F64, origin: F64, u: F64, s_expect: float, lo: float, hi: float,
                     grace: float) -> float | None:
    """Along-line position of the line-landmark intersection nearest ``s_expect``, or None.

    Args:
        segs: (K, 2, 2) line landmark segments (map frame); each may be extended by ``grace`` [m]
            at both ends (segment ends of a feature map stop short of corners).
    """
    if segs.shape[0] == 0:
        return None
    p0 = segs[:, 0]
    dseg = segs[:, 1] - segs[:, 0]
    length = np.hypot(dseg[:, 0], dseg[:, 1])
    ok = length > 1e-9
    p0, dseg, length = p0[ok], dseg[ok], length[ok]
    # Solve origin + s u = p0 + t dseg for (s, t), all segments at once.
    den = u[0] * (-dseg[:, 1]) - u[1] * (-dseg[:, 0])
    good = np.abs(den) > 1e-9
    w = p0 - origin
    with np.errstate(divide='ignore', invalid='ignore'):
        s = (w[:, 0] * (-dseg[:, 1]) - w[:, 1] * (-dseg[:, 0])) / den
        t = (u[0] * w[:, 1] - u[1] * w[:, 0]) / den
    g = grace / np.maximum(length, 1e-9)
    sel = good & (t >= -g) & (t <= 1 + g) & (s >= lo) & (s <= hi)
    if not np.any(sel):
        return None
    s = s[sel]
    return float(s[np.argmin(np.abs(s - s_expect))])


def measure_span(a_map: F64, b_map: F64, occupied_points: F64, wall_segments: F64,
                 resolution_m: float, window_m: float = DEFAULT_WINDOW_M,
                 band_m: float | None = None, surface_offset_cells: float = DEFAULT_SURFACE_OFFSET_CELLS,
                 min_neighbours: int = DEFAULT_MIN_NEIGHBOURS,
                 surface_points: F64 | None = None, surface_weights: F64 | None = None,
                 surface_window_m: float | None = None) -> tuple[F64 | None, str, str]:
    """Measure one span in the map (map frame).

    Args:
        a_map, b_map: (2,) expected ends of the span in the map frame [m].
        occupied_points: (N, 2) occupied cell centres [m].
        wall_segments: (K, 2, 2) line-landmark segments [m].
        resolution_m: grid cell size [m].
        window_m: search window along the line around each end [m] (capped at 45 % of the span).
        band_m: lateral half-width of the grid search band [m] (default: one cell).
        surface_offset_cells: surface position inside the occupied layer, from its centre towards
            the span's inside [cells] (see the module docstring).
        min_neighbours: occupied 8-neighbours a grid cell needs to count as wall surface
            (default 0: every occupied cell; 2 rejects isolated cells).
        surface_points: (M, 2) scan returns in the map frame [m] (``cloud.ply``), or None: the
            grid picks the wall layer, the returns place its surface
            (:func:`_refine_on_hits`; source ``cloud``); where they do not, the grid rule does.
        surface_weights: (M,) returns behind each point (``cloud.ply``'s ``count``), or None.
        surface_window_m: half-width of the window along the line for the returns [m]
            (default ``DEFAULT_SURFACE_WINDOW_M``, 0.075 m: about ±2.5 σ of a 3 cm range noise,
            and half of a 15 cm partition, so the far face of a thin wall stays out).
    Returns:
        ``(ends (2, 2) or None, source, note)``; ``ends`` are the located wall points on the line.
    """
    v = b_map - a_map
    length = float(np.hypot(*v))
    u = v / length
    n = np.array([-u[1], u[0]])
    w = min(window_m, 0.45 * length)
    band = resolution_m if band_m is None else band_m
    hw_window = DEFAULT_SURFACE_WINDOW_M if surface_window_m is None else float(surface_window_m)
    srcs, found = [], []
    notes = []
    for s_expect, end in ((0.0, 'first'), (length, 'second')):
        lo, hi = s_expect - w, s_expect + w
        layer = _grid_layer(occupied_points, a_map, u, n, s_expect, lo, hi, band, resolution_m,
                            min_neighbours) if occupied_points.shape[0] else None
        s0 = None if layer is None else layer[0]
        src = 'grid'
        if s0 is not None:
            s_hit = None
            if surface_points is not None and surface_points.shape[0]:
                s_hit = _refine_on_hits(surface_points, surface_weights, a_map, u, n, s0, band,
                                        resolution_m, hw_window, run=layer[1:])
            if s_hit is not None:
                s0, src = s_hit, 'cloud'
            else:
                inward = 1.0 if s_expect == 0.0 else -1.0
                s0 += inward * surface_offset_cells * resolution_m
        if s0 is None:
            s0 = _locate_on_lines(wall_segments, a_map, u, s_expect, lo, hi, grace=0.3)
            src = 'lines'
        if s0 is None:
            notes.append(f'no wall found within {w:.2f} m of the {end} end')
            srcs.append('')
            found.append(None)
        else:
            srcs.append(src)
            found.append(s0)
    if any(f is None for f in found):
        return None, '', '; '.join(notes)
    ends = np.stack([a_map + found[0] * u, a_map + found[1] * u])
    source = srcs[0] if srcs[0] == srcs[1] else '+'.join(sorted(set(srcs)))
    return ends, source, ''


def check_floorplan(map_walls_segments: F64, occupied_points: F64, trajectory_start_pose: F64 | None,
                    plan: FloorPlan, *, tolerance_mm: float | None = None,
                    window_m: float = DEFAULT_WINDOW_M, resolution_m: float | None = None,
                    transform: F64 | None = None,
                    surface_offset_cells: float = DEFAULT_SURFACE_OFFSET_CELLS,
                    min_neighbours: int = DEFAULT_MIN_NEIGHBOURS,
                    surface_points: F64 | None = None, surface_weights: F64 | None = None,
                    surface_window_m: float | None = None) -> CheckReport:
    """Check a built map against a floor plan (FLOORPLAN.md).

    Args:
        map_walls_segments: (K, 2, 2) world-frame (map-frame) wall segments of the map's line
            landmarks [m]; may be empty.
        occupied_points: (N, 2) occupied cell centres of the occupancy grid [m]; may be empty.
        trajectory_start_pose: (3,) the trajectory's first pose in the map frame (used with the
            plan's ``start`` pose), or None.
        plan: the floor plan.
        tolerance_mm: default tolerance for spans without their own (default 50 mm).
        window_m: search window around each span end [m].
        resolution_m: grid cell size [m] (estimated from the point spacing when None).
        transform: (3,) known pose of the map frame in the plan frame: skips registration.
        surface_offset_cells, min_neighbours, surface_points, surface_weights,
            surface_window_m: see :func:`measure_span` (the surface points are not used by the
            registration, which stays on the grid and the lines).
    Returns:
        The :class:`CheckReport`; ``transform`` maps map points into the plan frame.
    Raises:
        EvaluationError: the map has no wall evidence at all.
    """
    from stsoslam_offline.evaluation.registration import register_map_to_plan, sample_segments

    occ = np.asarray(occupied_points, float).reshape(-1, 2)
    segs = np.asarray(map_walls_segments, float).reshape(-1, 2, 2)
    segs = segs[np.all(np.isfinite(segs), axis=(1, 2))]
    tol_default = DEFAULT_TOLERANCE_MM if tolerance_mm is None else float(tolerance_mm)
    res = _estimate_resolution(occ) if resolution_m is None else float(resolution_m)
    if occ.shape[0] == 0 and segs.shape[0] == 0:
        raise EvaluationError(f'{plan.path}: the map has no walls to check (no occupied cells '
                              'and no line landmarks)')
    if transform is None:
        evidence = np.vstack([occ, sample_segments(segs, max(res, 0.05))]) if segs.shape[0] else occ
        init = None
        if plan.start is not None and trajectory_start_pose is not None:
            # plan_from_map ⊕ start_map = start_plan
            init = compose(plan.start, inverse(np.asarray(trajectory_start_pose, float)))
        elif plan.start is not None:
            init = plan.start.copy()
        T, reg_info = register_map_to_plan(evidence, plan.walls, init)
    else:
        T = np.asarray(transform, float)
        reg_info = {'method': 'given'}
    T_inv = inverse(T)
    hits = hit_w = None
    if surface_points is not None:
        hits = np.asarray(surface_points, float).reshape(-1, 2)
        if surface_weights is not None:
            hit_w = np.asarray(surface_weights, float).reshape(-1)
            if hit_w.shape[0] != hits.shape[0]:
                raise EvaluationError(f'{plan.path}: {hit_w.shape[0]} surface weights for '
                                      f'{hits.shape[0]} surface points')
    results: list[CheckResult] = []
    for sp in plan.spans:
        tol = sp.tolerance_mm if sp.tolerance_mm is not None else tol_default
        a_m, b_m = transform_points(T_inv, np.stack([sp.a, sp.b]))
        ends, source, note = measure_span(a_m, b_m, occ, segs, res, window_m,
                                          surface_offset_cells=surface_offset_cells,
                                          min_neighbours=min_neighbours,
                                          surface_points=hits, surface_weights=hit_w,
                                          surface_window_m=surface_window_m)
        if ends is None:
            nan = np.full((2, 2), np.nan)
            results.append(CheckResult(sp.name, sp.surveyed_mm, None, None, None, tol, False, False,
                                       '', nan, nan, note))
            continue
        measured = float(np.hypot(*(ends[1] - ends[0]))) * 1000.0
        err = measured - sp.surveyed_mm
        results.append(CheckResult(sp.name, sp.surveyed_mm, measured, err, err / sp.surveyed_mm, tol,
                                   bool(abs(err) <= tol), True, source, ends,
                                   transform_points(T, ends), note))
    summ = summarise(results)
    return CheckReport(tuple(results), summ['rmse_mm'], summ['mae_mm'], summ['max_abs_error_mm'],
                       summ['mean_error_mm'], summ['scale'], summ['rmse_scale_removed_mm'],
                       summ['found'], summ['total'], summ['passed'], T, reg_info, plan.path, plan)


# --------------------------------------------------------------------------- run folders

def _read_pgm(path: Path) -> NDArray[np.uint8]:
    """A binary (P5) or ASCII (P2) 8-bit PGM as an (H, W) array, row 0 at the top."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise EvaluationError(f'{path}: cannot read map image: {err.strerror or err}', path=str(path)) from err
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos:pos + 1].isspace():
            pos += 1
        if pos < len(data) and data[pos:pos + 1] == b'#':
            while pos < len(data) and data[pos:pos + 1] not in (b'\n', b'\r'):
                pos += 1
            continue
        start = pos
        while pos < len(data) and not data[pos:pos + 1].isspace() and data[pos:pos + 1] != b'#':
            pos += 1
        if start == pos:
            raise EvaluationError(f'{path}: offset {pos}: truncated PGM header', path=str(path), offset=pos)
        tokens.append(data[start:pos])
    magic = tokens[0]
    try:
        w, h, maxval = int(tokens[1]), int(tokens[2]), int(tokens[3])
    except ValueError as err:
        raise EvaluationError(f'{path}: bad PGM header {tokens!r}', path=str(path)) from err
    if magic not in (b'P5', b'P2') or maxval <= 0 or maxval > 255:
        raise EvaluationError(f'{path}: only 8-bit PGM (P5/P2) is supported, got {magic!r} '
                              f'maxval {maxval}', path=str(path))
    if magic == b'P5':
        pos += 1   # the single whitespace after maxval
        body = data[pos:pos + w * h]
        if len(body) != w * h:
            raise EvaluationError(f'{path}: offset {pos}: PGM has {len(body)} pixel bytes, '
                                  f'expected {w * h}', path=str(path), offset=pos)
        img = np.frombuffer(body, np.uint8).reshape(h, w)
    else:
        vals = np.array(data[pos:].split(), dtype=np.int64)
        if vals.size < w * h:
            raise EvaluationError(f'{path}: PGM has {vals.size} pixels, expected {w * h}', path=str(path))
        img = vals[:w * h].reshape(h, w).astype(np.uint8)
    if maxval != 255:
        img = (img.astype(float) * 255.0 / maxval).round().astype(np.uint8)
    return img


def load_map_yaml(yaml_path: str | os.PathLike) -> tuple[OccupancyGrid, F64]:
    """Read a ROS map_server map (YAML + PGM).

    Returns:
        ``(grid, occupied_points)``: an :class:`OccupancyGrid` (log-odds +2 occupied, -2 free,
        0 unknown; row 0 at the bottom) and the (N, 2) occupied cell centres in the map frame [m].
    Raises:
        EvaluationError: missing or malformed files.
    """
    import yaml
    yp = Path(yaml_path)
    try:
        meta = yaml.safe_load(yp.read_text())
    except OSError as err:
        raise EvaluationError(f'{yp}: cannot read: {err.strerror or err}', path=str(yp)) from err
    except yaml.YAMLError as err:
        mark = getattr(err, 'problem_mark', None)
        where = f'{yp}:{mark.line + 1}' if mark is not None else f'{yp}'
        raise EvaluationError(f'{where}: invalid YAML: {err}', path=str(yp)) from err
    if not isinstance(meta, dict):
        raise EvaluationError(f'{yp}: a map YAML must be a mapping', path=str(yp))
    for key in ('image', 'resolution', 'origin'):
        if key not in meta:
            raise EvaluationError(f"{yp}: missing '{key}'", path=str(yp))
    try:
        res = float(meta['resolution'])
        origin = np.array([float(v) for v in meta['origin']][:3] + [0.0] * (3 - len(meta['origin'])))
        occ_th = float(meta.get('occupied_thresh', 0.65))
        negate = int(meta.get('negate', 0))
    except (TypeError, ValueError) as err:
        raise EvaluationError(f'{yp}: bad resolution/origin/thresholds: {err}', path=str(yp)) from err
    img_path = Path(meta['image'])
    if not img_path.is_absolute():
        img_path = yp.parent / img_path
    img = _read_pgm(img_path).astype(float)
    p = img / 255.0 if negate else (255.0 - img) / 255.0     # occupancy probability
    p = p[::-1]                                              # row 0 = bottom (origin row)
    occupied = p > occ_th
    free = p < float(meta.get('free_thresh', 0.196))
    log_odds = np.where(occupied, 2.0, np.where(free, -2.0, 0.0))
    grid = OccupancyGrid(log_odds, res, origin, occupied | free)
    rows, cols = np.nonzero(occupied)
    local = np.column_stack(((cols + 0.5) * res, (rows + 0.5) * res))
    pts = transform_points(origin, local) if local.size else np.zeros((0, 2))
    return grid, pts


def occupied_cell_centres(grid: OccupancyGrid, threshold: float = 0.0) -> F64:
    """(N, 2) centres of the cells with log-odds > ``threshold`` in the map frame [m]."""
    rows, cols = np.nonzero(grid.log_odds > threshold)
    local = np.column_stack(((cols + 0.5) * grid.resolution, (rows + 0.5) * grid.resolution))
    return transform_points(np.asarray(grid.origin, float), local) if local.size else np.zeros((0, 2))


def load_landmark_segments(path: str | os.PathLike) -> F64:
    """(K, 2, 2) line-landmark segments from a run's landmarks.geojson (LineStrings, kind 'line')."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as err:
        raise EvaluationError(f'{p}: cannot read: {err.strerror or err}', path=str(p)) from err
    except json.JSONDecodeError as err:
        raise EvaluationError(f'{p}:{err.lineno}:{err.colno}: invalid JSON: {err.msg}',
                              path=str(p), line=err.lineno) from err
    segs: list[F64] = []
    for i, feat in enumerate(data.get('features', []) if isinstance(data, dict) else []):
        geom = (feat or {}).get('geometry') or {}
        props = (feat or {}).get('properties') or {}
        if geom.get('type') != 'LineString' or props.get('kind', 'line') != 'line':
            continue
        pts = _line(geom.get('coordinates'), _where(str(p), i))
        segs.append(np.stack([pts[:-1], pts[1:]], axis=1))
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def read_tum_first_pose(path: str | os.PathLike) -> F64:
    """(3,) x, y, yaw of the first pose in a TUM file (``t x y z qx qy qz qw``)."""
    from stsoslam_offline.geometry import quaternion_to_yaw
    p = Path(path)
    try:
        fh = p.open()
    except OSError as err:
        raise EvaluationError(f'{p}: cannot read: {err.strerror or err}', path=str(p)) from err
    with fh:
        for line_no, line in enumerate(fh, 1):
            s = line.strip()
            if not s or s.startswith('#'):
                continue
            tok = s.split()
            if len(tok) != 8:
                raise EvaluationError(f'{p}:{line_no}: a TUM line needs 8 fields, got {len(tok)}',
                                      path=str(p), line=line_no)
            try:
                v = [float(t) for t in tok]
            except ValueError as err:
                raise EvaluationError(f'{p}:{line_no}: non-numeric field in TUM line', path=str(p),
                                      line=line_no) from err
            return np.array([v[1], v[2], float(quaternion_to_yaw(v[4], v[5], v[6], v[7]))])
    raise EvaluationError(f'{p}: no poses in the trajectory file', path=str(p))


_PLY_TYPES = {'char': 'i1', 'int8': 'i1', 'uchar': 'u1', 'uint8': 'u1', 'short': 'i2',
              'int16': 'i2', 'ushort': 'u2', 'uint16': 'u2', 'int': 'i4', 'int32': 'i4',
              'uint': 'u4', 'uint32': 'u4', 'float': 'f4', 'float32': 'f4', 'double': 'f8',
              'float64': 'f8'}


def load_cloud_ply(path: str | os.PathLike) -> tuple[F64, F64 | None]:
    """The vertices of a run's ``cloud.ply`` (binary or ASCII PLY) as map-frame points.

    Returns:
        ``(points (K, 2) [m], counts (K,) or None)``: x, y of every vertex, and its ``count``
        property (returns behind a voxel centroid, written with ``map.cloud_counts``) when the
        file has one.
    Raises:
        EvaluationError: unreadable or malformed file (names the file and the header line or
            byte offset), or a vertex element without x and y.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise EvaluationError(f'{p}: cannot read: {err.strerror or err}', path=str(p)) from err
    end = data.find(b'end_header')
    if not data.startswith(b'ply') or end < 0:
        raise EvaluationError(f'{p}: not a PLY file (no ply magic / end_header)', path=str(p))
    body = end + len(b'end_header')
    if data[body:body + 2] == b'\r\n':
        body += 2
    elif data[body:body + 1] in (b'\n', b'\r'):
        body += 1
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]], int]] = []   # name, count, props, line
    for line_no, raw in enumerate(data[:end].decode('ascii', 'replace').splitlines(), 1):
        tok = raw.split()
        if not tok or tok[0] in ('ply', 'comment', 'obj_info'):
            continue
        try:
            if tok[0] == 'format':
                fmt = tok[1]
            elif tok[0] == 'element':
                elements.append((tok[1], int(tok[2]), [], line_no))
            elif tok[0] == 'property':
                if not elements:
                    raise ValueError('property before any element')
                if tok[1] == 'list':
                    elements[-1][2].append((tok[4], 'list'))
                elif tok[1] in _PLY_TYPES:
                    elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
                else:
                    raise ValueError(f'unknown property type {tok[1]!r}')
        except (IndexError, ValueError) as err:
            raise EvaluationError(f'{p}:{line_no}: bad PLY header line {raw!r}: {err}',
                                  path=str(p), line=line_no) from err
    vert = next((e for e in elements if e[0] == 'vertex'), None)
    if vert is None or fmt not in ('binary_little_endian', 'binary_big_endian', 'ascii'):
        raise EvaluationError(f'{p}: a PLY point cloud needs a vertex element and a known format '
                              f'(got format {fmt!r})', path=str(p))
    _name, count, props, line_no = vert
    names = [n for n, _t in props]
    if 'x' not in names or 'y' not in names:
        raise EvaluationError(f'{p}:{line_no}: the vertex element has no x / y properties',
                              path=str(p), line=line_no)
    if any(t == 'list' for _n, t in props) or elements[0][0] != 'vertex':
        raise EvaluationError(f'{p}:{line_no}: only a leading vertex element of scalar '
                              'properties is supported', path=str(p), line=line_no)
    if fmt == 'ascii':
        try:
            vals = np.array(data[body:].split()[:count * len(props)], dtype=float)
        except ValueError as err:
            raise EvaluationError(f'{p}: offset {body}: non-numeric vertex data', path=str(p),
                                  offset=body) from err
        if vals.size != count * len(props):
            raise EvaluationError(f'{p}: offset {body}: {vals.size} vertex values, expected '
                                  f'{count * len(props)}', path=str(p), offset=body)
        table = vals.reshape(count, len(props))
        col = {n: table[:, i] for i, n in enumerate(names)}
    else:
        order = '<' if fmt == 'binary_little_endian' else '>'
        dt = np.dtype([(n, order + t) for n, t in props])
        if len(data) - body < count * dt.itemsize:
            raise EvaluationError(f'{p}: offset {body}: {len(data) - body} bytes of vertex data, '
                                  f'expected {count * dt.itemsize}', path=str(p), offset=body)
        rec = np.frombuffer(data, dt, count=count, offset=body)
        col = {n: rec[n] for n in names}
    pts = np.column_stack((col['x'], col['y'])).astype(float)
    counts = col['count'].astype(float) if 'count' in col else None
    ok = np.all(np.isfinite(pts), axis=1)
    return pts[ok], (None if counts is None else counts[ok])


SURFACE_RULES = ('cloud', 'grid')


def check_run_folder(out_dir: str | os.PathLike, plan_path: str | os.PathLike,
                     tolerance_mm: float | None = None, window_m: float = DEFAULT_WINDOW_M,
                     surface: str = DEFAULT_SURFACE) -> CheckReport:
    """Check a finished run folder (map.yaml + map.pgm, landmarks.geojson, trajectory.tum,
    cloud.ply).

    ``landmarks.geojson``, ``trajectory.tum`` and ``cloud.ply`` are optional (without the first,
    only the grid is used; without the second, the plan's start pose is taken as the map
    origin's pose; without the third, the grid alone places the wall surfaces, and the report
    says so).

    Args:
        surface: ``'cloud'`` (the default): the grid picks each end's wall layer and the scan
            returns of ``cloud.ply`` place its surface (weighted by their ``count`` when the file
            has one; module docstring, step 2b), falling back to the grid rule where the cloud
            has too few returns or the folder has no ``cloud.ply``; ``'grid'``: the grid rule
            alone (session 5's measurement).
    Raises:
        EvaluationError: missing map, malformed files or plan, unknown ``surface``.
    """
    if surface not in SURFACE_RULES:
        raise EvaluationError(f"surface must be one of {', '.join(SURFACE_RULES)}, got {surface!r}")
    out = Path(out_dir)
    plan = parse_floorplan(plan_path)
    yaml_path = out / 'map.yaml'
    if not yaml_path.is_file():
        raise EvaluationError(f'{out}: no map.yaml in the run folder (run `map` first or `render`)',
                              path=str(out))
    grid, occ = load_map_yaml(yaml_path)
    lm_path = out / 'landmarks.geojson'
    segs = load_landmark_segments(lm_path) if lm_path.is_file() else np.zeros((0, 2, 2))
    tum = out / 'trajectory.tum'
    start = read_tum_first_pose(tum) if tum.is_file() else np.zeros(3)
    hits = weights = None
    cloud = out / 'cloud.ply'
    if surface == 'grid':
        evidence = 'occupancy grid (surface rule "grid" asked for; cloud.ply not used)'
    elif not cloud.is_file():
        evidence = ('occupancy grid only: no cloud.ply in the run folder (fallback; the grid '
                    'rule places each wall a quarter cell inside its occupied layer)')
    else:
        hits, weights = load_cloud_ply(cloud)
        evidence = ('cloud.ply: the grid picks each wall layer, the scan returns place its '
                    'surface, ' + ('weighted by their return counts' if weights is not None else
                               'unweighted (the file has no count property)'))
    report = check_floorplan(segs, occ, start, plan, tolerance_mm=tolerance_mm, window_m=window_m,
                             resolution_m=grid.resolution, surface_points=hits,
                             surface_weights=weights)
    return dataclasses.replace(report, grid=grid, surface_evidence=evidence)


# --------------------------------------------------------------------------- writers

def _atomic_write(path: Path, data: bytes) -> None:
    from stsoslam_offline.atomic import atomic_open
    with atomic_open(path, 'wb') as fh:
        fh.write(data)


def _fmt(v: float | None, nd: int = 1) -> str:
    return '—' if v is None else f'{v:.{nd}f}'


def report_markdown(report: CheckReport) -> str:
    """The report as a Markdown document (per-check table + summary)."""
    lines = [f'# Distance checks against {Path(report.plan_path).name}', '',
             f'{report.found} of {report.total} spans found in the map; {report.passed} within tolerance.', '',
             '| span | surveyed (mm) | measured (mm) | error (mm) | relative | tolerance (mm) | result | evidence |',
             '|---|---:|---:|---:|---:|---:|---|---|']
    for c in report.checks:
        if c.found:
            res = 'pass' if c.passed else 'FAIL'
            rel = f'{100 * c.relative_error:+.2f} %'
            err = f'{c.error_mm:+.1f}'
        else:
            res, rel, err = 'NOT FOUND', '—', '—'
        lines.append(f'| {c.name} | {c.surveyed_mm:.0f} | {_fmt(c.measured_mm)} | {err} | {rel} | '
                     f'{c.tolerance_mm:.0f} | {res} | {c.source or c.note} |')
    lines += ['', '| summary | value |', '|---|---:|',
              f'| RMSE (mm) | {_fmt(report.rmse_mm)} |',
              f'| mean absolute error (mm) | {_fmt(report.mae_mm)} |',
              f'| largest absolute error (mm) | {_fmt(report.max_abs_error_mm)} |',
              f'| mean (signed) error (mm) | {_fmt(report.mean_error_mm)} |',
              f'| best-fit scale measured/surveyed | {_fmt(report.scale, 5)} |',
              f'| RMSE with that scale removed (mm) | {_fmt(report.rmse_scale_removed_mm)} |',
              f'| spans found | {report.found} / {report.total} |', '']
    t = report.transform
    reg = report.registration
    lines += [f'Map frame in the plan frame: x = {t[0]:.3f} m, y = {t[1]:.3f} m, '
              f'theta = {math.degrees(t[2]):.2f}° (registration: {reg.get("method", "?")}'
              + (f', {reg["inlier_fraction"]:.0%} of wall evidence within 0.2 m of a plan wall'
                 if 'inlier_fraction' in reg else '') + ').', '',
              'Each span is measured in the map itself: the registration only places the search; '
              'the wall surface nearest each end is located from the occupancy grid '
              '(or line landmarks where the grid has nothing). Errors are signed '
              '(measured − surveyed); a scale different from 1 with a small scale-removed RMSE '
              'points at a calibration (odometry / range scale) error rather than a mapping error.', '']
    if report.surface_evidence:
        lines += [f'Wall surfaces placed by: {report.surface_evidence}. Evidence column: `cloud` = '
                  'the wall layer picked on the grid, its surface at the centre of the scan '
                  'returns in it; `grid` = the grid rule; `lines` = line landmarks.', '']
    return '\n'.join(lines)


def report_csv(report: CheckReport) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(['name', 'surveyed_mm', 'measured_mm', 'error_mm', 'relative_error', 'tolerance_mm',
                'passed', 'found', 'source'])
    for c in report.checks:
        w.writerow([c.name, f'{c.surveyed_mm:.1f}', '' if c.measured_mm is None else f'{c.measured_mm:.1f}',
                    '' if c.error_mm is None else f'{c.error_mm:.1f}',
                    '' if c.relative_error is None else f'{c.relative_error:.6f}',
                    f'{c.tolerance_mm:.1f}', int(c.passed), int(c.found), c.source])
    return buf.getvalue()


def _render_overlay(report: CheckReport, map_grid: OccupancyGrid | None, plan: FloorPlan,
                    transform: F64) -> bytes:
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 8), dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    for seg in plan.walls:
        ax.plot(seg[:, 0], seg[:, 1], color='0.55', lw=1.6, zorder=1)
    if map_grid is not None:
        pts = transform_points(transform, occupied_cell_centres(map_grid))
        if pts.size:
            ax.scatter(pts[:, 0], pts[:, 1], s=1.2, c='k', marker='s', lw=0, zorder=2)
    for c, sp in zip(report.checks, plan.spans):
        if c.found:
            color = 'tab:green' if c.passed else 'tab:red'
            label = f'{c.name}: {c.error_mm:+.0f} mm'
            e = c.ends_plan
            ax.plot(e[:, 0], e[:, 1], color=color, lw=1.2, zorder=3)
            ax.plot(e[:, 0], e[:, 1], 'o', color=color, ms=3, zorder=3)
        else:
            color = 'tab:orange'
            label = f'{c.name}: not found'
            ax.plot([sp.a[0], sp.b[0]], [sp.a[1], sp.b[1]], color=color, lw=1.0, ls='--', zorder=3)
        mid = 0.5 * (sp.a + sp.b)
        ax.annotate(label, mid, fontsize=7, color=color, zorder=4,
                    bbox=dict(boxstyle='round,pad=0.2', fc='white', ec=color, alpha=0.85))
    if plan.start is not None:
        x, y, th = plan.start
        ax.arrow(x, y, np.cos(th), np.sin(th), width=0.08, color='tab:blue', zorder=4)
    ax.set_aspect('equal')
    ax.set_xlabel('x [m] (plan frame)')
    ax.set_ylabel('y [m]')
    title = f'Map over floor plan: {report.found}/{report.total} spans found'
    if report.rmse_mm is not None:
        title += f', RMSE {report.rmse_mm:.0f} mm, scale {report.scale:.4f}'
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.3, alpha=0.5)
    buf = io.BytesIO()
    fig.savefig(buf, format='png', bbox_inches='tight')
    return buf.getvalue()


def write_check_outputs(out_dir: str | os.PathLike, report: CheckReport,
                        map_grid: OccupancyGrid | None = None, plan: FloorPlan | None = None,
                        transform: F64 | None = None) -> list[Path]:
    """Write ``distance_checks.md``, ``.csv``, ``.json`` and ``floorplan_overlay.png`` atomically.

    Args:
        map_grid: the map drawn in the overlay (default: ``report.grid``; none: walls only).
        plan: the floor plan (default: ``report.plan``, else parsed from ``report.plan_path``).
        transform: (3,) map frame in the plan frame; defaults to ``report.transform``.
    Returns:
        The written paths.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    T = report.transform if transform is None else np.asarray(transform, float)
    map_grid = report.grid if map_grid is None else map_grid
    plan = report.plan if plan is None else plan
    if plan is None:
        plan = parse_floorplan(report.plan_path)
    files = {
        'distance_checks.md': report_markdown(report).encode(),
        'distance_checks.csv': report_csv(report).encode(),
        'distance_checks.json': (json.dumps(report.to_dict(), indent=2) + '\n').encode(),
        'floorplan_overlay.png': _render_overlay(report, map_grid, plan, T),
    }
    paths = []
    for name, data in files.items():
        p = out / name
        _atomic_write(p, data)
        paths.append(p)
    return paths
