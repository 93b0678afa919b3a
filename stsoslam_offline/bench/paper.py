"""The paper's simulation study (Dai et al., RAS 116 (2019), section 4, Figs. 8-12), reproduced.

Every estimator runs on the same simulated runs: run i is generated once from
``np.random.SeedSequence(i)`` (:func:`simulation.acfr.simulate`), so all algorithms and all
noise levels see the same standard-normal draws in run i, and every filter receives the same
filter seed in run i (common random numbers). Comparisons are therefore paired: the summary gives
the 95 % t confidence interval of the per-run RMSE difference (:mod:`bench.stats`).

Outputs (``run_paper_bench``): ``rmse_by_noise.csv``, ``rmse_by_particles.csv``, ``runtime.csv``,
``error_over_time.csv``, ``comparisons.csv``, ``runs.csv`` (one row per run), the PNG figures
and ``summary.md`` (claim by claim). Nothing is printed; ``progress`` receives one line per task.
"""
from __future__ import annotations

import csv
import io
import math
import multiprocessing as mp
import os
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.bench.stats import (cloud_moments, heading_rmse, mean_ci, nees, paired_ci,
                                          rmse_eq37)
from stsoslam_offline.config import Association, FilterConfig, Kernels, MotionConfig, ProposalFold
from stsoslam_offline.errors import StsoslamError
from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.simulation.acfr import SimConfig, SimRun, World, default_world, paper_config, simulate

F64 = NDArray[np.float64]

PAPER_ALGORITHMS: tuple[str, ...] = ('fastslam2', 'cdfastslam', 'stsoslam')
LABELS = {'fastslam1': 'FastSLAM 1.0', 'fastslam2': 'FastSLAM 2.0', 'cdfastslam': 'CDFastSLAM',
          'stsoslam': 'STSOSLAM', 'dead_reckoning': 'dead reckoning',
          'stsoslam_nostf': 'STSOSLAM without STF'}
# Ablations: a bench name -> (filters.FILTERS key, FilterConfig changes). λ_max = 1 switches the strong
# tracking fading factor off (λ = min(λ_max, max(1, λ0)) = 1), leaving the DD2 square-root FastSLAM.
VARIANTS: dict[str, tuple[str, dict]] = {'stsoslam_nostf': ('stsoslam', {'stf_lambda_max': 1.0})}
NOISE_LEVELS: tuple[tuple[float, float], ...] = ((0.1, 3.0), (0.3, 3.0), (0.4, 5.0), (0.4, 8.0))
DEFAULT_LEVEL = (0.4, 5.0)
PARTICLE_COUNTS: tuple[int, ...] = (10, 20, 40, 60, 80)
RMSE_COLUMNS = ['algorithm', 'sigma_r_m', 'sigma_b_deg', 'particles', 'runs', 'rmse_mean_m', 'rmse_std_m',
                'ci95_low_m', 'ci95_high_m']
RUNTIME_COLUMNS = ['algorithm', 'particles', 'steps', 'wall_s', 'rmse_mean_m']
ERROR_COLUMNS = ['algorithm', 'particles', 'step', 'time_s', 'error_mean_m', 'error_std_m', 'runs']
QUICK_STEPS = 800            # quick mode: the first 20 s of the route (100 observation updates)
ERROR_STRIDE = 20            # error_over_time.csv keeps every 20th step (0.5 s)

FilterFactory = Callable[[FilterConfig, MotionConfig], Any]


# --------------------------------------------------------------------------- one estimator on one run

def filter_configs(sim: SimConfig, algorithm: str, particles: int, seed: int,
                   **filter_changes: Any) -> tuple[FilterConfig, MotionConfig]:
    """The filter and motion sections for a simulated run: car model with the *assumed* noise,
    known association, Bailey's resampling threshold N_eff < 0.75 P (data/README §2), the
    paper's sequential proposal fold and the numpy kernels (both pinned: the committed study was
    run with them; the compiled kernels agree to round-off, which resampling and the chaotic
    growth of differences would turn into different RMSE on some runs, so the recheck could not
    reproduce the committed figures — ``filter_changes`` may still ask for them, as bench.speed does)."""
    fcfg = FilterConfig(algorithm=algorithm, num_particles=particles, seed=seed,
                        association=Association.KNOWN, resample_ess_ratio=0.75,
                        proposal_fold=ProposalFold.SEQUENTIAL, kernels=Kernels.NUMPY)
    if filter_changes:
        fcfg = replace(fcfg, **filter_changes)
    mcfg = MotionConfig(model='car', wheelbase_m=sim.wheelbase_m, sigma_v_mps=sim.sigma_v_mps,
                        sigma_g_deg=sim.sigma_g_deg)
    return fcfg, mcfg


def default_factory(fcfg: FilterConfig, mcfg: MotionConfig) -> Any:
    """``filters.make_filter(cfg.filter, make_motion_model(cfg.motion))`` (imported lazily)."""
    from stsoslam_offline.filters import make_filter
    from stsoslam_offline.models.motion import make_motion_model
    return make_filter(fcfg, make_motion_model(mcfg))


@dataclass
class EstimatorRun:
    """One estimator on one simulated run."""
    algorithm: str
    particles: int
    run: int
    steps: int
    rmse_m: float                   # eq. 37 over every step; NaN if the filter failed
    heading_rmse_deg: float
    final_error_m: float
    wall_s: float                   # the filter loop only (simulation excluded)
    cpu_s: float
    errors_m: F64                   # (ceil((T + 1) / stride),) position error every ``stride`` steps
    stride: int
    nees: F64 = field(default_factory=lambda: np.zeros(0))        # (K,) 3-dof pose NEES
    nees_steps: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    mean_fading: float = 1.0
    resamples: int = 0
    failed: str = ''


def _own_covs(state: Any) -> F64 | None:
    """Each particle's own pose covariance, or None when the filter does not expose a finite one
    (the deferred-prediction state keeps ``pose_covs`` NaN; square-root filters carry ``pose_sqrt``)."""
    covs = getattr(state, 'pose_covs', None)
    if covs is not None and np.all(np.isfinite(covs)):
        return covs
    U = getattr(state, 'pose_sqrt', None)
    if U is not None and np.all(np.isfinite(U)):
        return U @ np.swapaxes(U, -1, -2)
    return None


