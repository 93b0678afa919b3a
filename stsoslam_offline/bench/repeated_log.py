"""Why the filter's map grows per lap on the repeated Intel log (issue 6): a measurement tool.

``bench.longlog.write_repeated_bag`` moves copy k's odometry so that it continues from where
copy k−1 ended, which assumes the robot ends its log where it started. The refined trajectory of
a default run says it does (within 0.1–0.2 m and 3°), so that construction is consistent; an
earlier 5-particle run (ending 7.2 m / 33° off) had suggested a "kidnapped robot" at every copy
boundary. ``write_closed_repeated_bag`` tests that hypothesis: the same repeated log with each
copy's odometry moved by a given motion from the end pose back to the start (``closing``, in the
end pose's robot frame, e.g. from a trajectory's first and last poses). Measured (benchmarks/
filters/SECTION.md, session 6): jumping the odometry does not remove the doubling of the map; the
cause is the filter's own drift over a lap (its particles end 4–4.5 m from the place the refinement
puts them, i.e. from its own map of the start area). ``summary`` prints a run folder's landmark
counts and each lap's first and last pose (prints, being a bench script).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from stsoslam_offline import geometry


def closing_from_trajectory(tum: Path) -> np.ndarray:
    """(3,) motion from the last pose of a TUM trajectory back to its first, in the last pose's
    robot frame (``geometry.between(last, first)``) [m, m, rad]."""
    a = np.loadtxt(tum)
    yaw = 2.0 * np.arctan2(a[:, 6], a[:, 7])
    first = np.array([a[0, 1], a[0, 2], yaw[0]])
    last = np.array([a[-1, 1], a[-1, 2], yaw[-1]])
    return geometry.between(last, first)


def write_closed_repeated_bag(src: Path, dst: Path, copies: int, closing: np.ndarray,
                              gap_s: float = 1.0) -> dict:
    """``longlog.write_repeated_bag`` with the odometry of each copy moved by ``closing`` (the
    robot's motion from its end pose back to its start, robot frame) on top of the continuation:
    the copy's odometry starts at ``last ∘ closing`` instead of ``last``."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    from stsoslam_offline.bench.longlog import _POSE, _header_end, _patch, _skip_string, _yaw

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
        # end ∘ closing ∘ start⁻¹: copy k+1's first odometry pose is copy k's last ∘ closing
        loop = geometry.compose(geometry.compose(last, np.asarray(closing, float)),
                                geometry.inverse(first))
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
    return {'copies': copies, 'messages': n_msgs, 'scans': n_scans, 'closing': list(map(float, closing)),
            'bytes': Path(dst).stat().st_size}


def lap_landmarks(run_dir: Path, copies: int) -> dict:
    """Landmark counts of a finished run folder (run.json) and the first and last pose of each
    lap of its trajectory (the ``copies`` laps have the same number of scans)."""
    summary = json.loads((Path(run_dir) / 'run.json').read_text(encoding='utf-8'))
    a = np.loadtxt(Path(run_dir) / 'trajectory.tum')
    yaw = 2.0 * np.arctan2(a[:, 6], a[:, 7])
    laps = []
    for lap in np.array_split(np.arange(a.shape[0]), copies):
        i, j = lap[0], lap[-1]
        laps.append({'start': [round(float(a[i, 1]), 2), round(float(a[i, 2]), 2), round(float(np.degrees(yaw[i])), 1)],
                     'end': [round(float(a[j, 1]), 2), round(float(a[j, 2]), 2), round(float(np.degrees(yaw[j])), 1)]})
    return {'landmarks': summary['counts']['landmarks'],
            'landmarks_line': summary['counts'].get('landmarks_line'),
            'landmarks_point': summary['counts'].get('landmarks_point'), 'laps': laps}


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.repeated_log')
    sub = ap.add_subparsers(dest='cmd', required=True)
    w = sub.add_parser('write', help='write a repeated bag, plain or closed')
    w.add_argument('src')
    w.add_argument('dst')
    w.add_argument('--copies', type=int, default=3)
    w.add_argument('--closing-from', help='TUM trajectory of a run on one copy (closed bag)')
    s = sub.add_parser('summary', help='landmark counts and laps of run folders')
    s.add_argument('runs', nargs='+')
    s.add_argument('--copies', type=int, default=1)
    a = ap.parse_args(argv)
    if a.cmd == 'write':
        t0 = time.perf_counter()
        if a.closing_from:
            info = write_closed_repeated_bag(Path(a.src), Path(a.dst), a.copies,
                                             closing_from_trajectory(Path(a.closing_from)))
        else:
            from stsoslam_offline.bench.longlog import write_repeated_bag
            info = write_repeated_bag(Path(a.src), Path(a.dst), a.copies)
        info['wall_s'] = time.perf_counter() - t0
        print(json.dumps(info))
    else:
        for r in a.runs:
            print(r, json.dumps(lap_landmarks(Path(r), a.copies)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
