"""``stsoslam-offline``: the one console script; the only module that prints (CONVENTIONS §10).

Exit codes: 0 success; 2 bad input, bad config or usage (one line on stderr);
1 an internal error (a bug: the message says so; ``--debug`` shows the traceback).
"""
from __future__ import annotations

import argparse
import atexit
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable

from stsoslam_offline import __version__
from stsoslam_offline.errors import Interrupted, StsoslamError, stop_in_chain
from stsoslam_offline.stop_signal import cancel_retry, raise_when_safe

EPILOG = """examples:
  stsoslam-offline info sample_logs/corridor.clf
  stsoslam-offline map sample_logs/corridor.clf -o out/corridor
  stsoslam-offline map run.bag -o out/run --algorithm fastslam2 --particles 50 --odometry icp
  stsoslam-offline check out/corridor --floorplan sample_logs/corridor.floorplan.geojson
  stsoslam-offline evaluate out/intel --relations intel.relations
  stsoslam-offline convert run.bag run.mcap
  stsoslam-offline bench paper -o results/paper --quick
"""


class StopRequested(KeyboardInterrupt):
    """Raised by the signal handler of a ``_Stop(immediate=True)`` block (SIGINT/SIGTERM)."""


class _Stop:
    """SIGINT/SIGTERM set a flag that the run polls once per scan; with ``immediate`` the
    handler also raises ``StopRequested`` (a KeyboardInterrupt) at the next bytecode.

    Polling alone is not prompt under load: before the first scan the run imports scipy,
    checksums the log and opens it, and a loaded 2-core machine stretches those seconds
    (measured: SIGTERM 1 s after ``OUT.partial`` appeared was first polled 2.85 s later).
    The raise waits a moment when the handler interrupts numba's own Python code
    (``stop_signal.raise_when_safe``). ``immediate`` suits a single in-process run
    (``map``): ``run_map`` catches any BaseException, marks ``OUT.partial/PARTIAL`` and
    re-raises; being a KeyboardInterrupt, the exception is not swallowed by ``except
    Exception`` clauses on the way (readers turning errors into FormatError). ``batch`` keeps the flag, which its scheduler loop
    polls and forwards to the workers.
    """

    def __init__(self, immediate: bool = False) -> None:
        self.requested = False
        self.immediate = immediate
        self._old: dict = {}

    def __enter__(self) -> '_Stop':
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:       # not the main thread (tests calling main from a thread)
                pass
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:           # a second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.requested = True
        if self.immediate:
            name = signal.Signals(signum).name
            raise_when_safe(lambda: StopRequested(f'stopped by {name}'), frame)

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._old:                # handlers were installed: this is the main thread
            cancel_retry()
        for sig, old in self._old.items():
            signal.signal(sig, old)
        if (self.requested and exc_type is not None
                and issubclass(exc_type, (KeyboardInterrupt, Interrupted))):
            # main() will print the message and return 130; skip the interpreter's
            # finalisation after that (unloading numpy/scipy/matplotlib and their thread
            # pools: 0.2-0.9 s measured at load 11 on 2 cores), nothing is left to clean
            # up: the run folder is marked PARTIAL already (batch: the index is written
            # and the worker pool shut down).
            atexit.register(_exit_now, 130)

    def __call__(self) -> bool:
        return self.requested


