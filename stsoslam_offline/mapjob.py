"""The ``map`` job: one log in, one finished run folder out (used by ``cli map`` and ``batch``).

The folder appears under its final name only when everything in it is written:
work happens in ``OUT.partial/`` (holding a ``PARTIAL`` marker that says why it is
unfinished), which is renamed to ``OUT`` at the end. An interrupted or failed run
therefore never looks complete, and a rerun redoes it.

Output folder (CONVENTIONS §10, issue 4/5): ``trajectory.tum`` (best particle's path,
one pose per scan, refined by the pose graph unless ``refine.posegraph`` is off),
``trajectory_unrefined.tum`` (that path as filtered, when refined),
``trajectory_filtered.tum`` (weighted-mean estimate),
``odometry.tum`` (raw odometry at the scan stamps), ``landmarks.geojson`` /
``landmarks.csv``, ``map.pgm`` + ``map.yaml``, ``map.png``, ``map.dxf``,
``cloud.ply``, ``walls.ply``, ``uncertainty.png``, ``report.html`` / ``report.md``,
``config.yaml`` and ``run.json``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np

from stsoslam_offline import __version__
from stsoslam_offline.config import SlamConfig, dump_yaml, to_dict
from stsoslam_offline.errors import OutputError, StsoslamError, stop_in_chain

PARTIAL_MARKER = 'PARTIAL'
COMPLETE_MARKER = 'run.json'


def input_checksum(path: Path) -> str:
    """sha256 over the log's bytes (a ROS 2 bag folder: over its files, by name)."""
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob('*') if p.is_file()) if path.is_dir() else [path]
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        with open(f, 'rb') as fh:
            for block in iter(lambda: fh.read(1 << 20), b''):
                h.update(block)
    return h.hexdigest()


def config_checksum(cfg: SlamConfig) -> str:
    return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True).encode()).hexdigest()


def atomic_write_text(path: Path, text: str) -> None:
    from stsoslam_offline.atomic import atomic_open
    with atomic_open(path, 'w') as fh:
        fh.write(text)


def prepare_output(out: Path, force: bool) -> Path:
    """Check ``out`` may be written and return the fresh ``OUT.partial`` work folder."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f'{out}: exists and is not a folder')
    if out.is_dir() and any(out.iterdir()) and not force:
        raise OutputError(f'{out}: folder exists and is not empty (use --force to replace it)')
    work = out.with_name(out.name + '.partial')
    try:
        if work.exists():
            shutil.rmtree(work)
        work.mkdir(parents=True)
        (work / PARTIAL_MARKER).write_text('run started; not finished\n')
    except OSError as err:
        raise OutputError(f'{work}: cannot create the output folder: {err.strerror or err}') from err
    return work


def finish_output(work: Path, out: Path) -> None:
    """Rename the finished work folder into place (replacing an old ``out`` under --force)."""
    (work / PARTIAL_MARKER).unlink(missing_ok=True)
    old = None
    try:
        if out.exists():
            old = out.with_name(out.name + f'.old-{os.getpid()}')
            os.replace(out, old)
        os.replace(work, out)
    except OSError as err:
        raise OutputError(f'{out}: cannot move the finished run into place: {err.strerror or err}') from err
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def mark_partial(work: Path, reason: str) -> None:
    try:
        (work / PARTIAL_MARKER).write_text(f'unfinished: {reason}\n')
    except OSError:
        pass


def is_complete(out: Path) -> bool:
    return (Path(out) / COMPLETE_MARKER).is_file() and not (Path(out) / PARTIAL_MARKER).exists()


def release_free_memory() -> None:
    """gc + glibc ``malloc_trim`` (``mapping.exports.release_free_memory``): between the
    stages, the SLAM stage's freed particle maps and loop-closure data go back first."""
    from stsoslam_offline.mapping.exports import release_free_memory as release
    release()


def paired_scans(log_path: Path, cfg: SlamConfig, meta_out: dict | None = None):
    """Open the log and yield (scan, odometry pose) pairs; fills ``meta_out['metadata']`` at the end."""
    import formats
    from stsoslam_offline.sync import pair_scans_with_odometry

    icfg = cfg.input
    with formats.open_log(log_path, format=icfg.format, scan_topic=icfg.scan_topic,
                          odom_topic=icfg.odom_topic, lenient=icfg.lenient) as log:
        pairer = pair_scans_with_odometry(log.records())
        for scan, pose in pairer:
            if icfg.max_range_m is not None and icfg.max_range_m < scan.range_max:
                scan = _clip_range(scan, icfg.max_range_m)
            yield scan, pose
        if meta_out is not None:
            meta_out['metadata'] = log.metadata()
            meta_out['pairing'] = getattr(pairer, 'stats', None)


