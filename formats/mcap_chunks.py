"""Fast message iteration over an indexed MCAP file: chunk by chunk, in log-time order.

``mcap``'s ``iter_messages`` builds a ``Message`` dataclass per message and merges through its
message queue; with the readers' batch decoding (``formats.ros_batch``) that was over half of the
MCAP reading time. Here the summary section ``mcap`` parsed (``Summary.chunk_indexes``) drives a
plain walk: only chunks indexing a wanted channel are read, each is decompressed once (zstd / lz4,
the modules ``mcap`` itself uses), its Message records are sliced out with ``struct`` (no per-message
objects beyond a tuple; the chunk CRC is checked when the writer stored one), and messages leave
in log-time order -- chunks are loaded in start-time
order and a message is released only when no unloaded chunk can start before it (ties: chunk
position, then offset in the chunk, i.e. file order). Memory is bounded by the chunks whose time
spans overlap.

Files without a summary or without chunk indexes (e.g. written unchunked) are left to ``mcap``'s
iterator. ``salvage_records`` walks a file without a usable summary record by record from the
start (the ROS 2 bag salvage of mcap storage files cut off mid-recording): the complete records
of a chunk cut off by the end of the file are kept (uncompressed, or what a zstd / lz4 stream
decompresses), then the damage is one located FormatError.
Errors name the chunk's byte offset in the file and the offset inside its decompressed records.
"""
from __future__ import annotations

import heapq
import struct
import zlib
from typing import Iterator

from .errors import FormatError

OP_MESSAGE = 0x05
OP_CHUNK = 0x06
_REC = struct.Struct('<BQ')               # opcode, record length
_MSG = struct.Struct('<HIQQ')             # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct('<QQQII')     # start, end, uncompressed size, crc, compression length


def usable(summary) -> bool:
    """True when the summary indexes every chunk (the fast path applies)."""
    return summary is not None and bool(summary.chunk_indexes)


def _decompress(comp: str, data: bytes, size: int):
    if comp == '':
        return data
    if comp == 'zstd':
        import zstandard
        return zstandard.decompress(data, size)
    if comp == 'lz4':
        import lz4.frame
        return lz4.frame.decompress(data)
    return None


def _chunk_messages(f, path: str, ci, want: dict) -> list[tuple]:
    """(log time, chunk offset, record offset, want[channel id], data) of the wanted messages of a
    chunk, sorted."""
    pos = ci.chunk_start_offset
    f.seek(pos)
    raw = f.read(ci.chunk_length)
    if len(raw) != ci.chunk_length or len(raw) < 9 + _CHUNK_HEAD.size:
        raise FormatError(f'{path}: chunk at byte {pos}: its {ci.chunk_length} bytes are cut off at the end of the '
                          f'file (truncated?)', path=path, offset=pos)
    op, ln = _REC.unpack_from(raw, 0)
    if op != OP_CHUNK or 9 + ln > len(raw):
        raise FormatError(f'{path}: chunk at byte {pos}: the chunk index points at a record of op {op:#04x} and '
                          f'{ln} bytes, not a chunk', path=path, offset=pos)
    _s, _e, usize, crc, clen = _CHUNK_HEAD.unpack_from(raw, 9)
    q = 9 + _CHUNK_HEAD.size
    comp = raw[q:q + clen].decode('utf-8', 'replace')
    q += clen
    if q + 8 > 9 + ln:
        raise FormatError(f'{path}: chunk at byte {pos}: its header runs past the chunk', path=path, offset=pos)
    dlen = struct.unpack_from('<Q', raw, q)[0]
    q += 8
    if q + dlen > 9 + ln:
        raise FormatError(f'{path}: chunk at byte {pos}: its records ({dlen} bytes) run past the chunk',
                          path=path, offset=pos)
    try:
        data = _decompress(comp, raw[q:q + dlen], usize)
    except Exception as err:    # library boundary: zstandard / lz4 errors
        raise FormatError(f'{path}: byte {pos + q}: chunk at byte {pos}: {comp} data cannot be decompressed '
                          f'({type(err).__name__}: {err})', path=path, offset=pos + q) from err
    if data is None:
        raise FormatError(f"{path}: chunk at byte {pos}: compression '{comp}' is not supported (zstd, lz4, none)",
                          path=path, offset=pos)
    if crc and zlib.crc32(data) != crc:     # 0: the writer did not compute one
        raise FormatError(f'{path}: chunk at byte {pos}: decompressed data fails its CRC (corrupt chunk)', path=path,
                          offset=pos)
    n = len(data)
    out = []
    p = 0
    rec, msg = _REC.unpack_from, _MSG.unpack_from
    while p < n:
        if p + 9 > n:
            raise FormatError(f'{path}: chunk at byte {pos}, byte {p} of its records: record cut off',
                              path=path, offset=pos)
        op, ln = rec(data, p)
        end = p + 9 + ln
        if end > n:
            raise FormatError(f'{path}: chunk at byte {pos}, byte {p} of its records: record of {ln} bytes '
                              f'runs past the chunk ({n} bytes)', path=path, offset=pos)
        if op == OP_MESSAGE:
            if ln < _MSG.size:
                raise FormatError(f'{path}: chunk at byte {pos}, byte {p} of its records: message record '
                                  f'of {ln} bytes', path=path, offset=pos)
            cid, _seq, t, _pt = msg(data, p + 9)
            key = want.get(cid)
            if key is not None:
                out.append((t, pos, p, key, data[p + 9 + _MSG.size:end]))
        p = end
    out.sort()
    return out


