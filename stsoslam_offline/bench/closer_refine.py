"""The filter's loop closer and the pose-graph refinement, each measured alone (issue 6).

A whole Intel ``map`` run costs ~67 s CPU; the loop closer (``frontend/loop_closure.py``) and the
refinement (``posegraph/``) are ~8.5 s and ~11.5 s of it. To change their cost and check that
the results stay the same, each is replayed on fixed inputs:

1. ``record LOG CACHE``: the front end once (reading, ICP odometry, the update decision,
   extraction: ``frontend_stream`` at the config's settings); its items and first scan are
   pickled to ``CACHE`` (Intel: ~13,600 items, a few MB).
2. ``closer CACHE RESULT``: the filter loop (``pipeline._run_filter``, the closer on) over
   the cached items, as ``run_slam`` runs it; prints the closer's CPU, the filter's, the
   registrations / corrections and sha256 of the best path and landmark map; the
   ``SlamResult`` is pickled to ``RESULT`` (the refinement's input).
3. ``refine RESULT LOG [--relations R]``: ``mapjob.refine_run`` on that result (it reads the log again for the
   keyframe scans, as in a run); prints CPU per phase (its own stats and ``on_phase`` marks)
   and sha256 of the refined path and landmarks. ``--profile N`` prints cProfile's top N.

4. ``compile``: CPU seconds to compile (fresh ``NUMBA_CACHE_DIR``) or load the closer's kernels.
5. ``bench CACHE LOG --before WORKTREE --after WORKTREE --csv FILE [--relations R]``: all of the
   above, before and after, one fresh process each (benchmarks/profile/closer_refine_s6.csv).

Both replays are deterministic, so two code snapshots are compared by their hashes (identical
= a pure cost change) and their CPU (``time.process_time``: this process; no children).
Benchmark entry point: it prints. ``--set KEY=VALUE`` overrides the config (every subcommand).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np


def _cfg(overrides: list[str]):
    from stsoslam_offline.config import load_config
    return load_config(None, overrides=list(overrides))


def _sha(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def landmarks_sha(lm) -> str:
    return _sha(lm.kind, lm.means, lm.covs, lm.seen, lm.segments, lm.ids)


def record(log: Path, cache: Path, overrides: list[str]) -> dict:
    """Front-end items of ``log`` (``frontend_stream``) pickled to ``cache``."""
    import itertools

    from stsoslam_offline.frontend.extract import frontend_stream
    from stsoslam_offline.frontend.scanmatch import IcpOdometry
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.pipeline import _local_items
    cfg = _cfg(overrides)
    fe_times: dict = {}
    pairs = iter(paired_scans(log, cfg))
    first = next(pairs)
    icp = IcpOdometry(cfg.frontend) if cfg.frontend.odometry == 'icp' else None
    c0 = time.process_time()
    items = list(_local_items(frontend_stream(itertools.chain([first], pairs), cfg.frontend, icp,
                                              timings=fe_times)))
    info = {'items': len(items), 'frontend_cpu_s': time.process_time() - c0}
    with open(cache, 'wb') as f:
        pickle.dump({'first_scan': first[0], 'items': items, 'fe_times': fe_times,
                     'overrides': list(overrides)}, f, protocol=pickle.HIGHEST_PROTOCOL)
    return info


def replay_closer(cache: Path, result_out: Path | None, overrides: list[str]) -> dict:
    """The filter loop with the closer over cached items; its CPU and result hashes."""
    from stsoslam_offline.pipeline import _run_filter
    with open(cache, 'rb') as f:
        d = pickle.load(f)
    cfg = _cfg(d['overrides'] + list(overrides))
    c0, w0 = time.process_time(), time.perf_counter()
    res = _run_filter(cfg, d['first_scan'], iter(d['items']), None, None, dict(d['fe_times']),
                      None, None)
    info = {'cpu_s': time.process_time() - c0, 'wall_s': time.perf_counter() - w0,
            'loop_closure_cpu_s': res.timings_s.get('loop_closure_cpu_s'),
            'loop_closure_s': res.timings_s.get('loop_closure_s'),
            'filter_s': res.timings_s.get('filter_s'),
            'loop_registrations': res.counts.get('loop_registrations'),
            'loop_corrections': res.counts.get('loop_corrections'),
            'best_path_sha': _sha(res.best_trajectory.poses),
            'mean_path_sha': _sha(res.trajectory.poses),
            'landmarks_sha': landmarks_sha(res.landmarks)}
    if result_out is not None:
        with open(result_out, 'wb') as f:
            # the recording's overrides only: the closer's own (e.g. frontend.loop_kernels) do
            # not touch the refinement and may be unknown to older code refining this result
            pickle.dump({'result': res, 'overrides': d['overrides'],
                         'closer_overrides': list(overrides)}, f,
                        protocol=pickle.HIGHEST_PROTOCOL)
    return info


def replay_refine(result_pkl: Path, log: Path, overrides: list[str], profile: int = 0,
                  relations: Path | None = None) -> dict:
    """``mapjob.refine_run`` on a pickled result; CPU per phase and result hashes (and the
    relations error of the refined path with ``relations``)."""
    from stsoslam_offline.posegraph import refine_result
    from stsoslam_offline.mapjob import paired_scans
    with open(result_pkl, 'rb') as f:
        d = pickle.load(f)
    cfg = _cfg(d['overrides'] + list(overrides))
    res = d['result']
    phases: dict = {}
    last = [None, time.process_time()]

    def mark(name: str) -> None:
        now = time.process_time()
        if last[0] is not None:
            phases[last[0]] = phases.get(last[0], 0.0) + now - last[1]
        last[0], last[1] = name, now

    prof = None
    if profile:
        import cProfile
        prof = cProfile.Profile()
        prof.enable()
    c0, w0 = time.process_time(), time.perf_counter()
    out = refine_result(res, paired_scans(log, cfg), cfg.refine, cfg.frontend.max_range_m,
                        on_phase=mark)
    info = {'cpu_s': time.process_time() - c0, 'wall_s': time.perf_counter() - w0}
    if prof is not None:
        prof.disable()
        import io
        import pstats
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats('tottime').print_stats(profile)
        info['profile'] = s.getvalue()
    st = out.stats
    info.update({'phases_cpu_s': {k: round(v, 4) for k, v in phases.items()},
                 'timings_s': st.get('timings_s'),
                 'loop_edges_accepted': st.get('loop_edges_accepted'),
                 'loop_edges_kept': st.get('loop_edges_kept'),
                 'loop_edges_rejected': st.get('loop_edges_rejected'),
                 'optimizer_iterations': st.get('optimizer_iterations'),
                 'trajectory_sha': _sha(out.trajectory.poses),
                 'keyframes_sha': _sha(out.keyframe_poses),
                 'landmarks_sha': landmarks_sha(out.landmarks)})
    if relations is not None:
        from stsoslam_offline.evaluation.relations import evaluate_relations
        r = evaluate_relations(out.trajectory, relations)
        info['relations_m'] = r['translational_m']['mean']
        info['relations_deg'] = r['rotational_deg']['mean']
    return info


def compile_times() -> dict:
    """Seconds (CPU) to compile each loop-closer kernel on first use (run it with a fresh
    ``NUMBA_CACHE_DIR`` for the first-run cost, again for the warm-cache load)."""
    c0 = time.process_time()
    from stsoslam_offline.frontend import loop_closure_kernels as k
    out = {'import_s': time.process_time() - c0}
    f = np.zeros(1)
    i = np.zeros(1, np.int64)
    b = np.ones((1, 1), np.bool_)
    calls = {
        'candidate_pairs_kernel': lambda: k.candidate_pairs_kernel(0.0, 0.0, f, f, f, f, f, f, f,
                                                                   f, 1.0, 1.0),
        'hypotheses_kernel': lambda: k.hypotheses_kernel(i, True, i, i, i, i, f, f, f, f, 0.5,
                                                         0.1, 4, 1.0),
        'residual_counts_kernel': lambda: k.residual_counts_kernel(np.zeros((1, 3)), i, f, f, f,
                                                                   f, 0.1, 0.1),
        'inliers_kernel': lambda: k.inliers_kernel(np.zeros((1, 3)), f, f, f, f, i, i, f, f, f, f,
                                                   np.zeros((1, 2, 2)), f, f, f, f, 0.1, 0.1,
                                                   0.5),
        'worth_trying_kernel': lambda: k.worth_trying_kernel(np.zeros((1, 3)), f, f,
                                                             np.zeros((1, 1, 2)), np.zeros((1, 1)),
                                                             np.zeros((1, 1)), b, i, 1.0, 1.0, 0.1,
                                                             0.1, 1, 1),
        'cluster_rows_kernel': lambda: k.cluster_rows_kernel(i, i, b, np.zeros((1, 1, 2)),
                                                             np.zeros((1, 1, 2))),
        'in_reach_kernel': lambda: k.in_reach_kernel(np.zeros((1, 3)), np.zeros((1, 1, 2)),
                                                     np.zeros((1, 1, 2)), i, i, f, f, 1.0),
    }
    for name, fn in calls.items():
        c0 = time.process_time()
        fn()
        out[name + '_s'] = time.process_time() - c0
    out['total_s'] = sum(out.values())
    return out


def _child(code: Path, args: list[str], env_extra: dict | None = None) -> dict:
    """Run this module's ``args`` with ``code`` first on the path (a worktree); its JSON."""
    import os
    import subprocess
    import tempfile
    fd, out = tempfile.mkstemp(suffix='.json')
    os.close(fd)
    env = dict(os.environ, PYTHONPATH=str(code), **(env_extra or {}))
    c0 = os.times()
    subprocess.run([sys.executable, '-m', 'stsoslam_offline.bench.closer_refine', *args,
                    '--json', out], check=True, env=env, cwd=str(code), stdout=subprocess.DEVNULL)
    c1 = os.times()
    info = json.loads(Path(out).read_text())
    info['process_cpu_s'] = (c1.children_user - c0.children_user
                             + c1.children_system - c0.children_system)
    Path(out).unlink()
    return info


