"""The streaming ROS 1 bag container (formats.rosbag1_chunks): same messages in the same order as
rosbags, bounded memory, exact byte offsets in errors."""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

import formats
from formats import FormatError
from formats.rosbag1_chunks import MAGIC, Ros1BagFile, parse_header
from formats.rosbag_log import RosMessageFactory
from stsoslam_offline.types import OdometryPose

from fmt_helpers import make_records


def rosbags_messages(path: Path, topics=None):
    from rosbags.highlevel import AnyReader
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if topics is None or c.topic in topics]
        return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages(connections=conns)]


def our_messages(path: Path, topics=None):
    f = Ros1BagFile(path)
    f.open()
    try:
        conns = [c for c in f.connections if topics is None or c.topic in topics]
        return [(c.topic, t, bytes(raw)) for c, t, raw in f.messages(conns)]
    finally:
        f.close()


def shuffled_bag(path: Path, compression: str | None, n: int = 400, threshold: int = 4000, seed: int = 0):
    """Odometry messages written with log times out of order (up to 0.8 s late) in small chunks,
    so chunk time spans overlap: the case where the order is decided across chunks."""
    from rosbags.rosbag1 import Writer
    fac = RosMessageFactory(1)
    rng = np.random.default_rng(seed)
    t = 1000.0 + 0.05 * np.arange(n)
    t_log = t + rng.uniform(0.0, 0.8, n) * (rng.random(n) < 0.3)
    w = Writer(path)
    if compression:
        w.set_compression(Writer.CompressionFormat[compression.upper()])
    w.chunk_threshold = threshold
    with w:
        c = w.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=fac.ts)
        c2 = w.add_connection('/other', 'nav_msgs/msg/Odometry', typestore=fac.ts)
        for k in range(n):
            msg = fac.odometry(OdometryPose(float(t[k]), np.array([0.01 * k, 0.0, 0.0])))
            raw = fac.ts.serialize_ros1(msg, 'nav_msgs/msg/Odometry')
            w.write(c if k % 3 else c2, int(t_log[k] * 1e9), raw)
    return path


@pytest.mark.parametrize('compression', [None, 'bz2', 'lz4'])
def test_same_messages_same_order_as_rosbags(tmp_path, compression):
    p = shuffled_bag(tmp_path / 'sh.bag', compression)
    f = Ros1BagFile(p)
    f.open()
    assert len(f.chunks) > 5                     # several chunks with overlapping time spans
    spans = sorted((c.start_time, c.end_time) for c in f.chunks)
    assert any(b[0] <= a[1] for a, b in zip(spans, spans[1:]))
    f.close()
    want = rosbags_messages(p)
    got = our_messages(p)
    assert got == want and len(got) == 400
    assert our_messages(p, {'/odom'}) == rosbags_messages(p, {'/odom'})
    times = [t for _, t, _ in got]
    assert times == sorted(times)


def test_truncated_bag_names_the_index_offset(tmp_path):
    p = tmp_path / 'ok.bag'
    with formats.open_writer(p) as w:
        for rec in make_records():
            w.write(rec)
    data = p.read_bytes()
    hl = struct.unpack_from('<I', data, len(MAGIC))[0]
    head = parse_header(data, len(MAGIC) + 4, len(MAGIC) + 4 + hl, str)
    index_pos = struct.unpack('<Q', head['index_pos'])[0]
    cut = tmp_path / 'cut.bag'
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(FormatError, match=r'cut\.bag: cannot open the bag \(\d+ bytes; truncated or damaged\?\): '
                                          r'byte (\d+): the bag index should start at byte \1') as ei:
        with formats.open_log(cut):
            pass
    assert ei.value.offset == index_pos > len(data) * 0.6


def _chunk_data_span(path: Path) -> tuple[int, int, int]:
    """(chunk record offset, its data offset, data length) of the first chunk."""
    f = Ros1BagFile(path)
    f.open()
    try:
        ci = f.chunks[0]
        _fields, dpos, dl = f._record(ci.pos, 'chunk')
        return ci.pos, dpos, dl
    finally:
        f.close()


