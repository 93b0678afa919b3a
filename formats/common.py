"""Pieces every reader shares: time ordering with a bounded heap, skip bookkeeping, the
library-exception boundary, atomic output paths.

Time-order policy (all formats): records are released in stamp order through a buffer that
holds ``reorder_window_s`` seconds of log (a heap; per batch a sort for the ROS readers). A record
that arrives late -- older than the newest record so far -- by at most the window is put back in
place and counted in ``LogMetadata.reordered``; late by more than the window it is a time
reversal: an error naming its line / message and the newest record, or, with ``lenient=True``,
skipped and located like any bad record. Memory stays bounded by the window, not the log length.
"""
from __future__ import annotations

import heapq
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from stsoslam_offline.types import OdometryPose, Scan, source_token_base

from .base import LogMetadata, Record, SkippedRecord
from .errors import FormatError

MAX_SKIPPED_KEPT = 20          # locations kept in LogMetadata.skipped; the total is counted
DEFAULT_REORDER_WINDOW_S = 1.0


class SkipLog:
    """Bad records skipped under ``lenient=True``: the first ``MAX_SKIPPED_KEPT`` and a total."""

    def __init__(self, lenient: bool) -> None:
        self.lenient = lenient
        self.first: list[SkippedRecord] = []
        self.total = 0

    def bad(self, err: FormatError, where: str) -> None:
        """Raise ``err`` (strict) or record it as skipped (lenient)."""
        if not self.lenient:
            raise err
        self.total += 1
        if len(self.first) < MAX_SKIPPED_KEPT:
            self.first.append(SkippedRecord(where=where, reason=str(err)))

    def fill(self, meta: LogMetadata) -> None:
        meta.skipped = list(self.first)
        meta.skipped_total = self.total


def where_of(rec: Record) -> str:
    return str(rec.source)


class TimeOrderer:
    """Bounded min-heap that restores stamp order within ``window_s`` (module docstring)."""

    def __init__(self, window_s: float, skips: SkipLog) -> None:
        if not window_s >= 0.0:
            raise ValueError('reorder window must be >= 0')
        self.window = float(window_s)
        self.skips = skips
        self.heap: list[tuple[float, int, Record]] = []
        self.counter = 0
        self.max_in = -math.inf
        self.last_out = -math.inf
        self.max_rec: Record | None = None
        self.reordered = 0

    def push(self, rec: Record) -> Iterator[Record]:
        s = rec.stamp
        if s < self.max_in - self.window:
            self.reversal(rec)
            return
        if s < self.max_in:
            self.reordered += 1
        else:
            self.max_in = s
            self.max_rec = rec
        heapq.heappush(self.heap, (s, self.counter, rec))
        self.counter += 1
        limit = self.max_in - self.window
        heap = self.heap
        while heap and heap[0][0] <= limit:
            out = heapq.heappop(heap)[2]
            self.last_out = out.stamp
            yield out

    def reversal(self, rec: Record) -> None:
        """Raise (strict) or record (lenient) a record late by more than the window."""
        s = rec.stamp
        newest = self.max_rec
        err = FormatError(
            f'{where_of(rec)}: timestamp {s:.6f} s goes back {self.max_in - s:.6f} s behind '
            f'{where_of(newest) if newest is not None else "an earlier record"} ({self.max_in:.6f} s), '
            f'more than the reorder window of {self.window:g} s (lenient=True skips such records)',
            path=rec.source.path, line=rec.source.line, offset=rec.source.offset)
        self.skips.bad(err, where_of(rec))

    def flush(self) -> Iterator[Record]:
        while self.heap:
            out = heapq.heappop(self.heap)[2]
            self.last_out = out.stamp
            yield out


