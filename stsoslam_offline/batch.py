"""Map a survey campaign: many logs, local worker processes or a Dask cluster (issue 6).

``run_batch`` expands the inputs (``batch_inputs.collect_items``), runs the SAME
module-level task (``map_task``) for every log either in a
``concurrent.futures.ProcessPoolExecutor`` (forkserver/spawn context) or on Dask
distributed, gathers results as they finish, and writes ``ROOT/index.{csv,json,html}``.

Guarantees:
- one failing log never stops the batch: the task turns every error into a row
  ``status='failed'`` with the one-line message;
- resumable: a finished run (``run.json`` present, no ``PARTIAL``) whose input sha256
  and effective-config sha256 match is reused, not recomputed (unless ``force``);
  an interrupted run (``OUT.partial`` or no ``run.json``) is always redone;
- a worker process that dies (crash, OOM kill) costs a retry, not the batch: the
  local pool is rebuilt and unfinished logs resubmitted; Dask reschedules the task on
  another worker by itself (``distributed.scheduler.allowed-failures``);
- ``should_stop()`` (SIGINT/SIGTERM in the CLI) stops the workers within about a
  second; their runs stay ``OUT.partial/PARTIAL``; the index is written with the
  unfinished logs as failed, then ``Interrupted`` is raised.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Callable

from stsoslam_offline import mapjob
from stsoslam_offline.batch_index import write_index
from stsoslam_offline.batch_inputs import BatchItem, collect_items
from stsoslam_offline.config import SlamConfig, replace
from stsoslam_offline.errors import Interrupted, OutputError, StsoslamError, stop_in_chain
from stsoslam_offline.stop_signal import cancel_retry, raise_when_safe

TaskFn = Callable[[dict], dict]

MAX_ATTEMPTS = 3          # a log whose worker died this many times is reported failed
CONNECT_TIMEOUT_S = 15.0  # giving up on an unreachable --scheduler address
_POLL_S = 0.2             # how often the parent looks at should_stop and finished futures


# --------------------------------------------------------------------------- the task

_STOP_EVENT = None        # a multiprocessing Event, set in local workers by _init_local_worker


_IN_RUN = False           # a local worker is inside run_map (the stop watcher may interrupt it)


class _TaskStopped(KeyboardInterrupt):
    """Raised in a local worker's main thread when the parent sets the stop event while
    ``map_task`` runs a log (a BaseException, so no ``except Exception`` on the way —
    readers wrapping errors — swallows it); ``map_task`` turns it into a failed row."""


def _init_local_worker(stop_event) -> None:
    """Pool worker initializer: Ctrl-C reaches the whole process group, but only the
    parent decides; it tells the workers through ``stop_event``.

    The run polls ``stop_event`` once per scan, which under load can be seconds away
    (imports, the checksum and opening the log come before the first scan, and a filter
    step with many particles is long), so a watcher thread also interrupts the main
    thread (SIGUSR1 to this process → ``_TaskStopped`` at the next bytecode) as soon as
    the event is set.
    """
    global _STOP_EVENT
    _STOP_EVENT = stop_event
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGUSR1, _on_stop_signal)
    threading.Thread(target=_watch_stop, args=(stop_event,), name='stsoslam-stop-watch',
                     daemon=True).start()


def _watch_stop(stop_event) -> None:
    stop_event.wait()
    os.kill(os.getpid(), signal.SIGUSR1)      # handled in the main thread


def _on_stop_signal(signum, frame) -> None:
    if _IN_RUN:
        raise_when_safe(lambda: _TaskStopped('interrupted: the batch was stopped'), frame)


class _DaskStop:
    """``should_stop`` on a Dask worker: a scheduler-side ``distributed.Event``, asked at
    most every 0.5 s (the run polls once per scan)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.last = 0.0
        self.value = False

    def __call__(self) -> bool:
        now = time.monotonic()
        if not self.value and now - self.last >= 0.5:
            self.last = now
            try:
                from distributed import Event
                self.value = bool(Event(self.name).is_set())
            except Exception:  # noqa: BLE001 - no scheduler reachable: keep mapping
                self.value = False
        return self.value


def _should_stop_for(spec: dict) -> Callable[[], bool] | None:
    if _STOP_EVENT is not None:
        return _STOP_EVENT.is_set
    if spec.get('dask_stop'):
        return _DaskStop(spec['dask_stop'])
    return None


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _path_length(traj: Path) -> float | None:
    """Length [m] of the x-y path in a TUM file (None when it cannot be read)."""
    import numpy as np
    try:
        data = np.loadtxt(traj, comments='#', ndmin=2)
    except (OSError, ValueError):
        return None
    if data.shape[0] < 2 or data.shape[1] < 3:
        return 0.0 if data.shape[0] == 1 else None
    return float(np.sum(np.hypot(np.diff(data[:, 1]), np.diff(data[:, 2]))))


