"""Beyond the paper: model mismatch, where a strong tracking filter is supposed to earn its keep.

Scenarios on the ACFR simulator (σr 0.4 m, σb 5°, 20 particles; the filters are always told the
nominal noise):

- ``matched``: the paper's setting (baseline);
- ``noise_x2``: the true control and observation noise are twice the assumed;
- ``wheel_slip``: bursts of 2-6 s (about 2 per minute) in which the reported speed over-reports
  the distance travelled by 10-40 %;
- ``outliers``: 5 % of the observations replaced by a random return in range and field of view
  (still labelled with the landmark's id: known association cannot reject them).

Besides RMSE (eq. 37, paired CIs as in the paper study) every run records the consistency of the
pose estimate: NEES eᵀP⁻¹e (3 dof) with P the mixture covariance of the weighted particle cloud
(each particle's own pose covariance plus the spread of the particles), every 8 steps. For N runs
the average NEES at one time has the two-sided 95 % interval chi²(3N)/N; a consistent estimator
stays inside it about 95 % of the time.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from stsoslam_offline.bench.paper import (LABELS, PAPER_ALGORITHMS, QUICK_STEPS, RMSE_COLUMNS, FilterFactory,
                                          Task, _atomic_write, mean_ci, run_tasks, save_figure, load_estimators, section_markdown,
                                          write_csv)
from stsoslam_offline.bench.stats import nees_bounds, paired_ci
from stsoslam_offline.simulation.acfr import SimConfig, default_world, paper_config

SCENARIOS: dict[str, dict] = {
    'matched': {},
    'noise_x2': {'control_noise_scale': 2.0, 'observation_noise_scale': 2.0},
    'wheel_slip': {'slip_bursts_per_min': 2.0},
    'outliers': {'outlier_prob': 0.05},
}
MISMATCH_COLUMNS = ['scenario'] + RMSE_COLUMNS
NEES_COLUMNS = ['scenario', 'algorithm', 'particles', 'runs', 'anees_mean', 'anees_median', 'nees_run_median',
                'frac_in_95', 'frac_above_95', 'bound_low', 'bound_high']
NEES_EVERY = 8


def run_mismatch_bench(out_dir: Path, runs: int = 10, quick: bool = False, jobs: int = 2,
                       data_dir: Path | None = None, *,
                       algorithms: Sequence[str] = PAPER_ALGORITHMS + ('stsoslam_nostf',),
                       scenarios: Sequence[str] | None = None, particles: int = 20,
                       max_steps: int | None = None, factory: FilterFactory | None = None,
                       progress: Callable[[str], None] | None = None, cache_dir: Path | None = None) -> dict:
    """Run every algorithm in every mismatch scenario on paired runs; write CSV, plots, summary.md.

    Args:
        out_dir: output folder (created).
        runs: paired Monte Carlo runs per scenario.
        quick: CI version: at most 2 runs, the first ``QUICK_STEPS`` steps.
        jobs: worker processes.
        data_dir: ``shared/data`` (webmap); absent -> generated world (said so).
        algorithms: estimators (default the paper's three and STSOSLAM with the fading factor off,
            ``stsoslam_nostf``, to isolate what strong tracking contributes).
        scenarios: subset of ``SCENARIOS`` (default all).
        particles: particles per filter.
        max_steps: truncate runs.
        factory: filter constructor (tests); default ``filters.make_filter``.
        progress: called with one line per finished run.
        cache_dir: resumable per-task result cache (``paper.run_tasks``).
    Returns:
        dict with 'files', 'rmse' rows, 'nees' rows, 'comparisons', 'claims', 'world'.
    """
    t0 = time.perf_counter()
    code = load_estimators(factory)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    world = default_world(data_dir)
    names = list(scenarios) if scenarios is not None else list(SCENARIOS)
    if quick:
        runs = min(runs, 2)
        max_steps = max_steps or QUICK_STEPS
    lvl = (0.4, 5.0)
    tasks = []
    sims: dict[str, SimConfig] = {}
    for sc in names:
        sims[sc] = paper_config(*lvl, max_steps=max_steps, **SCENARIOS[sc])
        for alg in algorithms:
            for i in range(runs):
                tasks.append(Task(world, sims[sc], i, alg, particles, factory, nees_every=NEES_EVERY,
                                  key=(sc, alg, particles, i)))
    results, counts = run_tasks(tasks, jobs=jobs, progress=progress, cache_dir=cache_dir)

    def rm(sc: str, alg: str) -> np.ndarray:
        return np.array([results[(sc, alg, particles, i)].rmse_m for i in range(runs)])

    rmse_rows = []
    for sc in names:
        for alg in algorithms:
            ci = mean_ci(rm(sc, alg))
            rmse_rows.append({'scenario': sc, 'algorithm': alg, 'sigma_r_m': lvl[0], 'sigma_b_deg': lvl[1],
                              'particles': particles, 'runs': ci.n, 'rmse_mean_m': ci.mean, 'rmse_std_m': ci.std,
                              'ci95_low_m': ci.low, 'ci95_high_m': ci.high})
    write_csv(out_dir / 'mismatch_rmse.csv', MISMATCH_COLUMNS, rmse_rows)

    nees_rows, nees_time_rows = [], []
    for sc in names:
        for alg in algorithms:
            rs = [results[(sc, alg, particles, i)] for i in range(runs)]
            ok = [r for r in rs if not r.failed and r.nees.size and np.all(np.isfinite(r.nees))]
            if not ok:
                continue
            n = min(r.nees.size for r in ok)
            N = np.vstack([r.nees[:n] for r in ok])       # (runs, K)
            anees = N.mean(axis=0)
            lo, hi = nees_bounds(3, len(ok))
            nees_rows.append({'scenario': sc, 'algorithm': alg, 'particles': particles, 'runs': len(ok),
                              'anees_mean': float(anees.mean()), 'anees_median': float(np.median(anees)),
                              'nees_run_median': float(np.median(N)),
                              'frac_in_95': float(np.mean((anees >= lo) & (anees <= hi))),
                              'frac_above_95': float(np.mean(anees > hi)), 'bound_low': lo, 'bound_high': hi})
            steps = ok[0].nees_steps[:n]
            for k in range(0, n, 5):
                nees_time_rows.append({'scenario': sc, 'algorithm': alg, 'step': int(steps[k]),
                                       'time_s': float(steps[k]) * 0.025, 'anees': float(anees[k])})
    write_csv(out_dir / 'mismatch_nees.csv', NEES_COLUMNS, nees_rows)
    write_csv(out_dir / 'nees_over_time.csv', ['scenario', 'algorithm', 'step', 'time_s', 'anees'], nees_time_rows)

    comp_rows = []
    for sc in names:
        for a in algorithms:
            for b in algorithms:
                if a < b:
                    c = paired_ci(rm(sc, a), rm(sc, b))
                    comp_rows.append({'scenario': sc, 'a': a, 'b': b, 'mean_diff_m': c.mean_diff, 'ci95_low_m': c.low,
                                      'ci95_high_m': c.high, 'n': c.n, 'p_value': c.p_value, 'wins_a': c.wins,
                                      'verdict': c.verdict})
        if sc != 'matched' and 'matched' in names:
            for a in algorithms:
                # degradation of each algorithm from the matched case, paired by run
                c = paired_ci(rm(sc, a), rm('matched', a))
                comp_rows.append({'scenario': sc, 'a': a, 'b': f'{a}@matched', 'mean_diff_m': c.mean_diff,
                                  'ci95_low_m': c.low, 'ci95_high_m': c.high, 'n': c.n, 'p_value': c.p_value,
                                  'wins_a': c.wins, 'verdict': c.verdict})
    write_csv(out_dir / 'comparisons.csv', ['scenario', 'a', 'b', 'mean_diff_m', 'ci95_low_m', 'ci95_high_m', 'n',
                                            'p_value', 'wins_a', 'verdict'], comp_rows)
    files = [out_dir / n for n in ('mismatch_rmse.csv', 'mismatch_nees.csv', 'nees_over_time.csv', 'comparisons.csv')]
    files += _plots(out_dir, names, algorithms, rmse_rows, nees_time_rows, nees_rows)
    claims, md = _summary(world, counts, names, algorithms, runs, particles, rmse_rows, nees_rows, comp_rows,
                          results, quick, max_steps, time.perf_counter() - t0, jobs, code)
    _atomic_write(out_dir / 'summary.md', md)
    _atomic_write(out_dir / 'SECTION.md', section_markdown(md, 'benchmarks/mismatch', files))
    files += [out_dir / 'summary.md', out_dir / 'SECTION.md']
    return {'files': files, 'rmse': rmse_rows, 'nees': nees_rows, 'comparisons': comp_rows, 'claims': claims,
            'world': world.source, 'wall_s': time.perf_counter() - t0}


def _plots(out_dir, names, algorithms, rmse_rows, nees_time_rows, nees_rows) -> list[Path]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    paths = []
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(algorithms), 1)
    x = np.arange(len(names))
    for j, alg in enumerate(algorithms):
        rows = [next(r for r in rmse_rows if r['scenario'] == sc and r['algorithm'] == alg) for sc in names]
        ax.bar(x + (j - (len(algorithms) - 1) / 2) * width, [r['rmse_mean_m'] for r in rows], width,
               yerr=[r['rmse_std_m'] for r in rows], capsize=3, label=LABELS.get(alg, alg))
    ax.set_xticks(x, names)
    ax.set_ylabel('RMSE eq. 37 [m] (mean ± std)')
    ax.set_title('Model mismatch: RMSE, 20 particles')
    ax.legend()
    ax.grid(alpha=0.3, axis='y')
    paths.append(out_dir / 'mismatch_rmse.png')
    save_figure(fig, paths[-1])
    plt.close(fig)
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.2 * len(names)), sharex=True, squeeze=False)
    for ax, sc in zip(axes[:, 0], names):
        for alg in algorithms:
            rows = [r for r in nees_time_rows if r['scenario'] == sc and r['algorithm'] == alg]
            if rows:
                ax.semilogy([r['time_s'] for r in rows], [max(r['anees'], 1e-3) for r in rows], lw=0.8,
                            label=LABELS.get(alg, alg))
        b = next((r for r in nees_rows if r['scenario'] == sc), None)
        if b:
            ax.axhspan(b['bound_low'], b['bound_high'], color='grey', alpha=0.2)
        ax.set_ylabel(f'ANEES\n{sc}')
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel('time [s]')
    fig.suptitle('Pose NEES averaged over runs (grey: 95 % band for a consistent filter)')
    paths.append(out_dir / 'mismatch_nees.png')
    save_figure(fig, paths[-1])
    plt.close(fig)
    return paths


def _summary(world, counts, names, algorithms, runs, particles, rmse_rows, nees_rows, comp_rows, results, quick,
             max_steps, wall_s, jobs, code='') -> tuple[dict, str]:
    L = LABELS
    md = ['# Model mismatch and consistency (beyond the paper)', '']
    md.append(f'- World: **{world.source}**' + (' — not the paper map' if world.generated else ''))
    md.append(f"- {counts.get('steps')} control steps, {counts.get('observation_updates')} observation updates per run"
              + (f' (truncated to {max_steps} steps)' if max_steps else ' (two full laps)')
              + f'; {runs} paired runs per scenario, {particles} particles, σr 0.4 m, σb 5°, known association. '
              + ('QUICK MODE: too few runs for conclusions. ' if quick else '')
              + f'Study wall time {wall_s / 60:.1f} min on {jobs} worker(s).')
    md.append(f'- Code: {code} (estimators loaded once at the start of the study).')
    failed = [r for r in results.values() if r.failed]
    if failed:
        md.append(f'- **{len(failed)} of {len(results)} runs failed** (excluded). First: {failed[0].algorithm} '
                  f'run {failed[0].run}: {failed[0].failed}')
    md += ['', '## RMSE (eq. 37) [m], mean ± std (95 % CI of the mean)', '',
           '| scenario | ' + ' | '.join(L.get(a, a) for a in algorithms) + ' |', '|---|' + '---|' * len(algorithms)]
    for sc in names:
        cells = []
        for alg in algorithms:
            r = next(r for r in rmse_rows if r['scenario'] == sc and r['algorithm'] == alg)
            cells.append(f"{r['rmse_mean_m']:.3f} ± {r['rmse_std_m']:.3f} ({r['ci95_low_m']:.3f}–{r['ci95_high_m']:.3f})")
        md.append(f'| {sc} | ' + ' | '.join(cells) + ' |')
    md += ['', '## Paired differences (a − b; negative = a better)', '']
    for c in comp_rows:
        md.append(f"- {c['scenario']}: {L.get(c['a'], c['a'])} − {L.get(c['b'], c['b'])}: {c['mean_diff_m']:+.3f} m "
                  f"[{c['ci95_low_m']:+.3f}, {c['ci95_high_m']:+.3f}], p={c['p_value']:.3g}, wins {c['wins_a']}/{c['n']} "
                  f"→ {c['verdict']}")
    claims: dict[str, str] = {}
    if 'stsoslam' in algorithms:
        md += ['', '## Does strong tracking earn its keep?', '']
        for sc in names:
            if sc == 'matched':
                continue
            vs = [c for c in comp_rows if c['scenario'] == sc and 'stsoslam' in (c['a'], c['b'])
                  and not c['b'].endswith('@matched') and c['a'] != 'stsoslam_nostf' and c['b'] != 'stsoslam_nostf']
            better = all((c['verdict'] == 'lower') if c['a'] == 'stsoslam' else (c['verdict'] == 'higher') for c in vs)
            claims[f'{sc}_stsoslam_best'] = 'holds' if better and vs else 'not shown'
            md.append(f"- {sc}: STSOSLAM significantly lower RMSE than every other estimator — "
                      f"**{'yes' if better and vs else 'no'}**.")
        for sc in names:
            c = next((c for c in comp_rows if c['scenario'] == sc and c['a'] == 'stsoslam'
                      and c['b'] == 'stsoslam_nostf'), None)
            if c is not None:
                lam = np.mean([r.mean_fading for k, r in results.items() if k[0] == sc and k[1] == 'stsoslam'])
                md.append(f"- {sc}: the fading factor's own effect (STSOSLAM − STSOSLAM without STF, same DD2 "
                          f"filter): {c['mean_diff_m']:+.3f} m [{c['ci95_low_m']:+.3f}, {c['ci95_high_m']:+.3f}] → "
                          f"{c['verdict']}; mean λ over observation updates {lam:.2f}.")
    md += ['', '## Consistency: pose NEES (3 dof, expected 3)', '',
           '| scenario | algorithm | runs | mean ANEES | median ANEES | median NEES (single runs) | time inside 95 % band | above band |',
           '|---|---|---|---|---|---|---|---|']
    for r in nees_rows:
        md.append(f"| {r['scenario']} | {L.get(r['algorithm'], r['algorithm'])} | {r['runs']} | {r['anees_mean']:.3g} | "
                  f"{r['anees_median']:.3g} | {r['nees_run_median']:.3g} | {100 * r['frac_in_95']:.0f} % | "
                  f"{100 * r['frac_above_95']:.0f} % |")
    if nees_rows:
        b = nees_rows[0]
        md.append(f"\n95 % band for the ANEES over {b['runs']} runs: [{b['bound_low']:.2f}, {b['bound_high']:.2f}]. "
                  'Mean ANEES is dominated by the worst moments (collapsed clouds give huge values); the median is the '
                  'typical state. P is the mixture covariance of the weighted cloud (own pose covariances + spread), '
                  'evaluated every 8th step, i.e. right after each observation update (and any resampling).')
    md += ['', 'Files: mismatch_rmse.csv, mismatch_nees.csv, nees_over_time.csv, comparisons.csv, mismatch_rmse.png, '
           'mismatch_nees.png.']
    return claims, '\n'.join(md) + '\n'
