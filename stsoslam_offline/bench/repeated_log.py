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


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.repeated_log')
    sub = ap.add_subparsers(dest='cmd', required=True)
    w = sub.add_parser('write', help='write a repeated bag, plain or closed')
    w.add_argument('src')
    w.add_argument('dst')
    w.add_argument('--copies', type=int, default=3)
    w.add_argument('--closing-from', help='TUM trajectory of a run on one copy (closed bag)')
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
    else:
        for r in a.runs:
            print(r, json.dumps(lap_landmarks(Path(r), a.copies)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
