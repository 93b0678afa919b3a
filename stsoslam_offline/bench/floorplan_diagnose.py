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
import json
import math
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


# --------------------------------------------------------------------------- association trace

def _wall_rects(world) -> list[tuple[int, float, float, float, float]]:
    """(polyline index, x0, y0, x1, y1) of the rectangular wall polylines (boundary, pillars):
    their unjagged first vertex and the vertex farthest from it are opposite corners."""
    out = []
    for k, pl in enumerate(world.wall_polylines):
        if len(pl) <= 8:
            continue                                    # rubble heaps (pentagons), not sides
        x0, y0 = pl[0]
        far = pl[int(np.argmax(np.hypot(pl[:, 0] - x0, pl[:, 1] - y0)))]
        out.append((k, min(x0, far[0]), min(y0, far[1]), max(x0, far[0]), max(y0, far[1])))
    return out


def wall_label(rects, seg: np.ndarray, max_dist_m: float = 0.6) -> int:
    """Which rectangle side (4·polyline + side: 0 south, 1 east, 2 north, 3 west) a world-frame
    segment (2, 2) lies on: direction within 20° of the side, midpoint within ``max_dist_m`` of
    it and within its extent ±1 m; −1 when none (rubble, dust, a mixed fit)."""
    m = seg.mean(axis=0)
    dv = seg[1] - seg[0]
    ang = math.atan2(dv[1], dv[0]) % math.pi
    horiz = min(ang, math.pi - ang) < math.radians(20)
    vert = abs(ang - math.pi / 2) < math.radians(20)
    best, lab = max_dist_m, -1
    for k, x0, y0, x1, y1 in rects:
        cand = []
        if horiz and x0 - 1 <= m[0] <= x1 + 1:
            cand += [(abs(m[1] - y0), 0), (abs(m[1] - y1), 2)]
        if vert and y0 - 1 <= m[1] <= y1 + 1:
            cand += [(abs(m[0] - x1), 1), (abs(m[0] - x0), 3)]
        for dist, s in cand:
            if dist < best:
                best, lab = dist, 4 * k + s
    return lab


def corner_label(rects, p: np.ndarray, max_dist_m: float = 0.8) -> int:
    """10000 + 4·polyline + corner index of the rectangle corner nearest world point ``p``; −1."""
    best, lab = max_dist_m, -1
    for k, x0, y0, x1, y1 in rects:
        for c, (cx, cy) in enumerate(((x0, y0), (x1, y0), (x1, y1), (x0, y1))):
            d = math.hypot(p[0] - cx, p[1] - cy)
            if d < best:
                best, lab = d, 10000 + 4 * k + c
    return lab


UNLABELLED = 99999


