"""One SLAM run over a stream of scans paired with odometry: no files, no prints.

``run_slam`` drives the chain of CONVENTIONS §1: paired (scan, odometry pose) →
optional ICP refinement of the odometry → GMapping-style update thresholds →
front end (lines, corners) → ``filter.step`` → a pose for every scan.

Trajectories:
- ``SlamResult.best_trajectory`` is the highest-weight particle's own path, traced
  back through the resampling ancestry (``StepInfo.parents``). It is the path the
  exported map was built along, so it is what ``trajectory.tum`` holds.
- ``SlamResult.trajectory`` is the filtered estimate (weighted mean pose at each
  update, circular mean for θ — ALGORITHM §4).
- With loop closure and ``frontend.loop_smoothing`` (off by default: on Intel it made the
  relations error worse in 2 of 3 runs, benchmarks/intel), ``best_trajectory`` is that
  path *loop-smoothed*: each accepted loop correction of the best particle's line, a jump in the
  filtered path, is spread back over the poses since the matched landmarks were last seen
  (``loop_closure.smooth_path``, proportional to travelled distance). The path as filtered is
  kept in ``SlamResult.best_trajectory_filtered``; the landmark map is not re-smoothed.
Scans between filter updates get the pose of the last update composed with the
(raw or ICP-refined) odometry since then, so every scan of the log has a pose. With
``frontend.odometry: icp`` (default) every scan is matched (``icp_min_distance_m`` 0; scans of a
stamp burst always), so a skipped scan's pose comes from its own ICP match against the local
map, not from raw odometry interpolated at its stamp (which jumps by up to ~20° within bursts on
Intel: benchmarks/intel/FINDINGS.md).

Two processes (``run_slam(..., frontend_process=True)`` with a ``PairSource``; ``mapjob`` asks for
it when ``parallel_default()`` says so: `map --parallel` or env ``STSOSLAM_PARALLEL=1``; serial by default, never inside a batch task):
the front end (reading, pairing, ICP, update decision, batched extraction, the degeneracy flag)
runs in a child process (``ProcessFrontend``) that feeds the filter through a bounded queue
(batches of 64 scans, at most 4 in flight); with ``render_out`` the child also renders the
occupancy grid and point cloud along the best path while the filter runs (``_PoseStreamer``
sends each scan's final pose once all particles descend from one ancestor). With
``scan_store`` (a ``ScanStore``: the refinement is on, so the render stays in the caller) the
child keeps the pairs it read under the same budget and sends the kept rows with each batch, so
the refinement and the render pass here replay them as in a serial run (Intel: ~13,600 rows,
~12 MB pickled, ~0.7 s CPU in the child, ~0.2 s here). Results are those of the serial path bit
for bit (tests/test_pipeline_parallel.py; Intel: benchmarks/profile).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline import geometry
from stsoslam_offline.config import SlamConfig
from stsoslam_offline.errors import ConfigError, Interrupted, picklable_error
from stsoslam_offline.trajectory_store import SlamTrace
from stsoslam_offline.types import (
    ControlInput, LandmarkObservations, MapLandmarks, Scan, ScanBeams, SlamResult, Trajectory,
)

ProgressFn = Callable[[int, float], None]     # (scans done, stamp)


@dataclass
class _Timer:
    totals: dict = field(default_factory=dict)

    def add(self, key: str, seconds: float) -> None:
        self.totals[key] = self.totals.get(key, 0.0) + seconds


def _merge_stretches(stamps: list[float], flags: list[bool], min_duration_s: float
                     ) -> list[tuple[float, float]]:
    """Consecutive flagged updates → (t_start, t_end) stretches lasting at least ``min_duration_s``."""
    out: list[tuple[float, float]] = []
    start = None
    prev = None
    for t, f in zip(stamps, flags):
        if f and start is None:
            start = t
        if not f and start is not None:
            if prev - start >= min_duration_s:
                out.append((start, prev))
            start = None
        prev = t
    if start is not None and prev is not None and prev - start >= min_duration_s:
        out.append((start, prev))
    return out


def run_slam(pairs: Iterable[tuple[Scan, NDArray[np.float64]]], cfg: SlamConfig, *,
             progress: ProgressFn | None = None,
             should_stop: Callable[[], bool] | None = None,
             frontend_process: bool = False, render_out: dict | None = None,
             scan_store: 'ScanStore | None' = None) -> SlamResult:
    """Run the configured filter over (scan, odometry pose) pairs in time order.

    Args:
        pairs: each scan with the raw odometry pose interpolated at its stamp
            (``sync.pair_scans_with_odometry``); a ``PairSource`` for ``frontend_process``.
        cfg: the effective configuration.
        progress: called now and then with (scans processed, current stamp).
        should_stop: polled once per scan (and every 0.1 s while waiting for the front-end
            process); True raises ``Interrupted``.
        frontend_process: run the front end (reading, pairing, ICP, update decision,
            extraction: ``frontend_stream``) in a child process that feeds the filter through
            a bounded queue (``ProcessFrontend``), so both overlap on two cores. Needs
            ``pairs`` to be a ``PairSource`` (else ignored). The results are those of the
            serial path bit for bit: the child runs the same code on the same input.
        render_out: with ``frontend_process``, ask the child to render the occupancy grid and
            the point cloud along the best path too (``mapping.render_pass.RenderPass`` over a
            second read of the log), while the filter runs: the best path's poses are final
            once all particles descend from one ancestor (on Intel within <= 54 updates), and
            are sent as they become final. Filled with ``grid``, ``points``, ``stats`` (for
            run.json ``map_products``) and ``timings`` when the child's render is used; left
            empty (render yourself) when not (loop smoothing on, no child, or the final path
            differs from the poses sent early in any bit).
        scan_store: keep the pairs read in this ``ScanStore`` (for the refinement and the
            render pass after the filter): serially it records ``pairs``; with the front end
            in a child process, the child keeps them under the same budget and sends them
            here with its batches (the same rows, the same drop rule).
    Returns:
        The SlamResult: one pose per scan, the best particle's map, diagnostics.
    Raises:
        ConfigError: unknown algorithm or odometry mode.
        Interrupted: ``should_stop`` returned True.
        StsoslamError: whatever the front end raised (re-raised from the child).
    """
    from stsoslam_offline.filters import FILTERS
    from stsoslam_offline.frontend.extract import frontend_stream

    fcfg = cfg.frontend
    if cfg.filter.algorithm not in FILTERS:
        raise ConfigError(f"unknown algorithm '{cfg.filter.algorithm}'; choose from "
                          + ', '.join(sorted(FILTERS)))
    if fcfg.odometry not in ('raw', 'icp'):
        raise ConfigError(f"frontend.odometry must be 'raw' or 'icp', got '{fcfg.odometry}'")
    fe_times: dict = {}
    remote = None
    # the occlusion-aware life cycle looks at the scan's beams: they travel with the observations
    beams = bool(cfg.filter.landmark_occlusion)
    if frontend_process and isinstance(pairs, PairSource):
        stream_render = (render_out is not None
                         and not (fcfg.loop_closure and getattr(fcfg, 'loop_smoothing', False)))
        remote = ProcessFrontend(pairs, fcfg, should_stop=should_stop,
                                 map_cfg=cfg.map if stream_render else None,
                                 scan_store=scan_store, beams=beams)
        items = remote.items()
        first_scan = remote.first_scan()
        icp = None
    else:
        icp = None
        if fcfg.odometry == 'icp':
            from stsoslam_offline.frontend.scanmatch import IcpOdometry
            icp = IcpOdometry(fcfg)
        pairs = iter(pairs) if scan_store is None else scan_store.record(pairs)
        first = next(pairs, None)
        first_scan = None if first is None else first[0]
        if first is not None:
            # ICP, the update decision and (batched) extraction: the front end reads ahead
            items = _local_items(frontend_stream(itertools.chain([first], pairs), fcfg, icp,
                                                 timings=fe_times), beams=beams)
    try:
        result = _run_filter(cfg, first_scan, items if first_scan is not None else iter(()),
                             icp, remote, fe_times, progress, should_stop)
        if remote is not None and remote.renders:
            t0 = time.perf_counter()
            got = remote.render_result(result.best_trajectory.poses)
            if got is not None:
                render_out.update(grid=got[0], points=got[1], stats=got[2],
                                  timings={**got[3], 'render_wait_s': time.perf_counter() - t0})
        return result
    finally:
        if remote is not None:
            remote.close()


def _with_beams(obs: LandmarkObservations | None, scan: Scan) -> LandmarkObservations | None:
    """``obs`` with the beams of ``scan`` attached (``filter.landmark_occlusion``); None stays None."""
    if obs is None:
        return None
    return dataclasses.replace(obs, beams=ScanBeams.of_scan(scan))


def _local_items(stream: Iterable, beams: bool = False) -> Iterator[tuple]:
    """``FrontendItem`` -> (stamp, raw pose, pose, update, control, observations, degenerate,
    poor matches); degenerate None: the filter loop works it out (``degeneracy.is_degenerate``). ``beams``:
    the observations carry their scan's beams (``_with_beams``)."""
    for it in stream:
        obs = _with_beams(it.observations, it.scan) if beams else it.observations
        yield (it.scan.stamp, it.raw_pose, it.pose, it.update, it.control, obs, None,
               it.poor_matches)


