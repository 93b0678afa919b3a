"""ROS 2 bag folders read without rosbags' per-message iteration (the reader's fast path).

rosbags' ``AnyReader`` on a ROS 2 bag parses ``metadata.yaml``, opens every storage file (for
sqlite3: queries that scan the message table) and yields one (Connection, time, bytes) tuple per
message through its generators; on the Intel copy that opening alone was about half of the
library's whole iteration time. ``Ros2Bag`` reads the same things directly:

- ``metadata.yaml`` (the same keys rosbags reads: ``topics_with_message_count`` -> connections
  numbered 1.. in that order, with their message counts; ``starting_time`` / ``duration`` -> start
  and end time, end = start + duration + 1 ns as rosbags has it);
- sqlite3 storage: the ``messages`` table of each ``.db3`` through ``apsw`` (the sqlite binding
  rosbags itself uses; on the Intel copy its row iteration costs 0.045 s CPU where the stdlib
  ``sqlite3`` module needs 0.072 s), one ``SELECT`` per file in log-time order for the wanted
  topics (``ORDER BY timestamp``, rosbags' order), the file's topic ids mapped to connection ids
  in SQL so that the rows come out as the readers' (connection id, log time ns, bytes) tuples;
- mcap storage: the chunk walk of ``formats.mcap_chunks`` over each file's summary.

Several storage files (a split bag) are merged by log time. Anything this does not handle --
compressed bags, storage other than uncompressed sqlite3 / indexed mcap, serialisation other than
CDR, a topic with two types -- raises ``NotHandled`` from ``open()`` and the caller uses rosbags.
rosbags stays the generic deserialiser (``deserialize``, built on first use from the bag's own
message definitions) for messages the layout decoders in ``ros_messages`` do not cover.

Errors of the storage (a damaged database, a bad chunk) are FormatErrors naming the file; for
sqlite3 the message's row id in the ``messages`` table is the per-message location.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path, PurePath
from typing import Callable, Iterator

from . import mcap_chunks
from .errors import FormatError


class NotHandled(Exception):
    """The bag needs rosbags' reader (compressed, another storage plugin, ...)."""


@dataclass
class Ros2Connection:
    """The fields of a rosbags ``Connection`` the bag reader uses."""
    id: int
    topic: str
    msgtype: str
    msgcount: int
    serialization_format: str = 'cdr'


