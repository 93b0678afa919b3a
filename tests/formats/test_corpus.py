"""Broken logs in every format: each gives ONE FormatError naming the file and the line (text) or
the byte offset / message index (binary); ``lenient=True`` skips what can be skipped. Property
tests: arbitrary bytes and mutated valid logs never raise anything but FormatError. Inputs are
never modified."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import formats
from formats import FormatError
from stsoslam_offline.types import OdometryPose, Scan

from fmt_helpers import make_records, sha256

GOOD_CLF = '\n'.join([
    'PARAM robot_frontlaser_offset 0.1 nohost 0',
    'ODOM 0 0 0 0 0 0 1.0 h 1.0',
    'FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 1.05 h 1.05',
    'ODOM 0.1 0 0 0 0 0 1.1 h 1.1',
]) + '\n'


def read_all(path, **kw):
    with formats.open_log(path, **kw) as r:
        recs = list(r.records())
        meta = r.metadata()
    return recs, meta


def one_error(path, match, **kw):
    before = sha256(path)
    with pytest.raises(FormatError, match=match) as ei:
        read_all(path, **kw)
    assert sha256(path) == before          # read-only
    assert os.path.basename(str(path)) in str(ei.value)
    return ei.value


# -- CARMEN -----------------------------------------------------------------------------------
@pytest.mark.parametrize('name,text,match', [
    ('empty.clf', '', r'empty\.clf:1: the file is empty'),
    ('comments.clf', '# nothing\n\n', r'comments\.clf:2: no CARMEN record found'),
    ('trunc.clf', GOOD_CLF + 'FLASER 3 1.0 2.0 3.0 0 0 0 0 0', r'trunc\.clf:5: FLASER with 3 readings needs 14 fields, got 10'),
    ('fields.clf', GOOD_CLF + 'ODOM 1 2 3 4 5 6 7 1.2 h 1.2\n', r'fields\.clf:5: ODOM needs 10 fields'),
    ('nonnum.clf', GOOD_CLF + 'ODOM 1 2 x 0 0 0 1.2 h 1.2\n', r"nonnum\.clf:5: ODOM: non-numeric field 'x'"),
    ('nan.clf', GOOD_CLF + 'FLASER 2 1.0 nan 0 0 0 0 0 0 1.2 h 1.2\n', r'nan\.clf:5: range #1 is nan'),
    ('inf.clf', GOOD_CLF + 'FLASER 2 inf 1 0 0 0 0 0 0 1.2 h 1.2\n', r'inf\.clf:5: range #0 is inf'),
    ('neg.clf', GOOD_CLF + 'FLASER 2 1 -0.5 0 0 0 0 0 0 1.2 h 1.2\n', r'neg\.clf:5: range #1 is negative'),
    ('count.clf', GOOD_CLF + 'FLASER -3 1 0 0 0 0 0 0 1.2 h 1.2\n', r'count\.clf:5: FLASER: reading count -3'),
    ('angles.clf', GOOD_CLF + 'ROBOTLASER1 0 -1.5 3.0 0.5 20 0.01 0 3 1 2 3 0 0 0 0 0 0 0 0 0 0 0 0 1.2 h 1.2\n',
     r'angles\.clf:5: ROBOTLASER1 has 3 readings but fov 3 rad at 0.5 rad steps implies 7\.0'),
    ('back.clf', GOOD_CLF.replace('1.1 h 1.1', '3.1 h 3.1') + 'ODOM 0 0 0 0 0 0 0.01 h 0.01\n', r'back\.clf:5: timestamp 0\.010000 s goes back'),
    ('nonascii.clf', GOOD_CLF + 'ODOM 0 0 0 0 0 0 1.2 h \xe9\n', r'nonascii\.clf:5: not CARMEN text'),
])
def test_carmen_corpus(tmp_path, name, text, match):
    p = tmp_path / name
    p.write_bytes(text.encode('latin-1'))
    one_error(p, match)
    if text.startswith('PARAM'):
        recs, meta = read_all(p, lenient=True)
        assert meta.skipped_total == 1 and meta.skipped[0].where.endswith(':5')
        assert sum(isinstance(r, Scan) for r in recs) == 1


def test_binary_garbage_named_clf(tmp_path):
    p = tmp_path / 'garbage.clf'
    p.write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8)))
    one_error(p, r'garbage\.clf:1: not ')


def test_truncated_gzip(tmp_path):
    import gzip
    p = tmp_path / 'cut.clf.gz'
    data = gzip.compress((GOOD_CLF * 2000).encode())
    p.write_bytes(data[: len(data) // 2])
    one_error(p, r'cut\.clf\.gz:\d+: compressed data is corrupt or truncated')


# -- bags -------------------------------------------------------------------------------------
def write(path, records=None, **opts):
    with formats.open_writer(path, **opts) as w:
        for r in (records if records is not None else make_records(n_scans=4)):
            w.write(r)
    return path


def test_empty_bag_and_mcap(tmp_path):
    (tmp_path / 'empty.bag').write_bytes(b'')
    one_error(tmp_path / 'empty.bag', r'empty\.bag: cannot open the bag')
    (tmp_path / 'empty.mcap').write_bytes(b'')
    one_error(tmp_path / 'empty.mcap', r'empty\.mcap: offset 0: not an MCAP file')


def test_bag_truncated_mid_chunk(tmp_path):
    p = write(tmp_path / 'ok.bag')
    data = p.read_bytes()
    cut = tmp_path / 'cut.bag'
    cut.write_bytes(data[: int(len(data) * 0.6)])
    one_error(cut, r'cut\.bag: cannot open the bag \(\d+ bytes; truncated or damaged\?\)')


def test_bag_without_scan_topic(tmp_path):
    p = write(tmp_path / 'noscan.bag', [r for r in make_records() if isinstance(r, OdometryPose)])
    # the writer declares /scan even without scans: drop it by writing the bag by hand
    from rosbags.rosbag1 import Writer
    from formats.rosbag_log import RosMessageFactory
    fac = RosMessageFactory(1)
    q = tmp_path / 'odomonly.bag'
    with Writer(q) as w:
        c = w.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=fac.ts)
        w.write(c, 10**9, fac.ts.serialize_ros1(fac.odometry(OdometryPose(1.0, np.zeros(3))), 'nav_msgs/msg/Odometry'))
    one_error(q, r"odomonly\.bag: no sensor_msgs/LaserScan topic; topics: '/odom' \(nav_msgs/msg/Odometry\)")
    recs, _ = read_all(p)           # the declared but empty /scan topic is fine: no scans
    assert all(isinstance(r, OdometryPose) for r in recs)


def _bad_scan_bag(tmp_path, name, **scan_kw):
    recs = make_records(n_scans=3)
    s = recs[1]
    fields = dict(stamp=s.stamp, ranges=s.ranges, angle_min=s.angle_min, angle_increment=s.angle_increment,
                  range_min=s.range_min, range_max=s.range_max)
    fields.update(scan_kw)
    recs[1] = Scan(**fields)
    return write(tmp_path / name, recs)


def test_bag_scan_with_negative_range_and_bad_angles(tmp_path):
    r = make_records(n_scans=1)[1].ranges.copy()
    r[7] = -2.0
    p = _bad_scan_bag(tmp_path, 'neg.bag', ranges=r)
    one_error(p, r"neg\.bag: topic '/scan' message #0 \(t=1000\.050 s; chunk at byte \d+, record at byte \d+ "
                 r"of its data\): LaserScan range #7 is negative")
    recs, meta = read_all(p, lenient=True)
    assert meta.skipped_total == 1 and sum(isinstance(x, Scan) for x in recs) == 2
    # scan length that disagrees with its angles: angle_max written as angle_min + inc * (n - 1)
    # so a scan of 181 beams claiming 0.5 deg steps over 180 deg... rewrite the message by hand
    from rosbags.rosbag1 import Writer
    from formats.rosbag_log import RosMessageFactory
    fac = RosMessageFactory(1)
    msg = fac.scan(make_records(n_scans=1)[1])
    msg.angle_max = msg.angle_max * 2
    q = tmp_path / 'angles.bag'
    with Writer(q) as w:
        c = w.add_connection('/scan', 'sensor_msgs/msg/LaserScan', typestore=fac.ts)
        w.write(c, 10**9, fac.ts.serialize_ros1(msg, 'sensor_msgs/msg/LaserScan'))
    one_error(q, r"angles\.bag: topic '/scan' message #0 \(t=1000\.050 s; chunk at byte \d+, record at byte \d+ "
                 r"of its data\): LaserScan has 181 ranges but")


def _record_at(path, err):
    """The raw payload of the message an error locates ('chunk at byte N, record at byte M ...' or
    'row id R ...'), read back independently of the reader."""
    import re
    import struct
    msg = str(err)
    m = re.search(r'chunk at byte (\d+), record at byte (\d+) of its (data|records)', msg)
    if m is None:
        m = re.search(r'row id (\d+) of the messages table', msg)
        assert m, msg
        import sqlite3
        (db,) = list(Path(path).glob('*.db3'))
        con = sqlite3.connect(db)
        try:
            return con.execute('SELECT data FROM messages WHERE id = ?', (int(m.group(1)),)).fetchone()[0]
        finally:
            con.close()
    cpos, off = int(m.group(1)), int(m.group(2))
    if m.group(3) == 'data':            # ROS 1 bag chunk
        from formats.rosbag1_chunks import Ros1BagFile, parse_header
        f = Ros1BagFile(path)
        f.open()
        try:
            (ci,) = [c for c in f.chunks if c.pos == cpos]
            data, _, _ = f._chunk_data(ci)
        finally:
            f.close()
        hl = struct.unpack_from('<I', data, off)[0]
        assert parse_header(data, off + 4, off + 4 + hl, str)['op'] == b'\x02'
        dl = struct.unpack_from('<I', data, off + 4 + hl)[0]
        return bytes(data[off + 8 + hl:off + 8 + hl + dl])
    from mcap.reader import make_reader
    files = [path] if Path(path).is_file() else list(Path(path).glob('*.mcap'))
    with open(files[0], 'rb') as fh:
        summary = make_reader(fh).get_summary()
        (ci,) = [c for c in summary.chunk_indexes if c.chunk_start_offset == cpos]
        fh.seek(cpos)
        raw = fh.read(ci.chunk_length)
    import zstandard
    head = struct.Struct('<BQQQQII')         # opcode, length, start, end, size, crc, compression length
    _op, _ln, _s, _e, size, _crc, clen = head.unpack_from(raw, 0)
    comp = raw[head.size:head.size + clen].decode()
    rl = struct.unpack_from('<Q', raw, head.size + clen)[0]
    body = raw[head.size + clen + 8:head.size + clen + 8 + rl]
    data = zstandard.decompress(body, size) if comp == 'zstd' else body
    op, ln = struct.unpack_from('<BQ', data, off)
    assert op == 0x05
    return bytes(data[off + 9 + 22:off + 9 + ln])


@pytest.mark.parametrize('name,wopts', [('neg.bag', {}), ('neg.mcap', {}), ('neg1.mcap', {'encoding': 'ros1'}),
                                        ('neg2', {'version': 2}), ('neg2m', {'version': 2, 'storage': 'mcap'})])
def test_bad_message_error_names_its_exact_record(tmp_path, name, wopts):
    """The error of a bad message names its per-topic index and where it sits in the container
    (chunk + record offset, or the sqlite3 row id); the located record really is that message."""
    recs = make_records(n_scans=30)
    scans = [k for k, r in enumerate(recs) if isinstance(r, Scan)]
    k = scans[17]
    r = recs[k].ranges.copy()
    r[5] = -3.0
    s = recs[k]
    recs[k] = Scan(stamp=s.stamp, ranges=r, angle_min=s.angle_min, angle_increment=s.angle_increment,
                   range_min=s.range_min, range_max=s.range_max)
    p = write(tmp_path / name, recs, **wopts)
    err = one_error(p, rf"{name}: topic '/scan' message #17 \(t=[0-9.]+ s; (chunk at byte \d+, record at byte "
                       rf"\d+ of its (data|records)|row id \d+ of the messages table)\): LaserScan range #5 is negative")
    raw = _record_at(p, err)
    from formats.rosbag_log import typestore
    ros1 = name.endswith('.bag') or name == 'neg1.mcap'
    ts = typestore(1 if ros1 else 2)
    msg = (ts.deserialize_ros1 if ros1 else ts.deserialize_cdr)(raw, 'sensor_msgs/msg/LaserScan')
    assert msg.ranges[5] == -3.0 and abs(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 - s.stamp) < 1e-6
    got, meta = read_all(p, lenient=True)
    assert meta.skipped_total == 1 and sum(isinstance(x, Scan) for x in got) == len(scans) - 1
    assert 'message #17' in meta.skipped[0].reason


def test_bag_stamps_going_backwards(tmp_path):
    """Header stamps going back 5 s while the log time moves on: an error naming the message."""
    recs = [OdometryPose(1000.0 + k, np.array([k, 0.0, 0.0])) for k in range(12)]
    p = tmp_path / 'back.mcap'
    with formats.open_writer(p) as w:
        for k, r in enumerate(recs):
            stamp = r.stamp - 5.0 if k == 6 else r.stamp
            msg = w.fac.odometry(OdometryPose(stamp, r.pose))
            ns = int(r.stamp * 1e9)
            w._w.add_message(w._chan['odom'], log_time=ns, publish_time=ns,
                             data=bytes(w.fac.ts.serialize_cdr(msg, 'nav_msgs/msg/Odometry')))
    one_error(p, r"back\.mcap: topic '/odom' message #6: timestamp .* goes back 4\.0+ s behind "
                 r".*topic '/odom' message #5 \(1005\.0+ s\)")
    recs2, meta = read_all(p, lenient=True)
    assert len(recs2) == len(recs) - 1 and meta.skipped_total == 1


def test_mcap_bad_magic_and_truncated_summary(tmp_path):
    p = write(tmp_path / 'ok.mcap')
    data = p.read_bytes()
    (tmp_path / 'magic.mcap').write_bytes(b'\x89MCAQ0\r\n' + data[8:])
    one_error(tmp_path / 'magic.mcap', r'magic\.mcap: offset 0: not an MCAP file')
    (tmp_path / 'summary.mcap').write_bytes(data[:-30])
    one_error(tmp_path / 'summary.mcap', r'summary\.mcap: ')
    (tmp_path / 'chunk.mcap').write_bytes(data[: len(data) // 2])
    one_error(tmp_path / 'chunk.mcap', r'chunk\.mcap: ')


def test_ros2_bag_with_garbage_metadata(tmp_path):
    d = write(tmp_path / 'bag2')
    (d / 'metadata.yaml').write_text('rosbag2_bagfile_information: [unclosed')
    one_error(d, r'bag2: cannot open the bag')


def test_unknown_suffix_lists_the_formats(tmp_path):
    p = tmp_path / 'x.xyz'
    p.write_text('x')
    with pytest.raises(FormatError, match=r'known formats: carmen .* rosbag .* mcap'):
        formats.open_log(p)


# -- property tests ---------------------------------------------------------------------------
SUFFIXES = ['.clf', '.bag', '.mcap']


def _only_format_errors(path, **kw):
    try:
        read_all(path, **kw)
    except FormatError:
        pass


@pytest.mark.parametrize('suffix', SUFFIXES)
def test_arbitrary_bytes_only_format_error(tmp_path_factory, suffix):
    @settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
    @given(data=st.binary(max_size=2000))
    def check(data):
        p = tmp_path_factory.mktemp('fz') / f'f{suffix}'
        p.write_bytes(data)
        _only_format_errors(p)
        _only_format_errors(p, lenient=True)
    check()


def _valid_bytes(tmp_path, suffix):
    if suffix == '.clf':
        p = tmp_path / 'v.clf'
        p.write_text(GOOD_CLF * 3)
        return p.read_bytes()
    return write(tmp_path / f'v{suffix}', make_records(n_scans=3)).read_bytes()


mutation = st.lists(st.tuples(st.sampled_from(['flip', 'cut', 'insert', 'zero']), st.floats(0, 1),
                              st.integers(0, 255)), min_size=1, max_size=4)


def _mutate(data: bytes, muts) -> bytes:
    b = bytearray(data)
    for kind, where, val in muts:
        if not b:
            break
        i = min(int(where * len(b)), len(b) - 1)
        if kind == 'flip':
            b[i] ^= val or 1
        elif kind == 'cut':
            del b[i:]
        elif kind == 'insert':
            b[i:i] = bytes([val]) * 4
        else:
            b[i:i + 8] = bytes(min(8, len(b) - i))
    return bytes(b)


@pytest.mark.parametrize('suffix', SUFFIXES)
def test_mutated_valid_logs_only_format_error(tmp_path_factory, suffix):
    base = _valid_bytes(tmp_path_factory.mktemp('base'), suffix)

    @settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
    @given(muts=mutation)
    def check(muts):
        p = tmp_path_factory.mktemp('mu') / f'm{suffix}'
        p.write_bytes(_mutate(base, muts))
        _only_format_errors(p)
        _only_format_errors(p, lenient=True)
    check()


# The campaign (``pytest -m fuzz``, recorded in benchmarks/fuzz/): 10,000 generated cases per
# format -- mutated valid logs and arbitrary bytes -- each read strict and lenient; only
# FormatError may escape. ROS 2 bags are folders: the storage file is the one fuzzed.
FUZZ_KINDS = ['.clf', '.clf.gz', '.bag', '.mcap', 'ros2-sqlite3', 'ros2-mcap']


def _fuzz_base(tmp_path, kind):
    """(valid bytes, path to write a case to, path to read) for one kind."""
    import gzip
    if kind in ('.clf', '.bag', '.mcap'):
        return _valid_bytes(tmp_path, kind), tmp_path / f'z{kind}', tmp_path / f'z{kind}'
    if kind == '.clf.gz':
        return gzip.compress((GOOD_CLF * 3).encode()), tmp_path / 'z.clf.gz', tmp_path / 'z.clf.gz'
    storage = kind.split('-')[1]
    bag = write(tmp_path / 'zb', make_records(n_scans=3), storage=storage)
    (f,) = [q for q in bag.iterdir() if q.suffix in ('.db3', '.mcap')]
    return f.read_bytes(), f, bag


def test_sqlite3_bag_with_a_non_utf8_topic_name_is_a_format_error(tmp_path):
    """Found by the full campaign (session 3): one flipped byte in the topics table made apsw raise
    UnicodeDecodeError from ``SELECT name FROM topics``; it must be the project's error."""
    base, target, read_path = _fuzz_base(tmp_path, 'ros2-sqlite3')
    target.write_bytes(_mutate(base, [('flip', 0.39470272040906307, 128)]))
    for lenient in (False, True):
        with pytest.raises(FormatError, match=r'not a readable sqlite3 bag database'):
            read_all(read_path, lenient=lenient)


