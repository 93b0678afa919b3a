"""A streaming ROS 1 bag (v2.0) container reader: chunk by chunk, in log-time order, flat memory.

Why not ``rosbags.rosbag1.Reader`` alone: on ``open()`` it reads every chunk's index records into
one ``IndexData`` tuple per message (the Intel bag repeated 10x: 141 MB just to open it, against
38 MB for one copy), so memory grows with the log. This reader keeps what the bag's summary holds
-- the connection records and one ``CHUNK_INFO`` per chunk (position, time span, message counts)
-- and nothing per message:

- ``messages(conn_ids)`` visits only the chunks that hold one of the wanted connections (the
  counts in ``CHUNK_INFO``), decompresses each once (bz2 / lz4 / none; the decompressors rosbags
  itself uses) and walks its records in file order. Messages come out in log-time order, exactly
  as rosbags gives them: chunks are loaded in start-time order and a message is released only when
  no unloaded chunk can start before it (ties broken by chunk position, then offset, rosbags'
  order). Memory is bounded by the chunks whose time spans overlap.
- Payloads are still deserialised by rosbags (``deserialize``, a typestore built from the bag's own
  message definitions, as ``AnyReader`` builds it) where the fast layout decoders do not apply.
- Every error names the exact byte offset: of the record in the file, or of the chunk in the file
  plus the offset inside its decompressed data (the same as a file offset for uncompressed chunks).
- Salvage (``salvage=True``, lenient reading): a bag whose index is missing or unreadable --
  ``index_pos = 0`` after a power loss, or cut off mid-chunk -- is re-indexed by one linear pass
  over its chunks (``_salvage``, what ``rosbag reindex`` does) and read up to the damage; without
  it, the error says so.
- ``file_order_stats`` reads the index records of the scan connection only when asked
  (``metadata()``), into temporary arrays (16 bytes per scan), as the rosbags-based version did
  from rosbags' index.

Interface: the subset of ``rosbags.highlevel.AnyReader`` the bag reader uses (``connections``,
``is2``, ``messages(connections=...)``, ``deserialize``, ``start_time``, ``end_time``, ``close``).
"""
from __future__ import annotations

import bz2
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rosbags.typesys.msg import normalize_msgtype

from .errors import FormatError
from .mcap_chunks import merge_chunks

MAGIC = b'#ROSBAG V2.0\n'
OP_MSG, OP_BAG, OP_INDEX, OP_CHUNK, OP_CHUNK_INFO, OP_CONN = 2, 3, 4, 5, 6, 7
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_TIME = struct.Struct('<II')


@dataclass
class BagConnection:
    """A connection record (``rosbags`` ``Connection`` field names where they overlap)."""
    id: int
    topic: str
    msgtype: str                  # ROS 2 style: sensor_msgs/msg/LaserScan
    md5sum: str
    msgdef_text: str
    msgcount: int = 0
    latching: int | None = None

    @property
    def digest(self) -> str:
        return self.md5sum


@dataclass
class ChunkInfo:
    pos: int                      # file offset of the CHUNK record
    start_time: int               # ns, first message
    end_time: int                 # ns, last message
    counts: dict[int, int] = field(default_factory=dict)     # connection id -> messages


def _decompressor(name: str):
    if name == 'none':
        return lambda b: b
    if name == 'bz2':
        return bz2.decompress
    if name == 'lz4':
        from lz4.frame import decompress
        return decompress
    return None


# Decompress the next chunk in a background thread while the caller works through this one
# (bz2 and lz4 release the GIL: on Intel 0.6 s of the 2 s read leaves the run's thread). The
# same bytes in the same order either way; off with one CPU, or here for the reference path.
PREFETCH = True


def _two_cpus() -> bool:
    try:
        return len(os.sched_getaffinity(0)) >= 2
    except (AttributeError, OSError):
        return (os.cpu_count() or 1) >= 2


def _decompress_into(box: list, dec, raw: bytes) -> None:
    """Thread body: ``box`` gets [data, None] or [None, exception]."""
    try:
        box[:] = [dec(raw), None]
    except Exception as err:  # noqa: BLE001 - handed to the caller, which reports it
        box[:] = [None, err]