def row_from_summary(summary: dict, out: Path) -> dict:
    """The index columns a finished run provides (from its ``run.json`` summary)."""
    checks = summary.get('distance_checks') or {}
    csum = checks.get('summary', checks) if isinstance(checks, dict) else {}
    rel = summary.get('relations') or {}
    gt = summary.get('groundtruth') or {}
    ate = (_get(gt, 'ate_m', 'rmse') or _get(gt, 'ate', 'rmse') or _get(gt, 'ate_rmse_m')
           or _get(gt, 'translational_m', 'rmse'))
    counts = summary.get('counts') or {}
    return {
        'duration_s': _get(summary, 'timings_s', 'total_s'),
        'scans': counts.get('scans'),
        'updates': counts.get('updates'),
        'landmarks': counts.get('landmarks'),
        'path_length_m': _path_length(out / 'trajectory.tum'),
        'checks_found': csum.get('found') if isinstance(csum, dict) else None,
        'checks_total': csum.get('total') if isinstance(csum, dict) else None,
        'checks_rmse_mm': csum.get('rmse_mm') if isinstance(csum, dict) else None,
        'relations_trans_m': _get(rel, 'translational_m', 'mean'),
        'relations_rot_deg': _get(rel, 'rotational_deg', 'mean'),
        'groundtruth_ate_m': ate,
        'input_sha256': _get(summary, 'input', 'sha256'),
        'config_sha256': summary.get('config_sha256'),
        'report': f'{out.name}/report.html' if (out / 'report.html').is_file() else None,
        'map': f'{out.name}/map.png' if (out / 'map.png').is_file() else None,
    }


def finished_summary(out: Path, log: Path, cfg: SlamConfig, *, floorplan=None, relations=None,
                     groundtruth=None) -> dict | None:
    """``run.json`` of a finished run in ``out`` that can stand for mapping ``log`` with
    ``cfg`` again, else None.

    Finished means ``mapjob.is_complete`` (``run.json`` and no ``PARTIAL``); it matches when
    ``input.sha256`` equals the log's checksum, ``config_sha256`` the effective config's,
    and it holds the evaluations asked for now (distance checks, relations, ground truth).
    """
    import json
    out = Path(out)
    if not mapjob.is_complete(out):
        return None
    try:
        summary = json.loads((out / mapjob.COMPLETE_MARKER).read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict):
        return None
    if summary.get('config_sha256') != mapjob.config_checksum(cfg):
        return None
    if floorplan is not None and 'distance_checks' not in summary:
        return None
    if relations is not None and 'relations' not in summary:
        return None
    if groundtruth is not None and 'groundtruth' not in summary:
        return None
    try:
        if _get(summary, 'input', 'sha256') != mapjob.input_checksum(Path(log)):
            return None
    except OSError:
        return None
    return summary


def map_task(spec: dict) -> dict:
    """Map one log of a batch (or recognise it as done); never raises for a bad log.

    Args:
        spec: ``log``, ``out`` (paths as str), ``run`` (folder name), ``cfg`` (the
            effective ``SlamConfig``), ``force``, optional ``floorplan``, ``relations``,
            ``groundtruth`` (str or None) and ``dask_stop`` (a Dask Event name).

    Returns:
        The index row: ``log``, ``run``, ``status`` ('ok' | 'failed'), ``reused``,
        ``error`` (one line or None), ``duration_s``, counts and metrics (see
        ``row_from_summary``), plus ``wall_s`` (time this task took) and ``pid``.
    """
    global _IN_RUN
    t0 = time.perf_counter()
    log, out = Path(spec['log']), Path(spec['out'])
    cfg: SlamConfig = spec['cfg']
    opt = {k: (Path(spec[k]) if spec.get(k) else None) for k in ('floorplan', 'relations', 'groundtruth')}
    row: dict = {'log': str(log), 'run': spec['run'], 'status': 'failed', 'reused': False,
                 'error': None, 'pid': os.getpid()}
    try:
        summary = None if spec.get('force') else finished_summary(out, log, cfg, **opt)
        if summary is not None:
            row.update(row_from_summary(summary, out), status='ok', reused=True)
        else:
            # The folder under ROOT is this batch's own (named from the log's path): a stale
            # or different-config result in it is replaced, hence force=True.
            _IN_RUN = True
            try:
                summary = mapjob.run_map(log, out, cfg, force=True, progress=None,
                                         should_stop=_should_stop_for(spec), **opt)
            finally:
                _IN_RUN = False
                if _STOP_EVENT is not None:      # a local worker: no stop retry may outlive the run
                    cancel_retry()
            row.update(row_from_summary(summary, out), status='ok')
    except _TaskStopped as err:
        row['error'] = _one_line(f'{err} (the run is left PARTIAL)')
    except StsoslamError as err:
        row['error'] = _one_line(str(err))
    except Exception as err:  # noqa: BLE001 - a bug on one log must not cost the campaign
        if isinstance(stop_in_chain(err), _TaskStopped):
            row['error'] = _one_line(f'{stop_in_chain(err)} (the run is left PARTIAL)')
        else:
            row['error'] = _one_line(f'internal error (a bug): {type(err).__name__}: {err}')
    row['wall_s'] = time.perf_counter() - t0
    return row


