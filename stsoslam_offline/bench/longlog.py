"""Long logs, flat memory (issue 6): peak RSS of ``map`` on the Intel log and on the same
log repeated N times, per stage, plus a cProfile breakdown of one whole run.

``run_longlog_bench(out_dir, data_dir)`` writes into ``out_dir``:

- ``longlog.csv``: one row per (copies, stage) with scans, wall time and peak RSS;
- ``profile.txt``: the top of the cProfile listing of one ``map`` run, by cumulative time;
- ``SECTION.md``: the tables, for BENCHMARKS.md.

The repeated log is written with the rosbags ROS 1 ``Writer`` into a temporary folder:
copy k is shifted in time by k·(span + gap), and its odometry (``/odom`` and the
odom→base_link ``/tf``) is moved so it continues from where copy k−1 ended — the robot
drives the lab loop N times rather than teleporting back to the start. Only the
header stamps and poses change; the bytes are patched in place (ROS 1 serialisation
is little-endian with fixed offsets once the frame-id strings are skipped), which is
~20× faster than deserialising and serialising every message.

Each stage runs in its own subprocess (``python -m stsoslam_offline.bench.longlog``);
its peak RSS is the child's ``ru_maxrss`` from ``os.wait4``. Stages:

- ``read``: stream every record of the log through ``formats.open_log``;
- ``map``: the whole ``mapjob.run_map`` (SLAM, occupancy grid, exports, report); a
  thread in the child samples VmRSS every 50 ms, and the samples are split into
  run_map's stages (checksum, slam, render, export+report) by the durations run.json
  records, giving ``map/<stage>`` rows;
- ``slam`` (not run by default): ``pipeline.run_slam`` alone over the paired stream.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stsoslam_offline import geometry

INTEL_BAG = Path('intel-lab') / 'intel.orig.bag'
STAGES = ('read', 'map')       # 'slam' (run_slam alone) is available too
RSS_RATIO_LIMIT = 1.5

# --------------------------------------------------------------------------- repeated bag

_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<II')          # sec, nsec
_POSE = struct.Struct('<7d')           # position x y z, orientation x y z w


def _skip_string(buf: bytes | bytearray, off: int) -> int:
    (n,) = _U32.unpack_from(buf, off)
    return off + 4 + n


def _shift_stamp(buf: bytearray, off: int, shift_ns: int) -> None:
    sec, nsec = _STAMP.unpack_from(buf, off)
    t = sec * 1_000_000_000 + nsec + shift_ns
    _STAMP.pack_into(buf, off, t // 1_000_000_000, t % 1_000_000_000)


def _header_end(buf: bytearray, off: int, shift_ns: int) -> int:
    """Shift the std_msgs/Header stamp at ``off``; return the offset after the header."""
    _shift_stamp(buf, off + 4, shift_ns)          # after uint32 seq
    return _skip_string(buf, off + 12)           # frame_id


def _yaw(qz: float, qw: float, qx: float = 0.0, qy: float = 0.0) -> float:
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _move_pose(buf: bytearray, off: int, offset: np.ndarray) -> tuple[float, float, float]:
    """Apply the planar transform ``offset`` to the pose (Point + Quaternion) at ``off``;
    returns the original (x, y, yaw)."""
    x, y, z, qx, qy, qz, qw = _POSE.unpack_from(buf, off)
    yaw = _yaw(qz, qw, qx, qy)
    nx, ny, nyaw = geometry.compose(offset, np.array([x, y, yaw]))
    _POSE.pack_into(buf, off, float(nx), float(ny), z, 0.0, 0.0,
                    math.sin(nyaw / 2.0), math.cos(nyaw / 2.0))
    return x, y, yaw


def _patch(topic_kind: str, raw: bytes, shift_ns: int, offset: np.ndarray | None
           ) -> tuple[bytes, tuple[float, float, float] | None]:
    buf = bytearray(raw)
    pose = None
    if topic_kind == 'scan':
        _header_end(buf, 0, shift_ns)
    elif topic_kind == 'odom':
        off = _header_end(buf, 0, shift_ns)
        off = _skip_string(buf, off)              # child_frame_id
        pose = _move_pose(buf, off, offset) if offset is not None else None
    elif topic_kind == 'tf':
        (n,) = _U32.unpack_from(buf, 0)
        off = 4
        for _ in range(n):
            start = off
            off = _header_end(buf, off, shift_ns)
            frame_len = _U32.unpack_from(buf, start + 12)[0]
            parent = bytes(buf[start + 16:start + 16 + frame_len]).decode()
            child_start = off
            off = _skip_string(buf, off)
            child = bytes(buf[child_start + 4:off]).decode()
            if offset is not None and parent.lstrip('/') == 'odom' and child.lstrip('/') == 'base_link':
                _move_pose(buf, off, offset)      # Transform: Vector3 + Quaternion, same layout
            off += _POSE.size
    return bytes(buf), pose


def write_repeated_bag(src: Path, dst: Path, copies: int, gap_s: float = 1.0,
                       closing: np.ndarray | None = None) -> dict:
    """Write ``src`` (a ROS 1 bag with LaserScan, Odometry, TF) ``copies`` times into ``dst``.

    Args:
        src: the original bag (the Intel log).
        dst: the new bag (must not exist).
        copies: how many times the log is repeated (>= 1).
        gap_s: pause between copies [s].
        closing: (3,) the robot's motion from its end pose back to its start, in the end pose's
            frame [m, m, rad]: copy k+1's odometry starts at copy k's last pose ∘ ``closing``
            (None: at its last pose, i.e. the robot ends where it started).

    Returns:
        ``{'copies', 'messages', 'scans', 'span_s', 'bytes'}`` of the written bag.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    kinds = {'sensor_msgs/msg/LaserScan': 'scan', 'nav_msgs/msg/Odometry': 'odom',
             'tf2_msgs/msg/TFMessage': 'tf'}
    with AnyReader([Path(src)]) as reader:
        span_ns = reader.end_time - reader.start_time
        odom_conns = [c for c in reader.connections if c.msgtype == 'nav_msgs/msg/Odometry']
        first = last = None
        for conn, _ts, raw in reader.messages(connections=odom_conns):
            buf = bytearray(raw)
            off = _skip_string(buf, _header_end(buf, 0, 0))
            x, y, _z, qx, qy, qz, qw = _POSE.unpack_from(buf, off)
            p = np.array([x, y, _yaw(qz, qw, qx, qy)])
            if first is None:
                first = p
            last = p
        if first is None:
            raise ValueError(f'{src}: no odometry messages')
        if closing is not None:                                   # end ∘ closing ∘ start⁻¹
            last = geometry.compose(last, np.asarray(closing, float))
        loop = geometry.compose(last, geometry.inverse(first))   # end ∘ start⁻¹
        writer = Writer(Path(dst))
        writer.set_compression(Writer.CompressionFormat.LZ4)
        n_msgs = n_scans = 0
        with writer:
            out_conns = {}
            for c in reader.connections:
                out_conns[c.id] = writer.add_connection(
                    c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                    callerid=getattr(c.ext, 'callerid', None), latching=getattr(c.ext, 'latching', None))
            offset = np.zeros(3)
            for k in range(copies):
                shift_ns = k * (span_ns + int(gap_s * 1e9))
                for conn, ts, raw in reader.messages():
                    kind = kinds.get(conn.msgtype)
                    if conn.topic.endswith('tf_static'):
                        if k:
                            continue
                        kind = None
                    data = raw
                    if kind is not None and (k or kind != 'tf'):
                        data, _pose = _patch(kind, raw, shift_ns, offset if k else None)
                    writer.write(out_conns[conn.id], ts + shift_ns, data)
                    n_msgs += 1
                    n_scans += kind == 'scan'
                offset = geometry.compose(offset, loop)
    return {'copies': copies, 'messages': n_msgs, 'scans': n_scans,
            'span_s': (copies * span_ns + (copies - 1) * int(gap_s * 1e9)) / 1e9,
            'bytes': Path(dst).stat().st_size}


