"""Per-step cost of the four estimators: predict-only steps and observation steps, vs particles.

Runs one simulated ACFR run (the webmap from ``shared/data`` when present, else the generated
world), feeding every estimator the same controls and sightings with known association, and
times each ``step`` call (plus ``estimate``, as a user calls both) with ``time.perf_counter`` and
``time.process_time``. The machine is shared, so CPU time is reported beside wall time.
Writes ``filter_steps.csv`` and ``SECTION.md`` under ``out_dir`` (atomically).
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from stsoslam_offline.config import Association, FilterConfig, MotionConfig
from stsoslam_offline.filters import FILTERS, make_filter
from stsoslam_offline.models.motion import make_motion_model

COLUMNS = ['algorithm', 'particles', 'steps', 'predict_steps', 'observation_steps', 'sightings',
           'wall_s', 'cpu_s', 'predict_us_wall', 'predict_us_cpu', 'observe_ms_wall', 'observe_ms_cpu',
           'rmse_m']


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix='.tmp')
    try:
        with os.fdopen(fd, 'w') as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def time_run(sim, algorithm: str, particles: int, seed: int = 0, **filter_changes) -> dict:
    """Time one estimator over a ``simulation.acfr.SimRun``; returns one CSV row as a dict."""
    cfg = sim.config
    fcfg = FilterConfig(algorithm=algorithm, num_particles=particles, seed=seed,
                        association=Association.KNOWN, resample_ess_ratio=0.75, **filter_changes)
    f = make_filter(fcfg, make_motion_model(MotionConfig(model='car', wheelbase_m=cfg.wheelbase_m,
                                                         sigma_v_mps=cfg.sigma_v_mps,
                                                         sigma_g_deg=cfg.sigma_g_deg)))
    steps = list(sim.steps())
    rng = np.random.default_rng(seed)
    state = f.initial_state(particles, sim.true_poses[0].copy())
    est = np.empty((len(steps) + 1, 3))
    est[0] = f.estimate(state)
    tw = {True: 0.0, False: 0.0}
    tc = {True: 0.0, False: 0.0}
    n = {True: 0, False: 0}
    perf, proc = time.perf_counter, time.process_time
    for t, (u, obs) in enumerate(steps):
        w0, c0 = perf(), proc()
        state, _ = f.step(state, u, obs, rng)
        est[t + 1] = f.estimate(state)
        w1, c1 = perf(), proc()
        k = obs.count > 0
        tw[k] += w1 - w0
        tc[k] += c1 - c0
        n[k] += 1
    err = est[:, :2] - sim.true_poses[:, :2]
    rmse = float(np.sqrt(np.sum(err ** 2) / max(len(est) - 2, 1)))      # eq. 37's normalisation
    return {'algorithm': algorithm, 'particles': particles, 'steps': len(steps),
            'predict_steps': n[False], 'observation_steps': n[True], 'sightings': int(sim.obs_z.shape[0]),
            'wall_s': tw[True] + tw[False], 'cpu_s': tc[True] + tc[False],
            'predict_us_wall': 1e6 * tw[False] / max(n[False], 1),
            'predict_us_cpu': 1e6 * tc[False] / max(n[False], 1),
            'observe_ms_wall': 1e3 * tw[True] / max(n[True], 1),
            'observe_ms_cpu': 1e3 * tc[True] / max(n[True], 1), 'rmse_m': rmse}


def run_filter_steps_bench(out_dir: Path, algorithms: Sequence[str] | None = None,
                           particles: Sequence[int] = (10, 20, 40, 80), data_dir: Path | None = None,
                           max_steps: int | None = None, seed: int = 0) -> list[dict]:
    """Time every estimator at every particle count on one simulated run; write CSV + SECTION.md."""
    from stsoslam_offline.simulation.acfr import default_world, paper_config, simulate
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    algs = list(algorithms) if algorithms is not None else list(FILTERS)
    world = default_world(data_dir)
    sim = simulate(world, paper_config(max_steps=max_steps), seed)
    load0 = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
    rows = [time_run(sim, a, P, seed) for a in algs for P in particles]
    load1 = os.getloadavg()[0] if hasattr(os, 'getloadavg') else float('nan')
    lines = [','.join(COLUMNS)]
    for r in rows:
        lines.append(','.join(f'{r[c]:.6g}' if isinstance(r[c], float) else str(r[c]) for c in COLUMNS))
    _atomic_write(out_dir / 'filter_steps.csv', '\n'.join(lines) + '\n')
    md = [f'### Filter step cost (`stsoslam_offline/bench/filter_steps.py`)', '',
          f'One simulated run of {world.source.split(" (")[0]}: {rows[0]["steps"]} control steps, '
          f'{rows[0]["observation_steps"]} observation steps, {rows[0]["sightings"]} sightings, known '
          'association; each `step` + `estimate` call timed. Wall and CPU time (shared 2-core machine; '
          f'1-minute load average {load0:.1f} at the start, {load1:.1f} at the end — with the machine '
          'shared, CPU time is the comparable figure).',
          '', '| algorithm | particles | total wall [s] | total CPU [s] | predict-only step [µs] (CPU) '
          '| observation step [ms] (CPU) | RMSE [m] |', '|---|---|---|---|---|---|---|']
    for r in rows:
        md.append(f'| {r["algorithm"]} | {r["particles"]} | {r["wall_s"]:.2f} | {r["cpu_s"]:.2f} | '
                  f'{r["predict_us_wall"]:.0f} ({r["predict_us_cpu"]:.0f}) | '
                  f'{r["observe_ms_wall"]:.2f} ({r["observe_ms_cpu"]:.2f}) | {r["rmse_m"]:.2f} |')
    md += ['', 'CDFastSLAM and STSOSLAM defer the prediction between observation steps (one DD step '
           'over the composed motion at the next observation step, `filter.compose_max_steps`); '
           'FastSLAM 2.0 likewise propagates only the mean and forms its EKF covariance over the deferred '
           'steps at the next observation step; FastSLAM 1.0 samples every step. '
           'RMSE here is one run with one seed: not an accuracy comparison.', '']
    _atomic_write(out_dir / 'SECTION.md', '\n'.join(md))
    return rows