def trace_association(world_name: str, seed: int, cfg: SlamConfig | None = None,
                      particles: int = 30) -> dict:
    """Association along the final best particle's lineage, judged by the simulator's walls.

    The filter runs with the *true* increments as control (as ``<alg>_truth_control``, loop
    closure as configured). Every observation is labelled, from the true pose, with the wall it
    lies on (a side of the boundary or of a pillar, ``wall_label``; corners by the nearest
    rectangle corner) and the label travels into the landmark it creates through the
    observation ``ids`` — under unknown association the filter only stores ids, it never reads
    them. Along the lineage of the final best particle it then counts: associations to a
    landmark created from another wall (mis-association), associations whose runner-up landmark
    was inside ``gate_reject`` too (ambiguous; by the d² difference), and observations of a wall
    the particle already has a confirmed landmark for that were *not* associated to it (missed
    re-association: why — outside the gate, or inside it but excluded by mutual exclusion /
    the candidate list / the extent check), with the pose error at that moment.

    Returns:
        dict of counts, the pose-error timeline (s, m, deg) and the ATE (m).
    """
    import stsoslam_offline.filters.framework as framework
    from stsoslam_offline.filters import make_filter
    from stsoslam_offline.frontend.extract import extract_observations
    from stsoslam_offline.models.motion import make_motion_model
    from stsoslam_offline.pipeline import _filter_config_for
    from stsoslam_offline.simulation.floorplan_world import simulate
    from stsoslam_offline.simulation.worlds import make_world
    from stsoslam_offline.types import ControlInput

    w = make_world(world_name)
    log = simulate(w, seed)
    scans, tr = log.scans, log.truth.poses
    rects = _wall_rects(w)
    base = cfg or SlamConfig()
    cfg = dataclasses.replace(
        base, filter=dataclasses.replace(base.filter, num_particles=particles, seed=seed),
        frontend=dataclasses.replace(base.frontend, odometry='raw'))
    fc = cfg.filter
    slam = make_filter(_filter_config_for(cfg, scans[0]), make_motion_model(cfg.motion))
    closer = None
    if cfg.frontend.loop_closure:
        from stsoslam_offline.frontend.loop_closure import LoopCloser
        closer = LoopCloser(cfg.frontend)
    rng = np.random.default_rng(seed)
    loop_rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    records: list[dict | None] = []
    original = framework.associate_unknown

    def recording(xbar, U, lm, obs, models, innov, gate_reject, gate_augment, K, gap, *a, **kw):
        kw['return_d2'] = True
        assoc, d2 = original(xbar, U, lm, obs, models, innov, gate_reject, gate_augment, K, gap, *a, **kw)
        _, d2_all = original(xbar, U, lm, obs, models, innov, gate_reject, gate_augment, 10 ** 6,
                             1e9, *a, **kw)                     # every landmark, no extent check
        _, d2_ext = original(xbar, U, lm, obs, models, innov, gate_reject, gate_augment, 10 ** 6,
                             gap, *a, **kw)                     # every landmark, extent check
        P, M, L = d2.shape
        d2_taken = np.full((P, M), np.inf)
        d2_rest = d2.copy()
        pp, jj = np.nonzero(assoc >= 0)
        d2_taken[pp, jj] = d2[pp, jj, assoc[pp, jj]]
        d2_rest[pp, jj, assoc[pp, jj]] = np.inf
        records.append(dict(assoc=assoc, d2_taken=d2_taken, runner=d2_rest.argmin(axis=-1) if L else None,
                            d2_runner=d2_rest.min(axis=-1) if L else np.full((P, M), np.inf),
                            d2_all=d2_all, d2_ext=d2_ext, lm_ids=lm.ids.copy(),
                            seen=lm.seen.copy(), obs_ids=obs.ids.copy(), kind=obs.kind.copy()))
        return assoc, None

    poses, parents, stamps, at = [], [], [], []
    min_d, min_a = cfg.frontend.min_update_distance_m, math.radians(cfg.frontend.min_update_angle_deg)
    state, last = None, None
    framework.associate_unknown = recording
    try:
        for i, scan in enumerate(scans):
            if state is None:
                state, u = slam.initial_state(particles, np.zeros(3)), np.zeros(3)
            else:
                u = between(last, tr[i])
                if math.hypot(u[0], u[1]) < min_d and abs(u[2]) < min_a:
                    continue
            obs = extract_observations(scan, cfg.frontend)
            ids = np.full(obs.count, UNLABELLED, np.int64)
            for j in range(obs.count):
                if obs.kind[j] == LandmarkKind.LINE:
                    lab = wall_label(rects, transform_points(tr[i], obs.endpoints[j]))
                else:
                    r, b = obs.z[j]
                    lab = corner_label(rects, transform_points(tr[i], np.array([[r * math.cos(b), r * math.sin(b)]]))[0])
                ids[j] = lab if lab >= 0 else UNLABELLED
            obs = dataclasses.replace(obs, ids=ids)
            n_rec = len(records)
            if closer is not None:
                state = closer.correct(slam, state, u, obs, loop_rng)
            state, info = slam.step(state, ControlInput(u, 0.0), obs, rng)
            if closer is not None:
                closer.after_step(info.parents)
            if len(records) == n_rec:
                records.append(None)
            poses.append(state.poses.copy())
            parents.append(info.parents)
            stamps.append(scan.stamp - scans[0].stamp)
            at.append(i)
            last = tr[i]
    finally:
        framework.associate_unknown = original
    n = len(poses)
    idx = np.empty(n, int)
    idx[-1] = int(np.argmax(state.log_weights))
    for t in range(n - 1, 0, -1):
        idx[t - 1] = parents[t][idx[t]] if parents[t] is not None else idx[t]
    est = compose(tr[0], np.array([poses[t][idx[t]] for t in range(n)]))
    tw = tr[at]
    err = np.hypot(*(est[:, :2] - tw[:, :2]).T)
    herr = np.degrees(wrap_angle(est[:, 2] - tw[:, 2]))
    counts: dict[str, int] = {k: 0 for k in (
        'associations', 'wrong_wall', 'unlabelled', 'runner_up_in_gate', 'runner_up_in_gate_same_wall',
        'runner_up_in_gate_diff_lt_2', 'missed', 'missed_outside_gate', 'missed_outside_gate_new',
        'missed_inside_gate_excluded', 'missed_extent')}
    first_missed_new = None
    for t in range(n):
        r = records[t]
        if r is None:
            continue
        p = parents[t][idx[t]] if parents[t] is not None else idx[t]
        for j in range(r['obs_ids'].size):
            a, oid = int(r['assoc'][p, j]), int(r['obs_ids'][j])
            if a >= 0:
                lid = int(r['lm_ids'][p, a])
                counts['associations'] += 1
                if UNLABELLED in (lid, oid):
                    counts['unlabelled'] += 1
                elif lid != oid:
                    counts['wrong_wall'] += 1
                if r['d2_runner'][p, j] < fc.gate_reject:
                    counts['runner_up_in_gate'] += 1
                    counts['runner_up_in_gate_same_wall'] += int(r['lm_ids'][p, r['runner'][p, j]] == lid)
                    counts['runner_up_in_gate_diff_lt_2'] += int(r['d2_runner'][p, j] - r['d2_taken'][p, j] < 2.0)
                continue
            if oid == UNLABELLED:
                continue
            same = np.flatnonzero((r['lm_ids'][p] == oid) & (r['seen'][p] >= fc.landmark_min_seen)
                                  & np.isfinite(r['d2_all'][p, j]))
            if same.size == 0:
                continue
            s = same[np.argmin(r['d2_all'][p, j, same])]
            counts['missed'] += 1
            if r['d2_all'][p, j, s] >= fc.gate_reject:
                counts['missed_outside_gate'] += 1
                if a == NEW_CODE:
                    counts['missed_outside_gate_new'] += 1
                    if first_missed_new is None:
                        first_missed_new = (stamps[t], float(err[t]), float(herr[t]))
            elif not np.isfinite(r['d2_ext'][p, j, s]):
                counts['missed_extent'] += 1
            else:
                counts['missed_inside_gate_excluded'] += 1
    return {'world': world_name, 'seed': seed, 'counts': counts, 'ate_m': float(np.sqrt(np.mean(err ** 2))),
            'final_error_m': float(err[-1]), 'max_error_m': float(err.max()),
            'timeline': [(stamps[t], float(err[t]), float(herr[t])) for t in range(n)],
            'first_duplicate': first_missed_new}


