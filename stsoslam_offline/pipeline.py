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
from stsoslam_offline.errors import ConfigError, Interrupted
from stsoslam_offline.trajectory_store import SlamTrace
from stsoslam_offline.types import (
    ControlInput, LandmarkObservations, MapLandmarks, Scan, SlamResult, Trajectory,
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
             should_stop: Callable[[], bool] | None = None) -> SlamResult:
    """Run the configured filter over (scan, odometry pose) pairs in time order.

    Args:
        pairs: each scan with the raw odometry pose interpolated at its stamp
            (``sync.pair_scans_with_odometry``).
        cfg: the effective configuration.
        progress: called now and then with (scans processed, current stamp).
        should_stop: polled once per scan; True raises ``Interrupted``.
    Returns:
        The SlamResult: one pose per scan, the best particle's map, diagnostics.
    Raises:
        ConfigError: unknown algorithm or odometry mode.
        Interrupted: ``should_stop`` returned True.
    """
    from stsoslam_offline.filters import FILTERS, best_particle_landmarks, make_filter
    from stsoslam_offline.frontend.degeneracy import degenerate_directions
    from stsoslam_offline.frontend.extract import frontend_stream
    from stsoslam_offline.models.motion import make_motion_model

    fcfg = cfg.frontend
    if cfg.filter.algorithm not in FILTERS:
        raise ConfigError(f"unknown algorithm '{cfg.filter.algorithm}'; choose from "
                          + ', '.join(sorted(FILTERS)))
    if fcfg.odometry not in ('raw', 'icp'):
        raise ConfigError(f"frontend.odometry must be 'raw' or 'icp', got '{fcfg.odometry}'")
    icp = None
    if fcfg.odometry == 'icp':
        from stsoslam_offline.frontend.scanmatch import IcpOdometry
        icp = IcpOdometry(fcfg)

    pairs = iter(pairs)
    first = next(pairs, None)
    if first is None:
        raise ConfigError('the log has no scans paired with odometry: nothing to map')
    slam = make_filter(_filter_config_for(cfg, first[0]), make_motion_model(cfg.motion))
    closer = None
    if getattr(fcfg, 'loop_closure', False):
        from stsoslam_offline.frontend.loop_closure import LoopCloser
        closer = LoopCloser(fcfg)
    pairs = itertools.chain([first], pairs)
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

    # ICP, the update decision and (batched) extraction: the front end reads ahead of the filter
    fe_times: dict = {}
    for i, item in enumerate(frontend_stream(pairs, fcfg, icp, timings=fe_times)):
        timer.add('read_sync_s', time.perf_counter() - t_iter)
        if should_stop is not None and should_stop():
            raise Interrupted('interrupted: the run was stopped before the end of the log')
        scan, odom_pose, raw_pose = item.scan, item.pose, item.raw_pose
        trace.add_scan(scan.stamp, odom_pose, raw_pose)

        if state is None:
            state = slam.initial_state(cfg.filter.num_particles, np.zeros(3))
        do_update, u = item.update, item.control
        if do_update:
            obs = item.observations
            n_obs += obs.count
            n_lines += int((obs.kind == 1).sum())
            n_corners += int((obs.kind == 0).sum())
            t0 = time.perf_counter()
            if u is None:
                # First scan: the map starts at the robot's first pose; fold in the first
                # observations with zero motion so the first landmarks exist.
                u = np.zeros(3)
            dt = 0.0 if last_stamp is None else max(scan.stamp - last_stamp, 0.0)
            if closer is not None:
                t1, c1 = time.perf_counter(), time.process_time()
                state = closer.correct(slam, state, u, obs, loop_rng)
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
            trace.add_update(scan.stamp, odom_pose, mean, state.poses, info.parents, info.ess,
                             info.fading_mean,
                             float(np.sqrt(max(w @ ((pos - mu) ** 2).sum(axis=1), 0.0))),
                             bool(degenerate_directions(obs).degenerate))
            last_stamp = scan.stamp
        trace.close_scan()
        if progress is not None and (i % 50 == 0):
            progress(i + 1, scan.stamp)
        t_iter = time.perf_counter()

    if state is None:
        raise ConfigError('the log has no scans paired with odometry: nothing to map')
    for key in ('scan_matching_s', 'extraction_s'):      # spent inside the stream, not reading
        timer.add(key, fe_times.get(key, 0.0))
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
    return SlamResult(
        trajectory=Trajectory(stamps, mean_traj),
        best_trajectory=Trajectory(stamps, best_traj),
        odometry=Trajectory(stamps, trace.raw_odom.to_array()),
        landmarks=landmarks,
        ess=trace.ess.to_array(), fading=trace.fading.to_array(), update_stamps=upd_stamps.copy(),
        pose_std=trace.pose_std.view()[su],
        degenerate=degenerate, counts=counts, timings_s=dict(timer.totals),
        best_trajectory_filtered=filtered_traj)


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


__all__ = ['run_slam', 'LandmarkObservations']
