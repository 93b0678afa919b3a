"""Configuration sweep on the Intel Research Lab log, scored by the relations metric.

    python -m stsoslam_offline.bench.intel_sweep "frontend.odometry=icp" \
        "frontend.odometry=icp,filter.num_particles=60" --csv benchmarks/intel/sweep.csv

Each positional spec is a comma-separated list of ``KEY=VALUE`` overrides (``--set`` syntax of
``stsoslam-offline map``). For every spec the full pipeline (``pipeline.run_slam``) runs over
``intel.orig.bag`` and both trajectories are scored against ``intel.relations`` (Kümmerle et al.
2009): mean translational [m] and rotational [deg] error over all relations, and the translational
error of the short (<= 30 s apart) and long relations. One CSV row per spec is appended (the file is
rewritten atomically each time), and one JSON line per spec goes to stdout: this is a benchmark
entry point, not library code. CPU time is this process's ``time.process_time``; wall time includes
waiting for the shared machine's cores.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

FIELDS = ['spec', 'wall_s', 'cpu_s', 'loop_closure_s', 'loop_closure_cpu_s', 'landmarks', 'updates',
          'best_all_trans_m', 'best_all_rot_deg', 'best_short_trans_m', 'best_long_trans_m',
          'mean_all_trans_m', 'mean_all_rot_deg', 'mean_short_trans_m', 'mean_long_trans_m',
          'loop_checks', 'loop_corrections', 'seed', 'filtered_all_trans_m', 'filtered_all_rot_deg',
          'filtered_short_trans_m', 'filtered_long_trans_m', 'loop_corrections_best_path']


def run_spec(spec: str, log: Path, relations: Path, progress=None, loop_log: Path | None = None
             ) -> dict:
    """Run the pipeline once with the overrides in ``spec`` and score it.

    Returns:
        One row (keys of ``FIELDS``): errors in metres / degrees, times in seconds.
    """
    from stsoslam_offline.config import load_config
    from stsoslam_offline.evaluation.relations import evaluate_relations
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.pipeline import run_slam

    from stsoslam_offline.frontend import loop_closure

    overrides = [o for o in spec.split(',') if o]
    cfg = load_config(overrides=overrides)
    # the pipeline builds its own LoopCloser; keep a handle on it to report its counters
    closers = []
    orig_init = loop_closure.LoopCloser.__init__

    def _init(self, fcfg):
        orig_init(self, fcfg)
        closers.append(self)

    loop_closure.LoopCloser.__init__ = _init
    t = time.perf_counter()
    pc = time.process_time()
    try:
        res = run_slam(paired_scans(log, cfg), cfg, progress=progress)
    finally:
        loop_closure.LoopCloser.__init__ = orig_init
    row = {'spec': spec, 'wall_s': round(time.perf_counter() - t, 1),
           'cpu_s': round(time.process_time() - pc, 1),
           'loop_closure_s': round(res.timings_s.get('loop_closure_s', 0.0), 2),
           'loop_closure_cpu_s': round(res.timings_s.get('loop_closure_cpu_s', 0.0), 2),
           'landmarks': res.counts['landmarks'], 'updates': res.counts['updates'],
           'loop_corrections': closers[0].corrections if closers else '',
           'loop_checks': closers[0].checks if closers else '', 'seed': cfg.filter.seed}
    if loop_log is not None and closers:
        rows = [{'stamp': t, 'particle': p, 'dx_m': c[0], 'dy_m': c[1], 'dtheta_deg': math.degrees(c[2]),
                 'inliers': n, 'runner_up': r, 'update': e.update, 'anchor_stamp': e.anchor_stamp,
                 'travelled_m': e.travelled_m}
                for (t, p, c, n, r), e in zip(closers[0].log, closers[0].events)]
        _write_rows(loop_log, rows, ['stamp', 'update', 'particle', 'dx_m', 'dy_m', 'dtheta_deg',
                                     'inliers', 'runner_up', 'anchor_stamp', 'travelled_m'])
    row['loop_corrections_best_path'] = res.counts.get('loop_corrections_best_path', '')
    # 'best' is trajectory.tum (loop-smoothed when smoothing ran), 'filtered' the best particle's
    # path as the filter left it (only when smoothed), 'mean' the weighted mean
    runs = [('best', res.best_trajectory), ('mean', res.trajectory)]
    if res.best_trajectory_filtered is not None:
        runs.append(('filtered', res.best_trajectory_filtered))
    for name, tr in runs:
        r = evaluate_relations(tr, relations)
        row[f'{name}_all_trans_m'] = round(r['translational_m']['mean'], 4)
        row[f'{name}_all_rot_deg'] = round(r['rotational_deg']['mean'], 3)
        row[f'{name}_short_trans_m'] = round(r['short']['translational_m']['mean'], 4)
        row[f'{name}_long_trans_m'] = round(r['long']['translational_m']['mean'], 4)
    return row


def _write_rows(path: Path, rows: list[dict], fields: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix='.tmp')
    with os.fdopen(fd, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _append_csv(path: Path, row: dict) -> None:
    rows = []
    if path.exists():
        with path.open(newline='') as fh:
            rows = list(csv.DictReader(fh))
    rows.append({k: row.get(k, '') for k in FIELDS})
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix='.tmp')
    with os.fdopen(fd, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, '') for k in FIELDS})
    os.replace(tmp, path)


def section_table(csv_path: Path) -> str:
    """Markdown table of the sweep CSV (one row per run, measured figures only)."""
    with csv_path.open(newline='') as fh:
        rows = list(csv.DictReader(fh))
    head = ('| overrides | best: all m | all deg | short m | long m | mean: all m | long m '
            '| landmarks | loop checks / corrections | CPU s | wall s |')
    lines = [head, '|' + '---|' * 11]
    for r in rows:
        spec = r['spec'].replace('frontend.odometry=icp', 'icp').replace(',', ', ') or '(defaults)'
        lc = f"{r.get('loop_checks') or '-'} / {r.get('loop_corrections') or '-'}"
        lines.append(f"| `{spec}` | {r['best_all_trans_m']} | {r['best_all_rot_deg']} | "
                     f"{r['best_short_trans_m']} | {r['best_long_trans_m']} | {r['mean_all_trans_m']} | "
                     f"{r['mean_long_trans_m']} | {r['landmarks']} | {lc} | {r['cpu_s']} | {r['wall_s']} |")
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('specs', nargs='*', help='comma-separated KEY=VALUE overrides per run')
    ap.add_argument('--data', type=Path, default=Path(__file__).resolve().parents[2] / '..' / 'shared' / 'data')
    ap.add_argument('--csv', type=Path, default=None, help='append one row per spec to this CSV')
    ap.add_argument('--loop-log', type=Path, default=None,
                    help='write the accepted loop corrections of spec k to STEM_k.csv')
    ap.add_argument('--table', action='store_true',
                    help='print the Markdown table of --csv and exit (no runs)')
    args = ap.parse_args(argv)
    if args.table:
        sys.stdout.write(section_table(args.csv))
        return 0
    log = args.data / 'intel-lab' / 'intel.orig.bag'
    rel = args.data / 'intel-lab' / 'intel.relations'
    if not log.exists() or not rel.exists():
        sys.stderr.write(f'Intel log or relations not found under {args.data}\n')
        return 2
    def progress(n: int, stamp: float) -> None:
        if n % 1000 == 1:
            sys.stderr.write(f'{n} scans, t={stamp:.1f}, cpu={time.process_time():.0f}s\n')
            sys.stderr.flush()

    for k, spec in enumerate(args.specs):
        loop_log = None if args.loop_log is None else args.loop_log.with_name(
            f'{args.loop_log.stem}_{k}{args.loop_log.suffix}')
        row = run_spec(spec, log, rel, progress=progress, loop_log=loop_log)
        if args.csv is not None:
            _append_csv(args.csv, row)
        sys.stdout.write(json.dumps(row) + '\n')
        sys.stdout.flush()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
