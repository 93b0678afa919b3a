"""Which ICP odometry is better: the front end's ``IcpOdometry`` alone, measured (issue 6).

The filter's control input is the ICP odometry (``frontend.scanmatch.IcpOdometry``). On Intel's
stamp bursts during in-place turns a match can land in a wrong minimum, and on the repeated log
(``bench.longlog.write_repeated_bag``) the two laps' control inputs then disagree (session 8).
This tool runs ``IcpOdometry`` over a log with a config (``--set frontend.k=v``) and reports:

- **relations** of the ICP odometry trajectory alone against a relations file (Kümmerle et al.
  2009; ``evaluation.relations``), over lap 1's scans: the short relations (≤ 30 s) measure the
  odometry directly; the long ones its drift.
- **poor matches**: accepted matches with RMS residual > 0.04 m / > 0.03 m, or < 80 inliers.
- **lap consistency** (``--copies 2``): the heading increments of lap 2 minus lap 1 scan by scan,
  summed; the number of distinct 1-s windows (integer seconds into the lap) where that sum changes
  by > 10° within 1 s, and the sum at a few times (the engineers' "cumulative lap heading
  difference"; session 8's base: 42 windows).
- **CPU** of the ``update`` calls (``time.process_time``, reading the log excluded), per copy.

``run`` prints one JSON line and, with ``--csv``, appends a row; ``--save`` keeps the per-scan
array (stamp, x, y, θ, inliers, rmse, outcome, fired). Prints, being a bench script.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

# outcome codes of the per-scan rows
FIRST, SKIPPED, NO_MAP, MATCHED, REJECTED = 0, 1, 2, 3, 4

_WARMUP_SCANS = 50     # fed to a scratch IcpOdometry first (numba's cache load is not timed)
LAP_TIMES_S = (500.0, 1000.0, 1500.0, 1530.0, 1620.0, 1700.0, 2000.0, 2690.0)


def run_icp(log: Path, overrides: list[str]) -> tuple[np.ndarray, dict, float]:
    """``IcpOdometry`` over every (scan, odometry) pair of ``log``.

    Args:
        log: a log file (any format ``map`` reads).
        overrides: ``--set`` strings (``frontend.icp_... = v``).
    Returns:
        rows (T, 8): stamp [s], refined x, y [m], θ [rad], inliers (-1: not matched), RMS
        residual [m] (NaN: not matched), outcome code, 1 when the robust-turn mechanism fired;
        the run's ``IcpStats.as_dict()``; CPU seconds spent in ``update`` (after a warm-up on
        the first scans with a scratch ``IcpOdometry``, so that loading the kernels is not
        counted).
    """
    from stsoslam_offline.config import load_config
    from stsoslam_offline.frontend.scanmatch import IcpOdometry
    from stsoslam_offline.mapjob import paired_scans

    cfg = load_config(None, overrides)
    pairs = paired_scans(Path(log), cfg)
    head = list(itertools.islice(pairs, _WARMUP_SCANS))
    warm = IcpOdometry(cfg.frontend)        # loads the compiled kernels outside the timing
    for scan, odom in head:
        warm.update(scan, odom)
    icp = IcpOdometry(cfg.frontend)
    rows = []
    cpu = 0.0
    first = True
    for scan, odom in itertools.chain(head, pairs):
        m0 = icp.stats.matched
        sk0 = icp.stats.skipped_small_motion
        f0 = getattr(icp.stats, 'turn_fired', 0)
        t0 = time.process_time()
        pose = icp.update(scan, odom)
        cpu += time.process_time() - t0
        r = icp.last_result
        if first:
            code = FIRST
            first = False
        elif icp.stats.skipped_small_motion != sk0:
            code = SKIPPED
        elif r is None:
            code = NO_MAP
        elif icp.stats.matched != m0:
            code = MATCHED
        else:
            code = REJECTED
        rows.append((scan.stamp, pose[0], pose[1], pose[2],
                     r.inliers if r is not None else -1,
                     r.rmse_m if r is not None else np.nan, code,
                     int(getattr(icp.stats, 'turn_fired', 0) != f0)))
    return np.asarray(rows, float), icp.stats.as_dict(), cpu


def _increments(p: np.ndarray) -> np.ndarray:
    """(T-1, 3) robot-frame increments of poses (T, 3)."""
    d = np.diff(p[:, :2], axis=0)
    c, s = np.cos(p[:-1, 2]), np.sin(p[:-1, 2])
    dth = np.angle(np.exp(1j * np.diff(p[:, 2])))
    return np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth))


def lap_consistency(rows: np.ndarray, copies: int, window_s: float = 1.0,
                    jump_deg: float = 10.0) -> dict:
    """Heading disagreement of lap 2 against lap 1 (rows of ``run_icp``; laps of equal length).

    Args:
        rows: (T, ≥4) per-scan rows, T = copies × scans per lap.
        copies: laps in the log (≥ 2; only laps 1 and 2 are compared).
        window_s: window length [s]; jump_deg: disagreement threshold [deg].
    Returns:
        ``windows_gt``: distinct integer seconds into the lap where the cumulative difference
        changes by more than ``jump_deg`` within ``window_s``; ``scans_gt5``: scans whose
        increments differ by > 5°; ``abs_max_deg``; ``cum_deg``: the sum at ``LAP_TIMES_S``.
    """
    n = rows.shape[0] // copies
    if n * copies != rows.shape[0]:
        raise ValueError(f'{rows.shape[0]} scans do not split into {copies} equal laps')
    i1 = _increments(rows[:n, 1:4])
    i2 = _increments(rows[n:2 * n, 1:4])
    tt = rows[1:n, 0] - rows[0, 0]
    dd = np.degrees(np.angle(np.exp(1j * (i2[:, 2] - i1[:, 2]))))
    cum = np.cumsum(dd)
    w = np.minimum(np.searchsorted(tt, tt + window_s), cum.shape[0] - 1)
    jw = np.abs(cum[w] - cum)
    at = np.minimum(np.searchsorted(tt, LAP_TIMES_S), cum.shape[0] - 1)
    return {'windows_gt': int(np.unique(np.floor(tt[jw > jump_deg])).shape[0]),
            'scans_gt5': int((np.abs(dd) > 5.0).sum()),
            'abs_max_deg': round(float(np.abs(cum).max()), 2),
            'cum_deg': {f'{t:g}': round(float(cum[k]), 1) for t, k in zip(LAP_TIMES_S, at)}}


def match_quality(rows: np.ndarray, copies: int = 1) -> dict:
    """Counts of poor accepted matches per copy (RMS > 0.04 m, > 0.03 m, inliers < 80)."""
    m = rows[:, 6] == MATCHED
    rm, inl = rows[:, 5], rows[:, 4]
    return {'matched': round(int(m.sum()) / copies, 1),
            'rmse_gt_0.04': round(int((m & (rm > 0.04)).sum()) / copies, 1),
            'rmse_gt_0.03': round(int((m & (rm > 0.03)).sum()) / copies, 1),
            'inliers_lt_80': round(int((m & (inl < 80)).sum()) / copies, 1),
            'rejected': round(int((rows[:, 6] == REJECTED).sum()) / copies, 1),
            'fired': round(int(rows[:, 7].sum()) / copies, 1)}


def odometry_relations(rows: np.ndarray, relations: Path, copies: int = 1) -> dict:
    """Relations error of lap 1's ICP odometry trajectory: all, short (≤ 30 s) and long."""
    from stsoslam_offline.evaluation.relations import evaluate_relations
    from stsoslam_offline.types import Trajectory

    n = rows.shape[0] // copies
    traj = Trajectory(stamps=rows[:n, 0].copy(), poses=rows[:n, 1:4].copy())
    r = evaluate_relations(traj, relations)
    out = {}
    for part, d in (('all', r), ('short', r['short']), ('long', r['long'])):
        out[part] = {'trans_m': round(d['translational_m']['mean'], 5),
                     'rot_deg': round(d['rotational_deg']['mean'], 4),
                     'n': d['relations_used']}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.icp_quality')
    sub = ap.add_subparsers(dest='cmd', required=True)
    r = sub.add_parser('run', help='ICP odometry alone over a log: quality figures')
    r.add_argument('log', type=Path)
    r.add_argument('--label', default='')
    r.add_argument('--copies', type=int, default=1, help='laps in the log (2: lap consistency)')
    r.add_argument('--relations', type=Path, help='relations file (lap 1 is scored)')
    r.add_argument('--set', action='append', default=[], dest='sets')
    r.add_argument('--csv', type=Path, help='append the row here')
    r.add_argument('--save', type=Path, help='keep the per-scan rows (.npy)')
    r.add_argument('--kernel', choices=('numba', 'numpy'), default='numba',
                   help="ICP's correspondence / scoring loops (scanmatch.ICP_KERNEL)")
    a = ap.parse_args(argv)
    from stsoslam_offline.frontend import scanmatch
    scanmatch.ICP_KERNEL = a.kernel
    rows, stats, cpu = run_icp(a.log, a.sets)
    out = {'label': a.label, 'log': a.log.name, 'copies': a.copies, 'sets': ' '.join(a.sets),
           'scans': int(rows.shape[0]), 'cpu_s_per_copy': round(cpu / a.copies, 3),
           'keyframes_per_copy': round(stats['keyframes'] / a.copies, 1)}
    out |= match_quality(rows, a.copies)
    for k in ('poor', 'turn_searched', 'turn_retried', 'turn_fired', 'catchup_retried',
              'catchup_accepted'):
        out[f'{k}_per_copy'] = round(stats[k] / a.copies, 1) if k in stats else ''
    if a.relations is not None:
        rel = odometry_relations(rows, a.relations, a.copies)
        for part, d in rel.items():
            out |= {f'rel_{part}_{k}': v for k, v in d.items()}
    if a.copies >= 2:
        lc = lap_consistency(rows, a.copies)
        out |= {'lap_windows_gt10': lc['windows_gt'], 'lap_scans_gt5': lc['scans_gt5'],
                'lap_abs_max_deg': lc['abs_max_deg']}
        out |= {f'lap_cum_{k}s': v for k, v in lc['cum_deg'].items()}
    if a.save is not None:
        np.save(a.save, rows)
    print(json.dumps(out))
    if a.csv is not None:
        new = not a.csv.exists()
        with a.csv.open('a', newline='', encoding='utf-8') as f:
            w = csv.DictWriter(f, fieldnames=list(out))
            if new:
                w.writeheader()
            w.writerow(out)
    return 0


if __name__ == '__main__':
    sys.exit(main())