def ordered(raw: Iterator[Record], orderer: TimeOrderer) -> Iterator[Record]:
    """Feed ``raw`` through ``orderer``; yields records in stamp order.

    Same logic as ``TimeOrderer.push`` inlined with local variables: this loop runs once per
    record of every log, and the generator-per-record of ``push`` costs ~20 % of CARMEN parsing.
    """
    heap = orderer.heap
    push, pop = heapq.heappush, heapq.heappop
    window = orderer.window
    counter = orderer.counter
    max_in = orderer.max_in
    reordered = 0
    try:
        for rec in raw:
            s = rec.stamp
            if s < max_in:
                if s < max_in - window:
                    orderer.max_in = max_in
                    orderer.reversal(rec)
                    continue
                reordered += 1
            else:
                max_in = s
                orderer.max_rec = rec
            push(heap, (s, counter, rec))
            counter += 1
            limit = max_in - window
            while heap[0][0] <= limit:
                yield pop(heap)[2]
                if not heap:
                    break
        yield from orderer.flush()
    finally:
        orderer.counter, orderer.max_in = counter, max_in
        orderer.reordered += reordered


def ordered_batches(batches: Iterator[list[Record]], orderer: TimeOrderer) -> Iterator[Record]:
    """``ordered`` for readers that decode in batches (the ROS readers): the same policy, with the
    release step once per batch -- held records plus the new batch are sorted (stable: equal stamps
    keep arrival order; Timsort is near-linear on almost sorted input) and everything at or before
    ``newest - window`` is released. Cheaper than a heap push and pop per record, which matters
    against the fast raw iteration of sqlite3 / MCAP storage."""
    from bisect import bisect_right
    from operator import attrgetter
    stamp_of = attrgetter('stamp')
    window = orderer.window
    held: list[Record] = [r for _s, _c, r in sorted(orderer.heap)]
    orderer.heap.clear()
    max_in = orderer.max_in
    reordered = 0
    try:
        for batch in batches:
            keep = []
            for rec in batch:
                s = rec.stamp
                if s < max_in:
                    if s < max_in - window:
                        orderer.max_in = max_in
                        orderer.reversal(rec)
                        continue
                    reordered += 1
                else:
                    max_in = s
                    orderer.max_rec = rec
                keep.append(rec)
            if not keep:
                continue
            held.extend(keep)
            held.sort(key=stamp_of)
            cut = bisect_right([r.stamp for r in held], max_in - window)
            if cut:
                out = held[:cut]
                del held[:cut]
                yield from out
        out, held = held, []
        yield from out
    finally:
        orderer.max_in = max_in
        orderer.reordered += reordered


def check_scan_values(scan: Scan, allow_nonfinite: bool, skips: SkipLog) -> bool:
    """Validate a decoded scan; returns False (after recording) when it must be skipped.

    Ranges must be >= 0; NaN/inf are allowed only where the format defines them (ROS, REP 117).
    """
    r = scan.ranges
    msg = None
    if r.shape[0] == 0:
        msg = 'scan has 0 ranges'
    elif not (math.isfinite(scan.stamp) and math.isfinite(scan.angle_min)
              and math.isfinite(scan.angle_increment)):
        msg = (f'stamp or angles not finite (stamp={scan.stamp}, angle_min={scan.angle_min}, '
               f'angle_increment={scan.angle_increment})')
    else:
        lo = r.min()
        if not lo >= 0.0:        # NaN or negative somewhere (min propagates NaN)
            fin = np.isfinite(r)
            if not allow_nonfinite and not fin.all():
                k = int(np.flatnonzero(~fin)[0])
                msg = f'range #{k} is {r[k]} (ranges must be finite)'
            else:
                neg = np.flatnonzero(np.where(fin, r, 0.0) < 0)
                if neg.size:
                    k = int(neg[0])
                    msg = f'range #{k} is negative ({r[k]} m)'
        elif not allow_nonfinite and r.max() == math.inf:
            k = int(np.flatnonzero(np.isinf(r))[0])
            msg = f'range #{k} is {r[k]} (ranges must be finite)'
    if msg is None:
        return True
    err = FormatError(f'{scan.source}: {msg}', path=scan.source.path, line=scan.source.line,
                      offset=scan.source.offset)
    skips.bad(err, str(scan.source))
    return False