def iter_messages(f, path: str, summary, channel_ids, on_error=None, located: bool = False) -> Iterator[tuple]:
    """(key, log time ns, payload) of the given channels in log-time order (module docstring).

    ``channel_ids``: a mapping channel id -> the key to yield (e.g. a connection id), or an
    iterable of channel ids (yielded as they are). ``on_error(err)``: called with the FormatError
    of an unreadable chunk, which is then skipped (lenient reading); without it the error is raised.
    ``located``: yield (key, time, payload, chunk byte offset, record offset in the chunk's
    records) instead, for per-message error locations (``chunk_location``)."""
    want = dict(channel_ids) if isinstance(channel_ids, dict) else {c: c for c in channel_ids}
    todo = sorted((ci for ci in summary.chunk_indexes
                   if not ci.message_index_offsets or any(c in want for c in ci.message_index_offsets)),
                  key=lambda c: (c.message_start_time, c.chunk_start_offset))
    return merge_chunks(todo, lambda ci: _chunk_messages(f, path, ci, want),
                        lambda ci: ci.message_start_time, on_error, located)


def chunk_location(item: tuple) -> str:
    """Where a located message (``iter_messages(..., located=True)`` item) sits in an MCAP file."""
    return f'chunk at byte {item[3]}, record at byte {item[4]} of its records' if len(item) > 4 else ''


def merge_chunks(todo: list, load, start_of, on_error=None, located: bool = False) -> Iterator[tuple]:
    """``_merge_chunks`` yielding (key, time, data) or, ``located``, (key, time, data, chunk pos,
    offset)."""
    it = _merge_chunks(todo, load, start_of, on_error)
    if located:
        return it
    return ((key, t, data) for key, t, data, _c, _o in it)