def _clip_range(scan, max_range: float):
    return dataclasses.replace(scan, range_max=float(max_range))


def run_map(log_path: Path, out: Path, cfg: SlamConfig, *, force: bool = False,
            progress: Callable[[int, float], None] | None = None,
            should_stop: Callable[[], bool] | None = None,
            relations: Path | None = None, groundtruth: Path | None = None,
            floorplan: Path | None = None, parallel: bool | None = None) -> dict:
    """Map one log into ``out``; returns the run summary (what ``run.json`` holds).

    Args:
        parallel: run the front end in a second process beside the filter
            (``pipeline.ProcessFrontend``; identical results). None: ``pipeline.parallel_default``
            decides (`map --parallel` / `--serial`, env ``STSOSLAM_PARALLEL=0|1``; serial by default).

    Raises:
        StsoslamError: bad input, bad config, unwritable output, or interruption
            (then ``OUT.partial/PARTIAL`` says so and ``OUT`` is untouched).
    """
    from stsoslam_offline.pipeline import run_slam

    log_path = Path(log_path)
    out = Path(out)
    if not log_path.exists():
        raise StsoslamError(f'{log_path}: no such file or folder')
    work = prepare_output(out, force)
    t_start = time.perf_counter()
    try:
        summary = _run_into(work, log_path, cfg, run_slam, progress, should_stop,
                            relations, groundtruth, floorplan, parallel=parallel)
        summary['timings_s']['total_s'] = time.perf_counter() - t_start
        atomic_write_text(work / 'run.json', json.dumps(summary, indent=2, default=_json_default))
        finish_output(work, out)
        return summary
    except OSError as err:
        # A full disk or a vanished folder while writing the run: one clear line, never a
        # traceback; the unfinished folder keeps its PARTIAL marker.
        mark_partial(work, f'{type(err).__name__}: {err}')
        where = err.filename or work
        verb = 'cannot write' if str(where).startswith(str(work)) else 'cannot read'
        raise OutputError(f'{where}: {verb}: {err.strerror or err}') from err
    except BaseException as err:  # noqa: BLE001 - the marker must say why, whatever stopped us
        stop = stop_in_chain(err)
        if stop is not None and stop is not err:
            mark_partial(work, f'{type(stop).__name__}: {stop}')
            raise stop from err
        mark_partial(work, f'{type(err).__name__}: {err}')
        raise


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, '__dataclass_fields__'):
        return dataclasses.asdict(o)
    return str(o)


def _metadata_dict(meta) -> dict:
    if meta is None:
        return {}
    d = dataclasses.asdict(meta)
    skipped = d.pop('skipped', []) or []
    d['skipped_count'] = getattr(meta, 'skipped_total', len(skipped))
    d['skipped_first'] = skipped[:20]
    return d