# --------------------------------------------------------------------------- stages (child side)

def _bag_info(path: Path, copies: int) -> dict:
    """``write_repeated_bag``'s summary read back from an existing bag's index."""
    from rosbags.highlevel import AnyReader
    with AnyReader([Path(path)]) as reader:
        return {'copies': copies, 'messages': sum(c.msgcount for c in reader.connections),
                'scans': sum(c.msgcount for c in reader.connections
                             if c.msgtype == 'sensor_msgs/msg/LaserScan'),
                'span_s': (reader.end_time - reader.start_time) / 1e9,
                'bytes': Path(path).stat().st_size, 'write_s': None}


def odometry_max_step_m(run_dir: Path) -> float | None:
    """The largest planar step [m] between consecutive poses of a run folder's raw odometry
    (``odometry.tum``, at the scan stamps), or None when the file is absent or has < 2 rows.

    A long log made by ``write_repeated_bag`` carries the odometry on across copies (steps
    <= ~1 m on Intel); a log only time-shifted (e.g. ``bench.reading``'s ``_repeat_bag``)
    jumps back to the first pose at every copy (62 m on Intel), the filter follows the jump,
    each copy is mapped somewhere else and the grid and cloud grow with the log. Recorded in
    every ``map`` / ``rerender`` result so such an input shows in the figures.
    """
    path = Path(run_dir) / 'odometry.tum'
    if not path.exists():
        return None
    xy = np.loadtxt(path, usecols=(1, 2), ndmin=2)
    if xy.shape[0] < 2:
        return None
    return float(np.hypot(*np.diff(xy, axis=0).T).max())


def _stage_child(stage: str, log: Path, out: Path, result: Path, overrides: list[str]) -> None:
    """Run one stage in this (child) process and write its result JSON to ``result``."""
    from stsoslam_offline.config import load_config
    cfg = load_config(None, overrides)
    t0 = time.perf_counter()
    info: dict = {'stage': stage}
    if stage == 'read':
        import formats
        n_scans = n_odom = 0
        with formats.open_log(log) as reader:
            for rec in reader.records():
                if hasattr(rec, 'ranges'):
                    n_scans += 1
                else:
                    n_odom += 1
        info.update(scans=n_scans, odometry=n_odom)
    elif stage == 'slam':
        from stsoslam_offline.mapjob import paired_scans
        from stsoslam_offline.pipeline import run_slam
        res = run_slam(paired_scans(log, cfg), cfg)
        info.update(scans=int(res.counts.get('scans', 0)), updates=int(res.counts.get('updates', 0)))
    elif stage == 'map-quiet':
        # no sampler thread here: a second thread would keep the run's forked helpers
        # (stsoslam_offline.helper) from starting; the parent samples the process tree
        from stsoslam_offline.mapjob import run_map
        summary = run_map(log, out, cfg, force=True)
        info.update(scans=summary['counts']['scans'], updates=summary['counts'].get('updates'),
                    timings_s=summary['timings_s'], execution=summary.get('execution'),
                    landmarks=summary.get('counts', {}).get('landmarks'))
    elif stage == 'map':
        from stsoslam_offline.mapjob import run_map
        sampler = _RssSampler()
        sampler.start()
        t_run = time.monotonic()
        try:
            summary = run_map(log, out, cfg, force=True)
        finally:
            sampler.stop()
        info.update(scans=summary['counts']['scans'], updates=summary['counts'].get('updates'),
                    timings_s=summary['timings_s'],
                    stage_peaks_mib=_stage_peaks(sampler.samples, t_run, summary['timings_s']),
                    # with the front end in a child process (pipeline.parallel_default) its
                    # memory counts too: peak of the sampled sum over both processes
                    peak_total_rss_mib=max((v for _, v in sampler.total_samples), default=float('nan')),
                    execution=summary.get('execution'))
        info['odometry_max_step_m'] = odometry_max_step_m(out)
    elif stage == 'rerender':
        info.update(_rerender_child(log, out, overrides))
    elif stage in ('refine', 'refine-trace'):
        info.update(_refine_child(log, overrides, trace=stage == 'refine-trace'))
    elif stage == 'profile':
        import cProfile
        import pstats

        from stsoslam_offline.mapjob import run_map
        prof = cProfile.Profile()
        prof.enable()
        summary = run_map(log, out, cfg, force=True)
        prof.disable()
        buf = io.StringIO()
        st = pstats.Stats(prof, stream=buf)
        st.sort_stats('cumulative').print_stats(45)
        prof.dump_stats(str(result.parent / 'profile.pstats'))
        (result.parent / 'profile.txt').write_text(_trim_profile(buf.getvalue()))
        info.update(scans=summary['counts']['scans'], timings_s=summary['timings_s'],
                    groups=profile_groups(st.stats))
    else:
        raise ValueError(f'unknown stage {stage!r}')
    info['wall_s'] = time.perf_counter() - t0
    # This process's own high-water mark (reset at exec). The parent's ru_maxrss from
    # wait4 is not: with vfork/exec the child inherits the parent's peak.
    info['vmhwm_mib'] = _proc_status_mib('VmHWM')
    tmp = result.with_name(result.name + '.tmp')
    tmp.write_text(json.dumps(info, indent=1))
    os.replace(tmp, result)


def _rerender_child(run: Path, out: Path, overrides: list[str]) -> dict:
    """The map stages of ``run_map`` again on a finished run folder ``run`` (copied to
    ``out``): second log pass (occupancy grid + cloud), map products, report — what the
    ``render`` command does — with VmRSS sampled and CPU time taken per stage. Measures
    those stages on a long log without running its filter again."""
    import shutil

    from stsoslam_offline import mapjob
    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapping.exports import write_map_products
    from stsoslam_offline.render import load_run

    shutil.copytree(run, out, dirs_exist_ok=True)
    summary, result = load_run(out)
    cfg = load_config(out / 'config.yaml', overrides)
    sampler = _RssSampler()
    sampler.start()
    marks = [time.monotonic()]
    cpu: dict[str, float] = {}
    wall: dict[str, float] = {}
    stats: dict = {}
    try:
        c0, w0 = time.process_time(), time.perf_counter()
        grid, points = mapjob.render_grid(Path(summary['input']['path']), cfg,
                                          result.best_trajectory.poses, stats_out=stats)
        cpu['render'], wall['render'] = time.process_time() - c0, time.perf_counter() - w0
        marks.append(time.monotonic())
        c0, w0 = time.process_time(), time.perf_counter()
        write_map_products(out, result, grid, cfg.map, scan_points=points, stats_out=stats)
        del grid, points
        mapjob.write_run_report(out, summary, result)
        cpu['export+report'] = time.process_time() - c0
        wall['export+report'] = time.perf_counter() - w0
        marks.append(time.monotonic())
    finally:
        sampler.stop()
    peaks = {}
    for name, a, b in (('render', marks[0], marks[1]), ('export+report', marks[1], math.inf)):
        vals = [m for ts, m in sampler.samples if a <= ts < b]
        peaks[name] = max(vals) if vals else float('nan')
    return {'scans': len(result.best_trajectory), 'updates': summary.get('counts', {}).get('updates'),
            'landmarks': summary.get('counts', {}).get('landmarks'),
            'stage_wall_s': wall, 'stage_cpu_s': cpu, 'stage_peaks_mib': peaks,
            'map_products': stats, 'source_run': str(run),
            'odometry_max_step_m': odometry_max_step_m(out)}


