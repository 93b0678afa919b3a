"""Whole ``map`` runs of one log, before / after, back to back (issue 6's end-to-end figure).

``python -m stsoslam_offline.bench.end_to_end_ab LOG --before TREE --after TREE --out DIR
[--relations R] [--runs N] [--modes serial,parallel] [--lock FILE]``

For each repetition and mode, runs ``/usr/bin/time -f ... python -m stsoslam_offline.cli map
LOG -o TMP --force [--relations R] [--parallel]`` with ``PYTHONPATH`` set to the before and
then the after worktree (alternating, so a change of machine load hits both alike), each
under ``flock LOCK`` when given (the project's heavy-job lock). Writes to ``DIR``: per run the
time line (``time_<label>_<mode>_<i>.txt``, with the load average before it) and run.json
(``run_<label>_<mode>_<i>.json``), and ``runs.csv``: wall, user + sys CPU, peak RSS, run.json's
stage seconds, relations error and the sha256 of trajectory.tum, landmarks.geojson, map.pgm and
cloud.ply. Benchmark entry point: it prints one line per run.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

PRODUCTS = ('trajectory.tum', 'landmarks.geojson', 'map.pgm', 'cloud.ply')
_TIME_FMT = '%e s wall %U user %S sys %M KB'
_STAGES = ('slam_s', 'slam.read_sync_s', 'slam.scan_matching_s', 'slam.extraction_s',
           'slam.filter_s', 'slam.loop_closure_s', 'refine_s', 'render_s', 'export_s', 'total_s')


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12] if path.is_file() else ''


def one_run(tree: Path, log: Path, out: Path, relations: Path | None, parallel: bool,
            lock: Path | None) -> dict:
    """One ``map`` run of ``tree``'s code; its time line, run.json and product hashes."""
    cmd = ['/usr/bin/time', '-f', _TIME_FMT, sys.executable, '-m', 'stsoslam_offline.cli', '-q',
           'map', str(log), '-o', str(out), '--force']
    if relations is not None:
        cmd += ['--relations', str(relations)]
    if parallel:
        cmd.append('--parallel')
    if lock is not None:
        cmd = ['flock', str(lock)] + cmd
    env = {**os.environ, 'PYTHONPATH': str(tree)}
    load = Path('/proc/loadavg').read_text().strip() if Path('/proc/loadavg').exists() else ''
    p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f'{tree}: map failed ({p.returncode}): {p.stderr[-2000:]}')
    line = [ln for ln in p.stderr.splitlines() if ln.endswith(' KB')][-1]
    f = line.split()
    run = json.loads((out / 'run.json').read_text())
    return {'time_line': line, 'load': load, 'wall_s': float(f[0]),
            'cpu_s': round(float(f[3]) + float(f[5]), 2), 'max_rss_mib': round(int(f[7]) / 1024, 1),
            'run': run, 'sha': {n: _sha(out / n) for n in PRODUCTS}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.end_to_end_ab')
    ap.add_argument('log', type=Path)
    ap.add_argument('--before', type=Path, required=True)
    ap.add_argument('--after', type=Path, required=True)
    ap.add_argument('--out', type=Path, required=True)
    ap.add_argument('--relations', type=Path, default=None)
    ap.add_argument('--runs', type=int, default=3)
    ap.add_argument('--modes', default='serial,parallel')
    ap.add_argument('--lock', type=Path, default=None)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix='e2e_ab_'))
    try:
        for mode in a.modes.split(','):
            for i in range(a.runs):
                for label, tree in (('before', a.before), ('after', a.after)):
                    r = one_run(tree.resolve(), a.log.resolve(), tmp / f'{label}_{mode}',
                                a.relations.resolve() if a.relations else None,
                                mode == 'parallel', a.lock)
                    stem = f'{label}_{mode}_{i}'
                    (a.out / f'time_{stem}.txt').write_text(f"load {r['load']}\n{r['time_line']}\n")
                    (a.out / f'run_{stem}.json').write_text(json.dumps(r['run'], indent=2))
                    t = r['run'].get('timings_s', {})
                    rel = r['run'].get('relations', {}).get('translational_m', {})
                    row = {'label': label, 'mode': mode, 'run': i, 'load_1min': r['load'].split()[0] if r['load'] else '',
                           'wall_s': r['wall_s'], 'cpu_s': r['cpu_s'], 'max_rss_mib': r['max_rss_mib'],
                           **{k: round(t[k], 3) if k in t else '' for k in _STAGES},
                           'relations_m': round(rel.get('mean', float('nan')), 5),
                           **{f'sha_{n}': r['sha'][n] for n in PRODUCTS}}
                    rows.append(row)
                    print(f"{label:6s} {mode:8s} #{i}: {r['wall_s']:.2f} s wall, {r['cpu_s']:.2f} s CPU, "
                          f"{r['max_rss_mib']} MiB, relations {row['relations_m']} m, load {row['load_1min']}",
                          flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    with open(a.out / 'runs.csv', 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
