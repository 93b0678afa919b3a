"""CARMEN reader and writer."""
from __future__ import annotations

import gzip
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import formats
from formats import FormatError
from formats.carmen import CarmenReader, beam_geometry
from stsoslam_offline.types import OdometryPose, Scan

from fmt_helpers import make_records, split


def flaser(n, t, r=1.0, pose=(1.0, 2.0, 0.5), odom=(0.1, 0.2, 0.3), kw='FLASER'):
    ranges = ' '.join([str(r)] * n)
    return f'{kw} {n} {ranges} {pose[0]} {pose[1]} {pose[2]} {odom[0]} {odom[1]} {odom[2]} {t} host {t + 100}'


def odom(t, x=0.0, y=0.0, th=0.0):
    return f'ODOM {x} {y} {th} 0 0 0 {t} host {t + 100}'


def read(path, **kw):
    with formats.open_log(path, **kw) as r:
        recs = list(r.records())
        meta = r.metadata()
    return recs, meta


def test_flaser_fields_stamp_and_embedded_odometry(write_carmen):
    p = write_carmen(['# comment', 'PARAM robot_frontlaser_offset 0.25 nohost 0',
                      odom(10.0, 1, 2, 3), flaser(180, 10.05, 81.83), odom(10.1)])
    recs, meta = read(p)
    scans, odoms = split(recs)
    assert len(scans) == 1 and len(odoms) == 3      # 2 ODOM + the FLASER's own odometry copy
    s = scans[0]
    assert s.stamp == 10.05 and s.logger_stamp == pytest.approx(110.05)
    assert s.source.line == 4
    assert s.angle_min == pytest.approx(-math.pi / 2)
    assert s.angle_increment == pytest.approx(math.pi / 179)      # the Intel bag's convention
    assert s.angle_max == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(s.sensor_pose, [0.25, 0.0, 0.0])
    assert not s.valid.any()          # 81.83 >= 80 m: no-returns
    laser_odom = [o for o in odoms if o.stamp == 10.05]
    np.testing.assert_allclose(laser_odom[0].pose, [0.1, 0.2, 0.3])
    assert recs.index(laser_odom[0]) == recs.index(s) - 1
    assert meta.extra['ignored'] == {}


@pytest.mark.parametrize('n,inc_deg', [(181, 1.0), (361, 0.5), (360, 0.5), (180, 180 / 179)])
def test_beam_rule(n, inc_deg):
    amin, inc = beam_geometry(n)
    assert amin == pytest.approx(-math.pi / 2)
    assert math.degrees(inc) == pytest.approx(inc_deg)


def test_odometry_modes_and_rear_laser(write_carmen):
    p = write_carmen([odom(1.0), flaser(181, 1.05), flaser(181, 1.06, kw='RLASER'), odom(1.1)])
    recs, _ = read(p, odometry='odom')
    assert [type(r).__name__ for r in recs] == ['OdometryPose', 'Scan', 'OdometryPose']
    recs, _ = read(p, odometry='laser', laser='all')
    scans, odoms = split(recs)
    assert [s.frame_id for s in scans] == ['laser', 'rear_laser']
    assert scans[1].sensor_pose[2] == pytest.approx(-math.pi)     # rear laser faces backwards
    assert len(odoms) == 2


def test_robotlaser1_fov_and_sensor_pose(write_carmen):
    n = 5
    ranges = '1 2 3 4 5'
    line = (f'ROBOTLASER1 0 -0.5 1.0 0.25 20 0.01 0 {n} {ranges} 0 '
            f'1.2 2.0 0.5 1.0 2.0 0.5 0 0 0 0 0 7.5 host 8.5')
    p = write_carmen([line])
    recs, _ = read(p)
    scans, odoms = split(recs)
    s = scans[0]
    assert s.angle_min == -0.5 and s.angle_increment == 0.25 and s.range_max == 20
    np.testing.assert_allclose(s.ranges, [1, 2, 3, 4, 5])
    # laser at (1.2, 2.0) with the robot at (1, 2) heading 0.5: 0.2 m along world x
    np.testing.assert_allclose(s.sensor_pose, [0.2 * math.cos(0.5), -0.2 * math.sin(0.5), 0.0], atol=1e-12)
    np.testing.assert_allclose(odoms[0].pose, [1.0, 2.0, 0.5])


def test_gz_read_transparently(tmp_path):
    p = tmp_path / 'log.clf.gz'
    with gzip.open(p, 'wt') as f:
        f.write('\n'.join([odom(1.0), flaser(180, 1.05), odom(1.1)]) + '\n')
    recs, _ = read(p)
    assert sum(isinstance(r, Scan) for r in recs) == 1


def test_small_reordering_is_repaired_and_counted(write_carmen):
    p = write_carmen([odom(1.0), odom(1.3), odom(1.2), flaser(180, 1.25), odom(1.4)])
    recs, meta = read(p)
    stamps = [r.stamp for r in recs]
    assert stamps == sorted(stamps)
    assert meta.reordered == 3    # after 1.3 came: the 1.2 ODOM, the 1.25 scan and its odometry copy


