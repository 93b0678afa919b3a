"""Record the filter's inputs on a real log once, then replay them through ``filter.step`` alone.

The filter hot path (association, proposal, landmark updates) is what a speed change touches;
timing it inside the whole ``map`` run mixes it with reading, ICP and extraction, and checking
that a change leaves the results identical needs the same inputs every time. So:

1. ``record_inputs(log, out_npz, cfg)`` runs ``pipeline.run_slam`` once on the log (by default the
   default config: ICP odometry, loop closure off) with the estimator wrapped, so each
   ``step`` call's control ``u``, ``dt`` and ``LandmarkObservations`` are saved to an ``.npz``
   (flat arrays with per-step offsets), together with the effective filter and motion config and
   the pipeline's best-particle trajectory.
2. ``replay(npz, ...)`` rebuilds the estimator from the recorded config and feeds it the recorded
   steps with ``np.random.default_rng(seed)`` (the pipeline's own generator; nothing else draws
   from it with loop closure off), timing every ``step`` (wall and CPU) and, optionally, the main
   stages (association, proposal, landmark updates, life cycle, prediction, STF) by wrapping them.
   It returns per-step particle poses and log weights and the final best-particle map, which
   ``compare`` checks against a reference replay (bitwise, or max |Δ|).

Command line (prints, being a bench script)::

    python -m stsoslam_offline.bench.replay record  BAG /tmp/intel_inputs.npz
    python -m stsoslam_offline.bench.replay run     /tmp/intel_inputs.npz /tmp/out.npz [--stages]
    python -m stsoslam_offline.bench.replay compare /tmp/ref.npz /tmp/out.npz
    python -m stsoslam_offline.bench.replay bench   /tmp/intel_inputs.npz benchmarks/filters --before COMMIT
    python -m stsoslam_offline.bench.replay acfr    /tmp/acfr.npz    # known-association outputs
    python -m stsoslam_offline.bench.replay fold-agreement /tmp/intel_inputs.npz [--max-steps N]
"""
from __future__ import annotations

import dataclasses
import enum
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from stsoslam_offline.config import FilterConfig, MotionConfig, SlamConfig, load_config
from stsoslam_offline.types import ControlInput, LandmarkObservations


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (tuple, list)):
        return [_jsonable(o) for o in obj]
    return obj


def _cfg_json(section) -> str:
    return json.dumps({f.name: _jsonable(getattr(section, f.name)) for f in dataclasses.fields(section)})


def _cfg_from_json(cls, text: str):
    """The config section recorded as JSON; fields this code's ``cls`` does not have (a recording
    made with a newer config) are left out, so older code can replay the same inputs."""
    d = json.loads(text)
    types = {f.name: f.type for f in dataclasses.fields(cls)}
    out = {}
    defaults = cls()
    for k, v in d.items():
        if k not in types:
            continue
        cur = getattr(defaults, k)
        if isinstance(cur, enum.Enum):
            v = type(cur)(v)
        elif isinstance(cur, tuple):
            v = tuple(v)
        out[k] = v
    del types
    return cls(**out)


def _atomic_savez(path: Path, **arrays) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix='.tmp.npz')
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class _Recorder:
    """Wraps an estimator; records each ``step``'s inputs, delegates everything."""

    def __init__(self, inner) -> None:
        self._inner = inner
        self.steps: list[tuple[np.ndarray, float, LandmarkObservations]] = []
        self.initial: tuple | None = None

    def initial_state(self, num_particles, pose=None):
        self.initial = (int(num_particles), None if pose is None else np.asarray(pose, float).copy())
        return self._inner.initial_state(num_particles, pose)

    def step(self, state, u, obs, rng):
        self.steps.append((np.asarray(u.u, float).copy(), float(u.dt), obs))
        return self._inner.step(state, u, obs, rng)

    def __getattr__(self, name):
        return getattr(self._inner, name)