def _run_filter(cfg: SlamConfig, first_scan: Scan | None, items: Iterator[tuple], icp, remote,
                fe_times: dict, progress, should_stop) -> SlamResult:
    """The filter loop of ``run_slam`` over front-end items (local or from the child)."""
    from stsoslam_offline.filters import best_particle_landmarks, make_filter
    from stsoslam_offline.frontend.degeneracy import is_degenerate
    from stsoslam_offline.models.motion import make_motion_model

    fcfg = cfg.frontend
    if first_scan is None:
        raise ConfigError('the log has no scans paired with odometry: nothing to map')
    slam = make_filter(_filter_config_for(cfg, first_scan), make_motion_model(cfg.motion))
    closer = None
    if getattr(fcfg, 'loop_closure', False):
        from stsoslam_offline.frontend.loop_closure import LoopCloser
        closer = LoopCloser(fcfg)
    rng = np.random.default_rng(cfg.filter.seed)
    # the loop closer draws from its own stream, so a run whose loop closure corrects nothing is
    # the run without it, draw for draw
    loop_rng = np.random.default_rng(np.random.SeedSequence([int(cfg.filter.seed), 1]))
    timer = _Timer()

    # per-scan and per-update records in flat growing arrays (memory grows ~100 B per scan)
    trace = SlamTrace(cfg.filter.num_particles)
    n_obs = n_lines = n_corners = 0
    state = None
    last_stamp = None
    t_iter = time.perf_counter()
    streamer = _PoseStreamer(trace, remote) if remote is not None and remote.renders else None

    for i, (stamp, raw_pose, odom_pose, do_update, u, obs, degen, poor) in enumerate(items):
        timer.add('read_sync_s', time.perf_counter() - t_iter)
        if should_stop is not None and should_stop():
            raise Interrupted('interrupted: the run was stopped before the end of the log')
        trace.add_scan(stamp, odom_pose, raw_pose)

        if state is None:
            state = slam.initial_state(cfg.filter.num_particles, np.zeros(3))
        if do_update:
            n_obs += obs.count
            n_lines += int((obs.kind == 1).sum())
            n_corners += int((obs.kind == 0).sum())
            t0 = time.perf_counter()
            if u is None:
                # First scan: the map starts at the robot's first pose; fold in the first
                # observations with zero motion so the first landmarks exist.
                u = np.zeros(3)
            dt = 0.0 if last_stamp is None else max(stamp - last_stamp, 0.0)
            if closer is not None:
                t1, c1 = time.perf_counter(), time.process_time()
                state = closer.correct(slam, state, u, obs, loop_rng, poor)
                timer.add('loop_closure_s', time.perf_counter() - t1)
                timer.add('loop_closure_cpu_s', time.process_time() - c1)
            state, info = slam.step(state, ControlInput(u, dt), obs, rng)
            if closer is not None:
                closer.after_step(info.parents)
            timer.add('filter_s', time.perf_counter() - t0)
            mean = slam.estimate(state)
            w = np.exp(state.log_weights)
            pos = state.poses[:, :2]
            mu = w @ pos
            trace.add_update(stamp, odom_pose, mean, state.poses, info.parents, info.ess,
                             info.fading_mean,
                             float(np.sqrt(max(w @ ((pos - mu) ** 2).sum(axis=1), 0.0))),
                             is_degenerate(obs) if degen is None else degen)
            last_stamp = stamp
            if streamer is not None and (trace.num_updates & 15) == 0:
                streamer.send_final()
        trace.close_scan()
        if progress is not None and (i % 50 == 0):
            progress(i + 1, stamp)
        t_iter = time.perf_counter()

    if state is None:
        raise ConfigError('the log has no scans paired with odometry: nothing to map')
    if remote is not None:
        # the front end ran in the child: its own costs (overlapped with the filter), and the
        # time the filter waited for it
        fe_times = remote.timings
        timer.add('frontend_wait_s', timer.totals.pop('read_sync_s', 0.0))
        timer.add('read_sync_s', fe_times.get('read_sync_s', 0.0))
        timer.add('frontend_process_s', fe_times.get('process_s', 0.0))
        timer.add('frontend_process_cpu_s', fe_times.get('process_cpu_s', 0.0))
        timer.add('frontend_child_total_cpu_s', fe_times.get('child_total_cpu_s', 0.0))
    for key in ('scan_matching_s', 'extraction_s'):      # spent inside the stream, not reading
        timer.add(key, fe_times.get(key, 0.0))
        if remote is None:
            timer.add('read_sync_s', -fe_times.get(key, 0.0))
    timer.add('scan_matching_cpu_s', fe_times.get('scan_matching_cpu_s', 0.0))
    timer.add('extraction_cpu_s', fe_times.get('extraction_cpu_s', 0.0))

    t0 = time.perf_counter()
    best = int(np.argmax(state.log_weights))
    best_path, lineage = trace.trace_ancestry(best)
    upd_stamps = trace.upd_stamps.view()
    filtered_path = None
    if closer is not None and getattr(fcfg, 'loop_smoothing', False) and getattr(closer, 'events', None):
        from stsoslam_offline.frontend.loop_closure import smooth_path
        t1 = time.perf_counter()
        filtered_path = best_path
        best_path = smooth_path(best_path, lineage, closer.events, upd_stamps,
                                angle_weight_m=fcfg.loop_smooth_angle_weight_m)
        timer.add('loop_smoothing_s', time.perf_counter() - t1)
    su = trace.scan_update.view()
    stamps = trace.scan_stamps.to_array()
    rel = geometry.between(trace.upd_odom.view()[su], trace.scan_odom.view())   # odometry since the update
    best_traj = geometry.compose(best_path[su], rel)
    filtered_traj = (None if filtered_path is None
                     else Trajectory(stamps, geometry.compose(filtered_path[su], rel)))
    mean_traj = geometry.compose(trace.upd_mean.view()[su], rel)
    landmarks: MapLandmarks = best_particle_landmarks(state)
    timer.add('trajectory_s', time.perf_counter() - t0)

    degenerate_flags = trace.degenerate.view()
    degenerate = _merge_stretches(upd_stamps.tolist(), degenerate_flags.tolist(), min_duration_s=2.0)
    counts = {
        'scans': trace.num_scans, 'updates': trace.num_updates, 'observations': n_obs,
        'line_observations': n_lines, 'corner_observations': n_corners,
        'landmarks': len(landmarks), 'particles': cfg.filter.num_particles,
        'resamples': int(trace.upd_resampled.view().sum()),
        'degenerate_updates': int(degenerate_flags.sum()),
    }
    if closer is not None:
        counts['loop_checks'] = int(getattr(closer, 'checks', 0))
        counts['loop_corrections'] = int(getattr(closer, 'corrections', 0))
        counts['loop_registrations'] = int(getattr(closer, 'checks', 0))
        counts['loop_corrections_best_path'] = int(
            sum(1 for e in getattr(closer, 'events', ()) if 0 < e.update < len(lineage)
                and lineage[e.update] == e.particle))
        counts['loop_smoothed'] = filtered_path is not None
    if icp is not None and getattr(icp, 'gate', None) is not None:
        counts['icp_gate_refused'] = int(icp.gate.refused)     # ICP matches kept out (frontend.icp_gate)
    if remote is not None and remote.icp_gate_refused is not None:
        counts['icp_gate_refused'] = int(remote.icp_gate_refused)
    return SlamResult(
        trajectory=Trajectory(stamps, mean_traj),
        best_trajectory=Trajectory(stamps, best_traj),
        odometry=Trajectory(stamps, trace.raw_odom.to_array()),
        landmarks=landmarks,
        ess=trace.ess.to_array(), fading=trace.fading.to_array(), update_stamps=upd_stamps.copy(),
        pose_std=trace.pose_std.view()[su],
        degenerate=degenerate, counts=counts, timings_s=dict(timer.totals),
        best_trajectory_filtered=filtered_traj)