class _Prefetch:
    """Chunks of ``todo`` decompressed one ahead, in a thread (``PREFETCH``).

    ``take(ci)`` returns what ``_chunk_data`` needs for ``ci`` (waiting for its thread, or
    decompressing here when ``ci`` was not the one prefetched) and starts the thread of the
    chunk after it in ``todo``. The file is read by the caller's thread only (one handle); at
    most one thread runs, and none after the last chunk. A chunk that cannot be read is left
    to ``_chunk_data`` (the same error, raised when its turn comes).
    """

    def __init__(self, reader: 'Ros1BagFile', todo: list) -> None:
        self._r, self._todo = reader, todo
        self._next = {id(ci): todo[i + 1] for i, ci in enumerate(todo[:-1])}
        self._pending: tuple | None = None      # (chunk, raw tuple, thread, box)

    def _start(self, ci) -> None:
        import threading
        try:
            raw = self._r._chunk_raw(ci)
        except FormatError:
            return                       # reported when the chunk is loaded
        box: list = [None, None]
        t = threading.Thread(target=_decompress_into, args=(box, raw[0], raw[3]),
                             name='stsoslam-bag-prefetch', daemon=True)
        t.start()
        self._pending = (ci, raw, t, box)

    def take(self, ci):
        got = None
        if self._pending is not None:
            pci, raw, t, box = self._pending
            self._pending = None
            t.join()
            if pci is ci:
                got = (raw, box[0], box[1])
        if got is None:
            raw = self._r._chunk_raw(ci)
            try:
                got = (raw, raw[0](raw[3]), None)
            except Exception as err:  # noqa: BLE001 - _chunk_data reports it
                got = (raw, None, err)
        nxt = self._next.get(id(ci))
        if nxt is not None:
            self._start(nxt)
        return got


def parse_header(buf, at: int, end: int, where) -> dict[str, bytes]:
    """Fields ``name=value`` of a record header occupying ``buf[at:end]``; ``where(pos)`` names a
    position for errors."""
    out: dict[str, bytes] = {}
    pos = at
    while pos < end:
        if pos + 4 > end:
            raise FormatError(f'{where(pos)}: record header field length cut off')
        n = _U32.unpack_from(buf, pos)[0]
        pos += 4
        if n > end - pos:
            raise FormatError(f'{where(pos - 4)}: record header field of {n} bytes runs past its header')
        name, sep, value = bytes(buf[pos:pos + n]).partition(b'=')
        if not sep:
            raise FormatError(f"{where(pos)}: record header field without '='")
        out[name.decode('ascii', 'replace')] = value
        pos += n
    return out


def _u(fields: dict, name: str, st: struct.Struct, where: str) -> int:
    v = fields.get(name)
    if v is None or len(v) != st.size:
        raise FormatError(f"{where}: record header field '{name}' missing or not {st.size} bytes")
    return st.unpack(v)[0]


def _time(fields: dict, name: str, where: str) -> int:
    v = fields.get(name)
    if v is None or len(v) != 8:
        raise FormatError(f"{where}: record header field '{name}' missing or not 8 bytes")
    s, ns = _TIME.unpack(v)
    return s * 1_000_000_000 + ns