def test_big_reversal_is_an_error_naming_the_line(write_carmen):
    p = write_carmen([odom(10.0), odom(11.0), odom(12.5), odom(2.0), odom(13.0)], name='back.clf')
    with pytest.raises(FormatError, match=r'back\.clf:4: timestamp 2\.000000 s goes back'):
        read(p)
    recs, meta = read(p, lenient=True)
    assert [r.stamp for r in recs] == [10.0, 11.0, 12.5, 13.0]
    assert meta.skipped_total == 1 and meta.skipped[0].where.endswith('back.clf:4')


@pytest.mark.parametrize('line,match', [
    (flaser(180, 1.0).rsplit(' ', 1)[0], r'bad\.clf:2: FLASER with 180 readings needs 191 fields, got 190'),
    (flaser(3, 1.0).replace(' 1.0 1.0 1.0 ', ' 1.0 x 1.0 ', 1), r"bad\.clf:2: FLASER: non-numeric field 'x'"),
    (flaser(3, 1.0, r='nan'), r'bad\.clf:2: range #0 is nan'),
    (flaser(3, 1.0, r='-1'), r'bad\.clf:2: range #0 is negative'),
    (flaser(3, 1.0, r='inf'), r'bad\.clf:2: range #0 is inf'),
    ('ODOM 1 2 3', r'bad\.clf:2: ODOM needs 10 fields'),
    ('ROBOTLASER1 0 -0.5 1.0 0.25 20 0.01 0 3 1 2 3 0 0 0 0 0 0 0 0 0 0 0 0 1.0 h 1.0',
     r'bad\.clf:2: ROBOTLASER1 has 3 readings but fov 1 rad at 0.25 rad steps implies 5\.0'),
    ('\x7fELF garbage', r"bad\.clf:2: not a CARMEN record"),
])
def test_bad_lines_give_one_error_with_the_line(write_carmen, line, match):
    p = write_carmen([odom(0.5), line, odom(2.0)], name='bad.clf')
    with pytest.raises(FormatError, match=match):
        read(p)
    recs, meta = read(p, lenient=True)
    assert meta.skipped_total == 1 and meta.skipped[0].where.endswith('bad.clf:2')
    assert [type(r) for r in recs] == [OdometryPose, OdometryPose]


def test_lenient_keeps_first_20_locations_and_total(write_carmen):
    lines = [odom(float(i)) if i % 2 else 'ODOM 1 2' for i in range(60)]
    p = write_carmen(lines)
    _, meta = read(p, lenient=True)
    assert meta.skipped_total == 30 and len(meta.skipped) == 20
    assert meta.skipped[0].where.endswith(':1') and meta.skipped[19].where.endswith(':39')


def test_writer_round_trip_robotlaser_and_flaser(tmp_path):
    recs = make_records(intensities=True, sensor_pose=(0.3, -0.1, 0.2))
    p = tmp_path / 'out.clf'
    with formats.open_writer(p, flaser=True) as w:
        for r in recs:
            w.write(r)
    kinds = [ln.split()[0] for ln in p.read_text().splitlines() if not ln.startswith('#')]
    assert kinds.count('ROBOTLASER1') == 6 and kinds.count('FLASER') == 6 and kinds.count('ODOM') == 14
    back, _ = read(p, odometry='odom')       # ROBOTLASER1 only (FLASER is the front laser too)
    scans, odoms = split(back)
    want_s, want_o = split(recs)
    # the front laser is read from both ROBOTLASER1 and FLASER lines
    assert len(scans) == 12
    rl = scans[0::2]
    for a, b in zip(rl, want_s):
        assert a.stamp == b.stamp and a.angle_min == b.angle_min
        assert a.angle_increment == pytest.approx(b.angle_increment, abs=1e-15)
        np.testing.assert_array_equal(a.ranges, b.ranges)
        np.testing.assert_array_equal(a.intensities, b.intensities)
        np.testing.assert_allclose(a.sensor_pose, b.sensor_pose, atol=1e-12)
        assert a.range_max == b.range_max
    assert len(odoms) == len(want_o)
    for a, b in zip(odoms, want_o):
        assert a.stamp == b.stamp
        np.testing.assert_array_equal(a.pose, b.pose)


def test_writer_is_atomic(tmp_path):
    p = tmp_path / 'out.clf'
    with pytest.raises(RuntimeError):
        with formats.open_writer(p) as w:
            w.write(make_records()[0])
            raise RuntimeError('boom')
    assert not p.exists() and list(tmp_path.iterdir()) == []


