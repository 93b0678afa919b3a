"""Salvage of ROS 2 bags cut off mid-recording (``formats.rosbag2_storage``, lenient reading):
a ``.db3`` truncated at several offsets or with a damaged page, a bag folder without (or with an
incomplete) ``metadata.yaml``, an mcap-storage file without its summary / footer. Strict reading
gives one FormatError naming the file and suggesting --lenient; lenient reading gives the records
before the damage -- exactly the leading records of the intact bag -- and says what was salvaged."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import formats
from formats import FormatError
from stsoslam_offline.types import Scan

from fmt_helpers import make_records, sha256


def _bag(tmp_path_factory, storage: str) -> Path:
    bag = tmp_path_factory.mktemp(f'good_{storage}') / 'bag'
    with formats.open_writer(bag, storage=storage) as w:
        for r in make_records(n_scans=60):
            w.write(r)
    return bag


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    return {s: _bag(tmp_path_factory, s) for s in ('sqlite3', 'mcap')}


def _storage_file(bag: Path) -> Path:
    (f,) = [q for q in bag.iterdir() if q.suffix in ('.db3', '.mcap')]
    return f


def _read(path, **kw):
    with formats.open_log(path, **kw) as r:
        recs = list(r.records())
        meta = r.metadata()
    return recs, meta


def _key(r):
    return r.source.topic, r.source.index


def _same(a, b) -> bool:
    if type(a) is not type(b) or a.stamp != b.stamp or _key(a) != _key(b):
        return False
    if isinstance(a, Scan):
        return np.array_equal(a.ranges, b.ranges) and a.angle_min == b.angle_min
    return np.array_equal(a.pose, b.pose)


def _copy_cut(bag: Path, dst: Path, frac: float) -> Path:
    shutil.copytree(bag, dst)
    f = _storage_file(dst)
    data = f.read_bytes()
    f.write_bytes(data[:int(len(data) * frac)])
    return dst


def _is_prefix(part, full) -> int:
    """The salvaged records are the leading records of the intact bag (same stamps, topics, message
    indices, values; the bags are written in stamp order); returns how many."""
    assert all(_same(a, b) for a, b in zip(part, full[:len(part)]))
    return len(part)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
@pytest.mark.parametrize('frac', [0.3, 0.6, 0.9])
def test_storage_cut_off_strict_names_file_lenient_reads_up_to_the_damage(bags, tmp_path, storage, frac):
    full, _m = _read(bags[storage])
    cut = _copy_cut(bags[storage], tmp_path / 'cut', frac)
    before = sha256(cut)
    with pytest.raises(FormatError, match=r'--lenient') as ei:
        _read(cut)
    assert _storage_file(cut).name in str(ei.value)
    recs, meta = _read(cut, lenient=True)
    assert sha256(cut) == before                        # inputs are never modified
    n = _is_prefix(recs, full)
    # much of what the cut kept comes back (lost: the last, cut page / record; the file's first
    # pages are schema and index, not messages)
    assert 0.4 * frac * len(full) < n < len(full)
    assert meta.extra.get('salvaged') is True
    assert any(a.startswith('salvaged bag: ') and _storage_file(cut).name in a for a in meta.anomalies)
    assert meta.skipped_total >= 1
    assert any(re.search(r'unreadable after|messages table damaged .* unreadable row\(s\) skipped', s.reason)
               for s in meta.skipped)
    stamps = [r.stamp for r in recs]
    assert stamps == sorted(stamps)


def test_sqlite3_cut_at_the_schema_is_one_format_error_even_leniently(bags, tmp_path):
    cut = _copy_cut(bags['sqlite3'], tmp_path / 'cut', 0.03)
    for lenient in (False, True):
        with pytest.raises(FormatError, match=r'\.db3: not a readable sqlite3 bag database .*truncated at byte'):
            _read(cut, lenient=lenient)


def test_sqlite3_truncation_error_says_what_the_header_declares(bags, tmp_path):
    cut = _copy_cut(bags['sqlite3'], tmp_path / 'cut', 0.5)
    size = _storage_file(cut).stat().st_size
    with pytest.raises(FormatError, match=rf'pages of 4096 bytes = \d+ bytes: truncated at byte {size}'):
        _read(cut)


def test_sqlite3_damaged_page_strict_names_row_lenient_keeps_the_rows_before(bags, tmp_path):
    full, _m = _read(bags['sqlite3'])
    d = tmp_path / 'dmg'
    shutil.copytree(bags['sqlite3'], d)
    f = _storage_file(d)
    b = bytearray(f.read_bytes())
    page = len(b) // 4096 // 2
    b[page * 4096:(page + 1) * 4096] = bytes(4096)          # one zeroed page in the middle
    f.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=r'unreadable after .*row id \d+ of the messages table.*--lenient'):
        _read(d)
    recs, meta = _read(d, lenient=True)
    # reading goes on after the damaged page: only that page's rows are lost (message indices
    # count the messages read, so records are matched by topic and stamp)
    by_stamp = {(r.source.topic, r.stamp): r for r in full}
    for r in recs:
        b = by_stamp[(r.source.topic, r.stamp)]
        assert np.array_equal(r.ranges, b.ranges) if isinstance(r, Scan) else np.array_equal(r.pose, b.pose)
    assert len(full) - 8 <= len(recs) < len(full)
    assert recs[-1].stamp == full[-1].stamp
    # the /tf_static pass and the scan/odometry pass each meet the damage once (as for ROS 1)
    assert meta.skipped_total == 2 and meta.skipped[0].reason == meta.skipped[1].reason
    sk = meta.skipped[0]
    assert re.search(r'row id \d+ \(t=[\d.]+ s\): messages table damaged .*: [1-8] unreadable row\(s\) skipped, '
                     r'read around the damage 1 time', sk.reason)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_bag_without_metadata_yaml(bags, tmp_path, storage):
    full, meta_full = _read(bags[storage])
    d = tmp_path / 'nometa'
    shutil.copytree(bags[storage], d)
    (d / 'metadata.yaml').unlink()
    with pytest.raises(FormatError, match=r'metadata\.yaml: missing .*--lenient reconstructs'):
        _read(d)
    recs, meta = _read(d, lenient=True)
    assert len(recs) == len(full) and all(_same(a, b) for a, b in zip(recs, full))
    assert meta.topics == meta_full.topics                                 # topics and types rebuilt
    assert meta.extra['message_counts'] == meta_full.extra['message_counts']
    assert meta.scans == meta_full.scans and meta.odometry == meta_full.odometry
    assert meta.start_s == pytest.approx(meta_full.start_s) and meta.end_s == pytest.approx(meta_full.end_s)
    assert any('metadata.yaml missing' in a for a in meta.anomalies)
    assert meta.skipped_total == 0
    if storage == 'sqlite3':
        # the .db3 itself, given alone: reconstructed from that file only (not every .db3 beside it)
        db3 = _storage_file(d)
        shutil.copy(db3, d / 'other.db3')
        recs2, meta2 = _read(db3, lenient=True)
        assert len(recs2) == len(full)
        assert any(f'reconstructed from {db3.name} ' in a for a in meta2.anomalies)


def test_incomplete_metadata_yaml_is_reconstructed_leniently(bags, tmp_path):
    full, _m = _read(bags['sqlite3'])
    d = tmp_path / 'half'
    shutil.copytree(bags['sqlite3'], d)
    (d / 'metadata.yaml').write_text('rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: sqlite3\n')
    with pytest.raises(FormatError, match=r'invalid bag metadata.*--lenient'):
        _read(d)
    recs, meta = _read(d, lenient=True)
    assert len(recs) == len(full)
    assert any('metadata.yaml incomplete' in a for a in meta.anomalies)


def test_no_metadata_and_cut_storage_together(bags, tmp_path):
    full, _m = _read(bags['mcap'])
    cut = _copy_cut(bags['mcap'], tmp_path / 'cut', 0.6)
    (cut / 'metadata.yaml').unlink()
    recs, meta = _read(cut, lenient=True)
    assert 0 < _is_prefix(recs, full) < len(full)
    assert sum(a.startswith('salvaged bag: ') for a in meta.anomalies) == 2


def test_info_reports_the_salvage(bags, tmp_path, capsys):
    from stsoslam_offline.cli import main
    cut = _copy_cut(bags['sqlite3'], tmp_path / 'cut', 0.6)
    assert main(['info', str(cut)]) == 2
    assert main(['info', str(cut), '--lenient']) == 0
    out = capsys.readouterr().out
    assert 'salvaged bag:' in out and 'damaged sqlite3 database' in out


def test_a_folder_without_bag_files_is_still_not_a_bag(tmp_path):
    (tmp_path / 'x.txt').write_text('hello')
    with pytest.raises(FormatError, match=r'without metadata\.yaml is not a ROS 2 bag'):
        formats.open_log(tmp_path)


def test_reading_bench_salvage_rows_measure_the_recovery(bags, tmp_path):
    """bench.reading.salvage_rows (the benchmark's salvage table) on the small bags: cuts recover
    about their fraction, a missing metadata.yaml loses nothing, strict reading fails each time."""
    from stsoslam_offline.bench.reading import salvage_rows
    rows = salvage_rows({'rosbag2-sqlite3': bags['sqlite3'], 'rosbag2-mcap': bags['mcap']}, tmp_path,
                        fracs=(0.5,))
    assert [(r['storage'], r['case']) for r in rows] == [
        (s, c) for s in ('rosbag2-sqlite3', 'rosbag2-mcap')
        for c in ('cut at 50 %', 'no metadata.yaml', 'cut at 50 %, no metadata.yaml')]
    for r in rows:
        assert r['strict'].startswith('FormatError') and 'suggests --lenient' in r['strict']
        if r['case'] == 'no metadata.yaml':
            assert r['lenient_records'] == r['intact_records'] and r['lenient_skips'] == 0
        else:
            assert 20 < r['recovered_pct'] < 60 and r['lenient_skips'] >= 1
        assert r['salvaged']


def test_salvage_records_keeps_the_decompressible_part_of_a_cut_zstd_chunk(tmp_path):
    """mcap_chunks.salvage_records on an MCAP whose one large zstd chunk (several zstd blocks) is
    cut in the middle: the messages of the blocks that decompress come out -- the chunk's leading
    messages, payloads intact -- then one FormatError naming the chunk and the cut."""
    from mcap.reader import make_reader
    from formats import mcap_chunks
    p = tmp_path / 'big.mcap'
    with formats.open_writer(p) as w:
        for r in make_records(n_scans=400):
            w.write(r)
    with open(p, 'rb') as f:
        summary = make_reader(f).get_summary()
        ci = summary.chunk_indexes[0]
        assert ci.compression == 'zstd' and ci.uncompressed_size > 3 * 131072
        full = [m for _s, _c, m in make_reader(f).iter_messages(log_time_order=False)]
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(p.read_bytes()[:ci.chunk_start_offset + ci.chunk_length // 2])
    got = []
    with open(cut, 'rb') as f:
        with pytest.raises(FormatError, match=rf'chunk at byte {ci.chunk_start_offset}: its zstd data is cut off .*'
                                              r'the complete records of its first \d+ decompressed bytes were read'):
            for item in mcap_chunks.salvage_records(f, str(cut)):
                if item[0] == 'message':
                    got.append(item)
    assert 0 < len(got) < len(full)
    assert [(g[1], g[2], g[3]) for g in got] == [(m.channel_id, m.log_time, m.data) for m in full[:len(got)]]