def _refine_child(run: Path, overrides: list[str], trace: bool = False) -> dict:
    """The pose-graph refinement alone (``posegraph.refine_result``, as ``mapjob.refine_run``
    calls it) on a finished run folder ``run`` (best path, raw odometry and landmarks from its
    files: a run made with ``--refine none`` gives the filter's own path), streaming the run's
    input log again. Per phase (``refine_result``'s ``on_phase`` marks): wall and CPU seconds,
    the peak of the 50 ms VmRSS samples and the VmHWM at the phase's end (exact: the
    high-water mark only rises); with ``trace`` also tracemalloc's peak of traced (Python +
    numpy) allocations inside the phase (slower: timings not comparable)."""
    import tracemalloc

    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import paired_scans, release_free_memory
    from stsoslam_offline.posegraph import refine_result
    from stsoslam_offline.render import load_run

    summary, result = load_run(run)
    cfg = load_config(Path(run) / 'config.yaml', overrides)
    log = Path(summary['input']['path'])
    release_free_memory()
    marks: list[tuple] = []

    def on_phase(name: str) -> None:
        tm = tracemalloc.get_traced_memory() if trace else (0, 0)
        marks.append((name, time.monotonic(), time.perf_counter(), time.process_time(),
                      _proc_status_mib('VmHWM'), _proc_status_mib('VmRSS'), tm[0], tm[1]))
        if trace:
            tracemalloc.reset_peak()

    rss0, hwm0 = _proc_status_mib('VmRSS'), _proc_status_mib('VmHWM')
    if trace:
        tracemalloc.start()
    sampler = _RssSampler()
    sampler.start()
    try:
        out = refine_result(result, paired_scans(log, cfg), cfg.refine, cfg.frontend.max_range_m,
                            on_phase=on_phase)
    finally:
        sampler.stop()
        if trace:
            tracemalloc.stop()
    phases = []
    mib = 1.0 / (1024.0 * 1024.0)
    for a, b in zip(marks[:-1], marks[1:]):
        vals = [m for ts, m in sampler.samples if a[1] <= ts < b[1]]
        row = {'phase': a[0], 'wall_s': b[2] - a[2], 'cpu_s': b[3] - a[3],
               'rss_start_mib': a[5], 'rss_peak_mib': max(vals) if vals else float('nan'),
               'vmhwm_end_mib': b[4]}
        if trace:
            row.update(traced_start_mib=a[6] * mib, traced_peak_mib=b[7] * mib)
        phases.append(row)
    st = out.stats
    return {'scans': len(result.best_trajectory), 'landmarks': len(result.landmarks),
            'rss_before_mib': rss0, 'vmhwm_before_mib': hwm0, 'phases': phases,
            'traced': trace, 'source_run': str(run), 'log': str(log),
            'refine': {k: st.get(k) for k in (
                'nodes', 'odometry_edges', 'odometry_edges_fallback', 'loop_edges_proposed',
                'loop_edges_accepted', 'loop_edges_pruned', 'loop_edges_kept',
                'optimizer_iterations', 'rounds', 'keyframe_points_bytes', 'landmarks_moved',
                'timings_s')}}


def _proc_status_mib(field: str) -> float:
    with open('/proc/self/status', encoding='ascii') as fh:
        for line in fh:
            if line.startswith(field + ':'):
                return int(line.split()[1]) / 1024.0
    return float('nan')


class _RssSampler:
    """Samples this process's resident set size (``/proc/self/status`` VmRSS) every 50 ms
    in a daemon thread, so the peak can be split by stage afterwards."""

    def __init__(self, period_s: float = 0.05) -> None:
        import threading
        self.period_s = period_s
        self.samples: list[tuple[float, float]] = []     # (monotonic s, MiB)
        self.total_samples: list[tuple[float, float]] = []   # the same plus child processes
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def rss_mib() -> float:
        return _proc_status_mib('VmRSS')

    @staticmethod
    def children_rss_mib() -> float:
        """VmRSS [MiB] summed over all descendant processes (``tree_rss_kib``)."""
        return tree_rss_kib(os.getpid(), with_root=False) / 1024.0

    def _run(self) -> None:
        while not self._stop.is_set():
            own = self.rss_mib()
            self.samples.append((time.monotonic(), own))
            self.total_samples.append((time.monotonic(), own + self.children_rss_mib()))
            self._stop.wait(self.period_s)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.samples.append((time.monotonic(), self.rss_mib()))


# run_map's stages in the order they run, as named in run.json timings_s
_MAP_STAGES = (('checksum', 'checksum_s'), ('slam', 'slam_s'), ('refine', 'refine_s'), ('render', 'render_s'),
               ('export+report', 'export_s'))


def _stage_peaks(samples: list[tuple[float, float]], t_run: float, timings: dict) -> dict:
    """Peak sampled RSS [MiB] inside each stage's time window (windows laid end to end
    from the run's start using the durations in ``timings``; the last one runs to the end)."""
    out: dict[str, float] = {}
    t = t_run
    for i, (name, key) in enumerate(_MAP_STAGES):
        t_end = t + float(timings.get(key, 0.0)) if i < len(_MAP_STAGES) - 1 else math.inf
        vals = [m for ts, m in samples if t <= ts < t_end]
        out[name] = max(vals) if vals else float('nan')
        t = t_end
    return out


def _trim_profile(text: str) -> str:
    root = str(Path(__file__).resolve().parents[2])
    return text.replace(root + os.sep, '')


# Entry points of each part of a run: (label, file fragment, function names). A part's
# time is the cumulative time of its entry functions over calls from outside the set, so
# nested or recursive calls are not counted twice. Parts nest where the code does: the
# filter step contains association; reading is the log pass of both SLAM and rendering.
PROFILE_GROUPS = (
    ('reading (log → paired scans, both passes)', 'mapjob.py', ('paired_scans',)),
    ('extraction (lines, corners)', 'frontend/extract.py', ('extract_observations',)),
    ('filter step (incl. association)', 'filters/', ('step',)),
    ('association', 'filters/association.py', ('associate_unknown', 'associate_known')),
    ('rendering (occupancy grid ray casting)', 'mapping/occupancy.py', ('add', 'grid')),
    ('render pass (second log pass + grid)', 'mapjob.py', ('render_grid',)),
    ('export (map products)', 'mapping/exports.py', ('write_map_products',)),
    ('report and plots', 'mapjob.py', ('_write_report', 'write_run_report')),
    ('trajectory files', 'evaluation/trajectory.py', ('write_tum',)),
)