scan_strategy = st.builds(
    lambda n, t, amin, inc, vals, pose: Scan(
        stamp=t, ranges=np.array(vals[:n] + [1.0] * max(0, n - len(vals))), angle_min=amin,
        angle_increment=inc, range_min=0.1, range_max=50.0, sensor_pose=np.array(pose)),
    st.integers(1, 40), st.floats(0, 2e9), st.floats(-math.pi, 0), st.floats(1e-3, 0.1),
    st.lists(st.floats(0, 60, allow_nan=False), min_size=1, max_size=40),
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(scan=scan_strategy)
def test_hypothesis_round_trip(tmp_path, scan):
    p = tmp_path / 'h.clf'
    with formats.open_writer(p) as w:
        w.write(scan)
    back, _ = read(p, odometry='odom')
    (s,) = back
    assert s.stamp == scan.stamp and s.angle_min == scan.angle_min
    np.testing.assert_array_equal(s.ranges, scan.ranges)
    assert s.ranges.shape == scan.ranges.shape
    assert s.angle_increment == pytest.approx(scan.angle_increment, rel=1e-12)
    np.testing.assert_allclose(s.sensor_pose, scan.sensor_pose, atol=1e-9)


def test_unknown_option_is_an_error(write_carmen):
    p = write_carmen([odom(1.0)])
    with pytest.raises(FormatError, match='unknown CARMEN reader option'):
        formats.open_log(p, odometry_mode='x')


def test_writer_turns_ros_no_returns_into_range_max(tmp_path):
    s = Scan(stamp=5.0, ranges=np.array([1.0, np.inf, np.nan, 2.5]), angle_min=-0.3, angle_increment=0.2,
             range_min=0.1, range_max=30.0)
    p = tmp_path / 'inf.log'
    with formats.open_writer(p) as w:
        w.write(s)
    (b,), _ = read(p, odometry='odom')
    np.testing.assert_array_equal(b.ranges, [1.0, 30.0, 30.0, 2.5])
    assert b.valid.tolist() == [True, False, False, True]


@pytest.mark.parametrize('name,key', [('a.clf', 'carmen'), ('a.log', 'carmen'), ('a.log.gz', 'carmen'),
                                      ('a.txt', 'carmen'), ('a.bag', 'rosbag'), ('a.db3', 'rosbag'),
                                      ('a.mcap', 'mcap')])
def test_detect_format(name, key):
    assert formats.detect_format(name) == key


def test_detect_format_folder(tmp_path):
    (tmp_path / 'bag2').mkdir()
    with pytest.raises(FormatError, match='without metadata.yaml'):
        formats.detect_format(tmp_path / 'bag2')
    (tmp_path / 'bag2' / 'metadata.yaml').write_text('x')
    assert formats.detect_format(tmp_path / 'bag2') == 'rosbag'


def _flaser_log(n_lines: int = 20, beams: int = 5) -> list[str]:
    out = []
    for k in range(n_lines):
        t = 100.0 + 0.1 * k
        ranges = ' '.join(f'{1.0 + 0.01 * (k + b):.3f}' for b in range(beams))
        out.append(f'FLASER {beams} {ranges} {0.1 * k} 0 0 {0.1 * k} 0 0.01 {t:.3f} host {t + 0.001:.3f}')
    return out


def test_flaser_block_parse_equals_line_parse_and_keeps_line_errors(tmp_path):
    """FLASER lines parsed a block at a time (one np.loadtxt) give exactly the records of the
    per-line parse (a log whose lines are all irregularly spaced takes that path); a bad line in
    the block is still one error naming its line, and lenient reading skips only that line."""
    lines = _flaser_log()
    good = tmp_path / 'good.clf'
    good.write_text('\n'.join(lines) + '\n')
    odd = tmp_path / 'odd.clf'          # double spaces and tabs: never block-parsed
    odd.write_text('\n'.join(l.replace(' ', '  ', 1).replace(' host', '\thost') for l in lines) + '\n')
    assert len(CarmenReader._flaser_block(lines)) == 20            # the block path applies...
    assert CarmenReader._flaser_block(odd.read_text().splitlines()) == {}     # ...and not here
    (a, _), (b, _) = read(good), read(odd)
    assert len(a) == len(b) == 40
    for x, y in zip(a, b):
        assert type(x) is type(y) and x.stamp == y.stamp and x.logger_stamp == y.logger_stamp
        np.testing.assert_array_equal(x.ranges if isinstance(x, Scan) else x.pose,
                                      y.ranges if isinstance(y, Scan) else y.pose)
    for k, bad_line, match in [
            (11, lines[11].replace('1.120', '1.1x0'), r"bad\.clf:12: FLASER: non-numeric field '1\.1x0'"),
            (6, lines[6].replace('FLASER 5 1.060', 'FLASER 6 1.060', 1), r'bad\.clf:7: FLASER with 6 readings needs 17'),
            (3, lines[3].replace('1.040', '-1.040', 1), r'bad\.clf:4: range #1 is negative')]:
        bad = tmp_path / 'bad.clf'
        bad.write_text('\n'.join(lines[:k] + [bad_line] + lines[k + 1:]) + '\n')
        with pytest.raises(FormatError, match=match):
            read(bad)
        with formats.open_log(bad, lenient=True) as r:
            recs = list(r.records())
            meta = r.metadata()
        assert meta.skipped_total == 1 and meta.skipped[0].where.endswith(f'bad.clf:{k + 1}')
        assert sum(isinstance(x, Scan) for x in recs) == 19