def filter_seed(run: int) -> int:
    """The filter seed of run i, shared by every algorithm (common random numbers)."""
    return int(np.random.SeedSequence([run, 0xF17]).generate_state(1)[0])


def run_estimator(sim: SimRun, algorithm: str, particles: int, run: int, *,
                  factory: FilterFactory | None = None, nees_every: int = 0, stride: int = ERROR_STRIDE,
                  **filter_changes: Any) -> EstimatorRun:
    """Run one estimator over a whole simulated run.

    Args:
        sim: the run (controls and observations as the filter receives them).
        algorithm: key into ``filters.FILTERS`` or ``VARIANTS`` (ablations).
        particles: number of particles.
        run: run index (filter seed :func:`filter_seed`).
        factory: ``(FilterConfig, MotionConfig) -> SlamFilter``; default ``filters.make_filter``.
        nees_every: > 0 records the NEES of the pose every so many steps (the mixture covariance of
            the weighted particle cloud, :func:`stats.cloud_moments`).
        stride: keep the position error every ``stride`` steps.
    Returns:
        RMSE (eq. 37, over all T + 1 poses), timings and error series. A filter that raises a
        ``StsoslamError`` (e.g. every weight -inf) or a numerical error is recorded as failed with
        its message, not hidden.
    """
    base, changes = VARIANTS.get(algorithm, (algorithm, {}))
    fcfg, mcfg = filter_configs(sim.config, base, particles, filter_seed(run), **{**changes, **filter_changes})
    f = (factory or default_factory)(fcfg, mcfg)
    rng = np.random.default_rng(fcfg.seed)
    T = sim.num_steps
    est = np.empty((T + 1, 3))
    state = f.initial_state(particles, sim.true_poses[0].copy())
    est[0] = f.estimate(state)
    nees_vals: list[float] = []
    nees_steps: list[int] = []
    fading: list[float] = []
    resamples = 0
    failed = ''
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        for t, (u, obs) in enumerate(sim.steps()):
            state, info = f.step(state, u, obs, rng)
            est[t + 1] = f.estimate(state)
            if obs.count:
                fading.append(info.fading_mean)
                resamples += int(info.resampled)
            if nees_every and (t + 1) % nees_every == 0:
                mean, cov = cloud_moments(state.poses, state.log_weights,
                                          _own_covs(getattr(f, 'materialise', lambda s: s)(state)))
                e = sim.true_poses[t + 1] - mean
                e[2] = wrap_angle(e[2])
                nees_vals.append(float(nees(e[None], cov[None])[0]))
                nees_steps.append(t + 1)
    except (StsoslamError, np.linalg.LinAlgError, FloatingPointError, ValueError) as err:
        failed = f'step {t}: {type(err).__name__}: {err}'
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if failed or not np.all(np.isfinite(est)):
        failed = failed or 'non-finite estimate'
        rmse = hrmse = fin = float('nan')
        err_xy = np.full(T + 1, np.nan)
    else:
        rmse = rmse_eq37(sim.true_poses, est)
        hrmse = float(np.degrees(heading_rmse(sim.true_poses[:, 2], est[:, 2])))
        err_xy = np.hypot(*(sim.true_poses[:, :2] - est[:, :2]).T)
        fin = float(err_xy[-1])
    return EstimatorRun(algorithm, particles, run, T, rmse, hrmse, fin, wall, cpu, err_xy[::stride].copy(),
                        stride, np.array(nees_vals), np.array(nees_steps, np.int64),
                        float(np.mean(fading)) if fading else 1.0, resamples, failed)


# --------------------------------------------------------------------------- tasks and the pool

@dataclass(frozen=True)
class Task:
    world: World
    sim: SimConfig
    run: int
    algorithm: str
    particles: int
    factory: FilterFactory | None = None
    nees_every: int = 0
    key: tuple = ()
    filter_changes: tuple = ()

    @property
    def cost(self) -> float:
        steps = self.sim.max_steps or 17_400
        return steps * (1.0 + self.particles / 10.0)


_SIM_CACHE: dict[tuple, SimRun] = {}


def cached_simulation(world: World, cfg: SimConfig, run: int) -> SimRun:
    """``simulate(world, cfg, run)``, cached per process (one run feeds several estimators)."""
    key = (world.source, world.landmarks.tobytes(), world.waypoints.tobytes(), cfg, run)
    sim = _SIM_CACHE.get(key)
    if sim is None:
        if len(_SIM_CACHE) > 16:
            _SIM_CACHE.clear()
        sim = simulate(world, cfg, run)
        _SIM_CACHE[key] = sim
    return sim


def _run_task(task: Task) -> tuple[tuple, EstimatorRun, dict]:
    sim = cached_simulation(task.world, task.sim, task.run)
    res = run_estimator(sim, task.algorithm, task.particles, task.run, factory=task.factory,
                        nees_every=task.nees_every, **dict(task.filter_changes))
    return task.key, res, sim.counts()


def _cache_name(task: Task, code: str) -> str:
    import hashlib
    text = repr((task.world.source, task.world.landmarks.tobytes(), task.world.waypoints.tobytes(), task.sim,
                 task.run, task.algorithm, task.particles, task.nees_every, task.filter_changes, code))
    return hashlib.sha256(text.encode()).hexdigest()[:24] + '.pkl'