NEW_CODE = -1


def trace_markdown(traces: list[dict], command: str) -> str:
    """A Markdown table of ``trace_association`` results."""
    lines = ['## Association along the best particle (true increments as control)', '',
             f'Produced by `{command}` (stsoslam_offline/bench/floorplan_diagnose.py, '
             '`trace_association`). Walls = sides of the boundary / pillar rectangles, from the '
             'simulator; "missed" = an observation of a wall the particle already holds a confirmed '
             'landmark for, not associated to it; "dup" = of those, a new (duplicate) landmark.', '',
             '| world | seed | ATE (m) | final err (m) | assoc. | wrong wall | runner-up in gate (same wall; Δd² < 2) '
             '| missed | outside gate (dup) | in gate, excluded | extent | first dup at (s, err m, heading deg) |',
             '|---|---:|---:|---:|---:|---:|---|---:|---|---:|---:|---|']
    for tr in traces:
        c = tr['counts']
        fd = tr['first_duplicate']
        fds = '' if fd is None else f'{fd[0]:.0f} s, {fd[1]:.2f} m, {fd[2]:+.1f}°'
        lines.append(f"| {tr['world']} | {tr['seed']} | {tr['ate_m']:.3f} | {tr['final_error_m']:.3f} | "
                     f"{c['associations']} | {c['wrong_wall']} | {c['runner_up_in_gate']} "
                     f"({c['runner_up_in_gate_same_wall']}; {c['runner_up_in_gate_diff_lt_2']}) | "
                     f"{c['missed']} | {c['missed_outside_gate']} ({c['missed_outside_gate_new']}) | "
                     f"{c['missed_inside_gate_excluded']} | {c['missed_extent']} | {fds} |")
    lines.append('')
    return '\n'.join(lines)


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
    ap.add_argument('--trace-association', action='store_true',
                    help='only trace the association along the best particle (truth control, '
                         'default filter) against the simulator\'s walls: ASSOCIATION.md / .json')
    ap.add_argument('--set', action='append', default=[], metavar='filter.KEY=VALUE',
                    help='filter config override for --trace-association (repeatable)')
    args = ap.parse_args(argv)
    if args.trace_association:
        from stsoslam_offline.config import load_config
        cfg = load_config(None, args.set) if args.set else SlamConfig()
        traces = [trace_association(w, s, cfg) for w in args.worlds.split(',')
                  for s in range(1, args.seeds + 1)]
        args.out.mkdir(parents=True, exist_ok=True)
        cmd = (f'python -m stsoslam_offline.bench.floorplan_diagnose {args.out} --trace-association '
               f'--seeds {args.seeds} --worlds {args.worlds}' + ''.join(f' --set {x}' for x in args.set))
        _atomic(args.out / 'ASSOCIATION.md', trace_markdown(traces, cmd))
        _atomic(args.out / 'association.json', json.dumps(traces, indent=1))
        return 0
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
