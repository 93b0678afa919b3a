"""``render``: the map products again from a finished run, without re-running the filter.

Reads the run folder (``run.json`` for the input log and its checksum, ``config.yaml``,
``trajectory.tum``, ``trajectory_filtered.tum``, ``odometry.tum``, ``landmarks.geojson``,
``diagnostics.npz``), streams the log once more for the occupancy grid and point cloud,
and rewrites the map products, ``run.json``'s ``map_products`` (plus a ``rendered`` entry:
resolution, durations, time) and the report in place (each file atomically).
"""
from __future__ import annotations

import datetime
import json
import time
from pathlib import Path

import numpy as np

from stsoslam_offline.config import load_config, replace
from stsoslam_offline.errors import EvaluationError, StsoslamError
from stsoslam_offline.types import LandmarkKind, MapLandmarks, SlamResult, Trajectory


def read_landmarks_geojson(path: Path) -> MapLandmarks:
    """``landmarks.geojson`` as written by ``mapping.exports`` back into MapLandmarks."""
    try:
        data = json.loads(Path(path).read_text(encoding='utf-8'))
    except OSError as err:
        raise StsoslamError(f'{path}: cannot read: {err.strerror or err}') from err
    except json.JSONDecodeError as err:
        raise EvaluationError(f'{path}:{err.lineno}:{err.colno}: invalid JSON: {err.msg}') from err
    feats = data.get('features', []) if isinstance(data, dict) else []
    kind, means, covs, seen, segs, ids = [], [], [], [], [], []
    for i, f in enumerate(feats):
        p = f.get('properties') or {}
        try:
            if p.get('kind') == 'line':
                kind.append(LandmarkKind.LINE)
                means.append((float(p['rho']), float(p['alpha'])))
                g = f.get('geometry')
                segs.append(np.asarray(g['coordinates'], float) if g else np.full((2, 2), np.nan))
            else:
                kind.append(LandmarkKind.POINT)
                means.append((float(p['x']), float(p['y'])))
                segs.append(np.full((2, 2), np.nan))
            covs.append(np.asarray(p['covariance'], float).reshape(2, 2))
            seen.append(int(p.get('seen', 0)))
            ids.append(int(p.get('id', i)))
        except (KeyError, TypeError, ValueError) as err:
            raise EvaluationError(f'{path}: feature #{i}: not a landmark written by this tool ({err})') from err
    n = len(kind)
    return MapLandmarks(np.asarray(kind, np.int8).reshape(n), np.asarray(means, float).reshape(n, 2),
                        np.asarray(covs, float).reshape(n, 2, 2), np.asarray(seen, np.int32).reshape(n),
                        np.asarray(segs, float).reshape(n, 2, 2), np.asarray(ids, np.int64).reshape(n))


def load_run(out: Path) -> tuple[dict, SlamResult]:
    """The finished run in ``out`` as its summary and a SlamResult rebuilt from its files."""
    from stsoslam_offline.evaluation.trajectory import read_tum

    out = Path(out)
    run_json = out / 'run.json'
    if not run_json.is_file():
        raise StsoslamError(f'{out}: not a finished run folder (no run.json)')
    summary = json.loads(run_json.read_text(encoding='utf-8'))
    best = read_tum(out / 'trajectory.tum')
    filt = read_tum(out / 'trajectory_filtered.tum') if (out / 'trajectory_filtered.tum').exists() else best
    odom = read_tum(out / 'odometry.tum') if (out / 'odometry.tum').exists() else best
    diag = np.load(out / 'diagnostics.npz') if (out / 'diagnostics.npz').exists() else None
    empty = np.zeros(0)
    result = SlamResult(
        trajectory=filt, best_trajectory=best, odometry=odom,
        landmarks=read_landmarks_geojson(out / 'landmarks.geojson'),
        ess=diag['ess'] if diag is not None else empty,
        fading=diag['fading'] if diag is not None else empty,
        update_stamps=diag['update_stamps'] if diag is not None else empty,
        pose_std=diag['pose_std'] if diag is not None else np.zeros(len(best)),
        degenerate=[tuple(s) for s in summary.get('degenerate_stretches', [])],
        counts=summary.get('counts', {}), timings_s=summary.get('timings_s', {}))
    return summary, result


def render_run(out: Path, resolution_m: float | None = None, read_options: dict | None = None) -> list[Path]:
    """Re-render the occupancy grid, map products and report of the run in ``out``.

    Raises:
        StsoslamError: not a run folder, the input log moved or changed since the run.
    """
    from stsoslam_offline import mapjob
    from stsoslam_offline.mapping.exports import write_map_products

    out = Path(out)
    summary, result = load_run(out)
    log = Path(summary['input']['path'])
    if not log.exists():
        raise StsoslamError(f"{out}: the run's input log {log} no longer exists")
    if mapjob.input_checksum(log) != summary['input'].get('sha256'):
        raise StsoslamError(f'{log}: changed since the run in {out} (checksum differs); map it again')
    cfg = load_config(out / 'config.yaml') if (out / 'config.yaml').exists() else load_config()
    if resolution_m is not None:
        cfg = replace(cfg, map={'resolution_m': resolution_m})
    stats: dict = {}
    t0 = time.perf_counter()
    grid, points = mapjob.render_grid(log, cfg, result.best_trajectory.poses, stats_out=stats)
    t1 = time.perf_counter()
    paths = write_map_products(out, result, grid, cfg.map, scan_points=points, stats_out=stats)
    del grid, points
    # run.json and the report describe the products now in the folder, not the first ones
    summary['map_products'] = stats
    summary['rendered'] = {'resolution_m': float(cfg.map.resolution_m),
                           'render_s': t1 - t0, 'export_s': time.perf_counter() - t1,
                           'at_utc': datetime.datetime.now(datetime.timezone.utc)
                           .isoformat(timespec='seconds')}
    mapjob.atomic_write_text(out / 'run.json',
                             json.dumps(summary, indent=2, default=mapjob._json_default))
    mapjob.write_run_report(out, summary, result)
    return paths + [out / 'run.json', out / 'report.html', out / 'report.md']


__all__ = ['render_run', 'load_run', 'read_landmarks_geojson', 'Trajectory']
