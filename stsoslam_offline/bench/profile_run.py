"""Where the time of one whole ``map`` run goes (issue 6): per-stage CPU from a sampling
profiler, beside the run's own ``run.json`` timings and the whole command's wall / CPU time.

``python -m stsoslam_offline.bench.profile_run --data ../shared/data --out benchmarks/profile
[--variant NAME=ENV ...] [--pyspy] [--set KEY=VALUE ...]`` runs ``stsoslam-offline map`` on
``intel-lab/intel.orig.bag`` (with ``--relations``) once per variant, each in a fresh process,
one after the other (never two heavy jobs at once), and writes into ``--out``:

- ``runs.csv``: one row per variant: wall [s], user + sys CPU of the command and all its
  children [s], peak RSS of the largest process [MiB], load average before / after, relations
  error, sha256 of ``trajectory.tum`` and ``landmarks.geojson`` (equal rows = identical results);
- ``timings.csv``: the ``run.json`` ``timings_s`` of each variant (wall seconds per stage);
- ``stages.csv`` (``--pyspy``): per-stage CPU seconds from py-spy's samples (100 Hz, idle
  excluded, child processes included), each sample given to the *innermost* stage on its stack,
  so the rows of one variant add up to the whole (association is not counted inside the filter
  step, reading not inside ICP).

A variant is ``NAME=ENVVAR=VALUE[,ENVVAR=VALUE]`` (e.g. ``serial=STSOSLAM_PARALLEL=0``): the
environment the command runs with. py-spy is optional (``pip install py-spy``); without it
``stages.csv`` is not written. Figures are measured, never estimated; on a shared machine read
wall time beside CPU time and the load average.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

INTEL_BAG = Path('intel-lab') / 'intel.orig.bag'
INTEL_REL = Path('intel-lab') / 'intel.relations'
RATE_HZ = 100

# (stage, file-path fragment, function name or None for any function of that file); a sample
# goes to the first rule matched by the innermost frame that matches any rule.
RULES: list[tuple[str, str, str | None]] = [
    ('imports', '<frozen importlib', None),
    ('checksum', 'mapjob.py', 'input_checksum'),
    ('reading', 'mapjob.py', 'paired_scans'),
    ('reading', 'formats/', None),
    ('reading', 'sync.py', None),
    ('reading', 'rosbags/', None),
    ('ICP', 'frontend/scanmatch.py', None),
    ('ICP', 'frontend/icp_gate.py', None),
    ('extraction', 'frontend/extract.py', 'extract_observations_batch'),
    ('extraction', 'frontend/lines.py', None),
    ('extraction', 'frontend/corners.py', None),
    ('loop closure', 'frontend/loop_closure.py', None),
    ('association', 'filters/association.py', None),
    ('filter step', 'filters/', None),
    ('filter step', 'models/', None),
    ('filter step', 'frontend/degeneracy.py', None),
    # the front-end child blocked on a full queue (py-spy does not see a semaphore wait as idle)
    ('queue: waiting for the filter / transport', 'pipeline.py', '_frontend_worker'),
    ('queue: waiting for the filter / transport', 'multiprocessing/queues.py', None),
    ('render: occupancy grid', 'mapping/render_pass.py', None),
    ('render: occupancy grid', 'mapping/occupancy.py', None),
    ('render: point cloud', 'mapping/cloud.py', None),
    ('export: map.pgm/yaml', 'mapping/exports.py', 'write_pgm_yaml'),
    ('export: map.png', 'plotting.py', 'plot_map'),
    ('export: landmarks', 'mapping/exports.py', 'write_landmarks_geojson'),
    ('export: landmarks', 'mapping/exports.py', 'write_landmarks_csv'),
    ('export: map.dxf', 'mapping/exports.py', 'write_dxf'),
    ('export: cloud.ply', 'mapping/exports.py', 'write_cloud_ply'),
    ('export: walls.ply', 'mapping/exports.py', 'write_walls_ply'),
    ('export: memory release', 'mapping/exports.py', 'release_free_memory'),
    ('export: trajectory files', 'evaluation/trajectory.py', 'write_tum'),
    ('evaluation (relations)', 'evaluation/relations.py', None),
    ('report: uncertainty.png', 'plotting.py', 'plot_uncertainty'),
    ('report: html/md', 'report.py', None),
    ('export: diagnostics.npz, run.json', 'mapjob.py', '_run_into'),
    ('export: diagnostics.npz, run.json', 'mapjob.py', 'run_map'),
    ('SLAM loop bookkeeping', 'pipeline.py', None),
    ('SLAM loop bookkeeping', 'trajectory_store.py', None),
    ('render: loop', 'mapjob.py', 'render_grid'),
]


def _frame_parts(frame: str) -> tuple[str, str]:
    """``'func (path/file.py:12)'`` -> (func, path)."""
    func, _, rest = frame.partition(' (')
    return func.strip(), rest.rsplit(':', 1)[0]


def stage_of(stack: list[str]) -> str:
    """The stage of one sampled stack (outermost frame first): innermost matching rule wins;
    reading under ``render_grid`` is the render pass's second read of the log; everything under
    the pose-graph refinement (``posegraph/``, ``mapjob.refine_run``) is a ``refine: ...`` stage
    (its own code, or the reading / ICP it calls)."""
    refine = any('posegraph/' in _frame_parts(f)[1] or f.startswith('refine_run ')
                 for f in stack)
    for frame in reversed(stack):
        func, path = _frame_parts(frame)
        if refine and 'posegraph/' in path:
            return 'refine: pose graph (posegraph/)'
        for stage, frag, name in RULES:
            if frag in path and (name is None or name == func or func.startswith(name + '.')):
                if refine:
                    # the refinement's own reading / ICP / imports (posegraph/ calls them)
                    return f'refine: {stage}'
                if stage == 'reading' and any('render_grid' in f for f in stack):
                    return 'render: reading the log again'
                return stage
    return 'refine: other' if refine else 'other'


def parse_raw(path: Path) -> dict[str, int]:
    """py-spy ``--format raw`` (collapsed stacks, ``a;b;c N`` per line) -> samples per stage.

    With ``--subprocesses`` each stack starts with one ``process PID:"cmd"`` frame per level of
    the process tree: stages of a child process (the front-end process, the plot helper) are
    named ``[child] stage``.
    """
    out: dict[str, int] = defaultdict(int)
    for line in path.read_text(errors='replace').splitlines():
        stack, _, n = line.rpartition(' ')
        if not stack or not n.isdigit():
            continue
        parts = stack.split(';')
        depth = sum(1 for f in parts if f.startswith('process '))
        frames = [f for f in parts if not f.startswith('process ')]
        stage = stage_of(frames)
        out[('[child] ' + stage) if depth >= 2 else stage] += int(n)
    return dict(out)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.exists() else ''


def _peak_rss_mib(run_json: dict) -> float | None:
    v = (run_json.get('execution') or {}).get('peak_rss_mib')
    return float(v) if v is not None else None


def run_variant(name: str, env_over: dict[str, str], data: Path, work: Path, overrides: list[str],
                pyspy: bool, code: Path | None = None, run_id: str | None = None) -> dict:
    """One ``map`` run in a fresh process; returns its row (and stage samples with ``pyspy``).

    ``code``: a checkout (e.g. a ``git worktree`` of one commit) whose package is run: the
    command runs in that folder with it first on PYTHONPATH (``python -m`` puts the working
    folder first on ``sys.path``, so PYTHONPATH alone would not pick it).
    """
    data, work = data.resolve(), work.resolve()
    out = work / f'out_{run_id or name}'
    cmd = [sys.executable, '-m', 'stsoslam_offline.cli', '-q', 'map', str(data / INTEL_BAG),
           '-o', str(out), '--relations', str(data / INTEL_REL), '--force']
    for o in overrides:
        cmd += ['--set', o]
    raw = work / f'pyspy_{run_id or name}.txt'
    if pyspy:
        cmd = ['py-spy', 'record', '--format', 'raw', '--rate', str(RATE_HZ), '--subprocesses',
               '--nonblocking', '-o', str(raw), '--', *cmd]
    env = dict(os.environ, **env_over)
    if code is not None:
        env['PYTHONPATH'] = str(Path(code).resolve()) + os.pathsep + env.get('PYTHONPATH', '')
    load0 = os.getloadavg()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          cwd=None if code is None else str(code))
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    load1 = os.getloadavg()
    if proc.returncode != 0:
        raise RuntimeError(f'variant {name} failed (exit {proc.returncode}): {proc.stderr[-1500:]}')
    info = json.loads((out / 'run.json').read_text())
    rel = info.get('relations') or {}
    row = {
        'variant': name, 'env': ','.join(f'{k}={v}' for k, v in env_over.items()),
        'code': '' if code is None else _commit_of(Path(code)),
        'profiler': 'py-spy' if pyspy else 'none',
        'wall_s': round(wall, 2),
        'cpu_s': round((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), 2),
        'user_s': round(r1.ru_utime - r0.ru_utime, 2),
        # RUSAGE_CHILDREN's maxrss: the largest single descendant (not a sum)
        'max_child_rss_mib': round(r1.ru_maxrss / 1024.0, 1),
        'load_before': round(load0[0], 2), 'load_after': round(load1[0], 2),
        # the main process's CPU (the filter's critical path) = all minus the front-end child's
        'child_cpu_s': round(_child_cpu(info), 2),
        'parent_cpu_s': round((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
                              - _child_cpu(info), 2),
        'relations_m': round(float((rel.get('translational_m') or {}).get('mean', float('nan'))), 6),
        'relations_n': (rel.get('translational_m') or {}).get('n'),
        'trajectory_sha': _sha(out / 'trajectory.tum'),
        'landmarks_sha': _sha(out / 'landmarks.geojson'),
        'map_pgm_sha': _sha(out / 'map.pgm'),
        'cloud_sha': _sha(out / 'cloud.ply'),
        'execution': json.dumps(info.get('execution') or {}, sort_keys=True),
    }
    return {'row': row, 'timings': info.get('timings_s') or {},
            'stages': parse_raw(raw) if pyspy and raw.exists() else None}


def _child_cpu(run_json: dict) -> float:
    """CPU seconds of the front-end child (its total at its last message; 0 when serial)."""
    t = run_json.get('timings_s') or {}
    return float(max(t.get('render.child_total_cpu_s', 0.0), t.get('slam.frontend_child_total_cpu_s', 0.0)))


def _commit_of(code: Path) -> str:
    try:
        return subprocess.run(['git', '-C', str(code), 'rev-parse', '--short', 'HEAD'],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return str(code)


def _parse_variant(spec: str) -> tuple[str, dict[str, str], bool]:
    """``NAME[+pyspy]=ENV=VALUE[,ENV=VALUE]`` -> (name, environment, sample with py-spy)."""
    name, _, rest = spec.partition('=')
    pyspy = name.endswith('+pyspy')
    name = name.removesuffix('+pyspy')
    env = {}
    for kv in filter(None, rest.split(',')):
        k, _, v = kv.partition('=')
        env[k] = v
    return name, env, pyspy


def tables_markdown(out: Path) -> str:
    """Markdown tables of ``runs.csv``, ``timings.csv`` and ``stages.csv`` in ``out``."""
    def read(name):
        f = out / name
        return list(csv.DictReader(open(f, newline=''))) if f.exists() else []

    runs, timings, stages = read('runs.csv'), read('timings.csv'), read('stages.csv')
    lines: list[str] = []
    if runs:
        lines += ['| # | variant | profiler | wall [s] | CPU [s] | main process CPU [s] | front-end process CPU [s] '
                  '| load before / after | max process RSS [MiB] | relations [m] | trajectory / landmarks / map.pgm / cloud.ply sha256 |',
                  '|---:|---|---|---:|---:|---:|---:|---|---:|---:|---|']
        for i, r in enumerate(runs, 1):
            lines.append(f"| {i} | {r['variant']} | {r['profiler']} | {r['wall_s']} | {r['cpu_s']} | "
                         f"{r.get('parent_cpu_s', '')} | {r.get('child_cpu_s', '')} | "
                         f"{r['load_before']} / {r['load_after']} | {r['max_child_rss_mib']} | "
                         f"{float(r['relations_m']):.6f} | {r['trajectory_sha'][:8]} / {r['landmarks_sha'][:8]} / "
                         f"{r['map_pgm_sha'][:8]} / {r['cloud_sha'][:8]} |")
        lines.append('')
    if timings:
        names = list(dict.fromkeys(t['variant'] for t in timings))
        by: dict = defaultdict(dict)
        keys: list[str] = []
        for t in timings:
            by[t['variant']][t['key']] = float(t['seconds'])
            if t['key'] not in keys:
                keys.append(t['key'])
        lines += ['| run.json `timings_s` [s] | ' + ' | '.join(names) + ' |',
                  '|---|' + '---:|' * len(names)]
        for k in keys:
            lines.append(f'| {k} | ' + ' | '.join(
                f'{by[n][k]:.2f}' if k in by[n] else '' for n in names) + ' |')
        lines.append('')
    if stages:
        names = list(dict.fromkeys(t['variant'] for t in stages))
        by = defaultdict(dict)
        order: dict[str, float] = defaultdict(float)
        for t in stages:
            by[t['variant']][t['stage']] = (float(t['share']), float(t['sampled_s']))
            order[t['stage']] += float(t['share'])
        lines += ['| stage (py-spy, innermost) | ' + ' | '.join(f'{n}: share / sampled s' for n in names) + ' |',
                  '|---|' + '---:|' * len(names)]
        for st in sorted(order, key=lambda k: -order[k]):
            lines.append(f'| {st} | ' + ' | '.join(
                f'{100 * by[n][st][0]:.1f} % / {by[n][st][1]:.1f}' if st in by[n] else ''
                for n in names) + ' |')
        lines.append('')
    return '\n'.join(lines)


def write_csvs(out: Path, results: list[dict]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = [r['row'] for r in results]
    _write_csv(out / 'runs.csv', rows)
    trows = [{'variant': r['row']['variant'], 'key': k, 'seconds': round(float(v), 4)}
             for r in results for k, v in r['timings'].items() if isinstance(v, (int, float))]
    _write_csv(out / 'timings.csv', trows)
    srows = []
    for r in results:
        st = r['stages']
        if not st:
            continue
        total = sum(st.values())
        for stage, n in sorted(st.items(), key=lambda kv: -kv[1]):
            # samples are taken while a thread is on CPU or waiting for one (py-spy's idle
            # test), so on a loaded machine sampled seconds exceed CPU seconds: read the share
            srows.append({'variant': r['row']['variant'], 'stage': stage, 'samples': n,
                          'sampled_s': round(n / RATE_HZ, 2), 'share': round(n / total, 4)})
    if srows:
        _write_csv(out / 'stages.csv', srows)


def _write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    tmp = path.with_name(path.name + '.tmp')
    keys = list(rows[0])
    for r in rows[1:]:
        keys += [k for k in r if k not in keys]
    with open(tmp, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def summarise_run_folders(folders: list[Path], out_csv: Path,
                          time_logs: dict[str, Path] | None = None) -> list[dict]:
    """One row per finished ``map`` run folder (its run.json): relations error (refined and as
    filtered), loop-closure counts and CPU, the refinement's CPU, distance checks; with
    ``time_logs`` (folder name -> a ``/usr/bin/time -v`` log) the command's user + sys CPU,
    wall and max RSS too. Written to ``out_csv`` (for studies run with the CLI, e.g. the
    loop closer on / off)."""
    rows = []
    for f in folders:
        info = json.loads((Path(f) / 'run.json').read_text())
        t, c = info.get('timings_s') or {}, info.get('counts') or {}
        cfg = info.get('config') or {}
        rel = (info.get('relations') or {}).get('translational_m') or {}
        rel_u = (info.get('relations_unrefined') or {}).get('translational_m') or {}
        dc = info.get('distance_checks') or {}
        row = {'run': Path(f).name, 'seed': info.get('seed'),
               'loop_closure': (cfg.get('frontend') or {}).get('loop_closure'),
               'refine': (cfg.get('refine') or {}).get('posegraph'),
               'relations_m': rel.get('mean'), 'relations_n': rel.get('n'),
               'relations_unrefined_m': rel_u.get('mean'),
               'loop_checks': c.get('loop_checks'), 'loop_corrections': c.get('loop_corrections'),
               'loop_closure_cpu_s': t.get('slam.loop_closure_cpu_s'),
               'refine_cpu_s': t.get('refine_cpu_s'), 'landmarks': c.get('landmarks'),
               'checks_found': dc.get('found'), 'checks_rmse_mm': dc.get('rmse_mm'),
               'trajectory_sha': _sha(Path(f) / 'trajectory.tum')}
        log = (time_logs or {}).get(Path(f).name)
        if log is not None and Path(log).exists():
            text = Path(log).read_text()
            def grab(label: str) -> str:
                for line in text.splitlines():
                    if line.strip().startswith(label):
                        return line.split(': ', 1)[1].strip()
                return ''
            user, sys_ = grab('User time (seconds)'), grab('System time (seconds)')
            row['cpu_s'] = round(float(user) + float(sys_), 2) if user and sys_ else None
            row['wall'] = grab('Elapsed (wall clock) time')
            rss = grab('Maximum resident set size (kbytes)')
            row['max_rss_mib'] = round(int(rss) / 1024.0, 1) if rss else None
        rows.append(row)
    _write_csv(Path(out_csv), rows)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--data', type=Path, required=True)
    ap.add_argument('--out', type=Path, required=True)
    ap.add_argument('--work', type=Path, default=None, help='run folders (default: OUT/work, removed)')
    ap.add_argument('--variant', action='append', default=None,
                    help='NAME=ENV=VALUE[,ENV=VALUE] (repeatable); default: serial and parallel')
    ap.add_argument('--pyspy', action='store_true', help='sample each run with py-spy')
    ap.add_argument('--code', type=Path, default=None,
                    help='run the package of this checkout (a git worktree of one commit)')
    ap.add_argument('--set', action='append', default=[], dest='overrides')
    ap.add_argument('--keep', action='store_true', help='keep the run folders')
    args = ap.parse_args(argv)
    variants = [_parse_variant(v) for v in (args.variant or
                                            ['serial=STSOSLAM_PARALLEL=0', 'parallel=STSOSLAM_PARALLEL=1'])]
    if (args.pyspy or any(v[2] for v in variants)) and shutil.which('py-spy') is None:
        raise SystemExit('py-spy not found (pip install py-spy)')
    work = args.work or (args.out / 'work')
    work.mkdir(parents=True, exist_ok=True)
    results = []
    for i, (name, env, spy) in enumerate(variants):
        results.append(run_variant(name, env, args.data, work, args.overrides, args.pyspy or spy,
                                   args.code, run_id=f'{i + 1}_{name}'))
        write_csvs(args.out, results)          # after each run: a crash keeps what was measured
        (args.out / 'tables.md').write_text(tables_markdown(args.out) + '\n')
        print(json.dumps(results[-1]['row']), flush=True)
    if not args.keep and args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
