"""numpy vs numba sigma-point kernels (``filter.kernels``, ``filters/dd_kernels.py``): figures.

Three measurements, each appending rows to one long-format CSV (``kernels_dd.csv``) so that the
heavy ones can be run one at a time (under the machine's shared lock) and in chunks:

- ``replay``: the recorded Intel filter inputs (``bench.replay record``) replayed through
  ``filter.step`` with per-stage timing, once per code path, each in a fresh process with a warm
  numba cache; the numba outputs are compared with the numpy ones (max |Δ|);
- ``compile``: the first-call cost of every kernel with a fresh ``NUMBA_CACHE_DIR`` (a fresh
  clone's one-off compilation), then the same calls with that cache warm (loading only);
- ``map``: whole ``map`` runs (the CLI in a child process) at the defaults with
  ``--set filter.kernels=…``: the process's CPU time (``getrusage`` of the child) and wall time,
  the run's own timings (``run.json``), the relations error or the floor-plan check.

``table`` prints the Markdown tables of a CSV (for ``benchmarks/filters/SECTION.md``).

Command line (prints, being a bench script)::

    python -m stsoslam_offline.bench.kernels_dd replay INPUTS.npz benchmarks/filters/kernels_dd.csv [--repeats 1]
    python -m stsoslam_offline.bench.kernels_dd compile benchmarks/filters/kernels_dd.csv
    python -m stsoslam_offline.bench.kernels_dd map LOG OUT_DIR CSV --kernels numba --seed 0 \\
        [--relations FILE] [--floorplan FILE]
    python -m stsoslam_offline.bench.kernels_dd table benchmarks/filters/kernels_dd.csv
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from stsoslam_offline.bench.stats import timed_child

COLUMNS = ['measure', 'code', 'seed', 'repeat', 'item', 'calls', 'cpu_s', 'wall_s', 'value', 'note']

# (kernel, how to call it once on small inputs) for the compile measurement
_COMPILE_SCRIPT = r'''
import json, sys, time
import numpy as np
t0 = time.process_time()
from stsoslam_offline.filters import dd_kernels as k
out = {'import': time.process_time() - t0}
P = 4
x = np.zeros((P, 3)); S = np.tile(np.eye(3) * 0.1, (P, 1, 1)); mu = np.ones((P, 2))
Sig = np.tile(np.eye(2), (P, 1, 1)); z = np.ones((P, 2)); Rs = Sig.copy()
mu2 = np.ascontiguousarray(mu[:, None, :].repeat(2, 1)); Sig2 = np.ascontiguousarray(Sig[:, None].repeat(2, 1))
slot = np.zeros((P, 2), np.int64); conf = np.ones((P, 2), bool); codes = np.zeros(2, np.int64)
calls = {
    'innovation_rows': lambda: k.innovation_rows(0, 2, 1.7, x, S, mu, Sig),
    'proposal_rows': lambda: k.proposal_rows(0, 2, 1.7, x, S, mu, Sig, z, Rs),
    'sequential_fold': lambda: k.sequential_fold(codes, 2, 1.7, x, S, mu2, Sig2, slot, conf,
                                                 z[:2].copy(), Rs[:2].copy(), np.zeros(P)),
    'landmark_update_rows': lambda: k.landmark_update_rows(0, 2, 1.7, x, mu, Sig, z, Rs),
    'landmark_init_rows': lambda: k.landmark_init_rows(0, 2, 1.7, x, z, Rs),
    'fading_sums': lambda: k.fading_sums(codes, codes[:1].copy(), 2, 1.7, 1.0, x, S, mu2, Sig2, slot,
                                         conf, z[:2].copy(), Rs[:2].copy()),
    'predict_odometry': lambda: k.predict_odometry(2, 1.7, x, S, np.ones((2, 3)), np.tile(np.eye(3), (2, 1, 1))),
}
for name, fn in calls.items():
    t = time.process_time()
    fn()
    out[name] = time.process_time() - t
json.dump(out, sys.stdout)
'''


def _append(csv_path: Path, rows: list[dict]) -> None:
    csv_path = Path(csv_path)
    new = not csv_path.exists() or csv_path.stat().st_size == 0
    with open(csv_path, 'a', newline='', encoding='utf-8') as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        if new:
            w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, '') for c in COLUMNS})


def _env(cache_dir: str | None = None) -> dict:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env['PYTHONPATH'] = root + os.pathsep + env.get('PYTHONPATH', '')
    if cache_dir is not None:
        env['NUMBA_CACHE_DIR'] = cache_dir
    return env


def _child(cmd: list[str], env: dict) -> tuple[subprocess.CompletedProcess, float, float]:
    """Run ``cmd`` from the temp folder; (result, CPU s of the child and its children, wall s)."""
    return timed_child(cmd, env, cwd=tempfile.gettempdir())


def replay_rows(inputs: Path, repeats: int = 1, workdir: Path | None = None) -> list[dict]:
    """Replay ``inputs`` with numpy and numba kernels (alternating, ``repeats`` times each, every
    replay in a fresh process; the numba cache is warmed first). Rows per stage and per code,
    and the numba-vs-numpy output differences (``measure = replay_diff``)."""
    from stsoslam_offline.bench.replay import compare
    workdir = Path(tempfile.mkdtemp(prefix='kernels_dd_')) if workdir is None else Path(workdir)
    env = _env()
    # warm the numba cache (compilation is measured separately)
    _child([sys.executable, '-m', 'stsoslam_offline.bench.replay', 'run', str(inputs),
            str(workdir / 'warm.npz'), '--kernels', 'numba'], env)
    rows: list[dict] = []
    outs: dict[str, Path] = {}
    for rep in range(repeats):
        for code in ('numpy', 'numba'):
            out = workdir / f'{code}_{rep}.npz'
            _, cpu, wall = _child([sys.executable, '-m', 'stsoslam_offline.bench.replay', 'run',
                                   str(inputs), str(out), '--stages', '--kernels', code], env)
            outs[code] = out
            meta = json.loads(str(np.load(out)['meta']))
            rows.append({'measure': 'replay', 'code': code, 'repeat': rep, 'item': 'filter_step',
                         'calls': meta['steps'], 'cpu_s': round(meta['cpu_s'], 3),
                         'wall_s': round(meta['wall_s'], 3), 'note': f'process cpu {cpu:.2f} s'})
            for st, c in sorted(meta['stage_cpu_s'].items(), key=lambda kv: -kv[1]):
                rows.append({'measure': 'replay', 'code': code, 'repeat': rep, 'item': st,
                             'calls': meta['stage_calls'][st], 'cpu_s': round(c, 3),
                             'wall_s': round(meta['stage_wall_s'][st], 3)})
    cmp = compare(outs['numpy'], outs['numba'])
    for k, v in cmp.items():
        if k == 'identical':
            continue
        rows.append({'measure': 'replay_diff', 'code': 'numba-numpy', 'item': k,
                     'value': f"{v['max_abs_diff']:.3g}", 'note': 'equal' if v['equal'] else 'max |diff|'})
    return rows


def compile_rows() -> list[dict]:
    """First-call CPU of each kernel with a fresh numba cache, then with that cache warm."""
    rows = []
    cache = tempfile.mkdtemp(prefix='numba_cache_')
    for label in ('fresh', 'warm'):
        res, cpu, wall = _child([sys.executable, '-c', _COMPILE_SCRIPT], _env(cache))
        d = json.loads(res.stdout)
        for name, c in d.items():
            rows.append({'measure': f'compile_{label}', 'code': 'numba', 'item': name, 'calls': 1,
                         'cpu_s': round(c, 3)})
        rows.append({'measure': f'compile_{label}', 'code': 'numba', 'item': 'process', 'calls': 1,
                     'cpu_s': round(cpu, 3), 'wall_s': round(wall, 3),
                     'note': 'python + imports + all kernels'})
    return rows


def _perturbed_cli(argv: list[str]) -> int:
    """The CLI with the filter's best path scaled by (1 + ``scale``·ξ), ξ ~ N(0, 1) per entry
    (``rng`` seeded by ``perturb_seed``), before the pose-graph refinement: a control for how much
    the refinement's discrete decisions respond to last-bit changes of its input.
    ``argv`` = [scale, perturb_seed, CLI arguments …]."""
    import stsoslam_offline.posegraph.refine as refine_mod
    from stsoslam_offline.cli import main as cli_main
    scale, pseed = float(argv[0]), int(argv[1])
    whole = refine_mod.refine_keyframes

    def perturbed(kfs, path_nodes, *a, **k):
        rng = np.random.default_rng(pseed)
        return whole(kfs, path_nodes * (1.0 + scale * rng.standard_normal(path_nodes.shape)), *a, **k)

    refine_mod.refine_keyframes = perturbed
    return cli_main(argv[2:])


def map_rows(log: Path, out_dir: Path, kernels: str, seed: int, relations: Path | None = None,
             floorplan: Path | None = None, extra: list[str] | None = None,
             perturb: tuple[float, int] | None = None) -> list[dict]:
    """One whole ``map`` run at the defaults with ``filter.kernels = kernels`` (the CLI in a
    child process); rows: the process CPU / wall, run.json's timings, the accuracy.
    ``perturb`` = (scale, seed): the control of ``_perturbed_cli`` (code ``<kernels>+perturb<seed>``)."""
    env = _env()
    head = [sys.executable, '-m', 'stsoslam_offline.cli']
    if perturb is not None:
        head = [sys.executable, '-m', 'stsoslam_offline.bench.kernels_dd', '_perturbed_cli',
                repr(float(perturb[0])), str(int(perturb[1]))]
    cmd = head + ['-q', 'map', str(Path(log).resolve()), '-o',
                  str(Path(out_dir).resolve()), '--force', '--seed', str(seed), '--set', f'filter.kernels={kernels}']
    if relations is not None:
        cmd += ['--relations', str(Path(relations).resolve())]
    cmd += list(extra or [])
    _, cpu, wall = _child(cmd, env)
    run = json.loads((Path(out_dir) / 'run.json').read_text())
    name = Path(log).name
    if perturb is not None:
        kernels = f'{kernels}+perturb{perturb[1]}({perturb[0]:g})'
    rows = [{'measure': 'map', 'code': kernels, 'seed': seed, 'item': 'process', 'cpu_s': round(cpu, 2),
             'wall_s': round(wall, 2), 'note': name}]
    for k, v in run.get('timings_s', {}).items():
        rows.append({'measure': 'map', 'code': kernels, 'seed': seed, 'item': k,
                     'cpu_s': round(v, 3) if k.endswith('cpu_s') else '',
                     'wall_s': '' if k.endswith('cpu_s') else round(v, 3), 'note': name})
    rel = run.get('relations')
    if isinstance(rel, dict):
        t = rel.get('translational_m') or {}
        for key in ('mean', 'std'):
            val = t.get(key) if isinstance(t, dict) else None
            if val is not None:
                rows.append({'measure': 'map', 'code': kernels, 'seed': seed,
                             'item': f'relations_{key}_m', 'value': f'{val:.4f}', 'note': name})
    if floorplan is not None:
        res, _, _ = _child([sys.executable, '-m', 'stsoslam_offline.cli', 'check', str(Path(out_dir).resolve()),
                            '--floorplan', str(Path(floorplan).resolve()), '--json'], env)
        chk = json.loads(res.stdout)
        for key in ('total', 'found', 'passed', 'rmse_mm', 'mae_mm', 'max_abs_error_mm'):
            if key in chk and not isinstance(chk[key], (dict, list)):
                rows.append({'measure': 'map', 'code': kernels, 'seed': seed, 'item': f'check_{key}',
                             'value': chk[key], 'note': name})
    for f in ('trajectory.tum', 'landmarks.geojson', 'map.pgm', 'trajectory_filtered.tum'):
        p = Path(out_dir) / f
        if p.exists():
            import hashlib
            rows.append({'measure': 'map', 'code': kernels, 'seed': seed, 'item': f'sha256_{f}',
                         'value': hashlib.sha256(p.read_bytes()).hexdigest()[:16], 'note': name})
    return rows


def table(csv_path: Path) -> str:
    """Markdown tables of a ``kernels_dd.csv``: replay stages numpy vs numba (mean over repeats),
    output differences, compilation, whole runs."""
    with open(csv_path, encoding='utf-8') as fh:
        rows = list(csv.DictReader(fh))
    out = []
    rep = [r for r in rows if r['measure'] == 'replay']
    if rep:
        stages: dict[str, dict[str, list]] = {}
        calls: dict[tuple, str] = {}
        for r in rep:
            stages.setdefault(r['item'], {}).setdefault(r['code'], []).append(float(r['cpu_s']))
            calls[(r['item'], r['code'])] = r['calls']
        out.append('| stage | calls numpy | calls numba | numpy CPU [s] | numba CPU [s] | speed-up |')
        out.append('|---|---:|---:|---:|---:|---:|')
        order = sorted(stages, key=lambda s: (s != 'filter_step', -np.mean(stages[s].get('numpy', [0]))))
        for s in order:
            a = np.mean(stages[s]['numpy']) if 'numpy' in stages[s] else float('nan')
            b = np.mean(stages[s]['numba']) if 'numba' in stages[s] else float('nan')
            sp = f'{a / b:.1f}×' if np.isfinite(a) and np.isfinite(b) and b > 0 else '—'
            name = f'**{s}**' if s == 'filter_step' else s
            out.append(f"| {name} | {calls.get((s, 'numpy'), '—')} | {calls.get((s, 'numba'), '—')} | "
                       f"{a:.2f} | {b:.2f} | {sp} |")
        out.append('')
    diff = [r for r in rows if r['measure'] == 'replay_diff']
    if diff:
        out.append('| replay output | numba vs numpy |')
        out.append('|---|---|')
        for r in diff:
            out.append(f"| {r['item']} | {r['note']} {r['value'] if r['note'] != 'equal' else ''} |")
        out.append('')
    comp = [r for r in rows if r['measure'].startswith('compile_')]
    if comp:
        out.append('| kernel | first call, fresh cache CPU [s] | first call, warm cache CPU [s] |')
        out.append('|---|---:|---:|')
        fresh = {r['item']: r['cpu_s'] for r in comp if r['measure'] == 'compile_fresh'}
        warm = {r['item']: r['cpu_s'] for r in comp if r['measure'] == 'compile_warm'}
        for k in fresh:
            out.append(f'| {k} | {fresh[k]} | {warm.get(k, "—")} |')
        out.append('')
    mp = [r for r in rows if r['measure'] == 'map']
    if mp:
        keys = ['process', 'slam.filter_s', 'slam.loop_closure_cpu_s', 'slam.scan_matching_cpu_s',
                'refine_cpu_s', 'relations_mean_m', 'relations_std_m', 'check_passed', 'check_rmse_mm']
        runs = sorted({(r['note'], r['seed'], r['code']) for r in mp})
        out.append('| log | seed | kernels | ' + ' | '.join(keys) + ' |')
        out.append('|---|---:|---|' + '---:|' * len(keys))
        for log, seed, code in runs:
            vals = []
            for k in keys:
                hit = [r for r in mp if (r['note'], r['seed'], r['code'], r['item']) == (log, seed, code, k)]
                if not hit:
                    vals.append('—')
                    continue
                r = hit[-1]
                if k == 'process':
                    vals.append(f"{r['cpu_s']} CPU / {r['wall_s']} wall")
                else:
                    vals.append(r['value'] or r['cpu_s'] or r['wall_s'])
            out.append(f'| {log} | {seed} | {code} | ' + ' | '.join(vals) + ' |')
        out.append('')
    return '\n'.join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.kernels_dd')
    sub = ap.add_subparsers(dest='cmd', required=True)
    a = sub.add_parser('replay')
    a.add_argument('inputs', type=Path)
    a.add_argument('csv', type=Path)
    a.add_argument('--repeats', type=int, default=1)
    c = sub.add_parser('compile')
    c.add_argument('csv', type=Path)
    m = sub.add_parser('map')
    m.add_argument('log', type=Path)
    m.add_argument('out', type=Path)
    m.add_argument('csv', type=Path)
    m.add_argument('--kernels', choices=['numpy', 'numba'], required=True)
    m.add_argument('--seed', type=int, default=0)
    m.add_argument('--relations', type=Path)
    m.add_argument('--floorplan', type=Path)
    m.add_argument('--perturb', type=float, help="control: scale the filter's path by 1 + PERTURB·ξ "
                   'before the refinement')
    m.add_argument('--perturb-seed', type=int, default=1)
    t = sub.add_parser('table')
    t.add_argument('csv', type=Path)
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == '_perturbed_cli':
        return _perturbed_cli(argv[1:])
    args = ap.parse_args(argv)
    if args.cmd == 'replay':
        rows = replay_rows(args.inputs, args.repeats)
    elif args.cmd == 'compile':
        rows = compile_rows()
    elif args.cmd == 'map':
        rows = map_rows(args.log, args.out, args.kernels, args.seed, args.relations, args.floorplan,
                        perturb=None if args.perturb is None else (args.perturb, args.perturb_seed))
    else:
        print(table(args.csv))
        return 0
    _append(args.csv, rows)
    for r in rows:
        print({k: v for k, v in r.items() if v not in ('', None)})
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