def test_mcap_storage_salvage_of_a_record_length_past_the_file_is_a_format_error(tmp_path):
    """Found by the full campaign (session 4): four bytes inserted made a record length of ~2e12 in a
    file whose summary was then unreadable; the lenient linear walk (mcap_chunks.salvage_records)
    seeked past 2**63 and an OSError escaped. It must be the project's error (strict: the summary)."""
    base, target, read_path = _fuzz_base(tmp_path, 'ros2-mcap')
    target.write_bytes(_mutate(base, [('insert', 0.7069231825495551, 1)]))
    for lenient in (False, True):
        try:
            read_all(read_path, lenient=lenient)
        except FormatError:
            pass


@pytest.mark.parametrize('kind', ['.clf.gz', 'ros2-sqlite3', 'ros2-mcap'])
def test_mutated_gzip_and_ros2_only_format_error(tmp_path_factory, kind):
    """The quick subset for the kinds the two tests above do not cover."""
    base, target, read_path = _fuzz_base(tmp_path_factory.mktemp('base'), kind)
    wal = target.with_name(target.name + '-wal'), target.with_name(target.name + '-shm')

    @settings(max_examples=50, deadline=None, suppress_health_check=list(HealthCheck))
    @given(muts=mutation)
    def check(muts):
        for q in wal:
            if q.exists():
                q.unlink()
        target.write_bytes(_mutate(base, muts))
        _only_format_errors(read_path)
        _only_format_errors(read_path, lenient=True)
    check()


