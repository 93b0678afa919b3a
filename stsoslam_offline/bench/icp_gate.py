"""What the ICP local-map quality gate (``frontend.icp_gate``) fires on, and its effect on Intel.

    python -m stsoslam_offline.bench.icp_gate --out benchmarks/icp_gate
    python -m stsoslam_offline.bench.icp_gate --rows OUT_DIR [OUT_DIR ...]

The first form runs ``IcpOdometry`` alone (no filter) over ``intel.orig.bag`` with the gate off
and on and writes ``icp_only.csv``: relations error (all / short / long, and the 49 relations
ending after t = 2,645 s from the log's start), the ICP-minus-raw-odometry heading change over
t = 2,643-2,652 s, how many matches the gate refused and at which times, CPU and wall seconds.
The second form scores finished ``stsoslam-offline map`` output folders (``trajectory.tum`` =
best particle, ``trajectory_filtered.tum`` = weighted mean, ``run.json`` counters) and prints
CSV rows in the column order of ``benchmarks/intel_acceptance/relations.csv`` (CPU and wall time
are not in run.json and are left empty). Benchmark entry point: it prints.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

LATE_AFTER_S = 2645.0          # the 49 relations whose second scan is after this (log time)
TURN_WINDOW_S = (2643.0, 2652.0)
ACCEPTANCE_FIELDS = ['spec', 'wall_s', 'cpu_s', 'loop_closure_s', 'loop_closure_cpu_s', 'landmarks',
                     'updates', 'best_all_trans_m', 'best_all_rot_deg', 'best_short_trans_m',
                     'best_long_trans_m', 'mean_all_trans_m', 'mean_all_rot_deg', 'mean_short_trans_m',
                     'mean_long_trans_m', 'loop_checks', 'loop_corrections', 'seed',
                     'filtered_all_trans_m', 'filtered_all_rot_deg', 'filtered_short_trans_m',
                     'filtered_long_trans_m', 'loop_corrections_best_path', 'measured']


def icp_only_rows(data: Path, variants: dict[str, dict]) -> list[dict]:
    """ICP odometry alone over Intel per variant (FrontendConfig overrides); one row each."""
    from stsoslam_offline.bench.frontend import load_intel
    from stsoslam_offline.config import FrontendConfig
    from stsoslam_offline.evaluation.relations import evaluate_relations, read_relations, relation_errors
    from stsoslam_offline.frontend.scanmatch import IcpOdometry
    from stsoslam_offline.types import Trajectory

    scans, stamps, odo = load_intel(data)
    rel_path = data / 'intel-lab' / 'intel.relations'
    rel = read_relations(rel_path)
    t0 = stamps[0]
    i0, i1 = np.searchsorted(stamps - t0, TURN_WINDOW_S)
    rows = []
    for name, kw in variants.items():
        icp = IcpOdometry(dataclasses.replace(FrontendConfig(), **kw))
        c, w = time.process_time(), time.perf_counter()
        out = np.array([icp.update(s, p) for s, p in zip(scans, odo)])
        cpu, wall = time.process_time() - c, time.perf_counter() - w
        tr = Trajectory(stamps, out)
        r = evaluate_relations(tr, rel_path)
        e = relation_errors(tr, rel)
        late = e['used'] & (rel.t2 - t0 > LATE_AFTER_S)
        turn = (out[i1, 2] - out[i0, 2]) - (odo[i1, 2] - odo[i0, 2])
        g = icp.gate.as_dict() if icp.gate is not None else {'refused': 0, 'refused_stamps': []}
        rows.append({'variant': name,
                     'settings': ' '.join(f'{k}={v}' for k, v in kw.items()) or 'defaults',
                     'all_trans_m': round(r['translational_m']['mean'], 4),
                     'all_rot_deg': round(r['rotational_deg']['mean'], 3),
                     'short_trans_m': round(r['short']['translational_m']['mean'], 4),
                     'long_trans_m': round(r['long']['translational_m']['mean'], 4),
                     'late_n': int(late.sum()),
                     'late_trans_m': round(float(e['trans_m'][late].mean()), 3),
                     'late_rot_deg': round(float(e['rot_deg'][late].mean()), 2),
                     'turn_vs_odometry_deg': round(math.degrees((turn + math.pi) % (2 * math.pi) - math.pi), 1),
                     'refused': g['refused'],
                     'refused_at_s': ' '.join(f'{t - t0:.2f}' for t in g['refused_stamps']),
                     'matched': icp.stats.matched, 'cpu_s': round(cpu, 2), 'wall_s': round(wall, 2)})
    return rows


def run_folder_row(out_dir: Path, relations: Path, spec: str, measured: str) -> dict:
    """One acceptance row (``ACCEPTANCE_FIELDS``) from a finished ``map`` output folder."""
    from stsoslam_offline.evaluation.relations import evaluate_relations
    from stsoslam_offline.evaluation.trajectory import read_tum

    rj = json.loads((out_dir / 'run.json').read_text())
    t, c = rj['timings_s'], rj['counts']
    row = {'spec': spec, 'loop_closure_s': round(t.get('slam.loop_closure_s', 0.0), 2),
           'loop_closure_cpu_s': round(t.get('slam.loop_closure_cpu_s', 0.0), 2),
           'landmarks': c['landmarks'], 'updates': c['updates'], 'loop_checks': c.get('loop_checks', ''),
           'loop_corrections': c.get('loop_corrections', ''), 'seed': rj.get('seed', ''),
           'loop_corrections_best_path': c.get('loop_corrections_best_path', ''), 'measured': measured}
    for name, f in (('best', 'trajectory.tum'), ('mean', 'trajectory_filtered.tum')):
        r = evaluate_relations(read_tum(out_dir / f), relations)
        row[f'{name}_all_trans_m'] = round(r['translational_m']['mean'], 4)
        row[f'{name}_all_rot_deg'] = round(r['rotational_deg']['mean'], 3)
        row[f'{name}_short_trans_m'] = round(r['short']['translational_m']['mean'], 4)
        row[f'{name}_long_trans_m'] = round(r['long']['translational_m']['mean'], 4)
    return row


def _write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix='.tmp')
    with os.fdopen(fd, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--data', type=Path, default=Path(__file__).resolve().parents[2] / '..' / 'shared' / 'data')
    ap.add_argument('--out', type=Path, default=None, help='write icp_only.csv here')
    ap.add_argument('--rows', type=Path, nargs='*', default=None, help='map output folders to score')
    ap.add_argument('--measured', default='', help="text for the rows' 'measured' column")
    args = ap.parse_args(argv)
    rel = args.data / 'intel-lab' / 'intel.relations'
    if args.rows:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=ACCEPTANCE_FIELDS)
        for d in args.rows:
            rj = json.loads((d / 'run.json').read_text())
            gate = rj.get('config', {}).get('frontend', {}).get('icp_gate')
            spec = f"filter.algorithm={rj.get('algorithm', '')},filter.seed={rj.get('seed', '')},frontend.icp_gate={gate}"
            w.writerow({k: run_folder_row(d, rel, spec, args.measured).get(k, '') for k in ACCEPTANCE_FIELDS})
        sys.stdout.write(buf.getvalue())
        return 0
    variants = {'gate off': {'icp_gate': False}, 'gate on (defaults)': {'icp_gate': True},
                'gate on, rmse 0.035 m': {'icp_gate': True, 'icp_gate_rmse_m': 0.035},
                'gate on, window 20, rmse 0.035 m': {'icp_gate': True, 'icp_gate_window': 20,
                                                     'icp_gate_rmse_m': 0.035}}
    rows = icp_only_rows(args.data, variants)
    if args.out is not None:
        _write_csv(args.out / 'icp_only.csv', rows)
    for r in rows:
        sys.stdout.write(json.dumps(r) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
