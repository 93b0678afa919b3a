"""The span measurement's own floor (issue 5): measurement rules compared on the SAME cached maps.

Step 1 (``cache``): for each world and seed, one simulated log, one STSOSLAM run at the given
config (default: the defaults) with the pose-graph refinement as the map job does; the refined
path, the filter path, the true path (all in the map frame = first pose) and the line
landmarks are saved to ``CACHE/<world>_<seed>.npz``. Seeds already cached are skipped.

Step 2 (``evaluate``): for each cached run and each path (refined / filter / truth), the
occupancy grid (``mapping.occupancy.render_occupancy``) and the cloud
(``mapping.cloud.PointCloudAccumulator``, what ``cloud.ply`` holds) are rendered along the
path, then every measurement rule named is checked on those same maps against the world's
plan (``evaluation.floorplan.check_floorplan``, one registration per map shared by all rules).
Writes ``floor.csv`` (one row per world × seed × path × rule × span) and prints the summary
(mean |relative error| pooled over spans, bias, RMSE) per world × path × rule.

Run: ``python -m stsoslam_offline.bench.floorplan_floor cache CACHE --worlds mine --seeds 1-10``
then ``python -m stsoslam_offline.bench.floorplan_floor evaluate CACHE OUT``.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from stsoslam_offline.config import SlamConfig
from stsoslam_offline.geometry import compose, inverse
from stsoslam_offline.types import LandmarkKind

PATHS = ('refined', 'filter', 'truth')


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(','):
        if '-' in part:
            a, b = part.split('-')
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _simulate(world_name: str, seed: int):
    from stsoslam_offline.simulation.floorplan_world import simulate
    from stsoslam_offline.simulation.worlds import make_world
    w = make_world(world_name)
    log = simulate(w, seed)
    odo_at = {o.stamp: o.pose for o in log.odometry}
    pairs = [(s, odo_at[s.stamp]) for s in log.scans]
    return w, log, pairs


def cache_one(cache: Path, world_name: str, seed: int, base: SlamConfig) -> Path:
    """Run STSOSLAM (+ refinement) on one simulated log and save the paths (module docstring)."""
    from stsoslam_offline.pipeline import run_slam
    from stsoslam_offline.posegraph.refine import refine_result
    path = cache / f'{world_name}_{seed}.npz'
    if path.is_file():
        return path
    _w, log, pairs = _simulate(world_name, seed)
    cfg = dataclasses.replace(base, filter=dataclasses.replace(base.filter, seed=seed))
    c0 = time.process_time()
    res = run_slam(iter(pairs), cfg)
    filt = res.best_trajectory.poses
    lm = res.landmarks
    segs_f = lm.segments[lm.kind == LandmarkKind.LINE]
    ref = refine_result(res, iter(pairs), cfg.refine, cfg.frontend.max_range_m)
    lm2 = ref.landmarks
    segs_r = lm2.segments[lm2.kind == LandmarkKind.LINE]
    cpu = time.process_time() - c0
    truth = compose(inverse(log.truth.poses[0]), log.truth.poses)
    tmp = path.with_name(f'.{path.stem}.{os.getpid()}.tmp.npz')
    np.savez(tmp, refined=ref.trajectory.poses, filter=filt, truth=truth,
             segs_refined=segs_r, segs_filter=segs_f, segs_truth=np.zeros((0, 2, 2)),
             cpu_s=np.array(cpu))
    os.replace(tmp, path)
    return path


def render_maps(scans, poses: np.ndarray, map_cfg):
    """(grid, cloud points (K, 2), cloud counts (K,)) along ``poses``, as a map job would."""
    from stsoslam_offline.mapping.cloud import PointCloudAccumulator
    from stsoslam_offline.mapping.occupancy import render_occupancy
    grid = render_occupancy(scans, poses, map_cfg)
    acc = PointCloudAccumulator(map_cfg.cloud_max_points, map_cfg.cloud_voxel_m)
    for s, p in zip(scans, poses):
        acc.add(s, p)
    pts = acc.points()
    cnt = acc.counts()
    return grid, pts, cnt


def evaluate(cache: Path, out: Path, rules: dict[str, dict], worlds: Sequence[str] | None = None,
             paths: Sequence[str] = PATHS) -> list[dict]:
    """Check every cached run × path × rule; returns the span rows (module docstring).

    ``rules``: name -> keyword arguments of ``check_floorplan`` (plus ``cloud`` = True to pass the
    cloud's points and counts as ``surface_points`` / ``surface_weights``).
    """
    from stsoslam_offline.evaluation.floorplan import check_floorplan, occupied_cell_centres
    base = SlamConfig()
    rows: list[dict] = []
    files = sorted(cache.glob('*.npz'))
    for f in files:
        world, seed = f.stem.rsplit('_', 1)
        if worlds and world not in worlds:
            continue
        w, log, _pairs = _simulate(world, int(seed))
        plan = w.floorplan()
        z = np.load(f)
        for pname in paths:
            poses = z[pname]
            segs = z[f'segs_{pname}']
            grid, cpts, ccnt = render_maps(log.scans, poses, base.map)
            occ = occupied_cell_centres(grid)
            T = None
            for rname, kw in rules.items():
                kw = dict(kw)
                if kw.pop('cloud', False):
                    kw['surface_points'] = cpts
                    kw['surface_weights'] = ccnt if kw.pop('weighted', True) else None
                rep = check_floorplan(segs, occ, poses[0], plan, resolution_m=grid.resolution,
                                      transform=T, **kw)
                T = rep.transform          # one registration per map, shared by the rules
                for c in rep.checks:
                    rows.append({'world': world, 'seed': int(seed), 'path': pname, 'rule': rname,
                                 'span': c.name, 'surveyed_mm': c.surveyed_mm,
                                 'measured_mm': c.measured_mm, 'error_mm': c.error_mm,
                                 'found': c.found, 'source': c.source})
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    if rows:
        wr = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator='\n')
        wr.writeheader()
        wr.writerows(rows)
    tmp = out / f'.floor.csv.{os.getpid()}.tmp'
    tmp.write_text(buf.getvalue())
    os.replace(tmp, out / 'floor.csv')
    return rows


def summary_table(rows: list[dict]) -> str:
    """Markdown: per world × path × rule, seeds, spans found, mean |rel. error| (%), bias, RMSE."""
    keys = sorted({(r['world'], r['path'], r['rule']) for r in rows},
                  key=lambda k: (k[0], PATHS.index(k[1]) if k[1] in PATHS else 9, k[2]))
    lines = ['| world | path | rule | seeds | found | mean rel. error (%) | max (%) | bias (mm) | '
             'sd (mm) | RMSE (mm) |', '|---|---|---|---:|---:|---:|---:|---:|---:|---:|']
    for w, p, rl in keys:
        rs = [r for r in rows if (r['world'], r['path'], r['rule']) == (w, p, rl)]
        ok = [r for r in rs if r['found']]
        e = np.array([r['error_mm'] for r in ok])
        rel = np.array([abs(r['error_mm']) / r['surveyed_mm'] * 100 for r in ok])
        seeds = len({r['seed'] for r in rs})
        if not ok:
            lines.append(f'| {w} | {p} | {rl} | {seeds} | 0/{len(rs)} | — | — | — | — | — |')
            continue
        lines.append(f'| {w} | {p} | {rl} | {seeds} | {len(ok)}/{len(rs)} | {rel.mean():.3f} | '
                     f'{rel.max():.2f} | {e.mean():+.1f} | {e.std():.1f} | '
                     f'{np.sqrt(np.mean(e ** 2)):.1f} |')
    return '\n'.join(lines) + '\n'


RULES: dict[str, dict] = {
    'grid': {},                                   # the checker's grid rule (session 5 default)
    'cloud': {'cloud': True},                     # cloud.ply with counts, default window
    'cloud_unweighted': {'cloud': True, 'weighted': False},   # cloud.ply as written by default
    'cloud_win1': {'cloud': True, 'surface_window_m': 0.05},
    'cloud_win3': {'cloud': True, 'surface_window_m': 0.15},
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.floorplan_floor')
    sub = ap.add_subparsers(dest='cmd', required=True)
    c = sub.add_parser('cache', help='run STSOSLAM once per world × seed, save the paths')
    c.add_argument('cache', type=Path)
    c.add_argument('--worlds', default='mine,office,corridor')
    c.add_argument('--seeds', default='1-10', help='e.g. 1-10 or 1,2,5')
    c.add_argument('--set', action='append', default=[], metavar='SECTION.KEY=VALUE')
    e = sub.add_parser('evaluate', help='check every rule on the cached maps')
    e.add_argument('cache', type=Path)
    e.add_argument('out', type=Path)
    e.add_argument('--worlds', default='')
    e.add_argument('--rules', default='', help='comma-separated names from RULES (default: all)')
    e.add_argument('--paths', default=','.join(PATHS))
    args = ap.parse_args(argv)
    if args.cmd == 'cache':
        from stsoslam_offline.config import load_config
        base = load_config(None, args.set)
        args.cache.mkdir(parents=True, exist_ok=True)
        for w in args.worlds.split(','):
            for s in _seeds(args.seeds):
                cache_one(args.cache, w, s, base)
        return 0
    rules = RULES if not args.rules else {k: RULES[k] for k in args.rules.split(',')}
    worlds = tuple(x for x in args.worlds.split(',') if x) or None
    rows = evaluate(args.cache, args.out, rules, worlds, tuple(args.paths.split(',')))
    table = summary_table(rows)
    tmp = args.out / f'.floor.md.{os.getpid()}.tmp'
    tmp.write_text(table)
    os.replace(tmp, args.out / 'floor.md')
    print(table, end='')   # noqa: T201 (a bench's command-line output)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