def profile_groups(stats: dict) -> dict[str, float]:
    """Time [s] of each part of a run (``PROFILE_GROUPS``) from ``pstats.Stats.stats``.

    ``stats`` maps (file, line, function) → (cc, nc, tottime, cumtime, callers), callers
    mapping (file, line, function) → (cc, nc, tottime, cumtime) per call edge.
    """
    out: dict[str, float | None] = {}
    for label, frag, names in PROFILE_GROUPS:
        members = {k for k in stats if frag in k[0].replace(os.sep, '/') and k[2] in names}
        if not members:             # the code has no such entry point (any more): say so
            out[label] = None
            continue
        total = 0.0
        for key in members:
            callers = stats[key][4]
            if not callers:                     # a root of the profile
                total += stats[key][3]
            for caller, edge in callers.items():
                if caller not in members:
                    total += edge[3]
        out[label] = total
    return out


# --------------------------------------------------------------------------- parent side

def _saved_result(work: Path, stage: str) -> dict | None:
    """The newest result JSON a previous ``measure_stage`` left in ``work`` (or None)."""
    found = sorted(work.glob(f'{stage}-*.json'), key=lambda p: p.stat().st_mtime)
    if not found:
        return None
    info = json.loads(found[-1].read_text())
    return _with_peak(info)


def measure_stage(stage: str, log: Path, work: Path, overrides: list[str] | None = None,
                  timeout_s: float = 7200.0) -> dict:
    """Run ``stage`` on ``log`` in a fresh subprocess; returns its result plus
    ``peak_rss_mib`` (the child's ru_maxrss from ``os.wait4``)."""
    work.mkdir(parents=True, exist_ok=True)
    result = work / f'{stage}-{os.getpid()}-{time.monotonic_ns()}.json'
    out = work / f'run-{stage}'
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env['PYTHONPATH'] = root + os.pathsep + env.get('PYTHONPATH', '')
    cmd = [sys.executable, '-m', 'stsoslam_offline.bench.longlog', stage, str(log), str(out),
           str(result), *(overrides or [])]
    with open(work / f'{stage}.stderr', 'w') as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
        t_end = time.monotonic() + timeout_s
        tree_peak_kib = 0
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > t_end:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            tree_peak_kib = max(tree_peak_kib, tree_rss_kib(proc.pid))
            time.sleep(0.1)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0 or not result.exists():
        tail = (work / f'{stage}.stderr').read_text()[-1500:]
        raise RuntimeError(f'stage {stage} on {log} failed (exit {proc.returncode}): {tail}')
    info = json.loads(result.read_text())
    info['ru_maxrss_mib'] = usage.ru_maxrss / 1024.0      # Linux: KiB; includes the parent's peak
    info['cpu_s'] = usage.ru_utime + usage.ru_stime        # the child's own CPU time
    # the stage's process and every process it started (--parallel's front end, the plot
    # helper), summed at each 0.1 s sample: what the run holds at once
    info['tree_peak_rss_mib'] = tree_peak_kib / 1024.0
    return _with_peak(info)


def tree_rss_kib(root: int, with_root: bool = True) -> int:
    """Sum of VmRSS [KiB] over process ``root`` (unless ``with_root`` is False) and its
    descendants now (Linux ``/proc/PID/task/*/children``; 0 when ``root`` is gone): the
    front-end process of a parallel run (a grandchild when the forkserver started it), the
    fork server, the forked helpers.

    RSS counts pages shared between the processes (a fork's copy-on-write pages) once per
    process, so the sum is an upper bound of what the tree holds."""
    def kids_of(pid: int) -> list[int]:
        out: list[int] = []
        try:
            tasks = os.listdir(f'/proc/{pid}/task')
        except OSError:
            return out
        for tid in tasks:
            try:
                with open(f'/proc/{pid}/task/{tid}/children', encoding='ascii') as fh:
                    out += [int(k) for k in fh.read().split()]
            except OSError:
                pass
        return out

    total, todo, seen = 0, ([root] if with_root else kids_of(root)), set()
    while todo:
        pid = todo.pop()
        if pid in seen:
            continue
        seen.add(pid)
        try:
            with open(f'/proc/{pid}/status', encoding='ascii') as fh:
                for line in fh:
                    if line.startswith('VmRSS:'):
                        total += int(line.split()[1])
                        break
        except OSError:
            continue
        todo += kids_of(pid)
    return total


def _with_peak(info: dict) -> dict:
    """``peak_rss_mib`` from the best measurement the child left: its own VmHWM, else the
    maximum of its 50 ms VmRSS samples, else (inflated by the parent) ``ru_maxrss``."""
    peaks = [v for v in (info.get('stage_peaks_mib') or {}).values()
             if isinstance(v, (int, float)) and not math.isnan(v)]
    if isinstance(info.get('vmhwm_mib'), (int, float)) and not math.isnan(info['vmhwm_mib']):
        info['peak_rss_mib'], info['peak_source'] = info['vmhwm_mib'], 'VmHWM'
    elif peaks:
        info['peak_rss_mib'], info['peak_source'] = max(peaks), 'max VmRSS sample'
    else:
        info['peak_rss_mib'], info['peak_source'] = info.get('ru_maxrss_mib'), 'ru_maxrss'
    return info


def run_longlog_bench(out_dir: Path, data_dir: Path, *, copies: int = 10,
                      overrides: list[str] | None = None, stages: tuple[str, ...] = STAGES,
                      work_dir: Path | None = None, profile: bool = True,
                      profile_overrides: list[str] | None = None,
                      source: Path | None = None) -> dict:
    """Peak RSS of each stage on the Intel log ×1 and ×``copies``; cProfile of one run.

    The two parts also run alone (``run_memory_part``, ``run_profile_part``); each saves
    its JSON in ``out_dir`` and ``write_section`` composes ``SECTION.md`` from what exists.

    Args:
        out_dir: where ``longlog.csv``, ``longlog.json``, ``profile.txt``, ``profile.json``
            and ``SECTION.md`` go.
        data_dir: ``../shared/data`` (holds ``intel-lab/intel.orig.bag``).
        copies: repetitions of the long log.
        overrides: ``--set`` style config overrides for the memory runs (same for both lengths).
        stages: which stages to measure.
        work_dir: scratch folder (default: a temporary folder, removed afterwards).
        profile: also run the cProfile stage on one copy.
        profile_overrides: overrides for the profiled run (default: none, the default config).
        source: another ROS 1 bag instead of the Intel log (smoke runs).

    Returns:
        ``{'memory': {...}, 'profile': {...} | None}``.
    """
    mem = run_memory_part(out_dir, data_dir, copies=copies, overrides=overrides, stages=stages,
                          work_dir=work_dir, source=source)
    prof = (run_profile_part(out_dir, data_dir, overrides=profile_overrides, work_dir=work_dir,
                             source=source) if profile else None)
    write_section(out_dir)
    return {'memory': mem, 'profile': prof}


def _src(data_dir: Path, source: Path | None) -> Path:
    src = Path(source) if source is not None else Path(data_dir) / INTEL_BAG
    if not src.is_file():
        raise FileNotFoundError(f'{src}: the Intel bag is needed for the long-log benchmark')
    return src


class _Work:
    def __init__(self, work_dir: Path | None) -> None:
        self.tmp = tempfile.TemporaryDirectory(prefix='longlog-') if work_dir is None else None
        self.path = Path(self.tmp.name) if self.tmp is not None else Path(work_dir)
        self.path.mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, *exc) -> None:
        if self.tmp is not None:
            self.tmp.cleanup()