def record_inputs(log_path: Path, out_npz: Path, cfg: SlamConfig | None = None) -> dict:
    """Run the pipeline on ``log_path`` once and save every filter step's inputs to ``out_npz``.

    Args:
        log_path: a log any reader opens (e.g. ``intel.orig.bag``).
        out_npz: where to write (atomically).
        cfg: the run's config (default ``load_config()``: the shipped defaults).
    Returns:
        {'steps', 'observations', 'wall_s', 'cpu_s'} of the recording run.
    """
    import stsoslam_offline.filters as filters_pkg
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.pipeline import run_slam

    cfg = load_config() if cfg is None else cfg
    holder: dict = {}
    real = filters_pkg.make_filter

    def recording_make_filter(fcfg, motion, models=None):
        rec = _Recorder(real(fcfg, motion, models))
        holder['rec'] = rec
        holder['fcfg'] = fcfg
        return rec

    w0, c0 = time.perf_counter(), time.process_time()
    filters_pkg.make_filter = recording_make_filter
    try:
        res = run_slam(paired_scans(Path(log_path), cfg), cfg)
    finally:
        filters_pkg.make_filter = real
    w1, c1 = time.perf_counter(), time.process_time()
    rec: _Recorder = holder['rec']
    counts = [o.count for _, _, o in rec.steps]
    off = np.concatenate(([0], np.cumsum(counts))).astype(np.int64)

    def cat(name, shape, dtype):
        parts = [getattr(o, name) for _, _, o in rec.steps]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,) + shape, dtype)

    P, pose0 = rec.initial
    _atomic_savez(
        Path(out_npz), u=np.array([s[0] for s in rec.steps]), dt=np.array([s[1] for s in rec.steps]),
        stamp=np.array([o.stamp for _, _, o in rec.steps]), offsets=off,
        z=cat('z', (2,), float), R=cat('R', (2, 2), float), kind=cat('kind', (), np.int8),
        ids=cat('ids', (), np.int64), endpoints=cat('endpoints', (2, 2), float),
        num_particles=np.int64(P), pose0=np.zeros(3) if pose0 is None else pose0,
        seed=np.int64(cfg.filter.seed), filter_cfg=np.array(_cfg_json(holder['fcfg'])),
        motion_cfg=np.array(_cfg_json(cfg.motion)),
        pipeline_best_stamps=res.best_trajectory.stamps, pipeline_best_poses=res.best_trajectory.poses,
        record_wall_s=np.float64(w1 - w0), record_cpu_s=np.float64(c1 - c0))
    return {'steps': len(rec.steps), 'observations': int(off[-1]), 'wall_s': w1 - w0, 'cpu_s': c1 - c0}


def load_inputs(npz: Path) -> dict:
    """The recorded inputs as Python objects: configs, controls and observations per step."""
    with np.load(npz) as f:
        d = {k: f[k] for k in f.files}           # each NpzFile access re-reads the array: once
    off = d['offsets']
    steps = []
    for k in range(d['u'].shape[0]):
        a, b = off[k], off[k + 1]
        obs = LandmarkObservations(float(d['stamp'][k]), d['z'][a:b], d['R'][a:b], d['kind'][a:b],
                                   d['ids'][a:b], d['endpoints'][a:b])
        steps.append((ControlInput(d['u'][k], float(d['dt'][k])), obs))
    return {'steps': steps, 'filter_cfg': _cfg_from_json(FilterConfig, str(d['filter_cfg'])),
            'motion_cfg': _cfg_from_json(MotionConfig, str(d['motion_cfg'])),
            'num_particles': int(d['num_particles']), 'pose0': d['pose0'], 'seed': int(d['seed']),
            'pipeline_best': (d['pipeline_best_stamps'], d['pipeline_best_poses'])}