def run_tasks(tasks: Sequence[Task], jobs: int = 2, progress: Callable[[str], None] | None = None,
              cache_dir: Path | None = None, deadline: float | None = None
              ) -> tuple[dict[tuple, EstimatorRun], dict]:
    """Run tasks on ``jobs`` processes, run-major; returns results by task key and the
    simulation counts of the first run seen.

    Tasks are taken run by run (all settings of run 0, then of run 1, ...; expensive first within a
    run), so a study stopped early has whole runs at every setting. With ``cache_dir``, each
    finished task is pickled there under a hash of the task and of the estimator code
    (:func:`provenance`), so an interrupted study resumes where it stopped and a change in the
    filters invalidates the cache. Tasks with an injected factory are not cached.
    ``deadline`` (``time.time()`` epoch seconds): no task is started after it and the workers are
    stopped when it passes; the results then hold what finished (cached ones included), and the
    caller summarises the complete runs (:func:`complete_runs`).
    """
    import pickle
    order = sorted(tasks, key=lambda t: (t.run, -t.cost))
    out: dict[tuple, EstimatorRun] = {}
    counts: dict = {}
    done = 0
    code = provenance().split('sha256 ')[-1] if cache_dir is not None else ''
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        todo = []
        for t in order:
            f = Path(cache_dir) / _cache_name(t, code)
            if t.factory is None and f.is_file():
                key, res, c = pickle.loads(f.read_bytes())
                out[t.key] = res
                counts = counts or c
            else:
                todo.append(t)
        done = len(order) - len(todo)
        order = todo
    by_key = {t.key: t for t in order}

    def _collect(item: tuple[tuple, EstimatorRun, dict]) -> None:
        nonlocal done, counts
        key, res, c = item
        out[key] = res
        counts = counts or c
        done += 1
        if cache_dir is not None and by_key[key].factory is None:
            _atomic_write(Path(cache_dir) / _cache_name(by_key[key], code), pickle.dumps(item))
        if progress is not None:
            status = f'FAILED {res.failed}' if res.failed else f'RMSE {res.rmse_m:.3f} m'
            progress(f'[{done}/{len(tasks)}] {res.algorithm} P={res.particles} run {res.run} '
                     f'{key[1:3] if len(key) > 2 else ""}: {status}, {res.wall_s:.1f} s')

    def _late() -> bool:
        return deadline is not None and time.time() >= deadline

    if not order or _late():
        pass
    elif jobs <= 1 or len(order) <= 1:
        for t in order:
            if _late():
                break
            _collect(_run_task(t))
    else:
        methods = mp.get_all_start_methods()
        ctx = mp.get_context('fork' if 'fork' in methods else 'spawn')
        with ctx.Pool(processes=min(jobs, len(order))) as pool:
            it = pool.imap_unordered(_run_task, order, chunksize=1)
            remaining = len(order)
            while remaining:
                if deadline is None:
                    item = it.next()
                else:
                    try:
                        item = it.next(timeout=max(deadline - time.time(), 0.0) + 0.01)
                    except mp.TimeoutError:
                        break                   # the pool's exit terminates the workers
                _collect(item)
                remaining -= 1
    return out, counts


def complete_runs(results: dict[tuple, EstimatorRun], keys_of_run: Callable[[int], Iterable[tuple]],
                  runs: int) -> list[int]:
    """Run indices < ``runs`` for which every key of ``keys_of_run(i)`` has a result."""
    return [i for i in range(runs) if all(k in results for k in keys_of_run(i))]


# --------------------------------------------------------------------------- files