def run_memory_part(out_dir: Path, data_dir: Path, *, copies: int = 10,
                    overrides: list[str] | None = None, stages: tuple[str, ...] = STAGES,
                    work_dir: Path | None = None, source: Path | None = None,
                    reuse: bool = False) -> dict:
    """Peak RSS per stage, ×1 and ×``copies``; writes ``longlog.csv`` and ``longlog.json``.

    With ``reuse`` (and a ``work_dir``), results and the repeated bag left there by an
    earlier call are used instead of being measured again (only what is missing runs).
    """
    import shutil

    from stsoslam_offline.mapjob import atomic_write_text
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    src = _src(data_dir, source)
    with _Work(work_dir) as work:
        long_bag = work / f'{src.stem}-x{copies}.bag'
        bag_json = work / f'{src.stem}-x{copies}.json'
        if reuse and long_bag.exists() and bag_json.exists():
            bag_info = json.loads(bag_json.read_text())
        elif reuse and long_bag.exists():
            bag_info = _bag_info(long_bag, copies)     # from the bag's index; write time unknown
        else:
            long_bag.unlink(missing_ok=True)
            t0 = time.perf_counter()
            bag_info = write_repeated_bag(src, long_bag, copies)
            bag_info['write_s'] = time.perf_counter() - t0
            bag_json.write_text(json.dumps(bag_info))
        rows = []
        for n, log in ((1, src), (copies, long_bag)):
            for stage in stages:
                info = _saved_result(work / f'x{n}', stage) if reuse else None
                if info is None:
                    info = measure_stage(stage, log, work / f'x{n}', overrides)
                rows.append({'copies': n, 'stage': stage, 'scans': info.get('scans'),
                             'updates': info.get('updates'), 'wall_s': round(info['wall_s'], 2),
                             'peak_rss_mib': round(info['peak_rss_mib'], 1),
                             'peak_source': info.get('peak_source')})
                for sub, peak in (info.get('stage_peaks_mib') or {}).items():
                    secs = (info.get('timings_s') or {}).get(dict(_MAP_STAGES)[sub])
                    rows.append({'copies': n, 'stage': f'map/{sub}', 'scans': info.get('scans'),
                                 'updates': info.get('updates'),
                                 'wall_s': None if secs is None else round(secs, 2),
                                 'peak_rss_mib': None if math.isnan(peak) else round(peak, 1),
                                 'peak_source': 'max VmRSS sample in the stage'})
                shutil.rmtree(work / f'x{n}' / f'run-{stage}', ignore_errors=True)
        if not reuse:
            long_bag.unlink(missing_ok=True)
    ratios = {}
    for stage in dict.fromkeys(r['stage'] for r in rows):
        r1 = next(r for r in rows if r['copies'] == 1 and r['stage'] == stage)
        rn = next(r for r in rows if r['copies'] == copies and r['stage'] == stage)
        if r1['peak_rss_mib'] and rn['peak_rss_mib']:
            ratios[stage] = rn['peak_rss_mib'] / r1['peak_rss_mib']
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=['copies', 'stage', 'scans', 'updates', 'wall_s',
                                        'peak_rss_mib', 'peak_source', 'rss_ratio_vs_1x'],
                       lineterminator='\n')
    w.writeheader()
    for r in rows:
        ratio = ratios.get(r['stage']) if r['copies'] != 1 else 1.0
        w.writerow({**r, 'rss_ratio_vs_1x': '' if ratio is None else f'{ratio:.3f}'})
    atomic_write_text(out_dir / 'longlog.csv', buf.getvalue())
    res = {'source': src.name, 'copies': copies, 'overrides': overrides or [], 'bag': bag_info,
           'rows': rows, 'ratios': ratios}
    atomic_write_text(out_dir / 'longlog.json', json.dumps(res, indent=1))
    return res


def _rerender_rows(base: dict, info: dict, wall_digits: int) -> list[dict]:
    """The rows of one ``measure_stage('rerender')`` result: the whole re-render, then each of
    its stages (``base``: the columns shared by the rows)."""
    rows = [{**base, 'stage': 'rerender', 'wall_s': round(info['wall_s'], wall_digits),
             'cpu_s': round(sum(info['stage_cpu_s'].values()), 2),
             'peak_rss_mib': round(info['peak_rss_mib'], 1), 'peak_source': info['peak_source']}]
    for sub, peak in info['stage_peaks_mib'].items():
        rows.append({**base, 'stage': f'rerender/{sub}',
                     'wall_s': round(info['stage_wall_s'][sub], wall_digits),
                     'cpu_s': round(info['stage_cpu_s'][sub], 2),
                     'peak_rss_mib': None if math.isnan(peak) else round(peak, 1),
                     'peak_source': 'max VmRSS sample in the stage'})
    return rows


def run_rerender_part(out_dir: Path, runs: dict[int, Path], *, work_dir: Path | None = None,
                      overrides: list[str] | None = None) -> dict:
    """Peak RSS and CPU time of the map stages (render pass, products, report) re-run on
    finished ``map`` run folders of the log ×1 and ×N (``runs``: copies → run folder), each
    in a fresh process; writes ``rerender.csv`` and ``rerender.json``.

    The filter is not run again (its stage is measured by ``run_memory_part``), so the
    current render/export code can be measured on a 10× log in minutes.
    """
    import shutil

    from stsoslam_offline.mapjob import atomic_write_text
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    with _Work(work_dir) as work:
        for n in sorted(runs):
            info = measure_stage('rerender', Path(runs[n]), work / f'rerender-x{n}', overrides)
            base = {'copies': n, 'scans': info['scans'], 'updates': info.get('updates'),
                    'landmarks': info.get('landmarks')}
            stage_rows = _rerender_rows(base, info, wall_digits=2)
            stage_rows[0]['map_products'] = info.get('map_products')
            rows += stage_rows
            shutil.rmtree(work / f'rerender-x{n}' / 'run-rerender', ignore_errors=True)
    one = min(runs)
    ratios = {}
    for r in rows:
        r1 = next(x for x in rows if x['copies'] == one and x['stage'] == r['stage'])
        if r1['peak_rss_mib'] and r['peak_rss_mib']:
            ratios[(r['copies'], r['stage'])] = r['peak_rss_mib'] / r1['peak_rss_mib']
    buf = io.StringIO()
    fields = ['copies', 'stage', 'scans', 'updates', 'landmarks', 'wall_s', 'cpu_s',
              'peak_rss_mib', 'peak_source', 'rss_ratio_vs_1x']
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator='\n', extrasaction='ignore')
    w.writeheader()
    for r in rows:
        ratio = ratios.get((r['copies'], r['stage']))
        w.writerow({**r, 'rss_ratio_vs_1x': '' if ratio is None else f'{ratio:.3f}'})
    atomic_write_text(out_dir / 'rerender.csv', buf.getvalue())
    res = {'runs': {str(k): str(v) for k, v in runs.items()}, 'overrides': overrides or [],
           'rows': rows, 'ratios': {f'{c}|{s}': v for (c, s), v in ratios.items()}}
    atomic_write_text(out_dir / 'rerender.json', json.dumps(res, indent=1))
    return res