def _one_line(msg: str) -> str:
    return ' '.join(msg.split()) or 'failed'


# --------------------------------------------------------------------------- executors

def _specs(items: list[BatchItem], root: Path, cfg: SlamConfig, force: bool) -> list[dict]:
    specs = []
    for it in items:
        eff = replace(cfg, **it.overrides) if it.overrides else cfg
        specs.append({'log': str(it.log), 'out': str(root / it.run_name), 'run': it.run_name,
                      'cfg': eff, 'force': force,
                      'floorplan': str(it.floorplan) if it.floorplan else None,
                      'relations': str(it.relations) if it.relations else None,
                      'groundtruth': str(it.groundtruth) if it.groundtruth else None})
    return specs


def _failed_row(spec: dict, error: str) -> dict:
    return {'log': spec['log'], 'run': spec['run'], 'status': 'failed', 'reused': False,
            'error': _one_line(error)}


class _Tracker:
    """Collects rows as they arrive and reports progress across the whole batch."""

    def __init__(self, specs: list[dict], progress: Callable[[str], None] | None) -> None:
        self.specs = specs
        self.rows: dict[int, dict] = {}
        self.progress = progress
        self.t0 = time.perf_counter()

    def add(self, i: int, row: dict) -> None:
        if i in self.rows:     # a resubmitted task finishing twice: keep the first answer
            return
        row.setdefault('log', self.specs[i]['log'])
        row.setdefault('run', self.specs[i]['run'])
        row.setdefault('reused', False)
        row.setdefault('error', None)
        self.rows[i] = row
        if self.progress is not None:
            done, total = len(self.rows), len(self.specs)
            el = time.perf_counter() - self.t0
            eta = el / done * (total - done)
            what = 'reused' if row.get('reused') else row.get('status', '?')
            extra = (f": {row['error']}" if row.get('status') != 'ok' else
                     (f", {row['scans']} scans" if row.get('scans') is not None else ''))
            self.progress(f'[{done}/{total}] {what} {row["run"]}{extra}  '
                          f'(elapsed {el:.1f} s, ETA {eta:.0f} s)')

    def say(self, msg: str) -> None:
        if self.progress is not None:
            self.progress(msg)


def _mp_context():
    methods = mp.get_all_start_methods()
    return mp.get_context('forkserver' if 'forkserver' in methods else 'spawn')


def _run_local(specs: list[dict], task: TaskFn, jobs: int, tracker: _Tracker,
               should_stop: Callable[[], bool]) -> bool:
    """Run on a local process pool; returns True when stopped early.

    A worker that dies breaks a ``ProcessPoolExecutor`` as a whole; the pool is then
    rebuilt and every unfinished task resubmitted. Only tasks seen running when it broke
    are charged an attempt, so one crashing log cannot use up its neighbours' retries.
    """
    ctx = _mp_context()
    stop_event = ctx.Event()
    attempts = {i: 0 for i in range(len(specs))}
    pending = set(range(len(specs)))
    rebuilds = 0
    while pending:
        n = max(1, min(jobs, len(pending)))
        broken = False
        ex = ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_local_worker,
                                 initargs=(stop_event,))
        try:
            futs = {ex.submit(task, specs[i]): i for i in sorted(pending)}
            running: set[int] = set()
            while futs:
                done, _ = wait(futs, timeout=_POLL_S, return_when=FIRST_COMPLETED)
                running |= {i for f, i in futs.items() if f.running()}
                if should_stop():
                    stop_event.set()
                    for f in futs:
                        f.cancel()
                    _drain(futs, tracker, pending, timeout=5.0)
                    _terminate_workers(ex)
                    return True
                for f in done:
                    i = futs.pop(f)
                    try:
                        row = f.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    except CancelledError:
                        continue
                    except Exception as err:  # noqa: BLE001 - e.g. the spec could not be pickled
                        row = _failed_row(specs[i], f'{type(err).__name__}: {err}')
                    tracker.add(i, row)
                    pending.discard(i)
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        if broken:
            rebuilds += 1
            charged = (running & pending) or set(pending)
            for i in charged:
                attempts[i] += 1
                if attempts[i] >= MAX_ATTEMPTS or rebuilds > 2 * len(specs) + 2:
                    tracker.add(i, _failed_row(specs[i], f'the worker process died '
                                                         f'{attempts[i]} times while mapping it'))
                    pending.discard(i)
            if pending:
                tracker.say(f'a worker process died; resubmitting {len(pending)} unfinished log(s)')
    return False


