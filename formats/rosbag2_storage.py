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

Salvage (``salvage=True``, the readers' lenient mode) of a bag cut off mid-recording:

- no ``metadata.yaml`` (rosbag2 writes it only when the recording ends), or one that is unreadable
  or incomplete: the topics, types and serialisation formats are reconstructed from the storage
  files in the folder (``*.db3``: the ``topics`` table; ``*.mcap``: the channels and schemas of
  its summary, else of a linear pass), message counts and time span from the storage;
- a ``.db3`` whose pages end early (truncated) or are damaged: opened through a read-only VFS shim
  that makes SQLite take the page count from the file size instead of the header (``_SalvageVFS``),
  so that the rows whose pages are present are read, up to the first damaged page;
- an mcap-storage file without a readable summary / footer: streamed linearly from the start, up
  to the damage (as ``McapReader`` does with a damaged MCAP).

``salvage_notes`` says what was salvaged (``RosbagReader.metadata()`` reports it as anomalies);
the damage itself ends the message stream and is recorded as one located skip by the reader. In
strict mode the same bags give a FormatError naming the file that suggests ``--lenient``.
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

    def __init__(self, path: Path, salvage: bool = False, only: Path | None = None) -> None:
        self.path = Path(path)
        self.only = None if only is None else Path(only)   # salvage from this storage file alone
        self.salvage = bool(salvage)
        self.salvage_notes: list[str] = []      # what salvage reconstructed or worked around
        self._streamed: list[bool] = []          # per mcap file: no usable summary, read linearly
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
        try:
            info = self._metadata()
        except FormatError as err:
            if not self.salvage:
                raise
            self._reconstruct(str(err).removeprefix(f'{self.path / "metadata.yaml"}: ').removesuffix(_LENIENT_META))
            return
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
            if self.salvage:
                self._reconstruct(f'incomplete ({type(err).__name__}: {err})')
                return
            raise FormatError(f'{self.path / "metadata.yaml"}: invalid bag metadata: {type(err).__name__}: {err}'
                              f'{_LENIENT_META}', path=str(self.path)) from err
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
        self._open_storage()

    def _open_storage(self) -> None:
        try:
            if self.storage == 'sqlite3':
                self._open_sqlite()
            else:
                self._open_mcap()
        except BaseException:
            self.close()
            raise

    # -- salvage: no (usable) metadata.yaml -------------------------------------------------------
    def _reconstruct(self, why: str) -> None:
        """Salvage: topics, types, counts and time span from the storage files (module docstring)."""
        files = ([self.only] if self.only is not None else
                 sorted(q for q in self.path.iterdir() if q.is_file() and q.suffix in ('.db3', '.mcap')))
        kinds = {q.suffix for q in files}
        if not files:
            raise FormatError(f'{self.path}: metadata.yaml {why}, and there is no .db3 / .mcap storage file '
                              'to reconstruct the bag from', path=str(self.path))
        if len(kinds) > 1:
            raise FormatError(f'{self.path}: metadata.yaml {why}, and the folder holds both .db3 and .mcap '
                              'files: cannot tell which are the bag', path=str(self.path))
        self.storage = 'sqlite3' if kinds == {'.db3'} else 'mcap'
        self.files = files
        self._open_storage()
        order: dict[str, tuple[str, str]] = {}        # topic -> (type, serialization) in first-seen order
        counts: dict[str, int] = {}
        if self.storage == 'sqlite3':
            for k, db in enumerate(self._dbs):
                for tid, name, msgtype, fmt in self._topic_rows[k]:
                    order.setdefault(name, (msgtype, fmt))
                n_by_id, span = _sqlite_counts(db)
                for tid, name, _m, _f in self._topic_rows[k]:
                    counts[name] = counts.get(name, 0) + n_by_id.get(tid, 0)
                if span is not None:
                    self.start_time = min(self.start_time, span[0])
                    self.end_time = max(self.end_time, span[1] + 1)
        else:
            for k, chans in enumerate(self._channels):
                for cid, (topic, msgtype, enc) in chans.items():
                    order.setdefault(topic, (msgtype, enc))
                for topic, n in self._mcap_counts[k].items():
                    counts[topic] = counts.get(topic, 0) + n
                span = self._mcap_spans[k]
                if span is not None:
                    self.start_time = min(self.start_time, span[0])
                    self.end_time = max(self.end_time, span[1] + 1)
        conns = [Ros2Connection(i + 1, t, m, counts.get(t, 0), f) for i, (t, (m, f)) in enumerate(order.items())]
        if any(c.serialization_format != 'cdr' for c in conns):
            self.close()
            raise FormatError(f'{self.path}: metadata.yaml {why}; the storage holds messages serialised other '
                              f'than as CDR, which salvage does not read', path=str(self.path))
        self.connections = conns
        self.salvage_notes.insert(0, f'metadata.yaml {why}: topics and types reconstructed from '
                                     f'{", ".join(q.name for q in files)} (a recording cut off before its end?)')

    def _metadata(self) -> dict:
        import yaml
        loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
        p = self.path / 'metadata.yaml'
        if not p.is_file():
            raise FormatError(f'{p}: missing (rosbag2 writes it when the recording ends; a recording cut '
                              f'off, e.g. by a power loss, has none){_LENIENT_META}', path=str(p))
        try:
            doc = yaml.load(p.read_bytes(), Loader=loader)
            info = doc['rosbag2_bagfile_information']
            if not isinstance(info, dict):
                raise TypeError('rosbag2_bagfile_information is not a mapping')
            version = int(info.get('version', 0))
        except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as err:
            raise FormatError(f'{p}: cannot read the bag metadata: {type(err).__name__}: {err}{_LENIENT_META}',
                              path=str(p)) from err
        if version > 9:
            raise NotHandled(f'rosbag2 version {version}')
        return info

    def _open_sqlite(self) -> None:
        import apsw
        self._topic_rows = []
        for name in self.files:
            try:
                db, rows = _sqlite_open(name, None)
            except (apsw.Error, UnicodeDecodeError, ValueError, TypeError) as err:
                # a damaged database: sqlite errors, or a topics row whose text is not UTF-8 /
                # whose id is not an integer
                size = _size(name)
                cut = _sqlite_cut(name)
                if self.salvage:
                    try:        # the pages the file still has (header page count ignored)
                        db, rows = _sqlite_open(name, _SalvageVFS.name())
                    except (apsw.Error, UnicodeDecodeError, ValueError, TypeError) as err2:
                        raise FormatError(f'{name}: not a readable sqlite3 bag database ({size} bytes{cut}), '
                                          f'not even leniently: {type(err2).__name__}: {err2}',
                                          path=str(name), offset=size) from err2
                    self.salvage_notes.append(f'{name.name}: damaged sqlite3 database ({size} bytes{cut}; '
                                              f'{type(err).__name__}: {err}): read through the pages present, '
                                              'up to the damage')
                else:
                    raise FormatError(f'{name}: not a readable sqlite3 bag database ({size} bytes{cut}): '
                                      f'{type(err).__name__}: {err}; --lenient reads the rows SQLite can still '
                                      'reach (a bag cut off mid-recording)', path=str(name)) from err
            self._dbs.append(db)
            self._topic_rows.append(rows)
            self._topic_ids.append({n: i for i, n, _t, _f in rows})

    def _open_mcap(self) -> None:
        from mcap.reader import make_reader
        self._channels, self._mcap_counts, self._mcap_spans = [], [], []
        for name in self.files:
            summary = None
            try:
                with open(name, 'rb') as f:
                    summary = make_reader(f).get_summary()
                if summary is None:
                    raise ValueError('the file has no summary section')
            except Exception as err:    # library boundary: truncated / corrupt summary
                if not self.salvage:
                    raise FormatError(f'{name}: the MCAP summary / footer is unreadable ({_size(name)} bytes; '
                                      f'truncated?): {type(err).__name__}: {err}; --lenient streams the '
                                      'messages up to the damage', path=str(name)) from err
                self._open_mcap_streamed(name, err)
                continue
            if not mcap_chunks.usable(summary):
                raise NotHandled(f'{name}: no chunk index')
            ids: dict[str, int] = {}
            chans = {}
            for cid, ch in summary.channels.items():
                if ch.message_encoding != 'cdr' or ids.setdefault(ch.topic, cid) != cid:
                    raise NotHandled(f'{name}: channel {cid}')
                sch = summary.schemas.get(ch.schema_id)
                chans[cid] = (ch.topic, sch.name if sch is not None else '?', ch.message_encoding)
            st = summary.statistics
            counts: dict[str, int] = {}
            span = None
            if st is not None:
                for cid, n in st.channel_message_counts.items():
                    if cid in chans:
                        counts[chans[cid][0]] = counts.get(chans[cid][0], 0) + n
                if st.message_count:
                    span = (st.message_start_time, st.message_end_time)
            self._summaries.append(summary)
            self._streamed.append(False)
            self._topic_ids.append(ids)
            self._channels.append(chans)
            self._mcap_counts.append(counts)
            self._mcap_spans.append(span)

    def _open_mcap_streamed(self, name: Path, err: Exception) -> None:
        """Salvage: an mcap storage file without a readable summary, listed by one linear pass
        (``mcap_chunks.salvage_records``: channels, message counts, time span) up to the damage."""
        schemas: dict[int, str] = {}
        ids: dict[str, int] = {}
        chans = {}
        counts: dict[str, int] = {}
        lo, hi = 2**63 - 1, -1
        damage = None
        with open(name, 'rb') as f:
            try:
                for item in mcap_chunks.salvage_records(f, str(name)):
                    if item[0] == 'message':
                        ch = chans.get(item[1])
                        if ch is not None:
                            counts[ch[0]] = counts.get(ch[0], 0) + 1
                            lo, hi = min(lo, item[2]), max(hi, item[2])
                    elif item[0] == 'schema':
                        schemas[item[1]] = item[2]
                    elif item[1] not in chans:
                        _k, cid, sid, topic, enc = item
                        if enc != 'cdr' or ids.setdefault(topic, cid) != cid:
                            raise NotHandled(f'{name}: channel {cid}')
                        chans[cid] = (topic, schemas.get(sid, '?'), enc)
            except FormatError as e:
                damage = str(e).removeprefix(f'{name}: ')
        if not chans:
            raise FormatError(f'{name}: the MCAP summary is unreadable ({type(err).__name__}: {err}) and no '
                              f'channel could be read linearly either ({damage})', path=str(name)) from err
        self._summaries.append(None)
        self._streamed.append(True)
        self._topic_ids.append(ids)
        self._channels.append(chans)
        self._mcap_counts.append(counts)
        self._mcap_spans.append((lo, hi) if hi >= 0 else None)
        self.salvage_notes.append(f'{name.name}: no readable MCAP summary / footer ({_size(name)} bytes; '
                                  f'{type(err).__name__}: {err}): read linearly up to the damage'
                                  + (f' ({damage})' if damage else ''))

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
            if self._streamed[k]:
                return _closing(f, _streamed_messages(f, self.files[k], ids))
            return _closing(f, mcap_chunks.iter_messages(f, str(self.files[k]), self._summaries[k], ids, on_error,
                                                         located))
        if on_error is not None:
            return self._sqlite_rows_salvaging(k, ids, on_error)
        return self._sqlite_rows(k, ids, located, self._sparse_limit(ids))

    def _sparse_limit(self, ids: dict[int, int]) -> int | None:
        """The message count metadata.yaml declares for the connections ``ids`` (storage topic id
        -> connection id) when they are sparse (at most 1 % of the bag's messages, e.g. /tf_static),
        else None. The messages table has no index on ``topic_id``: finding a sparse topic's rows
        walks the whole table (12 ms of the Intel copy's 34 MB for its one /tf_static message),
        unless the walk along the timestamp index stops once the declared count is found."""
        declared = sum(c.msgcount for c in self.connections if c.id in ids.values())
        total = sum(c.msgcount for c in self.connections)
        return declared if 0 < declared and declared * 100 <= total else None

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

    def _sqlite_rows(self, k: int, ids: dict[int, int], located: bool,
                     limit: int | None = None) -> Iterator[tuple]:
        """(connection id, log time, data) rows of file ``k`` (``located`` changes nothing: see
        ``location``); iterating them may raise ``apsw.Error`` (a damaged database).

        ``limit``: at most that many rows, found along the timestamp index (``_sparse_limit``; with
        a LIMIT SQLite would otherwise scan the table and sort). Without that index (not a rosbag2
        layout), the plain query."""
        import apsw
        case = ' '.join(f'WHEN {int(t)} THEN {int(c)}' for t, c in ids.items())
        where = f'WHERE topic_id IN ({",".join(str(int(t)) for t in ids)}) ORDER BY timestamp'
        q = f'SELECT CASE topic_id {case} END, timestamp, data FROM messages {where}'
        name = self.files[k]
        if limit is not None:
            try:
                return self._dbs[k].execute(f'SELECT CASE topic_id {case} END, timestamp, data FROM messages '
                                            f'INDEXED BY timestamp_idx {where} LIMIT {int(limit)}')
            except apsw.Error:      # no timestamp_idx (prepare fails): the plain query below
                pass
        try:
            # the cursor itself, no generator around it (4 ms of 50 on the Intel copy): an error
            # while iterating it is wrapped by the reader's batch loop (ros_batch.raw_batches)
            return self._dbs[k].execute(q)
        except apsw.Error as err:
            raise FormatError(f'{name}: the messages table is unreadable: {type(err).__name__}: {err}',
                              path=str(name)) from err

    def _sqlite_rows_salvaging(self, k: int, ids: dict[int, int], on_error) -> Iterator[tuple]:
        """Lenient reading of file ``k``: ``_sqlite_rows``, and when a row cannot be read (a damaged
        page) the reading goes on after the damage: the rows after the last one read are listed
        from the timestamp index alone and probed one by one (``SELECT ... WHERE id = ?``) until one
        reads, and the ordered reading resumes there. What was lost is reported once, when the
        file's stream ends, through ``on_error`` (one located skip: the first damaged place, the
        number of unreadable rows). When the index itself is unreadable the stream ends there."""
        import apsw
        db, name = self._dbs[k], self.files[k]
        topics = ",".join(str(int(t)) for t in ids)
        case = ' '.join(f'WHEN {int(t)} THEN {int(c)}' for t, c in ids.items())
        resume_q = (f'SELECT CASE topic_id {case} END, timestamp, data, id FROM messages '
                    f'WHERE topic_id IN ({topics}) AND timestamp >= ? ORDER BY timestamp, id')
        it = self._sqlite_rows(k, ids, False)
        after: tuple[int, int] | None = None      # (timestamp, row id) to resume after
        last = None
        first = None                              # (row id, t, error) of the first damage
        lost = resumed = 0
        end = ''
        try:
            while True:
                try:
                    for row in it:
                        if after is not None and row[1] == after[0] and row[3] <= after[1]:
                            continue
                        last = row
                        yield row
                    return
                except apsw.Error as err:
                    t0, id0 = self._row_key(db, last)
                    if after is not None and (t0, id0) < (after[0], after[1] + 1):
                        # no row read since resuming: the resume row itself fails in the ordered
                        # read (reachable by id, not through the ordered scan): probe after it
                        t0, id0 = after[0], after[1] + 1
                    dmg, n, nxt, probe_err = self._probe_after(db, t0, id0)
                    if first is None:
                        first = (dmg, f'{type(err).__name__}: {err}')
                    lost += n
                    if nxt is None or resumed >= 10_000:
                        end = '; nothing after it could be read' + (f' ({probe_err})' if probe_err else '')
                        return
                    resumed += 1
                    after = (nxt[0], nxt[1] - 1)
                    try:
                        it = db.execute(resume_q, (nxt[0],))
                    except apsw.Error as err2:
                        end = f'; reading could not resume ({type(err2).__name__}: {err2})'
                        return
        finally:
            if first is not None:
                dmg, what = first
                where = (f'row id {dmg[1]} (t={dmg[0] * 1e-9:.3f} s)' if dmg is not None else
                         'a row after the last one read')
                on_error(FormatError(
                    f'{name}: {where}: messages table damaged ({what}): {lost} unreadable row(s) skipped, '
                    f'read around the damage {resumed} time(s){end}', path=str(name)))

    def _row_key(self, db, last) -> tuple[int, int]:
        """(timestamp, row id) of the last row read, or (-1, -1) before the first."""
        if last is None:
            return -1, -1
        if len(last) > 3:
            return int(last[1]), int(last[3])
        try:
            rows = db.execute('SELECT id FROM messages WHERE timestamp = ? AND data = ? ORDER BY id LIMIT 1',
                              (int(last[1]), bytes(last[2]))).fetchall()
        except Exception:   # noqa: BLE001 - then resume after every row of that timestamp
            rows = []
        return int(last[1]), (int(rows[0][0]) if rows else 2**62)

    @staticmethod
    def _probe_after(db, t0: int, id0: int, limit: int = 1_000_000):
        """Where the damage after row (t0, id0) is, from the timestamp index alone: (first row that
        cannot be read or None, number of unreadable rows, (timestamp, id) of the first row after
        them that can be read or None, the index error if listing failed). Rows before the damage
        (of other topics than the query's) read fine and are passed over."""
        start = None
        lost = 0
        try:
            for t, i in db.execute('SELECT timestamp, id FROM messages WHERE timestamp >= ? '
                                   'ORDER BY timestamp, id', (max(t0, -2**63),)):
                if (t, i) <= (t0, id0):
                    continue
                try:
                    db.execute('SELECT topic_id, data FROM messages WHERE id = ?', (i,)).fetchall()
                    ok = True
                except Exception:   # noqa: BLE001 - a damaged page: this row is lost
                    ok = False
                if ok and start is not None:
                    return start, lost, (int(t), int(i)), None
                if not ok:
                    start = start or (int(t), int(i))
                    lost += 1
                    if lost >= limit:
                        break
        except Exception as err:    # noqa: BLE001 - the index is damaged too
            return start, lost, None, f'{type(err).__name__}: {err}'
        return start, lost, None, None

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


_LENIENT_META = ('; --lenient reconstructs the topics and types from the storage files (.db3 / .mcap) '
                 'in the folder')


def _size(path: Path) -> int:
    try:
        return Path(path).stat().st_size
    except OSError:
        return 0


def _sqlite_open(name: Path, vfs: str | None):
    """(apsw connection, [(topic id, name, type, serialization format)]) of one ``.db3``."""
    import apsw
    kw = {} if vfs is None else {'vfs': vfs}
    db = apsw.Connection(f'file:{name}?immutable=1', flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI, **kw)
    try:
        rows = [(int(i), str(n), str(t), str(f)) for i, n, t, f in
                db.execute('SELECT id, name, type, serialization_format FROM topics')]
    except BaseException:
        db.close()
        raise
    return db, rows


def _sqlite_cut(name: Path) -> str:
    """'; the header declares N pages of P bytes = B bytes' when the file is shorter than that."""
    try:
        with open(name, 'rb') as f:
            head = f.read(100)
    except OSError:
        return ''
    if len(head) < 100 or not head.startswith(b'SQLite format 3\x00'):
        return '; not an SQLite database header' if head else '; the file is empty'
    page = int.from_bytes(head[16:18], 'big')
    page = 65536 if page == 1 else page
    pages = int.from_bytes(head[28:32], 'big')
    want = page * pages
    size = _size(name)
    if head[24:28] == head[92:96] and size < want:
        return f'; the header declares {pages} pages of {page} bytes = {want} bytes: truncated at byte {size}'
    return ''


def _sqlite_counts(db) -> tuple[dict[int, int], tuple[int, int] | None]:
    """Salvage: ({topic id: message count}, (first, last log time) or None) of a database, as far
    as it can be read (a damaged table gives what was counted before the damage)."""
    counts: dict[int, int] = {}
    span = None
    try:
        row = db.execute('SELECT min(timestamp), max(timestamp) FROM messages').fetchall()
        if row and row[0][0] is not None:
            span = (int(row[0][0]), int(row[0][1]))
    except Exception:   # noqa: BLE001 - a damaged index: the span stays unknown
        pass
    try:
        for tid in db.execute('SELECT topic_id FROM messages'):
            counts[tid[0]] = counts.get(tid[0], 0) + 1
    except Exception:   # noqa: BLE001 - counted up to the damage
        pass
    return counts, span


class _SalvageVFS:
    """A read-only SQLite VFS over the default one that hides the header's page count: byte 92
    (version-valid-for) is changed on read so that it no longer matches the change counter at byte
    24, and SQLite then takes the database size from the file size (sqlite.org/fileformat2.html,
    "in-header database size"). A truncated file then opens and its remaining pages are read;
    touching a missing or damaged page is an error, which ends the salvaged stream there."""

    _vfs = None
    NAME = 'stsoslam-salvage'

    @classmethod
    def name(cls) -> str:
        if cls._vfs is None:
            import apsw

            class File(apsw.VFSFile):
                def xRead(self, amount, offset):       # noqa: N802 - apsw's method name
                    data = super().xRead(amount, offset)
                    if offset <= 92 < offset + len(data):
                        b = bytearray(data)
                        b[92 - offset] ^= 0xFF
                        data = bytes(b)
                    return data

            class VFS(apsw.VFS):
                def __init__(self, name):
                    super().__init__(name, '')

                def xOpen(self, name, flags):           # noqa: N802
                    return File('', name, flags)

            cls._vfs = VFS(cls.NAME)
        return cls.NAME


def _streamed_messages(f, name: Path, ids: dict[int, int]) -> Iterator[tuple]:
    """Salvage: (connection id, log time, data) of the wanted channels of an MCAP file without a
    summary, in file order (``mcap_chunks.salvage_records``); the damage raises its FormatError."""
    for item in mcap_chunks.salvage_records(f, str(name)):
        if item[0] == 'message':
            cid = ids.get(item[1])
            if cid is not None:
                yield cid, item[2], item[3]
