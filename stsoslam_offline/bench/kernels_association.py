"""Figures of the association / life-cycle kernels (``filter.kernels = 'numba'``, issue 6).

Three measurements, each a subcommand (prints, being a bench script; rows are appended to
``benchmarks/filters/kernels_association.csv``):

- ``stages INPUTS.npz CSV``: the recorded Intel filter inputs (``bench.replay record``) replayed
  with ``--kernels numpy`` and ``--kernels numba``, each in its own process, stage CPU and wall
  (``bench.replay --stages``); the numba replay once more with a fresh, empty
  ``NUMBA_CACHE_DIR`` (its extra CPU over the warm-cache replay is the compilation); whether the
  two replays' outputs (per-step poses and weights of every particle, final map) are identical.
- ``check INPUTS.npz CSV``: the association outputs step by step over the whole replay: at every
  step the numba association runs beside the numpy one on copies of the same inputs (assoc
  codes, the dense d² table, the drift bookkeeping) and so does the life cycle (missed counters,
  pruning); counts the steps and the mismatches.
- ``run LOG OUT CSV --kernels K --seed S [--relations R]``: one whole ``map`` run at the defaults
  with ``filter.kernels = K`` in a child process; its CPU (the child's rusage), wall, the
  relations error and the output hashes (trajectory.tum, landmarks.geojson, map.pgm).
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from stsoslam_offline.bench.stats import timed_child

COLUMNS = ['measurement', 'kernels', 'seed', 'stage', 'cpu_s', 'wall_s', 'calls', 'value', 'note']


def _append(csv_path: Path, rows: list[dict]) -> None:
    """Append rows to ``csv_path`` (header written when new); rewritten atomically."""
    csv_path = Path(csv_path)
    old = csv_path.read_text(encoding='utf-8') if csv_path.is_file() else ','.join(COLUMNS) + '\n'
    lines = [old.rstrip('\n')]
    for r in rows:
        lines.append(','.join(_fmt(r.get(c, '')) for c in COLUMNS))
    fd, tmp = tempfile.mkstemp(dir=csv_path.parent, prefix=csv_path.name, suffix='.tmp')
    with os.fdopen(fd, 'w', encoding='utf-8') as fh:
        fh.write('\n'.join(lines) + '\n')
    os.replace(tmp, csv_path)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f'{v:.4f}'
    s = str(v)
    return f'"{s}"' if ',' in s else s


def _child_replay(inputs: Path, out: Path, kernels: str, cache_dir: str | None = None) -> dict:
    env = dict(os.environ)
    if cache_dir is not None:
        env['NUMBA_CACHE_DIR'] = cache_dir
    _, cpu, wall = timed_child([sys.executable, '-m', 'stsoslam_offline.bench.replay', 'run', str(inputs),
                                str(out), '--stages', '--kernels', kernels], env)
    meta = json.loads(str(np.load(out)['meta']))
    meta['process_cpu_s'] = cpu
    meta['process_wall_s'] = wall
    return meta


def stages(inputs: Path, csv_path: Path) -> list[dict]:
    """Replay stage CPU numpy vs numba (warm cache) and the fresh-cache compile cost."""
    from stsoslam_offline.bench.replay import compare
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fresh = tmp / 'numba_cache'
        fresh.mkdir()
        m_cold = _child_replay(inputs, tmp / 'cold.npz', 'numba', str(fresh))   # compiles
        m = {'numpy': _child_replay(inputs, tmp / 'numpy.npz', 'numpy'),
             'numba': _child_replay(inputs, tmp / 'numba.npz', 'numba', str(fresh))}
        same = compare(tmp / 'numpy.npz', tmp / 'numba.npz')['identical']
    for k, meta in m.items():
        rows.append({'measurement': 'replay', 'kernels': k, 'stage': 'filter_step', 'cpu_s': meta['cpu_s'],
                     'wall_s': meta['wall_s'], 'calls': meta['steps'],
                     'value': 1e3 * meta['cpu_s'] / max(meta['obs_steps'], 1),
                     'note': 'value: CPU ms per update'})
        for s in sorted(meta['stage_cpu_s'], key=meta['stage_cpu_s'].get, reverse=True):
            rows.append({'measurement': 'replay', 'kernels': k, 'stage': s, 'cpu_s': meta['stage_cpu_s'][s],
                         'wall_s': meta['stage_wall_s'][s], 'calls': meta['stage_calls'][s]})
        rows.append({'measurement': 'replay', 'kernels': k, 'stage': 'process', 'cpu_s': meta['process_cpu_s'],
                     'wall_s': meta['process_wall_s'], 'note': 'whole replay process (imports, reading)'})
    rows.append({'measurement': 'compile', 'kernels': 'numba', 'stage': 'process',
                 'cpu_s': m_cold['process_cpu_s'], 'wall_s': m_cold['process_wall_s'],
                 'value': m_cold['process_cpu_s'] - m['numba']['process_cpu_s'],
                 'note': 'fresh NUMBA_CACHE_DIR; value: CPU over the warm-cache replay (compilation)'})
    rows.append({'measurement': 'replay_outputs_identical', 'kernels': 'numba vs numpy',
                 'value': int(same), 'note': 'per-step poses + log weights of every particle, final map'})
    _append(csv_path, rows)
    return rows


def check(inputs: Path, csv_path: Path) -> dict:
    """Numba vs numpy association and life cycle at every step of the replay (numpy drives)."""
    import stsoslam_offline.filters.framework as fw
    from stsoslam_offline.bench.replay import load_inputs
    from stsoslam_offline.filters import make_filter
    from stsoslam_offline.filters.landmarks import mutable_copy
    from stsoslam_offline.models.motion import make_motion_model
    import dataclasses

    d = load_inputs(Path(inputs))
    fcfg = dataclasses.replace(d['filter_cfg'], kernels='numpy')
    filt = make_filter(fcfg, make_motion_model(d['motion_cfg']))
    f_nb = make_filter(dataclasses.replace(fcfg, kernels='numba'), make_motion_model(d['motion_cfg']))
    real = fw.associate_unknown
    life = filt._life_cycle
    n = {'steps': 0, 'assoc_mismatch': 0, 'd2_mismatch': 0, 'drift_mismatch': 0, 'pairs': 0,
         'life_steps': 0, 'life_mismatch': 0, 'new': 0}

    def checked(xbar, U, lm, obs, *a, **kw):
        kw = dict(kw, return_d2=True)
        lm_nb = mutable_copy(lm)
        ref = real(xbar, U, lm, obs, *a, **kw)
        new = real(xbar, U, lm_nb, obs, *a, **dict(kw, kernels='numba'))
        n['steps'] += 1
        n['assoc_mismatch'] += int(not np.array_equal(new[0], ref[0]))
        n['d2_mismatch'] += int(not np.array_equal(new[1], ref[1]))
        n['drift_mismatch'] += int(not (np.array_equal(lm.last_seen, lm_nb.last_seen, equal_nan=True)
                                        and np.array_equal(lm.odometer, lm_nb.odometer, equal_nan=True)))
        n['pairs'] += int((ref[0] >= 0).sum())
        n['new'] += int((ref[0] == -1).sum())
        return ref

    def checked_life(lm, poses, has, slot):
        lm_nb = mutable_copy(lm)
        f_nb._line_trig = filt._line_trig
        f_nb._life_cycle(lm_nb, poses, has, slot)
        life(lm, poses, has, slot)
        n['life_steps'] += 1
        n['life_mismatch'] += int(not (np.array_equal(lm_nb.missed, lm.missed)
                                       and np.array_equal(lm_nb.active, lm.active)))

    fw.associate_unknown = checked
    filt._life_cycle = checked_life
    try:
        rng = np.random.default_rng(d['seed'])
        state = filt.initial_state(d['num_particles'], d['pose0'])
        for u, obs in d['steps']:
            state, _ = filt.step(state, u, obs, rng)
    finally:
        fw.associate_unknown = real
    _append(csv_path, [{'measurement': 'check_steps', 'kernels': 'numba vs numpy', 'stage': k,
                        'value': v, 'note': 'whole Intel replay, numpy drives; both on the same inputs'}
                       for k, v in n.items()])
    return n


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else ''


def run(log: Path, out: Path, csv_path: Path, kernels: str, seed: int, relations: Path | None,
        extra: list[str] | None = None) -> dict:
    """One whole ``map`` run at the defaults with ``filter.kernels = kernels``."""
    cmd = [sys.executable, '-m', 'stsoslam_offline.cli', 'map', str(log), '-o', str(out), '--force',
           '--seed', str(seed), '--set', f'filter.kernels={kernels}']
    if relations is not None:
        cmd += ['--relations', str(relations)]
    for e in extra or ():
        cmd += ['--set', e]
    proc, cpu, wall = timed_child(cmd)
    summary = json.loads((Path(out) / 'run.json').read_text(encoding='utf-8'))
    rel = summary.get('relations', {}).get('translational_m', {})
    hashes = {name: _sha(Path(out) / name) for name in ('trajectory.tum', 'landmarks.geojson', 'map.pgm')}
    row = {'measurement': 'map_run', 'kernels': kernels, 'seed': seed, 'stage': 'whole run',
           'cpu_s': cpu, 'wall_s': wall, 'calls': summary.get('counts', {}).get('landmarks', ''),
           'value': rel.get('mean', float('nan')),
           'note': f"relations mean m (std {rel.get('std', float('nan')):.3f}); calls: landmarks; "
                   + ' '.join(f'{k}={v}' for k, v in hashes.items())}
    _append(csv_path, [row])
    return {'row': row, 'stdout': proc.stdout}


def _read(csv_path: Path) -> list[dict]:
    with open(csv_path, newline='', encoding='utf-8') as fh:
        return list(csv.DictReader(fh))


def section(csv_path: Path) -> str:
    """The session-6 markdown part from ``kernels_association.csv`` (replay stages, compile,
    step-by-step check, whole runs)."""
    rows = _read(csv_path)
    rep = {(r['kernels'], r['stage']): r for r in rows if r['measurement'] == 'replay'}
    md = ['### Session 6 (engineer B): association, life-cycle and bookkeeping kernels '
          '(`filter.kernels = numba`)', '']
    if rep:
        stages = [k[1] for k in rep if k[0] == 'numpy' and k[1] not in ('filter_step', 'process')]
        stages.sort(key=lambda s: -float(rep[('numpy', s)]['cpu_s']))
        md += ['Intel filter inputs recorded once at the defaults (3,301 updates, 30 particles, STSOSLAM; '
               '`bench.replay record`) replayed through `filter.step` with `--kernels numpy` and '
               '`--kernels numba`, each in its own process, warm numba cache '
               '(`python -m stsoslam_offline.bench.kernels_association stages INPUTS.npz CSV`). Stage CPU is '
               'inclusive (wrapped functions); `associate` includes the filter\'s `innovation` hook, '
               'which stays numpy (engineer A\'s).', '',
               '| stage | calls | numpy CPU [s] | numba CPU [s] | speed-up |', '|---|---:|---:|---:|---:|']
        for s in ['filter_step'] + stages:
            a, b = rep[('numpy', s)], rep.get(('numba', s))
            if b is None:
                continue
            ca, cb = float(a['cpu_s']), float(b['cpu_s'])
            name = '**whole filter step**' if s == 'filter_step' else s
            md.append(f"| {name} | {a['calls']} | {ca:.2f} | {cb:.2f} | {ca / cb if cb else float('inf'):.2f}× |")
        md.append('')
    comp = [r for r in rows if r['measurement'] == 'compile']
    if comp:
        c = comp[-1]
        md += [f"Compilation (fresh `NUMBA_CACHE_DIR`): the first replay took {float(c['cpu_s']):.1f} s CPU, "
               f"{float(c['value']):.1f} s more than with the warm cache (all of this session's association "
               'kernels, one signature each).', '']
    same = [r for r in rows if r['measurement'] == 'replay_outputs_identical']
    if same:
        md += ['Replay outputs (per-update poses and log weights of every particle, final map), numba vs '
               'numpy: ' + ('**bitwise identical**.' if same[-1]['value'] in ('1', '1.0') else '**NOT identical**.'), '']
    chk = {r['stage']: r['value'] for r in rows if r['measurement'] == 'check_steps'}
    if chk:
        md += [f"Step-by-step check over the whole replay (`check`): {chk['steps']} association calls, "
               f"{chk['pairs']} (particle, observation) associations and {chk['new']} new-landmark codes; "
               f"mismatching steps: assoc {chk['assoc_mismatch']}, d² table {chk['d2_mismatch']}, drift "
               f"bookkeeping {chk['drift_mismatch']}, life cycle {chk['life_mismatch']} of {chk['life_steps']}.", '']
    runs = [r for r in rows if r['measurement'] == 'map_run']
    if runs:
        md += ['Whole `map` runs of `intel.orig.bag` at the defaults (`bench.kernels_association run`, '
               'child-process CPU; one at a time on the shared 2-core machine):', '',
               '| kernels | seed | CPU [s] | wall [s] | relations error [m] | landmarks | output hashes |',
               '|---|---:|---:|---:|---:|---:|---|']
        for r in runs:
            hashes = r['note'].split('; ')[-1].replace('calls: landmarks; ', '')
            md.append(f"| {r['kernels']} | {r['seed']} | {float(r['cpu_s']):.1f} | {float(r['wall_s']):.1f} | "
                      f"{float(r['value']):.3f} | {r['calls']} | {hashes} |")
        md.append('')
    return '\n'.join(md)


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.kernels_association')
    sub = ap.add_subparsers(dest='cmd', required=True)
    s = sub.add_parser('stages')
    s.add_argument('inputs')
    s.add_argument('csv')
    c = sub.add_parser('check')
    c.add_argument('inputs')
    c.add_argument('csv')
    r = sub.add_parser('run')
    r.add_argument('log')
    r.add_argument('out')
    r.add_argument('csv')
    r.add_argument('--kernels', choices=['numpy', 'numba'], required=True)
    r.add_argument('--seed', type=int, default=0)
    r.add_argument('--relations')
    r.add_argument('--set', action='append', default=[])
    m = sub.add_parser('section')
    m.add_argument('csv')
    a = ap.parse_args(argv)
    if a.cmd == 'section':
        print(section(Path(a.csv)))
    elif a.cmd == 'stages':
        for row in stages(Path(a.inputs), Path(a.csv)):
            print(row)
    elif a.cmd == 'check':
        print(json.dumps(check(Path(a.inputs), Path(a.csv))))
    else:
        res = run(Path(a.log), Path(a.out), Path(a.csv), a.kernels, a.seed,
                  None if a.relations is None else Path(a.relations), a.set)
        print(res['stdout'])
        print(res['row'])
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