def _exit_now(code: int) -> None:
    """Flush the standard streams and leave at once (an atexit hook; see ``_Stop``)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


class _Progress:
    """A bar with ETA on a terminal, plain lines otherwise; silent with -q."""

    def __init__(self, total: int | None, quiet: bool, label: str = 'scans') -> None:
        self.total = total
        self.quiet = quiet
        self.label = label
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.last_plain = 0.0

    def __call__(self, done: int, stamp: float) -> None:
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        now = time.perf_counter()
        if self.tty:
            if self.total:
                frac = min(done / self.total, 1.0)
                eta = el / frac - el if frac > 0 else float('nan')
                bar = '#' * int(30 * frac) + '-' * (30 - int(30 * frac))
                sys.stderr.write(f'\r[{bar}] {done}/{self.total} {self.label}  {el:5.1f} s  ETA {eta:5.1f} s')
            else:
                sys.stderr.write(f'\r{done} {self.label}  {el:5.1f} s')
            sys.stderr.flush()
        elif now - self.last_plain >= 5.0:
            self.last_plain = now
            tot = f'/{self.total}' if self.total else ''
            sys.stderr.write(f'progress: {done}{tot} {self.label}, {el:.1f} s\n')

    def close(self) -> None:
        if self.tty and not self.quiet:
            sys.stderr.write('\n')


# --------------------------------------------------------------------------- parser

def _add_input_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group('input')
    g.add_argument('--format', default=None, help='log format (default: from the file name)')
    g.add_argument('--scan-topic', default=None, help='LaserScan topic (bags, MCAP)')
    g.add_argument('--odom-topic', default=None, help='Odometry topic (bags, MCAP)')
    g.add_argument('--lenient', action='store_true',
                   help='skip bad records (counted and located) instead of failing')


def _add_config_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group('configuration')
    g.add_argument('--config', type=Path, default=None, help='YAML file with the settings it changes')
    g.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE',
                   help='override one setting, e.g. filter.num_particles=50 (repeatable)')


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog='stsoslam-offline', formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Offline 2-D laser + odometry SLAM: landmark maps, occupancy maps and '
                    'surveyed-distance checks (STSOSLAM, FastSLAM 2.0, CDFastSLAM).',
        epilog=EPILOG)
    ap.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    ap.add_argument('--debug', action='store_true', help='show tracebacks')
    ap.add_argument('-q', '--quiet', action='store_true', help='no progress output')
    sub = ap.add_subparsers(dest='command', metavar='COMMAND')

    p = sub.add_parser('info', help='what a log holds: format, topics, counts, span, FOV, anomalies')
    p.add_argument('log', type=Path)
    p.add_argument('--json', action='store_true')
    _add_input_options(p)

    p = sub.add_parser('map', help='run SLAM on a log and write the map products',
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    p.add_argument('log', type=Path)
    g = p.add_argument_group('output')
    g.add_argument('-o', '--out', type=Path, required=True, help='output folder')
    g.add_argument('--force', action='store_true', help='replace an existing non-empty output folder')
    f = p.add_argument_group('filter')
    f.add_argument('--algorithm', choices=['stsoslam', 'cdfastslam', 'fastslam2', 'fastslam1'])
    f.add_argument('--particles', type=int)
    f.add_argument('--seed', type=int)
    f.add_argument('--odometry', choices=['raw', 'icp'])
    f.add_argument('--refine', choices=['posegraph', 'none'], default=None,
                   help='pose-graph refinement after the filter (same as --set refine.posegraph=true|false)')
    x = p.add_argument_group('execution').add_mutually_exclusive_group()
    x.add_argument('--parallel', dest='parallel', action='store_const', const=True, default=None,
                   help='front end (reading, ICP, extraction) in a second process beside the filter')
    x.add_argument('--serial', dest='parallel', action='store_const', const=False,
                   help='one process (default; or set STSOSLAM_PARALLEL=0|1)')
    e = p.add_argument_group('evaluation (optional)')
    e.add_argument('--relations', type=Path, help='score against a SLAM-benchmark relations file')
    e.add_argument('--groundtruth', type=Path, help='score against a TUM ground-truth trajectory')
    e.add_argument('--floorplan', type=Path, help='check surveyed distances against a floor plan')
    _add_input_options(p)
    _add_config_options(p)

    p = sub.add_parser('render', help='map products again from a finished run')
    p.add_argument('out', type=Path)
    p.add_argument('--resolution', type=float, help='grid resolution [m]')
    _add_input_options(p)

    p = sub.add_parser('check', help='measured distances in the map vs a surveyed floor plan')
    p.add_argument('out', type=Path)
    p.add_argument('--floorplan', type=Path, required=True)
    p.add_argument('--tolerance-mm', type=float, default=None)
    p.add_argument('--surface', choices=['cloud', 'grid'], default='cloud',
                   help="what places each wall surface inside the wall the grid picks: the scan returns "
                        "of cloud.ply (default; unbiased under range noise) or the grid cells (session 5's rule)")
    p.add_argument('--json', action='store_true')

    p = sub.add_parser('evaluate', help='score a run: SLAM-benchmark relations or a TUM ground truth')
    p.add_argument('out', type=Path)
    gx = p.add_mutually_exclusive_group(required=True)
    gx.add_argument('--relations', type=Path)
    gx.add_argument('--groundtruth', type=Path)
    p.add_argument('--trajectory', default='trajectory.tum',
                   help='which trajectory file of the run to score (default: trajectory.tum)')
    p.add_argument('--json', action='store_true')

    p = sub.add_parser('features', help='draw one scan with its extracted lines and corners')
    p.add_argument('log', type=Path)
    p.add_argument('--scan', type=int, default=0, help='scan index (0-based)')
    p.add_argument('-o', '--out', type=Path, required=True, help='PNG file')
    _add_input_options(p)
    _add_config_options(p)

    p = sub.add_parser('convert', help='any log format to any other')
    p.add_argument('src', type=Path)
    p.add_argument('dst', type=Path)
    p.add_argument('--to', default=None, help='output format (default: from the extension)')
    p.add_argument('--force', action='store_true')
    _add_input_options(p)

    p = sub.add_parser('simulate', help='simulated survey logs (all four formats) with plan and ground truth')
    p.add_argument('--world', choices=['corridor', 'mine', 'office'], required=True)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('-o', '--out', type=Path, required=True)
    p.add_argument('--duration', type=float, default=None, help='seconds of driving (default: the whole path)')

    p = sub.add_parser('bench', help='benchmarks that write CSV, plots and summary.md')
    bsub = p.add_subparsers(dest='bench', metavar='STUDY')
    b = bsub.add_parser('paper', help="reproduce the paper's simulation study (Figs. 8-12)")
    b.add_argument('-o', '--out', type=Path, required=True)
    b.add_argument('--runs', type=int, default=30)
    b.add_argument('--quick', action='store_true')
    b.add_argument('--jobs', type=int, default=2)
    b = bsub.add_parser('speed', help='wall time of full webmap runs per estimator')
    b.add_argument('-o', '--out', type=Path, required=True)
    b.add_argument('--algorithm', action='append', default=None)
    b.add_argument('--particles', type=int, action='append', default=None)
    b.add_argument('--fold', nargs='+', choices=['sequential', 'stacked'], default=['sequential'],
                   help="proposal fold(s) to time back to back (filter.proposal_fold); the main tables use the first")
    b.add_argument('--kernels', nargs='+', choices=['numpy', 'numba'], default=['numba'],
                   help='filter.kernels variant(s) to time back to back (numba is warmed up untimed first)')
    b = bsub.add_parser('mismatch', help='model-mismatch study (noise, slip, outliers) and NEES')
    b.add_argument('-o', '--out', type=Path, required=True)
    b.add_argument('--runs', type=int, default=10)
    b.add_argument('--quick', action='store_true')
    b = bsub.add_parser('reading', help='reader throughput and memory on the real logs')
    b.add_argument('-o', '--out', type=Path, required=True)
    b.add_argument('--data', type=Path, default=None)

    p = sub.add_parser('batch', help='map many logs: local processes or a Dask cluster')
    p.add_argument('inputs', nargs='+', type=Path, help='log files, folders or a manifest (CSV/YAML)')
    p.add_argument('-o', '--out', type=Path, required=True)
    p.add_argument('--jobs', type=int, default=None)
    p.add_argument('--scheduler', default=None, help="Dask scheduler address, or 'local'")
    p.add_argument('--floorplan', type=Path, default=None)
    p.add_argument('--relations-dir', type=Path, default=None)
    p.add_argument('--force', action='store_true')
    _add_config_options(p)

    sub.add_parser('config', help='the default configuration as YAML')
    return ap


# --------------------------------------------------------------------------- commands

def _read_options(args) -> dict:
    return {'format': args.format or 'auto', 'scan_topic': args.scan_topic,
            'odom_topic': args.odom_topic, 'lenient': args.lenient}


def _effective_config(args):
    from stsoslam_offline.config import load_config
    extra: dict = {}
    if getattr(args, 'format', None):
        extra.setdefault('input', {})['format'] = args.format
    for key in ('scan_topic', 'odom_topic'):
        if getattr(args, key, None):
            extra.setdefault('input', {})[key] = getattr(args, key)
    if getattr(args, 'lenient', False):
        extra.setdefault('input', {})['lenient'] = True
    if getattr(args, 'algorithm', None):
        extra.setdefault('filter', {})['algorithm'] = args.algorithm
    if getattr(args, 'particles', None) is not None:
        extra.setdefault('filter', {})['num_particles'] = args.particles
    if getattr(args, 'seed', None) is not None:
        extra.setdefault('filter', {})['seed'] = args.seed
    if getattr(args, 'odometry', None):
        extra.setdefault('frontend', {})['odometry'] = args.odometry
    if getattr(args, 'refine', None):
        extra.setdefault('refine', {})['posegraph'] = args.refine == 'posegraph'
    return load_config(getattr(args, 'config', None), getattr(args, 'overrides', []), extra)


def cmd_info(args) -> int:
    import dataclasses

    import formats
    meta = formats.describe(args.log, **_read_options(args))
    d = dataclasses.asdict(meta)
    if args.json:
        print(json.dumps(d, indent=2, default=str))
        return 0
    def fmt(v, unit='', prec=3):
        return '-' if v is None else (f'{v:.{prec}f}{unit}' if isinstance(v, float) else f'{v}{unit}')
    print(f'log:            {meta.path}')
    print(f'format:         {meta.format}')
    if meta.topics:
        print('topics:         ' + ', '.join(f'{t} ({ty})' for t, ty in meta.topics.items()))
    if meta.scan_topic or meta.odom_topic:
        print(f'using:          scans {meta.scan_topic}, odometry {meta.odom_topic}')
    print(f'scans:          {meta.scans}')
    print(f'odometry:       {meta.odometry}')
    print(f'time span:      {fmt(meta.start_s)} .. {fmt(meta.end_s)} s ({meta.duration_s:.1f} s)')
    print(f'field of view:  {fmt(meta.fov_deg, " deg", 1)}, {fmt(meta.beams)} beams, '
          f'resolution {fmt(meta.angular_resolution_deg, " deg", 3)}')
    print(f'range limits:   {fmt(meta.min_range_m, " m", 2)} .. {fmt(meta.max_range_m, " m", 2)}')
    print(f'odometry path:  {meta.path_length_m:.1f} m')
    if meta.reordered:
        print(f'reordered:      {meta.reordered} records moved to restore time order')
    n_skip = getattr(meta, 'skipped_total', len(meta.skipped))
    if n_skip:
        print(f'skipped:        {n_skip} bad records; first at ' +
              '; '.join(f'{s.where} ({s.reason})' for s in meta.skipped[:3]))
    for a in meta.anomalies:
        print(f'anomaly:        {a}')
    return 0


def _scan_total(log: Path, args) -> int | None:
    """Scan count for the progress bar when the container knows it cheaply (bags, MCAP)."""
    if log.suffix in ('.clf', '.log', '.gz', '.txt'):
        return None
    try:
        import formats
        with formats.open_log(log, **_read_options(args)) as reader:
            n = reader.metadata().scans
            return n or None
    except Exception:  # noqa: BLE001 - the bar is a nicety; the real read reports errors
        return None


def cmd_map(args) -> int:
    from stsoslam_offline.mapjob import run_map
    cfg = _effective_config(args)
    progress = _Progress(_scan_total(args.log, args), args.quiet)
    with _Stop(immediate=True) as stop:
        try:
            summary = run_map(args.log, args.out, cfg, force=args.force, progress=progress,
                              should_stop=stop, relations=args.relations,
                              groundtruth=args.groundtruth, floorplan=args.floorplan,
                              parallel=args.parallel)
        finally:
            progress.close()
    c = summary['counts']
    t = summary['timings_s']
    dur = summary['input'].get('duration_s') or 0.0
    print(f"mapped {c['scans']} scans ({c['updates']} filter updates) with {summary['algorithm']}, "
          f"{summary['particles']} particles, {summary['odometry_mode']} odometry")
    print(f"landmarks: {c['landmarks']}   wall time: {t['total_s']:.1f} s"
          + (f"   ({dur / t['total_s']:.0f}x real time)" if dur and t['total_s'] > 0 else ''))
    if summary.get('degenerate_stretches'):
        tot = sum(b - a for a, b in summary['degenerate_stretches'])
        print(f"warning: {len(summary['degenerate_stretches'])} stretches ({tot:.0f} s) where the "
              'geometry does not constrain travel; the map leans on odometry there')
    sk = summary['input'].get('skipped_count')
    if sk:
        print(f'warning: {sk} bad records skipped (--lenient); see run.json')
    if 'relations' in summary:
        r = summary['relations']
        print(f"relations: {r['translational_m']['mean']:.3f} ± {r['translational_m']['std']:.3f} m, "
              f"{r['rotational_deg']['mean']:.2f} ± {r['rotational_deg']['std']:.2f} deg "
              f"({r['relations_used']} relations)")
    if 'distance_checks' in summary:
        _print_checks_summary(summary['distance_checks'])
    print(f'results in {args.out}/ (report.html)')
    return 0


def _print_checks_summary(d: dict) -> None:
    s = d.get('summary', d)

    def num(key: str, spec: str) -> str:
        v = s.get(key)
        return '-' if v is None else format(v, spec)
    print(f"distance checks: {s.get('found')}/{s.get('total')} found, RMSE {num('rmse_mm', '.0f')} mm, "
          f"bias {num('mean_error_mm', '+.0f')} mm, scale {num('scale', '.4f')}")


def cmd_render(args) -> int:
    from stsoslam_offline.render import render_run
    paths = render_run(args.out, resolution_m=args.resolution, read_options=_read_options(args))
    print(f'rendered {len(paths)} files in {args.out}/')
    return 0


def cmd_check(args) -> int:
    from stsoslam_offline.evaluation.floorplan import check_run_folder, write_check_outputs
    report = check_run_folder(args.out, args.floorplan, tolerance_mm=args.tolerance_mm,
                              surface=args.surface)
    write_check_outputs(args.out, report)
    d = report.to_dict()
    if args.json:
        print(json.dumps(d, indent=2, default=str))
        return 0
    print(f"{'span':<10}{'surveyed mm':>13}{'measured mm':>13}{'error mm':>10}  result")
    for c in d['checks']:
        if c['found']:
            res = 'pass' if c.get('passed') else 'FAIL'
            print(f"{c['name']:<10}{c['surveyed_mm']:>13.0f}{c['measured_mm']:>13.0f}{c['error_mm']:>+10.0f}  {res}")
        else:
            print(f"{c['name']:<10}{c['surveyed_mm']:>13.0f}{'-':>13}{'-':>10}  walls not found in the map")
    if report.surface_evidence:
        print(f'wall surfaces placed by: {report.surface_evidence}')
    _print_checks_summary(d)
    return 0


def cmd_evaluate(args) -> int:
    from stsoslam_offline.evaluation.trajectory import read_tum
    traj_path = args.out / args.trajectory if args.out.is_dir() else args.out
    traj = read_tum(traj_path)
    if args.relations is not None:
        from stsoslam_offline.evaluation.relations import evaluate_relations
        res = evaluate_relations(traj, args.relations)
    else:
        from stsoslam_offline.evaluation.trajectory import evaluate_groundtruth
        res = evaluate_groundtruth(traj, read_tum(args.groundtruth))
    if args.json:
        print(json.dumps(res, indent=2, default=float))
        return 0
    if args.relations is not None:
        for label, r in (('all', res), ('short (<= 30 s)', res.get('short')), ('long (> 30 s)', res.get('long'))):
            if not r or not r.get('relations_used'):
                continue
            print(f"{label:<16} {r['relations_used']:>5} relations: "
                  f"trans {r['translational_m']['mean']:.4f} ± {r['translational_m']['std']:.4f} m, "
                  f"rot {r['rotational_deg']['mean']:.3f} ± {r['rotational_deg']['std']:.3f} deg")
        unmatched = res.get('relations_total', 0) - res.get('relations_used', 0)
        if unmatched:
            print(f'warning: {unmatched} relations refer to stamps not in the trajectory')
    else:
        print(json.dumps(res, indent=2, default=float))
    return 0


def cmd_features(args) -> int:
    import formats
    from stsoslam_offline.frontend.debug_view import render_features
    from stsoslam_offline.frontend.extract import extract_features
    cfg = _effective_config(args)
    with formats.open_log(args.log, **_read_options(args)) as log:
        for i, scan in enumerate(log.scans()):
            if i == args.scan:
                break
        else:
            raise StsoslamError(f'{args.log}: has no scan #{args.scan} (it has {i + 1 if "i" in dir() else 0})')
    feats = extract_features(scan, cfg.frontend)
    render_features(scan, feats, args.out, title=f'{args.log.name} scan #{args.scan} (t={scan.stamp:.3f} s)')
    print(f'scan #{args.scan}: {len(feats.lines)} lines, {len(feats.corners)} corners -> {args.out}')
    return 0


def cmd_convert(args) -> int:
    import formats
    if args.dst.exists() and not args.force:
        raise StsoslamError(f'{args.dst}: exists (use --force to replace it)')
    counts = formats.convert(args.src, args.dst, to=args.to, **_read_options(args))
    print(f"converted {counts.get('scans', 0)} scans and {counts.get('odometry', 0)} odometry poses -> {args.dst}")
    return 0


def cmd_simulate(args) -> int:
    from stsoslam_offline.simulation.floorplan_world import simulate_world
    res = simulate_world(args.world, args.seed, args.out, duration_s=args.duration)
    print(f'simulated {args.world} (seed {args.seed}) -> {args.out}/')
    for k, v in (res or {}).items():
        if isinstance(v, (str, int, float, Path)):
            print(f'  {k}: {v}')
    return 0


def cmd_bench(args) -> int:
    if args.bench == 'paper':
        from stsoslam_offline.bench.paper import run_paper_bench
        run_paper_bench(args.out, runs=args.runs, quick=args.quick, jobs=args.jobs,
                        data_dir=_shared_data())
    elif args.bench == 'speed':
        from stsoslam_offline.bench.speed import run_speed_bench
        run_speed_bench(args.out, algorithms=args.algorithm, particles=args.particles,
                        data_dir=_shared_data(), folds=tuple(args.fold), kernels=tuple(args.kernels))
    elif args.bench == 'mismatch':
        from stsoslam_offline.bench.mismatch import run_mismatch_bench
        run_mismatch_bench(args.out, runs=args.runs, quick=args.quick, data_dir=_shared_data())
    elif args.bench == 'reading':
        from stsoslam_offline.bench.reading import run_reading_bench
        data = args.data or _shared_data()
        if data is None:
            raise StsoslamError('bench reading needs the real logs: pass --data DIR (../shared/data)')
        run_reading_bench(args.out, data)
    else:
        raise StsoslamError('bench needs a study: paper, speed, mismatch or reading')
    print(f'results in {args.out}/ (summary.md)' if args.bench in ('paper', 'mismatch') else f'results in {args.out}/')
    return 0


def _shared_data() -> Path | None:
    """../shared/data beside the checkout, when present (the developers' and CI's copy)."""
    here = Path(__file__).resolve().parents[1]
    p = here.parent / 'shared' / 'data'
    return p if p.is_dir() else None


def cmd_batch(args) -> int:
    from stsoslam_offline.batch import run_batch
    cfg = _effective_config(args)
    with _Stop() as stop:
        res = run_batch(args.inputs, args.out, cfg, jobs=args.jobs, scheduler=args.scheduler,
                        floorplan=args.floorplan, relations_dir=args.relations_dir,
                        force=args.force, should_stop=stop,
                        progress=None if args.quiet else (lambda msg: print(msg, file=sys.stderr)))
    ok = sum(1 for r in res['rows'] if r['status'] == 'ok')
    print(f"batch: {ok}/{len(res['rows'])} ok, {sum(1 for r in res['rows'] if r.get('reused'))} reused; "
          f"index in {args.out}/index.html")
    return 0 if ok == len(res['rows']) else 2


def cmd_config(args) -> int:
    from stsoslam_offline.config import SlamConfig, dump_yaml
    print(dump_yaml(SlamConfig()), end='')
    return 0


COMMANDS: dict[str, Callable] = {
    'info': cmd_info, 'map': cmd_map, 'render': cmd_render, 'check': cmd_check,
    'evaluate': cmd_evaluate, 'features': cmd_features, 'convert': cmd_convert,
    'simulate': cmd_simulate, 'bench': cmd_bench, 'batch': cmd_batch, 'config': cmd_config,
}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:          # argparse: usage errors exit 2, --help/--version exit 0
        return int(e.code or 0)
    if not args.command:
        parser.print_help(sys.stderr)
        return 2
    try:
        return COMMANDS[args.command](args)
    except Interrupted as err:
        print(f'stsoslam-offline: {err}; unfinished outputs are marked PARTIAL', file=sys.stderr)
        return 130
    except StsoslamError as err:
        if args.debug:
            raise
        print(f'stsoslam-offline: error: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.debug:
            raise
        print('stsoslam-offline: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as err:  # noqa: BLE001 - anything else is a bug; say so
        if args.debug:
            raise
        if stop_in_chain(err) is not None:
            print('stsoslam-offline: interrupted', file=sys.stderr)
            return 130
        print(f'stsoslam-offline: internal error (a bug): {type(err).__name__}: {err}\n'
              '  rerun with --debug for the traceback, and please report it', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
