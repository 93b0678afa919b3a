"""What the simulated floor-plan span errors are made of (issue 5): control, ICP, filter, measurement.

For each world and seed, one simulated log; maps rendered (5 cm grid, default map config) along

* ``truth`` — the true poses: what the grid and the span measurement cost by themselves;
* ``odometry`` — raw wheel odometry (mine: with wheel-slip stretches);
* ``icp_unoriented`` / ``icp`` — the ICP-refined odometry (``frontend.scanmatch``) without / with
  sensor-oriented map normals (``frontend.icp_oriented_normals``; thin walls and door jambs);
* ``<algorithm>_truth_control`` (optional) — the filter's best particle when its control is the
  *true* increments (``frontend.odometry: raw`` fed with the true poses): what the filter does
  with perfect odometry, i.e. the error the filter itself adds.

Per map: span RMSE / signed errors against the plan (``evaluation.floorplan.check_floorplan``),
ATE (positions, frames aligned at the first pose), and for the ICP rows the summed heading error
of the increments. Run ``python -m stsoslam_offline.bench.floorplan_diagnose OUT [--seeds 3]
[--filter-truth-control stsoslam]``; writes ``diagnosis.csv`` and ``DIAGNOSIS.md`` into OUT.
"""
from __future__ import annotations

import argparse
import dataclasses
import io
import csv
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from stsoslam_offline.config import SlamConfig
from stsoslam_offline.evaluation.floorplan import check_floorplan, occupied_cell_centres
from stsoslam_offline.geometry import between, compose, inverse, transform_points, wrap_angle
from stsoslam_offline.types import LandmarkKind


def _atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    tmp.write_text(text)
    os.replace(tmp, path)


def diagnose_one(world_name: str, seed: int, filters: Sequence[str] = (), particles: int = 30,
                 duration_s: float | None = None) -> list[dict]:
    """Rows (one per map × span) for one simulated log; see the module docstring."""
    from stsoslam_offline.frontend.scanmatch import refine_odometry
    from stsoslam_offline.mapping.occupancy import render_occupancy
    from stsoslam_offline.pipeline import run_slam
    from stsoslam_offline.simulation.floorplan_world import simulate
    from stsoslam_offline.simulation.worlds import make_world

    w = make_world(world_name)
    log = simulate(w, seed, duration_s)
    plan = w.floorplan()
    odo_at = {o.stamp: o.pose for o in log.odometry}
    odo = np.array([odo_at[s.stamp] for s in log.scans])
    tr = log.truth.poses
    base = SlamConfig()
    maps: list[tuple[str, np.ndarray, np.ndarray, float]] = [('truth', tr, np.zeros((0, 2, 2)), 0.0),
                                                             ('odometry', odo, np.zeros((0, 2, 2)), 0.0)]
    for name, oriented in (('icp_unoriented', False), ('icp', True)):
        fc = dataclasses.replace(base.frontend, icp_oriented_normals=oriented)
        c0 = time.process_time()
        poses, _ = refine_odometry(log.scans, odo, fc)
        maps.append((name, poses, np.zeros((0, 2, 2)), time.process_time() - c0))
    for alg in filters:
        cfg = dataclasses.replace(
            base, filter=dataclasses.replace(base.filter, algorithm=alg, num_particles=particles, seed=seed),
            frontend=dataclasses.replace(base.frontend, odometry='raw'))
        c0 = time.process_time()
        res = run_slam(iter(list(zip(log.scans, tr))), cfg)
        lm = res.landmarks
        maps.append((f'{alg}_truth_control', res.best_trajectory.poses,
                     lm.segments[lm.kind == LandmarkKind.LINE], time.process_time() - c0))
    rows = []
    ti = between(tr[:-1], tr[1:])
    for name, poses, segs, cpu in maps:
        p = compose(inverse(poses[0]), poses)
        est = transform_points(compose(tr[0], inverse(p[0])), p[:, :2])
        ate = float(np.sqrt(np.mean(np.sum((est - tr[:, :2]) ** 2, axis=1))))
        inc = between(poses[:-1], poses[1:])
        dth = float(np.degrees(np.sum(wrap_angle(inc[:, 2] - ti[:, 2]))))
        grid = render_occupancy(log.scans, p, base.map)
        rep = check_floorplan(segs, occupied_cell_centres(grid), p[0], plan, resolution_m=grid.resolution)
        for c in rep.checks:
            rows.append({'world': world_name, 'seed': seed, 'map': name, 'ate_m': ate,
                         'heading_drift_deg': dth, 'rmse_mm': rep.rmse_mm, 'cpu_s': cpu, 'span': c.name,
                         'surveyed_mm': c.surveyed_mm, 'error_mm': c.error_mm if c.found else None})
    return rows


def _f(v, nd=1) -> str:
    return '' if v is None or (isinstance(v, float) and not np.isfinite(v)) else f'{v:.{nd}f}'


def diagnosis_markdown(rows: list[dict], command: str) -> str:
    lines = ['## What the simulated span errors are made of', '',
             f'Produced by `{command}` (stsoslam_offline/bench/floorplan_diagnose.py). Maps rendered '
             'along the true poses, the raw odometry, the ICP odometry without / with sensor-oriented '
             'normals, and (where run) a filter fed the true increments as its control. Signed span '
             'errors (mm, measured − surveyed); ATE (m); heading drift = summed increment heading '
             'error over the log (deg).', '']
    for w in sorted({r['world'] for r in rows}):
        spans = list(dict.fromkeys(r['span'] for r in rows if r['world'] == w))
        lines += [f'### {w}', '', '| seed | map | ATE (m) | heading drift (deg) | span RMSE (mm) | '
                  + ' | '.join(spans) + ' |', '|---:|---|---:|---:|---:|' + '---:|' * len(spans)]
        keys = list(dict.fromkeys((r['seed'], r['map']) for r in rows if r['world'] == w))
        for seed, m in keys:
            rs = {r['span']: r for r in rows if r['world'] == w and r['seed'] == seed and r['map'] == m}
            r0 = next(iter(rs.values()))
            errs = ' | '.join('not found' if rs[s]['error_mm'] is None else f"{rs[s]['error_mm']:+.0f}"
                              for s in spans)
            lines.append(f"| {seed} | {m} | {r0['ate_m']:.3f} | {r0['heading_drift_deg']:+.2f} | "
                         f"{_f(r0['rmse_mm'])} | {errs} |")
        lines.append('')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.floorplan_diagnose')
    ap.add_argument('out', type=Path)
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--worlds', default='office,mine')
    ap.add_argument('--filter-truth-control', default='',
                    help='comma-separated filters to run with the true increments as control')
    args = ap.parse_args(argv)
    filters = tuple(a for a in args.filter_truth_control.split(',') if a)
    rows: list[dict] = []
    for w in args.worlds.split(','):
        for s in range(1, args.seeds + 1):
            rows += diagnose_one(w, s, filters)
    args.out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator='\n')
    wr.writeheader()
    for r in rows:
        wr.writerow({k: (f'{v:.4f}' if isinstance(v, float) else v) for k, v in r.items()})
    _atomic(args.out / 'diagnosis.csv', buf.getvalue())
    cmd = (f'python -m stsoslam_offline.bench.floorplan_diagnose {args.out} --seeds {args.seeds} '
           f'--worlds {args.worlds}' + (f' --filter-truth-control {args.filter_truth_control}' if filters else ''))
    _atomic(args.out / 'DIAGNOSIS.md', diagnosis_markdown(rows, cmd))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
