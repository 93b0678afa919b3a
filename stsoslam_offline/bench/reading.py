"""Reading benchmark: each reader's throughput on the real logs against the raw library baseline.

``run_reading_bench(out_dir, data_dir)`` measures, in one run:

- the Intel ROS 1 bag (bz2 chunks), and copies of it written by our writers into a temp dir:
  ROS 2 bag (sqlite3), ROS 2 bag (mcap storage), MCAP (CDR), MCAP (ROS 1 encoding), CARMEN text
  (ROBOTLASER1 + ODOM, and FLASER + ODOM);
- the real CARMEN logs (Intel corrected, the seven Radish logs);
- for each: our reader's time for every record (decode, checks, time ordering) against the time the
  container library needs merely to iterate the raw messages of the topics used (decompression
  included) -- rosbags ``AnyReader.messages`` for bags, ``mcap`` ``iter_messages`` for MCAP, plain
  line iteration of the (decompressed) text for CARMEN -- and the ratio; best of ``repeats`` runs,
  baseline and reader interleaved so both see the same machine load;
- for MCAP the two generic decoders the fast path replaces (mcap_ros2's and rosbags'
  ``deserialize_cdr``), timed over the same messages;
- peak memory (ru_maxrss of a fresh subprocess reading the log) and the flat-memory check: the
  Intel bag and its CARMEN copy concatenated 10x with time shifts, peak RSS 10x vs 1x.

Writes ``out_dir/reading.csv`` and ``out_dir/SECTION.md``. (The bench imports ``formats``: it is
the formats' benchmark; the core modules still never do.)
"""
from __future__ import annotations

import csv
import gzip
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _best(fn, repeats: int) -> tuple[float, object]:
    best, out = float('inf'), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _interleaved(base_fn, ours_fn, repeats: int) -> tuple[float, float, float, float, object]:
    """Best-of-n wall and CPU (process) time for a baseline and our reader, alternating runs (same
    load for both): (base wall, base CPU, ours wall, ours CPU, our result)."""
    bw = bc = ow = oc = float('inf')
    out = None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        base_fn()
        bw, bc = min(bw, time.perf_counter() - t), min(bc, time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        out = ours_fn()
        ow, oc = min(ow, time.perf_counter() - t), min(oc, time.process_time() - c)
    return bw, bc, ow, oc, out


def _best_cpu(fn, repeats: int) -> float:
    best = float('inf')
    for _ in range(repeats):
        c = time.process_time()
        fn()
        best = min(best, time.process_time() - c)
    return best


def _read_all(path, **kw) -> dict:
    import formats
    from stsoslam_offline.types import Scan
    n = s = 0
    with formats.open_log(path, **kw) as r:
        for rec in r.records():
            n += 1
            s += isinstance(rec, Scan)
    return {'records': n, 'scans': s}


def _bag_raw(path: Path, topics: tuple[str, ...] = ('/scan', '/odom')) -> int:
    from rosbags.highlevel import AnyReader
    n = 0
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic in topics]
        for _ in r.messages(connections=conns):
            n += 1
    return n


def _bag_deserialise(path: Path) -> int:
    from rosbags.highlevel import AnyReader
    n = 0
    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.topic in ('/scan', '/odom')]
        for c, _t, raw in r.messages(connections=conns):
            r.deserialize(raw, c.msgtype)
            n += 1
    return n


def _mcap_raw(path: Path) -> int:
    from mcap.reader import make_reader
    n = 0
    with open(path, 'rb') as f:
        for _ in make_reader(f).iter_messages(topics=['/scan', '/odom'], log_time_order=True):
            n += 1
    return n


def _count_own_raw(container, topics: tuple[str, ...]) -> int:
    """Open one of our containers, count the raw messages of ``topics``, close it."""
    container.open()
    try:
        return sum(1 for _ in container.messages_ids([c for c in container.connections if c.topic in topics]))
    finally:
        container.close()