class _PoseStreamer:
    """Sends the best path's final scan poses to the front-end process as they become final.

    After update U the best particle at the end of the log descends from one of the current
    particles; once all current particles descend from one particle j at update k (their
    lineages, followed back through the resampling parents, have merged), the best path up to
    update k is that of j, whatever happens later. The scans of those updates get exactly the
    expression ``run_slam`` uses for ``best_trajectory`` at the end (compose of the update's
    pose with the odometry since the update), row for row; ``ProcessFrontend.render_result``
    checks the rows sent against the final path bit for bit.
    """

    def __init__(self, trace: SlamTrace, remote: 'ProcessFrontend') -> None:
        self.trace = trace
        self.remote = remote
        self.decided = -1          # updates <= decided are sent
        self.sent_scans = 0

    def send_final(self) -> None:
        tr = self.trace
        U = tr.num_updates
        if U < 2:
            return
        par = tr.upd_parents.view()
        S = np.arange(tr.num_particles)
        k = U - 1
        while len(S) > 1 and k > self.decided:
            S = np.unique(par[k, S])
            k -= 1
        if len(S) > 1:
            return
        j = int(S[0])                 # the ancestor (index after update k)
        kk = min(k, U - 2)            # the last update whose scans are all recorded
        while k > kk:
            j = int(par[k, j])
            k -= 1
        if kk <= self.decided:
            return
        n_upd = kk - self.decided
        seg = np.empty((n_upd, 3))
        poses = tr.upd_poses.view()
        for m in range(kk, self.decided, -1):
            seg[m - self.decided - 1] = poses[m, j]
            j = int(par[m, j])
        su_all = tr.scan_update.view()
        n_dec = int(np.searchsorted(su_all, kk, side='right'))
        a = self.sent_scans
        su = su_all[a:n_dec]
        rel = geometry.between(tr.upd_odom.view()[su], tr.scan_odom.view()[a:n_dec])
        self.remote.send_poses(geometry.compose(seg[su - (self.decided + 1)], rel))
        self.decided = kk
        self.sent_scans = n_dec


