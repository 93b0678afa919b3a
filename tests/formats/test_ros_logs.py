"""ROS 1 / ROS 2 bags and MCAP: writers, readers, topic choice, TF, fast decoders."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import formats
from formats import FormatError
from formats import ros_messages as rm
from stsoslam_offline.types import OdometryPose, Scan

from fmt_helpers import make_records, sha256, split

TARGETS = [  # (file name, writer options, reader key)
    ('log.bag', {}, 'rosbag'),
    ('log2', {}, 'rosbag'),                        # ROS 2 bag folder, sqlite3
    ('log2m', {'storage': 'mcap'}, 'rosbag'),      # ROS 2 bag folder, mcap storage
    ('log.mcap', {}, 'mcap'),                      # MCAP, ROS 2 CDR
    ('log1.mcap', {'encoding': 'ros1'}, 'mcap'),   # MCAP, ROS 1 encoding
]


def write(path, records, **opts):
    with formats.open_writer(path, **opts) as w:
        for r in records:
            w.write(r)
    return w.counts


def read(path, **kw):
    with formats.open_log(path, **kw) as r:
        recs = list(r.records())
        meta = r.metadata()
    return recs, meta


@pytest.mark.parametrize('name,wopts,key', TARGETS)
def test_round_trip_every_field(tmp_path, name, wopts, key):
    recs = make_records(intensities=True, sensor_pose=(0.3, -0.1, 0.25))
    counts = write(tmp_path / name, recs, **wopts)
    assert counts == {'scans': 6, 'odometry': 14}
    assert formats.detect_format(tmp_path / name) == key
    back, meta = read(tmp_path / name)
    assert meta.scan_topic == '/scan' and meta.odom_topic == '/odom'
    assert meta.scans == 6 and meta.odometry == 14
    want_s, want_o = split(recs)
    got_s, got_o = split(back)
    assert len(got_s) == 6 and len(got_o) == 14
    for a, b in zip(got_s, want_s):
        assert a.stamp == pytest.approx(b.stamp, abs=1e-6)      # ROS time is integer ns
        np.testing.assert_array_equal(a.ranges, b.ranges.astype(np.float32))   # float32 on the wire
        np.testing.assert_array_equal(a.intensities, b.intensities.astype(np.float32))
        assert a.angle_min == np.float32(b.angle_min)
        assert a.angle_increment == np.float32(b.angle_increment)
        assert a.range_min == np.float32(b.range_min) and a.range_max == np.float32(b.range_max)
        np.testing.assert_allclose(a.sensor_pose, b.sensor_pose, atol=1e-12)   # from /tf_static
        assert a.frame_id == 'laser'
        assert a.source.topic == '/scan'
    for a, b in zip(got_o, want_o):
        assert a.stamp == pytest.approx(b.stamp, abs=1e-6)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
    assert meta.anomalies == []


@pytest.mark.parametrize('name,wopts,key', TARGETS[:1] + TARGETS[3:4])
def test_hypothesis_scans_round_trip(tmp_path_factory, name, wopts, key):
    @settings(max_examples=15, deadline=None)
    @given(n=st.integers(1, 50), t=st.floats(0, 2**31 - 2), amin=st.floats(-3.1, 0), inc=st.floats(1e-3, 0.1),
           seed=st.integers(0, 2**31), nan=st.booleans())
    def check(n, t, amin, inc, seed, nan):
        d = tmp_path_factory.mktemp('h')
        r = np.random.default_rng(seed).uniform(0, 60, n)
        if nan:
            r[0] = np.inf                       # REP 117 no-return
        s = Scan(stamp=t, ranges=r, angle_min=amin, angle_increment=inc, range_min=0.0, range_max=50.0)
        write(d / name, [s], **wopts)
        (b,), _ = read(d / name)
        np.testing.assert_array_equal(b.ranges, r.astype(np.float32))
        assert b.stamp == pytest.approx(t, abs=1e-6)
        assert b.angle_min == np.float32(amin)
    check()


def test_topic_choice_errors_list_the_candidates(tmp_path):
    recs = make_records(n_scans=2)
    p = tmp_path / 'two.bag'
    with formats.open_writer(p) as w:
        for r in recs:
            w.write(r)
    with pytest.raises(FormatError, match=r"no topic '/scann'; LaserScan topics: '/scan'"):
        formats.open_log(p, scan_topic='/scann').__enter__()
    with pytest.raises(FormatError, match=r"no topic '/odm'; Odometry topics: '/odom'"):
        formats.open_log(p, odom_topic='/odm').__enter__()


def test_ambiguous_scan_topics(tmp_path):
    from rosbags.rosbag1 import Writer
    from formats.rosbag_log import RosMessageFactory
    fac = RosMessageFactory(1)
    s = make_records(n_scans=1)[1]
    p = tmp_path / 'amb.bag'
    with Writer(p) as w:
        for topic in ('/scan', '/base_scan'):
            c = w.add_connection(topic, 'sensor_msgs/msg/LaserScan', typestore=fac.ts)
            w.write(c, 1, fac.ts.serialize_ros1(fac.scan(s), 'sensor_msgs/msg/LaserScan'))
    with pytest.raises(FormatError, match=r"2 LaserScan topics, choose one with scan_topic: '/base_scan', '/scan'"):
        formats.open_log(p).__enter__()
    recs, meta = read(p, scan_topic='/base_scan')
    assert len(recs) == 1 and meta.scan_topic == '/base_scan'
    assert 'no odometry' in ' '.join(formats.describe(p, scan_topic='/scan').anomalies)


def test_tf_odometry_fallback_and_missing_tf(tmp_path):
    """No Odometry topic: odom -> base_link on /tf is the odometry; no /tf_static: identity + anomaly."""
    from rosbags.rosbag2 import Writer
    from formats.rosbag_log import RosMessageFactory
    fac = RosMessageFactory(2)
    ts = fac.ts
    p = tmp_path / 'tfbag'
    recs = make_records(n_scans=3)
    with Writer(p, version=9) as w:
        cs = w.add_connection('/scan', 'sensor_msgs/msg/LaserScan', typestore=ts)
        ct = w.add_connection('/tf', 'tf2_msgs/msg/TFMessage', typestore=ts)
        for r in recs:
            ns = int(round(r.stamp * 1e9))
            if isinstance(r, Scan):
                w.write(cs, ns, ts.serialize_cdr(fac.scan(r), 'sensor_msgs/msg/LaserScan'))
            else:
                msg = fac.static_tf(r.stamp, {'base_link': r.pose})
                msg.transforms[0].header.frame_id = 'odom'
                w.write(ct, ns, ts.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage'))
    back, meta = read(p)
    scans, odoms = split(back)
    want_s, want_o = split(recs)
    assert len(scans) == 3 and len(odoms) == len(want_o)
    np.testing.assert_allclose([o.pose for o in odoms], [o.pose for o in want_o], atol=1e-12)
    assert meta.extra['odometry_source'] == 'tf'
    assert any('missing TF' in a for a in meta.anomalies)
    assert all(np.array_equal(s.sensor_pose, np.zeros(3)) for s in scans)


def test_static_tf_chain_is_composed():
    from formats.ros_convert import RosConverter
    from formats.common import SkipLog
    conv = RosConverter('x', SkipLog(False))
    conv.add_static([rm.PoseFields(0.0, 'base_link', 'mount', 1.0, 0.0, math.pi / 2),
                     rm.PoseFields(0.0, 'mount', 'laser', 0.5, 0.0, 0.1)])
    np.testing.assert_allclose(conv.sensor_pose('laser'), [1.0, 0.5, math.pi / 2 + 0.1])
    assert not conv.missing_tf


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 40), m=st.sampled_from([0, 1]), frame=st.text(max_size=12), sec=st.integers(0, 2**31 - 2),
       nsec=st.integers(0, 999_999_999), child=st.text(max_size=9))
def test_fast_decoders_agree_with_rosbags(n, m, frame, sec, nsec, child):
    from formats.rosbag_log import typestore
    rng = np.random.default_rng(n)
    for store, ver in ((1, 'ros1'), (2, 'cdr')):
        ts = typestore(store)
        T = ts.types
        hdr = (T['std_msgs/msg/Header'](seq=3, stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec),
                                        frame_id=frame) if ver == 'ros1' else
               T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec), frame_id=frame))
        ranges = rng.uniform(0, 10, n).astype(np.float32)
        msg = T['sensor_msgs/msg/LaserScan'](header=hdr, angle_min=-1.0, angle_max=1.0, angle_increment=0.1,
                                             time_increment=0.0, scan_time=0.0, range_min=0.1, range_max=9.0,
                                             ranges=ranges, intensities=ranges[:n * m])
        ser = ts.serialize_ros1 if ver == 'ros1' else ts.serialize_cdr
        deser = ts.deserialize_ros1 if ver == 'ros1' else ts.deserialize_cdr
        raw = ser(msg, 'sensor_msgs/msg/LaserScan')
        fast = rm.FAST[(ver, 'scan')](raw)
        slow = rm.laserscan_from_object(deser(raw, 'sensor_msgs/msg/LaserScan'))
        assert fast.stamp == slow.stamp and fast.frame_id == slow.frame_id
        assert fast[2:7] == pytest.approx(slow[2:7])
        np.testing.assert_array_equal(fast.ranges, slow.ranges)
        np.testing.assert_array_equal(fast.intensities, slow.intensities)
        from formats.rosbag_log import RosMessageFactory
        fac = RosMessageFactory(1 if ver == 'ros1' else 2, base_frame=child or 'b')
        o = fac.odometry(OdometryPose(sec + nsec * 1e-9, np.array([1.5, -2.0, 0.7])))
        raw = ser(o, 'nav_msgs/msg/Odometry')
        f1 = rm.FAST[(ver, 'odom')](raw)
        f2 = rm.odometry_from_object(deser(raw, 'nav_msgs/msg/Odometry'))
        assert (f1.stamp, f1.x, f1.y) == (f2.stamp, f2.x, f2.y) and f1.yaw == pytest.approx(f2.yaw)
        assert str(f1.child_frame_id) == f2.child_frame_id
        tf = fac.static_tf(1.0, {frame or 'l': np.array([0.1, 0.2, 0.3]), 'x': np.array([1.0, 2.0, -0.3])})
        raw = ser(tf, 'tf2_msgs/msg/TFMessage')
        assert rm.FAST[(ver, 'tf')](raw) == rm.tf_from_object(deser(raw, 'tf2_msgs/msg/TFMessage'))


def test_generic_fallback_on_big_endian_cdr():
    """Big-endian CDR is not on the fast path; the generic deserialiser handles it."""
    decode = rm.make_decoder('scan', 'cdr', lambda buf: 'generic called')
    with pytest.raises(AttributeError):        # proves the generic path ran (its result is a str)
        decode(b'\x00\x00\x00\x00' + b'\x00' * 40)


def test_inputs_are_not_modified(tmp_path):
    for name, wopts, _ in TARGETS:
        write(tmp_path / name, make_records(n_scans=2), **wopts)
        before = sha256(tmp_path / name)
        formats.describe(tmp_path / name)
        assert sha256(tmp_path / name) == before


def test_convert_any_to_any(tmp_path):
    src = tmp_path / 'a.clf'
    write(src, make_records(n_scans=3))
    chain = ['b.bag', 'c.mcap', 'd', 'e.log']
    prev = src
    for name in chain:
        c = formats.convert(prev, tmp_path / name, odometry='odom') if prev.suffix == '.clf' or prev.suffix == '.log' \
            else formats.convert(prev, tmp_path / name)
        assert c['scans'] == 3 and c['odometry'] == 8
        prev = tmp_path / name
    a, _ = read(src, odometry='odom')
    e, _ = read(tmp_path / 'e.log', odometry='odom')
    sa, oa = split(a)
    se, oe = split(e)
    for x, y in zip(sa, se):
        np.testing.assert_array_equal(x.ranges.astype(np.float32), y.ranges)
        assert x.stamp == pytest.approx(y.stamp, abs=1e-6)
    np.testing.assert_allclose([o.pose for o in oa], [o.pose for o in oe], atol=1e-12)