class Ros2Bag:
    """A ROS 2 bag folder (``metadata.yaml`` + storage files); see the module docstring.

    Args:
        path: the bag folder.
    """

    is2 = True

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.connections: list[Ros2Connection] = []
        self.storage = ''
        self.files: list[Path] = []
        self.start_time = 2**63 - 1
        self.end_time = 0
        self._dbs: list = []             # apsw connections (sqlite3)
        self._summaries: list = []       # mcap summaries (mcap)
        self._topic_ids: list[dict[str, int]] = []    # per file: topic name -> storage topic id
        self._any = None                 # rosbags AnyReader, opened on first generic decode

    # -- opening -------------------------------------------------------------------------------
    def open(self) -> None:
        """Parse ``metadata.yaml`` and open the storage files.

        Raises:
            NotHandled: the bag needs rosbags (module docstring).
            FormatError: the metadata or a storage file is unreadable.
        """
        info = self._metadata()
        self.storage = info.get('storage_identifier')
        if self.storage not in ('sqlite3', 'mcap'):
            raise NotHandled(f'storage {self.storage!r}')
        mode = str(info.get('compression_mode') or '').lower()
        if (info.get('compression_format') or None) or mode not in ('', 'none'):
            raise NotHandled('compressed bag')
        try:
            names = [self.path / PurePath(x).name for x in info['relative_file_paths']]
            conns = []
            for idx, x in enumerate(info['topics_with_message_count']):
                tm = x['topic_metadata']
                conns.append(Ros2Connection(idx + 1, str(tm['name']), str(tm['type']), int(x['message_count']),
                                            str(tm['serialization_format'])))
            count = int(info['message_count'])
            start = int(info['starting_time']['nanoseconds_since_epoch'])
            duration = int(info['duration']['nanoseconds'])
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise FormatError(f'{self.path / "metadata.yaml"}: invalid bag metadata: {type(err).__name__}: {err}',
                              path=str(self.path)) from err
        if any(c.serialization_format != 'cdr' for c in conns):
            raise NotHandled('serialization other than CDR')
        by_topic: dict[str, str] = {}
        for c in conns:
            if by_topic.setdefault(c.topic, c.msgtype) != c.msgtype:
                raise NotHandled(f'topic {c.topic} with two types')
        missing = [str(n) for n in names if not n.is_file()]
        if missing:
            raise FormatError(f'{self.path}: storage file(s) listed in metadata.yaml are missing: '
                              f'{", ".join(missing)}', path=str(self.path))
        self.connections, self.files = conns, names
        if count:
            self.start_time, self.end_time = start, start + duration + 1
        try:
            if self.storage == 'sqlite3':
                self._open_sqlite()
            else:
                self._open_mcap()
        except BaseException:
            self.close()
            raise

    def _metadata(self) -> dict:
        import yaml
        loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
        p = self.path / 'metadata.yaml'
        try:
            doc = yaml.load(p.read_bytes(), Loader=loader)
            info = doc['rosbag2_bagfile_information']
            if not isinstance(info, dict):
                raise TypeError('rosbag2_bagfile_information is not a mapping')
            version = int(info.get('version', 0))
        except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as err:
            raise FormatError(f'{p}: cannot read the bag metadata: {type(err).__name__}: {err}',
                              path=str(p)) from err
        if version > 9:
            raise NotHandled(f'rosbag2 version {version}')
        return info

    def _open_sqlite(self) -> None:
        import apsw
        for name in self.files:
            try:
                db = apsw.Connection(f'file:{name}?immutable=1',
                                     flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
                self._dbs.append(db)
                ids = {str(n): int(i) for i, n in db.execute('SELECT id, name FROM topics')}
            except (apsw.Error, UnicodeDecodeError, ValueError, TypeError) as err:
                # a damaged database: sqlite errors, or a topics row whose text is not UTF-8 /
                # whose id is not an integer
                raise FormatError(f'{name}: not a readable sqlite3 bag database: {type(err).__name__}: {err}',
                                  path=str(name)) from err
            self._topic_ids.append(ids)

    def _open_mcap(self) -> None:
        from mcap.reader import make_reader
        for name in self.files:
            try:
                with open(name, 'rb') as f:
                    summary = make_reader(f).get_summary()
            except Exception as err:    # library boundary: truncated / corrupt summary
                raise NotHandled(f'{name}: summary unreadable ({err})') from err
            if not mcap_chunks.usable(summary):
                raise NotHandled(f'{name}: no chunk index')
            ids: dict[str, int] = {}
            for cid, ch in summary.channels.items():
                if ch.message_encoding != 'cdr' or ids.setdefault(ch.topic, cid) != cid:
                    raise NotHandled(f'{name}: channel {cid}')
            self._summaries.append(summary)
            self._topic_ids.append(ids)

    def close(self) -> None:
        for db in self._dbs:
            try:
                db.close()
            except Exception:   # noqa: BLE001 - closing must not mask the real error
                pass
        self._dbs = []
        if self._any is not None:
            try:
                self._any.close()
            except Exception:   # noqa: BLE001
                pass
            self._any = None

    # -- messages ------------------------------------------------------------------------------
    def messages_ids(self, conns, on_error: Callable[[FormatError], None] | None = None,
                     located: bool = False) -> Iterator[tuple]:
        """(connection id, log time ns, bytes) of ``conns`` in log-time order over all files.

        ``on_error``: lenient reading of mcap storage (an unreadable chunk is skipped, see
        ``mcap_chunks.iter_messages``); a damaged sqlite3 database raises from the iterator.
        ``located``: for mcap storage, two more fields per item for ``location(item)`` (the chunk's
        byte offset and the record's offset in it); sqlite3 rows are located on demand."""
        want = {c.topic: c.id for c in conns}
        its = [self._file_messages(k, want, on_error, located) for k in range(len(self.files))]
        if len(its) == 1:
            return its[0]
        return heapq.merge(*its, key=itemgetter(1))

    def _file_messages(self, k: int, want: dict[str, int], on_error, located: bool) -> Iterator[tuple]:
        ids = {self._topic_ids[k][t]: cid for t, cid in want.items() if t in self._topic_ids[k]}
        if not ids:
            return iter(())
        if self.storage == 'mcap':
            f = open(self.files[k], 'rb')
            return _closing(f, mcap_chunks.iter_messages(f, str(self.files[k]), self._summaries[k], ids, on_error,
                                                         located))
        return self._sqlite_rows(k, ids, located)

    def location(self, item: tuple) -> str:
        """Where a message (a ``messages_ids`` item) sits in the bag; '' when unknown.

        mcap storage: from the located item's chunk fields. sqlite3: its row id, looked up only
        when asked (an error is being reported) by topic, log time and payload -- selecting the id
        with every row costs 12 % of the raw iteration."""
        if self.storage == 'mcap':
            return mcap_chunks.chunk_location(item) if len(item) > 3 else ''
        cid, t, data = item[:3]
        topic = next((c.topic for c in self.connections if c.id == cid), None)
        for k, ids in enumerate(self._topic_ids):
            tid = ids.get(topic)
            if tid is None:
                continue
            try:
                rows = self._dbs[k].execute('SELECT id FROM messages WHERE topic_id = ? AND timestamp = ? AND '
                                            'data = ? ORDER BY id LIMIT 1', (tid, int(t), bytes(data))).fetchall()
            except Exception:   # noqa: BLE001 - only for an error message
                return ''
            if rows:
                where = f'row id {rows[0][0]} of the messages table'
                return where + (f' of {self.files[k].name}' if len(self.files) > 1 else '')
        return ''

    def _sqlite_rows(self, k: int, ids: dict[int, int], located: bool) -> Iterator[tuple]:
        """(connection id, log time, data) rows of file ``k`` (``located`` changes nothing: see
        ``location``); iterating them may raise ``apsw.Error`` (a damaged database)."""
        import apsw
        case = ' '.join(f'WHEN {int(t)} THEN {int(c)}' for t, c in ids.items())
        q = (f'SELECT CASE topic_id {case} END, timestamp, data FROM messages '
             f'WHERE topic_id IN ({",".join(str(int(t)) for t in ids)}) ORDER BY timestamp')
        name = self.files[k]
        try:
            # the cursor itself, no generator around it (4 ms of 50 on the Intel copy): an error
            # while iterating it is wrapped by the reader's batch loop (ros_batch.raw_batches)
            return self._dbs[k].execute(q)
        except apsw.Error as err:
            raise FormatError(f'{name}: the messages table is unreadable: {type(err).__name__}: {err}',
                              path=str(name)) from err

    # -- generic decoding (rosbags) --------------------------------------------------------------
    def deserialize(self, raw: bytes, msgtype: str):
        """rosbags' CDR deserialiser with the bag's own type definitions (opened on first use)."""
        if self._any is None:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
            r = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            r.open()
            self._any = r
        return self._any.deserialize(raw, msgtype)


def _closing(f, it: Iterator[tuple]) -> Iterator[tuple]:
    try:
        yield from it
    finally:
        f.close()
