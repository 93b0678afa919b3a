"""Accuracy and cost of the stacked proposal fold against the sequential one, on the paper's runs.

``filter.proposal_fold = 'stacked'`` folds a step's observations into the proposal as one stacked
update about the prior (exact for linear models, an approximation otherwise: ALGORITHM §4 step 3);
'sequential' is the paper's. This study runs both folds of each estimator on the same simulated
runs of the webmap (run i = ``SeedSequence(i)``, the same filter seed in both: paired), at one
noise level and particle count, and reports the mean RMSE (eq. 37) of each fold, the paired
difference stacked − sequential with its 95 % t interval (:func:`stats.paired_ci`) and the CPU
time of the filter loop.

Outputs (``run_fold_study``): ``fold_runs.csv`` (one row per estimator run), ``fold_summary.csv``
and ``FOLD.md``. Nothing is printed by the library function; ``main`` (a bench script) prints.

Command line::

    python -m stsoslam_offline.bench.paper_fold -o DIR [--runs 10] [--particles 20] [--jobs 1]
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from stsoslam_offline.bench.paper import (DEFAULT_LEVEL, LABELS, PAPER_ALGORITHMS, Task, _atomic_write,
                                          load_estimators, run_tasks, write_csv)
from stsoslam_offline.bench.stats import paired_ci
from stsoslam_offline.simulation.acfr import default_world, paper_config

FOLDS = ('sequential', 'stacked')
RUN_COLUMNS = ['algorithm', 'fold', 'particles', 'sigma_r_m', 'sigma_b_deg', 'run', 'steps', 'rmse_m',
               'cpu_s', 'wall_s', 'resamples', 'failed']
SUMMARY_COLUMNS = ['algorithm', 'particles', 'sigma_r_m', 'sigma_b_deg', 'runs', 'rmse_sequential_m',
                   'rmse_stacked_m', 'diff_mean_m', 'diff_ci95_low_m', 'diff_ci95_high_m', 'p_value',
                   'stacked_better_runs', 'cpu_sequential_s', 'cpu_stacked_s', 'cpu_ratio']


def run_fold_study(out_dir: Path, runs: int = 10, particles: int = 20,
                   algorithms: Sequence[str] = PAPER_ALGORITHMS,
                   level: tuple[float, float] = DEFAULT_LEVEL, jobs: int = 1,
                   data_dir: Path | None = None, max_steps: int | None = None,
                   progress: Callable[[str], None] | None = None) -> list[dict]:
    """Both folds of each estimator on runs 0 … runs−1 (module docstring).

    Args:
        out_dir: folder for ``fold_runs.csv``, ``fold_summary.csv``, ``FOLD.md`` (created).
        runs: paired runs per estimator.
        particles: particle count.
        algorithms: estimators with a proposal (FastSLAM 2.0, CDFastSLAM, STSOSLAM).
        level: (σr [m], σb [deg]) of the simulated sensor.
        jobs: worker processes.
        data_dir: ``shared/data`` (the webmap); absent -> a generated world (said in FOLD.md).
        max_steps: truncate every run (tests).
        progress: called with one line per finished run.
    Returns:
        The ``fold_summary.csv`` rows.
    """
    t0 = time.perf_counter()
    code = load_estimators(None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    world = default_world(data_dir)
    sim = paper_config(level[0], level[1], max_steps=max_steps)
    tasks = [Task(world, sim, i, alg, particles, key=(alg, fold, i),
                  filter_changes=(('proposal_fold', fold),))
             for i in range(runs) for alg in algorithms for fold in FOLDS]
    results, counts = run_tasks(tasks, jobs=jobs, progress=progress)
    rows = [{'algorithm': alg, 'fold': fold, 'particles': particles, 'sigma_r_m': level[0],
             'sigma_b_deg': level[1], 'run': i, 'steps': r.steps, 'rmse_m': r.rmse_m, 'cpu_s': r.cpu_s,
             'wall_s': r.wall_s, 'resamples': r.resamples, 'failed': r.failed}
            for (alg, fold, i), r in sorted(results.items())]
    write_csv(out_dir / 'fold_runs.csv', RUN_COLUMNS, rows)
    summary = []
    for alg in algorithms:
        seq = np.array([results[(alg, 'sequential', i)].rmse_m for i in range(runs)])
        stk = np.array([results[(alg, 'stacked', i)].rmse_m for i in range(runs)])
        c_seq = np.mean([results[(alg, 'sequential', i)].cpu_s for i in range(runs)])
        c_stk = np.mean([results[(alg, 'stacked', i)].cpu_s for i in range(runs)])
        ci = paired_ci(stk, seq)
        summary.append({'algorithm': alg, 'particles': particles, 'sigma_r_m': level[0],
                        'sigma_b_deg': level[1], 'runs': ci.n, 'rmse_sequential_m': float(np.nanmean(seq)),
                        'rmse_stacked_m': float(np.nanmean(stk)), 'diff_mean_m': ci.mean_diff,
                        'diff_ci95_low_m': ci.low, 'diff_ci95_high_m': ci.high, 'p_value': ci.p_value,
                        'stacked_better_runs': ci.wins, 'cpu_sequential_s': float(c_seq),
                        'cpu_stacked_s': float(c_stk), 'cpu_ratio': float(c_seq / c_stk)})
    write_csv(out_dir / 'fold_summary.csv', SUMMARY_COLUMNS, summary)
    md = ['#### Stacked vs sequential proposal fold: accuracy on the paper\'s runs (`bench.paper_fold`)', '',
          f'World {world.source}' + (' (generated: NOT the paper\'s map)' if world.generated else '')
          + f'; σr {level[0]} m, σb {level[1]}°, {particles} particles, {runs} paired runs '
          f'(run i: the same simulated noise and filter seed for both folds); '
          f"{counts.get('steps')} control steps per run. Code: {code}. "
          f'{time.perf_counter() - t0:.0f} s wall on {jobs} worker(s).', '',
          '| algorithm | RMSE sequential [m] | RMSE stacked [m] | stacked − sequential [m] (95 % CI) | '
          'stacked better | CPU sequential [s] | CPU stacked [s] | speed-up |',
          '|---|---:|---:|---|---:|---:|---:|---:|']
    for r in summary:
        md.append(f"| {LABELS.get(r['algorithm'], r['algorithm'])} | {r['rmse_sequential_m']:.3f} | "
                  f"{r['rmse_stacked_m']:.3f} | {r['diff_mean_m']:+.3f} ({r['diff_ci95_low_m']:+.3f} … "
                  f"{r['diff_ci95_high_m']:+.3f}), p = {r['p_value']:.2f} | {r['stacked_better_runs']}/{r['runs']} | "
                  f"{r['cpu_sequential_s']:.2f} | {r['cpu_stacked_s']:.2f} | {r['cpu_ratio']:.2f}× |")
    failed = [r for r in rows if r['failed']]
    if failed:
        md.append('')
        md.append(f'{len(failed)} run(s) failed: ' + '; '.join(f"{r['algorithm']} {r['fold']} run {r['run']}: "
                                                          f"{r['failed']}" for r in failed))
    _atomic_write(out_dir / 'FOLD.md', '\n'.join(md) + '\n')
    return summary


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.paper_fold')
    ap.add_argument('-o', '--out-dir', required=True)
    ap.add_argument('--runs', type=int, default=10)
    ap.add_argument('--particles', type=int, default=20)
    ap.add_argument('--jobs', type=int, default=1)
    ap.add_argument('--algorithms', nargs='+', default=list(PAPER_ALGORITHMS))
    ap.add_argument('--data-dir', default=None)
    ap.add_argument('--max-steps', type=int, default=None)
    a = ap.parse_args(argv)
    rows = run_fold_study(Path(a.out_dir), a.runs, a.particles, a.algorithms, jobs=a.jobs,
                          data_dir=Path(a.data_dir) if a.data_dir else None, max_steps=a.max_steps,
                          progress=print)
    for r in rows:
        print(r)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