def run_bench(cache: Path, log: Path, before: Path, after: Path, out_csv: Path,
              relations: Path | None = None, parts: tuple[str, ...] = ('closer', 'refine', 'compile'),
              result: Path | None = None) -> list[dict]:
    """Before/after rows: the closer replay (``before`` code; ``after`` with
    ``frontend.loop_kernels`` numpy and numba) and the refinement on the after-numba closer's
    result (``before`` code; ``after`` with ``refine.lm_solver`` superlu and spd), one fresh
    process each, one after the other; plus the kernels' compile time with a fresh numba cache
    and with the warm one. Written to ``out_csv`` (after every row). The ``before`` worktree
    needs this module (a copy of this file) for its ``closer`` / ``refine`` subcommands."""
    import csv
    import tempfile
    rows: list[dict] = []
    if out_csv.exists() and set(parts) != {'closer', 'refine', 'compile'}:
        # keep the rows of the parts not run now
        names = {'closer': 'loop closer', 'refine': 'refinement', 'compile': 'loop-closer kernels'}
        skip = {names[p] for p in parts}
        with open(out_csv, newline='') as f:
            rows = [r for r in csv.DictReader(f) if r['part'] not in skip]
    work = Path(tempfile.mkdtemp(prefix='closer_refine_'))
    res = work / 'result.pkl' if result is None else Path(result)
    for label, code, sets in () if 'closer' not in parts else (('before', before, []),
                              ('after, loop_kernels=numpy', after, ['frontend.loop_kernels=numpy']),
                              ('after, loop_kernels=numba', after, ['frontend.loop_kernels=numba'])):
        extra = ['--set=' + x for x in sets]
        keep = [str(res)] if label.endswith('numba') else []
        info = _child(code, ['closer', str(cache), *keep, *extra])
        rows.append({'part': 'loop closer', 'variant': label, 'code': str(code),
                     'cpu_s': info['loop_closure_cpu_s'], 'wall_s': info['loop_closure_s'],
                     'process_cpu_s': info['process_cpu_s'],
                     'registrations': info['loop_registrations'],
                     'corrections': info['loop_corrections'],
                     'path_sha': info['best_path_sha'], 'landmarks_sha': info['landmarks_sha']})
        _write_rows(out_csv, rows)
    rel = ['--relations', str(relations)] if relations is not None else []
    for label, code, sets in () if 'refine' not in parts else (('before', before, []),
                              ('after, lm_solver=superlu', after, ['refine.lm_solver=superlu']),
                              ('after, lm_solver=spd', after, ['refine.lm_solver=spd'])):
        info = _child(code, ['refine', str(res), str(log), *rel, *['--set=' + x for x in sets]])
        ph = info['phases_cpu_s']
        rows.append({'part': 'refinement', 'variant': label, 'code': str(code),
                     'cpu_s': info['cpu_s'], 'wall_s': info['wall_s'],
                     'process_cpu_s': info['process_cpu_s'],
                     'collect_cpu_s': ph.get('keyframes'),
                     'odometry_edges_cpu_s': ph.get('odometry_edges'),
                     'loop_search_cpu_s': sum(v for k, v in ph.items() if k.startswith('loop_search')),
                     'optimize_cpu_s': sum(v for k, v in ph.items() if k.startswith('optimize')),
                     'propagate_landmarks_cpu_s': ph.get('propagate', 0.0) + ph.get('landmarks', 0.0),
                     'loops_kept': info['loop_edges_kept'], 'lm_iterations': info['optimizer_iterations'],
                     'relations_m': info.get('relations_m'),
                     'path_sha': info['trajectory_sha'], 'landmarks_sha': info['landmarks_sha']})
        _write_rows(out_csv, rows)
    fresh = tempfile.mkdtemp(prefix='numba_cache_')
    for label in () if 'compile' not in parts else ('compile, fresh cache', 'compile, warm cache'):
        info = _child(after, ['compile'], {'NUMBA_CACHE_DIR': fresh})
        rows.append({'part': 'loop-closer kernels', 'variant': label, 'code': str(after),
                     'cpu_s': info['total_s'], 'process_cpu_s': info['process_cpu_s']})
    _write_rows(out_csv, rows)
    return rows