def _run_into(work: Path, log_path: Path, cfg: SlamConfig, run_slam, progress, should_stop,
              relations, groundtruth, floorplan, parallel: bool | None = None) -> dict:
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    checksum = input_checksum(log_path)
    timings['checksum_s'] = time.perf_counter() - t0

    meta: dict = {}
    t0 = time.perf_counter()
    from stsoslam_offline.pipeline import PairSource, parallel_default
    execution = {'frontend_process': parallel_default(parallel)}
    # with the front end in a second process, that process also renders the grid and cloud
    # along the best path while the filter runs (not when the refinement will move the path)
    streamed: dict | None = {} if execution['frontend_process'] and not cfg.refine.posegraph else None
    # the run keeps the scans it read (bounded: frontend.reuse_scans_mib) for the refinement
    # and the render pass below, instead of reading and decoding the log again; with the
    # front end in a second process that process keeps them and sends them here (not when it
    # renders itself: then nothing here reads the log again)
    store = None
    if streamed is None and getattr(cfg.frontend, 'reuse_scans_mib', 0) > 0:
        from stsoslam_offline.pipeline import ScanStore
        store = ScanStore(cfg.frontend.reuse_scans_mib)
    source = PairSource(paired_scans, (log_path, cfg), meta)
    result = run_slam(source, cfg, progress=progress,
                      should_stop=should_stop, frontend_process=execution['frontend_process'],
                      render_out=streamed, scan_store=store)
    execution['render_in_frontend_process'] = bool(streamed)
    timings['slam_s'] = time.perf_counter() - t0
    timings.update({f'slam.{k}': v for k, v in result.timings_s.items()})
    release_free_memory()     # the filter's working set is garbage now: give it back first

    # uncertainty.png and map.png in a forked helper (map.helper_process: matplotlib's import
    # and the two figures, ~2 s CPU, beside the refinement, the render and the exports instead
    # of after them; None: drawn here). With the render here (not in the front-end process)
    # the helper also renders the point cloud along the final path and writes cloud.ply
    # while this process renders the grid. Forked now, it waits until the refinement's loop
    # search (whose own helper uses the second CPU) is over: ``go`` at its first
    # optimisation (on Intel, drawing at once cost the refinement more than it gained).
    cloud_from = None
    if not streamed and 'ply' in set(cfg.map.exports):
        cloud_from = (log_path, store if store is not None and store.available else None)
    figures = (_FigureHelper.start(work, result, cfg, cloud_from)
               if cfg.map.helper_process else None)
    try:
        # Pose-graph refinement (refine.posegraph; stsoslam_offline.posegraph): the best path
        # and the landmark map are replaced by the refined ones before anything is drawn from
        # them; the filter's own path is kept as trajectory_unrefined.tum. With
        # refine.helper_process the landmark re-fit finishes in a helper during the render.
        unrefined = refine_stats = pending = None
        if cfg.refine.posegraph:
            result, unrefined, refine_stats, pending = refine_run(
                log_path, cfg, result, should_stop,
                pairs=store.replay() if store is not None and store.available else None,
                on_phase=None if figures is None else figures.on_phase,
                landmarks_later=figures is not None)
            timings['refine_s'] = refine_stats['timings_s']['total_s']
            timings['refine_cpu_s'] = refine_stats['timings_s']['total_cpu_s']
            release_free_memory()
        if figures is not None:
            # the helper moves the landmarks (then renders the cloud) while this process
            # renders the grid
            figures.go()
            figures.send_final(result.best_trajectory.poses if figures.renders_cloud else None,
                               None if pending is None else pending.landmarks_inputs)
        elif pending is not None:
            result = dataclasses.replace(result, landmarks=pending.finish_landmarks())
            pending = None
        return _finish_run(work, log_path, cfg, result, store, streamed, execution, timings,
                           checksum, meta, should_stop, relations, groundtruth, floorplan,
                           figures, unrefined, refine_stats, pending)
    finally:
        if figures is not None:
            figures.close()