class ReaderBase:
    """Context-manager plumbing and the scans()/odometry() views over ``records()``."""

    format_name = ''

    def __init__(self, path: str | os.PathLike, *, lenient: bool = False,
                 reorder_window_s: float = DEFAULT_REORDER_WINDOW_S) -> None:
        self.path = Path(path)
        self.lenient = bool(lenient)
        self.reorder_window_s = float(reorder_window_s)
        self.skips = SkipLog(self.lenient)
        self.reordered = 0
        self._open = False

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def records(self) -> Iterator[Record]:
        raise NotImplementedError

    def scans(self) -> Iterator[Scan]:
        for rec in self.records():
            if isinstance(rec, Scan):
                yield rec

    def odometry(self) -> Iterator[OdometryPose]:
        for rec in self.records():
            if isinstance(rec, OdometryPose):
                yield rec

    def _new_skips(self) -> SkipLog:
        self.skips = SkipLog(self.lenient)
        return self.skips

    def _base_metadata(self) -> LogMetadata:
        meta = LogMetadata(path=str(self.path), format=self.format_name)
        meta.size_bytes = path_size(self.path)
        meta.reordered = self.reordered
        self.skips.fill(meta)
        return meta


def path_size(path: Path) -> int:
    try:
        if path.is_dir():
            return sum(p.stat().st_size for p in path.rglob('*') if p.is_file())
        return path.stat().st_size
    except OSError:
        return 0


def wrap_library_errors(path: Path, what: str, fn: Callable[[], object]) -> object:
    """Call ``fn``; any library exception becomes one FormatError naming the file."""
    try:
        return fn()
    except FormatError:
        raise
    except Exception as err:  # library boundary: rosbags/mcap raise many types
        raise FormatError(f'{path}: {what}: {type(err).__name__}: {err}', path=str(path)) from err


