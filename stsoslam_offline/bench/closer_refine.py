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
3. ``refine RESULT LOG``: ``mapjob.refine_run`` on that result (it reads the log again for the
   keyframe scans, as in a run); prints CPU per phase (its own stats and ``on_phase`` marks)
   and sha256 of the refined path and landmarks. ``--profile N`` prints cProfile's top N.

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
            pickle.dump({'result': res, 'overrides': d['overrides'] + list(overrides)}, f,
                        protocol=pickle.HIGHEST_PROTOCOL)
    return info


def replay_refine(result_pkl: Path, log: Path, overrides: list[str], profile: int = 0) -> dict:
    """``mapjob.refine_run`` on a pickled result; CPU per phase and result hashes."""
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
    return info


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
    for p in (r, c, f):
        p.add_argument('--set', action='append', default=[], dest='overrides')
        p.add_argument('--json', type=Path, default=None, help='also write the figures here')
    a = ap.parse_args(argv)
    if a.cmd == 'record':
        info = record(a.log, a.cache, a.overrides)
    elif a.cmd == 'closer':
        info = replay_closer(a.cache, a.result, a.overrides)
    else:
        info = replay_refine(a.result, a.log, a.overrides, a.profile)
    prof = info.pop('profile', None)
    print(json.dumps(info, indent=1, default=str))
    if prof:
        print(prof)
    if a.json is not None:
        a.json.write_text(json.dumps(info, indent=1, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())