def _finish_run(work, log_path, cfg, result, store, streamed, execution, timings, checksum,
                meta, should_stop, relations, groundtruth, floorplan, figures, unrefined,
                refine_stats, pending=None) -> dict:
    """``_run_into`` after the refinement: render, exports, report (``figures``: the
    helper drawing map.png and uncertainty.png, or None; ``pending``: the refinement's
    output whose landmarks are still being moved, or None)."""
    from stsoslam_offline.evaluation.trajectory import write_tum
    from stsoslam_offline.mapping.exports import write_map_products

    # Second pass over the log for the occupancy grid and the point cloud: streaming keeps
    # memory flat (no scan is kept from the first pass).
    t0 = time.perf_counter()
    render_stats: dict = {}
    if streamed:
        grid, scan_points = streamed.pop('grid'), streamed.pop('points')
        render_stats.update(streamed.pop('stats'))
        rt = streamed.pop('timings')
        # where the child's render took its scans: the front end's own read (held until their
        # poses were final), or a second read from some scan on (the hold overflowed)
        execution['render_buffered_scans_max'] = rt.pop('buffered_scans_max', None)
        execution['render_second_read_from_scan'] = rt.pop('second_read_from_scan', None)
        timings.update({f'render.{k}': v for k, v in rt.items()})
    else:
        cloud_here = figures is None or not figures.renders_cloud
        grid, scan_points = render_grid(
            log_path, cfg, result.best_trajectory.poses, should_stop, stats_out=render_stats,
            pairs=store.replay() if store is not None and store.available else None,
            cloud=cloud_here)
    if pending is not None:
        result = dataclasses.replace(
            result, landmarks=pending.finish_landmarks(figures.receive(should_stop)))
    if store is not None:
        execution['scans_reused'] = store.summary()
        store.release()
        del store
    timings['render_s'] = time.perf_counter() - t0

    t0 = time.perf_counter()
    write_tum(result.best_trajectory, work / 'trajectory.tum')
    if figures is None:         # else the helper wrote them during the refinement
        _write_filter_products(work, result, unrefined)
    (work / 'config.yaml').write_text(dump_yaml(cfg))
    summary = {
        'tool': 'stsoslam-offline', 'version': __version__,
        'python': platform.python_version(), 'numpy': np.__version__,
        'input': {'path': str(log_path), 'sha256': checksum, **_metadata_dict(meta.get('metadata'))},
        'pairing': meta.get('pairing'),
        'algorithm': cfg.filter.algorithm, 'particles': cfg.filter.num_particles,
        'seed': cfg.filter.seed, 'odometry_mode': cfg.frontend.odometry,
        'config': to_dict(cfg), 'config_sha256': config_checksum(cfg),
        'counts': {**result.counts,
                   'landmarks_line': int((result.landmarks.kind == 1).sum()),
                   'landmarks_point': int((result.landmarks.kind == 0).sum())},
        'first_stamp_s': float(result.trajectory.stamps[0]) if len(result.trajectory) else None,
        'degenerate_stretches': [list(s) for s in result.degenerate],
        'timings_s': timings,
        'map_products': render_stats,
        'execution': execution,
        'trajectory': 'best particle path (trajectory.tum); weighted mean in trajectory_filtered.tum',
    }
    if refine_stats is not None:
        summary['trajectory'] = ('best particle path refined by the pose graph (trajectory.tum; '
                                 'as filtered: trajectory_unrefined.tum); weighted mean in '
                                 'trajectory_filtered.tum; landmarks moved with the refined path')
        summary['refine'] = refine_stats
    if relations is not None:
        from stsoslam_offline.evaluation.relations import evaluate_relations
        summary['relations'] = evaluate_relations(result.best_trajectory, Path(relations))
        if unrefined is not None:
            summary['relations_unrefined'] = evaluate_relations(unrefined, Path(relations))
    if groundtruth is not None:
        from stsoslam_offline.evaluation.trajectory import evaluate_groundtruth, read_tum
        gt = read_tum(Path(groundtruth))
        summary['groundtruth'] = evaluate_groundtruth(result.best_trajectory, gt)
        if unrefined is not None:
            summary['groundtruth_unrefined'] = evaluate_groundtruth(unrefined, gt)
    # map.png (matplotlib) in the helper while this process writes the other products
    if figures is not None and figures.draws_map:
        figures.send_map(grid, result.landmarks)
    write_map_products(work, result, grid, cfg.map, scan_points=scan_points,
                       stats_out=render_stats,
                       png_elsewhere=figures is not None and figures.draws_map,
                       cloud_elsewhere=figures is not None and figures.renders_cloud)
    del scan_points, grid      # the report needs neither: free them before it is drawn
    if figures is not None:
        w_wait = time.perf_counter()
        helper_stats = figures.result(should_stop)
        timings['export_wait_figures_s'] = time.perf_counter() - w_wait
        for k in ('cloud_render_s', 'cloud_render_cpu_s', 'figures_cpu_s'):
            if k in helper_stats:
                timings[f'helper.{k}'] = helper_stats.pop(k)
        render_stats.update(helper_stats)
        execution['plots_in_helper_process'] = True
    if floorplan is not None:
        from stsoslam_offline.evaluation.floorplan import check_run_folder, write_check_outputs
        report = check_run_folder(work, Path(floorplan))
        write_check_outputs(work, report)
        summary['distance_checks'] = report.to_dict() if hasattr(report, 'to_dict') else report
    timings['export_s'] = time.perf_counter() - t0
    write_run_report(work, summary, result, uncertainty_drawn=figures is not None)
    return summary


def _write_filter_products(work: Path, result, unrefined) -> None:
    """The products that need only the filter's run: trajectory_filtered.tum, odometry.tum,
    trajectory_unrefined.tum (``unrefined``: the filter's best path, None without the
    refinement) and diagnostics.npz."""
    from stsoslam_offline.evaluation.trajectory import write_tum
    write_tum(result.trajectory, work / 'trajectory_filtered.tum')
    write_tum(result.odometry, work / 'odometry.tum')
    if unrefined is not None:
        write_tum(unrefined, work / 'trajectory_unrefined.tum')
    np.savez_compressed(work / 'diagnostics.npz', update_stamps=result.update_stamps,
                        ess=result.ess, fading=result.fading, pose_std=result.pose_std,
                        stamps=result.trajectory.stamps)