def _bag1_own_raw(path: Path, topics: tuple[str, ...] = ('/scan', '/odom')) -> int:
    """Our ROS 1 container (formats.rosbag1_chunks) merely iterating the raw messages."""
    from formats.rosbag1_chunks import Ros1BagFile
    return _count_own_raw(Ros1BagFile(path), topics)


def _mcap_own_raw(path: Path, topics: tuple[str, ...] = ('/scan', '/odom')) -> int:
    """Our MCAP chunk walk (formats.mcap_chunks) merely iterating the raw messages."""
    from mcap.reader import make_reader
    from formats.mcap_chunks import iter_messages
    with open(path, 'rb') as f:
        summary = make_reader(f).get_summary()
        ids = [cid for cid, ch in summary.channels.items() if ch.topic in topics]
        return sum(1 for _ in iter_messages(f, str(path), summary, ids))


def _ros2_own_raw(path: Path, topics: tuple[str, ...] = ('/scan', '/odom')) -> int:
    """Our ROS 2 storage reading (formats.rosbag2_storage) merely iterating the raw messages."""
    from formats.rosbag2_storage import Ros2Bag
    return _count_own_raw(Ros2Bag(path), topics)


def _mcap_generic(path: Path, which: str) -> int:
    """Iterate and decode every message with a generic decoder: 'mcap_ros2' | 'mcap_ros1' | 'rosbags'."""
    from mcap.reader import make_reader
    from formats.rosbag_log import typestore
    n = 0
    cache = {}
    with open(path, 'rb') as f:
        for schema, ch, m in make_reader(f).iter_messages(topics=['/scan', '/odom'], log_time_order=True):
            dec = cache.get(ch.id)
            if dec is None:
                if which == 'rosbags':
                    ts = typestore(2 if ch.message_encoding == 'cdr' else 1)
                    name = schema.name if '/msg/' in schema.name else schema.name.replace('/', '/msg/')
                    fn = ts.deserialize_cdr if ch.message_encoding == 'cdr' else ts.deserialize_ros1
                    dec = (lambda fn_, nm: lambda d: fn_(d, nm))(fn, name)
                else:
                    if which == 'mcap_ros2':
                        from mcap_ros2.decoder import DecoderFactory
                    else:
                        from mcap_ros1.decoder import DecoderFactory
                    dec = DecoderFactory().decoder_for(ch.message_encoding, schema)
                cache[ch.id] = dec
            dec(m.data)
            n += 1
    return n


def _text_lines(path: Path) -> int:
    n = 0
    opener = gzip.open if path.read_bytes()[:2] == b'\x1f\x8b' else open
    with opener(path, 'rb') as f:
        for _ in f:
            n += 1
    return n


def _uncompressed_size(path: Path) -> int:
    with open(path, 'rb') as f:
        magic = f.read(2)
    if magic != b'\x1f\x8b':
        return path.stat().st_size
    n = 0
    with gzip.open(path, 'rb') as f:
        while True:
            b = f.read(1 << 20)
            if not b:
                return n
            n += len(b)


# Peak RSS is the process's VmHWM (/proc/self/status): ru_maxrss is not usable in a child, since
# Linux carries the parent's high-water mark across fork + exec into RUSAGE_SELF.
_HWM = r'''
def peak_rss_mb():
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith('VmHWM:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
'''

_RSS_SNIPPET = _HWM + r'''
import json, sys, time
import formats
from stsoslam_offline.types import Scan
kw = json.loads(sys.argv[2])
t = time.perf_counter()
n = 0
with formats.open_log(sys.argv[1], **kw) as r:
    for rec in r.records():
        n += 1
dt = time.perf_counter() - t
print(json.dumps({'records': n, 'seconds': dt, 'peak_rss_mb': peak_rss_mb()}))
'''

_IMPORT_SNIPPET = _HWM + r'''
import json
import formats, numpy, rosbags.highlevel, mcap.reader
print(json.dumps({'peak_rss_mb': peak_rss_mb()}))
'''