def test_corrupt_bz2_chunk_names_chunk_and_offset(tmp_path):
    p = tmp_path / 'z.bag'
    with formats.open_writer(p, compression='bz2') as w:
        for rec in make_records():
            w.write(rec)
    cpos, dpos, dl = _chunk_data_span(p)
    b = bytearray(p.read_bytes())
    b[dpos + dl // 2] ^= 0xFF
    bad = tmp_path / 'zbad.bag'
    bad.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=rf'zbad\.bag: bag data unreadable after the first message: byte {dpos}: '
                                          rf'chunk at byte {cpos}: bz2 data cannot be decompressed') as ei:
        with formats.open_log(bad) as r:
            list(r.records())
    assert ei.value.offset == dpos
    with formats.open_log(bad, lenient=True) as r:      # lenient: the unreadable rest ends the log
        list(r.records())
        meta = r.metadata()
    # the chunk holds /tf_static too: its pass and the scan/odometry pass each meet it once
    assert meta.skipped_total == 2 and all(f'chunk at byte {cpos}' in s.reason for s in meta.skipped)


def test_corrupt_record_in_uncompressed_chunk_names_its_byte(tmp_path):
    p = tmp_path / 'u.bag'
    with formats.open_writer(p) as w:
        for rec in make_records():
            w.write(rec)
    cpos, dpos, dl = _chunk_data_span(p)
    data = p.read_bytes()
    # walk the chunk's records to the third one and give it an impossible header length
    q = 0
    for _ in range(2):
        hl = struct.unpack_from('<I', data, dpos + q)[0]
        q += 4 + hl
        q += 4 + struct.unpack_from('<I', data, dpos + q)[0]
    b = bytearray(data)
    struct.pack_into('<I', b, dpos + q, 10**8)
    bad = tmp_path / 'ubad.bag'
    bad.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=rf'ubad\.bag: .*chunk at byte {cpos}, byte {q} of its data: record '
                                          r'header of 100000000 bytes runs past the chunk'):
        with formats.open_log(bad) as r:
            list(r.records())


def test_not_a_bag_and_empty(tmp_path):
    e = tmp_path / 'empty.bag'
    e.write_bytes(b'')
    with pytest.raises(FormatError, match=r'empty\.bag: cannot open the bag'):
        formats.open_log(e).__enter__()
    g = tmp_path / 'g.bag'
    g.write_bytes(MAGIC + b'\xff' * 40)
    with pytest.raises(FormatError, match=r'g\.bag: cannot open the bag .*byte 13: bag header: header length'):
        formats.open_log(g).__enter__()


def test_lenient_skips_a_corrupt_chunk_and_reads_the_rest(tmp_path):
    """A damaged chunk in the middle of a bz2 bag: strict names it, lenient skips only it."""
    from rosbags.rosbag1 import Writer
    fac = RosMessageFactory(1)
    p = tmp_path / 'many.bag'
    w = Writer(p)
    w.set_compression(Writer.CompressionFormat.BZ2)
    w.chunk_threshold = 3000
    recs = make_records(n_scans=30)
    with w:
        cs = w.add_connection('/scan', 'sensor_msgs/msg/LaserScan', typestore=fac.ts)
        co = w.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=fac.ts)
        for r in recs:
            if isinstance(r, OdometryPose):
                w.write(co, int(r.stamp * 1e9), fac.ts.serialize_ros1(fac.odometry(r), 'nav_msgs/msg/Odometry'))
            else:
                w.write(cs, int(r.stamp * 1e9), fac.ts.serialize_ros1(fac.scan(r), 'sensor_msgs/msg/LaserScan'))
    f = Ros1BagFile(p)
    f.open()
    assert len(f.chunks) >= 4
    ci = f.chunks[2]
    lost = sum(ci.counts.values())
    _fields, dpos, dl = f._record(ci.pos, 'chunk')
    f.close()
    b = bytearray(p.read_bytes())
    b[dpos + dl // 2:dpos + dl // 2 + 4] = b'\x00\xff\x00\xff'
    bad = tmp_path / 'bad.bag'
    bad.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=rf'bad\.bag: bag data unreadable after .*chunk at byte {ci.pos}: bz2'):
        with formats.open_log(bad) as r:
            list(r.records())
    with formats.open_log(bad, lenient=True) as r:
        got = list(r.records())
        meta = r.metadata()
    assert len(got) == len(recs) - lost and lost > 0
    assert meta.skipped_total == 1 and f'chunk at byte {ci.pos}' in meta.skipped[0].reason


