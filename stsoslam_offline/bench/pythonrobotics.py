"""PythonRobotics' FastSLAM 2.0 and ours, side by side on PythonRobotics' own toy scenario.

PythonRobotics (A. Sakai, ``SLAM/FastSLAM2/fast_slam2.py``) is not part of this package and is not
vendored: pass the path of a copy of that file. Without it the comparison is skipped (the tests
skip, :func:`side_by_side` raises ``FileNotFoundError``).

What runs: the script's own simulation (``calc_input`` / ``observation``: 8 RFID landmarks,
DT = 0.1 s, 50 s, unicycle (v, ω), range-bearing sightings within 20 m, ids known) is driven
exactly as its ``main`` does, with its global ``np.random`` seeded and the animation off. Its
filter step (``fast_slam2`` + ``calc_final_state``) is timed, and the controls and sightings it
received are recorded. Our FastSLAM 2.0 (``filters.FastSLAM2``, known association) then runs on the
same recorded stream with the same unicycle motion model and the same filter noise (its
``R`` on (v, ω) is our motion Q, its ``Q`` on (range, bearing) our observation R), the same particle
count and resampling threshold (N_eff < P / 1.5); ``step`` + ``estimate`` are timed.

Not the same algorithm in every detail: PythonRobotics' particles sample the motion with noise
and keep a fixed proposal covariance (never propagated), and its weights are linear; ours
propagates the EKF proposal covariance (eqs. 14–16) and keeps log weights. The cost figures
compare the work each implementation does per particle per sighting, all step costs included.

Command line (prints, being a bench script)::

    python -m stsoslam_offline.bench.pythonrobotics PATH/fast_slam2.py [-o DIR] [--particles 100 20]
        [--algorithms fastslam2 stsoslam] [--folds sequential stacked] [--kernels numpy numba]
"""
from __future__ import annotations

import importlib.util
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
_TWO_PI = 2.0 * np.pi


def _wrap(a):
    return (a + np.pi) % _TWO_PI - np.pi


@dataclass(frozen=True)
class UnicycleModel:
    """PythonRobotics' motion model: x' = x + dt cos θ v, y' = y + dt sin θ v, θ' = θ + dt ω,
    u = (v [m/s], ω [rad/s]), noise on (v, ω) with std (``sigma_v``, ``sigma_w``)."""
    sigma_v: float
    sigma_w: float
    noise_dim: int = 2

    def f(self, x: F64, u: F64, v: F64 | None, dt: float) -> F64:
        V = u[0] if v is None else u[0] + v[..., 0]
        W = u[1] if v is None else u[1] + v[..., 1]
        out = np.empty(np.broadcast_shapes(x.shape[:-1], np.shape(V)) + (3,))
        out[..., 0] = x[..., 0] + dt * np.cos(x[..., 2]) * V
        out[..., 1] = x[..., 1] + dt * np.sin(x[..., 2]) * V
        out[..., 2] = _wrap(x[..., 2] + dt * W)
        return out

    def Q(self, u: F64, dt: float) -> F64:
        return np.diag([self.sigma_v ** 2, self.sigma_w ** 2])

    def Q_sqrt(self, u: F64, dt: float) -> F64:
        return np.diag([self.sigma_v, self.sigma_w])

    def Q_diag(self, u: F64, dt: float) -> F64:
        return np.array([self.sigma_v ** 2, self.sigma_w ** 2])

    def f_shear(self, x: F64, u: F64, dt: float) -> tuple[F64, F64, F64]:
        """``f`` at zero noise, the heading column w of ∂f/∂x (∂f/∂x = I + w e₂ᵀ) and ∂f/∂v, in one
        pass (the values of ``f``, ``jac_state`` and ``jac_noise``)."""
        c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
        P = x.shape[0]
        out = np.empty((P, 3))
        out[:, 0] = x[:, 0] + dt * c * u[0]
        out[:, 1] = x[:, 1] + dt * s * u[0]
        out[:, 2] = _wrap(x[:, 2] + dt * u[1])
        w = np.zeros((P, 3))
        w[:, 0] = -dt * s * u[0]
        w[:, 1] = dt * c * u[0]
        Fv = np.zeros((P, 3, 2))
        Fv[:, 0, 0] = dt * c
        Fv[:, 1, 0] = dt * s
        Fv[:, 2, 1] = dt
        return out, w, Fv

    def jac_state(self, x: F64, u: F64, dt: float) -> F64:
        J = np.zeros(x.shape[:-1] + (3, 3))
        J[..., 0, 0] = J[..., 1, 1] = J[..., 2, 2] = 1.0
        J[..., 0, 2] = -dt * np.sin(x[..., 2]) * u[0]
        J[..., 1, 2] = dt * np.cos(x[..., 2]) * u[0]
        return J

    def jac_noise(self, x: F64, u: F64, dt: float) -> F64:
        J = np.zeros(x.shape[:-1] + (3, 2))
        J[..., 0, 0] = dt * np.cos(x[..., 2])
        J[..., 1, 0] = dt * np.sin(x[..., 2])
        J[..., 2, 1] = dt
        return J


