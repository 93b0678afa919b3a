"""Log readers and writers: CARMEN, ROS 1 bags, ROS 2 bags, MCAP (CONVENTIONS §6).

Entry points:

- ``open_log(path, format='auto', **options)`` -> a reader (context manager, ``LogReader`` protocol)
  whose ``records()`` yields ``Scan`` / ``OdometryPose`` in stamp order, streaming.
  Options: ``scan_topic``, ``odom_topic``, ``lenient``, ``reorder_window_s``; per format also
  CARMEN ``odometry``/``laser``/``range_max``/``range_min``, ROS ``odom_frame``/``base_frame``.
- ``describe(path, format='auto', **options) -> LogMetadata``: one full streaming pass.
- ``open_writer(path, format='auto', scan_topic='/scan', odom_topic='/odom', **opts)`` -> a writer
  with ``.write(record)``; the file appears under its final name on a clean close.
- ``convert(src, dst, to=None, writer_options=None, **read_options) -> dict`` (counts).
- ``READERS`` / ``WRITERS`` maps and ``detect_format(path)``.
"""
from __future__ import annotations

import os
from pathlib import Path

from .base import LogMetadata, LogReader, LogWriter, Record, SkippedRecord
from .carmen import CarmenReader, CarmenWriter
from .describe import describe_reader
from .errors import FormatError
from .mcap_log import McapReader, McapWriter
from .rosbag_log import RosbagReader, RosbagWriter

READERS: dict[str, type] = {'carmen': CarmenReader, 'rosbag': RosbagReader, 'mcap': McapReader}
WRITERS: dict[str, type] = {'carmen': CarmenWriter, 'rosbag1': RosbagWriter, 'rosbag2': RosbagWriter,
                            'mcap': McapWriter}
_WRITER_DEFAULTS = {'rosbag1': {'version': 1}, 'rosbag2': {'version': 2}, 'rosbag': {'version': 1}}

_CARMEN_SUFFIXES = ('.clf', '.log', '.gz', '.txt')


def detect_format(path: str | os.PathLike) -> str:
    """Reader key for ``path``: .clf/.log/.gz/.txt -> carmen; .bag, .db3 or a folder with
    metadata.yaml (or with .db3 / .mcap storage files but no metadata.yaml: a cut-off ROS 2 bag)
    -> rosbag; .mcap -> mcap. Anything else is a FormatError listing these."""
    p = Path(path)
    suffix = p.suffix.lower()
    if p.is_dir():
        if (p / 'metadata.yaml').is_file():
            return 'rosbag'
        from .rosbag_log import _has_storage
        if _has_storage(p):         # a ROS 2 bag cut off before metadata.yaml was written
            return 'rosbag'
        raise FormatError(f'{p}: a folder without metadata.yaml is not a ROS 2 bag; known formats: '
                          + _known(), path=str(p))
    if suffix in _CARMEN_SUFFIXES:
        return 'carmen'
    if suffix in ('.bag', '.db3'):
        return 'rosbag'
    if suffix == '.mcap':
        return 'mcap'
    raise FormatError(f"{p}: cannot tell the log format from the name (suffix '{p.suffix}'); "
                      f'known formats: {_known()}; pass format=...', path=str(p))


def _known() -> str:
    return ("carmen (.clf, .log, .gz, .txt), rosbag (.bag, .db3, or a ROS 2 bag folder with "
            "metadata.yaml), mcap (.mcap)")


def open_log(path: str | os.PathLike, format: str = 'auto', **options) -> LogReader:
    """A reader for ``path`` (use it as a context manager). ``format``: a ``READERS`` key or 'auto'.

    Options that are ``None`` are dropped, so ``open_log(p, scan_topic=cfg.scan_topic)`` works for
    every format; CARMEN ignores ``scan_topic``/``odom_topic``.

    Raises:
        FormatError: unknown format, missing file, unreadable header, ambiguous or missing topic.
    """
    key = detect_format(path) if format in ('auto', None) else format
    if key not in READERS:
        raise FormatError(f"{path}: unknown format '{format}'; known: {', '.join(READERS)}", path=str(path))
    opts = {k: v for k, v in options.items() if v is not None}
    return READERS[key](path, **opts)


def describe(path: str | os.PathLike, format: str = 'auto', **options) -> LogMetadata:
    """Full streaming pass: counts, time span, FOV, resolution, range limits, odometry path length,
    anomalies (time gaps and reversals, odometry gaps, missing TF, reordered records), skipped records."""
    with open_log(path, format, **options) as reader:
        return describe_reader(reader)


def writer_format(path: str | os.PathLike) -> str:
    p = Path(path)
    s = p.suffix.lower()
    if s in _CARMEN_SUFFIXES:
        return 'carmen'
    if s == '.bag':
        return 'rosbag1'
    if s == '.mcap':
        return 'mcap'
    if s == '':
        return 'rosbag2'
    raise FormatError(f"{p}: cannot tell the output format from the name (suffix '{p.suffix}'); "
                      'use .clf/.log(.gz) (CARMEN), .bag (ROS 1), a folder name without suffix '
                      '(ROS 2 bag), .mcap, or pass format=...', path=str(p))


def open_writer(path: str | os.PathLike, format: str = 'auto', scan_topic: str = '/scan',
                odom_topic: str = '/odom', **opts) -> LogWriter:
    """A writer (context manager with ``.write(record)``). ``format``: 'carmen' | 'rosbag1' |
    'rosbag2' | 'mcap' | 'auto' (from the suffix: .clf/.log/.gz, .bag, no suffix, .mcap).

    Options: CARMEN ``flaser``; rosbag2 ``storage`` ('sqlite3' | 'mcap'); rosbag1 ``compression``
    ('bz2' | 'lz4'); MCAP ``encoding`` ('cdr' | 'ros1'), ``compression``.
    """
    key = writer_format(path) if format in ('auto', None) else format
    if key == 'rosbag':
        key = 'rosbag1'
    if key not in WRITERS:
        raise FormatError(f"{path}: unknown output format '{format}'; known: {', '.join(WRITERS)}",
                          path=str(path))
    kw = dict(_WRITER_DEFAULTS.get(key, {}))
    kw.update(opts)
    if key == 'carmen':
        return CarmenWriter(path, **kw)
    return WRITERS[key](path, scan_topic=scan_topic, odom_topic=odom_topic, **kw)


def convert(src: str | os.PathLike, dst: str | os.PathLike, to: str | None = None,
            writer_options: dict | None = None, **read_options) -> dict:
    """Copy every record of ``src`` (any format) to ``dst`` (``to`` or from its suffix).

    Returns:
        {'scans': int, 'odometry': int, 'skipped': int, 'reordered': int, 'format': str}
    """
    with open_log(src, **read_options) as reader:
        with open_writer(dst, to or 'auto', **(writer_options or {})) as w:
            for rec in reader.records():
                w.write(rec)
        meta = reader.metadata()
    return {'scans': w.counts['scans'], 'odometry': w.counts['odometry'], 'skipped': meta.skipped_total,
            'reordered': meta.reordered, 'format': to or writer_format(dst)}


__all__ = ['READERS', 'WRITERS', 'FormatError', 'LogMetadata', 'LogReader', 'LogWriter', 'Record',
           'SkippedRecord', 'convert', 'describe', 'detect_format', 'open_log', 'open_writer']
