"""The pose-graph refinement (``refine.posegraph``) measured on Intel and the simulated worlds.

    python -m stsoslam_offline.bench.refine --rows OUT_DIR [OUT_DIR ...] --csv FILE [--relations R]
    python -m stsoslam_offline.bench.refine --run intel --data ../shared/data --seeds 0 1 --work DIR --csv FILE
    python -m stsoslam_offline.bench.refine --run office mine corridor --sim-seeds 1 2 --work DIR --csv FILE
    python -m stsoslam_offline.bench.refine --rerefine INTEL_RUN_DIR [...] --data ../shared/data --csv FILE

``--rows`` scores finished ``stsoslam-offline map … --set refine.posegraph=true`` folders: one
run gives both rows, ``refine=off`` from ``trajectory_unrefined.tum`` (the filter's best path)
and ``refine=on`` from ``trajectory.tum``, so the two are compared within one run and one code
snapshot. Columns: relations error all / short / long (with ``--relations``) or ATE RMSE and the
floor-plan check (from run.json: ``groundtruth``/``groundtruth_unrefined``; the floor-plan check
of the refined map only — the unrefined map is not rendered in the same run), the graph's size,
loop edges proposed / accepted / pruned, LM iterations, refinement wall and CPU seconds, and the
whole run's wall seconds. ``--run`` first makes those folders (``mapjob.run_map``, one run at a
time; simulated worlds with ``simulation.worlds`` as ``stsoslam-offline simulate`` does).
Benchmark entry point: it prints.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

FIELDS = ['run', 'seed', 'refine', 'all_trans_m', 'all_rot_deg', 'short_trans_m', 'long_trans_m',
          'relations_used', 'ate_rmse_m', 'span_rmse_mm', 'span_max_abs_mm', 'span_mean_rel_pct',
          'span_max_rel_pct', 'spans_found', 'spans_within_0_5pct', 'nodes',
          'loop_proposed', 'loop_accepted', 'loop_pruned', 'loop_kept', 'odometry_fallback',
          'lm_iterations', 'refine_wall_s', 'refine_cpu_s', 'run_wall_s', 'keyframe_bytes']


def _rel(r: dict | None) -> dict:
    if not r:
        return {}
    return {'all_trans_m': r['translational_m']['mean'], 'all_rot_deg': r['rotational_deg']['mean'],
            'short_trans_m': r['short']['translational_m']['mean'],
            'long_trans_m': r['long']['translational_m']['mean'],
            'relations_used': r['relations_used']}


def _ate(g: dict | None) -> dict:
    return {'ate_rmse_m': g['ate']['translation_m']['rmse']} if g else {}


def _spans(d: dict | None) -> dict:
    """Floor-plan check figures: RMSE / max |error| [mm] and the relative error per found span
    (issue 5's target: <= 0.5 % per span)."""
    if not d:
        return {}
    found = [c for c in d.get('checks', []) if c.get('found')]
    rel = [abs(c['relative_error']) * 100.0 for c in found]
    out = {'span_rmse_mm': d.get('rmse_mm'), 'span_max_abs_mm': d.get('max_abs_error_mm'),
           'spans_found': f"{len(found)}/{d.get('total')}"}
    if rel:
        out.update(span_mean_rel_pct=sum(rel) / len(rel), span_max_rel_pct=max(rel),
                   spans_within_0_5pct=sum(r <= 0.5 for r in rel))
    return out


def folder_rows(out_dir: Path, name: str, seed: int | str, off_dir: Path | None = None) -> list[dict]:
    """Two rows (refine off / on) from one refined run folder's run.json; ``off_dir``, a run of
    the same log with refinement off, gives the off row its floor-plan check."""
    j = json.loads((Path(out_dir) / 'run.json').read_text())
    off_spans = {}
    if off_dir is not None:
        off_spans = _spans(json.loads((Path(off_dir) / 'run.json').read_text()).get('distance_checks'))
    ref = j.get('refine')
    if ref is None:
        raise SystemExit(f'{out_dir}: run.json has no refine section (run with --set refine.posegraph=true)')
    common = {'run': name, 'seed': seed, 'run_wall_s': j['timings_s'].get('total_s')}
    off = {**common, 'refine': 'off', **_rel(j.get('relations_unrefined')),
           **_ate(j.get('groundtruth_unrefined')), **off_spans}
    on = {**common, 'refine': 'on', **_rel(j.get('relations')), **_ate(j.get('groundtruth')),
          **_spans(j.get('distance_checks')), **_refine_columns(ref)}
    return [off, on]


def _refine_columns(ref: dict) -> dict:
    """The refinement's own columns of a row, from its stats (run.json ``refine``)."""
    t = ref.get('timings_s', {})
    return {'nodes': ref.get('nodes'), 'loop_proposed': ref.get('loop_edges_proposed'),
            'loop_accepted': ref.get('loop_edges_accepted'), 'loop_pruned': ref.get('loop_edges_pruned'),
            'loop_kept': ref.get('loop_edges_kept'), 'odometry_fallback': ref.get('odometry_edges_fallback'),
            'lm_iterations': ref.get('optimizer_iterations'), 'refine_wall_s': t.get('total_s'),
            'refine_cpu_s': t.get('total_cpu_s'), 'keyframe_bytes': ref.get('keyframe_points_bytes')}


def _write_csv(path: Path, rows: list[dict]) -> None:
    from stsoslam_offline.atomic import atomic_open
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, 'w') as fh:
        w = csv.DictWriter(fh, FIELDS, extrasaction='ignore', lineterminator='\n')
        w.writeheader()
        for r in rows:
            w.writerow({k: (f'{v:.4f}' if isinstance(v, float) else v) for k, v in r.items()})