# Stages timed with ``stages=True``: (owner, attribute) pairs wrapped for the run.
_STAGES = {
    'associate': ('framework_module', 'associate_unknown'),
    'proposal': ('filter', '_proposal_update'),
    'proposal_sequential': ('filter', '_sequential_proposal'),
    'proposal_stacked': ('filter', '_stacked_proposal'),
    'landmark_update': ('filter', '_landmark_update'),
    'landmark_init': ('filter', '_landmark_init'),
    'life_cycle': ('filter', '_life_cycle'),
    'fading': ('filter', '_fading'),
    'predict': ('filter', '_predict_many'),
    'sample': ('filter', '_sample'),
}


def replay(npz: Path, algorithm: str | None = None, num_particles: int | None = None,
           max_steps: int | None = None, stages: bool = False, inputs: dict | None = None,
           proposal_fold: str | None = None, kernels: str | None = None) -> dict:
    """Feed the recorded steps through a fresh estimator; time them and keep the outputs.

    Args:
        npz: from ``record_inputs``.
        algorithm, num_particles: override the recorded ones (default: as recorded).
        max_steps: replay only the first steps.
        stages: also time the main stages (wrapping adds a little overhead per call).
        inputs: ``load_inputs(npz)`` already done.
        proposal_fold: override ``filter.proposal_fold`` ('sequential' / 'stacked').
        kernels: override ``filter.kernels`` ('numpy' / 'numba').
    Returns:
        dict with ``poses`` (T, P, 3), ``log_weights`` (T, P), ``landmarks`` (best particle's
        ``MapLandmarks`` fields), ``wall_s`` / ``cpu_s`` (sum over steps), per-stage
        ``stage_wall_s`` / ``stage_cpu_s`` and call counts, ``obs_steps``.
    """
    import stsoslam_offline.filters.framework as fw
    from stsoslam_offline.filters import best_particle_landmarks, make_filter
    from stsoslam_offline.models.motion import make_motion_model

    d = load_inputs(npz) if inputs is None else inputs
    fcfg = d['filter_cfg']
    if algorithm is not None:
        fcfg = dataclasses.replace(fcfg, algorithm=algorithm)
    if proposal_fold is not None:
        fcfg = dataclasses.replace(fcfg, proposal_fold=proposal_fold)
    if kernels is not None:
        fcfg = dataclasses.replace(fcfg, kernels=kernels)
    P = d['num_particles'] if num_particles is None else int(num_particles)
    f = make_filter(fcfg, make_motion_model(d['motion_cfg']))
    steps = d['steps'] if max_steps is None else d['steps'][:max_steps]
    st_wall: dict[str, float] = {}
    st_cpu: dict[str, float] = {}
    st_n: dict[str, int] = {}
    restore = []
    if stages:
        perf, proc = time.perf_counter, time.process_time

        def wrap(name, fn):
            def timed(*a, **k):
                w0, c0 = perf(), proc()
                try:
                    return fn(*a, **k)
                finally:
                    st_wall[name] = st_wall.get(name, 0.0) + perf() - w0
                    st_cpu[name] = st_cpu.get(name, 0.0) + proc() - c0
                    st_n[name] = st_n.get(name, 0) + 1
            return timed

        for name, (owner, attr) in _STAGES.items():
            if owner == 'framework_module':
                restore.append((fw, attr, getattr(fw, attr)))
                setattr(fw, attr, wrap(name, getattr(fw, attr)))
            elif hasattr(f, attr):
                setattr(f, attr, wrap(name, getattr(f, attr)))
    rng = np.random.default_rng(d['seed'])
    state = f.initial_state(P, d['pose0'])
    T = len(steps)
    poses = np.empty((T, P, 3))
    logw = np.empty((T, P))
    wall = cpu = 0.0
    obs_wall = obs_cpu = 0.0
    n_obs = 0
    perf, proc = time.perf_counter, time.process_time
    try:
        for t, (u, obs) in enumerate(steps):
            w0, c0 = perf(), proc()
            state, _ = f.step(state, u, obs, rng)
            w1, c1 = perf(), proc()
            wall += w1 - w0
            cpu += c1 - c0
            if obs.count:
                obs_wall += w1 - w0
                obs_cpu += c1 - c0
                n_obs += 1
            poses[t] = state.poses
            logw[t] = state.log_weights
    finally:
        for mod, attr, fn in restore:
            setattr(mod, attr, fn)
    lm = best_particle_landmarks(f.materialise(state))
    return {'poses': poses, 'log_weights': logw,
            'landmarks': {k: getattr(lm, k) for k in ('kind', 'means', 'covs', 'seen', 'segments', 'ids')},
            'wall_s': wall, 'cpu_s': cpu, 'obs_wall_s': obs_wall, 'obs_cpu_s': obs_cpu,
            'obs_steps': n_obs, 'steps': T, 'particles': P, 'algorithm': fcfg.algorithm,
            'proposal_fold': str(getattr(fcfg.proposal_fold, 'value', fcfg.proposal_fold)),
            'stage_wall_s': st_wall, 'stage_cpu_s': st_cpu, 'stage_calls': st_n}