def _terminate_workers(ex: ProcessPoolExecutor) -> None:
    """Last resort after a stop: a task that does not poll ``should_stop`` is ended
    (its run stays ``OUT.partial``). ``_processes`` is the executor's own worker map."""
    for proc in list((getattr(ex, '_processes', None) or {}).values()):
        if proc.is_alive():
            proc.terminate()


def _drain(futs: dict, tracker: _Tracker, pending: set[int], timeout: float) -> None:
    """After a stop request: collect what the running tasks return (their runs stop at
    the next scan and come back failed with 'interrupted')."""
    deadline = time.monotonic() + timeout
    while futs and time.monotonic() < deadline:
        done, _ = wait(futs, timeout=_POLL_S, return_when=FIRST_COMPLETED)
        for f in done:
            i = futs.pop(f)
            try:
                row = f.result()
            except BaseException:  # noqa: BLE001 - cancelled or broken: stays unfinished
                continue
            tracker.add(i, row)
            pending.discard(i)


def _dask_client(scheduler: str, jobs: int):
    """A Client for ``scheduler`` ('local' starts a loopback-only LocalCluster)."""
    import logging

    from distributed import Client, LocalCluster
    if scheduler == 'local':
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                               host='127.0.0.1', dashboard_address=None,
                               silence_logs=logging.ERROR)
        return Client(cluster), cluster
    try:
        return Client(scheduler, timeout=CONNECT_TIMEOUT_S), None
    except (OSError, TimeoutError, ValueError, TypeError) as err:
        raise StsoslamError(f'--scheduler {scheduler}: cannot reach the Dask scheduler '
                            f'({type(err).__name__}: {_one_line(str(err))})') from err


def _run_dask(specs: list[dict], task: TaskFn, jobs: int, scheduler: str, tracker: _Tracker,
              should_stop: Callable[[], bool], client=None) -> bool:
    """Run on Dask; returns True when stopped early. ``client`` (tests) overrides ``scheduler``."""
    from distributed import Event, as_completed
    own = client is None
    cluster = None
    if own:
        client, cluster = _dask_client(scheduler, jobs)
    stop_name = f'stsoslam-stop-{uuid.uuid4().hex}'
    try:
        stop_ev = Event(stop_name, client=client)
        futures = {}
        for i, spec in enumerate(specs):
            # pure=False: the same spec twice (a rerun) must run again, not hit a cache
            fut = client.submit(task, {**spec, 'dask_stop': stop_name},
                                key=f'stsoslam-map-{spec["run"]}-{uuid.uuid4().hex[:8]}',
                                pure=False)
            futures[fut.key] = (fut, i)
        ac = as_completed([f for f, _ in futures.values()])
        while not ac.is_empty():
            if should_stop():
                stop_ev.set()
                client.cancel([f for f, i in futures.values() if i not in tracker.rows
                               and f.status == 'pending'])
                _drain_dask(futures, tracker, timeout=5.0)
                return True
            batch = ac.next_batch(block=False)
            if not batch:
                time.sleep(_POLL_S)
                continue
            for fut in batch:
                _, i = futures[fut.key]
                try:
                    row = fut.result()
                except Exception as err:  # noqa: BLE001 - KilledWorker after allowed-failures, ...
                    name = type(err).__name__
                    why = ('the worker running it died too many times' if name == 'KilledWorker'
                           else f'{name}: {err}')
                    row = _failed_row(specs[i], f'dask: {why}')
                tracker.add(i, row)
        return False
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()