def test_memory_does_not_grow_with_the_bag(tmp_path):
    """Opening holds the connections and one entry per chunk, iterating one chunk at a time: the
    Python heap peak of a bag 10x longer stays about the same (rosbags' reader keeps one index
    tuple per message)."""
    import tracemalloc
    from rosbags.rosbag1 import Writer
    fac = RosMessageFactory(1)

    def make(n, name):
        p = tmp_path / name
        w = Writer(p)
        w.chunk_threshold = 64 * 1024
        with w:
            c = w.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=fac.ts)
            raw = fac.ts.serialize_ros1(fac.odometry(OdometryPose(1.0, np.zeros(3))), 'nav_msgs/msg/Odometry')
            for k in range(n):
                w.write(c, 10**9 + k * 10**7, raw)
        return p

    def peaks(p):
        tracemalloc.start()
        f = Ros1BagFile(p)
        f.open()
        open_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        n = sum(1 for _ in f.messages_ids())
        iter_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        f.close()
        return n, open_peak, iter_peak

    n1, o1, i1 = peaks(make(1000, 'a.bag'))
    n10, o10, i10 = peaks(make(10000, 'b.bag'))
    assert (n1, n10) == (1000, 10000)
    assert o10 < o1 + 100_000      # chunk infos only: 15 vs 59 kB measured (rosbags: 0.17 vs 1.6 MB)
    assert i10 < 1.5 * i1 + 50_000             # one decompressed chunk and its messages at a time


# -- salvage: bags without a usable index (cut off mid-recording) --------------------------------
def _chunked_bag(path: Path, compression: str | None = None, n_scans: int = 60) -> Path:
    """A bag of our writer's layout in many small chunks (rosbags' 1 MiB threshold lowered)."""
    with formats.open_writer(path, compression=compression) as w:
        w._w.chunk_threshold = 6000
        for rec in make_records(n_scans=n_scans):
            w.write(rec)
    return path


def _read(path: Path, **kw):
    with formats.open_log(path, **kw) as r:
        recs = list(r.records())
        return recs, r.metadata()