def repeat_run_folder(src_run: Path, dst_run: Path, long_log: Path, copies: int,
                      gap_s: float = 1.0) -> Path:
    """A run folder for ``long_log`` (``src_run``'s log written ``copies`` times by
    ``write_repeated_bag``) whose trajectories are ``src_run``'s repeated: the case of a
    filter that relocalises exactly on every pass, so the map stays the map of one copy.

    Only for measuring the map stages (``rerender``) on a long log without a filter run
    that takes an hour: the landmarks are ``src_run``'s, the paths are tiled with the time
    shift of the repeated bag.
    """
    import shutil

    from stsoslam_offline.evaluation.trajectory import read_tum, write_tum
    from stsoslam_offline.types import Trajectory

    src_run, dst_run = Path(src_run), Path(dst_run)
    if dst_run.exists():
        shutil.rmtree(dst_run)
    dst_run.mkdir(parents=True)
    for name in ('config.yaml', 'landmarks.geojson'):
        shutil.copyfile(src_run / name, dst_run / name)
    summary = json.loads((src_run / 'run.json').read_text())
    span = None
    for name in ('trajectory.tum', 'trajectory_filtered.tum', 'odometry.tum'):
        tr = read_tum(src_run / name)
        if span is None:
            span = float(tr.stamps[-1] - tr.stamps[0])
        shift = np.repeat(np.arange(copies) * (span + gap_s), len(tr))
        write_tum(Trajectory(np.tile(tr.stamps, copies) + shift, np.tile(tr.poses, (copies, 1))),
                  dst_run / name)
    d = np.load(src_run / 'diagnostics.npz')
    ushift = np.repeat(np.arange(copies) * (span + gap_s), len(d['update_stamps']))
    np.savez_compressed(dst_run / 'diagnostics.npz',
                        update_stamps=np.tile(d['update_stamps'], copies) + ushift,
                        ess=np.tile(d['ess'], copies), fading=np.tile(d['fading'], copies),
                        pose_std=np.tile(d['pose_std'], copies),
                        stamps=np.tile(d['stamps'], copies) + np.repeat(
                            np.arange(copies) * (span + gap_s), len(d['stamps'])))
    summary['input'] = {**summary['input'], 'path': str(long_log), 'sha256': None}
    summary['counts'] = {**summary['counts'],
                         'scans': summary['counts']['scans'] * copies,
                         'updates': summary['counts'].get('updates', 0) * copies}
    summary['note'] = (f'{src_run.name} repeated {copies}x (trajectories tiled): a stand-in '
                       'for measuring the map stages, not a filter run')
    (dst_run / 'run.json').write_text(json.dumps(summary, indent=1))
    return dst_run


def run_profile_part(out_dir: Path, data_dir: Path, *, overrides: list[str] | None = None,
                     work_dir: Path | None = None, source: Path | None = None) -> dict:
    """cProfile of one whole ``map`` run; writes ``profile.txt`` and ``profile.json``."""
    import shutil

    from stsoslam_offline.mapjob import atomic_write_text
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    src = _src(data_dir, source)
    with _Work(work_dir) as work:
        prof = measure_stage('profile', src, work / 'profile', overrides)
        shutil.copyfile(work / 'profile' / 'profile.txt', out_dir / 'profile.txt')
        shutil.copyfile(work / 'profile' / 'profile.pstats', out_dir / 'profile.pstats')
        shutil.rmtree(work / 'profile' / 'run-profile', ignore_errors=True)
    prof.update(source=src.name, overrides=overrides or [])
    atomic_write_text(out_dir / 'profile.json', json.dumps(prof, indent=1))
    return prof


def write_section(out_dir: Path) -> Path:
    """Compose ``SECTION.md`` from ``longlog.json`` and ``profile.json`` (whichever exist)."""
    out_dir = Path(out_dir)
    mem = json.loads((out_dir / 'longlog.json').read_text()) if (out_dir / 'longlog.json').is_file() else None
    prof = json.loads((out_dir / 'profile.json').read_text()) if (out_dir / 'profile.json').is_file() else None
    _write_outputs(out_dir, mem, prof)
    extra = []
    if (out_dir / 'NOTES.md').is_file():          # hand-written reading of the tables
        extra += [(out_dir / 'NOTES.md').read_text().rstrip('\n'), '']
    for name, fn in (('maprun.json', _maprun_markdown), ('rerender.json', _rerender_markdown)):
        if (out_dir / name).is_file():
            extra += fn(json.loads((out_dir / name).read_text()))
    if extra:
        from stsoslam_offline.mapjob import atomic_write_text
        text = (out_dir / 'SECTION.md').read_text().split('\n')
        head, rest = text[:2], text[2:]
        if rest and mem is not None:
            rest = ['### Earlier measurement (previous session, older code)', ''] + rest
        atomic_write_text(out_dir / 'SECTION.md', '\n'.join(head + extra + rest))
    return out_dir / 'SECTION.md'


def collect_map_runs(out_dir: Path, results: list[tuple[str, int, Path]],
                     stem: str = 'maprun') -> dict:
    """Rows of ``maprun.csv`` / ``maprun.json`` from result JSONs that ``measure_stage('map')``
    left (``results``: (code label, copies, JSON path)) — whole-run and per-stage peaks."""
    from stsoslam_offline.mapjob import atomic_write_text
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    rows = []
    for label, n, path in results:
        info = _with_peak(json.loads(Path(path).read_text()))
        t = info.get('timings_s') or {}
        rows.append({'code': label, 'copies': n, 'stage': 'map', 'scans': info.get('scans'),
                     'wall_s': round(info['wall_s'], 1), 'peak_rss_mib': round(info['peak_rss_mib'], 1),
                     'peak_source': info['peak_source']})
        for sub, peak in (info.get('stage_peaks_mib') or {}).items():
            secs = t.get(dict(_MAP_STAGES)[sub])
            rows.append({'code': label, 'copies': n, 'stage': f'map/{sub}', 'scans': info.get('scans'),
                         'wall_s': None if secs is None else round(secs, 1),
                         'peak_rss_mib': None if peak is None or math.isnan(peak) else round(peak, 1),
                         'peak_source': 'max VmRSS sample in the stage'})
    for r in rows:
        one = next((x for x in rows if x['code'] == r['code'] and x['copies'] == 1
                    and x['stage'] == r['stage']), None)
        r['rss_ratio_vs_1x'] = (round(r['peak_rss_mib'] / one['peak_rss_mib'], 3)
                                if one and one['peak_rss_mib'] and r['peak_rss_mib'] else None)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator='\n')
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(Path(out_dir) / f'{stem}.csv', buf.getvalue())
    res = {'rows': rows}
    atomic_write_text(Path(out_dir) / f'{stem}.json', json.dumps(res, indent=1))
    return res


def _fmt_cell(v, nd: int = 0) -> str:
    return '' if v is None else (f'{v:.{nd}f}' if isinstance(v, (int, float)) else str(v))


def _maprun_markdown(res: dict) -> list[str]:
    md = ['### Whole `map` runs, peak RSS per stage', '',
          '| code | copies | stage | scans | wall [s] | peak RSS [MiB] | vs 1× |',
          '| --- | ---: | --- | ---: | ---: | ---: | ---: |']
    for r in res['rows']:
        md.append(f"| {r['code']} | {r['copies']} | {r['stage']} | {r['scans']} | "
                  f"{_fmt_cell(r['wall_s'])} | {_fmt_cell(r['peak_rss_mib'])} | "
                  f"{_fmt_cell(r['rss_ratio_vs_1x'], 2)} |")
    return md + ['']


