"""The MCAP chunk walk (formats.mcap_chunks): mcap's messages in mcap's log-time order, and
errors that name the chunk's byte offset."""
from __future__ import annotations

import numpy as np
import pytest

import formats
import formats.mcap_chunks as mc
from formats import FormatError
from formats.rosbag_log import RosMessageFactory
from stsoslam_offline.types import OdometryPose

from fmt_helpers import make_records


def shuffled_mcap(path, compression: str = 'zstd', n: int = 300, seed: int = 0):
    """Odometry with log times up to 0.8 s out of order, in small chunks whose spans overlap."""
    from mcap.writer import CompressionType, Writer
    fac = RosMessageFactory(2)
    rng = np.random.default_rng(seed)
    t = 1000.0 + 0.05 * np.arange(n)
    t_log = t + rng.uniform(0.0, 0.8, n) * (rng.random(n) < 0.3)
    with open(path, 'wb') as f:
        w = Writer(f, chunk_size=2000, compression={'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                                                    'none': CompressionType.NONE}[compression])
        w.start(profile='ros2', library='test')
        text, _ = fac.ts.generate_msgdef('nav_msgs/msg/Odometry', ros_version=2)
        sid = w.register_schema(name='nav_msgs/msg/Odometry', encoding='ros2msg', data=text.encode())
        ch = [w.register_channel(topic=tp, message_encoding='cdr', schema_id=sid) for tp in ('/odom', '/other')]
        for k in range(n):
            raw = bytes(fac.ts.serialize_cdr(fac.odometry(OdometryPose(float(t[k]), np.array([0.01 * k, 0, 0]))),
                                             'nav_msgs/msg/Odometry'))
            ns = int(t_log[k] * 1e9)
            w.add_message(ch[k % 2], log_time=ns, data=raw, publish_time=ns, sequence=k)
        w.finish()
    return path


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_same_messages_and_order_as_mcap(tmp_path, compression):
    from mcap.reader import make_reader
    p = shuffled_mcap(tmp_path / 's.mcap', compression)
    with open(p, 'rb') as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert len(summary.chunk_indexes) > 5
        spans = sorted((c.message_start_time, c.message_end_time) for c in summary.chunk_indexes)
        assert any(b[0] <= a[1] for a, b in zip(spans, spans[1:]))       # overlapping chunks
        want = [(ch.id, m.log_time, bytes(m.data)) for _s, ch, m in r.iter_messages(log_time_order=True)]
        got = [(c, t, bytes(d)) for c, t, d in mc.iter_messages(f, str(p), summary, list(summary.channels))]
        odom = [c for c, ch in summary.channels.items() if ch.topic == '/odom']
        only = [(c, t, bytes(d)) for c, t, d in mc.iter_messages(f, str(p), summary, odom)]
    assert got == want and len(got) == 300
    assert only == [x for x in want if x[0] in odom]


def _first_chunk(path):
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        return make_reader(f).get_summary().chunk_indexes[0]


def test_corrupt_chunk_names_its_offset(tmp_path):
    p = tmp_path / 'ok.mcap'
    with formats.open_writer(p) as w:
        for rec in make_records(n_scans=3):
            w.write(rec)
    ci = _first_chunk(p)
    b = bytearray(p.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length - 20
    b[mid:mid + 8] = b'\xff' * 8
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=rf'bad\.mcap: data unreadable after the first message: byte \d+: '
                                          rf'chunk at byte {ci.chunk_start_offset}: zstd data cannot be decompressed') as ei:
        with formats.open_log(bad) as r:
            list(r.records())
    assert ci.chunk_start_offset < ei.value.offset < ci.chunk_start_offset + ci.chunk_length
    with formats.open_log(bad, lenient=True) as r:
        list(r.records())
        assert r.metadata().skipped_total >= 1


def test_fast_path_equals_mcap_iterator(tmp_path, monkeypatch):
    p = tmp_path / 'a.mcap'
    recs_in = make_records(n_scans=40)
    with formats.open_writer(p) as w:
        for rec in recs_in:
            w.write(rec)
    with formats.open_log(p) as r:
        fast = list(r.records())
    monkeypatch.setattr(mc, 'usable', lambda s: False)
    with formats.open_log(p) as r:
        slow = list(r.records())
    assert len(fast) == len(slow) == len(recs_in)
    for a, b in zip(fast, slow):
        assert type(a) is type(b) and a.stamp == b.stamp and a.source == b.source
        if hasattr(a, 'ranges'):
            np.testing.assert_array_equal(a.ranges, b.ranges)
        else:
            np.testing.assert_array_equal(a.pose, b.pose)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_ros2_bag_fast_storage_path_equals_rosbags(tmp_path, monkeypatch, storage):
    """formats.rosbag2_storage (our metadata + storage reading) gives exactly what rosbags' AnyReader
    path gives, record for record."""
    import formats.rosbag_log as rl
    from formats.rosbag2_storage import NotHandled, Ros2Bag
    p = tmp_path / 'b2'
    recs_in = make_records(n_scans=40)
    with formats.open_writer(p, storage=storage) as w:
        for rec in recs_in:
            w.write(rec)
    with formats.open_log(p) as r:
        assert isinstance(r._reader, Ros2Bag)       # the fast path applies
        fast = list(r.records())
        fast_meta = r.metadata()

    def refuse(self):
        raise NotHandled('test')
    monkeypatch.setattr(Ros2Bag, 'open', refuse)
    monkeypatch.setattr(rl.RosbagReader, '_mcap_storage', lambda self, conns: None)
    with formats.open_log(p) as r:
        assert not isinstance(r._reader, Ros2Bag)
        slow = list(r.records())
        slow_meta = r.metadata()
    assert len(fast) == len(slow) == len(recs_in)
    for a, b in zip(fast, slow):
        assert type(a) is type(b) and a.stamp == b.stamp and a.source == b.source
        if hasattr(a, 'ranges'):
            np.testing.assert_array_equal(a.ranges, b.ranges)
            np.testing.assert_array_equal(a.sensor_pose, b.sensor_pose)
        else:
            np.testing.assert_array_equal(a.pose, b.pose)
    for key in ('format', 'scans', 'odometry', 'start_s', 'end_s', 'duration_s', 'topics', 'scan_topic',
                'odom_topic'):
        assert getattr(fast_meta, key) == getattr(slow_meta, key), key
    assert fast_meta.extra['message_counts'] == slow_meta.extra['message_counts']


def test_lenient_skips_a_corrupt_chunk_and_reads_the_rest(tmp_path):
    from mcap.reader import make_reader
    p = shuffled_mcap(tmp_path / 's.mcap', 'zstd', n=300)
    with open(p, 'rb') as f:
        summary = make_reader(f).get_summary()
    ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[3]
    b = bytearray(p.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    b[mid:mid + 8] = b'\xff' * 8
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(bytes(b))
    with open(bad, 'rb') as f:
        with pytest.raises(FormatError, match=rf'chunk at byte {ci.chunk_start_offset}'):
            list(mc.iter_messages(f, str(bad), summary, list(summary.channels)))
        errs = []
        got = list(mc.iter_messages(f, str(bad), summary, list(summary.channels), errs.append))
    assert len(errs) == 1 and f'chunk at byte {ci.chunk_start_offset}' in str(errs[0])
    assert 0 < len(got) < 300


# -- salvage: an MCAP without a readable summary / footer (cut off mid-recording) ----------------
def _chunked_mcap(path, n_scans: int = 60):
    with formats.open_writer(path) as w:
        w._w._Writer__chunk_size = 6000          # many small chunks (mcap's default is 1 MiB)
        for rec in make_records(n_scans=n_scans):
            w.write(rec)
    return path


@pytest.mark.parametrize('frac', [0.3, 0.6, 0.97, 0.9995])
def test_mcap_cut_off_reads_up_to_the_damage_leniently(tmp_path, frac):
    """Cut at several offsets (mid-chunk, in the summary, in the footer): strict is one error that
    suggests --lenient; lenient streams the data section (mcap's non-seeking reader) and gives the
    full file's records of every whole chunk, then one located skip for the damage."""
    from mcap.reader import make_reader
    full = _chunked_mcap(tmp_path / 'full.mcap')
    with formats.open_log(full) as r:
        want = list(r.records())
    with open(full, 'rb') as f:
        summary = make_reader(f).get_summary()
    data = full.read_bytes()
    cut_at = int(len(data) * frac)
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:cut_at])
    with pytest.raises(FormatError, match=r'cut\.mcap: the summary section is unreadable .*--lenient'):
        with formats.open_log(cut) as r:
            list(r.records())
    with formats.open_log(cut, lenient=True) as r:
        got = list(r.records())
        meta = r.metadata()
    assert any(a.startswith('damaged MCAP: ') for a in meta.anomalies)
    scan_odom = {cid for cid, ch in summary.channels.items() if ch.topic in ('/scan', '/odom')}
    whole = [ci for ci in summary.chunk_indexes if ci.chunk_start_offset + ci.chunk_length <= cut_at]
    expected = sum(n for ci in whole for cid, n in _chunk_counts(full, ci).items() if cid in scan_odom)
    assert len(got) == expected
    assert len(got) == len(want) or meta.skipped_total == 1
    if len(whole) < len(summary.chunk_indexes):
        assert meta.skipped_total == 1 and f'up to byte {cut_at} of {cut_at}' in meta.skipped[0].reason
    for a, b in zip(got, want):
        assert type(a) is type(b) and a.stamp == b.stamp and a.source.index == b.source.index


def _chunk_counts(path, ci) -> dict[int, int]:
    from formats.mcap_chunks import _chunk_messages
    with open(path, 'rb') as f:
        msgs = _chunk_messages(f, str(path), ci, {c: c for c in range(1 << 16)})
    out: dict[int, int] = {}
    for m in msgs:
        out[m[3]] = out.get(m[3], 0) + 1
    return out


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_ros2_split_bag_fast_path_merges_files_like_rosbags(tmp_path, monkeypatch, storage):
    """A bag split into two storage files (as ros2 bag record --max-bag-size makes): our storage
    reading merges them by log time exactly as rosbags does; the generic deserialiser works."""
    import yaml
    import formats.rosbag_log as rl
    from formats.rosbag2_storage import NotHandled, Ros2Bag
    recs = make_records(n_scans=30)
    half = len(recs) // 2
    a, b = tmp_path / 'a', tmp_path / 'b'
    for p, part in ((a, recs[:half]), (b, recs[half:])):
        with formats.open_writer(p, storage=storage) as w:
            for rec in part:
                w.write(rec)
    ext = '.db3' if storage == 'sqlite3' else '.mcap'
    (b / f'b{ext}').rename(a / f'a_1{ext}')
    meta_a = yaml.safe_load((a / 'metadata.yaml').read_text())
    meta_b = yaml.safe_load((b / 'metadata.yaml').read_text())
    ia, ib = meta_a['rosbag2_bagfile_information'], meta_b['rosbag2_bagfile_information']
    ia['relative_file_paths'].append(f'a_1{ext}')
    ia['message_count'] += ib['message_count']
    ia['duration']['nanoseconds'] = (ib['starting_time']['nanoseconds_since_epoch'] + ib['duration']['nanoseconds']
                                     - ia['starting_time']['nanoseconds_since_epoch'])
    counts = {t['topic_metadata']['name']: t['message_count'] for t in ib['topics_with_message_count']}
    for t in ia['topics_with_message_count']:
        t['message_count'] += counts.get(t['topic_metadata']['name'], 0)
    (a / 'metadata.yaml').write_text(yaml.safe_dump(meta_a))
    with formats.open_log(a) as r:
        assert isinstance(r._reader, Ros2Bag) and len(r._reader.files) == 2
        fast = list(r.records())
        conn = next(c for c in r._reader.connections if c.topic == '/scan')
        raw = next(item[2] for item in r._reader.messages_ids([conn]))
        msg = r._reader.deserialize(raw, conn.msgtype)         # rosbags, opened on first use
        np.testing.assert_array_equal(msg.ranges, fast[1].ranges.astype(np.float32))

    def refuse(self):
        raise NotHandled('test')
    monkeypatch.setattr(Ros2Bag, 'open', refuse)
    monkeypatch.setattr(rl.RosbagReader, '_mcap_storage', lambda self, conns: None)
    with formats.open_log(a) as r:
        slow = list(r.records())
    assert len(fast) == len(slow) == len(recs)
    for x, y in zip(fast, slow):
        assert type(x) is type(y) and x.stamp == y.stamp and x.source == y.source
