"""ROS 1 bags and ROS 2 bags (sqlite3 and mcap storage): reader and writer.

Reading, by container:

- ROS 1 ``.bag``: ``formats.rosbag1_chunks`` walks the chunks itself (rosbags' own reader loads one
  index entry per message on open, so its memory grows with the log); messages come in rosbags'
  log-time order, errors name byte offsets, and rosbags' ROS 1 deserialiser (types from the bag's
  own message definitions) is the generic fallback.
- ROS 2 bag folders: ``formats.rosbag2_storage`` (``metadata.yaml`` read as rosbags reads it; the
  sqlite3 ``messages`` table through one ``SELECT`` per file, or the mcap storage files through
  ``formats.mcap_chunks``), rosbags staying the generic deserialiser; bags it does not handle
  (compressed, other storage plugins, ...) go through ``rosbags.highlevel.AnyReader``.

Payloads go through the fast layout decoders of ``ros_messages`` / ``ros_batch``. Topic choice:
``formats.topics``. Frames and TF: ``formats.ros_convert``. Records come out in header-stamp order
(bounded reordering, ``formats.common``). With ``lenient=True`` an unreadable chunk is skipped and
located, and the rest of the bag is read; a ROS 1 bag without a usable index (cut off mid-recording)
is re-indexed by a linear scan of its chunks and read up to the damage; a ROS 2 bag cut off
mid-recording (truncated or damaged ``.db3``, no or an incomplete ``metadata.yaml``, an mcap storage
file without summary) is salvaged by ``formats.rosbag2_storage`` (``metadata()`` anomalies say what
was salvaged; a ``.db3`` given alone without ``metadata.yaml`` is read from that file only). Errors of a bad message
name its topic index and its place in the container (chunk and record offsets, or sqlite3 row id).

ROS 1 note: messages are delivered in log-time order (the chunk walk merges chunks whose time
spans overlap, as rosbags merges its index), so records stored out of time order in the file (the
Intel bag has 631 consecutive scan pairs going backwards in recording order) arrive already
re-sorted. ``metadata()`` reports them from the index records: ``backward_pairs`` (consecutive
scan pairs going back in file order) and ``reordered`` (messages delivered earlier than their file
position, plus any the reorder buffer moved).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from stsoslam_offline.geometry import yaw_to_quaternion
from stsoslam_offline.types import OdometryPose, Scan

from .base import LogMetadata, Record
from .common import (DEFAULT_REORDER_WINDOW_S, AtomicTarget,
                     path_size)
from . import mcap_chunks
from .errors import FormatError
from .ros_batch import convert_batch, items_until_error, raw_batches
from .ros_convert import RosConverter, RosReaderBase, located_error as _err
from .ros_messages import make_decoder
from .rosbag1_chunks import Ros1BagFile, is_ros1_bag
from .rosbag2_storage import NotHandled, Ros2Bag
from .topics import TopicChoice, choose_topics, normalise_type


class RosbagReader(RosReaderBase):
    """A ROS 1 ``.bag`` file or a ROS 2 bag folder (``metadata.yaml``; a ``.db3``/``.mcap`` file
    inside one names its folder).

    Args:
        path: the bag.
        scan_topic, odom_topic: override the automatic choice (``formats.topics``).
        lenient: skip bad messages (counted, located); an unreadable rest of the bag ends the log.
        reorder_window_s: bounded reordering by header stamp [s].
        odom_frame, base_frame: TF frame names (``formats.ros_convert``).
    """

    format_name = 'rosbag'

    def __init__(self, path, *, scan_topic: str | None = None, odom_topic: str | None = None,
                 lenient: bool = False, reorder_window_s: float = DEFAULT_REORDER_WINDOW_S,
                 odom_frame: str = 'odom', base_frame: str | None = None, **unknown) -> None:
        if unknown:
            raise FormatError(f'{path}: unknown rosbag reader option(s): {", ".join(sorted(unknown))}',
                              path=str(path))
        p = Path(path)
        self._only = None       # a .db3 given without a metadata.yaml beside it: salvage reads it alone
        if p.is_file() and p.suffix == '.db3' and not (p.parent / 'metadata.yaml').is_file():
            self._only, p = p, p.parent
        elif p.is_file() and p.suffix in ('.db3', '.mcap') and (p.parent / 'metadata.yaml').is_file():
            p = p.parent        # a storage file names its bag folder
        super().__init__(p, lenient=lenient, reorder_window_s=reorder_window_s)
        self.scan_topic_opt, self.odom_topic_opt = scan_topic, odom_topic
        self.odom_frame, self.base_frame = odom_frame, base_frame
        self._reader = None
        self._mcap_files = None
        self.choice: TopicChoice | None = None
        self.topics: dict[str, str] = {}
        self._conv: RosConverter | None = None

    def open(self) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
        if not self.path.exists():
            raise FormatError(f'{self.path}: no such file or folder', path=str(self.path))
        if self.path.is_dir() and not (self.path / 'metadata.yaml').is_file() and not _has_storage(self.path):
            raise FormatError(f'{self.path}: a folder but not a ROS 2 bag (no metadata.yaml, no .db3 / .mcap file)',
                              path=str(self.path))
        if self.path.is_file() and is_ros1_bag(self.path):
            # ROS 1: our streaming chunk reader (formats.rosbag1_chunks): flat memory, exact offsets
            reader = Ros1BagFile(self.path, salvage=self.lenient)
            try:
                reader.open()
            except FormatError as err:
                size = path_size(self.path)
                raise FormatError(f'{self.path}: cannot open the bag ({size} bytes; truncated or damaged?): '
                                  f'{str(err).removeprefix(f"{self.path}: ")}', path=str(self.path),
                                  offset=err.offset) from err
        else:
            reader = None
            if self.path.is_dir():
                # ROS 2: our own metadata + storage reading (formats.rosbag2_storage), else rosbags
                reader = Ros2Bag(self.path, salvage=self.lenient, only=self._only)
                try:
                    reader.open()
                except NotHandled as err:
                    if not (self.path / 'metadata.yaml').is_file():     # rosbags needs it: nothing else can read it
                        raise FormatError(f'{self.path}: no metadata.yaml, and the storage cannot be read without it: '
                                          f'{err}', path=str(self.path)) from err
                    reader = None
                except FormatError as err:
                    size = path_size(self.path)
                    raise FormatError(f'{self.path}: cannot open the bag ({size} bytes; truncated or damaged?): '
                                      f'{str(err).removeprefix(f"{self.path}: ")}', path=str(self.path),
                                      offset=err.offset) from err
            if reader is None:
                try:
                    reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
                    reader.open()
                except Exception as err:    # library boundary: ReaderError, OSError, struct errors, ...
                    size = path_size(self.path)
                    raise _err(self.path, f'cannot open the bag ({size} bytes; truncated or damaged?)', err) from err
        self._reader = reader
        self.topics = {c.topic: normalise_type(c.msgtype) for c in reader.connections}
        try:
            self.choice = choose_topics(str(self.path), self.topics, self.scan_topic_opt,
                                        self.odom_topic_opt)
        except FormatError:
            self.close()
            raise
        super().open()

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:   # noqa: BLE001 - closing a broken bag must not mask the real error
                pass
            self._reader = None
        super().close()

    @property
    def encoding(self) -> str:
        return 'cdr' if self._reader.is2 else 'ros1'

    def _conns(self, topics):
        return [c for c in self._reader.connections if c.topic in topics]

    def _decoder(self, kind: str, msgtype: str):
        r = self._reader
        return make_decoder(kind, self.encoding, lambda buf: r.deserialize(buf, msgtype))

    def _messages(self, conns, what: str) -> Iterator[tuple]:
        """(connection id, log time ns, raw) with library errors wrapped (lenient: end of log)."""
        return items_until_error(self._message_source(conns), self._where_raw(conns),
                                 self._report_unreadable('bag data'))

    def _where_raw(self, conns):
        """Describes the last (connection id, log time ns, raw, ...) read, for error messages."""
        topic_of = {c.id: c.topic for c in conns}
        locate = self._locate()

        def where(last) -> str:
            if last is None:
                return 'the first message'
            loc = locate(last) if locate is not None else ''
            loc = f' ({loc})' if loc else ''
            return f"topic '{topic_of[last[0]]}' message at t={last[1] * 1e-9:.3f} s{loc}"
        return where

    def _locate(self):
        """``item -> location text`` of the container's located messages, or None."""
        r = self._reader
        if isinstance(r, Ros1BagFile):
            return r.chunk_location
        if isinstance(r, Ros2Bag):
            return r.location
        return mcap_chunks.chunk_location if self._mcap_files is not None else None

    def _raw_records(self) -> Iterator[Record]:
        ch = self.choice
        conv = self._conv
        salvaged = getattr(self._reader, 'salvaged', None)
        if salvaged:        # lenient reading of a bag without a usable index: one located skip
            self.skips.bad(FormatError(salvaged, path=str(self.path), offset=self._reader.salvage_offset),
                           f'{self.path}: byte {self._reader.salvage_offset} (bag index)')
        # the static TF tree first (small), so that the first scan already has its sensor pose
        for c in self._conns(ch.tf_static):
            dec = self._decoder('tf', c.msgtype)
            for i, item in enumerate(self._messages([c], 'tf_static')):
                raw = item[2]
                try:
                    conv.add_static(dec(raw))
                except Exception as err:
                    self.skips.bad(_err(self.path, f"topic '{c.topic}' message #{i}", err),
                                   f"{self.path}: topic '{c.topic}' message #{i}")
        want = [ch.scan] + ([ch.odom] if ch.odom else [])
        conns = self._conns(want)
        decoders = {}
        for c in conns:
            kind = 'scan' if c.topic == ch.scan else ('odom' if ch.odom_kind == 'odom' else 'tf')
            decoders[c.id] = (kind, self._decoder(kind, c.msgtype), c.topic, self.encoding)
        index = {c.id: 0 for c in conns}
        # raw messages are decoded in batches (formats.ros_batch); container errors end the log
        # (lenient) after the batch read so far
        src = self._message_source(conns)
        path = str(self.path)
        locate = self._locate()
        for batch in raw_batches(src, self._where_raw(conns), self._report_unreadable('bag data')):
            yield convert_batch(conv, batch, decoders, index, self.skips, path, locate)

    def _message_source(self, conns) -> Iterator[tuple]:
        """(connection id, log time ns, raw) of ``conns`` in log-time order: our ROS 1 chunk reader,
        our MCAP chunk walk for ROS 2 bags in (uncompressed-file) mcap storage, else rosbags."""
        r = self._reader
        if isinstance(r, (Ros1BagFile, Ros2Bag)):
            return r.messages_ids(conns, self._chunk_error if self.lenient else None, located=True)
        files = self._mcap_files = self._mcap_storage(conns)
        if files is not None:
            return self._mcap_messages(files)
        return ((c.id, t, raw) for c, t, raw in r.messages(connections=conns))

    def _mcap_storage(self, conns):
        """[(file, summary, {channel id: connection id})] when the ROS 2 bag is stored as indexed,
        uncompressed-file MCAP and every wanted topic maps to one connection; else None."""
        import yaml
        from mcap.reader import make_reader
        try:
            info = yaml.safe_load((self.path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
            if info.get('storage_identifier') != 'mcap' or info.get('compression_format'):
                return None
            names = [self.path / Path(x).name for x in info['relative_file_paths']]
        except Exception:   # noqa: BLE001 - rosbags has read it already; any doubt: its path
            return None
        by_topic: dict[str, list[int]] = {}
        for c in conns:
            by_topic.setdefault(c.topic, []).append(c.id)
        if any(len(v) != 1 for v in by_topic.values()):
            return None
        out = []
        for name in names:
            try:
                with open(name, 'rb') as f:
                    summary = make_reader(f).get_summary()
            except Exception:   # noqa: BLE001 - unreadable summary: rosbags' path reports it
                return None
            if not mcap_chunks.usable(summary):
                return None
            cmap = {cid: by_topic[ch.topic][0] for cid, ch in summary.channels.items() if ch.topic in by_topic}
            out.append((name, summary, cmap))
        return out

    def _mcap_messages(self, files) -> Iterator[tuple]:
        on_error = self._chunk_error if self.lenient else None
        for name, summary, cmap in files:
            with open(name, 'rb') as f:
                yield from mcap_chunks.iter_messages(f, str(name), summary, cmap, on_error, located=True)

    def _chunk_error(self, err: FormatError) -> None:
        """Lenient reading: an unreadable chunk is skipped, located (the rest of the bag is read)."""
        where = str(err).partition(': ')[2].partition(': ')[0]
        what = '' if 'skipped' in str(err) else ' (chunk skipped)'     # sqlite3 rows say what they skip
        self.skips.bad(FormatError(f'{err}{what}', path=str(self.path), offset=err.offset),
                       f'{self.path}: {where}')

    # -- metadata ---------------------------------------------------------------------------
    def file_order_stats(self) -> tuple[int, int]:
        """(backward pairs, messages moved) of the scan topic in ROS 1 file order, from the index.

        (0, 0) for ROS 2 bags (their storage is ordered by time).
        """
        r = self._reader
        if r is None or r.is2:
            return 0, 0
        if isinstance(r, Ros1BagFile):
            return r.file_order_stats({c.id for c in r.connections if c.topic == self.choice.scan})
        back = moved = 0
        for sub in getattr(r, 'readers', []):
            indexes = getattr(sub, 'indexes', None)
            if not indexes:
                continue
            for c in sub.connections:
                if c.topic != self.choice.scan:
                    continue
                entries = indexes.get(c.id, [])
                if not entries:
                    continue
                t = np.array([e.time for e in entries], dtype=np.int64)
                pos = np.array([(e.chunk_pos, e.offset) for e in entries], dtype=np.int64)
                file_order = np.lexsort((pos[:, 1], pos[:, 0]))
                back += int((np.diff(t[file_order]) < 0).sum())
                # entries are in time order; a message is moved when it sits before one stored later
                key = pos[:, 0] * (1 << 32) + pos[:, 1]
                moved += int((key < np.maximum.accumulate(key)).sum())
        return back, moved

    def metadata(self) -> LogMetadata:
        meta = self._base_metadata()
        meta.format = 'rosbag2' if self._reader is not None and self._reader.is2 else 'rosbag1'
        meta.topics = dict(self.topics)
        if self.choice is not None:
            meta.scan_topic = self.choice.scan
            meta.odom_topic = self.choice.odom
            meta.extra['odometry_source'] = self.choice.odom_kind
        r = self._reader
        if r is not None:
            counts = {}
            for c in r.connections:
                counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            meta.extra['message_counts'] = counts
            if self.choice is not None:
                meta.scans = counts.get(self.choice.scan, 0)
                if self.choice.odom_kind == 'odom':
                    meta.odometry = counts.get(self.choice.odom, 0)
            try:
                meta.start_s = r.start_time * 1e-9
                meta.end_s = r.end_time * 1e-9
                meta.duration_s = meta.end_s - meta.start_s
            except Exception:   # noqa: BLE001 - empty bags have no times
                pass
            try:
                back, moved = self.file_order_stats()
            except FormatError as err:      # a damaged index: the stats are unknown, the read stands
                back = moved = 0
                meta.anomalies.append(f'file-order statistics unavailable: {err}')
            meta.backward_pairs = back
            meta.reordered = self.reordered + moved
            meta.extra['reordered_by_index'] = moved
        if self._conv is not None and self._conv.missing_tf:
            meta.anomalies.append('missing TF: no base_link -> ' + ', '.join(sorted(self._conv.missing_tf))
                                  + ' transform in /tf_static; sensor pose taken as identity')
        salvaged = getattr(r, 'salvaged', None)
        if salvaged:
            meta.anomalies.append(f'damaged bag: {salvaged.removeprefix(f"{self.path}: ")}')
            meta.extra['salvaged'] = True
        notes = getattr(r, 'salvage_notes', None)      # ROS 2 bag salvage (formats.rosbag2_storage)
        if notes:
            meta.anomalies.extend(f'salvaged bag: {n}' for n in notes)
            meta.extra['salvaged'] = True
            meta.extra['salvage_notes'] = list(notes)
        return meta


def _has_storage(folder: Path) -> bool:
    """A folder holding ROS 2 storage files (a bag whose metadata.yaml was never written?)."""
    try:
        return any(q.suffix in ('.db3', '.mcap') and q.is_file() for q in folder.iterdir())
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------
ROS_TIME_MAX_S = 2**31     # rosbags serialises Time.sec as int32


def _ns(stamp: float) -> int:
    """ROS time [ns] of a stamp [s]; FormatError outside 0 .. 2**31 - 1 s (what bags can hold)."""
    if not (0.0 <= stamp < ROS_TIME_MAX_S):
        raise FormatError(f'stamp {stamp!r} s cannot be written as ROS time (0 .. {ROS_TIME_MAX_S} s)')
    return int(round(stamp * 1e9))


_STORES: dict[int, object] = {}


def typestore(ros_version: int):
    """The ROS 1 Noetic (+ tf2_msgs, which it lacks) or ROS 2 Humble typestore, built once."""
    ts = _STORES.get(ros_version)
    if ts is None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
        ts = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
        if 'tf2_msgs/msg/TFMessage' not in ts.types:
            ts.register(get_types_from_msg('geometry_msgs/TransformStamped[] transforms',
                                           'tf2_msgs/msg/TFMessage'))
        _STORES[ros_version] = ts
    return ts


class RosMessageFactory:
    """Builds typestore messages (ROS 1 Noetic or ROS 2 Humble) for records; shared by writers."""

    def __init__(self, ros_version: int, odom_frame: str = 'odom', base_frame: str = 'base_link') -> None:
        self.ros_version = ros_version
        self.ts = typestore(ros_version)
        self.odom_frame, self.base_frame = odom_frame, base_frame
        T = self.ts.types
        self.Header, self.Time = T['std_msgs/msg/Header'], T['builtin_interfaces/msg/Time']
        self.LaserScan, self.Odometry = T['sensor_msgs/msg/LaserScan'], T['nav_msgs/msg/Odometry']
        self.TFMessage = T['tf2_msgs/msg/TFMessage']
        self.TransformStamped = T['geometry_msgs/msg/TransformStamped']
        self.Transform = T['geometry_msgs/msg/Transform']
        self.Vector3, self.Quaternion = T['geometry_msgs/msg/Vector3'], T['geometry_msgs/msg/Quaternion']
        self.Pose, self.Point = T['geometry_msgs/msg/Pose'], T['geometry_msgs/msg/Point']
        self.PoseWC = T['geometry_msgs/msg/PoseWithCovariance']
        self.Twist, self.TwistWC = T['geometry_msgs/msg/Twist'], T['geometry_msgs/msg/TwistWithCovariance']
        self.seq = 0

    def header(self, stamp: float, frame: str):
        ns = _ns(stamp)
        t = self.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        if self.ros_version == 1:
            self.seq += 1
            return self.Header(seq=self.seq - 1, stamp=t, frame_id=frame)
        return self.Header(stamp=t, frame_id=frame)

    def scan(self, s: Scan):
        n = s.ranges.shape[0]
        inten = (np.asarray(s.intensities, np.float32) if s.intensities is not None
                 else np.zeros(0, np.float32))
        return self.LaserScan(header=self.header(s.stamp, s.frame_id), angle_min=s.angle_min,
                              angle_max=s.angle_min + s.angle_increment * (n - 1),
                              angle_increment=s.angle_increment, time_increment=0.0, scan_time=0.0,
                              range_min=s.range_min, range_max=s.range_max,
                              ranges=np.asarray(s.ranges, np.float32), intensities=inten)

    def odometry(self, o: OdometryPose):
        q = yaw_to_quaternion(o.pose[2])
        pose = self.Pose(position=self.Point(x=float(o.pose[0]), y=float(o.pose[1]), z=0.0),
                         orientation=self.Quaternion(x=0.0, y=0.0, z=float(q[2]), w=float(q[3])))
        zero3 = self.Vector3(x=0.0, y=0.0, z=0.0)
        return self.Odometry(header=self.header(o.stamp, self.odom_frame), child_frame_id=self.base_frame,
                             pose=self.PoseWC(pose=pose, covariance=np.zeros(36)),
                             twist=self.TwistWC(twist=self.Twist(linear=zero3, angular=zero3),
                                                covariance=np.zeros(36)))

    def static_tf(self, stamp: float, frames: dict[str, np.ndarray]):
        out = []
        for frame, p in frames.items():
            q = yaw_to_quaternion(p[2])
            out.append(self.TransformStamped(
                header=self.header(stamp, self.base_frame), child_frame_id=frame,
                transform=self.Transform(translation=self.Vector3(x=float(p[0]), y=float(p[1]), z=0.0),
                                         rotation=self.Quaternion(x=0.0, y=0.0, z=float(q[2]), w=float(q[3])))))
        return self.TFMessage(transforms=out)


class RosbagWriter:
    """Writes a ROS 1 bag (``version=1``) or a ROS 2 bag folder (``version=2``, ``storage`` 'sqlite3' |
    'mcap') with ``/scan`` LaserScan, ``/odom`` Odometry and a ``/tf_static`` ``base_link -> laser``
    transform for every scan frame (one message each time a new frame or sensor pose appears).
    The bag appears under its final name only when the writer closes without an exception.
    """

    def __init__(self, path, *, version: int = 1, storage: str = 'sqlite3', scan_topic: str = '/scan',
                 odom_topic: str = '/odom', odom_frame: str = 'odom', base_frame: str = 'base_link',
                 compression: str | None = None, **unknown) -> None:
        if unknown:
            raise FormatError(f'{path}: unknown rosbag writer option(s): {", ".join(sorted(unknown))}',
                              path=str(path))
        if version not in (1, 2):
            raise FormatError(f'{path}: rosbag version must be 1 or 2, not {version!r}', path=str(path))
        if storage not in ('sqlite3', 'mcap'):
            raise FormatError(f"{path}: ROS 2 storage must be 'sqlite3' or 'mcap', not {storage!r}",
                              path=str(path))
        self.path = Path(path)
        self.version, self.storage, self.compression = version, storage, compression
        self.scan_topic, self.odom_topic = scan_topic, odom_topic
        self.fac = RosMessageFactory(version, odom_frame, base_frame)
        self.counts = {'scans': 0, 'odometry': 0}
        self._frames: dict[str, np.ndarray] = {}
        self._target: AtomicTarget | None = None
        self._w = None
        self._conns = {}

    def __enter__(self) -> 'RosbagWriter':
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
        self._target = AtomicTarget(self.path, is_dir=self.version == 2)
        if self.version == 1:
            self._w = Writer1(self._target.tmp)
            if self.compression:
                self._w.set_compression(Writer1.CompressionFormat[self.compression.upper()])
        else:
            plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
            self._w = Writer2(self._target.tmp, version=9, storage_plugin=plugin)
        self._w.open()
        ts = self.fac.ts
        for key, topic, msgtype in (('scan', self.scan_topic, 'sensor_msgs/msg/LaserScan'),
                                    ('odom', self.odom_topic, 'nav_msgs/msg/Odometry'),
                                    ('tf_static', '/tf_static', 'tf2_msgs/msg/TFMessage')):
            kw = {'latching': 1} if (self.version == 1 and key == 'tf_static') else {}
            self._conns[key] = self._w.add_connection(topic, msgtype, typestore=ts, **kw)
        return self

    def _serialize(self, msg, msgtype: str) -> bytes:
        ts = self.fac.ts
        return ts.serialize_ros1(msg, msgtype) if self.version == 1 else ts.serialize_cdr(msg, msgtype)

    def write(self, record: Record) -> None:
        if isinstance(record, Scan):
            frame = record.frame_id
            known = self._frames.get(frame)
            if known is None or not np.array_equal(known, record.sensor_pose):
                self._frames[frame] = np.asarray(record.sensor_pose, float).copy()
                msg = self.fac.static_tf(record.stamp, self._frames)
                self._w.write(self._conns['tf_static'], _ns(record.stamp),
                              self._serialize(msg, 'tf2_msgs/msg/TFMessage'))
            self._w.write(self._conns['scan'], _ns(record.stamp),
                          self._serialize(self.fac.scan(record), 'sensor_msgs/msg/LaserScan'))
            self.counts['scans'] += 1
        elif isinstance(record, OdometryPose):
            self._w.write(self._conns['odom'], _ns(record.stamp),
                          self._serialize(self.fac.odometry(record), 'nav_msgs/msg/Odometry'))
            self.counts['odometry'] += 1
        else:
            raise TypeError(f'cannot write {type(record).__name__}')

    def __exit__(self, exc_type, *rest) -> None:
        try:
            self._w.close()
        except BaseException:
            self._target.abort()
            raise
        if exc_type is None:
            self._target.commit()
        else:
            self._target.abort()