def _merge_chunks(todo: list, load, start_of, on_error=None) -> Iterator[tuple]:
    """Log-time merge of chunks sorted by start time: ``load(chunk)`` gives its messages sorted as
    (time, chunk pos, offset, key, data); yields (key, time, data, chunk pos, offset). A message leaves only when no
    unloaded chunk can start before it; a chunk that ends before the next one starts goes
    straight through (no heap), the common case of a file written in time order. A chunk whose
    ``load`` raises FormatError is skipped after ``on_error(err)`` when that is given."""
    if on_error is not None:
        raw_load = load

        def load(ci):
            try:
                return raw_load(ci)
            except FormatError as err:
                on_error(err)
                return []
    heap: list[tuple] = []
    push, pop = heapq.heappush, heapq.heappop
    i, n = 0, len(todo)
    while i < n or heap:
        if not heap:
            msgs = load(todo[i])
            i += 1
            if msgs and (i == n or start_of(todo[i]) > msgs[-1][0]):
                for t, c, o, key, data in msgs:
                    yield key, t, data, c, o
                continue
            for m in msgs:
                push(heap, m)
            continue
        while i < n and start_of(todo[i]) <= heap[0][0]:
            for m in load(todo[i]):
                push(heap, m)
            i += 1
        limit = start_of(todo[i]) if i < n else None
        while heap and (limit is None or heap[0][0] < limit):
            t, c, o, key, data = pop(heap)
            yield key, t, data, c, o


# -- salvage: a file without a usable summary, walked linearly ------------------------------------
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
SALVAGE_READ = 1 << 20


def _str_at(b: bytes, p: int) -> tuple[str, int]:
    n = _U32.unpack_from(b, p)[0]
    if p + 4 + n > len(b):
        raise struct.error('string runs past its record')
    return b[p + 4:p + 4 + n].decode('utf-8'), p + 4 + n


def _inner_records(b: bytes, p: int, end: int, base: int) -> Iterator[tuple]:
    """Schema / Channel / Message items of the records in ``b[p:end]`` (see ``salvage_records``);
    a record cut off at ``end`` ends the walk (the caller reports it)."""
    while p + 9 <= end:
        op, ln = _REC.unpack_from(b, p)
        q, stop = p + 9, p + 9 + ln
        if stop > end:
            return
        if op == OP_MESSAGE and ln >= _MSG.size:
            cid, _seq, t, _pt = _MSG.unpack_from(b, q)
            yield ('message', cid, t, b[q + _MSG.size:stop], base + p)
        elif op == OP_SCHEMA:
            sid = _U16.unpack_from(b, q)[0]
            name, _q = _str_at(b, q + 2)
            yield ('schema', sid, name)
        elif op == OP_CHANNEL:
            cid, sid = struct.unpack_from('<HH', b, q)
            topic, q2 = _str_at(b, q + 4)
            enc, _q = _str_at(b, q2)
            yield ('channel', cid, sid, topic, enc)
        p = stop


def salvage_records(f, path: str) -> Iterator[tuple]:
    """Walk an MCAP file record by record from the start, without its summary (salvage of a file
    cut off mid-recording). Yields ('schema', id, name), ('channel', id, schema id, topic,
    message encoding) and ('message', channel id, log time ns, payload, byte offset) in file order,
    chunks opened on the way (uncompressed, zstd or lz4; an uncompressed chunk cut off by the end
    of the file still gives its complete records). Ends at the footer / data end, or raises a
    FormatError naming the byte offset where the file stops making sense (the damage)."""
    f.seek(0)
    head = f.read(8)
    if head != b'\x89MCAP0\r\n':
        raise FormatError(f'{path}: offset 0: not an MCAP file (bad magic {head!r})', path=path, offset=0)
    import os
    size = os.fstat(f.fileno()).st_size
    pos = 8
    while True:
        if pos + 9 > size:
            raise FormatError(f'{path}: byte {pos}: the file ends inside a record header (truncated)',
                              path=path, offset=min(pos, size))
        f.seek(pos)
        h = f.read(9)
        if len(h) < 9:
            raise FormatError(f'{path}: byte {pos}: the file ends inside a record header (truncated)',
                              path=path, offset=pos)
        op, ln = _REC.unpack_from(h, 0)
        if op in (0x02, 0x0F):          # footer / data end: the data section is complete
            return
        if op == OP_CHUNK:
            body = f.read(min(ln, SALVAGE_READ * 256))
            try:
                yield from _salvage_chunk(body, ln, pos, path)
            except (struct.error, UnicodeDecodeError) as err:
                raise FormatError(f'{path}: chunk at byte {pos}: malformed ({err})', path=path, offset=pos) from err
        elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
            body = f.read(ln) if ln <= SALVAGE_READ * 256 else b''
            if len(body) < ln:
                raise FormatError(f'{path}: byte {pos}: a record of {ln} bytes is cut off by the end of the file '
                                  '(truncated)', path=path, offset=pos)
            try:
                yield from _inner_records(h + body, 0, 9 + ln, pos)
            except (struct.error, UnicodeDecodeError) as err:
                raise FormatError(f'{path}: byte {pos}: malformed record ({err})', path=path, offset=pos) from err
        elif op == 0 or op > 0x0F:
            raise FormatError(f'{path}: byte {pos}: not an MCAP record (op {op:#04x}): damaged data',
                              path=path, offset=pos)
        elif pos + 9 + ln > size:
            raise FormatError(f'{path}: byte {pos}: a record of {ln} bytes runs past the end of the file '
                              '(truncated or damaged)', path=path, offset=pos)
        pos += 9 + ln