def _rerender_markdown(res: dict) -> list[str]:
    md = ['### Map stages re-run on finished runs (`rerender`: second log pass, products, report)', '',
          '| copies | stage | scans | landmarks | wall [s] | CPU [s] | peak RSS [MiB] | vs 1× |',
          '| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |']
    ratios = res.get('ratios', {})
    for r in res['rows']:
        ratio = ratios.get(f"{r['copies']}|{r['stage']}")
        md.append(f"| {r['copies']} | {r['stage']} | {r['scans']} | {_fmt_cell(r.get('landmarks'))} | "
                  f"{_fmt_cell(r['wall_s'], 1)} | {_fmt_cell(r['cpu_s'], 1)} | "
                  f"{_fmt_cell(r['peak_rss_mib'])} | {_fmt_cell(ratio, 2)} |")
    prods = [(r['copies'], r['map_products']) for r in res['rows'] if r.get('map_products')]
    if prods:
        md += ['', '| copies | grid cells | scans ray-cast | cloud returns | cloud points | voxel [m] | '
               'DXF occupied points | map.png cells/pixel |',
               '| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |']
        for n, mp in prods:
            g, c = mp.get('grid', {}), mp.get('cloud', {})
            md.append(f"| {n} | {g.get('cells', 0):,} | {g.get('scans_rendered', 0):,} | "
                      f"{c.get('returns', 0):,} | {c.get('points', 0):,} | {c.get('voxel_m')} | "
                      f"{mp.get('dxf_occupied_points', 0):,} | {mp.get('png_cells_per_pixel')} |")
    return md + ['']


def _write_outputs(out_dir: Path, mem: dict | None, prof: dict | None) -> None:
    from stsoslam_offline.mapjob import atomic_write_text
    md = ['## Long logs: memory and where the time goes', '']
    if mem is not None:
        rows, ratios, bag_info, copies = mem['rows'], mem['ratios'], mem['bag'], mem['copies']
        cfg_note = (', '.join(f'`{o}`' for o in mem['overrides']) + ' (both lengths)'
                    if mem['overrides'] else 'the default config')
        md += [f'`{mem["source"]}` ({rows[0]["scans"] if rows else "?"} scans) against the same '
               f'log repeated {copies}× ({bag_info["scans"]} scans, {bag_info["span_s"] / 3600:.1f} h '
               f'of driving; odometry continued across copies, time shifted), {cfg_note}. '
               "Each stage ran in its own process; peak RSS is that process's own high-water "
               'mark (`VmHWM`) where recorded, else the largest of its VmRSS samples taken every '
               "50 ms (column `peak_source` in `longlog.csv`; the parent's `ru_maxrss` is not used "
               "because a vfork/exec child inherits the parent's peak). The `map/...` rows split "
               'the `map` run by stage from those samples. '
               'Produced by `stsoslam_offline.bench.longlog.run_longlog_bench` '
               f'(the {copies}× bag, {bag_info["bytes"] / 1e6:.0f} MB'
               + (f', took {bag_info["write_s"]:.0f} s to write' if bag_info.get('write_s') else '')
               + '). Wall times were measured on a shared, '
               'busy 2-core machine: read them as rough.', '',
               '| stage | copies | scans | wall time [s] | peak RSS [MiB] | RSS vs 1× |',
               '| --- | ---: | ---: | ---: | ---: | ---: |']
        for r in rows:
            ratio = ratios.get(r['stage']) if r['copies'] != 1 else 1.0
            wall = '' if r['wall_s'] is None else f"{r['wall_s']:.1f}"
            peak = '' if r['peak_rss_mib'] is None else f"{r['peak_rss_mib']:.0f}"
            md.append(f"| {r['stage']} | {r['copies']} | {r['scans']} | {wall} | {peak} | "
                      + ('' if ratio is None else f'{ratio:.2f}') + ' |')
        md.append('')
        main = {k: v for k, v in ratios.items() if '/' not in k}
        verdict = ', '.join(f'{s}: {v:.2f}×' for s, v in main.items())
        ok = all(v < RSS_RATIO_LIMIT for v in main.values())
        md.append(f'Peak RSS ratio {copies}× / 1×: {verdict} — '
                  + ('below' if ok else '**not** below') + f' the {RSS_RATIO_LIMIT}× target.')
        md.append('')
    if prof is not None:
        t = prof.get('timings_s', {})
        total = t.get('total_s') or prof['wall_s']
        cfg_note = ', '.join(f'`{o}`' for o in prof.get('overrides', [])) or 'default config'
        md += [f'### Profile of one `map` run on `{prof.get("source", "?")}`', '',
               f'cProfile of `run_map` ({prof.get("scans")} scans, {cfg_note}; '
               f'{prof["wall_s"]:.1f} s wall clock under the profiler on the shared machine; '
               'the profiler slows Python-heavy code more than numpy-heavy code). Groups are inclusive: the filter\'s time contains '
               'association. Full listing by cumulative time: `profile.txt`.', '',
               '| part (cProfile, entry functions) | time [s] | share of the run |',
               '| --- | ---: | ---: |']
        for name, secs in prof['groups'].items():
            if secs is None:
                md.append(f'| {name} | not in this profile | |')
            else:
                md.append(f'| {name} | {secs:.1f} | {100 * secs / prof["wall_s"]:.0f}% |')
        md += ['', '| stage (run.json `timings_s`) | time [s] |', '| --- | ---: |']
        for k, v in t.items():
            if isinstance(v, (int, float)):
                md.append(f'| {k} | {v:.2f} |')
        md.append('')
        md.append(f'(run.json total under the profiler: {total:.1f} s)')
        md.append('')
    atomic_write_text(out_dir / 'SECTION.md', '\n'.join(md))


if __name__ == '__main__':      # the stage subprocess (see measure_stage)
    _stage_child(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4]), sys.argv[5:])


# --------------------------------------------------------------------------- A/B of the map stages

def collect_rerender_runs(out_dir: Path, results: list[tuple[str, int, Path]],
                          stem: str = 'rerender_ab') -> dict:
    """Rows of ``<stem>.csv`` / ``<stem>.json`` from result JSONs that
    ``measure_stage('rerender')`` left (``results``: (code label, copies, JSON path)): peak
    RSS and CPU per map stage, several code versions on the same run folders; the ratio
    is against the same code's ×1 row."""
    from stsoslam_offline.mapjob import atomic_write_text
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for label, n, path in results:
        info = _with_peak(json.loads(Path(path).read_text()))
        base = {'code': label, 'copies': n, 'scans': info.get('scans'),
                'landmarks': info.get('landmarks')}
        stage_rows = _rerender_rows(base, info, wall_digits=1)
        rows += stage_rows
        mp = info.get('map_products') or {}
        stage_rows[0].update(
            grid_cells=(mp.get('grid') or {}).get('cells'),
            cloud_points=(mp.get('cloud') or {}).get('points'),
            cloud_voxel_m=(mp.get('cloud') or {}).get('voxel_m'))
    for r in rows:
        one = next((x for x in rows if x['code'] == r['code'] and x['copies'] == 1
                    and x['stage'] == r['stage']), None)
        r['rss_ratio_vs_1x'] = (round(r['peak_rss_mib'] / one['peak_rss_mib'], 3)
                                if one and one['peak_rss_mib'] and r['peak_rss_mib'] else None)
    fields = ['code', 'copies', 'stage', 'scans', 'landmarks', 'wall_s', 'cpu_s', 'peak_rss_mib',
              'peak_source', 'rss_ratio_vs_1x', 'grid_cells', 'cloud_points', 'cloud_voxel_m']
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator='\n', extrasaction='ignore')
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out_dir / f'{stem}.csv', buf.getvalue())
    res = {'rows': rows}
    atomic_write_text(out_dir / f'{stem}.json', json.dumps(res, indent=1))
    return res


