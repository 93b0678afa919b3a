"""Vectorised decoding of a batch of ROS messages (the fast path of both ROS readers).

Readers collect up to ``BATCH`` raw messages, then decode each topic's share at once: when every
message of a topic in the batch has the same byte length and the same string lengths (the normal
case: fixed frame names, fixed beam count), the fixed layout of ``nav_msgs/Odometry`` /
``sensor_msgs/LaserScan`` is read with one ``np.frombuffer`` over the joined bytes (ROS 1 or
little-endian CDR) and validated with array operations. Anything else -- different lengths, a
non-finite pose, a negative or NaN range, big-endian CDR, TF messages -- goes message by message
through ``ros_messages`` / ``RosConverter``, which give the located error messages. Records come
out in the order the messages arrived, exactly as the per-message path would give them.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from itertools import islice, repeat

import numpy as np

from .common import make_odometries, make_scans, sources_at_messages
from .ros_messages import _ODOM_TAIL, _align

BATCH = 1024
_TWO_PI = 2.0 * math.pi


def raw_batches(src: Iterator[tuple], where_of: Callable[[tuple | None], str],
                on_error: Callable[[Exception, str], None]) -> Iterator[list[tuple]]:
    """Lists of up to ``BATCH`` raw messages (channel id, log time ns, bytes) from ``src``.

    When reading fails (a truncated chunk, a bad CRC, ...), the messages read before the failure
    still come out as a last batch; then ``on_error(err, where)`` is called, ``where`` naming the
    last message read (``where_of(None)`` before the first), and the stream ends.
    """
    buf: list[tuple] = []
    last = None
    while True:
        try:
            buf.extend(islice(src, BATCH))           # items read before a failure stay in buf
        except Exception as err:                      # library / container boundary
            if buf:
                last = buf[-1]
            yield buf
            on_error(err, where_of(last))
            return
        if not buf:
            return
        last = buf[-1]
        yield buf
        buf = []


def items_until_error(src: Iterator[tuple], where_of: Callable[[tuple | None], str],
                      on_error: Callable[[Exception, str], None]) -> Iterator[tuple]:
    """The items of ``src`` until reading fails; then ``on_error(err, where_of(last item or
    None))`` and the stream ends (``raw_batches`` one item at a time)."""
    last = None
    while True:
        try:
            item = next(src)
        except StopIteration:
            return
        except Exception as err:                      # library / container boundary
            on_error(err, where_of(last))
            return
        last = item
        yield item


def _u32col(arr: np.ndarray, off: int) -> np.ndarray:
    return arr[:, off:off + 4].copy().view('<u4').ravel()


def _same(col: np.ndarray) -> bool:
    return bool((col == col[0]).all())


def odometry_layout(arr: np.ndarray, cdr: bool):
    """(stamps (k,), x, y, qx, qy, qz, qw, child bytes) for k equal-length Odometry messages, or None."""
    k, L = arr.shape
    if L < 24:
        return None
    if cdr and not ((arr[:, 0] == 0).all() and (arr[:, 1] == 1).all()):
        return None
    n1 = _u32col(arr, 12)
    if not _same(n1):
        return None
    n1 = int(n1[0])
    p2 = _align(16 + n1, 4) if cdr else 16 + n1
    if p2 + 4 > L:
        return None
    n2 = _u32col(arr, p2)
    if not _same(n2):
        return None
    n2 = int(n2[0])
    end = p2 + 4 + n2
    off = _align(end, 8) if cdr else end
    if off + _ODOM_TAIL != L:
        return None
    child = arr[0, p2 + 4:end]
    if n2 and not (arr[:, p2 + 4:end] == child).all():
        return None
    t = arr[:, 4:12].copy()
    sec = t[:, :4].copy().view('<i4' if cdr else '<u4').ravel().astype(np.float64)
    nsec = t[:, 4:].copy().view('<u4').ravel().astype(np.float64)
    v = arr[:, off:off + 56].copy().view('<f8').reshape(k, 7)
    child_s = bytes(child[:-1] if cdr and n2 else child).decode('utf-8', 'replace')
    return sec + nsec * 1e-9, v, child_s


def scan_layout(arr: np.ndarray, cdr: bool):
    """Fields of k equal-length LaserScan messages with equal frame and beam counts, or None."""
    k, L = arr.shape
    if L < 24:
        return None
    if cdr and not ((arr[:, 0] == 0).all() and (arr[:, 1] == 1).all()):
        return None
    n1 = _u32col(arr, 12)
    if not _same(n1):
        return None
    n1 = int(n1[0])
    pos = _align(16 + n1, 4) if cdr else 16 + n1
    if pos + 36 > L:
        return None
    frame = arr[0, 16:16 + n1]
    if n1 and not (arr[:, 16:16 + n1] == frame).all():
        return None
    n = _u32col(arr, pos + 28)
    if not _same(n):
        return None
    n = int(n[0])
    rpos = pos + 32
    mpos = rpos + 4 * n
    if mpos + 4 > L:
        return None
    m = _u32col(arr, mpos)
    if not _same(m):
        return None
    m = int(m[0])
    end = mpos + 4 + 4 * m
    if not (end == L or (cdr and end <= L <= end + 3)):
        return None
    t = arr[:, 4:12].copy()
    sec = t[:, :4].copy().view('<i4' if cdr else '<u4').ravel().astype(np.float64)
    nsec = t[:, 4:].copy().view('<u4').ravel().astype(np.float64)
    f7 = arr[:, pos:pos + 28].copy().view('<f4').reshape(k, 7).astype(np.float64)
    ranges = arr[:, rpos:mpos].view('<f4')     # (k, n) strided, maybe unaligned: no copy (rows are
    intens = arr[:, mpos + 4:end].view('<f4') if m else None     # converted one by one by the caller)
    frame_s = bytes(frame[:-1] if cdr and n1 else frame).decode('utf-8', 'replace')
    return sec + nsec * 1e-9, frame_s, f7, ranges, intens


def _stack(raws: list[bytes]) -> np.ndarray | None:
    L = len(raws[0])
    for r in raws:
        if len(r) != L:
            return None
    return np.frombuffer(b''.join(raws), np.uint8).reshape(len(raws), L)


def convert_batch(conv, buf: list[tuple], decoders: dict, index: dict, skips, path: str,
                  locate: Callable[[tuple], str] | None = None) -> list:
    """Records of the raw messages ``buf`` [(channel id, log time ns, raw, ...)], in order.

    ``decoders[cid] = (kind, per-message decoder, topic, encoding)``; ``index[cid]`` is the running
    message index per channel (updated). ``locate(item)``: where a message sits in the container
    (e.g. 'chunk at byte N, record at byte M of its data'), added to the error of a bad message --
    items then carry the fields it reads after the first three.
    """
    from .errors import FormatError
    ids = [item[0] for item in buf]
    raws = [item[2] for item in buf]
    cids = set(ids)
    single = len(cids) == 1
    out: list = [None] * len(buf)       # record, or None (skipped / slow)
    slow = []
    for cid in cids:
        kind, _dec, topic, enc = decoders[cid]
        js = range(len(buf)) if single else [j for j, c in enumerate(ids) if c == cid]
        base = index[cid]
        index[cid] = base + len(js)
        recs = None
        if kind in ('odom', 'scan') and enc in ('ros1', 'cdr') and len(js) > 1:
            mine = raws if single else [raws[j] for j in js]
            arr = _stack(mine)
            if arr is not None:
                recs = (_odom_batch if kind == 'odom' else _scan_batch)(conv, arr, enc == 'cdr', base, topic)
        if recs is None:
            slow.extend((j, base + q) for q, j in enumerate(js))
        elif single:
            out = recs
        else:
            for j, rec in zip(js, recs):
                out[j] = rec
    if not slow:
        return out
    slow_idx = dict(slow)
    res = []
    try:
        for j, item in enumerate(buf):
            if j in slow_idx:
                cid, t, raw = item[:3]
                kind, dec, topic, _enc = decoders[cid]
                i = slow_idx[j]
                conv.where = (locate(item) or None) if locate is not None else None
                try:
                    fields = dec(raw)
                except Exception as err:    # generic deserialiser failed too
                    loc = f'; {conv.where}' if conv.where else ''
                    e = FormatError(f"{path}: topic '{topic}' message #{i} (t={t * 1e-9:.3f} s{loc}): "
                                    f'cannot decode {kind}: {type(err).__name__}: {err}', path=path)
                    skips.bad(e, f"{path}: topic '{topic}' message #{i}")
                    continue
                if kind == 'odom':
                    rec = conv.odometry(fields, topic, i)
                elif kind == 'scan':
                    rec = conv.scan(fields, topic, i)
                else:
                    res.extend(conv.tf_odometry(fields, topic, i))
                    continue
            else:
                rec = out[j]
            if rec is not None:
                res.append(rec)
    finally:
        conv.where = None
    return res


def _odom_batch(conv, arr, cdr, base, topic) -> list | None:
    """Odometry records of k equal-layout messages, or None (the per-message path decides)."""
    lay = odometry_layout(arr, cdr)
    if lay is None:
        return None
    stamps, v, child = lay
    x, y = v[:, 0], v[:, 1]
    qx, qy, qz, qw = v[:, 3], v[:, 4], v[:, 5], v[:, 6]
    with np.errstate(all='ignore'):      # corrupt quaternions: non-finite yaw, checked below
        yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        yaw = (yaw + math.pi) % _TWO_PI - math.pi
    poses = np.column_stack((x, y, yaw))
    if not (np.isfinite(poses).all() and np.isfinite(stamps).all()):
        return None             # the per-message path reports the bad one
    if conv.base_frame is None:
        conv.set_base_from_odometry(child)
    k = len(stamps)
    return make_odometries(stamps.tolist(), list(poses), sources_at_messages(conv.path, topic, base, k))


def _scan_batch(conv, arr, cdr, base, topic) -> list | None:
    """Scan records of k equal-layout messages, or None (the per-message path decides)."""
    lay = scan_layout(arr, cdr)
    if lay is None:
        return None
    stamps, frame, f7, ranges, intens = lay
    amin, amax, inc, rmin_, rmax_ = f7[:, 0], f7[:, 1], f7[:, 2], f7[:, 5], f7[:, 6]
    n = ranges.shape[1]
    with np.errstate(all='ignore'):
        ok = (np.isfinite(stamps) & np.isfinite(amin) & np.isfinite(amax) & np.isfinite(inc) & (inc != 0)
              & np.isfinite(rmin_) & np.isfinite(rmax_) & (rmax_ > 0))
        if n > 1:
            ok &= np.abs((amax - amin) / inc + 1.0 - n) <= 1.01
        ok &= ranges.min(axis=1) >= 0.0 if n else False      # NaN / negative: per message
    if n == 0 or not ok.all():
        return None
    cached = conv._frame_cache.get(frame)
    if cached is None:
        cached = conv._frame_cache[frame] = (conv.sensor_pose(frame), frame.lstrip('/') or 'laser')
        conv.scan_frames.add(frame)
    sensor, frame_name = cached
    k = len(stamps)
    rows = _rows64(ranges)
    irows = _rows64(intens) if intens is not None and intens.shape[1] == n else None
    return make_scans(stamps.tolist(), rows, _column(amin, k), _column(inc, k), _column(rmin_, k),
                      _column(rmax_, k), sensor, sources_at_messages(conv.path, topic, base, k), irows, frame_name)


ROW_BLOCK = 16


def _rows64(a: np.ndarray) -> list:
    """The rows of the (k, n) float32 view ``a`` as float64 arrays: views of float64 copies of
    ``ROW_BLOCK`` rows at a time. A kept scan pins its block (16 scans' ranges, 23 kB for 180
    beams), not the whole batch; one cast per block instead of one per row (a numpy array created
    per row costs ~2 us; on the Intel ROS 2 copy 194 -> 177 ms per read)."""
    f64 = np.float64
    k = a.shape[0]
    if k <= ROW_BLOCK:
        return list(a.astype(f64))
    rows: list = []
    ext = rows.extend
    for i in range(0, k, ROW_BLOCK):
        ext(a[i:i + ROW_BLOCK].astype(f64))
    return rows


def _column(v: np.ndarray, k: int):
    """A (k,) float column as Python floats: one shared float when every value is the same (the
    usual case: fixed angles and limits), else the list."""
    first = v[0]
    if (v == first).all():
        return repeat(float(first), k)
    return v.tolist()