def _run_intel(data: Path, seed: int, work: Path) -> Path:
    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import run_map
    out = work / f'intel_s{seed}'
    cfg = load_config(overrides=[f'filter.seed={seed}', 'refine.posegraph=true'])
    run_map(data / 'intel-lab' / 'intel.orig.bag', out, cfg, force=True,
            relations=data / 'intel-lab' / 'intel.relations')
    return out


def _run_world(world: str, seed: int, work: Path, reuse_off: bool = False) -> tuple[Path, Path]:
    """Simulate ``world`` with ``seed`` (as ``stsoslam-offline simulate``) and map it (filter
    seed 0) with refinement on and off; returns both folders. ``reuse_off``: a finished
    refine-off folder already in ``work`` is kept (it does not depend on the refinement's
    code; only valid at the same code snapshot otherwise)."""
    from stsoslam_offline import cli
    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import run_map
    sim = work / f'{world}_sim{seed}'
    if not sim.is_dir():
        rc = cli.main(['simulate', '--world', world, '--seed', str(seed), '-o', str(sim)])
        if rc != 0:
            raise SystemExit(f'simulate --world {world} --seed {seed} failed ({rc})')
    log = next(iter(sorted(sim.glob('*.clf'))))
    outs = []
    for on in ('true', 'false'):
        out = work / f'{world}_s{seed}_refine_{"on" if on == "true" else "off"}'
        if on == 'false' and reuse_off and (out / 'run.json').is_file():
            outs.append(out)
            continue
        cfg = load_config(overrides=[f'refine.posegraph={on}'])
        run_map(log, out, cfg, force=True, groundtruth=sim / 'groundtruth.tum',
                floorplan=sim / 'floorplan.geojson')
        outs.append(out)
    return outs[0], outs[1]


def rerefine_rows(run_dir: Path, log: Path, relations: Path, name: str = 'intel',
                  overrides: list[str] | tuple[str, ...] = ()) -> list[dict]:
    """Refine a finished refined run's filter path (``trajectory_unrefined.tum``, raw
    ``odometry.tum``, its ``config.yaml``; landmarks not moved) again with the refinement code
    and ``RefineConfig`` defaults of this checkout (+ ``overrides``), scored by relations: an
    A/B of refinement code on one fixed filter path, without re-running the filter.
    Two rows: ``refine`` 'off' (the filter path) and 'on'."""
    import numpy as np
    from stsoslam_offline.config import load_config
    from stsoslam_offline.evaluation.relations import evaluate_relations
    from stsoslam_offline.evaluation.trajectory import read_tum
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.posegraph import refine_result
    from stsoslam_offline.types import MapLandmarks
    run_dir = Path(run_dir)
    j = json.loads((run_dir / 'run.json').read_text())
    cfg = load_config(run_dir / 'config.yaml', overrides=list(overrides))
    path, raw = read_tum(run_dir / 'trajectory_unrefined.tum'), read_tum(run_dir / 'odometry.tum')
    empty = MapLandmarks(kind=np.zeros(0, np.int8), means=np.zeros((0, 2)), covs=np.zeros((0, 2, 2)),
                         seen=np.zeros(0, np.int32), segments=np.zeros((0, 2, 2)),
                         ids=np.zeros(0, np.int64))
    # refine_result reads only these three fields of a SlamResult
    result = SimpleNamespace(best_trajectory=path, odometry=raw, landmarks=empty)
    out = refine_result(result, paired_scans(log, cfg), cfg.refine, cfg.frontend.max_range_m)
    ref = out.stats
    common = {'run': name, 'seed': j.get('seed'), 'run_wall_s': None}
    off = {**common, 'refine': 'off', **_rel(evaluate_relations(path, relations))}
    on = {**common, 'refine': 'on', **_rel(evaluate_relations(out.trajectory, relations)),
          **_refine_columns(ref)}
    return [off, on]


def _f(v, fmt: str) -> str:
    try:
        return format(float(v), fmt)
    except (TypeError, ValueError):
        return '–'