def fold_agreement(npz: Path, max_steps: int | None = None, inputs: dict | None = None) -> dict:
    """Per-step agreement of the two proposal folds on recorded inputs.

    Replays the steps with the sequential fold; at every step with more than one confirmed
    observation column the stacked proposal is also evaluated on exactly the same inputs (the
    same associated landmarks and, for STSOSLAM, the same faded prior) and compared with the
    sequential one: pose means, covariances and the log-weight factors up to a common offset
    (which normalisation removes).

    Returns:
        dict: ``steps_compared`` and, for each of ``dxy_m`` (max |Δ position| over particles),
        ``dtheta_rad``, ``dx_over_sd`` (max |Δ| in prior-posterior standard deviations),
        ``rel_dP`` (max |ΔP| / max |P|), ``dlogw`` (max |Δ log-weight − mean|) and
        ``logw_spread`` (the sequential factors' max − min over particles): median, p90, max.
    """
    from stsoslam_offline.filters import make_filter
    from stsoslam_offline.filters.framework import _kind_groups
    from stsoslam_offline.models.motion import make_motion_model
    d = load_inputs(npz) if inputs is None else inputs
    fcfg = dataclasses.replace(d['filter_cfg'], proposal_fold='sequential')
    f = make_filter(fcfg, make_motion_model(d['motion_cfg']))
    if not f.uses_proposal:
        raise ValueError(f'{fcfg.algorithm} has no proposal update')
    seq = f._sequential_proposal
    rows: list[tuple] = []

    def both(xbar, U, lm, obs, slot, confirmed, R_sqrt, log_w):
        lw0 = log_w.copy()
        xs, Us = seq(xbar, U, lm, obs, slot, confirmed, R_sqrt, log_w)
        if np.count_nonzero(confirmed.any(axis=0)) > 1:
            xk, Uk, llk = f._stacked_proposal(xbar, U, lm, obs, slot, confirmed, _kind_groups(obs.kind), R_sqrt)
            lls = log_w - lw0
            Ps = Us @ Us.mT if f.sqrt_form else Us
            Pk = Uk @ Uk.mT if f.sqrt_form else Uk
            dx = np.abs(xk - xs)
            dx[:, 2] = np.abs((xk[:, 2] - xs[:, 2] + np.pi) % (2 * np.pi) - np.pi)
            sd = np.sqrt(np.einsum('pii->pi', Ps))
            dll = llk - lls
            rows.append((dx[:, :2].max(), dx[:, 2].max(), (dx / np.maximum(sd, 1e-12)).max(),
                         np.abs(Pk - Ps).max() / max(np.abs(Ps).max(), 1e-300),
                         np.abs(dll - dll.mean()).max(), np.ptp(lls)))
        return xs, Us

    f._sequential_proposal = both
    rng = np.random.default_rng(d['seed'])
    state = f.initial_state(d['num_particles'], d['pose0'])
    for u, obs in (d['steps'] if max_steps is None else d['steps'][:max_steps]):
        state, _ = f.step(state, u, obs, rng)
    out: dict = {'steps_compared': len(rows)}
    if rows:
        S = np.array(rows)
        for i, name in enumerate(('dxy_m', 'dtheta_rad', 'dx_over_sd', 'rel_dP', 'dlogw', 'logw_spread')):
            out[name] = {'median': float(np.median(S[:, i])), 'p90': float(np.percentile(S[:, i], 90)),
                         'max': float(S[:, i].max())}
    return out


