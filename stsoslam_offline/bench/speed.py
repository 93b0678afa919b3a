"""Wall time of one full two-lap ACFR webmap run per estimator, and its growth with particles.

Runs are sequential in this process (no pool), so timings are not inflated by our own workers;
the machine may still be shared, so CPU time is recorded beside wall time (speed_detail.csv).
Reference figures measured by others on this kind of machine (for the ratio in SECTION.md):
Bailey's ACFR MATLAB FastSLAM 2.0 under GNU Octave takes about 70 s CPU at 20 particles and about
330 s at 100; PythonRobotics' FastSLAM 2.0 about 90-100 µs per particle per landmark sighting.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from stsoslam_offline.bench.paper import (LABELS, FilterFactory, _atomic_write, load_estimators, run_estimator,
                                          save_figure, write_csv)
from stsoslam_offline.simulation.acfr import default_world, paper_config, simulate

SPEED_COLUMNS = ['algorithm', 'particles', 'steps', 'wall_s']
DETAIL_COLUMNS = ['algorithm', 'particles', 'steps', 'observation_updates', 'sightings', 'wall_s', 'cpu_s',
                  'us_per_particle_sighting', 'rmse_m']
DEFAULT_PARTICLES = (10, 20, 40, 80, 100)
OCTAVE_FASTSLAM2_CPU_S = {20: 70.0, 100: 330.0}
PYTHONROBOTICS_US_PER_PARTICLE_SIGHTING = (90.0, 100.0)
TARGET_STSOSLAM_20_S = 15.0


def default_algorithms() -> list[str]:
    from stsoslam_offline.filters import FILTERS
    order = ['fastslam1', 'fastslam2', 'cdfastslam', 'stsoslam']
    return [a for a in order if a in FILTERS] + sorted(a for a in FILTERS if a not in order)


def run_speed_bench(out_dir: Path, algorithms: Sequence[str] | None = None,
                    particles: Sequence[int] | None = None, data_dir: Path | None = None, *,
                    max_steps: int | None = None, seed: int = 0, factory: FilterFactory | None = None,
                    progress: Callable[[str], None] | None = None,
                    baseline: tuple[str, Path] | None = None,
                    folds: Sequence[str] = ('sequential',),
                    kernels: Sequence[str] = ('numpy',)) -> list[dict]:
    """Time each estimator on the paper's full run (two laps of the webmap, σr 0.4 m, σb 5°).

    Args:
        out_dir: writes ``speed.csv`` (algorithm, particles, steps, wall_s), ``speed_detail.csv``,
            ``speed.png`` and ``SECTION.md``.
        algorithms: default every key of ``filters.FILTERS``.
        particles: default (10, 20, 40, 80, 100).
        data_dir: ``shared/data``; without the webmap a generated world is used (said in SECTION.md).
        max_steps: truncate the run (tests); default the whole route.
        seed: the simulated run's seed (run index).
        factory: filter constructor (tests); default ``filters.make_filter``.
        baseline: (label, path of an earlier run's ``speed_detail.csv``) for a before/after table
            in SECTION.md; ``out_dir/pythonrobotics.csv`` (``bench.pythonrobotics``), when present,
            adds the side-by-side PythonRobotics figures.
        folds: ``filter.proposal_fold`` values to time (the paper's 'sequential' by default). The
            first fold's rows are the main tables (``speed.csv``, ``speed_detail.csv``); each
            further fold writes ``speed_detail_<fold>.csv`` and a fold-against-fold table in
            SECTION.md (the same simulated run, the same filter seed).
        kernels: ``filter.kernels`` values ('numpy' the reference, 'numba' the compiled kernels);
            with more than one, each (fold, kernels) pair is a variant named ``<kernels>`` (one
            fold) or ``<fold>+<kernels>``, timed back to back like the folds. Before anything is
            timed, every numba kernel is compiled or loaded from numba's cache by a short untimed
            run per (algorithm, fold); its wall time is stated in SECTION.md.
    Returns:
        The ``speed_detail.csv`` rows (first fold) as dicts.
    """
    code = load_estimators(factory)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    algs = list(algorithms) if algorithms is not None else default_algorithms()
    Ps = sorted(particles) if particles is not None else list(DEFAULT_PARTICLES)
    world = default_world(data_dir)
    sim = simulate(world, paper_config(max_steps=max_steps), seed)
    sightings = int(sim.obs_z.shape[0])
    variants = {_variant_name(f, k, folds, kernels): (f, k) for f in folds for k in kernels}
    by_fold: dict[str, list[dict]] = {v: [] for v in variants}
    warm_s = None
    if 'numba' in kernels:
        short = simulate(world, paper_config(max_steps=min(max_steps or 400, 400)), seed)
        w0 = time.perf_counter()
        for alg in algs:
            for fold in folds:
                run_estimator(short, alg, min(Ps), seed, factory=factory, proposal_fold=fold, kernels='numba')
        warm_s = time.perf_counter() - w0
    for alg in algs:
        for P in Ps:
            for fold, (fold_, kern) in variants.items():   # the variants of one setting back to back
                r = run_estimator(sim, alg, P, seed, factory=factory, proposal_fold=fold_, kernels=kern)
                by_fold[fold].append({'algorithm': alg, 'particles': P, 'steps': sim.num_steps,
                                      'observation_updates': sim.num_observation_updates,
                                      'sightings': sightings, 'wall_s': r.wall_s, 'cpu_s': r.cpu_s,
                                      'us_per_particle_sighting': 1e6 * r.cpu_s / (P * max(sightings, 1)),
                                      'rmse_m': r.rmse_m})
                if progress is not None:
                    progress(f'{alg} P={P} {fold}: {r.wall_s:.2f} s wall, {r.cpu_s:.2f} s CPU, '
                             f'RMSE {r.rmse_m:.3f} m' + (f' FAILED {r.failed}' if r.failed else ''))
    names = list(variants)
    rows = by_fold[names[0]]
    write_csv(out_dir / 'speed.csv', SPEED_COLUMNS, rows)
    for fold in names[1:]:
        write_csv(out_dir / f'speed_detail_{fold}.csv', DETAIL_COLUMNS,
                  [{**r, 'rmse_m': repr(float(r['rmse_m']))} for r in by_fold[fold]])
    # the RMSE at full precision, so that a later before/after table can tell last-bit changes apart
    write_csv(out_dir / 'speed_detail.csv', DETAIL_COLUMNS, [{**r, 'rmse_m': repr(float(r['rmse_m']))} for r in rows])
    _speed_plot(out_dir, rows, algs)
    _atomic_write(out_dir / 'SECTION.md', speed_section(rows, sim.counts(), world.source, world.generated,
                                                         max_steps, code, fold=folds[0], kernels=kernels[0])
                  + fold_section(by_fold, sim.counts())
                  + ('' if warm_s is None else
                     f'\nnumba kernels compiled or loaded from the cache before timing: {warm_s:.2f} s wall '
                     '(untimed; a fresh clone pays the compilation once).\n')
                  + extra_sections(out_dir, rows, sim.counts(), baseline))
    return rows


def _variant_name(fold: str, kern: str, folds: Sequence[str], kernels: Sequence[str]) -> str:
    """A (fold, kernels) variant's name: the fold alone with one kernels value (as before), the
    kernels alone with one fold, else ``<fold>+<kernels>``."""
    if len(kernels) == 1:
        return fold
    return kern if len(folds) == 1 else f'{fold}+{kern}'


def fold_section(by_fold: dict[str, list[dict]], counts: dict) -> str:
    """The folds side by side (``run_speed_bench(folds=…)``): CPU, speed-up against the first
    fold, µs per particle-sighting and RMSE per (algorithm, particles), and each fold's
    fixed / per-particle split. Empty with a single fold."""
    folds = list(by_fold)
    if len(folds) < 2:
        return ''
    L = LABELS
    f0 = folds[0]
    ref = {(r['algorithm'], r['particles']): r for r in by_fold[f0]}
    md = ['', f'#### Variants: {" vs ".join(folds)} (`filter.proposal_fold` / `filter.kernels`; the same run and '
          'filter seed, back to back per setting)', '',
          '| algorithm | particles | ' + ' | '.join(f'{f} CPU [s]' for f in folds) + ' | '
          + ' | '.join(f'speed-up {f}' for f in folds[1:]) + ' | '
          + ' | '.join(f'{f} µs / particle / sighting' for f in folds) + ' | '
          + ' | '.join(f'{f} RMSE [m]' for f in folds) + ' |',
          '|---|---:|' + '---:|' * (len(folds) * 3 + len(folds) - 1)]
    other = {f: {(r['algorithm'], r['particles']): r for r in by_fold[f]} for f in folds}
    for key, r0 in ref.items():
        rs = [other[f].get(key) for f in folds]
        if any(r is None for r in rs):
            continue
        md.append(f'| {L.get(key[0], key[0])} | {key[1]} | '
                  + ' | '.join(f"{r['cpu_s']:.2f}" for r in rs) + ' | '
                  + ' | '.join(f"{r0['cpu_s'] / r['cpu_s']:.2f}×" for r in rs[1:]) + ' | '
                  + ' | '.join(f"{r['us_per_particle_sighting']:.1f}" for r in rs) + ' | '
                  + ' | '.join(f"{r['rmse_m']:.3f}" for r in rs) + ' |')
    steps, sightings = max(counts['steps'], 1), max(counts['observations'], 1)
    md += ['', '| algorithm | variant | a [s] | a per control step [µs] | b per particle per sighting [µs] |',
           '|---|---|---:|---:|---:|']
    for alg in dict.fromkeys(r['algorithm'] for r in by_fold[f0]):
        for f in folds:
            g = growth(by_fold[f], alg)
            if math.isfinite(g['a_s']):
                md.append(f"| {L.get(alg, alg)} | {f} | {g['a_s']:.2f} | {1e6 * g['a_s'] / steps:.0f} | "
                          f"{1e6 * g['b_s_per_particle'] / sightings:.2f} |")
    return '\n'.join(md) + '\n'



def read_detail_csv(path: Path) -> list[dict]:
    """Rows of a ``speed_detail.csv`` (numbers parsed)."""
    import csv
    out = []
    with open(path, newline='') as fh:
        for r in csv.DictReader(fh):
            d = dict(r)
            for k in ('particles', 'steps', 'observation_updates', 'sightings'):
                d[k] = int(float(d[k]))
            for k in ('wall_s', 'cpu_s', 'us_per_particle_sighting', 'rmse_m'):
                d[k] = float(d[k])
            out.append(d)
    return out


def extra_sections(out_dir: Path, rows: list[dict], counts: dict,
                   baseline: tuple[str, Path] | None = None) -> str:
    """The fixed / per-particle split, the before/after table (``baseline`` = (label, a
    ``speed_detail.csv`` of the earlier code)) and the PythonRobotics side-by-side figures
    (``out_dir/pythonrobotics.csv`` from ``bench.pythonrobotics``, when present)."""
    L = LABELS
    md = ['', '#### Fixed and per-particle cost (linear fit CPU = a + b·P over the particle counts)', '',
          '| algorithm | a [s] | a per control step [µs] | b per particle [ms] | b per particle per sighting [µs] |',
          '|---|---:|---:|---:|---:|']
    steps, sightings = max(counts['steps'], 1), max(counts['observations'], 1)
    for alg in dict.fromkeys(r['algorithm'] for r in rows):
        g = growth(rows, alg)
        if math.isfinite(g['a_s']):
            md.append(f"| {L.get(alg, alg)} | {g['a_s']:.2f} | {1e6 * g['a_s'] / steps:.0f} | "
                      f"{1e3 * g['b_s_per_particle']:.1f} | {1e6 * g['b_s_per_particle'] / sightings:.2f} |")
    if baseline is not None:
        label, path = baseline
        old = {(r['algorithm'], r['particles']): r for r in read_detail_csv(Path(path))}
        md += ['', f'#### Before / after (before: {label})', '',
               '| algorithm | particles | before CPU [s] | after CPU [s] | speed-up (CPU) | before wall [s] | '
               'after wall [s] | RMSE before / after [m] |', '|---|---:|---:|---:|---:|---:|---:|---|']
        for r in rows:
            o = old.get((r['algorithm'], r['particles']))
            if o is None:
                continue
            rel = abs(o['rmse_m'] - r['rmse_m']) / max(abs(o['rmse_m']), 1e-300)
            same = ('identical' if o['rmse_m'] == r['rmse_m'] else
                    f"{r['rmse_m']:.6f} (rel. Δ {rel:.0e})" if rel <= 1e-9 else
                    f"{o['rmse_m']:.3f} / {r['rmse_m']:.3f}")
            md.append(f"| {L.get(r['algorithm'], r['algorithm'])} | {r['particles']} | {o['cpu_s']:.2f} | "
                      f"{r['cpu_s']:.2f} | {o['cpu_s'] / r['cpu_s']:.2f}× | {o['wall_s']:.2f} | {r['wall_s']:.2f} | "
                      f"{same} |")
    pr = Path(out_dir) / 'pythonrobotics.csv'
    if pr.is_file():
        import csv
        with open(pr, newline='') as fh:
            prs = list(csv.DictReader(fh))
        md += ['', "#### Side by side with PythonRobotics' FastSLAM 2.0 on its own toy scenario "
               '(`stsoslam_offline/bench/pythonrobotics.py`, `pythonrobotics.csv`)', '',
               '| implementation | particles | steps | sightings | CPU [s] | wall [s] | µs / particle / sighting | '
               'µs / particle / step | position RMSE [m] |', '|---|---:|---:|---:|---:|---:|---:|---:|---:|']
        for r in prs:
            md.append(f"| {r['implementation']} | {r['particles']} | {r['steps']} | {r['sightings']} | "
                      f"{float(r['cpu_s']):.2f} | {float(r['wall_s']):.2f} | "
                      f"{float(r['us_per_particle_sighting']):.1f} | {float(r['us_per_particle_step']):.1f} | "
                      f"{float(r['pos_rmse_m']):.3f} |")
        md.append('')
        pr_cpu = {int(r['particles']): float(r['cpu_s']) for r in prs
                  if r['implementation'].startswith('PythonRobotics')}
        lo, hi = PYTHONROBOTICS_US_PER_PARTICLE_SIGHTING
        for r in prs:
            P = int(r['particles'])
            if r['implementation'].startswith('stsoslam-offline') and pr_cpu.get(P):
                name = r['implementation'].split(' ', 1)[1]
                md.append(f"- {P} particles: ours ({name}) {pr_cpu[P] / float(r['cpu_s']):.1f}× less CPU than "
                          "PythonRobotics on the same recorded controls and sightings.")
        for r in prs:
            if r['implementation'].startswith('stsoslam-offline'):
                us = float(r['us_per_particle_sighting'])
                name = r['implementation'].split(' ', 1)[1]
                md.append(f"- {r['particles']} particles, {name}: ours {us:.1f} µs per particle per sighting (all step "
                          f"costs included) against the {lo:.0f}–{hi:.0f} µs the issue quotes for PythonRobotics "
                          f"on this scenario → {lo / us:.1f}–{hi / us:.1f}× "
                          f"({'meets' if lo / us >= 10 else 'does not meet'} the > 10× target).")
    return '\n'.join(md) + '\n'


def growth(rows: list[dict], alg: str) -> dict:
    """Linear fit wall = a + b P of one algorithm, and the cost ratio between its largest and smallest
    particle counts against the particle ratio (<= 1: at most linear)."""
    rs = sorted((r for r in rows if r['algorithm'] == alg), key=lambda r: r['particles'])
    P = np.array([r['particles'] for r in rs], float)
    w = np.array([r['cpu_s'] for r in rs], float)
    if len(rs) < 2:
        return {'a_s': float('nan'), 'b_s_per_particle': float('nan'), 'superlinearity': float('nan')}
    b, a = np.polyfit(P, w, 1)
    return {'a_s': float(a), 'b_s_per_particle': float(b),
            'superlinearity': float((w[-1] / w[0]) / (P[-1] / P[0]))}


def _speed_plot(out_dir: Path, rows: list[dict], algs: Sequence[str]) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for alg in algs:
        rs = sorted((r for r in rows if r['algorithm'] == alg), key=lambda r: r['particles'])
        ax.plot([r['particles'] for r in rs], [r['wall_s'] for r in rs], marker='o', label=LABELS.get(alg, alg))
    ax.set_xlabel('particles')
    ax.set_ylabel('wall time of one run [s]')
    ax.set_title('Speed: one simulated run per estimator')
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, out_dir / 'speed.png')
    plt.close(fig)


def speed_section(rows: list[dict], counts: dict, world: str, generated: bool, max_steps: int | None,
                  code: str = '', fold: str = 'sequential', kernels: str = 'numpy') -> str:
    L = LABELS
    md = ['### Speed (ACFR simulator, one run per estimator)', '']
    md.append(f'Main tables: `filter.proposal_fold = {fold}`, `filter.kernels = {kernels}`.')
    md.append('')
    md.append(f"World: {world}{' — NOT the paper map' if generated else ''}; {counts['steps']} control steps, "
              f"{counts['observation_updates']} observation updates, {counts['observations']} landmark sightings"
              + (f' (truncated to {max_steps} steps)' if max_steps else ' (the full two laps)') + '.')
    md += ['', '| algorithm | particles | wall [s] | CPU [s] | µs / particle / sighting | RMSE [m] |',
           '|---|---|---|---|---|---|']
    for r in rows:
        md.append(f"| {L.get(r['algorithm'], r['algorithm'])} | {r['particles']} | {r['wall_s']:.2f} | "
                  f"{r['cpu_s']:.2f} | {r['us_per_particle_sighting']:.1f} | {r['rmse_m']:.3f} |")
    md.append('')
    for alg in dict.fromkeys(r['algorithm'] for r in rows):
        g = growth(rows, alg)
        if math.isfinite(g['superlinearity']):
            md.append(f"- {L.get(alg, alg)}: CPU ≈ {g['a_s']:.2f} s + {g['b_s_per_particle'] * 1000:.1f} ms × P; "
                      f"cost ratio / particle ratio (largest vs smallest P) = {g['superlinearity']:.2f} "
                      f"({'at most linear' if g['superlinearity'] <= 1.05 else 'SUPER-LINEAR'}).")
    fs2 = {r['particles']: r for r in rows if r['algorithm'] == 'fastslam2'}
    for P, ref in OCTAVE_FASTSLAM2_CPU_S.items():
        if P in fs2 and not max_steps:
            md.append(f"- FastSLAM 2.0 at {P} particles: {fs2[P]['cpu_s']:.1f} s CPU vs ≈ {ref:.0f} s for Bailey's "
                      f"MATLAB code under Octave (measured by others) → {ref / fs2[P]['cpu_s']:.1f}× faster.")
    lo, hi = PYTHONROBOTICS_US_PER_PARTICLE_SIGHTING
    for r in rows:
        if r['algorithm'] == 'fastslam2' and r['particles'] == 20:
            md.append(f"- FastSLAM 2.0 per particle per sighting: {r['us_per_particle_sighting']:.1f} µs (all step "
                      f"costs included) vs {lo:.0f}–{hi:.0f} µs for PythonRobotics' FastSLAM 2.0 → "
                      f"{lo / r['us_per_particle_sighting']:.1f}–{hi / r['us_per_particle_sighting']:.1f}× faster.")
    st = [r for r in rows if r['algorithm'] == 'stsoslam' and r['particles'] == 20]
    if st and not max_steps:
        ok_cpu = st[0]['cpu_s'] <= TARGET_STSOSLAM_20_S
        ok_wall = st[0]['wall_s'] <= TARGET_STSOSLAM_20_S
        md.append(f"- Target STSOSLAM with 20 particles ≤ {TARGET_STSOSLAM_20_S:.0f} s for the full run: "
                  f"{st[0]['cpu_s']:.2f} s CPU → **{'met' if ok_cpu else 'NOT met'}** in CPU time; "
                  f"{st[0]['wall_s']:.2f} s wall → {'met' if ok_wall else 'not met'} in wall time"
                  + ('' if ok_wall or not ok_cpu else ' (wall / CPU = '
                     f"{st[0]['wall_s'] / st[0]['cpu_s']:.1f}: the process got a fraction of a core on the shared "
                     'machine; on an idle core wall ≈ CPU)') + '.')
    md += ['', f'Code: {code} (estimators loaded at the start of the bench).']
    md += ['', 'Timings on a 2-core machine shared with other jobs (CPU time is the steadier figure). '
           'Produced by `stsoslam_offline.bench.speed.run_speed_bench`.']
    return '\n'.join(md) + '\n'


AB_COLUMNS = ['algorithm', 'particles', 'rep', 'code', 'cpu_s', 'wall_s', 'rmse_m']


def _one_run_json(algorithm: str, particles: int, data_dir: str | None, max_steps: int = 0) -> str:
    """One full webmap run in this process (the child of :func:`interleaved_ab`): JSON timings."""
    import json
    from stsoslam_offline.bench.paper import run_estimator
    sim = simulate(default_world(Path(data_dir) if data_dir else None),
                   paper_config(max_steps=max_steps or None), 0)
    r = run_estimator(sim, algorithm, particles, 0)
    return json.dumps({'cpu_s': r.cpu_s, 'wall_s': r.wall_s, 'rmse_m': r.rmse_m})


def interleaved_ab(before_root: Path, after_root: Path, out_csv: Path, algorithms: Sequence[str],
                   particles: Sequence[int], reps: int = 1, data_dir: Path | None = None,
                   progress: Callable[[str], None] | None = None, max_steps: int = 0) -> list[dict]:
    """Before/after CPU of full webmap runs with the two code trees run alternately.

    On a shared machine the load drifts between two whole benchmark sweeps; running the same
    setting with the old and the new code back to back (each in a fresh process with its tree
    first on ``PYTHONPATH``), before first in odd repetitions and after first in even ones, makes
    the pair see the same load. Writes ``out_csv`` (``AB_COLUMNS``) atomically.

    Args:
        before_root / after_root: package roots (a git worktree or snapshot each).
        out_csv: the CSV written.
        algorithms, particles: the settings; reps: repetitions per setting and code.
        data_dir: ``shared/data``.
        max_steps: truncate the runs (tests); 0 = the whole route.
    Returns:
        The CSV rows.
    """
    import json
    import os
    import subprocess
    import sys
    rows = []
    for alg in algorithms:
        for P in particles:
            for rep in range(reps):
                order = (('before', before_root), ('after', after_root))
                for code, root in (order if rep % 2 == 0 else order[::-1]):
                    env = dict(os.environ)
                    env['PYTHONPATH'] = str(root)
                    cmd = [sys.executable, '-c',
                           'import sys; from stsoslam_offline.bench.speed import _one_run_json; '
                           'print(_one_run_json(sys.argv[1], int(sys.argv[2]), sys.argv[3] or None, '
                           'int(sys.argv[4])))', alg, str(P), str(data_dir or ''), str(max_steps)]
                    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True,
                                         cwd=str(root))
                    d = json.loads(res.stdout.strip().splitlines()[-1])
                    rows.append({'algorithm': alg, 'particles': P, 'rep': rep, 'code': code, **d})
                    if progress is not None:
                        progress(f"{alg} P={P} {code}: {d['cpu_s']:.2f} s CPU, {d['wall_s']:.2f} s wall")
    write_csv(Path(out_csv), AB_COLUMNS, [{**r, 'rmse_m': repr(float(r['rmse_m']))} for r in rows])
    return rows


def ab_section(ab_csv: Path, steps: int, sightings: int) -> str:
    """Markdown of an :func:`interleaved_ab` CSV: before/after CPU per setting (mean over repetitions)
    and, where two particle counts were run, the two-point split CPU = a + b·P for each code."""
    import csv
    with open(ab_csv, newline='') as fh:
        rows = list(csv.DictReader(fh))
    cell: dict = {}
    for r in rows:
        cell.setdefault((r['algorithm'], int(r['particles'])), {}).setdefault(r['code'], []).append(r)
    L = LABELS
    md = ['| algorithm | particles | before CPU [s] | after CPU [s] | speed-up (CPU) | before wall [s] | '
          'after wall [s] | after µs / particle / sighting | RMSE rel. Δ |', '|---|---:|---:|---:|---:|---:|---:|---:|---:|']
    mean = {}
    for (alg, P), d in cell.items():
        if 'before' not in d or 'after' not in d:
            continue
        b = {k: float(np.mean([float(x[k]) for x in d['before']])) for k in ('cpu_s', 'wall_s', 'rmse_m')}
        a = {k: float(np.mean([float(x[k]) for x in d['after']])) for k in ('cpu_s', 'wall_s', 'rmse_m')}
        mean[(alg, P)] = (b['cpu_s'], a['cpu_s'])
        md.append(f"| {L.get(alg, alg)} | {P} | {b['cpu_s']:.2f} | {a['cpu_s']:.2f} | {b['cpu_s'] / a['cpu_s']:.2f}× | "
                  f"{b['wall_s']:.2f} | {a['wall_s']:.2f} | {1e6 * a['cpu_s'] / (P * sightings):.1f} | "
                  f"{abs(a['rmse_m'] - b['rmse_m']) / b['rmse_m']:.0e} |")
    md += ['', '| algorithm | code | a [s] | a per control step [µs] | b per particle per sighting [µs] |',
           '|---|---|---:|---:|---:|']
    for alg in dict.fromkeys(k[0] for k in mean):
        Ps = sorted(P for (a_, P) in mean if a_ == alg)
        if len(Ps) < 2:
            continue
        p0, p1 = Ps[0], Ps[-1]
        for i, code in enumerate(('before', 'after')):
            c0, c1 = mean[(alg, p0)][i], mean[(alg, p1)][i]
            b = (c1 - c0) / (p1 - p0)
            a = c0 - b * p0
            md.append(f"| {L.get(alg, alg)} | {code} | {a:.2f} | {1e6 * a / steps:.0f} | {1e6 * b / sightings:.2f} |")
    return '\n'.join(md) + '\n'


COMPILE_COLUMNS = ['cache', 'kernels', 'wall_s', 'cpu_s', 'import_wall_s']


def _compile_ekf_kernels_json() -> str:
    """Call every ``filters.ekf_kernels`` entry point once on tiny inputs of the filter's types
    (compiling each, or loading it from numba's cache) in this process: JSON timings."""
    import json
    import time
    w0 = time.perf_counter()
    from stsoslam_offline.filters import ekf_kernels as ek
    from stsoslam_offline.types import LandmarkKind
    w1, c1 = time.perf_counter(), time.process_time()
    n, L = 4, 4
    x = np.zeros((n, 3))
    P = np.tile(np.eye(3), (n, 1, 1))
    mu = np.ones((n, 2))
    S = np.tile(np.eye(2), (n, 1, 1))
    R = np.eye(2) * 0.01
    Rs = np.tile(R, (n, 1, 1))
    ek.rb_proposal(x, P, mu, S, np.array([1.0, 0.1]), R)
    ek.rb_landmark_update(x, mu, S, np.ones((n, 2)), Rs)
    ek.rb_landmark_init(x, np.ones((n, 2)), Rs)
    ek.shear_predict(P, x, np.ones((n, 3, 2)))
    ek.composed_shear_cov(np.zeros((2, n, 3)), np.ones((2, n, 3, 2)))
    ek.sample_psd(x, P, x)
    ids, kinds = np.arange(2, dtype=np.int64), np.zeros(2, np.int8)
    ek.normalise_ess(np.zeros(n))
    ek.observe_known_rb(x, P, np.zeros((n, L, 2)), np.zeros((n, L, 2, 2)), np.zeros((n, L), bool),
                        np.zeros((n, L), np.int8), np.zeros((n, L), np.int64), np.zeros((n, L), np.int32),
                        np.zeros((n, L), np.int32), np.zeros((n, L, 2)), np.ones((2, 2)), Rs[:2].copy(), ids,
                        kinds, x.copy(), np.zeros(n), True, int(LandmarkKind.POINT), False)
    return json.dumps({'kernels': 8, 'wall_s': time.perf_counter() - w1, 'cpu_s': time.process_time() - c1,
                       'import_wall_s': w1 - w0})


def kernel_compile_times(out_csv: Path | None = None, root: Path | None = None, fresh: bool = True
                         ) -> list[dict]:
    """The numba kernels' first-run compile time and their warm-cache load time.

    Two child processes (``_compile_ekf_kernels_json``) share one fresh, empty ``NUMBA_CACHE_DIR``:
    the first compiles every ``filters.ekf_kernels`` entry point (what a fresh clone or CI pays
    once), the second loads them from that cache (what every later run pays).

    Args:
        out_csv: written atomically when given (``COMPILE_COLUMNS``).
        root: package root put first on the children's ``PYTHONPATH`` (default this package's).
        fresh: False: both children use numba's default cache instead (rows 'default', 'default';
            the tests: no compilation when the kernels are cached already).
    Returns:
        [first row, second row]: cache, kernels, wall_s, cpu_s (of the calls), import_wall_s.
    """
    import json
    import os
    import subprocess
    import sys
    import tempfile
    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, 'PYTHONPATH': str(root)}
        if fresh:
            env['NUMBA_CACHE_DIR'] = cache
        for label in (('fresh', 'warm') if fresh else ('default', 'default')):
            res = subprocess.run([sys.executable, '-c', 'from stsoslam_offline.bench.speed import '
                                  '_compile_ekf_kernels_json as f; print(f())'],
                                 env=env, capture_output=True, text=True, check=True, cwd=str(root))
            rows.append({'cache': label, **json.loads(res.stdout.strip().splitlines()[-1])})
    if out_csv is not None:
        write_csv(Path(out_csv), COMPILE_COLUMNS, rows)
    return rows