def _same_records(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert type(x) is type(y) and x.stamp == y.stamp
        assert (x.source.topic, x.source.index) == (y.source.topic, y.source.index)
        np.testing.assert_array_equal(x.ranges if hasattr(x, 'ranges') else x.pose,
                                      y.ranges if hasattr(y, 'ranges') else y.pose)


def _chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(chunk record position, end of its data) of every chunk of an intact bag."""
    f = Ros1BagFile(path)
    f.open()
    try:
        out = []
        for ci in f.chunks:
            _fields, dpos, dl = f._record(ci.pos, 'chunk')
            out.append((ci.pos, dpos + dl))
        return out
    finally:
        f.close()


@pytest.mark.parametrize('compression', [None, 'bz2'])
@pytest.mark.parametrize('frac', [0.2, 0.5, 0.83, 0.999])
def test_bag_cut_off_reads_up_to_the_damage_leniently(tmp_path, compression, frac):
    """A bag cut at several offsets (mid-chunk, or inside the index at the end): strict reading is
    one error naming the offset and suggesting --lenient; lenient reading rebuilds the index from
    the whole chunks (rosbag reindex) and gives exactly the full bag's records up to the damage."""
    full = _chunked_bag(tmp_path / 'full.bag', compression)
    want, _ = _read(full)
    ends = _chunk_ends(full)
    assert len(ends) >= 6
    data = full.read_bytes()
    cut_at = int(len(data) * frac)
    cut = tmp_path / 'cut.bag'
    cut.write_bytes(data[:cut_at])
    with pytest.raises(FormatError, match=r'cut\.bag: cannot open the bag .*byte \d+: .*--lenient') as ei:
        _read(cut)
    assert ei.value.offset is not None
    got, meta = _read(cut, lenient=True)
    whole = [pos for pos, end in ends if end <= cut_at]
    assert meta.skipped_total == 1
    reason = meta.skipped[0].reason
    assert f'rebuilt by a linear scan of the chunks, as rosbag reindex would: {len(whole)} chunks' in reason
    assert any(a.startswith('damaged bag: ') for a in meta.anomalies)
    if len(whole) < len(ends):      # cut before the last chunk: the damage is located after the whole ones
        import re
        at = int(re.search(r'from the record at byte (\d+)', reason).group(1))
        last_end = ends[len(whole) - 1][1] if whole else 0
        assert last_end <= at <= ends[len(whole)][0] and at < cut_at
        assert len(got) < len(want)
    # exactly the records of the whole chunks: a prefix of the full read, in the same order
    # (the last records before the cut may still be waiting for the reorder window there)
    _same_records(got, want[:len(got)])
    expected = _count_in_chunks(full, whole)
    assert len(got) == expected


def _count_in_chunks(path: Path, chunk_positions: list[int]) -> int:
    """Scan + odometry records held by the given chunks of an intact bag."""
    f = Ros1BagFile(path)
    f.open()
    try:
        ids = {c.id for c in f.connections if c.topic in ('/scan', '/odom')}
        return sum(n for ci in f.chunks if ci.pos in chunk_positions for cid, n in ci.counts.items() if cid in ids)
    finally:
        f.close()


def test_unindexed_bag_is_read_whole_leniently(tmp_path):
    """A recording that lost power: the bag header still says index_pos = 0 and there is no index
    section. Lenient reading gives every record; strict names the problem and suggests --lenient."""
    full = _chunked_bag(tmp_path / 'full.bag', 'bz2')
    want, full_meta = _read(full)
    data = bytearray(full.read_bytes())
    k = data.index(b'index_pos=') + len(b'index_pos=')
    index_pos = struct.unpack_from('<Q', data, k)[0]
    data[k:k + 8] = bytes(8)
    raw = tmp_path / 'raw.bag'
    raw.write_bytes(bytes(data[:index_pos]))
    with pytest.raises(FormatError, match=r'raw\.bag: cannot open the bag .*byte \d+: the bag is not indexed .*--lenient'):
        _read(raw)
    got, meta = _read(raw, lenient=True)
    _same_records(got, want)
    assert meta.scans == full_meta.scans and meta.odometry == full_meta.odometry
    assert meta.skipped_total == 1 and 'the rest of the file' not in meta.skipped[0].reason
    # the recovered sensor pose (from /tf_static inside the chunks) is the same
    np.testing.assert_array_equal(got[1].sensor_pose, want[1].sensor_pose)


@pytest.mark.parametrize('compression', ['bz2', 'lz4'])
def test_prefetched_chunks_read_as_without_and_corrupt_ones_fail_alike(tmp_path, compression, monkeypatch):
    """rosbag1_chunks.PREFETCH (the next chunk decompressed in a thread): the same messages in
    the same order, the same error for a corrupt chunk in the middle (strict and lenient), and
    no thread left once the bag is read."""
    import threading

    import formats.rosbag1_chunks as rc
    monkeypatch.setattr(rc, '_two_cpus', lambda: True)
    p = shuffled_bag(tmp_path / 'sh.bag', compression)
    threads_before = threading.active_count()
    out = {}
    for on in (False, True):
        monkeypatch.setattr(rc, 'PREFETCH', on)
        out[on] = our_messages(p)
    assert out[True] == out[False] == rosbags_messages(p)
    assert threading.active_count() == threads_before
    # corrupt the compressed data of a middle chunk
    f = Ros1BagFile(p)
    f.open()
    ci = sorted(f.chunks, key=lambda c: (c.start_time, c.pos))[len(f.chunks) // 2]
    _fields, dpos, dl = f._record(ci.pos, 'chunk')
    f.close()
    b = bytearray(p.read_bytes())
    for q in range(dpos + 4, dpos + dl - 4):
        b[q] ^= 0x5A
    bad = tmp_path / 'bad.bag'
    bad.write_bytes(bytes(b))
    errs, lenient = {}, {}
    for on in (False, True):
        monkeypatch.setattr(rc, 'PREFETCH', on)
        with pytest.raises(FormatError) as ei:
            our_messages(bad)
        errs[on] = (str(ei.value), ei.value.offset)
        g = Ros1BagFile(bad)
        g.open()
        seen: list = []
        try:
            lenient[on] = [t for _, t, _ in g.messages_ids(on_error=seen.append)]
        finally:
            g.close()
        assert len(seen) == 1
    assert errs[True] == errs[False] and f'chunk at byte {ci.pos}' in errs[True][0]
    assert lenient[True] == lenient[False] and 0 < len(lenient[True]) < 400