def _atomic_write(path: Path, data: str | bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f'.{path.name}.', suffix='.tmp')
    try:
        with os.fdopen(fd, 'wb') as fh:
            fh.write(data.encode('utf-8') if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[dict]) -> None:
    """CSV with exactly ``columns`` (floats to 6 significant digits), written atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r[c]) for c in columns])
    _atomic_write(path, buf.getvalue())


def _fmt(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return 'nan' if not math.isfinite(v) and math.isnan(v) else f'{float(v):.6g}'
    return str(v)


def save_figure(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=110, bbox_inches='tight')
    _atomic_write(path, buf.getvalue())


def rmse_row(algorithm: str, level: tuple[float, float], particles: int, rmses: Sequence[float]) -> dict:
    ci = mean_ci(rmses)
    return {'algorithm': algorithm, 'sigma_r_m': level[0], 'sigma_b_deg': level[1], 'particles': particles,
            'runs': ci.n, 'rmse_mean_m': ci.mean, 'rmse_std_m': ci.std, 'ci95_low_m': ci.low,
            'ci95_high_m': ci.high}


def error_rows(algorithm: str, particles: int, runs: Sequence[EstimatorRun], dt: float) -> list[dict]:
    """Mean and std over runs of the position error, every ``stride`` steps (Figs. 8 and 11)."""
    ok = [r for r in runs if not r.failed]
    if not ok:
        return []
    E = np.vstack([r.errors_m for r in ok])        # (runs, K)
    stride = ok[0].stride
    return [{'algorithm': algorithm, 'particles': particles, 'step': k * stride, 'time_s': k * stride * dt,
             'error_mean_m': float(E[:, k].mean()), 'error_std_m': float(E[:, k].std(ddof=1)) if len(ok) > 1 else 0.0,
             'runs': len(ok)} for k in range(E.shape[1])]


def _ci_text(c: Any, unit: str = 'm') -> str:
    return f'{c.mean_diff:+.3f} {unit} [{c.low:+.3f}, {c.high:+.3f}] (n={c.n}, p={c.p_value:.3g}, wins {c.wins}/{c.n})'


# --------------------------------------------------------------------------- the study

def run_paper_bench(out_dir: Path, runs: int = 30, quick: bool = False, jobs: int = 2,
                    data_dir: Path | None = None, *, algorithms: Sequence[str] = PAPER_ALGORITHMS,
                    noise_levels: Sequence[tuple[float, float]] | None = None,
                    particle_counts: Sequence[int] | None = None,
                    sweep_algorithms: Sequence[str] | None = None, sweep_runs: int | None = None,
                    max_steps: int | None = None, factory: FilterFactory | None = None,
                    progress: Callable[[str], None] | None = None, cache_dir: Path | None = None,
                    sweep_particles: dict[str, Sequence[int]] | None = None,
                    deadline: float | None = None) -> dict:
    """Reproduce the paper's Figs. 8-12 on the ACFR simulator and judge its claims.

    Args:
        out_dir: folder for the CSV files, PNG figures and ``summary.md`` (created).
        runs: Monte Carlo runs per noise level (the paper: 30).
        quick: a small version for CI: the first ``QUICK_STEPS`` steps, at most 2 runs, particle
            counts (10, 20, 40).
        jobs: worker processes (runs are distributed over them).
        data_dir: ``shared/data`` (for ``example_webmap.mat``); absent -> a generated world, said so.
        algorithms: estimators compared at every noise level with 20 particles (Fig. 9).
        noise_levels: (sigma_r [m], sigma_b [deg]) pairs; default the paper's four.
        particle_counts: the particle sweep at (0.4 m, 5 deg) (Figs. 10-12); default 10..80.
        sweep_algorithms: estimators in the particle sweep (default ``algorithms``, so that the
            runtime at equal accuracy, Fig. 12, can be read off).
        sweep_runs: runs per particle count (default ``runs``).
        max_steps: truncate every run (default: the whole two laps; quick: ``QUICK_STEPS``).
        factory: filter constructor (tests inject a stand-in); default ``filters.make_filter``.
        progress: called with one line per finished task.
        cache_dir: resumable per-task result cache (:func:`run_tasks`); None = no cache.
        sweep_particles: per-algorithm particle counts overriding ``particle_counts`` in the sweep
            (e.g. the full 10..80 for STSOSLAM, fewer for the others to save time).
        deadline: ``time.time()`` after which no estimator run is started (:func:`run_tasks`);
            the files then summarise the runs i for which every setting finished, and
            ``summary.md`` states how many of the planned runs that is. With ``cache_dir``, a
            deadline already past summarises the cached results only.
    Returns:
        A dict: 'files' (written paths), 'rmse_by_noise' / 'rmse_by_particles' / 'runtime' (the CSV
        rows), 'claims' (name -> verdict string), 'counts' (simulation counts), 'world', 'wall_s'.
    """
    t_start = time.perf_counter()
    code = load_estimators(factory)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    world = default_world(data_dir)
    levels = list(noise_levels) if noise_levels is not None else list(NOISE_LEVELS)
    if quick:
        runs = min(runs, 2)
        max_steps = max_steps or QUICK_STEPS
        pcounts = list(particle_counts) if particle_counts is not None else [10, 20, 40]
    else:
        pcounts = list(particle_counts) if particle_counts is not None else list(PARTICLE_COUNTS)
    sweep_algs = list(sweep_algorithms) if sweep_algorithms is not None else list(algorithms)
    sweep_runs = min(sweep_runs or runs, runs) if sweep_runs else runs
    base_P = 20
    default_level = DEFAULT_LEVEL if DEFAULT_LEVEL in levels else levels[0]

    tasks: list[Task] = []
    for lvl in levels:
        sim = paper_config(lvl[0], lvl[1], max_steps=max_steps)
        for alg in algorithms:
            for i in range(runs):
                tasks.append(Task(world, sim, i, alg, base_P, factory, key=(alg, lvl[0], lvl[1], base_P, i)))
    sim0 = paper_config(*default_level, max_steps=max_steps)
    by_alg = {alg: sorted(set((sweep_particles or {}).get(alg, pcounts))) for alg in sweep_algs}
    for alg in sweep_algs:
        for P in by_alg[alg]:
            for i in range(sweep_runs):
                key = (alg, default_level[0], default_level[1], P, i)
                if P == base_P and alg in algorithms:
                    continue
                tasks.append(Task(world, sim0, i, alg, P, factory, key=key))
    results, counts = run_tasks(tasks, jobs=jobs, progress=progress, cache_dir=cache_dir, deadline=deadline)
    planned = (runs, sweep_runs)
    noise_ids = complete_runs(results, lambda i: [(a, lvl[0], lvl[1], base_P, i) for lvl in levels
                                                  for a in algorithms], runs)
    sweep_ids = complete_runs(results, lambda i: [(a, default_level[0], default_level[1], P, i)
                                                  for a in sweep_algs for P in by_alg[a]], sweep_runs)
    if not noise_ids or not sweep_ids:
        raise StsoslamError(f'paper study: no run finished at every setting before the deadline '
                            f'({len(results)} of {len(tasks)} estimator runs done)')

    def rm(alg: str, lvl: tuple[float, float], P: int, ids: Sequence[int]) -> F64:
        return np.array([results[(alg, lvl[0], lvl[1], P, i)].rmse_m for i in ids])

    files: list[Path] = []
    # ---- Fig. 9: RMSE by noise level
    noise_rows = [rmse_row(alg, lvl, base_P, rm(alg, lvl, base_P, noise_ids)) for lvl in levels for alg in algorithms]
    write_csv(out_dir / 'rmse_by_noise.csv', RMSE_COLUMNS, noise_rows)
    # ---- Figs. 10-11: RMSE by particle count (first sweep_runs runs, so every count is paired)
    part_rows = [rmse_row(alg, default_level, P, rm(alg, default_level, P, sweep_ids))
                 for alg in sweep_algs for P in by_alg[alg]]
    write_csv(out_dir / 'rmse_by_particles.csv', RMSE_COLUMNS, part_rows)
    # ---- Fig. 12: runtime
    rt_rows = []
    for alg in sweep_algs:
        for P in by_alg[alg]:
            rs = [results[(alg, default_level[0], default_level[1], P, i)] for i in sweep_ids]
            rt_rows.append({'algorithm': alg, 'particles': P, 'steps': rs[0].steps,
                            'wall_s': float(np.mean([r.wall_s for r in rs])),
                            'rmse_mean_m': mean_ci([r.rmse_m for r in rs]).mean,
                            'cpu_s': float(np.mean([r.cpu_s for r in rs]))})
    write_csv(out_dir / 'runtime.csv', RUNTIME_COLUMNS, rt_rows)
    # ---- Fig. 8 / 11: error over time
    dt = sim0.dt_s
    err_rows: list[dict] = []
    for alg in algorithms:
        err_rows += error_rows(alg, base_P, [results[(alg, *default_level, base_P, i)] for i in noise_ids], dt)
    for alg in sweep_algs:
        for P in by_alg[alg]:
            if P == base_P and alg in algorithms:
                continue
            err_rows += error_rows(alg, P, [results[(alg, *default_level, P, i)] for i in sweep_ids], dt)
    write_csv(out_dir / 'error_over_time.csv', ERROR_COLUMNS, err_rows)
    # ---- paired comparisons
    comp_rows = []
    target = 'stsoslam' if 'stsoslam' in algorithms else algorithms[-1]
    for lvl in levels:
        for other in algorithms:
            if other == target:
                continue
            c = paired_ci(rm(target, lvl, base_P, noise_ids), rm(other, lvl, base_P, noise_ids))
            comp_rows.append({'a': target, 'b': other, 'sigma_r_m': lvl[0], 'sigma_b_deg': lvl[1],
                              'particles': base_P, 'mean_diff_m': c.mean_diff, 'ci95_low_m': c.low,
                              'ci95_high_m': c.high, 'n': c.n, 'p_value': c.p_value, 'wins_a': c.wins,
                              'verdict': c.verdict})
    write_csv(out_dir / 'comparisons.csv', ['a', 'b', 'sigma_r_m', 'sigma_b_deg', 'particles', 'mean_diff_m',
                                            'ci95_low_m', 'ci95_high_m', 'n', 'p_value', 'wins_a', 'verdict'],
              comp_rows)
    run_rows = [{'algorithm': r.algorithm, 'sigma_r_m': k[1], 'sigma_b_deg': k[2], 'particles': r.particles,
                 'run': r.run, 'steps': r.steps, 'rmse_m': r.rmse_m, 'heading_rmse_deg': r.heading_rmse_deg,
                 'final_error_m': r.final_error_m, 'wall_s': r.wall_s, 'cpu_s': r.cpu_s,
                 'mean_fading': r.mean_fading, 'resamples': r.resamples, 'failed': r.failed}
                for k, r in sorted(results.items())]
    write_csv(out_dir / 'runs.csv', list(run_rows[0]) if run_rows else ['algorithm'], run_rows)
    files += [out_dir / n for n in ('rmse_by_noise.csv', 'rmse_by_particles.csv', 'runtime.csv',
                                    'error_over_time.csv', 'comparisons.csv', 'runs.csv')]
    files += _paper_plots(out_dir, algorithms, sweep_algs, levels, noise_rows, part_rows, rt_rows, err_rows,
                          base_P, default_level)
    claims, md = _paper_summary(world, counts, noise_ids, sweep_ids, levels, algorithms, sweep_algs, by_alg,
                                noise_rows, part_rows, rt_rows, err_rows, comp_rows, results, rm, base_P,
                                default_level, quick, max_steps, time.perf_counter() - t_start, jobs, code,
                                planned, len(tasks))
    _atomic_write(out_dir / 'summary.md', md)
    _atomic_write(out_dir / 'SECTION.md', section_markdown(md, 'benchmarks/paper', files))
    files += [out_dir / 'summary.md', out_dir / 'SECTION.md']
    return {'files': files, 'rmse_by_noise': noise_rows, 'rmse_by_particles': part_rows, 'runtime': rt_rows,
            'comparisons': comp_rows, 'claims': claims, 'counts': counts, 'world': world.source,
            'wall_s': time.perf_counter() - t_start, 'runs_complete': len(noise_ids),
            'sweep_runs_complete': len(sweep_ids)}


def section_markdown(summary: str, rel_dir: str, files: Sequence[Path]) -> str:
    """The summary as a BENCHMARKS.md section: headings demoted two levels, figures linked from ``rel_dir``."""
    lines = []
    for line in summary.splitlines():
        lines.append('##' + line if line.startswith('#') else line)
    pngs = [Path(f).name for f in files if str(f).endswith('.png')]
    if pngs:
        lines += [''] + [f'![{p[:-4]}]({rel_dir}/{p})' for p in pngs]
    return '\n'.join(lines) + '\n'


def load_estimators(factory: FilterFactory | None) -> str:
    """Import the estimators in this process before any worker is forked, so that every task of a
    study runs the same code even while the files change on disk; returns its :func:`provenance`."""
    if factory is None:
        import stsoslam_offline.filters  # noqa: F401
        import stsoslam_offline.models.motion  # noqa: F401
        return provenance()
    return f'injected factory {getattr(factory, "__qualname__", factory)!s}'


def provenance() -> str:
    """Which estimator code produced a result: git HEAD and a hash of filters/ and models/ as loaded."""
    import hashlib
    import subprocess
    pkg = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for sub in ('filters', 'models'):
        for f in sorted((pkg / sub).glob('*.py')):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    try:
        head = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=pkg, capture_output=True, text=True,
                              timeout=10).stdout.strip() or 'unknown'
    except (OSError, subprocess.SubprocessError):
        head = 'unknown'
    return f'git HEAD {head}, filters+models sha256 {h.hexdigest()[:12]}'


# --------------------------------------------------------------------------- plots

def _paper_plots(out_dir: Path, algorithms: Sequence[str], sweep_algs: Sequence[str],
                 levels: Sequence[tuple[float, float]], noise_rows: list[dict], part_rows: list[dict],
                 rt_rows: list[dict], err_rows: list[dict], base_P: int,
                 default_level: tuple[float, float]) -> list[Path]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    paths = []
    # Fig. 8: error over time
    fig, ax = plt.subplots(figsize=(8, 4))
    for alg in algorithms:
        rows = [r for r in err_rows if r['algorithm'] == alg and r['particles'] == base_P]
        if rows:
            t = np.array([r['time_s'] for r in rows])
            m = np.array([r['error_mean_m'] for r in rows])
            ax.plot(t, m, label=LABELS.get(alg, alg), lw=1)
    ax.set_xlabel('time [s]')
    ax.set_ylabel('position error [m] (mean over runs)')
    ax.set_title(f'Fig. 8: position error, {base_P} particles, σr={default_level[0]} m, σb={default_level[1]}°')
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(out_dir / 'fig8_error_over_time.png')
    save_figure(fig, paths[-1])
    plt.close(fig)
    # Fig. 9: RMSE by noise level
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(algorithms), 1)
    x = np.arange(len(levels))
    for j, alg in enumerate(algorithms):
        rows = [next(r for r in noise_rows if r['algorithm'] == alg and (r['sigma_r_m'], r['sigma_b_deg']) == lvl)
                for lvl in levels]
        ax.bar(x + (j - (len(algorithms) - 1) / 2) * width, [r['rmse_mean_m'] for r in rows], width,
               yerr=[r['rmse_std_m'] for r in rows], capsize=3, label=LABELS.get(alg, alg))
    ax.set_xticks(x, [f'({lvl[0]} m, {lvl[1]}°)' for lvl in levels])
    ax.set_xlabel('observation noise (σr, σb)')
    ax.set_ylabel('RMSE eq. 37 [m] (mean ± std)')
    ax.set_title(f'Fig. 9: RMSE by noise level, {base_P} particles')
    ax.legend()
    ax.grid(alpha=0.3, axis='y')
    paths.append(out_dir / 'fig9_rmse_by_noise.png')
    save_figure(fig, paths[-1])
    plt.close(fig)
    # Fig. 10: RMSE by particles
    fig, ax = plt.subplots(figsize=(7, 4))
    for alg in sweep_algs:
        rows = [r for r in part_rows if r['algorithm'] == alg]
        ax.errorbar([r['particles'] for r in rows], [r['rmse_mean_m'] for r in rows],
                    yerr=[r['rmse_std_m'] for r in rows], marker='o', capsize=3, label=LABELS.get(alg, alg))
    ax.set_xlabel('particles')
    ax.set_ylabel('RMSE eq. 37 [m] (mean ± std)')
    ax.set_title(f'Fig. 10: RMSE by particle count, σr={default_level[0]} m, σb={default_level[1]}°')
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(out_dir / 'fig10_rmse_by_particles.png')
    save_figure(fig, paths[-1])
    plt.close(fig)
    # Fig. 11: STSOSLAM error over time by particles
    alg11 = 'stsoslam' if 'stsoslam' in sweep_algs else sweep_algs[0]
    fig, ax = plt.subplots(figsize=(8, 4))
    for P in sorted({r['particles'] for r in err_rows if r['algorithm'] == alg11}):
        rows = [r for r in err_rows if r['algorithm'] == alg11 and r['particles'] == P]
        ax.plot([r['time_s'] for r in rows], [r['error_mean_m'] for r in rows], lw=1, label=f'{P} particles')
    ax.set_xlabel('time [s]')
    ax.set_ylabel('position error [m] (mean over runs)')
    ax.set_title(f'Fig. 11: {LABELS.get(alg11, alg11)} position error by particle count')
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(out_dir / 'fig11_error_by_particles.png')
    save_figure(fig, paths[-1])
    plt.close(fig)
    # Fig. 12: runtime vs RMSE
    fig, ax = plt.subplots(figsize=(7, 4))
    for alg in sweep_algs:
        rows = [r for r in rt_rows if r['algorithm'] == alg]
        ax.plot([r['wall_s'] for r in rows], [r['rmse_mean_m'] for r in rows], marker='o', label=LABELS.get(alg, alg))
        for r in rows:
            ax.annotate(str(r['particles']), (r['wall_s'], r['rmse_mean_m']), fontsize=7,
                        textcoords='offset points', xytext=(3, 3))
    ax.set_xlabel('wall time per run [s]')
    ax.set_ylabel('RMSE eq. 37 [m] (mean)')
    ax.set_title('Fig. 12: runtime against accuracy (labels: particles)')
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(out_dir / 'fig12_runtime.png')
    save_figure(fig, paths[-1])
    plt.close(fig)
    return paths


# --------------------------------------------------------------------------- summary

def _equal_accuracy(rt_rows: list[dict], sweep_algs: Sequence[str]) -> tuple[float, dict[str, dict | None]]:
    """Target = the loosest of the algorithms' best mean RMSEs, so each reaches it; then for each
    algorithm the cheapest particle count whose mean RMSE is at or below the target."""
    best = {alg: min((r['rmse_mean_m'] for r in rt_rows if r['algorithm'] == alg and math.isfinite(r['rmse_mean_m'])),
                     default=float('nan')) for alg in sweep_algs}
    finite = [v for v in best.values() if math.isfinite(v)]
    target = max(finite) if finite else float('nan')
    pick: dict[str, dict | None] = {}
    for alg in sweep_algs:
        ok = [r for r in rt_rows if r['algorithm'] == alg and r['rmse_mean_m'] <= target]
        pick[alg] = min(ok, key=lambda r: r['wall_s']) if ok else None
    return target, pick


def _paper_summary(world: World, counts: dict, noise_ids: Sequence[int], sweep_ids: Sequence[int], levels,
                   algorithms, sweep_algs, by_alg, noise_rows, part_rows, rt_rows, err_rows, comp_rows, results, rm,
                   base_P, default_level, quick, max_steps, wall_s, jobs, code='',
                   planned: tuple[int, int] | None = None, num_tasks: int = 0) -> tuple[dict, str]:
    L = LABELS
    runs, sweep_runs = len(noise_ids), len(sweep_ids)
    planned = planned or (runs, sweep_runs)
    claims: dict[str, str] = {}
    md = ['# The paper\'s simulation study (Figs. 8-12), reproduced', '']
    md.append(f'- World: **{world.source}**' + (' — NOT the paper\'s map (example_webmap.mat was not found); '
                                              'numbers are not comparable with the paper.' if world.generated else ''))
    md.append(f"- Simulation: {counts.get('steps')} control steps of 0.025 s, "
              f"{counts.get('observation_updates')} observation updates (every 8th step), "
              f"{counts.get('landmarks_seen')} of {counts.get('landmarks')} landmarks ever seen, "
              f"{counts.get('laps')} laps" + (f' (truncated to the first {max_steps} steps)' if max_steps else '')
              + '. (Bailey\'s MATLAB code under Octave: 17,382 steps, 1,931 updates — its float timer observes '
                'every 9th step; `SimConfig(observe_timer="float")` reproduces both numbers exactly.)')
    md.append('- Settings: wheelbase 4 m, 3 m/s, range 40 m, FOV 180°, σV 0.3 m/s, σG 3°, known association, '
              'resampling when N_eff < 0.75 P; the proposal folds a step\'s observations in one after '
              'another (`filter.proposal_fold = sequential`, the paper\'s, and `filter.kernels = numpy`, '
              'the reference, both pinned by the study); '
              'estimate = weighted mean pose; RMSE = eq. 37 with the literal '
              'normalisation over every control step.')
    md.append(f'- Runs: **{runs}** paired Monte Carlo runs per noise level (the paper: 30), {sweep_runs} per '
              f'particle count; run i = `SeedSequence(i)` for the noise, the same filter seed for every '
              f'algorithm. {"QUICK MODE (CI smoke test): too few runs and steps for conclusions. " if quick else ""}'
              + (f'**Stopped at its deadline: {runs} of {planned[0]} planned runs per noise level and '
                 f'{sweep_runs} of {planned[1]} per particle count finished at every setting** '
                 f'({len(results)} of {num_tasks} estimator runs done; only whole runs are summarised). '
                 if (runs, sweep_runs) != tuple(planned) else '')
              + f'Wall time of the study: {wall_s / 60:.1f} min on {jobs} worker(s) of a shared 2-core machine.')
    md.append(f'- Code: {code} (estimators loaded once at the start of the study).')
    failed = [r for r in results.values() if r.failed]
    if failed:
        md.append(f'- **{len(failed)} of {len(results)} estimator runs failed** (excluded from means; paired '
                  f'CIs use runs where both succeeded). First: {failed[0].algorithm} P={failed[0].particles} '
                  f'run {failed[0].run}: {failed[0].failed}')
    md += ['', '## Fig. 9 — RMSE at four observation-noise levels, 20 particles', '',
           '| (σr, σb) | ' + ' | '.join(L.get(a, a) for a in algorithms) + ' |',
           '|---|' + '---|' * len(algorithms)]
    for lvl in levels:
        cells = []
        for alg in algorithms:
            r = next(r for r in noise_rows if r['algorithm'] == alg and (r['sigma_r_m'], r['sigma_b_deg']) == lvl)
            cells.append(f"{r['rmse_mean_m']:.3f} ± {r['rmse_std_m']:.3f} (CI {r['ci95_low_m']:.3f}–{r['ci95_high_m']:.3f})")
        md.append(f'| ({lvl[0]} m, {lvl[1]}°) | ' + ' | '.join(cells) + ' |')
    md += ['', 'Mean ± std over runs [m], 95 % t CI of the mean. Paired differences (STSOSLAM − other, '
           'negative = STSOSLAM better; 95 % CI, p, runs STSOSLAM won):', '']
    lowest_all = True
    any_comp = False
    for c in comp_rows:
        any_comp = True
        md.append(f"- ({c['sigma_r_m']} m, {c['sigma_b_deg']}°) vs {L.get(c['b'], c['b'])}: "
                  f"{c['mean_diff_m']:+.3f} m [{c['ci95_low_m']:+.3f}, {c['ci95_high_m']:+.3f}], p={c['p_value']:.3g}, "
                  f"wins {c['wins_a']}/{c['n']} → **{c['verdict']}**")
        lowest_all &= c['verdict'] == 'lower'
    lam = [r.mean_fading for r in results.values() if r.algorithm == 'stsoslam' and not r.failed]
    if lam:
        md += ['', f'STSOSLAM\'s fading factor λ averaged {np.mean(lam):.2f} over its observation updates '
                   f'(range of run means {np.min(lam):.2f}–{np.max(lam):.2f}; λ_max = 10, '
                   f'stf_alpha = {FilterConfig().stf_alpha}); the noise model is matched here, where a '
                   'strong tracking filter should stay near 1 (ALGORITHM §3).']
    if any_comp:
        claims['fig9_stsoslam_lowest_at_every_level'] = 'holds' if lowest_all else 'not shown'
        md += ['', f"**Claim (Fig. 9): STSOSLAM has the lowest RMSE at every noise level — "
                   f"{'HOLDS' if lowest_all else 'NOT SHOWN'}** "
                   f"({'every paired CI lies below 0' if lowest_all else 'at least one paired CI does not lie entirely below 0'})."]
        std_low = all(
            next(r for r in noise_rows if r['algorithm'] == 'stsoslam' and (r['sigma_r_m'], r['sigma_b_deg']) == lvl)['rmse_std_m']
            < min(r['rmse_std_m'] for r in noise_rows if r['algorithm'] != 'stsoslam'
                   and (r['sigma_r_m'], r['sigma_b_deg']) == lvl)
            for lvl in levels) if 'stsoslam' in algorithms else False
        claims['fig9_stsoslam_smallest_std'] = 'holds (descriptive)' if std_low else 'does not hold (descriptive)'
        md.append(f"**Claim: STSOSLAM's RMSE std is the smallest at every level — "
                  f"{'holds' if std_low else 'does not hold'}** (sample stds only, no test).")
    # Fig. 10
    md += ['', f'## Figs. 10–11 — RMSE against particle count, (σr, σb) = ({default_level[0]} m, {default_level[1]}°)', '',
           '| particles | ' + ' | '.join(L.get(a, a) for a in sweep_algs) + ' |', '|---|' + '---|' * len(sweep_algs)]
    all_P = sorted({P for ps in by_alg.values() for P in ps})
    for P in all_P:
        cells = []
        for alg in sweep_algs:
            r = next((r for r in part_rows if r['algorithm'] == alg and r['particles'] == P), None)
            cells.append(f"{r['rmse_mean_m']:.3f} ± {r['rmse_std_m']:.3f}" if r else '—')
        md.append(f'| {P} | ' + ' | '.join(cells) + ' |')
    alg10 = 'stsoslam' if 'stsoslam' in sweep_algs else sweep_algs[0]
    sweep_P = by_alg[alg10]
    if len(sweep_P) >= 3:
        lo, hi = min(sweep_P), max(sweep_P)
        mid = 40 if 40 in sweep_P and lo < 40 < hi else sweep_P[len(sweep_P) // 2]
        a = paired_ci(rm(alg10, default_level, lo, sweep_ids), rm(alg10, default_level, mid, sweep_ids))
        b = paired_ci(rm(alg10, default_level, mid, sweep_ids), rm(alg10, default_level, hi, sweep_ids))
        slope_a = a.mean_diff / (mid - lo)
        slope_b = b.mean_diff / (hi - mid)
        knee = a.verdict == 'higher' and slope_b < slope_a
        claims['fig10_knee_near_40'] = 'holds' if knee else 'not shown'
        md += ['', f'{L.get(alg10, alg10)} paired RMSE drop {lo}→{mid} particles: {_ci_text(a)}; '
                   f'{mid}→{hi}: {_ci_text(b)}; i.e. {slope_a * 1000:.1f} mm vs {slope_b * 1000:.1f} mm per added particle.',
               '', f"**Claim (Fig. 10): RMSE falls steeply up to ~40 particles, then flattens — "
                   f"{'HOLDS' if knee else 'NOT SHOWN'}** (needs a significant drop {lo}→{mid} and a smaller per-particle "
                   f"drop {mid}→{hi})."]
    # Fig. 12
    target, pick = _equal_accuracy(rt_rows, sweep_algs)
    md += ['', '## Fig. 12 — runtime at equal accuracy', '',
           '| algorithm | particles | wall s / run | CPU s / run | mean RMSE [m] |', '|---|---|---|---|---|']
    for r in rt_rows:
        md.append(f"| {L.get(r['algorithm'], r['algorithm'])} | {r['particles']} | {r['wall_s']:.2f} | "
                  f"{r['cpu_s']:.2f} | {r['rmse_mean_m']:.3f} |")
    if math.isfinite(target) and len(sweep_algs) > 1:
        md += ['', f'Equal accuracy target = {target:.3f} m (the loosest of the algorithms\' best mean RMSEs); '
                   'cheapest configuration reaching it:']
        for alg, r in pick.items():
            md.append(f"- {L.get(alg, alg)}: " + (f"{r['particles']} particles, {r['wall_s']:.2f} s, RMSE {r['rmse_mean_m']:.3f} m"
                                                  if r else 'never reaches it'))
        if 'stsoslam' in pick and pick['stsoslam'] is not None:
            others = [r for a, r in pick.items() if a != 'stsoslam' and r is not None]
            fastest = all(pick['stsoslam']['wall_s'] < r['wall_s'] for r in others)
            claims['fig12_stsoslam_fastest_at_equal_accuracy'] = 'holds (descriptive)' if fastest else 'does not hold (descriptive)'
            md.append(f"\n**Claim (Fig. 12): at equal accuracy STSOSLAM needs the least runtime — "
                      f"{'holds' if fastest else 'does not hold'}** (means of {sweep_runs} runs; wall time on a shared "
                      f"machine, CPU time beside it).")
    # Fig. 8
    md += ['', '## Fig. 8 — position error over time', '']
    for alg in algorithms:
        rows = [r for r in err_rows if r['algorithm'] == alg and r['particles'] == base_P]
        if rows:
            m = np.array([r['error_mean_m'] for r in rows])
            n3 = max(len(m) // 3, 1)
            md.append(f'- {L.get(alg, alg)}: mean error first third {m[:n3].mean():.3f} m, last third '
                      f'{m[-n3:].mean():.3f} m, at the end {m[-1]:.3f} m, max {m.max():.3f} m.')
    md += ['', 'The paper\'s Fig. 8 shows errors growing with mileage, STSOSLAM\'s least; see '
           '`fig8_error_over_time.png` and the paired tests above for whether that ordering is significant.', '',
           'Files: rmse_by_noise.csv, rmse_by_particles.csv, runtime.csv, error_over_time.csv, comparisons.csv, '
           'runs.csv, fig8–fig12 PNGs.']
    return claims, '\n'.join(md) + '\n'


def recheck_runs(runs_csv: Path, runs: Sequence[int] = (0,), jobs: int = 2, data_dir: Path | None = None,
                 progress: Callable[[str], None] | None = None) -> list[dict]:
    """Recompute a subset of a committed study's runs with the current code and compare.

    For every (algorithm, σr, σb, particles) setting of ``runs.csv`` (as written by
    :func:`run_paper_bench`), the runs ``runs`` are simulated and filtered again; each row gives the
    committed and recomputed RMSE, their relative difference and whether the resampling count is
    the same. A change that only moves the last bits of the arithmetic keeps every RMSE to the
    CSV's 6 significant digits unless it flips a resampling decision somewhere in the run.

    Args:
        runs_csv: a study's ``runs.csv``.
        runs: run indices to recompute.
        jobs: worker processes.
        data_dir: ``shared/data`` (the webmap).
    Returns:
        One dict per recomputed run: algorithm, sigma_r_m, sigma_b_deg, particles, run,
        rmse_committed_m, rmse_now_m, rel_diff, resamples_committed, resamples_now.
    """
    load_estimators(None)
    with open(runs_csv, newline='') as fh:
        committed = [r for r in csv.DictReader(fh) if int(r['run']) in set(runs)]
    world = default_world(data_dir)
    tasks = []
    for r in committed:
        sr, sb, P, i = float(r['sigma_r_m']), float(r['sigma_b_deg']), int(r['particles']), int(r['run'])
        steps = int(r['steps'])
        sim = paper_config(sr, sb, max_steps=None if steps >= 17_000 else steps)
        tasks.append(Task(world, sim, i, r['algorithm'], P, key=(r['algorithm'], sr, sb, P, i)))
    results, _ = run_tasks(tasks, jobs=jobs, progress=progress)
    out = []
    for r in committed:
        key = (r['algorithm'], float(r['sigma_r_m']), float(r['sigma_b_deg']), int(r['particles']), int(r['run']))
        now = results[key]
        old = float(r['rmse_m'])
        out.append({'algorithm': key[0], 'sigma_r_m': key[1], 'sigma_b_deg': key[2], 'particles': key[3],
                    'run': key[4], 'rmse_committed_m': old, 'rmse_now_m': now.rmse_m,
                    'rel_diff': abs(now.rmse_m - old) / old, 'resamples_committed': int(r['resamples']),
                    'resamples_now': now.resamples})
    return out
