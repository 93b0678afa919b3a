"""Front-end benchmark on the Intel Research Lab log: extraction cost and yield, ICP odometry cost
and accuracy (relations metric, Kümmerle et al. 2009), numpy vs open3d registration cost.

    python -m stsoslam_offline.bench.frontend --data ../shared/data -o benchmarks/frontend

Writes ``extraction.csv``, ``icp.csv``, ``registration.csv`` and ``SECTION.md`` (Markdown for
BENCHMARKS.md). Times are measured on the machine that runs it: CPU time of this process
(``time.process_time``) and wall time; on a shared machine the wall time includes waiting.
Library code: no prints; the ``main`` entry point reports to stderr only what it wrote.

Speed before/after (``--speed LABEL``): the front-end stages of a default ``map`` run on Intel —
ICP over every scan, then the observations of the scans where the filter updates, scan by scan
(``extract_observations``, what ``run_slam`` calls), in batches (``extract_observations_batch``)
and through ``frontend_stream`` where the code has it — with a SHA-256 of each stage's output,
appended as rows labelled LABEL to ``speed.csv``; the section is rewritten from all rows. Run it
once per code version in one snapshot, the bench file from this checkout and the library from
the version under test::

    PYTHONPATH=/tmp/wt_base python stsoslam_offline/bench/frontend.py --speed before
    python stsoslam_offline/bench/frontend.py --speed after
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.evaluation.relations import evaluate_relations, read_relations, relation_errors
from stsoslam_offline.frontend.degeneracy import degenerate_directions
from stsoslam_offline.frontend.extract import (extract_features, extract_features_batch,
                                               features_to_observations)
from stsoslam_offline.frontend.scanmatch import (GridMap, IcpOdometry, LocalMap, icp_point_to_line,
                                                 scan_normals, scan_points)
from stsoslam_offline.geometry import between
from stsoslam_offline.sync import odometry_at
from stsoslam_offline.types import Scan, Trajectory


def load_intel(data: Path):
    """Scans (time order), their stamps and raw odometry at the scan stamps."""
    from formats import open_log       # only the benchmark reads files; the core never imports formats
    scans, ot, op = [], [], []
    with open_log(data / 'intel-lab' / 'intel.orig.bag') as reader:
        for rec in reader.records():
            if isinstance(rec, Scan):
                scans.append(rec)
            else:
                ot.append(rec.stamp)
                op.append(rec.pose)
    stamps = np.array([s.stamp for s in scans])
    odo, ok = odometry_at(stamps, np.asarray(ot), np.asarray(op))
    if not ok.all():
        raise RuntimeError(f'{int((~ok).sum())} scans without odometry')
    return scans, stamps, odo


def _timed(fn):
    c, w = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c, time.perf_counter() - w


def bench_extraction(scans, cfg: FrontendConfig) -> list[dict]:
    rows = []
    n = len(scans)
    m = min(n, 3000)             # the single-scan path is slow; time it on the first 3000 scans
    _, cpu, wall = _timed(lambda: [extract_features(s, cfg) for s in scans[:m]])
    rows.append({'mode': f'per scan (extract_features), first {m} scans', 'scans': m,
                 'cpu_us_per_scan': 1e6 * cpu / m, 'wall_us_per_scan': 1e6 * wall / m})
    feats = None
    for b in (64, 256):
        fb, cpu, wall = _timed(lambda: [f for i in range(0, n, b)
                                        for f in extract_features_batch(scans[i:i + b], cfg)])
        rows.append({'mode': f'batches of {b} (extract_features_batch)', 'scans': n,
                     'cpu_us_per_scan': 1e6 * cpu / n, 'wall_us_per_scan': 1e6 * wall / n})
        feats = fb
    nl = np.array([len(f.lines) for f in feats])
    nc = np.array([len(f.corners) for f in feats])
    deg = np.array([degenerate_directions(features_to_observations(f, cfg),
                                          max_sigma_m=cfg.degeneracy_max_sigma_m).degenerate
                    for f in feats])
    lengths = np.concatenate([f.lines.length for f in feats])
    npts = np.concatenate([f.lines.n_points for f in feats])
    stats = {'lines_per_scan_mean': nl.mean(), 'lines_per_scan_p5': np.percentile(nl, 5),
             'lines_per_scan_p95': np.percentile(nl, 95), 'scans_with_a_line': (nl > 0).mean(),
             'corners_per_scan_mean': nc.mean(), 'scans_with_a_corner': (nc > 0).mean(),
             'line_length_median_m': float(np.median(lengths)),
             'line_points_median': float(np.median(npts)),
             'degenerate_scans': deg.mean()}
    for r in rows:
        r.update(stats)
    return rows


def bench_extraction_361(data: Path, cfg: FrontendConfig) -> list[dict]:
    """Extraction cost on 361-beam scans (Radish seattle-corrected, 0.5 deg steps)."""
    from formats import open_log
    path = data / 'radish-corrected-logs' / 'seattle-corrected.log.gz'
    if not path.is_file():
        return []
    # lenient: the log's stamps restart at 0 in a few places (the reader skips and counts those)
    with open_log(path, lenient=True) as reader:
        scans = list(reader.scans())
    n = len(scans)
    rows = []
    feats, cpu, wall = _timed(lambda: [extract_features(s, cfg) for s in scans])
    rows.append({'mode': 'seattle, 361 beams: per scan (extract_features)', 'scans': n,
                 'cpu_us_per_scan': 1e6 * cpu / n, 'wall_us_per_scan': 1e6 * wall / n,
                 'lines_per_scan_mean': float(np.mean([len(f.lines) for f in feats])),
                 'corners_per_scan_mean': float(np.mean([len(f.corners) for f in feats]))})
    _, cpu, wall = _timed(lambda: extract_features_batch(scans, cfg))
    rows.append({'mode': f'seattle, 361 beams: one batch of {n} (extract_features_batch)', 'scans': n,
                 'cpu_us_per_scan': 1e6 * cpu / n, 'wall_us_per_scan': 1e6 * wall / n,
                 'lines_per_scan_mean': rows[0]['lines_per_scan_mean'],
                 'corners_per_scan_mean': rows[0]['corners_per_scan_mean']})
    return rows


def _rel_row(name, traj, rel_path, extra):
    r = evaluate_relations(traj, rel_path)
    err = relation_errors(traj, read_relations(rel_path))
    rel = read_relations(rel_path)
    short = err['used'] & (np.abs(rel.t2 - rel.t1) <= 30.0)
    row = {'odometry': name,
           'short_trans_median_m': float(np.median(err['trans_m'][short])),
           'short_rot_median_deg': float(np.median(err['rot_deg'][short]))}
    row.update(extra)
    for part in ('all', 'short', 'long'):
        d = r if part == 'all' else r[part]
        row[f'{part}_trans_mean_m'] = d['translational_m']['mean']
        row[f'{part}_trans_std_m'] = d['translational_m']['std']
        row[f'{part}_rot_mean_deg'] = d['rotational_deg']['mean']
        row[f'{part}_rot_std_deg'] = d['rotational_deg']['std']
        row[f'{part}_n'] = d['relations_used']
    return row


def bench_icp(scans, stamps, odo, rel_path, variants: dict[str, dict]) -> list[dict]:
    rows = [_rel_row('raw', Trajectory(stamps, odo), rel_path, {'cpu_s': 0.0, 'wall_s': 0.0})]
    for name, kw in variants.items():
        cfg = dataclasses.replace(FrontendConfig(), **kw)
        icp = IcpOdometry(cfg)
        out, cpu, wall = _timed(lambda: np.array([icp.update(s, p) for s, p in zip(scans, odo)]))
        st = icp.stats.as_dict()
        rows.append(_rel_row(name, Trajectory(stamps, out), rel_path,
                             {'cpu_s': cpu, 'wall_s': wall, 'matched': st['matched'],
                              'rejected': st['rejected_inliers'] + st['rejected_correction'],
                              'keyframes': st['keyframes'], 'median_rmse_m': st['median_rmse_m'],
                              'settings': ' '.join(f'{k}={v}' for k, v in kw.items()) or 'defaults'}))
    return rows


def bench_registration(scans, odo, pairs: int = 300) -> list[dict]:
    """Scan-to-previous-scan registration cost: numpy point-to-line (grid, k-d tree) vs open3d."""
    rows = []
    idx = np.linspace(1, len(scans) - 1, pairs).astype(int)
    jobs = []
    for k in idx:
        ref = scan_points(scans[k - 1], 30.0)
        src = scan_points(scans[k], 30.0)
        if ref.shape[0] < 40 or src.shape[0] < 40:
            continue
        jobs.append((ref, src, between(odo[k - 1], odo[k])))
    res = {}
    for kind in ('grid', 'kdtree'):
        maps = []
        for ref, _, _ in jobs:
            m = GridMap(1, 0.1) if kind == 'grid' else LocalMap(1)
            nrm, good = scan_normals(ref)
            m.add(ref[good], nrm[good])
            maps.append(m)
        out, cpu, wall = _timed(lambda: [icp_point_to_line(src, m, init).pose
                                         for (ref, src, init), m in zip(jobs, maps)])
        res[kind] = np.array(out)
        rows.append({'method': f'numpy point-to-line ({kind} map)', 'pairs': len(jobs),
                     'cpu_ms_per_match': 1e3 * cpu / len(jobs), 'wall_ms_per_match': 1e3 * wall / len(jobs)})
    try:
        import open3d as o3d
    except ImportError:        # pragma: no cover - open3d is a dependency of the package
        o3d = None
    if o3d is not None:
        reg = o3d.pipelines.registration

        def run():
            poses = []
            for ref, src, init in jobs:
                a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack((src, np.zeros(len(src))))))
                b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack((ref, np.zeros(len(ref))))))
                c, s = np.cos(init[2]), np.sin(init[2])
                T = np.eye(4)
                T[:2, :2] = [[c, -s], [s, c]]
                T[:2, 3] = init[:2]
                r = reg.registration_icp(a, b, 0.5, T, reg.TransformationEstimationPointToPoint(),
                                         reg.ICPConvergenceCriteria(max_iteration=15))
                M = r.transformation
                poses.append((M[0, 3], M[1, 3], np.arctan2(M[1, 0], M[0, 0])))
            return poses
        out, cpu, wall = _timed(run)
        out = np.array(out)
        d = between(res['grid'], out)
        rows.append({'method': 'open3d point-to-point (registration_icp, 3-D with z = 0)',
                     'pairs': len(jobs), 'cpu_ms_per_match': 1e3 * cpu / len(jobs),
                     'wall_ms_per_match': 1e3 * wall / len(jobs),
                     'median_diff_to_numpy_m': float(np.median(np.hypot(d[:, 0], d[:, 1])))})
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    fd, tmp = tempfile.mkstemp(prefix='.' + path.name, dir=path.parent)
    with os.fdopen(fd, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f'{v:.6g}' if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, path)


def _section(ext, icp, regs, n_scans, load_s, ext361=()) -> str:
    e0 = ext[0]
    out = ['## Front end on the Intel Research Lab log', '',
           f'Produced by `python -m stsoslam_offline.bench.frontend` ({platform.machine()}, '
           f'Python {platform.python_version()}, {os.cpu_count()} cores shared with other jobs: '
           'CPU time is the process\'s own, wall time includes waiting). '
           f'{n_scans} scans of 180 beams; reading the bag took {load_s:.1f} s (wall).', '',
           '### Line and corner extraction (default FrontendConfig)', '',
           '| mode | CPU µs/scan | wall µs/scan |', '| --- | ---: | ---: |']
    for r in list(ext) + list(ext361):
        out.append(f"| {r['mode']} | {r['cpu_us_per_scan']:.0f} | {r['wall_us_per_scan']:.0f} |")
    out += ['', f"Lines per scan: mean {e0['lines_per_scan_mean']:.2f} (5–95 %: "
            f"{e0['lines_per_scan_p5']:.0f}–{e0['lines_per_scan_p95']:.0f}); scans with a line "
            f"{100 * e0['scans_with_a_line']:.1f} %; corners per scan {e0['corners_per_scan_mean']:.2f} "
            f"(scans with a corner {100 * e0['scans_with_a_corner']:.1f} %); median line "
            f"{e0['line_length_median_m']:.2f} m / {e0['line_points_median']:.0f} points; scans flagged "
            f"degenerate (sigma_weak > 0.5 m) {100 * e0['degenerate_scans']:.1f} %."
            + (f" Seattle (361 beams): {ext361[0]['lines_per_scan_mean']:.2f} lines and "
               f"{ext361[0]['corners_per_scan_mean']:.2f} corners per scan." if ext361 else ''), '',
            '### Odometry: raw vs ICP (relations metric, mean ± std)', '',
            '| odometry | settings | CPU s | wall s | matched | all: trans m | all: rot deg | '
            'short (≤ 30 s): trans m | short: rot deg | short median: m / deg | long: trans m | long: rot deg |',
            '| --- | --- | ---: | ---: | ---: | --- | --- | --- | --- | --- | --- | --- |']
    for r in icp:
        def f(p):
            return (f"{r[f'{p}_trans_mean_m']:.3f} ± {r[f'{p}_trans_std_m']:.3f}",
                    f"{r[f'{p}_rot_mean_deg']:.2f} ± {r[f'{p}_rot_std_deg']:.2f}")
        a, s, lg = f('all'), f('short'), f('long')
        out.append(f"| {r['odometry']} | {r.get('settings', '')} | {r['cpu_s']:.1f} | {r['wall_s']:.1f} | "
                   f"{r.get('matched', '')} | {a[0]} | {a[1]} | {s[0]} | {s[1]} | "
                   f"{r['short_trans_median_m']:.3f} / {r['short_rot_median_deg']:.2f} | {lg[0]} | {lg[1]} |")
    out += ['', f"Relations: {icp[0]['all_n']} ({icp[0]['short_n']} short, {icp[0]['long_n']} long).", '',
            '### Registration cost, one scan against the previous one', '',
            '| method | pairs | CPU ms/match | wall ms/match |', '| --- | ---: | ---: | ---: |']
    for r in regs:
        out.append(f"| {r['method']} | {r['pairs']} | {r['cpu_ms_per_match']:.2f} | {r['wall_ms_per_match']:.2f} |")
    o3 = [r for r in regs if 'median_diff_to_numpy_m' in r]
    if o3:
        out += ['', f"open3d's result differs from the numpy grid match by {o3[0]['median_diff_to_numpy_m']:.3f} m "
                "(median). open3d's point-to-plane is 3-D and rank-deficient on planar scans (z, roll, "
                "pitch unconstrained), so only its point-to-point variant is timed; the numpy "
                "point-to-line matcher with a grid local map is what `IcpOdometry` uses."]
    return '\n'.join(out) + '\n'


def _sha(arrays) -> str:
    import hashlib
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _obs_arrays(obs_list):
    for o in obs_list:
        yield from (o.z, o.R, o.kind, o.endpoints)


def bench_speed(scans, odo, label: str, repeats: int = 1) -> list[dict]:
    """Front-end stages of a default map run on Intel, timed, with output hashes (see module doc)."""
    import math
    import subprocess

    import stsoslam_offline
    cfg = FrontendConfig()
    try:
        rev = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True, text=True,
                             cwd=Path(stsoslam_offline.__file__).parent, check=False).stdout.strip()
    except OSError:
        rev = ''
    code = str(Path(stsoslam_offline.__file__).parent.parent)
    # which front-end code ran: a hash of its modules' sources (the git revision is the
    # checkout's, which a worktree with older front-end files does not change)
    import hashlib
    src = hashlib.sha256()
    for m in ('extract', 'lines', 'corners', 'scanmatch', 'degeneracy'):
        src.update((Path(stsoslam_offline.__file__).parent / 'frontend' / f'{m}.py').read_bytes())
    src_sha = src.hexdigest()[:12]
    rows = []

    def row(stage, n, unit, cpu, wall, sha, **kw):
        d = {'label': label, 'code': code, 'rev': rev, 'frontend_src_sha': src_sha, 'stage': stage,
             'n': n, 'unit': unit,
             'cpu_s': cpu, 'wall_s': wall, 'cpu_us_per_unit': 1e6 * cpu / max(n, 1), 'sha256_16': sha}
        d.update(kw)
        rows.append(d)

    best = None
    for _ in range(repeats):
        icp = IcpOdometry(cfg)
        out, cpu, wall = _timed(lambda: np.array([icp.update(s, p) for s, p in zip(scans, odo)]))
        if best is None or cpu < best[1]:
            best = (out, cpu, wall, icp.stats.as_dict())
    poses, cpu, wall, st = best
    row('ICP odometry, every scan (IcpOdometry.update)', len(scans), 'scan', cpu, wall, _sha([poses]),
        keyframes=st['keyframes'], matched=st['matched'])
    # the scans where run_slam updates the filter (GMapping-style thresholds on the refined poses)
    upd, last = [], None
    min_a = math.radians(cfg.min_update_angle_deg)
    for k, p in enumerate(poses):
        if last is not None:
            d = between(last, p)
            if not (math.hypot(d[0], d[1]) >= cfg.min_update_distance_m or abs(d[2]) >= min_a):
                continue
        upd.append(k)
        last = p
    us = [scans[k] for k in upd]
    from stsoslam_offline.frontend.extract import extract_observations, extract_observations_batch
    res = []
    for _ in range(repeats):
        o, cpu, wall = _timed(lambda: [extract_observations(s, cfg) for s in us])
        res.append((cpu, wall))
    cpu, wall = min(res)
    row('extraction at updates, scan by scan (extract_observations)', len(us), 'update scan', cpu, wall,
        _sha(_obs_arrays(o)))
    o, cpu, wall = _timed(lambda: [x for i in range(0, len(us), 64)
                                   for x in extract_observations_batch(us[i:i + 64], cfg)])
    row('extraction at updates, batches of 64 (extract_observations_batch)', len(us), 'update scan',
        cpu, wall, _sha(_obs_arrays(o)))
    try:
        from stsoslam_offline.frontend.extract import frontend_stream
    except ImportError:
        frontend_stream = None
    if frontend_stream is not None:
        tm: dict = {}
        items, cpu, wall = _timed(lambda: list(frontend_stream(zip(scans, odo), cfg, IcpOdometry(cfg),
                                                               timings=tm)))
        sp = np.array([it.pose for it in items])
        so = [it.observations for it in items if it.update]
        row('frontend_stream: ICP + update decision + batched extraction', len(scans), 'scan', cpu, wall,
            _sha([sp]) + ' / ' + _sha(_obs_arrays(so)),
            icp_cpu_s=tm['scan_matching_cpu_s'], extraction_cpu_s=tm['extraction_cpu_s'], updates=len(so))
    return rows


def _read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline='') as fh:
        return list(csv.DictReader(fh))


def _speed_section(rows: list[dict]) -> str:
    out = ['### Front-end speed before / after (Intel, default FrontendConfig)', '',
           'Produced by `python stsoslam_offline/bench/frontend.py --speed LABEL` once per code '
           'version, in one snapshot of the other modules (the library under test on PYTHONPATH; '
           'CPU time of the process, wall time includes waiting on the shared 2-core machine). '
           '`sha256` is a hash of the stage\'s output (refined poses; observations z, R, kind, '
           'endpoints): equal hashes are bitwise-equal outputs. The front end is named by a hash '
           'of its five modules\' sources.', '',
           '| code | stage | n | CPU s | wall s | CPU µs per unit | sha256 (16) |',
           '| --- | --- | ---: | ---: | ---: | ---: | --- |']
    for r in rows:
        f = {k: float(r[k]) for k in ('cpu_s', 'wall_s', 'cpu_us_per_unit')}
        out.append(f"| {r['label']} (front end `{r.get('frontend_src_sha', '')}`) | {r['stage']} | {r['n']} {r['unit']}s | {f['cpu_s']:.2f} | "
                   f"{f['wall_s']:.2f} | {f['cpu_us_per_unit']:.0f} | `{r['sha256_16']}` |")
    return '\n'.join(out) + '\n'


def run_speed(data: Path, out_dir: Path, label: str, repeats: int = 1) -> dict[str, Path]:
    """Append ``bench_speed`` rows for ``label`` to speed.csv (replacing that label's old rows)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    scans, stamps, odo = load_intel(data)
    new = bench_speed(scans, odo, label, repeats)
    path = out_dir / 'speed.csv'
    rows = [r for r in _read_csv(path) if r.get('label') != label] + new
    _write_csv(path, rows)
    # SECTION.md: the main section as last written by ``run`` (up to the speed part), then the
    # speed section from all rows of speed.csv
    sec = out_dir / 'SECTION.md'
    head = sec.read_text().split('### Front-end speed before / after')[0].rstrip() + '\n\n' \
        if sec.is_file() else ''
    fd, tmp = tempfile.mkstemp(prefix='.SECTION', dir=out_dir)
    with os.fdopen(fd, 'w') as fh:
        fh.write(head + _speed_section(_read_csv(path)))
    os.replace(tmp, sec)
    return {'speed': path, 'section': sec}


def run(data: Path, out_dir: Path, variants: dict[str, dict] | None = None) -> dict[str, Path]:
    """Run all front-end benchmarks and write CSV + SECTION.md into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (scans, stamps, odo), _, load_s = _timed(lambda: load_intel(data))
    cfg = FrontendConfig()
    ext = bench_extraction(scans, cfg)
    ext361 = bench_extraction_361(data, cfg)
    if variants is None:
        variants = {'icp (every scan)': {},
                    'icp, skip near-stationary': {'icp_min_distance_m': 0.02, 'icp_min_angle_deg': 0.5},
                    'icp, sparse': {'icp_min_distance_m': 0.1, 'icp_min_angle_deg': 3.0},
                    'icp, k-d tree map': {'icp_map': 'kdtree'}}
    icp = bench_icp(scans, stamps, odo, data / 'intel-lab' / 'intel.relations', variants)
    regs = bench_registration(scans, odo)
    paths = {'extraction': out_dir / 'extraction.csv', 'icp': out_dir / 'icp.csv',
             'registration': out_dir / 'registration.csv', 'section': out_dir / 'SECTION.md'}
    _write_csv(paths['extraction'], ext + ext361)
    _write_csv(paths['icp'], icp)
    _write_csv(paths['registration'], regs)
    text = _section(ext, icp, regs, len(scans), load_s, ext361)
    speed = _read_csv(out_dir / 'speed.csv')
    if speed:
        text += '\n' + _speed_section(speed)
    fd, tmp = tempfile.mkstemp(prefix='.SECTION', dir=out_dir)
    with os.fdopen(fd, 'w') as fh:
        fh.write(text)
    os.replace(tmp, paths['section'])
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--data', type=Path, default=Path(__file__).resolve().parents[2].parent / 'shared' / 'data')
    ap.add_argument('-o', '--out', type=Path, default=Path('benchmarks/frontend'))
    ap.add_argument('--speed', metavar='LABEL', help='only the before/after speed rows, labelled LABEL')
    ap.add_argument('--repeats', type=int, default=1, help='--speed: best CPU of this many runs')
    a = ap.parse_args(argv)
    paths = run_speed(a.data, a.out, a.speed, a.repeats) if a.speed else run(a.data, a.out)
    sys.stderr.write('wrote ' + ', '.join(str(p) for p in paths.values()) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