def save_replay(out: dict, path: Path) -> None:
    """Write a replay's outputs (poses, weights, map, timings) to an ``.npz``."""
    arrays = {'poses': out['poses'], 'log_weights': out['log_weights']}
    arrays.update({f'lm_{k}': v for k, v in out['landmarks'].items()})
    meta = {k: out[k] for k in ('wall_s', 'cpu_s', 'obs_wall_s', 'obs_cpu_s', 'obs_steps', 'steps',
                                'particles', 'algorithm', 'stage_wall_s', 'stage_cpu_s', 'stage_calls')}
    arrays['meta'] = np.array(json.dumps(meta))
    _atomic_savez(Path(path), **arrays)


def compare(ref: Path | dict, new: Path | dict) -> dict:
    """Per-array equality of two replays: {'identical': bool, name: {'equal', 'max_abs_diff'}}."""
    def arrays(x):
        if isinstance(x, dict):
            a = {'poses': x['poses'], 'log_weights': x['log_weights']}
            a.update({f'lm_{k}': v for k, v in x['landmarks'].items()})
            return a
        d = np.load(x)
        return {k: d[k] for k in d.files if k != 'meta'}

    A, B = arrays(ref), arrays(new)
    out: dict = {'identical': True}
    for k in sorted(set(A) | set(B)):
        if k not in A or k not in B or A[k].shape != B[k].shape:
            out[k] = {'equal': False, 'max_abs_diff': float('inf'),
                      'shapes': [None if k not in A else A[k].shape, None if k not in B else B[k].shape]}
            out['identical'] = False
            continue
        eq = bool(np.array_equal(A[k], B[k], equal_nan=A[k].dtype.kind == 'f'))
        diff = 0.0
        if not eq and A[k].dtype.kind == 'f':
            with np.errstate(invalid='ignore'):
                dd = np.abs(A[k] - B[k])
            diff = float(np.nanmax(dd)) if np.isfinite(dd).any() else float('inf')
        elif not eq:
            diff = float('inf')
        out[k] = {'equal': eq, 'max_abs_diff': diff}
        out['identical'] &= eq
    return out


BENCH_COLUMNS = ['code', 'commit', 'algorithm', 'particles', 'steps', 'wall_s', 'cpu_s',
                 'cpu_ms_per_update', 'stage', 'stage_cpu_s', 'stage_wall_s', 'stage_calls']