def _figures_worker(work: Path, result, cfg: SlamConfig, draw_map: bool, cloud_from, recv,
                    reply) -> dict:
    """Helper side of ``_FigureHelper``: once the parent says go, uncertainty.png; with
    ``cloud_from`` (log path, ScanStore or None) the point cloud along the final best path
    the parent sends (``render_grid`` without the grid: the scans kept by the run, or a
    second read) and cloud.ply; then map.png from the (grid, refined landmarks) the parent
    sends (None: no map). Returns the stats for run.json's map_products (plot_map's, the
    cloud's) and the helper's seconds."""
    recv()                                  # 'go' (see _run_into)
    c0 = time.process_time()
    from stsoslam_offline.plotting import plot_map, plot_uncertainty
    plot_uncertainty(work / 'uncertainty.png', result.trajectory.stamps, result.pose_std,
                     result.update_stamps, result.ess, result.fading, result.degenerate,
                     num_particles=cfg.filter.num_particles)
    # forked before the refinement: ``result`` is the filter's (its best path the unrefined one)
    _write_filter_products(work, result, result.best_trajectory if cfg.refine.posegraph else None)
    stats: dict = {}
    poses, landmark_inputs = recv()         # the final best path (T, 3), the re-fit's inputs
    if landmark_inputs is not None:
        from stsoslam_offline.posegraph.refine import moved_landmarks
        reply(moved_landmarks(landmark_inputs))
        del landmark_inputs
    if cloud_from is not None and poses is not None:
        from stsoslam_offline.mapping.exports import write_cloud_ply
        log_path, store = cloud_from
        w1, c1 = time.perf_counter(), time.process_time()
        _, points = render_grid(log_path, cfg, poses, None,
                                stats_out=stats, pairs=store.replay() if store is not None else None,
                                grid=False)
        write_cloud_ply(work / 'cloud.ply', points, cfg.map)
        stats['cloud_points_written'] = int(min(len(points), cfg.map.cloud_max_points))
        del points
        stats['cloud_render_s'] = time.perf_counter() - w1
        stats['cloud_render_cpu_s'] = time.process_time() - c1
    if draw_map:
        msg = recv()
        if msg is not None:
            grid, landmarks = msg
            plot_map(work / 'map.png', grid, dataclasses.replace(result, landmarks=landmarks),
                     cfg.map, title=None, stats_out=stats)
    stats['figures_cpu_s'] = time.process_time() - c0
    return stats


class _FigureHelper:
    """``uncertainty.png`` and ``map.png`` drawn in a forked process (``helper.Forked``): the
    first as soon as the filter is done, the second from the grid and the refined landmarks
    the run sends it (``send_map``); the same functions and inputs as the inline path
    (``write_map_products`` / ``write_run_report``), so the same files."""

    def __init__(self, job, draws_map: bool, renders_cloud: bool) -> None:
        self._job, self.draws_map, self.renders_cloud = job, draws_map, renders_cloud
        self._went = False

    @classmethod
    def start(cls, work: Path, result, cfg: SlamConfig, cloud_from=None) -> '_FigureHelper | None':
        """``cloud_from``: (log path, ScanStore or None) to render the cloud and write
        cloud.ply there too, or None."""
        from stsoslam_offline.helper import Forked
        draw_map = 'png' in set(cfg.map.exports) and cfg.map.render_png
        job = Forked.start(_figures_worker, work, result, cfg, draw_map, cloud_from, inbox=True,
                           name='stsoslam-plots')
        return None if job is None else cls(job, draw_map, cloud_from is not None)

    def go(self) -> None:
        """Let the helper start drawing (once; later calls do nothing)."""
        if not self._went:
            self._went = True
            self._job.send('go')

    def on_phase(self, name: str) -> None:
        """``refine_result``'s phase hook: go at the first optimisation."""
        if name == 'optimize_0':
            self.go()

    def send_final(self, poses, landmark_inputs) -> None:
        """After the refinement: the final best path (T, 3) for the cloud (None: no cloud
        here) and the landmark re-fit's inputs (``RefineOutput.landmarks_inputs``; None:
        nothing to move); the moved landmarks then come back by ``receive``."""
        self._job.send((None if poses is None else np.ascontiguousarray(poses), landmark_inputs))

    def receive(self, should_stop: Callable[[], bool] | None = None):
        """The (landmarks, moved, CPU s) the helper computed from ``send_final``'s inputs."""
        return self._job.receive(should_stop)

    def send_map(self, grid, landmarks) -> None:
        self._job.send((grid, landmarks))

    def result(self, should_stop: Callable[[], bool] | None = None) -> dict:
        """Wait for the helper; returns what plot_map put into its stats (run.json)."""
        return self._job.result(should_stop)

    def close(self) -> None:
        self._job.close()