class AtomicTarget:
    """A temporary sibling of ``final`` (file or directory) renamed into place on commit.

    A directory target (a ROS 2 bag) is built as ``.<name>.XXXX.tmp/<name>``: rosbags names
    the storage file after its folder, so the folder must already carry its final name for
    ``<name>.mcap`` / ``<name>.db3`` and ``metadata.yaml`` to be right once moved into place.
    """

    def __init__(self, final: str | os.PathLike, is_dir: bool = False, suffix: str = '') -> None:
        self.final = Path(final)
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.is_dir = is_dir
        self._holder: Path | None = None
        if is_dir:
            self._holder = Path(tempfile.mkdtemp(prefix=f'.{self.final.name}.', suffix='.tmp',
                                                 dir=self.final.parent))
            self.tmp = self._holder / self.final.name      # absent: rosbags creates it
            return
        fd, tmp = tempfile.mkstemp(prefix=f'.{self.final.name}.', suffix='.tmp' + suffix,
                                   dir=self.final.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        # writers that create the target themselves (rosbags) need it absent
        os.unlink(self.tmp)

    def commit(self) -> None:
        if self.is_dir and self.final.is_dir():
            shutil.rmtree(self.final)
        os.replace(self.tmp, self.final)
        if self._holder is not None:
            shutil.rmtree(self._holder, ignore_errors=True)

    def abort(self) -> None:
        if self._holder is not None:
            shutil.rmtree(self._holder, ignore_errors=True)
        elif self.tmp.is_dir():
            shutil.rmtree(self.tmp, ignore_errors=True)
        elif self.tmp.exists():
            self.tmp.unlink()


def _field_names(cls) -> tuple[str, ...]:
    """Fast record constructors below set every slot of a frozen dataclass directly: its generated
    ``__init__`` goes through ``object.__setattr__`` per field (~2 us per record, a third of the
    per-line cost of CARMEN parsing). If ``types.py`` gains a field, they fall back to the class."""
    import dataclasses
    return tuple(f.name for f in dataclasses.fields(cls))


def _source_line_factory():
    from stsoslam_offline.types import SourceRef
    d = SourceRef.__dict__
    sp, sl, st, si, so = (d[n].__set__ for n in ('path', 'line', 'topic', 'index', 'offset'))
    new = object.__new__
    if _field_names(SourceRef) != ('path', 'line', 'topic', 'index', 'offset'):
        return lambda path, line: SourceRef(path, line=line)     # types changed: the safe way

    def source_at_line(path: str, line: int) -> SourceRef:
        obj = new(SourceRef)
        sp(obj, path)
        sl(obj, line)
        st(obj, None)
        si(obj, None)
        so(obj, None)
        return obj
    return source_at_line


def _odom_factory():
    from stsoslam_offline.types import OdometryPose, slot_setter
    s0, s1, s2, s3 = (slot_setter(OdometryPose, n) for n in ('stamp', 'pose', 'source', 'logger_stamp'))
    new = object.__new__
    if _field_names(OdometryPose) != ('stamp', 'pose', 'source', 'logger_stamp'):
        return OdometryPose

    def make_odometry(stamp, pose, source, logger_stamp) -> OdometryPose:
        obj = new(OdometryPose)
        s0(obj, stamp)
        s1(obj, pose)
        s2(obj, source)
        s3(obj, logger_stamp)
        return obj
    return make_odometry


def _scan_factory():
    from stsoslam_offline.types import Scan, slot_setter
    names = ('stamp', 'ranges', 'angle_min', 'angle_increment', 'range_min', 'range_max',
             'sensor_pose', 'source', 'intensities', 'logger_stamp', 'frame_id')
    if _field_names(Scan) != names:
        return lambda *a: Scan(*a)
    setters = tuple(slot_setter(Scan, n) for n in names)
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10 = setters
    new = object.__new__

    def make_scan(stamp, ranges, angle_min, angle_increment, range_min, range_max, sensor_pose,
                  source, intensities, logger_stamp, frame_id) -> Scan:
        obj = new(Scan)
        s0(obj, stamp)
        s1(obj, ranges)
        s2(obj, angle_min)
        s3(obj, angle_increment)
        s4(obj, range_min)
        s5(obj, range_max)
        s6(obj, sensor_pose)
        s7(obj, source)
        s8(obj, intensities)
        s9(obj, logger_stamp)
        s10(obj, frame_id)
        return obj
    return make_scan


make_scan = _scan_factory()
def _source_msg_factory():
    from stsoslam_offline.types import SourceRef
    d = SourceRef.__dict__
    sp, sl, st, si, so = (d[n].__set__ for n in ('path', 'line', 'topic', 'index', 'offset'))
    new = object.__new__
    if _field_names(SourceRef) != ('path', 'line', 'topic', 'index', 'offset'):
        return lambda path, topic, index: SourceRef(path, topic=topic, index=index)

    def source_at_message(path: str, topic: str, index: int) -> SourceRef:
        obj = new(SourceRef)
        sp(obj, path)
        sl(obj, None)
        st(obj, topic)
        si(obj, index)
        so(obj, None)
        return obj
    return source_at_message


source_at_message = _source_msg_factory()
source_at_line = _source_line_factory()
make_odometry = _odom_factory()


def _batch_factory(cls, names: tuple[str, ...]):
    """Builds k instances of the slotted frozen dataclass ``cls`` column-wise: one ``map`` over
    each field's slot setter (C loops) instead of a Python call per record -- ~30 % cheaper per
    record than ``make_scan`` / ``make_odometry`` in a loop. None if the class's fields changed
    (callers then use the per-record constructors)."""
    from collections import deque
    from itertools import repeat
    from stsoslam_offline.types import slot_setter
    if _field_names(cls) != names:
        return None
    setters = tuple(slot_setter(cls, n) for n in names)
    new = object.__new__

    def build(k: int, columns) -> list:
        """``columns``: one iterable per field; ``SKIP`` for a field left unset (``_DefaultSlot``:
        the field's default, which the caller checked with ``types.slot_default``)."""
        objs = list(map(new, repeat(cls, k)))
        for setter, col in zip(setters, columns):
            if col is not SKIP:
                deque(map(setter, objs, col), 0)
        return objs
    return build


SKIP = object()     # a column _batch_factory's build leaves unset


def _skippable(cls, name: str, value) -> bool:
    """Whether build may leave field ``name`` unset for ``value`` (its default, kept lazily)."""
    from stsoslam_offline.types import slot_default
    ok, default = slot_default(cls, name)
    return ok and type(value) is type(default) and value == default


def sources_at_messages(path: str, topic: str, start: int, k: int) -> range:
    """The ``source`` column of k records, messages ``start .. start + k - 1`` of ``topic``: source
    tokens (``types.source_token_base``), which ``record.source`` reads as ``source_at_message(path,
    topic, start + q)``. Only for the record constructors here (the slot takes the token)."""
    b = source_token_base(path, topic) + start
    return range(b, b + k)


def source_token_at_line(path: str, line: int) -> int:
    """``source_at_line(path, line)`` as a source token, for the record constructors here."""
    return source_token_base(path, None) + line


def _odometries_factory():
    from itertools import repeat
    from stsoslam_offline.types import OdometryPose
    build = _batch_factory(OdometryPose, ('stamp', 'pose', 'source', 'logger_stamp'))
    if build is None:
        return lambda stamps, poses, sources: [make_odometry(s, p, src, None)
                                               for s, p, src in zip(stamps, poses, sources)]

    no_logger = _skippable(OdometryPose, 'logger_stamp', None)

    def make_odometries(stamps: list, poses, sources: list) -> list:
        """OdometryPose records (no logger stamp) from equal-length columns; ``poses`` yields (3,) rows."""
        k = len(stamps)
        return build(k, (stamps, poses, sources, SKIP if no_logger else repeat(None, k)))
    return make_odometries


def _scans_factory():
    from itertools import repeat
    from stsoslam_offline.types import Scan
    names = ('stamp', 'ranges', 'angle_min', 'angle_increment', 'range_min', 'range_max',
             'sensor_pose', 'source', 'intensities', 'logger_stamp', 'frame_id')
    build = _batch_factory(Scan, names)
    if build is None:
        def slow(stamps, ranges, angle_min, angle_increment, range_min, range_max, sensor_pose,
                 sources, intensities, frame_id):
            inten = [None] * len(stamps) if intensities is None else intensities
            return [make_scan(s, r, a, d, r0, r1, sensor_pose, src, i, None, frame_id)
                    for s, r, a, d, r0, r1, src, i in zip(stamps, ranges, angle_min, angle_increment,
                                                          range_min, range_max, sources, inten)]
        return slow

    no_inten = _skippable(Scan, 'intensities', None)
    no_logger = _skippable(Scan, 'logger_stamp', None)
    frames: dict = {}       # frame_id -> whether it is the default (left unset)

    def make_scans(stamps, ranges, angle_min, angle_increment, range_min, range_max, sensor_pose,
                   sources, intensities, frame_id) -> list:
        """Scan records (no logger stamp) from columns: lists of length k, except ``sensor_pose``,
        ``frame_id`` (one value for all) and ``intensities`` (a column, or None for all)."""
        k = len(stamps)
        dflt = frames.get(frame_id)
        if dflt is None:
            dflt = frames[frame_id] = _skippable(Scan, 'frame_id', frame_id)
        return build(k, (stamps, ranges, angle_min, angle_increment, range_min, range_max,
                         repeat(sensor_pose, k), sources,
                         (SKIP if no_inten else repeat(None, k)) if intensities is None else intensities,
                         SKIP if no_logger else repeat(None, k),
                         SKIP if dflt else repeat(frame_id, k)))
    return make_scans


make_odometries = _odometries_factory()
make_scans = _scans_factory()