def _snapshot(commit: str, repo: Path, dest: Path) -> Path:
    """``git archive`` of ``commit`` unpacked into ``dest`` (with this replay module added)."""
    import shutil
    import subprocess
    import tarfile
    import io
    data = subprocess.run(['git', '-C', str(repo), 'archive', commit], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tf:
        tf.extractall(dest, filter='data')
    shutil.copy(Path(__file__), dest / 'stsoslam_offline' / 'bench' / 'replay.py')
    return dest


def _replay_in(root: Path | None, inputs: Path, out: Path) -> dict:
    """Replay with the package under ``root`` (None: this one) in a fresh process; the timings."""
    import subprocess
    import sys
    env = dict(os.environ)
    if root is not None:
        env['PYTHONPATH'] = str(root) + os.pathsep + env.get('PYTHONPATH', '')
    subprocess.run([sys.executable, '-m', 'stsoslam_offline.bench.replay', 'run', str(inputs), str(out),
                    '--stages'], check=True, env=env, capture_output=True, cwd=tempfile.gettempdir())
    return json.loads(str(np.load(out)['meta']))


def run_replay_bench(inputs: Path, out_dir: Path, before: str, after: str | None = None,
                     repo: Path | None = None, overlay: list[str] | None = None) -> list[dict]:
    """Before/after figures of the filter on recorded inputs; writes ``replay.csv`` + ``SECTION.md``.

    Replays ``inputs`` (from ``record_inputs``) once with the code of git commit ``before`` and
    once with the working code, each in its own process with per-stage timing, and compares the
    outputs (per-update poses and weights, final best-particle map).

    Args:
        inputs: the recorded ``.npz``.
        out_dir: where ``replay.csv`` and ``SECTION.md`` go (atomically).
        before: the commit to measure against.
        after: the commit to measure (default: the working code, as installed).
        overlay: instead of ``after``, measure ``before`` with these repository files replaced by
            their working-tree versions (isolates the change to those files from other work
            committed in between).
        repo: the git checkout (default: the one this module lives in).
    Returns:
        the CSV rows.
    """
    from stsoslam_offline.bench.filter_steps import _atomic_write
    repo = Path(__file__).resolve().parents[2] if repo is None else Path(repo)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    import subprocess
    head = subprocess.run(['git', '-C', str(repo), 'rev-parse', '--short', 'HEAD'], check=True,
                          capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(['git', '-C', str(repo), 'status', '--porcelain', '--', 'stsoslam_offline'],
                           check=True, capture_output=True, text=True).stdout.strip() != ''
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old_root = _snapshot(before, repo, tmp / 'before')
        m_old = _replay_in(old_root, Path(inputs), tmp / 'before.npz')
        if overlay:
            import shutil
            new_root = _snapshot(before, repo, tmp / 'after')
            for rel in overlay:
                shutil.copy(repo / rel, new_root / rel)
        else:
            new_root = None if after is None else _snapshot(after, repo, tmp / 'after')
        m_new = _replay_in(new_root, Path(inputs), tmp / 'after.npz')
        cmp = compare(tmp / 'before.npz', tmp / 'after.npz')
    load1 = os.getloadavg()[0]
    rows = []
    after_name = head + ('+' if dirty else '') if after is None else after
    if overlay:
        after_name = f'{before} + {", ".join(Path(o).name for o in overlay)} of {head}' + ('+' if dirty else '')
    for code, commit, m in (('before', before, m_old), ('after', after_name, m_new)):
        base = {'code': code, 'commit': commit, 'algorithm': m['algorithm'], 'particles': m['particles'],
                'steps': m['steps'], 'wall_s': m['wall_s'], 'cpu_s': m['cpu_s'],
                'cpu_ms_per_update': 1e3 * m['cpu_s'] / max(m['obs_steps'], 1)}
        rows.append({**base, 'stage': 'total', 'stage_cpu_s': m['cpu_s'], 'stage_wall_s': m['wall_s'],
                     'stage_calls': m['steps']})
        for k in sorted(m['stage_cpu_s'], key=m['stage_cpu_s'].get, reverse=True):
            rows.append({**base, 'stage': k, 'stage_cpu_s': m['stage_cpu_s'][k],
                         'stage_wall_s': m['stage_wall_s'][k], 'stage_calls': m['stage_calls'][k]})
    lines = [','.join(BENCH_COLUMNS)]
    for r in rows:
        lines.append(','.join(f'{r[c]:.4f}' if isinstance(r[c], float) else str(r[c]) for c in BENCH_COLUMNS))
    _atomic_write(out_dir / 'replay.csv', '\n'.join(lines) + '\n')
    stages = [k for k in m_old['stage_cpu_s']]
    stages.sort(key=m_old['stage_cpu_s'].get, reverse=True)
    md = ['### Filter hot path on the Intel log: replay before / after (`stsoslam_offline/bench/replay.py`)', '',
          f'The inputs of every filter update of one default `map` run of `intel.orig.bag` (ICP odometry, '
          f'loop closure off; {m_new["steps"]} updates, {m_new["particles"]} particles, {m_new["algorithm"]}) '
          'were recorded once (`python -m stsoslam_offline.bench.replay record`) and replayed through '
          f'`filter.step` alone with the code of commit `{before}` (before) and of `{after_name}` (after), each in '
          'its own process, same seed. Stage times are inclusive and measured by wrapping the stage '
          'functions (a few µs per call). Shared 2-core machine, 1-minute load average '
          f'{load0:.1f} at the start and {load1:.1f} at the end: CPU time is the comparable figure, '
          'wall time shows the contention.', '',
          '| stage | calls | before CPU [s] | after CPU [s] | speed-up (CPU) | before wall [s] | after wall [s] |',
          '|---|---:|---:|---:|---:|---:|---:|']
    for k in ['total'] + stages:
        if k == 'total':
            oc, nc, ow, nw, n = m_old['cpu_s'], m_new['cpu_s'], m_old['wall_s'], m_new['wall_s'], m_new['steps']
        else:
            oc, ow, n = m_old['stage_cpu_s'][k], m_old['stage_wall_s'][k], m_old['stage_calls'][k]
            nc, nw = m_new['stage_cpu_s'].get(k, 0.0), m_new['stage_wall_s'].get(k, 0.0)
        name = '**whole filter step**' if k == 'total' else k
        md.append(f'| {name} | {n} | {oc:.2f} | {nc:.2f} | {oc / nc if nc > 0 else float("inf"):.2f}× | '
                  f'{ow:.2f} | {nw:.2f} |')
    md += ['', f'CPU per update: {1e3 * m_old["cpu_s"] / max(m_old["obs_steps"], 1):.1f} ms before, '
           f'{1e3 * m_new["cpu_s"] / max(m_new["obs_steps"], 1):.1f} ms after.', '',
           'Outputs: ' + ('per-update poses and log weights of every particle and the final best-particle '
                          'map are **bitwise identical** before and after.' if cmp['identical'] else
                          'NOT identical: ' + ', '.join(f'{k} max |Δ| {v["max_abs_diff"]:.3g}'
                                                        for k, v in cmp.items()
                                                        if k != 'identical' and not v['equal'])),
           '', f'Command: `python -m stsoslam_offline.bench.replay bench INPUTS.npz benchmarks/filters '
           f'--before {before}' + ('' if after is None else f' --after {after}')
           + ''.join(f' --overlay {o}' for o in overlay or ()) + '`.', '']
    _atomic_write(out_dir / 'SECTION_replay.md', '\n'.join(md))
    return rows


def acfr_known_outputs(out: Path, max_steps: int = 4000, particles: int = 20,
                       data_dir: Path | None = None) -> dict:
    """Run all four estimators (known association) on the simulated webmap; save their outputs.

    The check that a change of the unknown-association path leaves the simulation study alone:
    per-step estimates, final log weights and landmark means of each estimator go to ``out``
    (compare two such files with ``compare``). Returns {algorithm: CPU seconds}.
    """
    from stsoslam_offline.config import Association
    from stsoslam_offline.filters import FILTERS, make_filter
    from stsoslam_offline.models.motion import make_motion_model
    from stsoslam_offline.simulation.acfr import default_world, paper_config, simulate
    sim = simulate(default_world(data_dir), paper_config(max_steps=max_steps), 0)
    c = sim.config
    arrays, cpu = {}, {}
    for alg in FILTERS:
        f = make_filter(FilterConfig(algorithm=alg, num_particles=particles, seed=0,
                                     association=Association.KNOWN, resample_ess_ratio=0.75),
                        make_motion_model(MotionConfig(model='car', wheelbase_m=c.wheelbase_m,
                                                       sigma_v_mps=c.sigma_v_mps, sigma_g_deg=c.sigma_g_deg)))
        rng = np.random.default_rng(0)
        st = f.initial_state(particles, sim.true_poses[0].copy())
        est = []
        c0 = time.process_time()
        for u, obs in sim.steps():
            st, _ = f.step(st, u, obs, rng)
            est.append(f.estimate(st))
        cpu[alg] = time.process_time() - c0
        arrays[f'{alg}_estimates'] = np.array(est)
        arrays[f'{alg}_log_weights'] = st.log_weights
        arrays[f'{alg}_landmark_means'] = st.landmarks.means
    arrays['meta'] = np.array(json.dumps(cpu))
    _atomic_savez(Path(out), **arrays)
    return cpu


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.replay')
    sub = ap.add_subparsers(dest='cmd', required=True)
    r = sub.add_parser('record')
    r.add_argument('log')
    r.add_argument('out')
    r.add_argument('--set', action='append', default=[])
    p = sub.add_parser('run')
    p.add_argument('inputs')
    p.add_argument('out', nargs='?')
    p.add_argument('--algorithm')
    p.add_argument('--particles', type=int)
    p.add_argument('--max-steps', type=int)
    p.add_argument('--stages', action='store_true')
    p.add_argument('--fold', choices=['sequential', 'stacked'], help='filter.proposal_fold')
    p.add_argument('--kernels', choices=['numpy', 'numba'], help='filter.kernels')
    c = sub.add_parser('compare')
    c.add_argument('ref')
    c.add_argument('new')
    b = sub.add_parser('bench')
    b.add_argument('inputs')
    b.add_argument('out_dir')
    b.add_argument('--before', required=True)
    b.add_argument('--after')
    b.add_argument('--overlay', action='append', default=[])
    fa = sub.add_parser('fold-agreement')
    fa.add_argument('inputs')
    fa.add_argument('--max-steps', type=int)
    s_ = sub.add_parser('acfr')
    s_.add_argument('out')
    s_.add_argument('--steps', type=int, default=4000)
    s_.add_argument('--particles', type=int, default=20)
    a = ap.parse_args(argv)
    if a.cmd == 'record':
        info = record_inputs(Path(a.log), Path(a.out), load_config(overrides=a.set))
        print(json.dumps(info))
    elif a.cmd == 'run':
        out = replay(Path(a.inputs), a.algorithm, a.particles, a.max_steps, a.stages,
                     proposal_fold=a.fold, kernels=a.kernels)
        if a.out:
            save_replay(out, Path(a.out))
        print(json.dumps({k: out[k] for k in ('algorithm', 'proposal_fold', 'particles', 'steps', 'obs_steps', 'wall_s',
                                                'cpu_s', 'obs_wall_s', 'obs_cpu_s')}))
        if a.stages:
            for k in sorted(out['stage_cpu_s'], key=out['stage_cpu_s'].get, reverse=True):
                print(f"  {k:16s} cpu {out['stage_cpu_s'][k]:8.3f} s  wall {out['stage_wall_s'][k]:8.3f} s"
                      f"  calls {out['stage_calls'][k]}")
    elif a.cmd == 'fold-agreement':
        print(json.dumps(fold_agreement(Path(a.inputs), a.max_steps), indent=1))
    elif a.cmd == 'acfr':
        print(json.dumps(acfr_known_outputs(Path(a.out), a.steps, a.particles)))
    elif a.cmd == 'bench':
        rows = run_replay_bench(Path(a.inputs), Path(a.out_dir), a.before, a.after, overlay=a.overlay)
        for r in rows:
            print(r)
    else:
        res = compare(Path(a.ref), Path(a.new))
        print(json.dumps(res, indent=1, default=str))
        return 0 if res['identical'] else 1
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