def _salvage_chunk(body: bytes, ln: int, pos: int, path: str) -> Iterator[tuple]:
    """The records of one chunk (``salvage_records``); ``body`` may be cut off (``len < ln``)."""
    n = _CHUNK_HEAD.size
    if len(body) < n:
        raise FormatError(f'{path}: chunk at byte {pos}: cut off in its header (truncated)', path=path, offset=pos)
    _s, _e, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    q = n + clen
    if q + 8 > len(body):
        raise FormatError(f'{path}: chunk at byte {pos}: cut off in its header (truncated)', path=path, offset=pos)
    comp = body[n:q].decode('utf-8', 'replace')
    dlen = _U64.unpack_from(body, q)[0]
    q += 8
    cut = len(body) < ln or q + dlen > len(body)
    if comp == '':
        # uncompressed: the complete records before the cut are still good
        yield from _inner_records(body, q, min(q + dlen, len(body)), pos + 9)
        if cut:
            raise FormatError(f'{path}: chunk at byte {pos}: cut off by the end of the file after byte '
                              f'{pos + 9 + len(body)} (truncated; its complete records were read)', path=path,
                              offset=pos + 9 + len(body))
        return
    if cut:
        # compressed: what a streaming decompressor gives for the data present (zstd, lz4 frames
        # decompress incrementally), parsed up to its last complete record
        data = _decompress_prefix(comp, body[q:q + dlen])
        if data:
            yield from _inner_records(data, 0, len(data), pos)
        raise FormatError(f'{path}: chunk at byte {pos}: its {comp} data is cut off by the end of the file after '
                          f'byte {pos + 9 + len(body)} (truncated; ' + (f'the complete records of its first {len(data)} '
                          'decompressed bytes were read)' if data else 'nothing of it could be decompressed)'),
                          path=path, offset=pos + 9 + len(body))
    try:
        data = _decompress(comp, body[q:q + dlen], usize)
    except Exception as err:    # library boundary: zstandard / lz4 errors
        raise FormatError(f'{path}: chunk at byte {pos}: {comp} data cannot be decompressed ({type(err).__name__}: '
                          f'{err})', path=path, offset=pos) from err
    if data is None:
        raise FormatError(f"{path}: chunk at byte {pos}: compression '{comp}' is not supported", path=path,
                          offset=pos)
    if crc and zlib.crc32(data) != crc:
        raise FormatError(f'{path}: chunk at byte {pos}: decompressed data fails its CRC (corrupt chunk)', path=path,
                          offset=pos)
    yield from _inner_records(data, 0, len(data), pos)


def _decompress_prefix(comp: str, data: bytes) -> bytes:
    """Salvage: as much of a cut-off compressed chunk as decompresses (b'' when nothing does)."""
    try:
        if comp == 'zstd':
            import zstandard
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        if comp == 'lz4':
            import lz4.frame
            return lz4.frame.LZ4FrameDecompressor().decompress(data)
    except Exception:   # noqa: BLE001 - library boundary: damaged compressed data
        return b''
    return b''
