"""CPU of the front end, the render pass, the plots and the log reading on Intel, before / after
(issue 6, session 6), per stage, with a hash of each stage's output.

    python stsoslam_offline/bench/frontend_render.py --data ../shared/data \
        --code before=/tmp/wt_base --code after=. --out benchmarks/profile/frontend_render_s6.csv \
        [--whole before=PROFILE_DIR --whole after=PROFILE_DIR]

Every ``--code LABEL=DIR`` runs this file in a fresh process with DIR first on PYTHONPATH (the
library under test; this file itself needs nothing of it beyond the public functions), twice:
once with a fresh numba cache (``NUMBA_CACHE_DIR`` a new empty folder: what a fresh clone or
CI pays the first time, compilation included) and once warm (the checkout's own cache, filled
by the first pass of a warm-up process) — the warm figures are the run's cost. Stages:

- ``reading``: ``mapjob.paired_scans`` over the whole log (decode, pairing);
- ``ICP``: ``IcpOdometry.update`` over every pair (sha of the refined poses);
- ``render: grid`` / ``render: cloud``: ``OccupancyBuilder`` / ``PointCloudAccumulator`` along
  the refined poses (sha of log-odds + observed / of the points);
- ``plots``: ``plot_map`` and ``plot_uncertainty`` on that grid (the PNG bytes may differ
  between versions: the figures' layout is not part of the byte-identity);
- ``degeneracy``: the per-update degeneracy flag on every 4th scan's observations
  (``degeneracy.is_degenerate`` where the code has it, else ``degenerate_directions``);
- ``replay``: ``pipeline.ScanStore`` record + two replays (where the code has it), against the
  two extra reads of the log it replaces;
- ``process``: the worker's whole CPU (imports and numba's first use included).

``--whole LABEL=DIR`` adds the whole-run rows of a ``bench.profile_run`` output folder
(``runs.csv``: wall, CPU, RSS, hashes; ``timings.csv``: run.json's stage timings).
CPU is ``time.process_time`` of the worker (one process, no children). Nothing is estimated.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

INTEL = Path('intel-lab') / 'intel.orig.bag'


def _sha(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def _first_use() -> None:
    """Call each compiled kernel of the front end and the renderer once on a tiny input (the
    version under test may have none): numba loads them from its cache, or compiles them."""
    from stsoslam_offline.frontend import scanmatch as sm
    from stsoslam_offline.mapping import occupancy as occ
    if hasattr(sm, '_grid_correspond_kernel'):
        table = np.array([[0.0, 0.0, 0.0, 1.0], [1e300, 1e300, 0.0, 0.0]])
        a4, a3 = np.empty((1, 4)), np.empty((1, 3))
        sm._grid_correspond_kernel(np.zeros((1, 2)), 0.0, 0.0, table, np.zeros(4, np.int64),
                                   -1.0, -1.0, 2, 2, 1.0, 0.5, 1.0, False, 0.0, 0.0, 1.0, 0.05,
                                   a4, a3)
    if hasattr(sm, '_dilate_kernel'):
        sm._dilate_kernel(np.array([4], np.int64), np.zeros((1, 2)), 3, 9, 0.1, 0.0, 0.0,
                          np.zeros(9, np.int64))
    if hasattr(sm, '_points_kernel'):
        sm._points_kernel(np.ones((1, 2)), np.ones(1), 0.0, 2.0, True, 0.0, 0.0, np.empty((1, 2)))
    if hasattr(sm, '_cells_kernel'):
        sm._cells_kernel(np.zeros((2, 2)), 0.1)
    if hasattr(occ, '_count_ray_samples'):
        one = np.zeros(1, np.float32)
        area = occ._TILE * occ._TILE
        occ._count_ray_samples(one, one, one, one, np.zeros(1, np.int64), 0, 0, 1,
                               np.zeros(1, np.int32), occ._TILE_SHIFT, np.zeros(area, np.uint16))
    if hasattr(occ, '_apply_tile'):
        miss, hit = np.zeros(area, np.uint16), np.zeros(area, np.int64)
        occ._slots_seen(miss, hit, area)
        occ._apply_tile(miss, hit, 0, 0.85, -0.4, np.float32(-10), np.float32(10),
                        np.zeros(area, np.float32), np.zeros(area, bool))
    from stsoslam_offline.frontend import degeneracy as dg
    if hasattr(dg, '_min_eigenvalue_kernel'):
        dg._min_eigenvalue_kernel(np.ones((1, 2)), np.eye(2)[None], np.ones(1, bool))


def worker(data: Path) -> list[dict]:
    """The stages in this process (the library on sys.path is the one measured)."""
    c_start = time.process_time()
    from stsoslam_offline import mapjob
    from stsoslam_offline.config import load_config
    from stsoslam_offline.frontend.scanmatch import IcpOdometry
    from stsoslam_offline.mapping.cloud import PointCloudAccumulator
    from stsoslam_offline.mapping.occupancy import OccupancyBuilder
    c_imports = time.process_time() - c_start
    cfg = load_config()
    log = data / INTEL
    rows = [{'stage': 'imports (mapjob, scanmatch, mapping)', 'n': 1, 'cpu_s': c_imports,
             'wall_s': float('nan'), 'sha256_16': ''}]
    _, cpu, wall = _timed(_first_use)
    rows.append({'stage': "numba: first use of this area's kernels (load or compile)", 'n': 1,
                 'cpu_s': cpu, 'wall_s': wall, 'sha256_16': ''})
    pairs, cpu, wall = _timed(lambda: list(mapjob.paired_scans(log, cfg)))
    rows.append({'stage': 'reading (paired_scans, whole log)', 'n': len(pairs), 'cpu_s': cpu,
                 'wall_s': wall, 'sha256_16': _sha(*(s.ranges for s, _ in pairs[::97]))})
    icp = IcpOdometry(cfg.frontend)
    poses, cpu, wall = _timed(lambda: np.array([icp.update(s, p) for s, p in pairs]))
    rows.append({'stage': 'ICP (IcpOdometry.update, every scan)', 'n': len(pairs), 'cpu_s': cpu,
                 'wall_s': wall, 'sha256_16': _sha(poses)})

    def grid():
        b = OccupancyBuilder(cfg.map)
        for (s, _), p in zip(pairs, poses):
            b.add(s, p)
        return b.grid()
    g, cpu, wall = _timed(grid)
    rows.append({'stage': 'render: grid (OccupancyBuilder)', 'n': len(pairs), 'cpu_s': cpu,
                 'wall_s': wall, 'sha256_16': _sha(g.log_odds, g.observed, g.origin)})

    def cloud():
        c = PointCloudAccumulator(cfg.map.cloud_max_points, cfg.map.cloud_voxel_m)
        for (s, _), p in zip(pairs, poses):
            c.add(s, p)
        return c.points()
    pts, cpu, wall = _timed(cloud)
    rows.append({'stage': 'render: cloud (PointCloudAccumulator)', 'n': len(pairs), 'cpu_s': cpu,
                 'wall_s': wall, 'sha256_16': _sha(pts)})

    from stsoslam_offline.frontend import degeneracy as dg
    from stsoslam_offline.frontend.extract import extract_observations_batch
    sub = [s for s, _ in pairs[::4]]
    obs = [o for i in range(0, len(sub), 64)
           for o in extract_observations_batch(sub[i:i + 64], cfg.frontend)]
    decide = getattr(dg, 'is_degenerate', None) or (lambda o: bool(dg.degenerate_directions(o).degenerate))
    flags, cpu, wall = _timed(lambda: np.array([decide(o) for o in obs]))
    rows.append({'stage': 'degeneracy flag (every 4th scan; the filter loop: once per update)',
                 'n': len(obs), 'cpu_s': cpu, 'wall_s': wall, 'sha256_16': _sha(flags),
                 'note': json.dumps({'degenerate': int(flags.sum())})})
    from stsoslam_offline.plotting import plot_map, plot_uncertainty
    from stsoslam_offline.types import MapLandmarks, SlamResult, Trajectory
    stamps = np.array([s.stamp for s, _ in pairs])
    traj = Trajectory(stamps, poses)
    empty = MapLandmarks(np.zeros(0, np.int8), np.zeros((0, 2)), np.zeros((0, 2, 2)),
                         np.zeros(0, np.int32), np.zeros((0, 2, 2)), np.zeros(0, np.int64))
    rng = np.random.default_rng(0)
    ess = rng.uniform(1, 30, stamps.shape[0] // 3)
    res = SlamResult(trajectory=traj, best_trajectory=traj,
                     odometry=Trajectory(stamps, np.array([p for _, p in pairs])), landmarks=empty,
                     ess=ess, fading=np.ones_like(ess), update_stamps=stamps[::3][:ess.shape[0]],
                     pose_std=rng.uniform(0, 0.05, stamps.shape[0]), degenerate=[], counts={},
                     timings_s={})
    with tempfile.TemporaryDirectory() as tmp:
        _, cpu, wall = _timed(lambda: (plot_map(Path(tmp) / 'map.png', g, res, cfg.map),
                                       plot_uncertainty(Path(tmp) / 'u.png', stamps, res.pose_std,
                                                        res.update_stamps, ess, res.fading, [],
                                                        num_particles=30)))
    rows.append({'stage': 'plots (map.png + uncertainty.png, matplotlib import included)',
                 'n': 2, 'cpu_s': cpu, 'wall_s': wall, 'sha256_16': ''})
    try:
        from stsoslam_offline.pipeline import ScanStore
    except ImportError:
        ScanStore = None
    if ScanStore is not None:
        def replay():
            st = ScanStore(cfg.frontend.reuse_scans_mib)
            for _ in st.record(iter(pairs)):
                pass
            a = [s for s, _ in st.replay()]
            b = [s for s, _ in st.replay()]
            return a, b, st.summary()
        (a, b, summ), cpu, wall = _timed(replay)
        rows.append({'stage': 'replay (ScanStore: record + 2 replays; replaces 2 reads)',
                     'n': len(pairs), 'cpu_s': cpu, 'wall_s': wall,
                     'sha256_16': _sha(*(s.ranges for s in a[::97])),
                     'note': json.dumps(summ)})
    rows.append({'stage': 'process (all of the above, imports and numba first use included)',
                 'n': 1, 'cpu_s': time.process_time(), 'wall_s': float('nan'), 'sha256_16': ''})
    return rows


def run_code(label: str, code: Path, data: Path, fresh_cache: bool) -> list[dict]:
    env = dict(os.environ, PYTHONPATH=str(code.resolve()))
    tmp = None
    if fresh_cache:
        tmp = tempfile.mkdtemp(prefix='s6_numba_cache_')
        env['NUMBA_CACHE_DIR'] = tmp
    cmd = [sys.executable, str(Path(__file__).resolve()), '--worker', '--data', str(data.resolve())]
    out = subprocess.run(cmd, env=env, cwd=str(code), capture_output=True, text=True, check=True)
    rows = json.loads(out.stdout.strip().splitlines()[-1])
    rev = subprocess.run(['git', '-C', str(code), 'rev-parse', '--short', 'HEAD'],
                         capture_output=True, text=True).stdout.strip()
    for r in rows:
        r.update(label=label, code_rev=rev, numba_cache='fresh' if fresh_cache else 'warm',
                 load_1min=round(os.getloadavg()[0], 2))
    return rows


def whole_rows(label: str, folder: Path) -> list[dict]:
    """Whole-run rows from a ``bench.profile_run`` folder (its runs.csv / timings.csv)."""
    out = []
    with open(folder / 'runs.csv', newline='') as fh:
        runs = list(csv.DictReader(fh))
    timings = {}
    if (folder / 'timings.csv').is_file():
        with open(folder / 'timings.csv', newline='') as fh:
            for r in csv.DictReader(fh):
                timings.setdefault(r['variant'], {})[r['key']] = float(r['seconds'])
    for i, r in enumerate(runs):
        t = timings.get(r['variant'], {})
        out.append({'label': label, 'code_rev': r['code'], 'numba_cache': 'warm',
                    'stage': f"whole map run ({r['variant']}, profiler {r['profiler']})", 'n': 1,
                    'cpu_s': float(r['cpu_s']), 'wall_s': float(r['wall_s']),
                    'load_1min': r['load_before'],
                    'sha256_16': '/'.join(r[k][:8] for k in ('trajectory_sha', 'landmarks_sha',
                                                              'map_pgm_sha', 'cloud_sha')),
                    'note': json.dumps({'relations_m': r['relations_m'],
                                        'max_child_rss_mib': r['max_child_rss_mib'],
                                        **{k: round(v, 2) for k, v in t.items()
                                           if k in ('slam.scan_matching_cpu_s', 'refine_cpu_s',
                                                    'render_s', 'export_s', 'slam.read_sync_s',
                                                    'total_s')}})})
    return out


FIELDS = ['label', 'code_rev', 'numba_cache', 'stage', 'n', 'cpu_s', 'wall_s', 'load_1min',
          'sha256_16', 'note']


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--data', type=Path, required=True)
    ap.add_argument('--worker', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--code', action='append', default=[], help='LABEL=DIR (repeatable)')
    ap.add_argument('--whole', action='append', default=[], help='LABEL=PROFILE_RUN_DIR')
    ap.add_argument('--out', type=Path)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.data)))
        return 0
    rows: list[dict] = []
    for spec in args.code:
        label, _, d = spec.partition('=')
        code = Path(d)
        run_code(label, code, args.data, fresh_cache=False)          # fill the warm cache
        rows += run_code(label, code, args.data, fresh_cache=True)
        rows += run_code(label, code, args.data, fresh_cache=False)
    for spec in args.whole:
        label, _, d = spec.partition('=')
        rows += whole_rows(label, Path(d))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS, extrasaction='ignore')
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
    print(f'wrote {args.out} ({len(rows)} rows)', file=sys.stderr)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