def _drain_dask(futures: dict, tracker: _Tracker, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = [(f, i) for f, i in futures.values() if i not in tracker.rows
                and f.status not in ('cancelled', 'lost')]
        if not left:
            return
        for f, i in left:
            if f.status == 'finished':
                tracker.add(i, f.result())
            elif f.status == 'error':
                tracker.add(i, _failed_row(tracker.specs[i], f'dask: {f.exception()}'))
        time.sleep(_POLL_S)


def default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:   # not Linux
        return max(1, os.cpu_count() or 1)


# --------------------------------------------------------------------------- entry point

def run_batch(inputs: list[Path], root: Path, cfg: SlamConfig, *, jobs: int | None = None,
              scheduler: str | None = None, floorplan: Path | None = None,
              relations_dir: Path | None = None, force: bool = False,
              should_stop: Callable[[], bool] | None = None,
              progress: Callable[[str], None] | None = None,
              task: TaskFn = map_task, dask_client=None) -> dict:
    """Map every log named by ``inputs`` into ``root/<run>/`` and write the index.

    Args:
        inputs: log files, folders (searched recursively) and manifests (CSV/YAML).
        root: the batch output folder (created if missing).
        cfg: the base effective config; manifests may override keys per log.
        jobs: worker processes (default: the cores this process may use). On Dask with
            ``scheduler='local'``, the number of LocalCluster workers.
        scheduler: None for local processes; ``'local'`` for a loopback LocalCluster;
            ``'tcp://host:8786'`` for an existing Dask scheduler (paths must be visible
            to the workers under the same names).
        floorplan: a floor plan for every log without its own (distance checks).
        relations_dir: where ``<stem>.relations`` / ``<stem>.tum`` are looked up.
        force: recompute finished runs too.
        should_stop: polled about every 0.2 s; True stops the batch (see module doc).
        progress: receives one line per finished log (and per worker death).
        task: the per-log function (tests inject fault-making wrappers); module-level so
            it pickles by reference.
        dask_client: an existing ``distributed.Client`` to use instead of ``scheduler``.

    Returns:
        ``{'rows': [...], 'root': str, 'index': {'csv','json','html': str},
        'ok': int, 'failed': int, 'reused': int}``; rows are in input order, each with
        ``status`` ('ok' | 'failed') and ``reused`` (see ``map_task``).

    Raises:
        StsoslamError: bad inputs or manifest, no logs, unwritable root, unreachable
            scheduler. ``Interrupted`` after a stop request (the index is written first).
    """
    root = Path(root)
    should_stop = should_stop or (lambda: False)
    items = collect_items([Path(p) for p in inputs], cfg, floorplan=floorplan,
                          relations_dir=relations_dir, exclude=root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f'{root}: cannot create the batch folder: {err.strerror or err}') from err
    if not root.is_dir():
        raise OutputError(f'{root}: exists and is not a folder')
    # Fail before any mapping if the index cannot be written (read-only or full disk).
    probe = root / f'.write-test-{os.getpid()}'
    try:
        probe.write_bytes(b'')
        probe.unlink()
    except OSError as err:
        raise OutputError(f'{root}: cannot write into the batch folder: {err.strerror or err}') from err

    specs = _specs(items, root, cfg, force)
    tracker = _Tracker(specs, progress)
    n_jobs = jobs if jobs is not None else default_jobs()
    if n_jobs < 1:
        raise StsoslamError(f'--jobs must be >= 1, got {n_jobs}')
    where = 'local processes' if scheduler is None and dask_client is None else f'Dask ({scheduler or "client"})'
    tracker.say(f'batch: {len(specs)} log(s) on {where}, {n_jobs} job(s)')
    if scheduler is None and dask_client is None:
        stopped = _run_local(specs, task, n_jobs, tracker, should_stop)
    else:
        stopped = _run_dask(specs, task, n_jobs, scheduler or '', tracker, should_stop,
                            client=dask_client)

    rows = []
    for i, spec in enumerate(specs):
        row = tracker.rows.get(i)
        if row is None:
            row = _failed_row(spec, 'interrupted before it finished (rerun the batch to complete it)')
        rows.append(row)
    meta = {'jobs': n_jobs, 'scheduler': scheduler, 'interrupted': stopped,
            'elapsed_s': time.perf_counter() - tracker.t0}
    paths = write_index(root, rows, meta)
    res = {'rows': rows, 'root': str(root), 'index': {k: str(v) for k, v in paths.items()},
           'ok': sum(r['status'] == 'ok' for r in rows),
           'failed': sum(r['status'] != 'ok' for r in rows),
           'reused': sum(bool(r.get('reused')) for r in rows)}
    if stopped:
        raise Interrupted(f'batch interrupted: {res["ok"]} of {len(rows)} logs finished; '
                          f'index in {paths["html"]}')
    return res