class ScanStore:
    """The first read's (scan, odometry pose) pairs, kept for the passes after the filter (the
    pose-graph refinement, the render pass) so that they need not read and decode the log again.

    ``record(pairs)`` passes the pairs through and keeps them; ``replay()`` yields them again,
    each scan equal to the one read (same field values, float64 ranges and intensities). Ranges
    and intensities that survive a float32 round trip bit for bit (every ROS ``LaserScan``:
    float32 on the wire) are held as float32, others as they are. Memory is bounded: past
    ``budget_mib`` the store drops what it holds and ``replay()`` is no longer available
    (``complete`` False), so the later passes read the log as before.

    Args:
        budget_mib: the most the kept arrays and their objects may take [MiB]; 0: keep nothing.
    """

    _OVERHEAD_B = 400          # per pair: the Scan, its small arrays, the list slots (measured ~350)

    def __init__(self, budget_mib: float) -> None:
        self.budget_b = int(float(budget_mib) * 2 ** 20)
        self.bytes = 0
        self.pairs = 0
        self.dropped_at: int | None = None     # pairs read when the budget ran out
        self.complete = False                  # the whole stream was kept
        self._kept: list | None = [] if self.budget_b > 0 else None
        self._slots = (0, 0)                   # positions of ranges / intensities in a kept row

    @staticmethod
    def _compact(a):
        """``a`` as float32 if that round trip is exact bit for bit (NaN payloads too), else ``a``."""
        if a is None or a.dtype != np.float64:
            return a, False
        a32 = a.astype(np.float32)
        if a32.astype(np.float64).tobytes() == a.tobytes():
            return a32, True
        return a, False

    def record(self, pairs: Iterable) -> Iterator:
        """Yield ``pairs`` unchanged (the very objects), keeping each while the budget lasts.

        A kept scan is its field values (``Scan``'s order), ranges and intensities compacted,
        so that the float64 arrays of the read are not held; ``replay`` builds the Scan again.
        """
        from operator import attrgetter

        from stsoslam_offline.types import Scan
        names = tuple(f.name for f in dataclasses.fields(Scan))
        i_r, i_i = names.index('ranges'), names.index('intensities')
        get = attrgetter(*names)
        for scan, pose in pairs:
            kept = self._kept
            if kept is not None:
                r, r32 = self._compact(scan.ranges)
                it, i32 = self._compact(scan.intensities)
                self.bytes += r.nbytes + (0 if it is None else it.nbytes) + self._OVERHEAD_B
                if self.bytes > self.budget_b:
                    self.dropped_at = self.pairs
                    self._kept = None           # the later passes read the log again
                else:
                    vals = list(get(scan))
                    vals[i_r], vals[i_i] = r, it
                    kept.append((tuple(vals), pose, r32, i32))
            self.pairs += 1
            yield scan, pose
        self.complete = self._kept is not None
        self._slots = (i_r, i_i)

    def replay(self) -> '_Replay':
        """The kept pairs again, in order (only when ``complete`` and not released).

        The iterator also has ``select(index)``: only the pairs at the increasing positions
        ``index``, as (position, scan, pose), without building the Scans in between (the
        refinement's keyframes: 1,866 of Intel's 13,631 scans).
        """
        if not self.complete or self._kept is None:
            raise RuntimeError('ScanStore.replay: the stream was not kept whole')
        return _Replay(self._kept, self._slots)


    def take(self) -> list | None:
        """The rows kept since the last ``take`` (removed from this store), or None once the
        budget ran out. The front-end process sends them to the parent's store (``absorb``)."""
        if self._kept is None:
            return None
        rows = self._kept[:]
        self._kept.clear()
        return rows

    def absorb(self, rows: list | None) -> None:
        """Append rows ``take``n from the front-end process's store; None: that store dropped
        its pairs (over budget), so this one drops what it holds too."""
        if rows is None:
            self._kept = None
        elif self._kept is not None:
            self._kept.extend(rows)

    def state(self) -> tuple:
        """(pairs, bytes, dropped_at, complete, slots): what ``adopt`` takes over."""
        return self.pairs, self.bytes, self.dropped_at, self.complete, self._slots

    def adopt(self, state: tuple) -> None:
        """Take over the counts of the front-end process's store at the end of its stream
        (its ``state()``), after all its rows were ``absorb``ed."""
        self.pairs, self.bytes, self.dropped_at, complete, slots = state
        self.complete = bool(complete) and self._kept is not None
        if not self.complete:
            self._kept = None
        self._slots = tuple(slots)

    @property
    def available(self) -> bool:
        """Whether ``replay()`` can serve a pass (the whole stream kept, not released)."""
        return self.complete and self._kept is not None

    def release(self) -> None:
        """Drop the kept pairs (after the last pass that needs them)."""
        self._kept = None

    def summary(self) -> dict:
        """For run.json: pairs seen, MiB kept, whether replayed passes could use it."""
        return {'pairs': self.pairs, 'kept_mib': round(self.bytes / 2 ** 20, 1),
                'budget_mib': round(self.budget_b / 2 ** 20, 1), 'complete': self.complete,
                'dropped_at_pair': self.dropped_at}



