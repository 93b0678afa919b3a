"""Why the filter's map grows per lap on the repeated Intel log (issue 6): a measurement tool.

``bench.longlog.write_repeated_bag`` moves copy k's odometry so that it continues from where
copy k−1 ended, which assumes the robot ends its log where it started. The refined trajectory of
a default run says it does (within 0.1–0.2 m and 3°), so that construction is consistent; an
earlier 5-particle run (ending 7.2 m / 33° off) had suggested a "kidnapped robot" at every copy
boundary. ``write_closed_repeated_bag`` tests that hypothesis: the same repeated log with each
copy's odometry moved by a given motion from the end pose back to the start (``closing``, in the
end pose's robot frame, e.g. from a trajectory's first and last poses). Measured (benchmarks/
filters/SECTION.md, session 6): jumping the odometry does not remove the doubling of the map; the
cause is the filter's own drift over a lap (its particles end 4–4.5 m from the place the refinement
puts them, i.e. from its own map of the start area). ``summary`` prints a run folder's landmark
counts and each lap's first and last pose (prints, being a bench script).

Session 7: ``trace`` runs ``map`` with the loop closer traced per call (JSON lines) and
``trace-summary`` reads a trace per lap (registration outcomes, confirmations, drift-bound
refusals) and compares each lap's best pose with lap 1's at the same time into the copy; ``run``
appends one measured map run (child CPU / wall, run.json landmarks and relations error) to a CSV.
Findings: benchmarks/filters/SECTION.md, session 7.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from stsoslam_offline import geometry


def closing_from_trajectory(tum: Path) -> np.ndarray:
    """(3,) motion from the last pose of a TUM trajectory back to its first, in the last pose's
    robot frame (``geometry.between(last, first)``) [m, m, rad]."""
    a = np.loadtxt(tum)
    yaw = 2.0 * np.arctan2(a[:, 6], a[:, 7])
    first = np.array([a[0, 1], a[0, 2], yaw[0]])
    last = np.array([a[-1, 1], a[-1, 2], yaw[-1]])
    return geometry.between(last, first)


def write_closed_repeated_bag(src: Path, dst: Path, copies: int, closing: np.ndarray,
                              gap_s: float = 1.0) -> dict:
    """``longlog.write_repeated_bag`` with the odometry of each copy moved by ``closing`` (the
    robot's motion from its end pose back to its start, robot frame) on top of the continuation:
    the copy's odometry starts at ``last ∘ closing`` instead of ``last``."""
    from stsoslam_offline.bench.longlog import write_repeated_bag

    info = write_repeated_bag(src, dst, copies, gap_s, closing=closing)
    return {k: info[k] for k in ('copies', 'messages', 'scans', 'bytes')} | {
        'closing': list(map(float, closing))}


def lap_landmarks(run_dir: Path, copies: int) -> dict:
    """Landmark counts of a finished run folder (run.json) and the first and last pose of each
    lap of its trajectory (the ``copies`` laps have the same number of scans)."""
    summary = json.loads((Path(run_dir) / 'run.json').read_text(encoding='utf-8'))
    a = np.loadtxt(Path(run_dir) / 'trajectory.tum')
    yaw = 2.0 * np.arctan2(a[:, 6], a[:, 7])
    laps = []
    for lap in np.array_split(np.arange(a.shape[0]), copies):
        i, j = lap[0], lap[-1]
        laps.append({'start': [round(float(a[i, 1]), 2), round(float(a[i, 2]), 2), round(float(np.degrees(yaw[i])), 1)],
                     'end': [round(float(a[j, 1]), 2), round(float(a[j, 2]), 2), round(float(np.degrees(yaw[j])), 1)]})
    return {'landmarks': summary['counts']['landmarks'],
            'landmarks_line': summary['counts'].get('landmarks_line'),
            'landmarks_point': summary['counts'].get('landmarks_point'), 'laps': laps}


def trace_loop_closer(out: Path, map_argv: list[str]) -> int:
    """Run ``stsoslam-offline map <map_argv>`` with ``LoopCloser.correct`` traced; one JSON line
    per call to ``out``: stamp, lines observed, best particle's landmark count and pose before
    the call, particles moved, and (when the closer tried) the particles worth trying, the most
    old landmarks in reach of one particle, every registration's (reason, inliers, runner-up,
    inliers without correction, correction (δx, δy, δθ rad), old landmarks given, lines), the
    confirmation outcomes and the drift-bound outcomes (with the travel since the anchor [m]).

    The trace wraps the closer's methods (a bench tool); the run itself is unchanged.
    """
    from stsoslam_offline import cli
    from stsoslam_offline.frontend import loop_closure as lc
    from stsoslam_offline.types import LandmarkKind

    rec: list[dict] = []
    cur: dict = {}
    orig = (lc.register_lines, lc.LoopCloser._confirmed, lc.LoopCloser._drift_plausible,
            lc.LoopCloser._worth_trying_k, lc.LoopCloser.correct)

    def reg(*a, **k):
        r = orig[0](*a, **k)
        cur.setdefault('regs', []).append((r.reason, r.inliers, r.runner_up, r.identity,
                                           [round(float(v), 3) for v in r.correction],
                                           int(a[3].shape[0]), int(a[1].shape[0])))
        return r

    def confirmed(self, pred, target):
        ok = orig[1](self, pred, target)
        cur.setdefault('conf', []).append(bool(ok))
        return ok

    def drift(self, c, trav, *a):
        ok = orig[2](self, c, trav, *a)
        cur.setdefault('drift', []).append((bool(ok), round(float(trav), 1)))
        return ok

    def worth(self, xbar, z, means, ca, sa, near, cols):
        r = orig[3](self, xbar, z, means, ca, sa, near, cols)
        cur['near'] = int(near.sum(axis=1).max()) if near.size else 0
        cur['tries'] = int(r.sum())
        return r

    def correct(self, slam, state, u, obs, rng, poor_matches=0):
        cur.clear()
        b = int(np.argmax(state.log_weights))
        new = orig[4](self, slam, state, u, obs, rng, poor_matches)
        r = {'stamp': float(obs.stamp), 'lines': int((obs.kind == int(LandmarkKind.LINE)).sum()),
             'nlm': int(state.landmarks.active[b].sum()),
             'pose': [round(float(v), 2) for v in state.poses[b]],
             'moved': 0 if new is state else int(np.any(new.poses != state.poses, axis=1).sum())}
        r.update(cur)
        rec.append(r)
        return new

    lc.register_lines, lc.LoopCloser._confirmed, lc.LoopCloser._drift_plausible = reg, confirmed, drift
    lc.LoopCloser._worth_trying_k, lc.LoopCloser.correct = worth, correct
    try:
        return cli.main(['map', *map_argv])
    finally:
        (lc.register_lines, lc.LoopCloser._confirmed, lc.LoopCloser._drift_plausible,
         lc.LoopCloser._worth_trying_k, lc.LoopCloser.correct) = orig
        with open(out, 'w', encoding='utf-8') as fh:
            for r in rec:
                fh.write(json.dumps(r) + '\n')


def trace_summary(trace: Path, copy_s: float, copies: int = 2,
                  marks_s: tuple[float, ...] = (40, 60, 300, 600, 900, 1200, 1500, 1600, 1700,
                                                1800, 2000, 2200, 2400, 2600, 2680)) -> dict:
    """Summarise a ``trace`` of a repeated log: per lap the registrations by outcome, the
    confirmations and drift-bound outcomes and the updates that moved particles; and at times
    ``marks_s`` into each copy the best particle's landmark count in lap 1 and lap k and the
    distance between the two laps' best poses [m] (the same scan, ``copy_s`` apart: the copy
    length plus the gap, ``longlog.write_repeated_bag``)."""
    rows = [json.loads(line) for line in Path(trace).read_text(encoding='utf-8').splitlines()]
    st = np.array([r['stamp'] for r in rows])
    t0 = st[0]
    lap = np.minimum(((st - t0 + 1.0) // copy_s).astype(int), copies - 1)
    out: dict = {'laps': []}
    for k in range(copies):
        sel = [r for r, l in zip(rows, lap) if l == k]
        reasons: dict[str, int] = {}
        for r in sel:
            for g in r.get('regs', ()):
                reasons[g[0]] = reasons.get(g[0], 0) + 1
        out['laps'].append({
            'calls': len(sel), 'calls_tried': sum(1 for r in sel if r.get('tries')),
            'registrations': reasons,
            'confirmed': sum(c for r in sel for c in r.get('conf', ())),
            'unconfirmed': sum(1 - c for r in sel for c in r.get('conf', ())),
            'drift_ok': sum(d[0] for r in sel for d in r.get('drift', ())),
            'drift_rejected': sum(1 - d[0] for r in sel for d in r.get('drift', ())),
            'updates_moved': sum(1 for r in sel if r['moved'])})
    cmp = []
    s1, p1 = st[lap == 0] - t0, np.array([r['pose'] for r, l in zip(rows, lap) if l == 0])
    for k in range(1, copies):
        idx = np.flatnonzero(lap == k)
        sk = st[idx] - t0 - k * copy_s
        for m in marks_s:
            i = min(int(np.searchsorted(s1, m)), s1.size - 1)
            j = min(int(np.searchsorted(sk, m)), sk.size - 1)
            pk = rows[idx[j]]['pose']
            cmp.append({'lap': k + 1, 't_s': m, 'landmarks_lap1': rows[i]['nlm'],
                        'landmarks_lapk': rows[idx[j]]['nlm'],
                        'pose_diff_m': round(float(np.hypot(p1[i][0] - pk[0], p1[i][1] - pk[1])), 2)})
    out['revisit'] = cmp
    return out


RUN_COLUMNS = ('label', 'tree', 'log', 'seed', 'sets', 'landmarks', 'landmarks_line',
               'landmarks_point', 'relations_mean_m', 'relations_std_m', 'cpu_s', 'wall_s',
               'filter_s', 'loop_closure_cpu_s', 'refine_cpu_s', 'total_s')


def measure_run(label: str, tree: Path, log: Path, out: Path, seed: int, sets: list[str],
                relations: Path | None = None) -> dict:
    """One ``map`` run of the code in ``tree`` (``PYTHONPATH=tree``, a child process; CPU from
    ``RUSAGE_CHILDREN``) at the defaults plus ``sets``; the row ``RUN_COLUMNS`` from its
    run.json (landmarks of the filter's best particle, relations error of the refined path)."""
    import os

    from stsoslam_offline.bench.stats import timed_child
    cmd = [sys.executable, '-m', 'stsoslam_offline.cli', 'map', str(log), '-o', str(out),
           '--force', '--seed', str(seed)]
    if relations is not None:
        cmd += ['--relations', str(relations)]
    for kv in sets:
        cmd += ['--set', kv]
    env = dict(os.environ, PYTHONPATH=str(tree))
    _, cpu, wall = timed_child(cmd, env=env, cwd=str(tree))
    j = json.loads((Path(out) / 'run.json').read_text(encoding='utf-8'))
    t = j.get('timings_s', {})
    rel = (j.get('relations') or {}).get('translational_m') or {}
    c = j['counts']
    return {'label': label, 'tree': str(tree), 'log': Path(log).name, 'seed': seed,
            'sets': ' '.join(sets), 'landmarks': c['landmarks'],
            'landmarks_line': c.get('landmarks_line'), 'landmarks_point': c.get('landmarks_point'),
            'relations_mean_m': rel.get('mean'), 'relations_std_m': rel.get('std'),
            'cpu_s': round(cpu, 2), 'wall_s': round(wall, 2),
            'filter_s': t.get('slam.filter_s'), 'loop_closure_cpu_s': t.get('slam.loop_closure_cpu_s'),
            'refine_cpu_s': t.get('refine_cpu_s'), 'total_s': t.get('total_s')}


def append_csv(path: Path, row: dict) -> None:
    """Append ``row`` (``RUN_COLUMNS``) to the CSV at ``path``, writing the header when new."""
    import csv
    new = not Path(path).exists()
    with open(path, 'a', newline='', encoding='utf-8') as fh:
        w = csv.DictWriter(fh, fieldnames=RUN_COLUMNS)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k) for k in RUN_COLUMNS})


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.repeated_log')
    sub = ap.add_subparsers(dest='cmd', required=True)
    w = sub.add_parser('write', help='write a repeated bag, plain or closed')
    w.add_argument('src')
    w.add_argument('dst')
    w.add_argument('--copies', type=int, default=3)
    w.add_argument('--closing-from', help='TUM trajectory of a run on one copy (closed bag)')
    t = sub.add_parser('trace', help='a map run with the loop closer traced (JSON lines)')
    t.add_argument('out')
    t.add_argument('map_args', nargs=argparse.REMAINDER, help='the map command\'s arguments')
    ts = sub.add_parser('trace-summary', help='per-lap summary of a trace of a repeated log')
    ts.add_argument('trace')
    ts.add_argument('--copy-s', type=float, required=True, help='copy length + gap [s]')
    ts.add_argument('--copies', type=int, default=2)
    r = sub.add_parser('run', help='one measured map run, appended as a CSV row (RUN_COLUMNS)')
    r.add_argument('csv')
    r.add_argument('label')
    r.add_argument('log')
    r.add_argument('out')
    r.add_argument('--tree', default='.', help='code to run (a worktree; PYTHONPATH)')
    r.add_argument('--seed', type=int, default=0)
    r.add_argument('--relations')
    r.add_argument('--set', action='append', default=[], dest='sets')
    s = sub.add_parser('summary', help='landmark counts and laps of run folders')
    s.add_argument('runs', nargs='+')
    s.add_argument('--copies', type=int, default=1)
    a = ap.parse_args(argv)
    if a.cmd == 'write':
        t0 = time.perf_counter()
        if a.closing_from:
            info = write_closed_repeated_bag(Path(a.src), Path(a.dst), a.copies,
                                             closing_from_trajectory(Path(a.closing_from)))
        else:
            from stsoslam_offline.bench.longlog import write_repeated_bag
            info = write_repeated_bag(Path(a.src), Path(a.dst), a.copies)
        info['wall_s'] = time.perf_counter() - t0
        print(json.dumps(info))
    elif a.cmd == 'run':
        row = measure_run(a.label, Path(a.tree).resolve(), Path(a.log).resolve(), Path(a.out),
                          a.seed, a.sets, Path(a.relations).resolve() if a.relations else None)
        append_csv(Path(a.csv), row)
        print(json.dumps(row))
    elif a.cmd == 'trace':
        return trace_loop_closer(Path(a.out), [x for x in a.map_args if x != '--'])
    elif a.cmd == 'trace-summary':
        print(json.dumps(trace_summary(Path(a.trace), a.copy_s, a.copies), indent=1))
    else:
        for r in a.runs:
            print(r, json.dumps(lap_landmarks(Path(r), a.copies)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