def load_pythonrobotics(path: str | Path):
    """Import PythonRobotics' ``fast_slam2.py`` from ``path`` as a private module (animation off)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f'{p}: PythonRobotics fast_slam2.py not found')
    spec = importlib.util.spec_from_file_location('_pythonrobotics_fast_slam2', p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.show_animation = False
    return mod


def run_pythonrobotics(mod, particles: int, seed: int, sim_time: float | None = None) -> dict:
    """Drive the script as its ``main`` does (no plotting); time its filter step.

    Returns:
        dict with steps, sightings, cpu_s / wall_s of ``fast_slam2`` + ``calc_final_state``, the
        recorded controls ``ud`` (T, 2), sightings (list of (m, 3) arrays: range, bearing, id),
        true poses (T + 1, 3) and its estimates (T + 1, 3).
    """
    mod.N_PARTICLE = particles
    mod.NTH = particles / 1.5
    if sim_time is not None:
        mod.SIM_TIME = float(sim_time)
    np.random.seed(seed)
    RFID = np.array([[10.0, -2.0], [15.0, 10.0], [15.0, 15.0], [10.0, 20.0],
                     [3.0, 15.0], [-5.0, 20.0], [-5.0, 5.0], [-10.0, 15.0]])
    old_api = isinstance(mod.calc_input(0.0), np.matrix)      # the np.matrix era of the script
    col = (lambda a: np.matrix(a)) if old_api else (lambda a: a)
    xTrue = col(np.zeros((mod.STATE_SIZE, 1)))
    xDR = col(np.zeros((mod.STATE_SIZE, 1)))
    parts = [mod.Particle(RFID.shape[0]) for _ in range(particles)]
    t = 0.0
    cpu = wall = 0.0
    uds, zs, truth, est = [], [], [np.zeros(3)], [np.zeros(3)]
    while mod.SIM_TIME >= t:
        t += mod.DT
        u = mod.calc_input(t)
        xTrue, z, xDR, ud = mod.observation(xTrue, xDR, u, RFID)
        c0, w0 = time.process_time(), time.perf_counter()
        parts = mod.fast_slam2(parts, ud, z)
        xEst = mod.calc_final_state(parts)
        cpu += time.process_time() - c0
        wall += time.perf_counter() - w0
        uds.append(np.asarray(ud, float).ravel().copy())
        zs.append(np.asarray(z, float).reshape(-1, 3).copy() if old_api
                  else np.asarray(z, float).T.copy())          # (m, 3): range, bearing, id
        truth.append(np.asarray(xTrue, float).ravel().copy())
        est.append(np.asarray(xEst, float).ravel().copy())
    return {'steps': len(uds), 'sightings': int(sum(z.shape[0] for z in zs)), 'cpu_s': cpu,
            'wall_s': wall, 'ud': np.array(uds), 'z': zs, 'truth': np.array(truth),
            'estimates': np.array(est), 'dt': float(mod.DT), 'R_filter': np.array(mod.R, float),
            'Q_filter': np.array(mod.Q, float)}


def run_ours(stream: dict, particles: int, seed: int, algorithm: str = 'fastslam2',
             proposal_fold: str = 'sequential', kernels: str = 'numpy') -> dict:
    """Our estimator on the recorded stream (known association); ``step`` + ``estimate`` timed.

    ``proposal_fold``: ``filter.proposal_fold`` ('sequential' or 'stacked'); ``kernels``:
    ``filter.kernels`` ('numpy' or 'numba'; a compiled kernel's first call in a fresh cache
    compiles it — ``warm_kernels`` runs a short stream first so the timed run is warm).

    Returns:
        cpu_s, wall_s, estimates (T + 1, 3), poses (T + 1, P, 3) of every particle, resampled
        (T,) bool per step."""
    from stsoslam_offline.config import Association, FilterConfig
    from stsoslam_offline.filters import make_filter
    from stsoslam_offline.types import ControlInput, LandmarkObservations
    dt = stream['dt']
    Rf = stream['R_filter']            # PythonRobotics' motion noise (v, ω), its name R
    Qf = stream['Q_filter']            # PythonRobotics' observation noise (r, b), its name Q
    motion = UnicycleModel(math.sqrt(Rf[0, 0]), math.sqrt(Rf[1, 1]))
    f = make_filter(FilterConfig(algorithm=algorithm, num_particles=particles, seed=seed,
                                 association=Association.KNOWN, resample_ess_ratio=1.0 / 1.5,
                                 proposal_fold=proposal_fold, kernels=kernels),
                    motion)
    rng = np.random.default_rng(seed)
    steps = []
    for k, (u, z) in enumerate(zip(stream['ud'], stream['z'])):
        m = z.shape[0]
        obs = LandmarkObservations.points((k + 1) * dt, z[:, :2].copy(), np.broadcast_to(Qf, (m, 2, 2)).copy(),
                                          z[:, 2].astype(np.int64))
        steps.append((ControlInput(u.copy(), dt), obs))
    state = f.initial_state(particles, np.zeros(3))
    est = [f.estimate(state)]
    poses = [state.poses]
    resampled = []
    c0, w0 = time.process_time(), time.perf_counter()
    for u, obs in steps:
        state, info = f.step(state, u, obs, rng)
        est.append(f.estimate(state))
        poses.append(state.poses)
        resampled.append(info.resampled)
    return {'cpu_s': time.process_time() - c0, 'wall_s': time.perf_counter() - w0, 'estimates': np.array(est),
            'poses': np.array(poses), 'resampled': np.array(resampled, bool)}


def warm_kernels(stream: dict, algorithms: Sequence[str], folds: Sequence[str], particles: int = 4,
                 steps: int = 20) -> float:
    """Run each (algorithm, fold) with ``kernels='numba'`` on the first ``steps`` steps so every
    kernel is compiled (or loaded from numba's cache) before anything is timed.

    Returns:
        the wall time it took [s] (with a fresh ``NUMBA_CACHE_DIR``: the first-run compile time)."""
    short = {**stream, 'ud': stream['ud'][:steps], 'z': stream['z'][:steps]}
    w0 = time.perf_counter()
    for a in algorithms:
        for fold in folds:
            run_ours(short, particles, 0, a, fold, 'numba')
    return time.perf_counter() - w0


def _pos_rmse(truth: F64, est: F64) -> float:
    return float(np.sqrt(np.mean(np.sum((truth[:, :2] - est[:, :2]) ** 2, axis=1))))


_OURS = {'fastslam1': 'FastSLAM 1.0', 'fastslam2': 'FastSLAM 2.0', 'cdfastslam': 'CDFastSLAM',
         'stsoslam': 'STSOSLAM'}


def side_by_side(source: str | Path, particles: Sequence[int] = (100, 20), seed: int = 0,
                 sim_time: float | None = None, algorithms: Sequence[str] = ('fastslam2',),
                 folds: Sequence[str] = ('sequential',), kernels: Sequence[str] = ('numpy',),
                 timings: dict | None = None) -> list[dict]:
    """Both implementations on PythonRobotics' scenario, per particle count.

    ``sim_time`` shortens the script's 50 s scenario (tests). ``algorithms``: which of our
    estimators run on the recorded stream (each its own row, ``stsoslam-offline <name>``).
    ``folds``: ``filter.proposal_fold`` values; with more than one, each estimator has a row per
    fold (``stsoslam-offline <name> [<fold>]``), run back to back. ``kernels``: ``filter.kernels``
    values, likewise (``[<fold>, <kernels>]`` or ``[<kernels>]``); with 'numba' every kernel is
    compiled / loaded from numba's cache first (``warm_kernels``, not timed), and its wall time is
    put in ``timings['numba_warmup_s']`` when ``timings`` is given.

    Returns:
        one row per (implementation, particle count): implementation, particles, steps, sightings,
        cpu_s, wall_s, us_per_particle_sighting, us_per_particle_step, pos_rmse_m.
    Raises:
        FileNotFoundError: ``source`` is absent.
    """
    mod = load_pythonrobotics(source)
    rows = []
    warm = None

    def label(a, fold, k):
        tags = ([fold] if len(folds) > 1 else []) + ([k] if len(kernels) > 1 else [])
        return f'stsoslam-offline {_OURS.get(a, a)}' + (f" [{', '.join(tags)}]" if tags else '')

    for P in particles:
        pr = run_pythonrobotics(mod, P, seed, sim_time)
        if 'numba' in kernels and warm is None:
            warm = warm_kernels(pr, algorithms, folds)
            if timings is not None:
                timings['numba_warmup_s'] = warm
        runs = [('PythonRobotics FastSLAM 2.0', pr)]
        runs += [(label(a, fold, k), run_ours(pr, P, seed, a, fold, k))
                 for a in algorithms for fold in folds for k in kernels]
        for name, r in runs:
            rows.append({'implementation': name, 'particles': P, 'steps': pr['steps'],
                         'sightings': pr['sightings'], 'cpu_s': r['cpu_s'], 'wall_s': r['wall_s'],
                         'us_per_particle_sighting': 1e6 * r['cpu_s'] / (P * pr['sightings']),
                         'us_per_particle_step': 1e6 * r['cpu_s'] / (P * pr['steps']),
                         'pos_rmse_m': _pos_rmse(pr['truth'], r['estimates'])})
    return rows


COLUMNS = ['implementation', 'particles', 'steps', 'sightings', 'cpu_s', 'wall_s',
           'us_per_particle_sighting', 'us_per_particle_step', 'pos_rmse_m']


def main(argv: list[str] | None = None) -> int:
    import argparse
    import csv
    import os
    import tempfile
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.pythonrobotics')
    ap.add_argument('source', help="path of PythonRobotics' SLAM/FastSLAM2/fast_slam2.py")
    ap.add_argument('-o', '--out-dir')
    ap.add_argument('--particles', type=int, nargs='+', default=[100, 20])
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--algorithms', nargs='+', default=['fastslam2'], help='our estimators to run')
    ap.add_argument('--folds', nargs='+', default=['sequential'], choices=['sequential', 'stacked'],
                    help='filter.proposal_fold values to run (a row each)')
    ap.add_argument('--kernels', nargs='+', default=['numpy'], choices=['numpy', 'numba'],
                    help='filter.kernels values to run (a row each; numba is warmed up untimed first)')
    a = ap.parse_args(argv)
    timings: dict = {}
    rows = side_by_side(a.source, a.particles, a.seed, algorithms=a.algorithms, folds=a.folds,
                        kernels=a.kernels, timings=timings)
    for r in rows:
        print(r)
    if timings:
        print(f"numba kernels compiled / loaded before timing: {timings['numba_warmup_s']:.2f} s wall "
              f"(NUMBA_CACHE_DIR={os.environ.get('NUMBA_CACHE_DIR', '(default)')})")
    if a.out_dir:
        out = Path(a.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=out, suffix='.tmp')
        with os.fdopen(fd, 'w', newline='') as fh:
            w = csv.DictWriter(fh, COLUMNS)
            w.writeheader()
            for r in rows:
                w.writerow({k: (f'{v:.6g}' if isinstance(v, float) else v) for k, v in r.items()})
        os.replace(tmp, out / 'pythonrobotics.csv')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