class _Replay:
    """``ScanStore.replay()``'s iterator of (scan, pose) pairs, plus ``select``."""

    def __init__(self, kept: list, slots: tuple[int, int]) -> None:
        self._kept, self._slots = kept, slots
        self._it = None

    def _pair(self, row):
        from stsoslam_offline.types import Scan
        vals, pose, r32, i32 = row
        if r32 or i32:
            i_r, i_i = self._slots
            vals = list(vals)
            if r32:
                vals[i_r] = vals[i_r].astype(np.float64)
            if i32:
                vals[i_i] = vals[i_i].astype(np.float64)
        return Scan(*vals), pose

    def __iter__(self):
        return self

    def __next__(self):
        if self._it is None:
            self._it = iter(self._kept)
        return self._pair(next(self._it))

    def select(self, index) -> Iterator:
        """(position, scan, pose) of the kept pairs at the increasing positions ``index``
        (positions past the end are left out)."""
        n = len(self._kept)
        for i in index:
            i = int(i)
            if i >= n:
                return
            yield (i, *self._pair(self._kept[i]))


class PairSource:
    """A picklable recipe for a run's (scan, odometry pose) pairs: iterating it calls
    ``fn(*args, meta_out)``, a generator that yields the pairs and fills ``meta_out`` (a dict)
    at its end (``mapjob.paired_scans``). ``run_slam(..., frontend_process=True)`` sends the
    recipe to the front-end process, which opens the log itself; ``meta_out`` is then filled
    from the child's copy when the stream ends."""

    def __init__(self, fn: Callable, args: tuple = (), meta_out: dict | None = None) -> None:
        self.fn = fn
        self.args = tuple(args)
        self.meta_out = meta_out if meta_out is not None else {}

    def __iter__(self) -> Iterator:
        return iter(self.fn(*self.args, self.meta_out))


_BATCH = 64          # front-end items per message
_QUEUE_BATCHES = 4   # messages in flight at most (bounded memory: <= 256 items + one batch)
_POLL_S = 0.1        # the parent's stop-poll period while it waits for the child
_RENDER_BUFFER_SCANS = 4096   # scans the child's render holds for their poses, at most


def parallel_default(requested: bool | None = None) -> bool:
    """Whether a run should use a second process (front end beside the filter).

    ``requested`` (True / False: ``map --parallel`` / ``--serial``) wins; else the environment
    variable ``STSOSLAM_PARALLEL`` (``0`` / ``1``); else False. Serial is the default because
    the two processes together hold more memory and it grows faster with the log (Intel ×10
    vs ×1: 1.58× summed over both processes, against issue 6's < 1.5×; benchmarks/longlog),
    while one process stays flat. Even when asked for, a run stays serial when this process
    may use only one CPU, inside a batch task (``stsoslam_offline.batch`` marks its local and
    Dask workers ``_IN_RUN``: a batch already runs one log per core) and in a daemonic
    multiprocessing child — except when ``requested`` is True explicitly.
    """
    import multiprocessing as mp
    import os
    import sys

    if requested is not None:
        return bool(requested)
    env = os.environ.get('STSOSLAM_PARALLEL', '').strip().lower()
    if env not in ('1', 'true', 'yes', 'on'):
        return False
    batch = sys.modules.get('stsoslam_offline.batch')
    if batch is not None and getattr(batch, '_IN_RUN', False):
        return False
    if mp.current_process().daemon:
        return False
    try:
        ncpu = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        ncpu = os.cpu_count() or 1
    return ncpu >= 2