def _outcome(path, **kw) -> str:
    try:
        read_all(path, **kw)
    except FormatError:
        return 'FormatError'
    return 'read'


@pytest.mark.fuzz
@pytest.mark.parametrize('kind', FUZZ_KINDS)
def test_fuzz_campaign(tmp_path_factory, kind):
    """Set FUZZ_REPORT_DIR to record the campaign (cases, outcomes, CPU and wall time) as JSON."""
    import json
    import time
    base, target, read_path = _fuzz_base(tmp_path_factory.mktemp('base'), kind)
    wal = target.with_name(target.name + '-wal'), target.with_name(target.name + '-shm')
    tally: dict[str, int] = {}

    @settings(max_examples=int(os.environ.get('FUZZ_EXAMPLES', 10000)), deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(muts=mutation, raw=st.binary(max_size=3000), use_raw=st.booleans())
    def check(muts, raw, use_raw):
        for q in wal:                   # sqlite side files of an earlier case
            if q.exists():
                q.unlink()
        target.write_bytes(raw if use_raw else _mutate(base, muts))
        key = ('raw ' if use_raw else 'mutated ') + _outcome(read_path) + ' / lenient ' + \
            _outcome(read_path, lenient=True)
        tally[key] = tally.get(key, 0) + 1
    t0, c0 = time.perf_counter(), time.process_time()
    check()
    out = os.environ.get('FUZZ_REPORT_DIR')
    if out:
        rec = {'kind': kind, 'cases': sum(tally.values()), 'outcomes': dict(sorted(tally.items())),
               'wall_s': round(time.perf_counter() - t0, 1), 'cpu_s': round(time.process_time() - c0, 1),
               'max_examples': int(os.environ.get('FUZZ_EXAMPLES', 10000))}
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / f"fuzz{kind.replace('.', '_')}.json").write_text(json.dumps(rec, indent=1) + '\n')