def refine_run(log_path: Path, cfg: SlamConfig, result, should_stop=None, pairs=None,
               on_phase=None, landmarks_later: bool = False) -> tuple:
    """Pose-graph refinement of a finished run (``posegraph.refine_result``), streaming the log
    a second time for the keyframe scans (or ``pairs``: the same (scan, odometry pose) stream
    kept from the first read, ``pipeline.ScanStore.replay()``).

    Args:
        on_phase: ``refine_result``'s phase hook.
        landmarks_later: the landmark re-fit in a helper process (``refine_result``).
    Returns:
        (result with the refined best trajectory and moved landmarks, the filter's best
        trajectory, the refinement's stats for run.json, and None — or, while the helper
        still moves the landmarks, the ``RefineOutput`` whose ``finish_landmarks()`` gives
        them: the result's ``landmarks`` are None until then).
    """
    from stsoslam_offline.posegraph import refine_result

    out = refine_result(result, paired_scans(log_path, cfg) if pairs is None else pairs, cfg.refine,
                        cfg.frontend.max_range_m, should_stop, on_phase=on_phase,
                        landmarks_later=landmarks_later)
    refined = dataclasses.replace(result, best_trajectory=out.trajectory, landmarks=out.landmarks)
    return refined, result.best_trajectory, out.stats, (out if out.landmarks_inputs is not None else None)


def render_grid(log_path: Path, cfg: SlamConfig, poses: np.ndarray,
                should_stop: Callable[[], bool] | None = None,
                stats_out: dict | None = None, pairs=None, grid: bool = True,
                cloud: bool = True) -> tuple:
    """Stream the log again (or ``pairs``: the same (scan, odometry pose) stream kept from the
    first read, ``pipeline.ScanStore.replay()``): the occupancy grid along ``poses`` (one per scan) and the
    scan points in the map frame for ``cloud.ply``, voxel-filtered (one centroid per
    ``map.cloud_voxel_m`` voxel, at most ``map.cloud_max_points``; ``mapping.cloud``), so
    memory follows the map's area, not the log's length.

    Args:
        stats_out: if given, receives ``{'grid': {...}, 'cloud': {...}}`` (rendered scans
            and beams; returns seen, points kept, final voxel side) for run.json.
        grid, cloud: render the grid / the cloud (what is not rendered comes back None).
    Returns:
        (OccupancyGrid, (K, 2) cloud points [m]).
    """
    from stsoslam_offline.errors import Interrupted
    from stsoslam_offline.mapping.render_pass import RenderPass

    rp = RenderPass(cfg.map, grid=grid, cloud=cloud)
    n_poses = len(poses)
    for i, (scan, _pose) in enumerate(paired_scans(log_path, cfg) if pairs is None else pairs):
        if should_stop is not None and should_stop():
            raise Interrupted('interrupted while rendering the map')
        if i >= n_poses:
            break
        rp.add(scan, poses[i])
    grid, points = rp.finish(stats_out)
    # the grid's tiles (80 KiB each) live on the heap, not in mmaps: hand them back before
    # the exports allocate (measured x10: export+report peak 253 MiB without, see below)
    del rp
    release_free_memory()
    return grid, points


def write_run_report(work: Path, summary: dict, result, uncertainty_drawn: bool = False) -> None:
    """``uncertainty.png`` (unless ``uncertainty_drawn``: already there) and ``report.html`` /
    ``report.md`` for a run folder."""
    from stsoslam_offline.plotting import plot_uncertainty
    from stsoslam_offline.report import write_report

    images = {}
    if (work / 'map.png').exists():
        images['map'] = work / 'map.png'
    unc = work / 'uncertainty.png'
    if not uncertainty_drawn:
        plot_uncertainty(unc, result.trajectory.stamps, result.pose_std, result.update_stamps,
                         result.ess, result.fading, result.degenerate,
                         num_particles=summary.get('particles'))
    images['uncertainty'] = unc
    if (work / 'floorplan_overlay.png').exists():
        images['floorplan'] = work / 'floorplan_overlay.png'
    write_report(work, summary, images)