class _ChildRender:
    """The render pass inside the front-end process, fed with the best path's final poses as
    the parent sends them (``pose_q``: ('poses', (n, 3)) chunks in scan order, then ('done',
    total scans)).

    The scans come from the front end's own read of the log (``keep``: every scan the front
    end reads, in order), held until their poses arrive — on Intel at most a few hundred
    (the queue's <= 256 scans plus the lineages' lag). Should more than ``_RENDER_BUFFER_SCANS``
    wait (poses that stay undecided for long), the buffer is dropped and the pass reads the log
    a second time from the next scan to render on (``source`` iterated again, the scans before
    it skipped): memory stays bounded either way, and the scans are the same.
    """

    def __init__(self, source: PairSource, map_cfg, pose_q, hold: int = _RENDER_BUFFER_SCANS) -> None:
        from collections import deque

        from stsoslam_offline.mapping.render_pass import RenderPass
        self.pass_ = RenderPass(map_cfg)
        self._source = source
        self.scans: deque = deque()         # scans read by the front end, not yet rendered
        self.pairs = None                   # the second read, once the buffer overflowed
        self.buffer_max = 0                 # most scans held at once (run.json)
        self.reread_from: int | None = None  # scan index the second read started at
        self.pose_q = pose_q
        self.hold = hold                   # at most this many scans held (_RENDER_BUFFER_SCANS)
        self.poses: deque = deque()        # (n, 3) chunks not yet used
        self.offset = 0                    # rows of poses[0] already used
        self.total: int | None = None      # scans in the run (known at 'done')
        self.done_scans = 0
        self.busy_s = 0.0
        self.busy_cpu_s = 0.0

    def keep(self, scan: Scan) -> None:
        """The front end read ``scan`` (the next scan of the log): hold it until its pose comes."""
        if self.pairs is not None:
            return                          # rendering from the second read
        self.scans.append(scan)
        n = len(self.scans)
        if n > self.buffer_max:
            self.buffer_max = n
        if n > self.hold:
            self.scans.clear()
            self.reread_from = self.done_scans
            self.pairs = itertools.islice(iter(PairSource(self._source.fn, self._source.args, {})),
                                          self.done_scans, None)

    def _take(self, block: bool, timeout: float = 0.5) -> bool:
        """Move what the parent sent into ``poses``; True if anything came."""
        import queue
        got = False
        while True:
            try:
                msg = self.pose_q.get(block=block and not got, timeout=timeout)
            except queue.Empty:
                return got
            got = True
            if msg[0] == 'poses':
                self.poses.append(msg[1])
            else:
                self.total = int(msg[1])

    def finished(self) -> bool:
        return self.total is not None and self.done_scans >= self.total

    def work(self, budget_s: float, block: bool = False) -> None:
        """Render the scans whose poses have arrived, for at most ``budget_s`` seconds."""
        import time as _time
        self._take(block)
        w0, c0 = _time.perf_counter(), _time.process_time()
        t_end = w0 + budget_s
        while self.poses and not self.finished():
            chunk = self.poses[0]
            scan = self.scans.popleft() if self.pairs is None else next(self.pairs)[0]
            self.pass_.add(scan, chunk[self.offset])
            self.done_scans += 1
            self.offset += 1
            if self.offset >= chunk.shape[0]:
                self.poses.popleft()
                self.offset = 0
            if (self.done_scans & 15) == 0 and _time.perf_counter() > t_end:
                break
        self.busy_s += _time.perf_counter() - w0
        self.busy_cpu_s += _time.process_time() - c0

    def result(self) -> tuple:
        import time as _time
        w0, c0 = _time.perf_counter(), _time.process_time()
        stats: dict = {}
        grid, points = self.pass_.finish(stats)
        self.pairs = None           # closes the second reader, if there was one
        self.busy_s += _time.perf_counter() - w0
        self.busy_cpu_s += _time.process_time() - c0
        return grid, points, stats


