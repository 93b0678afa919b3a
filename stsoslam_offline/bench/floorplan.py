"""Surveyed-distance study in the floor-plan simulator: the paper's Table 1 (section 5), simulated.

For each world and seed one log is simulated and every algorithm maps the *same* log (paired);
each map (occupancy grid and point cloud rendered along the best particle's path, as the map job
does, plus its line landmarks) is checked against the world's floor plan with
:func:`~stsoslam_offline.evaluation.floorplan.check_floorplan` — by default (``--surface cloud``)
as ``check`` measures a run folder with ``cloud.ply``: the grid picks each end's wall layer, the
cloud's returns place its surface (weighted by their counts with ``--set map.cloud_counts=true``);
``--surface grid`` is session 5's grid rule.
References: the map rendered along the raw odometry (dead reckoning), along the ICP-refined
odometry that the filters take as their control by default (``frontend.scanmatch``; what the
filter adds over its own input), and along the true poses (what the grid and the measurement
themselves cost).

Run: ``python -m stsoslam_offline.bench.floorplan benchmarks/floorplan [--quick]`` (in chunks:
``--first-seed 6 --seeds 10 --append`` merges into the folder's ``spans.csv``); writes
``spans.csv`` (every span of every run), ``summary.csv`` (per world × algorithm) and
``SECTION.md``. Numbers are measured, nothing is filled in.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import math
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from stsoslam_offline.config import SlamConfig
from stsoslam_offline.evaluation.floorplan import check_floorplan, occupied_cell_centres
from stsoslam_offline.geometry import compose, inverse, transform_points
from stsoslam_offline.types import LandmarkKind

ALGORITHMS = ('stsoslam', 'cdfastslam', 'fastslam2', 'fastslam1')
REFERENCES = ('odometry', 'icp_odometry', 'truth')
OFFICE_TARGET_RMSE_MM = 40.0      # issue 5: STSOSLAM <= 40 mm RMSE on the simulated office
MINE_TARGET_REL_PCT = 0.5         # ... and <= 0.5 % relative error on the mine's spans


def _atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    tmp.write_text(text)
    os.replace(tmp, path)


def _ate(est_xy: np.ndarray, true_poses: np.ndarray) -> float:
    """RMSE of positions after aligning the first poses (the map frame is the first pose)."""
    return float(np.sqrt(np.mean(np.sum((est_xy - true_poses[:, :2]) ** 2, axis=1))))


def render_for_check(scans, poses: np.ndarray, map_cfg, surface: str = 'cloud'):
    """The map products a check reads, rendered along ``poses`` as the map job does.

    Returns:
        ``(grid, surface_points, surface_weights)``: the occupancy grid; with ``surface ==
        'cloud'`` the cloud's voxel centroids (what ``cloud.ply`` holds) and, when
        ``map_cfg.cloud_counts``, their return counts (``cloud.ply``'s ``count``), else None;
        with ``'grid'`` both None (the grid rule alone).
    """
    from stsoslam_offline.mapping.render_pass import RenderPass
    rp = RenderPass(map_cfg)
    for sc, p in zip(scans, poses):
        rp.add(sc, p)
    grid, pts = rp.finish()
    if surface == 'grid':
        return grid, None, None
    if pts.ndim == 2 and pts.shape[1] == 3:
        return grid, pts[:, :2], pts[:, 2]
    return grid, pts, None


def run_one(world_name: str, seed: int, algorithms: Sequence[str], particles: int,
            duration_s: float | None = None, base: SlamConfig | None = None,
            references: Sequence[str] = REFERENCES, surface: str = 'cloud') -> list[dict]:
    """Simulate one log and map/check it with every algorithm and both references.

    ``base`` is the configuration the filters run with (default: the defaults); the references
    use its front end (ICP) and map sections. ``surface``: ``'cloud'`` (the wall surfaces placed
    by the cloud's returns, as ``check`` does on a run folder with ``cloud.ply``; weighted by
    the return counts when ``base.map.cloud_counts``) or ``'grid'`` (session 5's grid rule).

    Returns:
        one dict per (algorithm, span) with the run's summary fields repeated.
    """
    from stsoslam_offline.pipeline import run_slam
    from stsoslam_offline.simulation.floorplan_world import simulate
    from stsoslam_offline.frontend.scanmatch import refine_odometry
    from stsoslam_offline.simulation.worlds import make_world

    w = make_world(world_name)
    log = simulate(w, seed, duration_s)
    plan = w.floorplan()
    odo_at = {o.stamp: o.pose for o in log.odometry}
    pairs = [(s, odo_at[s.stamp]) for s in log.scans]        # simulated scans share odometry stamps
    odo_poses = np.array([p for _, p in pairs])
    base = base or SlamConfig()
    rows: list[dict] = []
    for name in (*algorithms, *references):
        t0 = time.perf_counter()
        c0 = time.process_time()
        segs = np.zeros((0, 2, 2))
        if name == 'truth':
            poses = compose(inverse(log.truth.poses[0]), log.truth.poses)   # map frame = first pose
        elif name == 'odometry':
            poses = compose(inverse(odo_poses[0]), odo_poses)
        elif name == 'icp_odometry':
            icp_poses, _ = refine_odometry(log.scans, odo_poses, base.frontend)
            poses = compose(inverse(icp_poses[0]), icp_poses)
        else:
            cfg = dataclasses.replace(base, filter=dataclasses.replace(
                base.filter, algorithm=name, num_particles=particles, seed=seed))
            res = run_slam(iter(pairs), cfg)
            poses = res.best_trajectory.poses
            lm = res.landmarks
            if base.refine.posegraph:
                # the map job's pose-graph pass (mapjob.refine_run) on the same log
                from stsoslam_offline.posegraph.refine import refine_result
                ref = refine_result(res, iter(pairs), base.refine, base.frontend.max_range_m)
                poses = ref.trajectory.poses
                lm = ref.landmarks
            segs = lm.segments[lm.kind == LandmarkKind.LINE]
        grid, hits, hit_w = render_for_check(log.scans, poses, base.map, surface)
        rep = check_floorplan(segs, occupied_cell_centres(grid), poses[0], plan,
                              resolution_m=grid.resolution, surface_points=hits,
                              surface_weights=hit_w)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        # trajectory error in the plan frame, through the first pose
        est_plan = transform_points(compose(log.truth.poses[0], inverse(poses[0])), poses[:, :2])
        run = {'world': world_name, 'seed': seed, 'algorithm': name, 'scans': len(log.scans),
               'found': rep.found, 'total': rep.total, 'rmse_mm': rep.rmse_mm, 'mae_mm': rep.mae_mm,
               'mean_error_mm': rep.mean_error_mm, 'max_abs_error_mm': rep.max_abs_error_mm,
               'scale': rep.scale, 'rmse_scale_removed_mm': rep.rmse_scale_removed_mm,
               'ate_m': _ate(est_plan, log.truth.poses), 'wall_s': wall, 'cpu_s': cpu}
        for c in rep.checks:
            rows.append({**run, 'span': c.name, 'surveyed_mm': c.surveyed_mm,
                         'measured_mm': c.measured_mm, 'error_mm': c.error_mm, 'span_found': c.found})
    return rows


def _f(v, nd=1) -> str:
    return '' if v is None or (isinstance(v, float) and not math.isfinite(v)) else f'{v:.{nd}f}'


def summarise_rows(rows: list[dict]) -> list[dict]:
    """Per world × algorithm: means over seeds of the run summaries (runs = seeds), the median
    run RMSE, and the relative span errors |error| / surveyed [%] pooled over all found spans of
    all runs (mean, max, and the share within ``MINE_TARGET_REL_PCT``)."""
    order = ALGORITHMS + REFERENCES
    runs: dict[tuple, dict] = {}
    for r in rows:
        runs.setdefault((r['world'], r['algorithm'], r['seed']), r)
    out = []
    keys = sorted({(w, a) for (w, a, _) in runs}, key=lambda k: (k[0], order.index(k[1])
                                                               if k[1] in order else 99))
    for w, a in keys:
        rs = [v for (ww, aa, _), v in runs.items() if ww == w and aa == a]
        rel = np.array([abs(r['error_mm']) / r['surveyed_mm'] * 100.0 for r in rows
                        if r['world'] == w and r['algorithm'] == a and r['span_found']])

        def mean(key):
            vals = [x[key] for x in rs if x[key] is not None]
            return float(np.mean(vals)) if vals else None
        rm = [x['rmse_mm'] for x in rs if x['rmse_mm'] is not None]
        out.append({'world': w, 'algorithm': a, 'runs': len(rs),
                    'found': sum(x['found'] for x in rs), 'total': sum(x['total'] for x in rs),
                    'rmse_mm': mean('rmse_mm'), 'rmse_median_mm': float(np.median(rm)) if rm else None,
                    'mae_mm': mean('mae_mm'), 'mean_error_mm': mean('mean_error_mm'),
                    'max_abs_error_mm': mean('max_abs_error_mm'),
                    'rel_mean_pct': float(rel.mean()) if rel.size else None,
                    'rel_max_pct': float(rel.max()) if rel.size else None,
                    'rel_within_target_pct': float(np.mean(rel <= MINE_TARGET_REL_PCT) * 100.0)
                    if rel.size else None,
                    'scale': mean('scale'),
                    'rmse_scale_removed_mm': mean('rmse_scale_removed_mm'), 'ate_m': mean('ate_m'),
                    'wall_s': mean('wall_s'), 'cpu_s': mean('cpu_s')})
    return out


def targets_markdown(summary: list[dict]) -> list[str]:
    """Plain statement of the issue-5 targets against the STSOSLAM rows of ``summary``."""
    by = {(s['world'], s['algorithm']): s for s in summary}
    lines = ['### Targets (issue 5)', '']
    o = by.get(('office', 'stsoslam'))
    if o is not None and o['rmse_mm'] is not None:
        met = o['rmse_mm'] <= OFFICE_TARGET_RMSE_MM
        lines.append(f"- Office, STSOSLAM ≤ {OFFICE_TARGET_RMSE_MM:.0f} mm RMSE: "
                     f"**{'met' if met else 'not met'}** — {o['rmse_mm']:.1f} mm (mean of {o['runs']} "
                     f"runs; median {o['rmse_median_mm']:.1f} mm; MAE {o['mae_mm']:.1f} mm; "
                     f"{o['found']}/{o['total']} spans found).")
    m = by.get(('mine', 'stsoslam'))
    if m is not None and m['rel_mean_pct'] is not None:
        met_mean = m['rel_mean_pct'] <= MINE_TARGET_REL_PCT
        met_all = m['rel_max_pct'] <= MINE_TARGET_REL_PCT and m['found'] == m['total']
        t = by.get(('mine', 'truth'))
        ref = (f" For reference the map rendered from the true poses gives {t['rel_mean_pct']:.2f} % "
               f"mean / {t['rel_max_pct']:.2f} % max ({t['rel_within_target_pct']:.0f} % of spans "
               "within the target): the grid and the measurement alone use most of the budget."
               if t is not None and t['rel_mean_pct'] is not None else '')
        lines.append(f"- Mine, STSOSLAM ≤ {MINE_TARGET_REL_PCT} % relative error per span: mean "
                     f"{m['rel_mean_pct']:.2f} % (**{'met' if met_mean else 'not met'}** as a mean), "
                     f"max {m['rel_max_pct']:.2f} % (**{'met' if met_all else 'not met'}** for every "
                     f"span); {m['rel_within_target_pct']:.0f} % of the {m['found']} found spans are "
                     f"within {MINE_TARGET_REL_PCT} %; RMSE {m['rmse_mm']:.1f} mm, MAE "
                     f"{m['mae_mm']:.1f} mm.{ref}")
    lines.append('')
    return lines


def per_span_markdown(rows: list[dict]) -> list[str]:
    """Per world: for each span, the mean |relative error| [%] over the seeds per algorithm, the
    largest one (with its seed) and the truth-pose map's — which spans carry the error, and how
    much of it the grid and the measurement cost by themselves (the ``truth`` column)."""
    lines: list[str] = []
    order = (*ALGORITHMS, *REFERENCES)
    for w in sorted({r['world'] for r in rows}):
        rw = [r for r in rows if r['world'] == w]
        algs = [a for a in order if any(r['algorithm'] == a for r in rw)]
        spans = list(dict.fromkeys(r['span'] for r in rw))
        sv = {r['span']: r['surveyed_mm'] for r in rw}
        lines += [f'### {w}: relative span error per span, mean over seeds (%; largest, with its seed)', '',
                  '| span | surveyed (mm) | ' + ' | '.join(algs) + ' |',
                  '|---|---:|' + '---:|' * len(algs)]
        for sp in spans:
            cells = []
            for a in algs:
                v = [(abs(r['error_mm']) / r['surveyed_mm'] * 100.0, r['seed']) for r in rw
                     if r['span'] == sp and r['algorithm'] == a and r['span_found']]
                n_all = sum(1 for r in rw if r['span'] == sp and r['algorithm'] == a)
                if not v:
                    cells.append(f'not found ×{n_all}')
                    continue
                mx = max(v)
                miss = '' if len(v) == n_all else f', {n_all - len(v)} not found'
                cells.append(f'{np.mean([x for x, _ in v]):.2f} ({mx[0]:.2f}, s{mx[1]}{miss})')
            lines.append(f'| {sp} | {sv[sp]:.0f} | ' + ' | '.join(cells) + ' |')
        lines.append('')
    return lines


def rows_from_csv(path: str | os.PathLike) -> list[dict]:
    """The rows of a ``spans.csv`` this module wrote, with numbers and flags typed again."""
    ints = ('seed', 'scans', 'found', 'total')
    out = []
    with open(path, newline='') as fh:
        for r in csv.DictReader(fh):
            row: dict = {}
            for k, v in r.items():
                if k in ints:
                    row[k] = int(v)
                elif k in ('world', 'algorithm', 'span'):
                    row[k] = v
                elif k == 'span_found':
                    row[k] = v == 'True'
                else:
                    row[k] = float(v) if v != '' else None
            out.append(row)
    return out


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator='\n')
        w.writeheader()
        for r in rows:
            w.writerow({k: (_f(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def section_markdown(rows: list[dict], summary: list[dict], command: str, particles: int,
                     overrides: Sequence[str] = (), base: SlamConfig | None = None,
                     surface: str = 'cloud') -> str:
    """The Markdown section; ``overrides`` (``--set`` items) are named in the title and text,
    ``base`` (the configuration run; default: the defaults) gives the odometry / loop closure named."""
    fe = (base or SlamConfig()).frontend
    refined = (base or SlamConfig()).refine.posegraph
    title = ('defaults: ' if not overrides else f"overrides {', '.join(overrides)}: ")
    lines = ['## Surveyed distances in simulated floor-plan worlds (Table 1, simulated) — ' + title
             + f"{'ICP' if fe.odometry == 'icp' else 'raw wheel'} odometry, loop closure "
             f"{'on' if fe.loop_closure else 'off'}"
             + (', pose-graph refinement on' if refined else ''), '',
             f'Produced by `{command}` (stsoslam_offline/bench/floorplan.py). Every algorithm maps the '
             f"same simulated log per seed ({particles} particles, "
             f"{'default config' if not overrides else 'default config but ' + ', '.join(overrides)}); "
             'the map (occupancy grid '
             'rendered along the best particle\'s path'
             + (' as refined by the pose graph (refine.posegraph, posegraph.refine_result, as the '
                'map job does)' if refined else '')
             + ', 5 cm cells, plus line landmarks) is checked against '
             'the world\'s floor plan: each span is measured in the map between the wall surfaces found '
             'near its ends (evaluation/floorplan.py; '
             + ('the grid picks each end\'s wall layer, the cloud\'s scan returns (cloud.ply) place '
                'its surface, ' + ('weighted by their counts (map.cloud_counts)'
                                   if (base or SlamConfig()).map.cloud_counts else
                                   'unweighted voxel centroids')
                if surface == 'cloud' else 'the grid rule alone')
             + '). `odometry` is the map rendered along raw odometry, '
             '`truth` along the true poses (the grid\'s own measurement error). Errors are signed '
             '(measured − surveyed); `scale` is the least-squares factor measured/surveyed.', '']
    worlds = sorted({r['world'] for r in rows})
    for w in worlds:
        seeds = sorted({r['seed'] for r in rows if r['world'] == w})
        s0 = seeds[0]
        algs = [a for a in (*ALGORITHMS, *REFERENCES) if any(r['algorithm'] == a and r['world'] == w for r in rows)]
        spans = [r['span'] for r in rows if r['world'] == w and r['seed'] == s0 and r['algorithm'] == algs[0]]
        lines += [f'### {w}, seed {s0}: measured span lengths (mm)', '',
                  '| | ' + ' | '.join(spans) + ' |', '|-|' + '-:|' * len(spans)]
        sv = {r['span']: r['surveyed_mm'] for r in rows if r['world'] == w and r['seed'] == s0}
        lines.append('| surveyed | ' + ' | '.join(f'{sv[s]:.0f}' for s in spans) + ' |')
        for a in algs:
            m = {r['span']: r['measured_mm'] for r in rows
                 if r['world'] == w and r['seed'] == s0 and r['algorithm'] == a}
            lines.append(f'| {a} | ' + ' | '.join('not found' if m[s] is None else f'{m[s]:.0f}'
                                                   for s in spans) + ' |')
        lines.append('')
    lines += ['### Summary over seeds (means of per-run statistics; relative errors pooled over spans)', '',
              '| world | algorithm | runs | spans found | RMSE (mm) | RMSE median (mm) | MAE (mm) | '
              'bias (mm) | max abs (mm) | rel. error mean (%) | rel. error max (%) | spans ≤ 0.5 % | '
              'scale | RMSE scale removed (mm) | ATE (m) | wall (s) | CPU (s) |',
              '|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|']
    for s in summary:
        within = '' if s['rel_within_target_pct'] is None else f"{s['rel_within_target_pct']:.0f} %"
        lines.append(f"| {s['world']} | {s['algorithm']} | {s['runs']} | {s['found']}/{s['total']} | "
                     f"{_f(s['rmse_mm'])} | {_f(s['rmse_median_mm'])} | {_f(s['mae_mm'])} | "
                     f"{_f(s['mean_error_mm'])} | {_f(s['max_abs_error_mm'])} | "
                     f"{_f(s['rel_mean_pct'], 2)} | {_f(s['rel_max_pct'], 2)} | {within} | "
                     f"{_f(s['scale'], 4)} | {_f(s['rmse_scale_removed_mm'])} | {_f(s['ate_m'], 3)} | "
                     f"{_f(s['wall_s'])} | {_f(s['cpu_s'])} |")
    lines.append('')
    lines += per_span_markdown(rows)
    lines += targets_markdown(summary)
    lines += ['Wall times on the shared 2-core development machine (other jobs running); CPU time '
              'beside them. The references (odometry, icp_odometry, truth) only (refine,) render and check.', '']
    return '\n'.join(lines)


def run_floorplan_bench(out_dir: str | os.PathLike, worlds: Sequence[str] = ('office', 'mine'),
                        seeds: Sequence[int] = (1, 2, 3), algorithms: Sequence[str] = ALGORITHMS,
                        particles: int = 30, duration_s: float | None = None,
                        command: str = 'python -m stsoslam_offline.bench.floorplan benchmarks/floorplan',
                        base: SlamConfig | None = None, overrides: Sequence[str] = (),
                        references: Sequence[str] = REFERENCES, surface: str = 'cloud',
                        append: bool = False) -> dict:
    """Run the study and write ``spans.csv``, ``summary.csv`` and ``SECTION.md`` into ``out_dir``.

    Args:
        surface: the span measurement's surface rule (``run_one``).
        append: keep the rows of ``out_dir/spans.csv`` for the (world, seed, algorithm) runs
            not run now (a study run in chunks, e.g. seeds 1-5 then 6-10).
    Returns:
        ``{'rows': [...], 'summary': [...], 'files': [paths]}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    for w in worlds:
        for s in seeds:
            rows += run_one(w, s, algorithms, particles, duration_s, base, references, surface)
    if append and (out / 'spans.csv').is_file():
        done = {(r['world'], r['seed'], r['algorithm']) for r in rows}
        old = [r for r in rows_from_csv(out / 'spans.csv')
               if (r['world'], r['seed'], r['algorithm']) not in done]
        rows = sorted(old + rows, key=lambda r: (r['world'], r['seed']))   # stable: spans in order
    summary = summarise_rows(rows)
    files = [out / 'spans.csv', out / 'summary.csv', out / 'SECTION.md']
    _atomic(files[0], _csv(rows))
    _atomic(files[1], _csv(summary))
    _atomic(files[2], section_markdown(rows, summary, command, particles, overrides, base, surface))
    return {'rows': rows, 'summary': summary, 'files': files}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.floorplan')
    ap.add_argument('out', type=Path)
    ap.add_argument('--quick', action='store_true', help='office only, one seed')
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--first-seed', type=int, default=1,
                    help='run seeds FIRST_SEED..SEEDS (with --append: a study run in chunks)')
    ap.add_argument('--append', action='store_true',
                    help='merge into OUT/spans.csv (runs of other seeds / worlds / algorithms kept)')
    ap.add_argument('--surface', choices=('cloud', 'grid'), default='cloud',
                    help="wall-surface rule of the span measurement: 'cloud' (the default: the "
                         "cloud's returns place the surface in the wall layer the grid picks, "
                         "weighted by their counts with --set map.cloud_counts=true) or 'grid' "
                         "(session 5's grid rule)")
    ap.add_argument('--particles', type=int, default=30)
    ap.add_argument('--algorithms', default=','.join(ALGORITHMS),
                    help='comma-separated filters to run (default: all four)')
    ap.add_argument('--worlds', default='office,mine')
    ap.add_argument('--no-references', action='store_true',
                    help='skip the odometry / icp_odometry / truth maps (option studies)')
    ap.add_argument('--set', action='append', default=[], metavar='SECTION.KEY=VALUE',
                    help='config override for every filter run (repeatable; default: the defaults)')
    ap.add_argument('--from-csv', action='store_true',
                    help='rebuild summary.csv and SECTION.md from OUT/spans.csv (no runs); give the '
                         'options of the run that wrote it so the command in SECTION.md is its own')
    args = ap.parse_args(argv)
    from stsoslam_offline.config import load_config
    base = load_config(None, args.set)
    worlds = tuple(w for w in args.worlds.split(',') if w)
    extra = ('' if worlds == ('office', 'mine') else f' --worlds {args.worlds}') \
        + ''.join(f' --set {x}' for x in args.set) \
        + ('' if args.surface == 'cloud' else f' --surface {args.surface}')
    algs = tuple(a for a in args.algorithms.split(',') if a)
    bad = [a for a in algs if a not in ALGORITHMS]
    if bad:
        ap.error(f"unknown algorithm(s) {', '.join(bad)}; expected some of {', '.join(ALGORITHMS)}")
    alg_opt = '' if algs == ALGORITHMS else f' --algorithms {args.algorithms}'
    refs = () if args.no_references else REFERENCES
    if args.no_references:
        alg_opt += ' --no-references'
    if args.from_csv:
        rows = rows_from_csv(args.out / 'spans.csv')
        summary = summarise_rows(rows)
        _atomic(args.out / 'summary.csv', _csv(summary))
        _atomic(args.out / 'SECTION.md', section_markdown(
            rows, summary, f'python -m stsoslam_offline.bench.floorplan {args.out} --seeds {args.seeds}'
                           f'{alg_opt}{extra}', args.particles, tuple(args.set), base, args.surface))
        return 0
    if args.quick:
        run_floorplan_bench(args.out, worlds=('office',), seeds=(1,), particles=args.particles,
                            algorithms=algs, base=base, overrides=tuple(args.set), references=refs,
                            surface=args.surface,
                            command=f'python -m stsoslam_offline.bench.floorplan {args.out} --quick{alg_opt}{extra}')
    else:
        run_floorplan_bench(args.out, worlds=worlds,
                            seeds=tuple(range(args.first_seed, args.seeds + 1)),
                            particles=args.particles, algorithms=algs, base=base,
                            overrides=tuple(args.set), references=refs, surface=args.surface,
                            append=args.append,
                            command=f'python -m stsoslam_offline.bench.floorplan {args.out} '
                                    f'--seeds {args.seeds}{alg_opt}{extra}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