class Ros1BagFile:
    """Streaming reader of one ROS 1 bag file (module docstring)."""

    is2 = False

    def __init__(self, path: str | os.PathLike, salvage: bool = False) -> None:
        self.path = Path(path)
        self.salvage = salvage
        self.size = 0
        self._f = None
        self.connections: list[BagConnection] = []
        self.chunks: list[ChunkInfo] = []
        self._store = None
        self.salvaged: str | None = None      # what the salvage scan found (``_salvage``), else None
        self.salvage_offset: int | None = None

    # -- opening ----------------------------------------------------------------------------
    def open(self) -> None:
        p = self.path
        try:
            self._f = open(p, 'rb')
            self.size = os.fstat(self._f.fileno()).st_size
        except OSError as err:
            raise FormatError(f'{p}: cannot open: {err}', path=str(p)) from err
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _fail(self, offset: int, msg: str) -> FormatError:
        return FormatError(f'{self.path}: byte {offset}: {msg}', path=str(self.path), offset=offset)

    def _read_at(self, pos: int, n: int, what: str) -> bytes:
        self._f.seek(pos)
        b = self._f.read(n)
        if len(b) != n:
            raise self._fail(pos, f'{what}: needs {n} bytes, the file ends after {len(b)} '
                                  f'({self.size} bytes; truncated?)')
        return b

    def _record(self, pos: int, what: str) -> tuple[dict, int, int]:
        """(header fields, data offset, data length) of the file record at ``pos``."""
        hl = _U32.unpack(self._read_at(pos, 4, f'{what} header length'))[0]
        if hl > self.size - pos - 4:
            raise self._fail(pos, f'{what}: header length {hl} runs past the end of the file '
                                  f'({self.size} bytes; truncated or damaged?)')
        hb = self._read_at(pos + 4, hl, f'{what} header')
        fields = parse_header(hb, 0, hl, lambda q: f'{self.path}: byte {pos + 4 + q}: {what}')
        dpos = pos + 4 + hl
        dl = _U32.unpack(self._read_at(dpos, 4, f'{what} data length'))[0]
        if dl > self.size - dpos - 4:
            raise self._fail(dpos, f'{what}: data length {dl} runs past the end of the file '
                                   f'({self.size} bytes; truncated or damaged?)')
        return fields, dpos + 4, dl

    def _op(self, fields: dict, pos: int, want: int, what: str) -> None:
        op = fields.get('op')
        if op is None or len(op) != 1 or op[0] != want:
            got = 'none' if op is None else (op[0] if len(op) == 1 else repr(op))
            raise self._fail(pos, f'expected a {what} record (op {want:#04x}), found op {got}')

    def _open(self) -> None:
        head = self._f.read(len(MAGIC))
        if head != MAGIC:
            if not head:
                raise self._fail(0, 'the file is empty (not a ROS 1 bag)')
            raise self._fail(0, f'not a ROS 1 bag v2.0 (magic {head[:13]!r})')
        pos = len(MAGIC)
        fields, hd, hn = self._record(pos, 'bag header')
        self._op(fields, pos, OP_BAG, 'bag header')
        first = hd + hn               # the first record after the bag header (a chunk)
        where = f'{self.path}: byte {pos}: bag header'
        index_pos = _u(fields, 'index_pos', _U64, where)
        conn_count = _u(fields, 'conn_count', _U32, where)
        chunk_count = _u(fields, 'chunk_count', _U32, where)
        if fields.get('encryptor'):
            raise self._fail(pos, f"encrypted bag ({fields['encryptor'].decode('ascii', 'replace')}) "
                                  'is not supported')
        if index_pos == 0:
            problem = self._fail(pos, 'the bag is not indexed (index_pos = 0; an interrupted recording?)')
        elif chunk_count == 0:
            return
        elif index_pos >= self.size:
            problem = self._fail(index_pos, f'the bag index should start at byte {index_pos} but the file '
                                            f'has {self.size} bytes (truncated?)')
        else:
            problem = None
            pos = index_pos
            try:
                for _ in range(conn_count):
                    pos = self._read_connection(pos)
                for _ in range(chunk_count):
                    pos = self._read_chunk_info(pos)
            except FormatError as err:
                problem = err
        if problem is not None:
            if not self.salvage:
                raise FormatError(f'{problem}; the chunks before the damage can be recovered: read the bag '
                                  'leniently (--lenient), as rosbag reindex would', path=str(self.path),
                                  offset=problem.offset) from None
            self._salvage(first, problem)
        self.chunks.sort(key=lambda c: c.pos)
        counts: dict[int, int] = {}
        for ci in self.chunks:
            for cid, n in ci.counts.items():
                counts[cid] = counts.get(cid, 0) + n
        known = {c.id for c in self.connections}
        for ci in self.chunks:
            for cid in ci.counts:
                if cid not in known:
                    raise self._fail(ci.pos, f'chunk info names connection {cid}, which the bag '
                                             'does not define')
        for c in self.connections:
            c.msgcount = counts.get(c.id, 0)

    def _read_connection(self, pos: int) -> int:
        fields, dpos, dl = self._record(pos, 'connection')
        self._op(fields, pos, OP_CONN, 'connection')
        data = self._read_at(dpos, dl, 'connection data')
        self.connections.append(self._connection(fields, data, pos, dpos))
        return dpos + dl

    def _connection(self, fields: dict, data, pos: int, dpos: int) -> BagConnection:
        """A connection record's header ``fields`` and ``data``; ``pos`` / ``dpos`` locate them."""
        where = f'{self.path}: byte {pos}: connection'
        cid = _u(fields, 'conn', _U32, where)
        d = parse_header(data, 0, len(data), lambda q: f'{self.path}: byte {dpos + q}: connection data')
        topic = fields.get('topic', d.get('topic', b'')).decode('utf-8', 'replace')
        typ = d.get('type', b'').decode('utf-8', 'replace')
        if not topic or '/' not in typ:
            raise self._fail(pos, f'connection {cid} without a topic or message type')
        lat = d.get('latching', b'').decode('ascii', 'replace').strip()
        return BagConnection(cid, _normalize_topic(topic), normalize_msgtype(typ),
                             d.get('md5sum', b'').decode('ascii', 'replace'),
                             d.get('message_definition', b'').decode('utf-8', 'replace'),
                             latching=int(lat) if lat.isdigit() else None)

    # -- salvage ----------------------------------------------------------------------------
    def _salvage(self, pos: int, problem: FormatError) -> None:
        """Rebuild the index by one linear pass over the records from ``pos`` (what ``rosbag
        reindex`` does): every readable chunk's connection and message records give the
        connections and a ``ChunkInfo``. The pass stops at the first record that cannot be read
        (the usual end of a bag cut off mid-recording: a chunk that runs past the end of the file);
        a chunk whose record is whole but whose data cannot be decompressed is passed over.
        ``salvaged`` says what was found and where the damage starts (``salvage_offset``)."""
        self.connections, self.chunks = [], []
        conns: dict[int, BagConnection] = {}
        bad_chunks: list[int] = []
        damage = None
        while pos < self.size:
            try:
                fields, dpos, dl = self._record(pos, 'record')
            except FormatError as err:
                damage, damage_at = err, pos
                break
            op = fields.get('op')
            try:
                if op == bytes([OP_CHUNK]):
                    ci = ChunkInfo(pos, 0, 0, {})
                    found: dict[int, BagConnection] = {}
                    try:
                        data, _, _ = self._chunk_data(ci)
                        self._index_chunk(ci, data, found)
                    except FormatError:
                        bad_chunks.append(pos)      # whole record, bad contents: passed over
                    else:
                        for cid, c in found.items():
                            conns.setdefault(cid, c)
                        if ci.counts:
                            self.chunks.append(ci)
                elif op == bytes([OP_CONN]):
                    c = self._connection(fields, self._read_at(dpos, dl, 'connection data'), pos, dpos)
                    conns.setdefault(c.id, c)
                elif op not in (bytes([OP_INDEX]), bytes([OP_CHUNK_INFO])):
                    raise self._fail(pos, f'unexpected record (op {op!r}) between chunks')
            except FormatError as err:
                damage, damage_at = err, pos
                break
            pos = dpos + dl
        known = set(conns)
        self.chunks = [ci for ci in self.chunks if set(ci.counts) <= known]
        counts: dict[int, int] = {}
        for ci in self.chunks:
            for cid, n in ci.counts.items():
                counts[cid] = counts.get(cid, 0) + n
        self.connections = sorted(conns.values(), key=lambda c: c.id)
        for c in self.connections:
            c.msgcount = counts.get(c.id, 0)
        n_msgs = sum(counts.values())
        note = (f'{problem}: the index was rebuilt by a linear scan of the chunks, as rosbag reindex '
                f'would: {len(self.chunks)} chunks, {n_msgs} messages recovered')
        if bad_chunks:
            note += f'; {len(bad_chunks)} chunk(s) that cannot be decompressed passed over (first at byte {bad_chunks[0]})'
        if damage is not None:
            self.salvage_offset = damage_at
            note += (f'; the rest of the file, from the record at byte {damage_at}, is unreadable '
                     f'({str(damage).removeprefix(f"{self.path}: ")})')
        else:
            self.salvage_offset = problem.offset
        self.salvaged = note

    def _index_chunk(self, ci: ChunkInfo, data, conns: dict[int, BagConnection]) -> None:
        """Fill ``ci`` (time span, counts) and ``conns`` from a chunk's decompressed records."""
        n = len(data)
        pos = 0
        unpack = _U32.unpack_from
        t0, t1 = None, None
        counts = ci.counts

        def where(q: int) -> str:
            return f'{self.path}: chunk at byte {ci.pos}, byte {q} of its data'
        while pos < n:
            if pos + 4 > n:
                raise FormatError(f'{where(pos)}: record cut off at the end of the chunk', path=str(self.path),
                                  offset=ci.pos)
            hl = unpack(data, pos)[0]
            hend = pos + 4 + hl
            if hend + 4 > n:
                raise FormatError(f'{where(pos)}: record header of {hl} bytes runs past the chunk', path=str(self.path),
                                  offset=ci.pos)
            fields = parse_header(data, pos + 4, hend, where)
            dl = unpack(data, hend)[0]
            dstart = hend + 4
            if dl > n - dstart:
                raise FormatError(f'{where(pos)}: record data of {dl} bytes runs past the chunk', path=str(self.path),
                                  offset=ci.pos)
            op = fields.get('op')
            if op == b'\x02':
                cv, tv = fields.get('conn'), fields.get('time')
                if cv is None or len(cv) != 4 or tv is None or len(tv) != 8:
                    raise FormatError(f"{where(pos)}: message record without a valid 'conn' / 'time'",
                                      path=str(self.path), offset=ci.pos)
                cid = unpack(cv, 0)[0]
                sec, ns = _TIME.unpack(tv)
                t = sec * 1_000_000_000 + ns
                t0 = t if t0 is None or t < t0 else t0
                t1 = t if t1 is None or t > t1 else t1
                counts[cid] = counts.get(cid, 0) + 1
            elif op == b'\x07':
                c = self._connection(fields, bytes(data[dstart:dstart + dl]), ci.pos, ci.pos)
                conns.setdefault(c.id, c)
            pos = dstart + dl
        ci.start_time, ci.end_time = (t0 or 0), (t1 or 0)

    def _read_chunk_info(self, pos: int) -> int:
        fields, dpos, dl = self._record(pos, 'chunk info')
        self._op(fields, pos, OP_CHUNK_INFO, 'chunk info')
        where = f'{self.path}: byte {pos}: chunk info'
        ver = _u(fields, 'ver', _U32, where)
        if ver != 1:
            raise self._fail(pos, f'chunk info version {ver} is not supported')
        cpos = _u(fields, 'chunk_pos', _U64, where)
        count = _u(fields, 'count', _U32, where)
        if dl != 8 * count:
            raise self._fail(dpos, f'chunk info data of {dl} bytes for {count} connections')
        if cpos >= self.size:
            raise self._fail(pos, f'chunk info points at byte {cpos}, past the end of the file '
                                  f'({self.size} bytes)')
        raw = np.frombuffer(self._read_at(dpos, dl, 'chunk info data'), '<u4').reshape(count, 2)
        start = _time(fields, 'start_time', where) if count else 0
        end = _time(fields, 'end_time', where) if count else 0
        self.chunks.append(ChunkInfo(cpos, start, end, {int(a): int(b) for a, b in raw}))
        return dpos + dl

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    # -- summary ----------------------------------------------------------------------------
    @property
    def start_time(self) -> int:
        s = [c.start_time for c in self.chunks if c.counts]
        if not s:
            raise ValueError('empty bag')
        return min(s)

    @property
    def end_time(self) -> int:
        """ns after the last message (rosbags' convention: end + 1)."""
        s = [c.end_time for c in self.chunks if c.counts]
        if not s:
            raise ValueError('empty bag')
        return max(s) + 1

    # -- chunks -----------------------------------------------------------------------------
    def _chunk_raw(self, ci: ChunkInfo) -> tuple:
        """(decompressor, compression name, size, compressed bytes, data offset, data length)
        of the chunk at ``ci`` (read from the file; FormatError as ``_chunk_data``)."""
        fields, dpos, dl = self._record(ci.pos, 'chunk')
        self._op(fields, ci.pos, OP_CHUNK, 'chunk')
        comp = fields.get('compression', b'').decode('ascii', 'replace')
        dec = _decompressor(comp)
        if dec is None:
            raise self._fail(ci.pos, f"chunk compression '{comp}' is not supported (none, bz2, lz4)")
        size = _u(fields, 'size', _U32, f'{self.path}: byte {ci.pos}: chunk')
        raw = self._read_at(dpos, dl, f'chunk ({comp})')
        return dec, comp, size, raw, dpos, dl

    def _chunk_data(self, ci: ChunkInfo, decompressed=None) -> tuple[bytes, int, int]:
        """(decompressed chunk data, file offset of the chunk's data, index records' offset).

        ``decompressed``: (``_chunk_raw``'s tuple, data or None, exception or None) when the
        decompression already ran (``_Prefetch``); the same checks and errors follow."""
        if decompressed is None:
            dec, comp, size, raw, dpos, dl = self._chunk_raw(ci)
            try:
                data, failed = dec(raw), None
            except Exception as err:    # library boundary: bz2 / lz4 errors
                data, failed = None, err
        else:
            (dec, comp, size, raw, dpos, dl), data, failed = decompressed
        if failed is not None:
            raise self._fail(dpos, f'chunk at byte {ci.pos}: {comp} data cannot be decompressed '
                                   f'({type(failed).__name__}: {failed})') from failed
        if len(data) != size:
            raise self._fail(dpos, f'chunk at byte {ci.pos}: decompressed to {len(data)} bytes, its header '
                                   f'says {size}')
        return data, dpos, dpos + dl

    def _chunk_messages(self, ci: ChunkInfo, want: dict, decompressed=None) -> list[tuple]:
        """(time ns, chunk pos, offset, want[connection id], data) of the wanted messages in one
        chunk (``decompressed``: see ``_chunk_data``)."""
        data, dpos, _ = self._chunk_data(ci, decompressed)
        n = len(data)
        out = []
        pos = 0
        unpack = _U32.unpack_from
        path = self.path

        def where(q: int) -> str:
            return f'{path}: chunk at byte {ci.pos}, byte {q} of its data'

        while pos < n:
            if pos + 4 > n:
                raise FormatError(f'{where(pos)}: record cut off at the end of the chunk', path=str(path),
                                  offset=ci.pos)
            hl = unpack(data, pos)[0]
            hend = pos + 4 + hl
            if hend + 4 > n:
                raise FormatError(f'{where(pos)}: record header of {hl} bytes runs past the chunk '
                                  f'({n} bytes)', path=str(path), offset=ci.pos)
            fields = parse_header(data, pos + 4, hend, where)
            dl = unpack(data, hend)[0]
            dstart = hend + 4
            if dl > n - dstart:
                raise FormatError(f'{where(pos)}: record data of {dl} bytes runs past the chunk '
                                  f'({n} bytes)', path=str(path), offset=ci.pos)
            op = fields.get('op')
            if op == b'\x02':
                cv = fields.get('conn')
                tv = fields.get('time')
                if cv is None or len(cv) != 4 or tv is None or len(tv) != 8:
                    raise FormatError(f"{where(pos)}: message record without a valid 'conn' / 'time'",
                                      path=str(path), offset=ci.pos)
                cid = unpack(cv, 0)[0]
                conn = want.get(cid)
                if conn is not None:
                    s, ns = _TIME.unpack(tv)
                    out.append((s * 1_000_000_000 + ns, ci.pos, pos, conn, data[dstart:dstart + dl]))
            elif op != b'\x07':
                raise FormatError(f'{where(pos)}: unexpected record (op {op!r}) inside a chunk',
                                  path=str(path), offset=ci.pos)
            pos = dstart + dl
        out.sort()
        return out

    def messages(self, connections=()):
        """(connection, log time ns, raw bytes) of the given connections (all if empty), in
        log-time order (module docstring); raises FormatError at the first unreadable chunk."""
        conns = list(connections) or self.connections
        by_id = {c.id: c for c in conns}
        for cid, t, raw in self.messages_ids(conns):
            yield by_id[cid], t, raw

    def messages_ids(self, connections=(), on_error=None, located: bool = False):
        """``messages`` with the connection id in place of the connection; ``on_error(err)`` is
        called with the FormatError of an unreadable chunk, which is then skipped (lenient reading).
        ``located``: items are (id, time, raw, chunk byte offset, record offset in the chunk's
        data), for per-message error locations (``chunk_location``)."""
        conns = list(connections) or self.connections
        want = {c.id: c.id for c in conns}
        todo = sorted((ci for ci in self.chunks if any(cid in want for cid in ci.counts)),
                      key=lambda c: (c.start_time, c.pos))
        if PREFETCH and len(todo) > 1 and _two_cpus():
            pre = _Prefetch(self, todo)
            load = lambda ci: self._chunk_messages(ci, want, pre.take(ci))      # noqa: E731
        else:
            load = lambda ci: self._chunk_messages(ci, want)                    # noqa: E731
        return merge_chunks(todo, load, lambda ci: ci.start_time, on_error, located)

    @staticmethod
    def chunk_location(item: tuple) -> str:
        """Where a located message (``messages_ids(..., located=True)`` item) sits in the bag."""
        return f'chunk at byte {item[3]}, record at byte {item[4]} of its data' if len(item) > 4 else ''


    # -- deserialisation --------------------------------------------------------------------
    def deserialize(self, raw, msgtype: str):
        """rosbags' ROS 1 deserialiser, with the types of the bag's own message definitions."""
        if self._store is None:
            from rosbags.typesys import Stores, get_types_from_msg, get_typestore
            store = get_typestore(Stores.EMPTY)
            types = {}
            for c in self.connections:
                if c.msgdef_text:
                    types.update(get_types_from_msg(c.msgdef_text, c.msgtype))
            if not types:
                from .rosbag_log import typestore
                store = typestore(1)
            else:
                store.register(types)
            self._store = store
        return self._store.deserialize_ros1(bytes(raw), msgtype)

    # -- file-order statistics --------------------------------------------------------------
    def file_order_stats(self, conn_ids: set[int]) -> tuple[int, int]:
        """(backward pairs in file order, messages delivered earlier than their file position) of
        the given connections, from the index records that follow each chunk."""
        times, keys = [], []
        for ci in self.chunks:
            if not any(c in conn_ids for c in ci.counts):
                continue
            fields, dpos, dl = self._record(ci.pos, 'chunk')
            pos = dpos + dl
            for _ in range(len(ci.counts)):
                f, ip, il = self._record(pos, 'index data')
                self._op(f, pos, OP_INDEX, 'index data')
                cid = _u(f, 'conn', _U32, f'{self.path}: byte {pos}: index data')
                if cid in conn_ids and il % 12 == 0:
                    e = np.frombuffer(self._read_at(ip, il, 'index data'), '<u4').reshape(-1, 3)
                    times.append(e[:, 0].astype(np.int64) * 1_000_000_000 + e[:, 1])
                    keys.append(ci.pos * (1 << 32) + e[:, 2].astype(np.int64))
                pos = ip + il
        if not times:
            return 0, 0
        t = np.concatenate(times)
        key = np.concatenate(keys)
        file_order = np.argsort(key, kind='stable')
        back = int((np.diff(t[file_order]) < 0).sum())
        tord = np.lexsort((key, t))          # rosbags' delivery order: time, chunk, offset
        k = key[tord]
        moved = int((k < np.maximum.accumulate(k)).sum())
        return back, moved


def _normalize_topic(name: str) -> str:
    """rosbags' topic normalisation: one leading '/' kept, repeated '/' collapsed."""
    return ('/' if name.startswith('/') else '') + '/'.join(x for x in name.split('/') if x)


def is_ros1_bag(path: Path) -> bool:
    try:
        with open(path, 'rb') as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False
