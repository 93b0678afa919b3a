"""The long-log benchmark's tools: the repeated bag and the profile grouping."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from stsoslam_offline.bench.longlog import profile_groups, write_repeated_bag


def _write_bag(path: Path, poses: list[tuple[float, float, float]], t0: float = 100.0) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC)
    if 'tf2_msgs/msg/TFMessage' not in ts.types:
        ts.register(get_types_from_msg('geometry_msgs/TransformStamped[] transforms',
                                       'tf2_msgs/msg/TFMessage'))
    T = ts.types
    Time, Header = T['builtin_interfaces/msg/Time'], T['std_msgs/msg/Header']

    def stamp(t):
        return Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))

    def quat(yaw):
        return T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    with Writer(path) as w:
        c_scan = w.add_connection('/scan', 'sensor_msgs/msg/LaserScan', typestore=ts)
        c_odom = w.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=ts)
        c_tf = w.add_connection('/tf', 'tf2_msgs/msg/TFMessage', typestore=ts)
        for i, (x, y, th) in enumerate(poses):
            t = t0 + 0.1 * i
            hdr = Header(seq=i, stamp=stamp(t), frame_id='odom')
            pose = T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=x, y=y, z=0.0),
                                               orientation=quat(th))
            odom = T['nav_msgs/msg/Odometry'](
                header=hdr, child_frame_id='base_link',
                pose=T['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=np.zeros(36)),
                twist=T['geometry_msgs/msg/TwistWithCovariance'](
                    twist=T['geometry_msgs/msg/Twist'](linear=T['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0),
                                                       angular=T['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)),
                    covariance=np.zeros(36)))
            tf = T['tf2_msgs/msg/TFMessage'](transforms=[T['geometry_msgs/msg/TransformStamped'](
                header=hdr, child_frame_id='base_link',
                transform=T['geometry_msgs/msg/Transform'](
                    translation=T['geometry_msgs/msg/Vector3'](x=x, y=y, z=0.0), rotation=quat(th)))])
            scan = T['sensor_msgs/msg/LaserScan'](
                header=Header(seq=i, stamp=stamp(t + 0.01), frame_id='laser'), angle_min=-1.0,
                angle_max=1.0, angle_increment=1.0, time_increment=0.0, scan_time=0.0, range_min=0.1,
                range_max=10.0, ranges=np.array([1.0, 2.0, 3.0], dtype=np.float32),
                intensities=np.zeros(0, dtype=np.float32))
            ns = int(round(t * 1e9))
            w.write(c_odom, ns, ts.serialize_ros1(odom, 'nav_msgs/msg/Odometry'))
            w.write(c_tf, ns, ts.serialize_ros1(tf, 'tf2_msgs/msg/TFMessage'))
            w.write(c_scan, ns + 10_000_000, ts.serialize_ros1(scan, 'sensor_msgs/msg/LaserScan'))


def _yaw(q) -> float:
    return 2 * math.atan2(q.z, q.w)


def test_repeated_bag_shifts_time_and_continues_odometry(tmp_path):
    from rosbags.highlevel import AnyReader
    poses = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.5), (2.0, 1.0, 1.0), (2.5, 2.0, math.pi / 2)]
    src, dst = tmp_path / 'src.bag', tmp_path / 'x3.bag'
    _write_bag(src, poses)
    info = write_repeated_bag(src, dst, 3, gap_s=1.0)
    assert (info['copies'], info['scans'], info['messages']) == (3, 12, 36)
    odom, tf, scans = [], [], []
    with AnyReader([dst]) as r:
        for c, ts, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            if c.topic == '/odom':
                p = m.pose.pose
                odom.append((ts, m.header.stamp.sec + m.header.stamp.nanosec * 1e-9,
                             p.position.x, p.position.y, _yaw(p.orientation)))
            elif c.topic == '/tf':
                tr = m.transforms[0].transform
                tf.append((tr.translation.x, tr.translation.y, _yaw(tr.rotation)))
            else:
                scans.append((ts, m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, list(m.ranges)))
    span = 0.1 * 3 + 0.01                 # first odom → last scan [s]
    for k in range(3):
        shift = k * (span + 1.0)
        for i in range(4):
            ts_ns, stamp, *_ = odom[4 * k + i]
            assert stamp == pytest.approx(100.0 + 0.1 * i + shift, abs=1e-6)
            assert ts_ns == pytest.approx((100.0 + 0.1 * i + shift) * 1e9, abs=2e3)
            assert scans[4 * k + i][1] == pytest.approx(100.01 + 0.1 * i + shift, abs=1e-6)
            assert scans[4 * k + i][2] == [1.0, 2.0, 3.0]
    # copy k starts where copy k-1 ended; relative motion within a copy is unchanged
    for k in (1, 2):
        assert odom[4 * k][2:] == pytest.approx(odom[4 * k - 1][2:], abs=1e-9)
        for i in range(1, 4):
            a, b = np.array(odom[4 * k + i - 1][2:]), np.array(odom[4 * k + i][2:])
            a0, b0 = np.array(poses[i - 1]), np.array(poses[i])
            from stsoslam_offline.geometry import between
            assert between(a, b) == pytest.approx(between(a0, b0), abs=1e-9)
    assert np.allclose(np.array(tf), np.array([o[2:] for o in odom]), atol=1e-9)


def test_profile_groups_count_entry_edges_only():
    # pstats layout: key -> (cc, nc, tottime, cumtime, callers{caller_key: (cc, nc, tt, ct)})
    run = ('/x/stsoslam_offline/mapjob.py', 1, 'run_map')
    slam = ('/x/stsoslam_offline/pipeline.py', 1, 'run_slam')
    step = ('/x/stsoslam_offline/filters/framework.py', 1, 'step')
    inner = ('/x/stsoslam_offline/filters/stsoslam.py', 1, 'step')      # nested step: not twice
    assoc = ('/x/stsoslam_offline/filters/association.py', 1, 'associate_unknown')
    pairs = ('/x/stsoslam_offline/mapjob.py', 2, 'paired_scans')
    stats = {
        run: (1, 1, 0.1, 10.0, {}),
        slam: (1, 1, 0.1, 8.0, {run: (1, 1, 0.1, 8.0)}),
        step: (5, 5, 1.0, 6.0, {slam: (5, 5, 1.0, 6.0)}),
        inner: (5, 5, 1.0, 4.0, {step: (5, 5, 1.0, 4.0)}),
        assoc: (5, 5, 2.0, 2.0, {inner: (5, 5, 2.0, 2.0)}),
        pairs: (2, 2, 0.5, 3.0, {slam: (1, 1, 0.2, 1.0), run: (1, 1, 0.3, 2.0)}),
    }
    g = profile_groups(stats)
    assert g['filter step (incl. association)'] == pytest.approx(6.0)
    assert g['association'] == pytest.approx(2.0)
    assert g['reading (log → paired scans, both passes)'] == pytest.approx(3.0)
    assert g['rendering (occupancy grid ray casting)'] is None      # no such function here


def test_rerender_part_measures_the_map_stages_of_finished_runs(tmp_path):
    """The render pass, products and report of a finished run, re-run in a child process:
    per-stage peak RSS and CPU time, and the products recorded."""
    import csv
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from conftest import short_sample_copy

    from stsoslam_offline.bench.longlog import run_rerender_part
    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import run_map

    log = short_sample_copy(tmp_path / 'in', scans=30)
    run_map(log, tmp_path / 'run', load_config(None, ['frontend.odometry=raw']))
    res = run_rerender_part(tmp_path / 'bench', {1: tmp_path / 'run', 2: tmp_path / 'run'},
                            work_dir=tmp_path / 'work')
    stages = [(r['copies'], r['stage']) for r in res['rows']]
    assert stages == [(n, s) for n in (1, 2)
                      for s in ('rerender', 'rerender/render', 'rerender/export+report')]
    for r in res['rows']:
        assert r['scans'] == 30 and r['cpu_s'] >= 0 and r['peak_rss_mib'] > 10
    top = res['rows'][0]
    assert top['map_products']['cloud']['points'] > 0
    rows = list(csv.DictReader(open(tmp_path / 'bench' / 'rerender.csv')))
    assert len(rows) == 6 and rows[0]['rss_ratio_vs_1x'] == '1.000'
    assert (tmp_path / 'run' / 'run.json').is_file()            # the source run is untouched


def test_collect_map_runs_and_section(tmp_path):
    import json as _json

    from stsoslam_offline.bench.longlog import collect_map_runs, write_section
    res = []
    for label, n, peak in (('old', 1, 500.0), ('old', 3, 600.0), ('new', 1, 300.0), ('new', 3, 330.0)):
        p = tmp_path / f'{label}{n}.json'
        p.write_text(_json.dumps({'scans': 100 * n, 'wall_s': 10.0 * n, 'vmhwm_mib': peak,
                                  'timings_s': {'checksum_s': 0.1, 'slam_s': 5.0, 'render_s': 2.0,
                                                'export_s': 1.0},
                                  'stage_peaks_mib': {'checksum': float('nan'), 'slam': 100.0,
                                                      'render': 200.0, 'export+report': peak}}))
        res.append((label, n, p))
    out = collect_map_runs(tmp_path / 'b', res)
    top = [r for r in out['rows'] if r['stage'] == 'map']
    assert [r['rss_ratio_vs_1x'] for r in top] == [1.0, 1.2, 1.0, 1.1]
    assert next(r for r in out['rows'] if r['stage'] == 'map/checksum')['peak_rss_mib'] is None
    md = write_section(tmp_path / 'b').read_text()
    assert '| new | 3 | map | 300 | 30 | 330 | 1.10 |' in md


def test_collect_rerender_runs_and_session_section(tmp_path):
    import json as _json

    from stsoslam_offline.bench.longlog import collect_rerender_runs, write_session_section
    res = []
    for label, n, peak in (('old', 1, 200.0), ('old', 10, 320.0), ('new', 1, 150.0), ('new', 10, 180.0)):
        p = tmp_path / f'{label}{n}.json'
        p.write_text(_json.dumps({'scans': 100 * n, 'landmarks': 7, 'wall_s': 9.0 * n, 'vmhwm_mib': peak,
                                  'stage_wall_s': {'render': 5.0, 'export+report': 3.0},
                                  'stage_cpu_s': {'render': 2.0, 'export+report': 1.5},
                                  'stage_peaks_mib': {'render': peak, 'export+report': peak - 10},
                                  'map_products': {'grid': {'cells': 1000}, 'cloud': {'points': 5, 'voxel_m': 0.02}}}))
        res.append((label, n, p))
    out = collect_rerender_runs(tmp_path / 'b', res)
    top = [r for r in out['rows'] if r['stage'] == 'rerender']
    assert [r['rss_ratio_vs_1x'] for r in top] == [1.0, 1.6, 1.0, 1.2]
    assert top[0]['cpu_s'] == 3.5 and top[0]['grid_cells'] == 1000
    intro = tmp_path / 'intro.md'
    intro.write_text('## Long logs\n\n{rerender_ab}\n')
    (tmp_path / 'old.md').write_text('### Earlier\n')
    md = write_session_section(tmp_path / 'b', intro, tmp_path / 'old.md').read_text()
    assert '| new | 10 | rerender | 90.0 | 3.5 | 180 | 1.20 |' in md and md.endswith('### Earlier\n')


def test_odometry_max_step_flags_a_log_whose_odometry_jumps_back(tmp_path):
    from stsoslam_offline.bench.longlog import odometry_max_step_m
    assert odometry_max_step_m(tmp_path) is None                  # no odometry.tum
    rows = [(0.0, 0.0, 0.0), (1.0, 0.3, 0.4), (2.0, 0.6, 0.8),    # steps 0.5 m
            (3.0, 0.0, 0.0), (4.0, 0.3, 0.4)]                     # back to the start: 1.0 m
    (tmp_path / 'odometry.tum').write_text(
        ''.join(f'{t} {x} {y} 0 0 0 0 1\n' for t, x, y in rows))
    assert odometry_max_step_m(tmp_path) == pytest.approx(1.0)
    (tmp_path / 'odometry.tum').write_text(
        ''.join(f'{t} {x} {y} 0 0 0 0 1\n' for t, x, y in rows[:3]))
    assert odometry_max_step_m(tmp_path) == pytest.approx(0.5)


def test_refine_stage_measures_each_phase_of_the_refinement(tmp_path):
    """bench.longlog's 'refine' stage: the refinement alone on a finished run folder, in a
    fresh process, one row per phase (corridor sample, refinement off in the run)."""
    from stsoslam_offline.bench.longlog import (collect_refine_runs, measure_stage,
                                                refine_phases_markdown)
    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import run_map
    log = Path(__file__).resolve().parents[2] / 'sample_logs' / 'corridor.clf'
    if not log.is_file():
        pytest.skip(f'{log} not found')
    run = tmp_path / 'run'
    run_map(log, run, load_config(overrides=['refine.posegraph=false']), parallel=False)
    info = measure_stage('refine', run, tmp_path / 'm')
    names = [p['phase'] for p in info['phases']]
    assert names[:3] == ['keyframes', 'odometry_edges', 'loop_search_0']
    assert names[-2:] == ['propagate', 'landmarks'] and 'optimize_0' in names
    for p in info['phases']:
        assert p['cpu_s'] >= 0 and p['wall_s'] >= 0
        assert p['vmhwm_end_mib'] >= p['rss_start_mib'] > 10
    hwm = [p['vmhwm_end_mib'] for p in info['phases']]
    assert hwm == sorted(hwm) and info['vmhwm_mib'] >= hwm[-1]      # a high-water mark only rises
    assert info['refine']['nodes'] > 50 and info['refine']['loop_edges_kept'] >= 3
    (tmp_path / 'r.json').write_text(__import__('json').dumps(info))
    res = collect_refine_runs(tmp_path / 'out', [('test', 1, tmp_path / 'r.json')])
    assert [r['phase'] for r in res['rows']] == names + ['total']
    assert (tmp_path / 'out' / 'refine_phases.csv').read_text().count('\n') == len(names) + 2
    assert any('| test | 1 | landmarks |' in line for line in refine_phases_markdown(res))


def test_tree_rss_sums_a_process_and_its_children():
    import subprocess
    import sys
    import time

    from stsoslam_offline.bench.longlog import tree_rss_kib
    # a parent holding ~60 MiB that starts a child holding ~60 MiB
    code = ("import subprocess, sys, time; a = bytearray(60 << 20); "
            "c = subprocess.Popen([sys.executable, '-c', 'b = bytearray(60 << 20); "
            "import time; time.sleep(30)']); time.sleep(30)")
    proc = subprocess.Popen([sys.executable, '-c', code])
    try:
        best = 0
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and best < 120 * 1024:
            best = max(best, tree_rss_kib(proc.pid))
            time.sleep(0.1)
        own = int([line for line in open(f'/proc/{proc.pid}/status')
                   if line.startswith('VmRSS')][0].split()[1])
        assert best >= 120 * 1024, best          # both bytearrays counted
        assert best > own + 50 * 1024            # more than the parent alone
    finally:
        for line in open(f'/proc/{proc.pid}/task/{proc.pid}/children').read().split():
            subprocess.run(['kill', line])
        proc.kill()
        proc.wait()
    assert tree_rss_kib(proc.pid) == 0           # gone