def _frontend_worker(source: PairSource, fcfg, q, parent_pid: int, map_cfg=None,
                     pose_q=None, render_hold: int = _RENDER_BUFFER_SCANS,
                     store_mib: float = 0.0, beams: bool = False) -> None:
    """Child process: run ``frontend_stream`` and put its items on ``q`` in batches; with
    ``map_cfg`` also the render pass along the poses the parent sends on ``pose_q``, in the
    time the front end would otherwise wait for the filter (the queue is full). With
    ``store_mib`` > 0 the pairs read are kept in a ``ScanStore`` of that budget and its rows go
    to the parent with each batch (the parent's ``ScanStore.absorb``), so that the
    refinement and the render there replay them instead of reading the log again. ``beams``:
    the observations carry their scan's beams (``_with_beams``), as in the serial path.

    Messages: ('first', Scan | None), then ('batch', stamps (n,), raw (n, 3), pose (n, 3),
    update (n,) bool, controls [n], observations [n], degenerate flags [n], poor ICP matches
    (n,) int, store rows (list | None; None also when no store)) ..., then ('end', timings, meta_out,
    icp_gate_refused, store rows, store state | None), then with a render ('render', grid,
    points, stats, timings); or ('error', exception) at any point.
    """
    import os
    import queue
    import signal
    import time as _time

    # Ctrl-C reaches the whole process group: the parent decides, and terminates us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    render = None
    import multiprocessing as mp
    parent = mp.parent_process()      # works for fork and forkserver / spawn alike

    def parent_alive() -> bool:
        return parent.is_alive() if parent is not None else os.getppid() == parent_pid

    def put(msg) -> None:
        while True:
            if render is not None and render.poses:
                try:
                    q.put(msg, block=False)
                    return
                except queue.Full:    # the filter is behind: render meanwhile
                    render.work(0.02)
                    continue
            try:
                q.put(msg, timeout=0.05 if render is not None else 0.5)
                return
            except queue.Full:
                if not parent_alive():
                    os._exit(1)
                if render is not None:
                    render.work(0.0)     # takes what the parent sent (renders a little)

    try:
        if map_cfg is not None:
            render = _ChildRender(source, map_cfg, pose_q, render_hold)
        from stsoslam_offline.frontend.degeneracy import is_degenerate
        from stsoslam_offline.frontend.extract import frontend_stream
        w0, c0 = _time.perf_counter(), _time.process_time()
        icp = None
        if fcfg.odometry == 'icp':
            from stsoslam_offline.frontend.scanmatch import IcpOdometry
            icp = IcpOdometry(fcfg)
        tm: dict = {}
        buf: list = []
        store = ScanStore(store_mib) if store_mib > 0 else None

        def send() -> None:
            n = len(buf)
            stamps = np.fromiter((b.scan.stamp for b in buf), float, n)
            raw = np.array([b.raw_pose for b in buf], float).reshape(n, 3)
            pose = np.array([b.pose for b in buf], float).reshape(n, 3)
            upd = np.fromiter((b.update for b in buf), bool, n)
            # the degeneracy flag depends on the observations only: worked out here, off the
            # filter's critical path
            degen = [is_degenerate(b.observations) if b.update else None
                     for b in buf]
            put(('batch', stamps, raw, pose, upd, [b.control for b in buf],
                 [_with_beams(b.observations, b.scan) if beams else b.observations
                  for b in buf], degen,
                 np.fromiter((b.poor_matches for b in buf), np.int64, n),
                 None if store is None else store.take()))
            buf.clear()

        def timed(it):
            """The pairs, with the time spent producing them (reading + pairing) counted."""
            while True:
                w = _time.perf_counter()
                try:
                    pair = next(it)
                except StopIteration:
                    tm['read_sync_s'] = tm.get('read_sync_s', 0.0) + _time.perf_counter() - w
                    return
                tm['read_sync_s'] = tm.get('read_sync_s', 0.0) + _time.perf_counter() - w
                if render is not None:
                    render.keep(pair[0])
                yield pair

        pairs = timed(iter(source))
        if store is not None:
            pairs = store.record(pairs)
        head = next(pairs, None)
        # the first scan goes out at once (the filter is built from it), before the stream's
        # read-ahead buffers a batch of updates
        put(('first', None if head is None else head[0]))
        if head is not None:
            for item in frontend_stream(itertools.chain([head], pairs), fcfg, icp, timings=tm):
                buf.append(item)
                if len(buf) >= _BATCH:
                    send()
        if buf:
            send()
        total_w, total_c = _time.perf_counter() - w0, _time.process_time() - c0
        tm['process_s'], tm['process_cpu_s'] = total_w, total_c
        tm['child_total_cpu_s'] = _time.process_time()     # incl. start-up (imports)
        gate = getattr(icp, 'gate', None) if icp is not None else None
        put(('end', tm, source.meta_out, None if gate is None else int(gate.refused),
             None if store is None else store.take(), None if store is None else store.state()))
        if render is not None:
            while not render.finished():
                if not parent_alive():
                    os._exit(1)
                render.work(0.5, block=True)
            grid, points, stats = render.result()
            put(('render', grid, points, stats,
                 {'render_process_s': render.busy_s, 'render_process_cpu_s': render.busy_cpu_s,
                  'child_total_cpu_s': _time.process_time(),
                  # scans held for their poses at most; the scan a second read started at
                  'buffered_scans_max': render.buffer_max,
                  'second_read_from_scan': render.reread_from}))
    except BaseException as err:  # noqa: BLE001 - everything goes back to the parent
        put(('error', picklable_error(err, 'front-end process')))
    finally:
        q.close()
        q.join_thread()