_LIBRARY_OPEN_SNIPPET = _HWM + r'''
import json, sys
from pathlib import Path
from rosbags.highlevel import AnyReader
with AnyReader([Path(sys.argv[1])]) as r:
    pass
print(json.dumps({'peak_rss_mb': peak_rss_mb()}))
'''


def _subprocess_json(code: str, *args: str) -> dict:
    out = subprocess.run([sys.executable, '-c', code, *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _peak_rss(path: Path, **kw) -> dict:
    return _subprocess_json(_RSS_SNIPPET, str(path), json.dumps(kw))


def _write_copies(bag: Path, tmp: Path) -> dict[str, Path]:
    import formats
    targets = {
        'rosbag2-sqlite3': (tmp / 'intel_ros2', {}),
        'rosbag2-mcap': (tmp / 'intel_ros2m', {'storage': 'mcap'}),
        'mcap-cdr': (tmp / 'intel.mcap', {}),
        'mcap-ros1': (tmp / 'intel_ros1.mcap', {'encoding': 'ros1'}),
        'carmen-robotlaser': (tmp / 'intel_rl.clf', {}),
    }
    writers = {k: formats.open_writer(p, **o) for k, (p, o) in targets.items()}
    for w in writers.values():
        w.__enter__()
    try:
        with formats.open_log(bag) as r:
            for rec in r.records():
                for w in writers.values():
                    w.write(rec)
    finally:
        for w in writers.values():
            w.__exit__(None, None, None)
    out = {k: p for k, (p, _o) in targets.items()}
    # an old-style copy too (FLASER + ODOM lines, what raw CARMEN logs hold)
    flaser = tmp / 'intel_flaser.clf'
    rl = out['carmen-robotlaser']
    with open(rl) as src, open(flaser, 'w') as dst:
        for line in src:
            if line.startswith('ROBOTLASER1 '):
                t = line.split()
                n = int(t[8])
                rest = t[9 + n + 1:]           # n_rem = 0: laser pose, robot pose, 5 values, ts host ts
                dst.write(' '.join(['FLASER', str(n)] + t[9:9 + n] + rest[0:6] + rest[11:14]) + '\n')
            else:
                dst.write(line)
    out['carmen-flaser'] = flaser
    return out


def _repeat_bag(bag: Path, dst: Path, times: int) -> None:
    """The Intel bag ``times`` times end to end, header stamps and log times shifted by whole spans."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer
    with AnyReader([bag]) as r:
        span_s = int((r.end_time - r.start_time) // 1_000_000_000) + 10
        with Writer(dst) as w:
            conns = {}
            for c in r.connections:
                conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
            for k in range(times):
                for c, t, raw in r.messages():
                    b = bytearray(raw)
                    shift = k * span_s
                    if c.msgtype == 'tf2_msgs/msg/TFMessage':
                        n = struct.unpack_from('<I', b, 0)[0]
                        pos = 4
                        for _ in range(n):      # each TransformStamped's header stamp
                            struct.pack_into('<I', b, pos + 4, struct.unpack_from('<I', b, pos + 4)[0] + shift)
                            ln = struct.unpack_from('<I', b, pos + 12)[0]
                            pos += 16 + ln
                            ln = struct.unpack_from('<I', b, pos)[0]
                            pos += 4 + ln + 56
                        if c.topic.endswith('tf_static') and k > 0:
                            continue
                    else:
                        struct.pack_into('<I', b, 4, struct.unpack_from('<I', b, 4)[0] + shift)
                    w.write(conns[c.id], t + shift * 1_000_000_000, bytes(b))


def _repeat_carmen(src: Path, dst: Path, times: int, span_s: float) -> None:
    """A CARMEN text log ``times`` times, every IPC and logger stamp shifted by whole spans."""
    with open(dst, 'w') as out:
        for k in range(times):
            shift = k * span_s
            with open(src) as f:
                for line in f:
                    if line.startswith(('ODOM ', 'ROBOTLASER1 ', 'FLASER ')):
                        t = line.split()
                        t[-3] = repr(float(t[-3]) + shift)
                        t[-1] = repr(float(t[-1]) + shift)
                        out.write(' '.join(t) + '\n')
                    elif k == 0:
                        out.write(line)


def salvage_rows(copies: dict[str, Path], tmp: Path, fracs: tuple[float, ...] = (0.25, 0.5, 0.75)) -> list[dict]:
    """Salvage of the ROS 2 copies of the Intel bag cut off mid-recording: for each storage, the
    storage file cut at ``fracs`` of its size (and the bag without metadata.yaml, and both), read
    strict (the error's first words) and lenient (records recovered against the intact bag, CPU
    time, what ``metadata()`` says was salvaged and skipped)."""
    import shutil
    import formats
    out = []
    for key in ('rosbag2-sqlite3', 'rosbag2-mcap'):
        bag = copies[key]
        full = _read_all(bag)['records']
        (store,) = [q for q in bag.iterdir() if q.suffix in ('.db3', '.mcap')]
        cases = [(f'cut at {int(f * 100)} %', f, True) for f in fracs] + [('no metadata.yaml', 1.0, False),
                                                                          ('cut at 50 %, no metadata.yaml', 0.5, False)]
        for name, frac, meta_kept in cases:
            d = tmp / f'salv_{key}_{len(out)}'
            shutil.copytree(bag, d)
            f = d / store.name
            if frac < 1.0:
                with open(f, 'r+b') as fh:
                    fh.truncate(int(store.stat().st_size * frac))
            if not meta_kept:
                (d / 'metadata.yaml').unlink()
            try:
                with formats.open_log(d) as r:
                    sum(1 for _ in r.records())
                strict = 'read'
            except formats.FormatError as err:
                msg = str(err)
                what = ('metadata.yaml missing' if 'metadata.yaml: missing' in msg else
                        'truncated database' if 'truncated at byte' in msg else
                        'summary / footer unreadable' if 'summary / footer is unreadable' in msg else msg[-80:])
                strict = f"FormatError ({what}{'; suggests --lenient' if '--lenient' in msg else ''})"
            c = time.process_time()
            try:
                with formats.open_log(d, lenient=True) as r:
                    n = sum(1 for _ in r.records())
                    m = r.metadata()
                lenient = {'records': n, 'skipped': m.skipped_total,
                           'salvaged': '; '.join(a.removeprefix('salvaged bag: ') for a in m.anomalies
                                                 if a.startswith('salvaged bag: '))}
            except formats.FormatError as err:
                lenient = {'records': 0, 'skipped': '', 'salvaged': f'FormatError: {err}'}
            cpu = time.process_time() - c
            out.append({'storage': key, 'case': name, 'size_mb': round(f.stat().st_size / 1e6, 2),
                        'intact_records': full, 'strict': strict, 'lenient_records': lenient['records'],
                        'recovered_pct': round(100.0 * lenient['records'] / full, 1),
                        'lenient_skips': lenient['skipped'], 'lenient_cpu_s': round(cpu, 3),
                        'salvaged': lenient['salvaged']})
            shutil.rmtree(d, ignore_errors=True)
    return out


def run_reading_bench(out_dir: Path, data_dir: Path, repeats: int = 3, flat_memory: bool = True) -> dict:
    """Run the reading benchmark (module docstring); returns {'rows': [...], 'memory': {...}}.

    Args:
        out_dir: where reading.csv and SECTION.md go (e.g. benchmarks/reading).
        data_dir: ../shared/data (intel-lab/, radish-corrected-logs/).
        repeats: best of this many runs per measurement.
        flat_memory: also run the 10x flat-memory check (two large temp logs).
    """
    out_dir = Path(out_dir)
    data_dir = Path(data_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    bag = data_dir / 'intel-lab' / 'intel.orig.bag'

    def row(log, fmt, base_name, times, res, size_bytes, note=''):
        base_s, base_c, ours_s, ours_c = times
        rows.append({
            'log': log, 'format': fmt, 'records': res['records'], 'scans': res['scans'],
            'baseline': base_name, 'baseline_s': round(base_s, 4), 'reader_s': round(ours_s, 4),
            'ratio': round(ours_s / base_s, 3) if base_s > 0 else '',
            'baseline_cpu_s': round(base_c, 4), 'reader_cpu_s': round(ours_c, 4),
            'ratio_cpu': round(ours_c / base_c, 3) if base_c > 0 else '',
            'scans_per_s': round(res['scans'] / ours_s, 1), 'mb_per_s': round(size_bytes / 1e6 / ours_s, 2),
            'mb_per_cpu_s': round(size_bytes / 1e6 / ours_c, 2) if ours_c > 0 else '',
            'size_mb': round(size_bytes / 1e6, 3), 'peak_rss_mb': '', 'note': note})

    def both(base_fn, ours_fn):
        bw, bc, ow, oc, out = _interleaved(base_fn, ours_fn, repeats)
        return (bw, bc, ow, oc), out

    with tempfile.TemporaryDirectory(prefix='reading_bench_') as td:
        tmp = Path(td)
        # -- bags and MCAP ----------------------------------------------------------------
        times, res = both(lambda: _bag_raw(bag), lambda: _read_all(bag))
        own = _best_cpu(lambda: _bag1_own_raw(bag), repeats)
        d = _best_cpu(lambda: _bag_deserialise(bag), 1)
        row('intel.orig.bag', 'rosbag1 (bz2)', 'rosbags AnyReader.messages', times, res, bag.stat().st_size,
            note=f'CPU: our chunk reader alone iterating {own:.3f} s (reader / that: {times[3] / own:.2f}x); '
                 f'rosbags iterate+deserialise {d:.3f} s')
        copies = _write_copies(bag, tmp)
        salvage = salvage_rows(copies, tmp)
        for key in ('rosbag2-sqlite3', 'rosbag2-mcap'):
            p = copies[key]
            times, res = both(lambda: _bag_raw(p), lambda: _read_all(p))
            size = sum(f.stat().st_size for f in p.iterdir())
            own = _best_cpu(lambda: _ros2_own_raw(p), repeats)
            what = 'sqlite3 SELECT' if key == 'rosbag2-sqlite3' else 'MCAP chunk walk'
            note = (f'CPU: our storage reading ({what}) alone iterating {own:.3f} s (reader / that: '
                    f'{times[3] / own:.2f}x)')
            row(f'intel copy ({key})', key, 'rosbags AnyReader.messages', times, res, size, note=note)
        for key in ('mcap-cdr', 'mcap-ros1'):
            p = copies[key]
            times, res = both(lambda: _mcap_raw(p), lambda: _read_all(p))
            own = _best_cpu(lambda: _mcap_own_raw(p), repeats)
            g1 = _best_cpu(lambda: _mcap_generic(p, 'mcap_ros2' if key == 'mcap-cdr' else 'mcap_ros1'), 1)
            g2 = _best_cpu(lambda: _mcap_generic(p, 'rosbags'), 1)
            row(f'intel copy ({key})', key, 'mcap iter_messages', times, res, p.stat().st_size,
                note=(f'CPU: our chunk walk alone iterating {own:.3f} s (reader / that: {times[3] / own:.2f}x); '
                      f"generic decode of the same messages: {'mcap_ros2' if key == 'mcap-cdr' else 'mcap_ros1'} "
                      f'{g1:.3f} s, rosbags {g2:.3f} s'))
        # -- CARMEN -----------------------------------------------------------------------
        for key in ('carmen-robotlaser', 'carmen-flaser'):
            p = copies[key]
            times, res = both(lambda: _text_lines(p), lambda: _read_all(p, odometry='odom'))
            row(f'intel copy ({key})', 'carmen text', 'line iteration', times, res, p.stat().st_size)
        carmen_logs = [data_dir / 'intel-lab' / 'intel-corrected.log.gz'] + sorted(
            (data_dir / 'radish-corrected-logs').glob('*.gz'))
        for p in carmen_logs:
            times, res = both(lambda: _text_lines(p), lambda: _read_all(p, odometry='laser'))
            row(p.name, 'carmen text (gz)', 'gzip line iteration', times, res, _uncompressed_size(p),
                note="odometry='laser'; MB/s of decompressed text, gzip decompression included")
        # -- memory -----------------------------------------------------------------------
        base_rss = _subprocess_json(_IMPORT_SNIPPET)['peak_rss_mb']
        for r_ in rows:
            name = r_['log']
            path = {'intel.orig.bag': bag}.get(name)
            for key, p in copies.items():
                if name == f'intel copy ({key})':
                    path = p
            for p in carmen_logs:
                if name == p.name:
                    path = p
            kw = {'odometry': 'odom'} if name.startswith('intel copy (carmen') else (
                {'odometry': 'laser'} if name.endswith('.gz') else {})
            r_['peak_rss_mb'] = round(_peak_rss(path, **kw)['peak_rss_mb'], 1)
        memory = {'imports_only_rss_mb': round(base_rss, 1),
                  'loadavg': ' / '.join(f'{x:.1f}' for x in os.getloadavg())}
        if flat_memory:
            big_bag = tmp / 'intel_x10.bag'
            _repeat_bag(bag, big_bag, 10)
            one, ten = _peak_rss(bag), _peak_rss(big_bag)
            memory['bag_1x'] = one
            memory['bag_10x'] = ten
            # what rosbags alone holds after opening (its per-message index of a ROS 1 bag)
            memory['bag_library_open_1x_mb'] = round(_subprocess_json(_LIBRARY_OPEN_SNIPPET, str(bag))['peak_rss_mb'], 1)
            memory['bag_library_open_10x_mb'] = round(
                _subprocess_json(_LIBRARY_OPEN_SNIPPET, str(big_bag))['peak_rss_mb'], 1)
            span = 2700.0
            big_txt = tmp / 'intel_x10.clf'
            _repeat_carmen(copies['carmen-robotlaser'], big_txt, 10, span)
            one_t = _peak_rss(copies['carmen-robotlaser'], odometry='odom')
            ten_t = _peak_rss(big_txt, odometry='odom')
            memory['carmen_1x'] = one_t
            memory['carmen_10x'] = ten_t
            memory['bag_10x_size_mb'] = round(big_bag.stat().st_size / 1e6, 1)
            memory['carmen_10x_size_mb'] = round(big_txt.stat().st_size / 1e6, 1)
    _write_outputs(out_dir, rows, memory, salvage)
    return {'rows': rows, 'memory': memory, 'salvage': salvage}


def _write_outputs(out_dir: Path, rows: list[dict], memory: dict, salvage: list[dict] | None = None) -> None:
    if salvage:
        tmp = out_dir / '.salvage.csv.tmp'
        with open(tmp, 'w', newline='') as f:
            w = csv.DictWriter(f, fieldnames=list(salvage[0].keys()))
            w.writeheader()
            w.writerows(salvage)
        os.replace(tmp, out_dir / 'salvage.csv')
    fields = list(rows[0].keys())
    tmp = out_dir / '.reading.csv.tmp'
    with open(tmp, 'w', newline='') as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, out_dir / 'reading.csv')
    lines = ['## Reading logs', '',
             'Measured by `stsoslam_offline.bench.reading.run_reading_bench` (`python -m '
             'stsoslam_offline.bench.reading benchmarks/reading ../shared/data`; best of 3 interleaved runs). '
             'The machine is shared (load average below), so wall times swing between runs; CPU (process) '
             'times are the steadier figure and are given beside them. *ratio* = our reader (every record '
             'decoded, checked, time-ordered) / the container library merely iterating the raw messages '
             'of the topics used, decompression included -- rosbags `AnyReader.messages` for bags, mcap '
             '`iter_messages(log_time_order=True)` for MCAP, plain line iteration for CARMEN text. That '
             'baseline is the library\'s own floor, as the issue defines it; for ROS 1 bags, MCAP and ROS 2 '
             'bags our readers no longer go through that iteration (they walk the chunks themselves: '
             '`formats/rosbag1_chunks.py`, `formats/mcap_chunks.py`; ROS 2 bags, sqlite3 or mcap storage, are '
             'read by `formats/rosbag2_storage.py`: metadata.yaml, one apsw SELECT per sqlite3 file, the MCAP '
             'chunk walk for mcap storage, rosbags only as the generic deserialiser), so a ratio below 1 means '
             'our container walk is cheaper than the library\'s; the note gives the ratio to our own walk '
             'alone too (what decoding, checks, record objects and ordering add). The ROS 2 / MCAP / CARMEN '
             'copies of the Intel bag were written by our writers into a temp dir.', '',
             '| log | format | records | scans | baseline [s] wall / CPU | reader [s] wall / CPU | ratio wall / CPU '
             '| scans/s | MB/s wall / CPU | peak RSS [MB] | note |',
             '| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |']
    for r in rows:
        lines.append(f"| {r['log']} | {r['format']} | {r['records']} | {r['scans']} | "
                     f"{r['baseline_s']} / {r['baseline_cpu_s']} | {r['reader_s']} / {r['reader_cpu_s']} | "
                     f"{r['ratio']} / {r['ratio_cpu']} | {r['scans_per_s']} | {r['mb_per_s']} / {r['mb_per_cpu_s']} | "
                     f"{r['peak_rss_mb']} | {r['note']} |")
    lines += ['', f"Peak RSS (VmHWM of a fresh process reading the whole log) of a process that only imports the "
              f"readers: {memory.get('imports_only_rss_mb')} MB. Load average during the run: "
              f"{memory.get('loadavg')} (2 cores shared with other jobs)."]
    if 'bag_10x' in memory:
        b1, b10 = memory['bag_1x'], memory['bag_10x']
        c1, c10 = memory['carmen_1x'], memory['carmen_10x']
        lines += ['', '**Flat memory (10x log).** The Intel bag repeated 10x with shifted stamps '
                  f"({memory['bag_10x_size_mb']} MB): peak RSS {b10['peak_rss_mb']:.1f} MB vs "
                  f"{b1['peak_rss_mb']:.1f} MB for 1x ({b10['records']} vs {b1['records']} records, "
                  f"{b10['seconds']:.1f} s vs {b1['seconds']:.1f} s wall). For comparison, merely opening the "
                  f"bag with rosbags (which loads one index entry per message of a ROS 1 bag, the reason the "
                  f"reader walks the chunks itself) takes {memory['bag_library_open_10x_mb']} MB vs "
                  f"{memory['bag_library_open_1x_mb']} MB. "
                  f"Its CARMEN copy repeated 10x ({memory['carmen_10x_size_mb']} MB): "
                  f"{c10['peak_rss_mb']:.1f} MB vs {c1['peak_rss_mb']:.1f} MB "
                  f"({c10['records']} vs {c1['records']} records)."]
    if salvage:
        lines += ['', '**Salvage of ROS 2 bags cut off mid-recording** (`salvage_rows`; `salvage.csv`). The storage '
                  'file of each ROS 2 copy of the Intel bag cut to a fraction of its size (what a power loss during '
                  'recording leaves), or the bag folder without its metadata.yaml (rosbag2 writes it only when the '
                  'recording ends), read strict and with `lenient=True` (`--lenient`): records recovered of the '
                  'intact bag\'s, the located skips, what `metadata()` says was salvaged.', '',
                  '| storage | case | storage file [MB] | strict | lenient: records (of intact) | recovered | skips '
                  '| CPU [s] |', '| --- | --- | ---: | --- | ---: | ---: | ---: | ---: |']
        for r in salvage:
            lines.append(f"| {r['storage']} | {r['case']} | {r['size_mb']} | {r['strict']} | "
                         f"{r['lenient_records']} ({r['intact_records']}) | {r['recovered_pct']} % | "
                         f"{r['lenient_skips']} | {r['lenient_cpu_s']} |")
    tmp = out_dir / '.SECTION.md.tmp'
    tmp.write_text('\n'.join(lines) + '\n')
    os.replace(tmp, out_dir / 'SECTION.md')


def write_fuzz_section(report_dir: Path, out_dir: Path, commit: str = '', notes: list[str] | None = None) -> list[dict]:
    """benchmarks/fuzz: the JSON records of a full fuzz campaign (``FUZZ_REPORT_DIR=DIR pytest -m fuzz
    tests/formats/test_corpus.py``, one ``fuzz_<kind>.json`` per format) as fuzz.csv + SECTION.md.

    Args:
        report_dir: where the campaign wrote its JSON records.
        out_dir: e.g. benchmarks/fuzz.
        commit: the commit the campaign ran on (stated in the section).
        notes: extra lines (failures found and fixed, ...).
    Returns: the records.
    """
    recs = [json.loads(f.read_text()) for f in sorted(Path(report_dir).glob('fuzz*.json'))]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = sorted({k for r in recs for k in r['outcomes']})
    tmp = out_dir / '.fuzz.csv.tmp'
    with open(tmp, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['kind', 'cases', 'wall_s', 'cpu_s'] + keys)
        for r in recs:
            w.writerow([r['kind'], r['cases'], r['wall_s'], r['cpu_s']] + [r['outcomes'].get(k, 0) for k in keys])
    os.replace(tmp, out_dir / 'fuzz.csv')
    lines = ['## Fuzzing the readers', '',
             'The marked campaign `FUZZ_REPORT_DIR=... pytest -m fuzz tests/formats/test_corpus.py` '
             f"(hypothesis, `max_examples` = {' / '.join(str(m) for m in sorted({r.get('max_examples', 10000) for r in recs}, reverse=True))} "
             'per format as the cases column says, env FUZZ_EXAMPLES): each case is either a mutated valid log (up to '
             'four bit flips, cuts, insertions or zeroed runs) or arbitrary bytes (up to 3 kB), read once '
             'strict and once lenient; the test fails if anything but the project\'s FormatError escapes '
             '(a record below is written only when the campaign for that format passed). '
             'ROS 2 bags are folders: the storage file (.db3 / .mcap) is the fuzzed one. The default test '
             'run keeps a quick subset (200 cases each of arbitrary bytes and of mutations for CARMEN, '
             'ROS 1 bag and MCAP; 50 mutations for gzip CARMEN and both ROS 2 storages). '
             + (f'Run on commit {commit}. ' if commit else '')
             + 'Times are the whole campaign per format on the shared 2-core machine (CPU = process time).', '',
             '| format | cases | escaped exceptions | wall [s] | CPU [s] | outcomes (strict / lenient) |',
             '| --- | ---: | ---: | ---: | ---: | --- |']
    for r in recs:
        oc = '; '.join(f'{k}: {v}' for k, v in r['outcomes'].items())
        lines.append(f"| {r['kind']} | {r['cases']} | 0 | {r['wall_s']} | {r['cpu_s']} | {oc} |")
    lines += [''] + list(notes or [])
    tmp = out_dir / '.SECTION.md.tmp'
    tmp.write_text('\n'.join(lines) + '\n')
    os.replace(tmp, out_dir / 'SECTION.md')
    return recs


if __name__ == '__main__':
    # python -m stsoslam_offline.bench.reading OUT DATA
    # python -m stsoslam_offline.bench.reading --fuzz REPORT_DIR OUT [COMMIT]
    if sys.argv[1] == '--fuzz':
        write_fuzz_section(Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4] if len(sys.argv) > 4 else '')
    else:
        res = run_reading_bench(Path(sys.argv[1]), Path(sys.argv[2]))
        sys.stdout.write(json.dumps(res['memory'], indent=1) + '\n')