def _write_rows(out_csv: Path, rows: list[dict]) -> None:
    """The rows so far to ``out_csv`` (atomically; the union of their columns)."""
    import csv
    import os
    fields: list = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_csv.with_suffix('.tmp')
    with open(tmp, 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, out_csv)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.closer_refine')
    sub = ap.add_subparsers(dest='cmd', required=True)
    r = sub.add_parser('record')
    r.add_argument('log', type=Path)
    r.add_argument('cache', type=Path)
    c = sub.add_parser('closer')
    c.add_argument('cache', type=Path)
    c.add_argument('result', type=Path, nargs='?')
    f = sub.add_parser('refine')
    f.add_argument('result', type=Path)
    f.add_argument('log', type=Path)
    f.add_argument('--profile', type=int, default=0)
    f.add_argument('--relations', type=Path, default=None)
    k = sub.add_parser('compile')
    b = sub.add_parser('bench')
    b.add_argument('cache', type=Path)
    b.add_argument('log', type=Path)
    b.add_argument('--before', type=Path, required=True, help='worktree of the before code')
    b.add_argument('--after', type=Path, required=True, help='worktree of the after code')
    b.add_argument('--csv', type=Path, required=True)
    b.add_argument('--relations', type=Path, default=None)
    b.add_argument('--parts', default='closer,refine,compile',
                   help='comma-separated: closer, refine, compile (rows of the others are kept)')
    b.add_argument('--result', type=Path, default=None,
                   help='refine this pickled result (default: the numba closer replay\'s)')
    for p in (r, c, f, k):
        p.add_argument('--set', action='append', default=[], dest='overrides')
        p.add_argument('--json', type=Path, default=None, help='also write the figures here')
    a = ap.parse_args(argv)
    if a.cmd == 'bench':
        rows = run_bench(a.cache, a.log, a.before, a.after, a.csv, a.relations,
                         tuple(a.parts.split(',')), a.result)
        for row in rows:
            print(json.dumps(row, default=str))
        return 0
    if a.cmd == 'compile':
        info = compile_times()
    elif a.cmd == 'record':
        info = record(a.log, a.cache, a.overrides)
    elif a.cmd == 'closer':
        info = replay_closer(a.cache, a.result, a.overrides)
    else:
        info = replay_refine(a.result, a.log, a.overrides, a.profile, a.relations)
    prof = info.pop('profile', None)
    print(json.dumps(info, indent=1, default=str))
    if prof:
        print(prof)
    if a.json is not None:
        a.json.write_text(json.dumps(info, indent=1, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())