def rerender_ab_markdown(res: dict) -> list[str]:
    """The ``collect_rerender_runs`` rows as a Markdown table."""
    md = ['| code | copies | stage | wall [s] | CPU [s] | peak RSS [MiB] | vs 1× (same code) |',
          '| --- | ---: | --- | ---: | ---: | ---: | ---: |']
    for r in res['rows']:
        md.append(f"| {r['code']} | {r['copies']} | {r['stage']} | {_fmt_cell(r['wall_s'], 1)} | "
                  f"{_fmt_cell(r['cpu_s'], 1)} | {_fmt_cell(r['peak_rss_mib'])} | "
                  f"{_fmt_cell(r['rss_ratio_vs_1x'], 2)} |")
    return md + ['']


def write_session_section(out_dir: Path, intro: Path, earlier: Path) -> Path:
    """``SECTION.md`` = the session's text (``intro``, Markdown with ``{maprun}`` and
    ``{rerender_ab}`` placeholders filled from ``maprun_s3.json`` / ``rerender_ab.json``)
    followed by the earlier sessions' section (``earlier``)."""
    from stsoslam_offline.mapjob import atomic_write_text
    out_dir = Path(out_dir)
    parts = {'maprun': '', 'rerender_ab': ''}
    if (out_dir / 'maprun_s3.json').exists():
        parts['maprun'] = '\n'.join(_maprun_markdown(
            json.loads((out_dir / 'maprun_s3.json').read_text()))[2:])
    if (out_dir / 'rerender_ab.json').exists():
        parts['rerender_ab'] = '\n'.join(rerender_ab_markdown(
            json.loads((out_dir / 'rerender_ab.json').read_text())))
    text = Path(intro).read_text().format(**parts)
    earlier_text = Path(earlier).read_text() if Path(earlier).exists() else ''
    atomic_write_text(out_dir / 'SECTION.md', text.rstrip() + '\n\n' + earlier_text)
    return out_dir / 'SECTION.md'


def session3_section(bench_dir: Path = Path('benchmarks/longlog')) -> Path:
    """Rebuild this session's tables and ``SECTION.md`` from the JSONs in ``raw_s3/``
    (``rerender_<commit>_x<N>.json``, ``map_<commit>_x<N>.json``, as ``measure_stage`` left them)."""
    import re
    raw = Path(bench_dir) / 'raw_s3'
    found = []
    for p in sorted(raw.glob('*.json')):
        m = re.fullmatch(r'(rerender|map)_([0-9a-f]+)_x(\d+)\.json', p.name)
        if m:
            found.append((m.group(1), m.group(2), int(m.group(3)), p))
    order = lambda t: (t[1] != '5878d36', t[1], t[2])            # noqa: E731 - before first
    rer = sorted((t for t in found if t[0] == 'rerender'), key=order)
    runs = sorted((t for t in found if t[0] == 'map'), key=order)
    if rer:
        collect_rerender_runs(bench_dir, [(c, n, p) for _, c, n, p in rer])
    if runs:
        collect_map_runs(bench_dir, [(c, n, p) for _, c, n, p in runs], stem='maprun_s3')
    return write_session_section(bench_dir, Path(bench_dir) / 'session3_intro.md',
                                 Path(bench_dir) / 'SECTION_session2.md')


# --------------------------------------------------------------------------- the refinement alone

REFINE_FIELDS = ['code', 'copies', 'phase', 'wall_s', 'cpu_s', 'rss_start_mib', 'rss_peak_mib',
                 'vmhwm_end_mib', 'traced_peak_mib']


def collect_refine_runs(out_dir: Path, results: list[tuple[str, int, Path]],
                        stem: str = 'refine_phases') -> dict:
    """``<stem>.csv`` / ``<stem>.json`` from result JSONs that ``measure_stage('refine')`` (or
    ``'refine-trace'``) left (``results``: (code label, copies, JSON path)): one row per phase
    of the refinement plus a ``total`` row (the child's CPU and VmHWM), and per run the graph's
    size (keyframes, loop edges proposed / accepted / kept)."""
    from stsoslam_offline.mapjob import atomic_write_text
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, runs = [], []
    for label, n, path in results:
        info = json.loads(Path(path).read_text())
        for p in info['phases']:
            rows.append({'code': label, 'copies': n, **{k: p.get(k) for k in REFINE_FIELDS[2:]}})
        rows.append({'code': label, 'copies': n, 'phase': 'total', 'wall_s': info.get('wall_s'),
                     'cpu_s': info.get('cpu_s'), 'rss_start_mib': info.get('rss_before_mib'),
                     'rss_peak_mib': None, 'vmhwm_end_mib': info.get('vmhwm_mib')})
        ref = info.get('refine') or {}
        runs.append({'code': label, 'copies': n, 'scans': info.get('scans'),
                     'landmarks': info.get('landmarks'), 'traced': info.get('traced'),
                     **{k: ref.get(k) for k in ('nodes', 'odometry_edges', 'loop_edges_proposed',
                                                'loop_edges_accepted', 'loop_edges_kept',
                                                'optimizer_iterations', 'keyframe_points_bytes')}})
    buf = io.StringIO()
    w = csv.DictWriter(buf, REFINE_FIELDS, lineterminator='\n', extrasaction='ignore')
    w.writeheader()
    for r in rows:
        w.writerow({k: (f'{v:.2f}' if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(out_dir / f'{stem}.csv', buf.getvalue())
    res = {'rows': rows, 'runs': runs}
    atomic_write_text(out_dir / f'{stem}.json', json.dumps(res, indent=1))
    return res


def refine_phases_markdown(res: dict) -> list[str]:
    """Markdown table of ``collect_refine_runs``' rows (one line per phase)."""
    md = ['| code | copies | phase | wall [s] | CPU [s] | RSS at start [MiB] | RSS peak (50 ms samples) '
          '[MiB] | VmHWM at end [MiB] | traced peak [MiB] |', '| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |']
    for r in res['rows']:
        md.append(f"| {r['code']} | {r['copies']} | {r['phase']} | {_fmt_cell(r.get('wall_s'), 1)} | "
                  f"{_fmt_cell(r.get('cpu_s'), 1)} | {_fmt_cell(r.get('rss_start_mib'), 1)} | "
                  f"{_fmt_cell(r.get('rss_peak_mib'), 1)} | {_fmt_cell(r.get('vmhwm_end_mib'), 1)} | "
                  f"{_fmt_cell(r.get('traced_peak_mib'), 1)} |")
    md += ['', '| code | copies | keyframes | odometry edges | loops proposed | accepted | kept | LM it. | keyframe points [MB] |',
           '| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |']
    for r in res['runs']:
        kb = r.get('keyframe_points_bytes')
        md.append(f"| {r['code']} | {r['copies']} | {r.get('nodes')} | {r.get('odometry_edges')} | "
                  f"{r.get('loop_edges_proposed')} | {r.get('loop_edges_accepted')} | "
                  f"{r.get('loop_edges_kept')} | {r.get('optimizer_iterations')} | "
                  f"{_fmt_cell(kb / 1e6 if kb else None, 1)} |")
    return md + ['']
