"""MCAP files (ROS 2 CDR and ROS 1 encodings) through the ``mcap`` library: reader and writer.

Reading: the ``mcap`` reader parses the header and the summary section; with a chunk index the
messages are then read by ``formats.mcap_chunks`` (chunk by chunk, log-time order, CRCs checked,
no per-message objects), otherwise by ``mcap``'s ``iter_messages(log_time_order=True)``. Payloads
are decoded by the fast layout decoders of ``ros_messages`` / ``ros_batch``, with the
``mcap_ros2`` / ``mcap_ros1`` decoders (built from the file's schemas) as the generic fallback.
Records are then ordered by ``header.stamp`` within the bounded reorder window
(``formats.common``), the same rule as the bag reader. A file without a summary section is read
linearly (one extra pass to list its channels). With ``lenient=True`` an unreadable chunk is
skipped and located, and a file whose summary / footer is unreadable (cut off mid-recording) is
streamed linearly up to the damage (``damaged``, an anomaly in ``metadata()``).

Writing: ``mcap.writer.Writer`` with ``ros2msg`` schemas and CDR payloads (the layout mcap-ros2-support
writes; the payloads are serialised by rosbags' typestore, shared with the bag writer), or with
``encoding='ros1'`` ``ros1msg`` schemas and ROS 1 payloads.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from stsoslam_offline.types import OdometryPose, Scan

from .base import LogMetadata, Record
from .common import DEFAULT_REORDER_WINDOW_S, AtomicTarget
from . import mcap_chunks
from .errors import FormatError
from .ros_batch import BATCH, convert_batch, items_until_error, raw_batches
from .ros_convert import RosConverter, RosReaderBase, located_error as _err
from .ros_messages import make_decoder
from .rosbag_log import RosMessageFactory, _ns
from .topics import TopicChoice, choose_topics, normalise_type

MCAP_MAGIC = b'\x89MCAP0\r\n'


class McapReader(RosReaderBase):
    """Streaming MCAP reader. Options as ``RosbagReader`` (scan_topic, odom_topic, lenient, ...)."""

    format_name = 'mcap'

    def __init__(self, path, *, scan_topic: str | None = None, odom_topic: str | None = None,
                 lenient: bool = False, reorder_window_s: float = DEFAULT_REORDER_WINDOW_S,
                 odom_frame: str = 'odom', base_frame: str | None = None, **unknown) -> None:
        if unknown:
            raise FormatError(f'{path}: unknown MCAP reader option(s): {", ".join(sorted(unknown))}',
                              path=str(path))
        super().__init__(path, lenient=lenient, reorder_window_s=reorder_window_s)
        self.scan_topic_opt, self.odom_topic_opt = scan_topic, odom_topic
        self.odom_frame, self.base_frame = odom_frame, base_frame
        self._f = None
        self._reader = None
        self.summary = None
        self.channels: dict[int, tuple] = {}    # id -> (topic, message_encoding, schema)
        self.topics: dict[str, str] = {}
        self.choice: TopicChoice | None = None
        self._conv: RosConverter | None = None
        self.damaged: str | None = None     # lenient reading of a file whose summary is unreadable

    def open(self) -> None:
        from mcap.reader import make_reader
        if not self.path.is_file():
            raise FormatError(f'{self.path}: no such file', path=str(self.path))
        self._f = open(self.path, 'rb')
        try:
            head = self._f.read(8)
            if head != MCAP_MAGIC:
                raise FormatError(f'{self.path}: offset 0: not an MCAP file (bad magic {head[:8]!r})',
                                  path=str(self.path), offset=0)
            self._f.seek(0)
            self._reader = make_reader(self._f)
            try:
                self.summary = self._reader.get_summary()
            except Exception as err:    # library boundary: truncated / corrupt summary
                size = self.path.stat().st_size
                what = f'the summary section is unreadable ({size} bytes; truncated or corrupt file?)'
                if not self.lenient:
                    raise _err(self.path, what + '; the messages before the damage can be read leniently '
                               "(--lenient, mcap's linear stream reading)", err) from err
                # salvage: no summary, read the data section linearly up to the damage
                self.summary = None
                self.damaged = (f'{str(_err(self.path, what, err)).removeprefix(f"{self.path}: ")}; '
                                'read linearly (no summary), up to the damage')
            if self.summary is not None:
                chans = self.summary.channels
                schemas = self.summary.schemas
                for cid, ch in chans.items():
                    self.channels[cid] = (ch.topic, ch.message_encoding, schemas.get(ch.schema_id))
            else:
                self._scan_channels()
            self.topics = {}
            for topic, _enc, schema in self.channels.values():
                self.topics[topic] = normalise_type(schema.name) if schema is not None else '?'
            self.choice = choose_topics(str(self.path), self.topics, self.scan_topic_opt, self.odom_topic_opt)
        except BaseException:
            self.close()
            raise
        super().open()

    def _scan_channels(self) -> None:
        """No summary: list channels with one linear pass (records only, payloads not decoded)."""
        from mcap.reader import NonSeekingReader
        self._f.seek(0)
        try:
            for schema, ch, _msg in NonSeekingReader(self._f).iter_messages(log_time_order=False):
                if ch.id not in self.channels:
                    self.channels[ch.id] = (ch.topic, ch.message_encoding, schema)
        except Exception as err:    # library boundary
            if self.damaged is None or not self.channels:
                raise _err(self.path, 'cannot read the file linearly (no summary section)', err) from err
            # salvage: the channels met before the damage (reading stops there again)
        self._f.seek(0)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        self._reader = None
        super().close()

    def _decoder(self, kind: str, encoding: str, schema):
        if encoding not in ('ros1', 'cdr'):
            raise FormatError(f"{self.path}: message encoding '{encoding}' is not ROS 1 or CDR",
                              path=str(self.path))
        generic = None
        if schema is not None:
            try:
                if encoding == 'cdr':
                    from mcap_ros2.decoder import DecoderFactory
                else:
                    from mcap_ros1.decoder import DecoderFactory
                dec = DecoderFactory().decoder_for(encoding, schema)
            except Exception:    # noqa: BLE001 - no generic fallback; the fast path may still work
                dec = None
            generic = dec
        return make_decoder(kind, encoding, generic)

    def _raw_records(self) -> Iterator[Record]:
        ch = self.choice
        conv = self._conv
        by_topic = {}
        for cid, (topic, enc, schema) in self.channels.items():
            by_topic.setdefault(topic, []).append((cid, enc, schema))
        for topic in ch.tf_static:
            for cid, enc, schema in by_topic.get(topic, []):
                dec = self._decoder('tf', enc, schema)
                if mcap_chunks.usable(self.summary):
                    payloads = (item[2] for item in self._iter_chunks([cid]))
                else:
                    # (salvage: the main pass below reports the damage, this one just stops there)
                    payloads = (m.data for _s, c, m in self._iter([topic], report=self.damaged is None)
                                if c.id == cid)
                for i, data in enumerate(payloads):
                    try:
                        conv.add_static(dec(data))
                    except Exception as err:
                        self.skips.bad(_err(self.path, f"topic '{topic}' message #{i}", err),
                                       f"{self.path}: topic '{topic}' message #{i}")
        want = [ch.scan] + ([ch.odom] if ch.odom else [])
        decoders = {}
        for topic in want:
            kind = 'scan' if topic == ch.scan else ('odom' if ch.odom_kind == 'odom' else 'tf')
            for cid, enc, schema in by_topic.get(topic, []):
                decoders[cid] = (kind, self._decoder(kind, enc, schema), topic, enc)
        index = {cid: 0 for cid in decoders}
        buf: list = []
        path = str(self.path)
        if mcap_chunks.usable(self.summary):
            # our chunk walk (formats.mcap_chunks): no per-message objects, same log-time order
            it = mcap_chunks.iter_messages(self._f, path, self.summary, list(decoders),
                                           self._chunk_error if self.lenient else None, located=True)
            for batch in raw_batches(it, self._where_raw, self._report_unreadable('data')):
                yield convert_batch(conv, batch, decoders, index, self.skips, path, mcap_chunks.chunk_location)
            return
        for _schema, chan, m in self._iter(want):
            buf.append((chan.id, m.log_time, m.data))
            if len(buf) >= BATCH:
                yield convert_batch(conv, buf, decoders, index, self.skips, path)
                buf = []
        yield convert_batch(conv, buf, decoders, index, self.skips, path)

    def _iter_chunks(self, cids):
        """formats.mcap_chunks.iter_messages with errors wrapped (lenient: the unreadable rest ends the log)."""
        it = mcap_chunks.iter_messages(self._f, str(self.path), self.summary, cids,
                                       self._chunk_error if self.lenient else None)
        return items_until_error(it, self._where_raw, self._report_unreadable('data'))

    def _where_raw(self, last) -> str:
        """The last (channel id, log time ns, data, ...) read, for error messages."""
        if last is None:
            return 'the first message'
        loc = f' ({mcap_chunks.chunk_location(last)})' if len(last) > 3 else ''
        return f"topic '{self.channels[last[0]][0]}' message at t={last[1] * 1e-9:.3f} s{loc}"

    def _chunk_error(self, err: FormatError) -> None:
        """Lenient reading: an unreadable chunk is skipped, located (the rest of the file is read)."""
        where = str(err).partition(': ')[2].partition(': ')[0]
        self.skips.bad(FormatError(f'{err} (chunk skipped)', path=str(self.path), offset=err.offset),
                       f'{self.path}: {where}')

    def _iter(self, topics: list[str], report: bool = True):
        """iter_messages with library errors wrapped (lenient: the unreadable rest ends the log;
        ``report=False``: silently)."""
        if self.damaged is not None:        # salvage: the summary is unreadable, stream from the start
            from mcap.reader import NonSeekingReader
            self._f.seek(0)
            it = _with_position(NonSeekingReader(self._f).iter_messages(topics=topics, log_time_order=False),
                                self._f, self.path)
        else:
            it = self._reader.iter_messages(topics=topics, log_time_order=True)
        return items_until_error(it, lambda last: (
            'the first message' if last is None else
            f"topic '{last[1].topic}' message at t={last[2].log_time * 1e-9:.3f} s"),
            self._report_unreadable('data') if report else (lambda err, where: None))

    def metadata(self) -> LogMetadata:
        meta = self._base_metadata()
        meta.topics = dict(self.topics)
        if self.choice is not None:
            meta.scan_topic, meta.odom_topic = self.choice.scan, self.choice.odom
            meta.extra['odometry_source'] = self.choice.odom_kind
        encs = sorted({enc for _t, enc, _s in self.channels.values()})
        meta.extra['message_encodings'] = encs
        s = self.summary
        if s is not None and s.statistics is not None:
            st = s.statistics
            counts = {}
            for cid, n in st.channel_message_counts.items():
                if cid in self.channels:
                    t = self.channels[cid][0]
                    counts[t] = counts.get(t, 0) + n
            meta.extra['message_counts'] = counts
            if self.choice is not None:
                meta.scans = counts.get(self.choice.scan, 0)
                if self.choice.odom_kind == 'odom':
                    meta.odometry = counts.get(self.choice.odom, 0)
            if st.message_count:
                meta.start_s = st.message_start_time * 1e-9
                meta.end_s = st.message_end_time * 1e-9
                meta.duration_s = meta.end_s - meta.start_s
        if self._conv is not None and self._conv.missing_tf:
            meta.anomalies.append('missing TF: no base_link -> ' + ', '.join(sorted(self._conv.missing_tf))
                                  + ' transform in /tf_static; sensor pose taken as identity')
        if self.damaged is not None:
            meta.anomalies.append(f'damaged MCAP: {self.damaged}')
            meta.extra['salvaged'] = True
        return meta


def _with_position(it, f, path) -> Iterator[tuple]:
    """``it`` (a stream reader over ``f``) with a failure re-raised as a FormatError naming how far
    the stream had read (the damage is in the record that ends there)."""
    try:
        yield from it
    except Exception as err:    # library boundary: EndOfFile, CRC, record errors, ...
        try:
            pos = f.tell()
        except (OSError, ValueError):
            pos = None
        size = Path(path).stat().st_size
        at = f'the record read up to byte {pos} of {size}' if pos is not None else 'a record'
        raise FormatError(f'{path}: {at} is unreadable ({type(err).__name__}: {err})', path=str(path),
                          offset=pos) from err


class McapWriter:
    """Writes ``/scan``, ``/odom`` and ``/tf_static`` to an MCAP file (``encoding`` 'cdr' = ROS 2, or
    'ros1'), zstd-compressed chunks by default. Appears under its final name on a clean close."""

    def __init__(self, path, *, encoding: str = 'cdr', scan_topic: str = '/scan', odom_topic: str = '/odom',
                 odom_frame: str = 'odom', base_frame: str = 'base_link', compression: str = 'zstd',
                 **unknown) -> None:
        if unknown:
            raise FormatError(f'{path}: unknown MCAP writer option(s): {", ".join(sorted(unknown))}',
                              path=str(path))
        if encoding not in ('cdr', 'ros1'):
            raise FormatError(f"{path}: MCAP encoding must be 'cdr' or 'ros1', not {encoding!r}", path=str(path))
        self.path = Path(path)
        self.encoding = encoding
        self.scan_topic, self.odom_topic = scan_topic, odom_topic
        self.compression = compression
        self.fac = RosMessageFactory(1 if encoding == 'ros1' else 2, odom_frame, base_frame)
        self.counts = {'scans': 0, 'odometry': 0}
        self._frames: dict[str, np.ndarray] = {}
        self._target = None
        self._f = None
        self._w = None
        self._chan = {}
        self._seq = 0

    def __enter__(self) -> 'McapWriter':
        from mcap.writer import CompressionType, Writer
        self._target = AtomicTarget(self.path)
        self._f = open(self._target.tmp, 'wb')
        comp = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE, None: CompressionType.NONE}[self.compression]
        self._w = Writer(self._f, compression=comp)
        ros1 = self.encoding == 'ros1'
        self._w.start(profile='ros1' if ros1 else 'ros2', library='stsoslam-offline')
        ts = self.fac.ts
        for key, topic, msgtype in (('scan', self.scan_topic, 'sensor_msgs/msg/LaserScan'),
                                    ('odom', self.odom_topic, 'nav_msgs/msg/Odometry'),
                                    ('tf_static', '/tf_static', 'tf2_msgs/msg/TFMessage')):
            text, _md5 = ts.generate_msgdef(msgtype, ros_version=1 if ros1 else 2)
            name = msgtype.replace('/msg/', '/') if ros1 else msgtype
            sid = self._w.register_schema(name=name, encoding='ros1msg' if ros1 else 'ros2msg',
                                          data=text.encode())
            meta = {'latching': '1'} if (ros1 and key == 'tf_static') else {}
            self._chan[key] = self._w.register_channel(topic=topic, message_encoding=self.encoding,
                                                       schema_id=sid, metadata=meta)
        return self

    def _put(self, key: str, stamp: float, msg, msgtype: str) -> None:
        ts = self.fac.ts
        data = ts.serialize_ros1(msg, msgtype) if self.encoding == 'ros1' else ts.serialize_cdr(msg, msgtype)
        ns = _ns(stamp)
        self._w.add_message(self._chan[key], log_time=ns, data=bytes(data), publish_time=ns, sequence=self._seq)
        self._seq += 1

    def write(self, record: Record) -> None:
        if isinstance(record, Scan):
            known = self._frames.get(record.frame_id)
            if known is None or not np.array_equal(known, record.sensor_pose):
                self._frames[record.frame_id] = np.asarray(record.sensor_pose, float).copy()
                self._put('tf_static', record.stamp, self.fac.static_tf(record.stamp, self._frames),
                          'tf2_msgs/msg/TFMessage')
            self._put('scan', record.stamp, self.fac.scan(record), 'sensor_msgs/msg/LaserScan')
            self.counts['scans'] += 1
        elif isinstance(record, OdometryPose):
            self._put('odom', record.stamp, self.fac.odometry(record), 'nav_msgs/msg/Odometry')
            self.counts['odometry'] += 1
        else:
            raise TypeError(f'cannot write {type(record).__name__}')

    def __exit__(self, exc_type, *rest) -> None:
        try:
            if exc_type is None:
                self._w.finish()
            self._f.close()
        except BaseException:
            self._f.close()
            self._target.abort()
            raise
        if exc_type is None:
            self._target.commit()
        else:
            self._target.abort()