def markdown_tables(rows: list[dict]) -> str:
    """Markdown tables of the rows: one for runs scored by relations, one for ground truth."""
    rel = [r for r in rows if r.get('all_trans_m') not in (None, '')]
    gt = [r for r in rows if r.get('ate_rmse_m') not in (None, '') and r.get('all_trans_m') in (None, '')]
    out = []
    if rel:
        out += ['| run | seed | refine | all relations | short / long | rot. | loops kept / proposed '
                '(pruned) | LM it. | refine CPU / wall s |', '|---|---|---|---|---|---|---|---|---|']
        for r in rel:
            on = r.get('refine') == 'on'
            out.append(f"| {r['run']} | {r['seed']} | {r['refine']} | {_f(r['all_trans_m'], '.4f')} m | "
                       f"{_f(r['short_trans_m'], '.4f')} / {_f(r['long_trans_m'], '.4f')} m | "
                       f"{_f(r['all_rot_deg'], '.3f')}° | "
                       + (f"{r.get('loop_kept')} / {r.get('loop_proposed')} ({r.get('loop_pruned')}) | "
                          f"{r.get('lm_iterations')} | {_f(r.get('refine_cpu_s'), '.1f')} / "
                          f"{_f(r.get('refine_wall_s'), '.1f')} |" if on else '| | |'))
        out.append('')
    if gt:
        out += ['| world | sim seed | refine | ATE RMSE | spans: mean / max rel. error | within 0.5 % | '
                'span RMSE | loops kept / proposed | refine CPU s |', '|---|---|---|---|---|---|---|---|---|']
        for r in gt:
            on = r.get('refine') == 'on'
            out.append(f"| {r['run']} | {r['seed']} | {r['refine']} | {_f(r['ate_rmse_m'], '.4f')} m | "
                       f"{_f(r.get('span_mean_rel_pct'), '.2f')} / {_f(r.get('span_max_rel_pct'), '.2f')} % | "
                       f"{r.get('spans_within_0_5pct', '–')} of {r.get('spans_found', '–')} | "
                       f"{_f(r.get('span_rmse_mm'), '.1f')} mm | "
                       + (f"{r.get('loop_kept')} / {r.get('loop_proposed')} | {_f(r.get('refine_cpu_s'), '.2f')} |"
                          if on else '| |'))
        out.append('')
    return '\n'.join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--rows', nargs='+', type=Path, help='refined run folders to score')
    ap.add_argument('--run', nargs='+', choices=('intel', 'office', 'mine', 'corridor'))
    ap.add_argument('--data', type=Path, default=Path('../shared/data'))
    ap.add_argument('--seeds', nargs='+', type=int, default=[0, 1])
    ap.add_argument('--sim-seeds', nargs='+', type=int, default=[1])
    ap.add_argument('--work', type=Path, default=Path('/tmp/bench_refine'))
    ap.add_argument('--csv', type=Path, required=True)
    ap.add_argument('--append', action='store_true', help='add to the CSV instead of replacing it')
    ap.add_argument('--md', type=Path, help='also write the rows as Markdown tables here')
    ap.add_argument('--rerefine', nargs='+', type=Path,
                    help='finished refined Intel run folders: refine their filter path again with '
                         "this checkout's refinement (rerefine_rows); needs --data")
    ap.add_argument('--reuse-off', action='store_true',
                    help='keep finished refine-off folders of the simulated worlds in --work '
                         '(same code snapshot only)')
    a = ap.parse_args(argv)
    rows: list[dict] = []
    if a.append and a.csv.is_file():
        with open(a.csv, newline='') as fh:
            rows = list(csv.DictReader(fh))
    for d in a.rows or []:
        j = json.loads((d / 'run.json').read_text())
        rows += folder_rows(d, d.name, j.get('seed'))
    for d in a.rerefine or []:
        rows += rerefine_rows(d, a.data / 'intel-lab' / 'intel.orig.bag',
                              a.data / 'intel-lab' / 'intel.relations')
    for what in a.run or []:
        seeds = a.seeds if what == 'intel' else a.sim_seeds
        for s in seeds:
            t0 = time.perf_counter()
            if what == 'intel':
                rows += folder_rows(_run_intel(a.data, s, a.work), what, s)
            else:
                on, off = _run_world(what, s, a.work, a.reuse_off)
                rows += folder_rows(on, what, s, off)
            print(f'{what} seed {s}: {time.perf_counter() - t0:.1f} s', file=sys.stderr)
    _write_csv(a.csv, rows)
    if a.md is not None:
        from stsoslam_offline.mapjob import atomic_write_text
        atomic_write_text(a.md, markdown_tables(rows))
    for r in rows:
        print(', '.join(f'{k}={r.get(k)}' for k in FIELDS if r.get(k) not in (None, '')))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