class ProcessFrontend:
    """The front end (``frontend_stream``) in a child process, feeding the filter.

    The child opens the log itself (``source`` is pickled to it, or inherited by fork), runs
    reading, pairing, ICP, the update decision and batched extraction, and sends its items in
    batches of 64 through a ``multiprocessing.Queue`` of at most 4 batches, so the front end
    runs at most ~256 scans ahead and memory stays flat. Errors raised in the child are
    re-raised in the parent; ``close()`` (always called by ``run_slam``) terminates the child,
    so an interrupted run stops within the stop-poll period (0.1 s) plus the child's exit.

    Start method: ``fork`` when this process has a single thread (no module re-import: the
    child starts in milliseconds), else ``forkserver`` / ``spawn``.
    """

    def __init__(self, source: PairSource, fcfg, should_stop: Callable[[], bool] | None = None,
                 map_cfg=None, scan_store: 'ScanStore | None' = None, beams: bool = False) -> None:
        import multiprocessing as mp
        import os
        import threading

        methods = mp.get_all_start_methods()
        if 'fork' in methods and threading.active_count() == 1:
            ctx = mp.get_context('fork')
        else:
            ctx = mp.get_context('forkserver' if 'forkserver' in methods else 'spawn')
        self._source = source
        self._should_stop = should_stop
        self._store = scan_store
        self._q = ctx.Queue(maxsize=_QUEUE_BATCHES)
        self._pose_q = ctx.Queue() if map_cfg is not None else None
        self.renders = map_cfg is not None
        self._sent: list[np.ndarray] = []
        self._proc = ctx.Process(target=_frontend_worker,
                                 args=(source, fcfg, self._q, os.getpid(), map_cfg, self._pose_q,
                                       _RENDER_BUFFER_SCANS,    # the parent's value, whatever the start method
                                       0.0 if scan_store is None else scan_store.budget_b / 2 ** 20,
                                       beams),
                                 name='stsoslam-frontend', daemon=True)
        self._proc.start()
        try:
            self._first = self._get()
        except BaseException:
            self.close()
            raise
        self.timings: dict = {}
        self.icp_gate_refused: int | None = None

    def _get(self):
        import queue

        from stsoslam_offline.errors import StsoslamError
        while True:
            if self._should_stop is not None and self._should_stop():
                raise Interrupted('interrupted: the run was stopped before the end of the log')
            try:
                msg = self._q.get(timeout=_POLL_S)
            except queue.Empty:
                if not self._proc.is_alive():
                    try:          # a last message may have arrived just before it exited
                        msg = self._q.get(timeout=_POLL_S)
                    except queue.Empty:
                        raise StsoslamError('the front-end process ended unexpectedly (exit code '
                                            f'{self._proc.exitcode})') from None
                else:
                    continue
            if msg[0] == 'error':
                raise msg[1]
            return msg

    def first_scan(self) -> Scan | None:
        """The log's first scan (None: the log has no paired scans)."""
        return self._first[1]

    def items(self) -> Iterator[tuple]:
        """(stamp, raw pose (3,), pose (3,), update, control (3,) | None, observations | None,
        degenerate flag | None, poor ICP matches) per scan, in log order; at the end ``timings`` / ``icp_gate_refused`` and the
        source's ``meta_out`` are filled from the child."""
        while True:
            msg = self._get()
            if msg[0] == 'end':
                _, self.timings, meta, self.icp_gate_refused, rows, state = msg
                self._source.meta_out.update(meta)
                if self._store is not None:
                    self._store.absorb(rows)
                    self._store.adopt(state)
                if not self.renders:
                    self._proc.join(5.0)      # it exits once the queue is flushed
                return
            _, stamps, raw, pose, upd, ctrl, obs, degen, poor, rows = msg
            if self._store is not None:
                self._store.absorb(rows)
            for k in range(stamps.shape[0]):
                yield (float(stamps[k]), raw[k], pose[k], bool(upd[k]), ctrl[k], obs[k], degen[k],
                       int(poor[k]))

    def send_poses(self, poses: np.ndarray) -> None:
        """Final robot poses (n, 3) of the next scans, in scan order, for the child's render."""
        if self.renders and poses.shape[0]:
            poses = np.ascontiguousarray(poses, float)
            self._sent.append(poses)
            self._pose_q.put(('poses', poses))

    def render_result(self, final_poses: np.ndarray) -> tuple | None:
        """Send the rest of ``final_poses`` (one per scan) and wait for the child's render.

        Returns:
            (OccupancyGrid, (K, 2) cloud points, stats for run.json, timings) — or None when
            the poses sent early differ from ``final_poses`` in any bit (then the caller renders
            itself; the child's pass is abandoned).
        """
        if not self.renders:
            return None
        n_sent = sum(c.shape[0] for c in self._sent)
        sent = np.concatenate(self._sent) if self._sent else np.zeros((0, 3))
        if n_sent > final_poses.shape[0] or sent.tobytes() != np.ascontiguousarray(
                final_poses[:n_sent], float).tobytes():
            return None
        self.send_poses(final_poses[n_sent:])
        self._pose_q.put(('done', final_poses.shape[0]))
        msg = self._get()
        if msg[0] != 'render':
            return None
        self._proc.join(5.0)
        # the child took every pose: let this side's feeder thread end now (a later fork, e.g.
        # mapjob's plot helper, then starts from a single-threaded process)
        self._pose_q.close()
        self._pose_q.join_thread()
        self._pose_q = None
        return msg[1], msg[2], msg[3], msg[4]

    def close(self) -> None:
        """Stop the child (if still running) and release the queue; idempotent."""
        p = self._proc
        if p.is_alive():
            p.terminate()
            p.join(1.0)
            if p.is_alive():
                p.kill()
                p.join(1.0)
        else:
            p.join(0)
        self._q.close()
        self._q.cancel_join_thread()
        if self._pose_q is not None:
            self._pose_q.close()
            self._pose_q.cancel_join_thread()


def _filter_config_for(cfg: SlamConfig, scan: Scan):
    """The filter section with the sensor's range and field of view filled in where unset,
    so the landmark life cycle knows where a landmark should have been seen (pruning)."""
    fc = cfg.filter
    changes = {}
    if fc.sensor_max_range_m is None:
        changes['sensor_max_range_m'] = float(min(cfg.frontend.max_range_m, scan.range_max))
    if fc.sensor_fov_deg >= 360.0:
        fov = math.degrees(abs(scan.angle_increment) * max(scan.ranges.shape[0] - 1, 1))
        changes['sensor_fov_deg'] = float(min(max(fov, 1.0), 360.0))
    return dataclasses.replace(fc, **changes) if changes else fc


def _trace_ancestry(poses: list[NDArray], parents: list[NDArray | None], last: int, *,
                    with_lineage: bool = False):
    """The path of particle ``last`` through the updates, following resampling parents back.

    ``parents[k][j]`` is the particle index before update k that particle j after it
    descends from (None: no resampling, identity).

    Returns:
        (U, 3) the poses; with ``with_lineage`` also (U,) the particle's index *before* each
        update's step (what a loop correction applied before that step was keyed by).
    """
    U = len(poses)
    out = np.empty((U, 3))
    lineage = np.empty(U, np.intp)
    j = last
    for k in range(U - 1, -1, -1):
        out[k] = poses[k][j]
        p = parents[k]
        if p is not None:
            j = int(p[j])
        lineage[k] = j
    return (out, lineage) if with_lineage else out


def iter_with_stop(it: Iterable, should_stop: Callable[[], bool]) -> Iterator:
    """Pass items through until ``should_stop()`` — for streams consumed outside run_slam."""
    for item in it:
        if should_stop():
            raise Interrupted('interrupted')
        yield item


__all__ = ['run_slam', 'PairSource', 'ProcessFrontend', 'parallel_default', 'LandmarkObservations']
