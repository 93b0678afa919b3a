"""CARMEN text logs (``.clf``/``.log``, optionally ``.gz``): reader and writer.

Records read (everything else that looks like a CARMEN message name, e.g. ``NEFF``,
``TRUEPOS``, ``SYNC``, is counted in ``metadata().extra['ignored']`` and skipped):

- ``FLASER`` / ``RLASER`` (old style)::

      FLASER n r1 .. rn x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp

- ``ROBOTLASER1`` / ``ROBOTLASER2`` (new style)::

      ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode
                  n r1..rn n_rem rem1..rem_nrem laser_x laser_y laser_theta robot_x robot_y robot_theta
                  tv rv forward_safety side_safety turn_axis ipc_timestamp ipc_hostname logger_timestamp

- ``ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp``
- ``PARAM name value host timestamp``: ``robot_frontlaser_offset``, ``robot_frontlaser_side_offset``,
  ``robot_frontlaser_angular_offset`` (and the ``rearlaser`` ones) give the sensor pose.
- ``#`` comments and blank lines.

Policies (documented choices):

- ``Scan.stamp`` / ``OdometryPose.stamp`` is the IPC (acquisition) stamp, which the benchmark
  relation files refer to; the logger's stamp is kept in ``logger_stamp``.
- Old-style lasers carry no field of view. The beam rule: n beams start at -90 deg; 181 beams are
  1 deg apart, 361 and 360 beams 0.5 deg apart; any other count (notably 180) is spread over
  exactly 180 deg (``angle_increment = pi / (n - 1)``), which is what the Intel bag's converter did
  with the 180 FLASER readings, so the two Intel copies give the same beam angles. A PARAM
  ``laser_front_laser_resolution`` / ``laser_frontlaser_resolution`` (degrees) overrides the step.
- Ranges at or above ``range_max`` (CARMEN's default 80 m; the Intel log prints no-returns as
  81.83 m) are no-returns (``Scan.valid`` is False for them). CARMEN has no minimum range; we use
  0.1 m, the Intel bag's ``range_min``. Both are options.
- ``odometry='both'`` (default): each ``ODOM`` line is an ``OdometryPose``, and each laser line's
  odometry triple (old style ``odom_x odom_y odom_theta``, new style the robot pose) is emitted as
  an ``OdometryPose`` at the scan stamp, just before the scan, so pairing needs no interpolation.
  ``'odom'`` keeps only ODOM lines, ``'laser'`` only the laser lines' copies (use it for the
  GMapping-corrected Radish logs whose ODOM stamps are unusable, e.g. orebro).
- Only the front laser (``FLASER``, ``ROBOTLASER1``) is read unless ``laser='rear'`` or ``'all'``.
- Numbers must be finite and ranges >= 0: CARMEN never writes NaN/inf, so they mean corruption.
- Time order: see ``formats.common`` (bounded reorder window, reversals are errors / skipped).
"""
from __future__ import annotations

import gzip
import math
import warnings
import zlib
from pathlib import Path
from typing import Iterator

import numpy as np

from stsoslam_offline.geometry import between, compose, interpolate_pose, wrap_angle
from stsoslam_offline.types import OdometryPose, Scan, SourceRef

from .base import LogMetadata, Record
from .common import (DEFAULT_REORDER_WINDOW_S, AtomicTarget, ReaderBase, TimeOrderer,
                     check_scan_values, make_odometry, make_scan, ordered, source_at_line)
from .errors import FormatError

DEFAULT_RANGE_MAX_M = 80.0
DEFAULT_RANGE_MIN_M = 0.1
_TWO_PI = 2.0 * math.pi
NL = b'\n'
BAD_LINE = '\x00 not ASCII text'    # placeholder of a line that is not ASCII text (formats.carmen._blocks)
_FRONT = {'FLASER', 'ROBOTLASER1'}
_REAR = {'RLASER', 'ROBOTLASER2'}


def beam_geometry(n: int, resolution_deg: float | None = None) -> tuple[float, float]:
    """(angle_min, angle_increment) [rad] for an old-style laser line with ``n`` beams (rule above)."""
    if resolution_deg is not None and resolution_deg > 0:
        inc = math.radians(resolution_deg)
    elif n == 181:
        inc = math.radians(1.0)
    elif n in (360, 361):
        inc = math.radians(0.5)
    else:
        inc = math.pi / (n - 1) if n > 1 else math.pi
    return -math.pi / 2, inc


def _is_name(tok: str) -> bool:
    return tok[:1].isalpha() and all(c.isalnum() or c == '_' for c in tok)


def _open_binary(path: Path):
    with open(path, 'rb') as f:
        magic = f.read(2)
    if magic == b'\x1f\x8b':
        return gzip.open(path, 'rb')
    return open(path, 'rb')


class CarmenReader(ReaderBase):
    """Streaming CARMEN reader (module docstring for the policies).

    Args:
        path: the log (plain or gzip, detected by its magic bytes).
        lenient: skip bad lines (counted and located in ``metadata().skipped``) instead of raising.
        odometry: 'both' | 'odom' | 'laser' (module docstring).
        laser: 'front' | 'rear' | 'all'.
        range_max: no-return threshold [m] (default 80).
        range_min: [m] (default 0.1).
        reorder_window_s: how late a record may be and still be put in place [s].
    """

    format_name = 'carmen'

    def __init__(self, path, *, lenient: bool = False, odometry: str = 'both', laser: str = 'front',
                 range_max: float | None = None, range_min: float | None = None,
                 reorder_window_s: float = DEFAULT_REORDER_WINDOW_S, scan_topic: str | None = None,
                 odom_topic: str | None = None, **unknown) -> None:
        super().__init__(path, lenient=lenient, reorder_window_s=reorder_window_s)
        if unknown:
            raise FormatError(f'{path}: unknown CARMEN reader option(s): {", ".join(sorted(unknown))}',
                              path=str(path))
        if odometry not in ('both', 'odom', 'laser'):
            raise FormatError(f"{path}: odometry must be 'both', 'odom' or 'laser', not {odometry!r}",
                              path=str(path))
        if laser not in ('front', 'rear', 'all'):
            raise FormatError(f"{path}: laser must be 'front', 'rear' or 'all', not {laser!r}",
                              path=str(path))
        self.odometry_mode = odometry
        self.laser_mode = laser
        self.range_max = DEFAULT_RANGE_MAX_M if range_max is None else float(range_max)
        self.range_min = DEFAULT_RANGE_MIN_M if range_min is None else float(range_min)
        self.params: dict[str, str] = {}
        self._geo_cache: dict = {}
        self.ignored: dict[str, int] = {}
        self.lines_read = 0
        self.bytes_read = 0

    def open(self) -> None:
        if not self.path.is_file():
            raise FormatError(f'{self.path}: no such file', path=str(self.path))
        super().open()

    # -- parsing -----------------------------------------------------------------------------
    def _sensor_pose(self, rear: bool) -> np.ndarray:
        key = 'rearlaser' if rear else 'frontlaser'
        p = self.params

        def num(name: str, default: float) -> float:
            try:
                v = float(p.get(f'robot_{key}_{name}', default))
            except ValueError:
                return default
            return v if math.isfinite(v) else default

        x = num('offset', 0.0)
        y = num('side_offset', 0.0)
        th = num('angular_offset', 0.0) + (math.pi if rear else 0.0)
        return np.array([x, y, float(wrap_angle(th))])

    def _resolution_deg(self) -> float | None:
        for k in ('laser_front_laser_resolution', 'laser_frontlaser_resolution'):
            if k in self.params:
                try:
                    v = float(self.params[k])
                except ValueError:
                    continue
                if math.isfinite(v) and v > 0:
                    return v
        return None

    def _raw_records(self) -> Iterator[Record]:
        path = self.path
        spath = str(path)
        want_odom = self.odometry_mode in ('both', 'odom')
        want_laser_odom = self.odometry_mode in ('both', 'laser')
        kinds = {'front': _FRONT, 'rear': _REAR, 'all': _FRONT | _REAR}[self.laser_mode]
        skips = self.skips
        line_no = 0
        geo_cache = self._geo_cache
        ignored = self.ignored
        flaser_fast = 'FLASER' in kinds
        for first, lines, bad in self._blocks():
            pre = self._flaser_block(lines) if flaser_fast else {}
            for line_no, line in enumerate(lines, start=first + 1):
                if line.startswith('ODOM '):
                    # fast path for the commonest line (CARMEN text >= 20 MB/s)
                    if not want_odom:
                        continue
                    tokens = line.split()
                    if len(tokens) == 10:
                        try:
                            x, y, th = float(tokens[1]), float(tokens[2]), float(tokens[3])
                            st, lg = float(tokens[7]), float(tokens[9])
                        except ValueError:
                            x = math.nan
                        if (x - x == 0.0 and y - y == 0.0 and th - th == 0.0 and st - st == 0.0
                                and lg - lg == 0.0):
                            yield make_odometry(st, np.array((x, y, (th + math.pi) % _TWO_PI - math.pi)),
                                                source_at_line(spath, line_no), lg)
                            continue
                    try:
                        yield self._odom(tokens, spath, line_no)
                    except FormatError as err:
                        skips.bad(err, f'{path}:{line_no}')
                    continue
                if flaser_fast and line.startswith('FLASER '):
                    # the commonest laser line of old-style logs: parsed with its block (one
                    # np.loadtxt, ``_flaser_block``) when it could be, else on its own; no head
                    # split, no generator
                    row = pre.get(line_no - first - 1)
                    try:
                        if row is not None:
                            yield from self._flaser_row(row, spath, line_no, want_laser_odom)
                        else:
                            yield from self._laser('FLASER', line.split(), spath, line_no, want_laser_odom)
                    except FormatError as err:
                        skips.bad(err, f'{path}:{line_no}')
                    continue
                head = line.split(None, 1)
                if not head:
                    continue
                kw = head[0]
                if line is BAD_LINE:
                    skips.bad(bad[line_no], f'{path}:{line_no}')
                    continue
                if kw in ignored:               # NEFF, TRUEPOS, SYNC, ...: counted, not split further
                    ignored[kw] += 1
                    continue
                if kw[0] == '#':
                    continue
                tokens = line.split()
                try:
                    if kw == 'ODOM':
                        if want_odom:
                            yield self._odom(tokens, spath, line_no)
                    elif kw in kinds:
                        yield from self._laser(kw, tokens, spath, line_no, want_laser_odom)
                    elif kw == 'PARAM':
                        if len(tokens) < 3:
                            raise FormatError(f'{path}:{line_no}: PARAM needs a name and a value, '
                                              f'got {len(tokens) - 1} field(s)', path=spath, line=line_no)
                        self.params[tokens[1]] = tokens[2]
                        geo_cache.clear()
                    elif _is_name(kw) and kw.upper() == kw:
                        ignored[kw] = 1
                    else:
                        shown = kw if len(kw) <= 20 else kw[:20] + '...'
                        raise FormatError(f'{path}:{line_no}: not a CARMEN record (starts with {shown!r})',
                                          path=spath, line=line_no)
                except FormatError as err:
                    skips.bad(err, f'{path}:{line_no}')
        self.lines_read = line_no

    def _blocks(self) -> Iterator[tuple[int, list[str], dict]]:
        """(number of the block's first line - 1, its lines, bad lines) per 1 MiB block of the file
        (flat memory, no per-line I/O calls or generator steps). A line that is not ASCII text comes
        as ``BAD_LINE`` with its FormatError in the dict under its line number, so that errors are
        still met in line order."""
        path, spath = self.path, str(self.path)
        try:
            f = _open_binary(path)
        except OSError as err:
            raise FormatError(f'{path}: cannot open: {err}', path=spath) from err
        line_no = 0
        tail = b''
        with f:
            while True:
                try:
                    block = f.read(1 << 20)
                except (OSError, EOFError, zlib.error) as err:
                    at = line_no + tail.count(NL) + 1
                    raise FormatError(f'{path}:{at}: compressed data is '
                                      f'corrupt or truncated ({type(err).__name__}: {err})',
                                      path=spath, line=at) from err
                self.bytes_read += len(block)
                if block:
                    data = tail + block
                    cut = data.rfind(NL) + 1
                    if cut == 0:
                        tail = data
                        continue
                    data, tail = data[:cut], data[cut:]
                else:
                    data, tail = tail, b''
                    if not data:
                        break
                try:
                    text = data.decode('ascii')
                    lines = text.splitlines()
                except UnicodeDecodeError:
                    lines = None
                bad: dict = {}
                if lines is None or len(lines) != data.count(NL) + (not data.endswith(NL)):
                    # non-ASCII bytes or stray CR/FF separators: line by line
                    body = data[:-1] if data.endswith(NL) else data
                    lines = []
                    for k, raw in enumerate(body.split(NL), start=line_no + 1):
                        try:
                            lines.append(raw.decode('ascii'))
                        except UnicodeDecodeError as err:
                            lines.append(BAD_LINE)
                            bad[k] = FormatError(f'{path}:{k}: not CARMEN text (non-ASCII byte at '
                                                 f'column {err.start + 1})', path=spath, line=k)
                yield line_no, lines, bad
                line_no += len(lines)
                if not block:
                    break

    def _lines(self) -> Iterator[tuple[int, str]]:
        """(line number, text) pairs (``BAD_LINE`` for a non-ASCII line, recorded as skipped)."""
        for first, lines, bad in self._blocks():
            for line_no, line in enumerate(lines, start=first + 1):
                if line is BAD_LINE:
                    self.skips.bad(bad[line_no], f'{self.path}:{line_no}')
                yield line_no, line

    @staticmethod
    def _floats(tokens: list[str], spath: str, line_no: int, kw: str) -> np.ndarray:
        try:
            v = np.array(tokens, dtype=float)
        except ValueError:
            bad = next((t for t in tokens if not _is_float(t)), '?')
            raise FormatError(f'{spath}:{line_no}: {kw}: non-numeric field {bad[:20]!r}',
                              path=spath, line=line_no) from None
        return v

    def _odom(self, tokens: list[str], spath: str, line_no: int) -> OdometryPose:
        if len(tokens) != 10:
            raise FormatError(f'{spath}:{line_no}: ODOM needs 10 fields '
                              f'(ODOM x y theta tv rv accel ipc_ts host logger_ts), got {len(tokens)}',
                              path=spath, line=line_no)
        v = self._floats(tokens[1:7] + tokens[7:8] + tokens[9:10], spath, line_no, 'ODOM')
        if not np.isfinite(v).all():
            raise FormatError(f'{spath}:{line_no}: ODOM has a non-finite number', path=spath, line=line_no)
        pose = np.array([v[0], v[1], float(wrap_angle(v[2]))])
        return OdometryPose(float(v[6]), pose, SourceRef(spath, line=line_no), float(v[7]))

    @staticmethod
    def _flaser_block(lines: list[str]) -> dict[int, np.ndarray]:
        """{index in ``lines``: parsed numbers} of a block's FLASER lines, parsed together.

        Lines with the same number of separators are parsed by one ``np.loadtxt`` (numpy's C text
        parser: 14 us against 35 us per 181-beam line for split + ``np.array``), the host column
        left out, so a row is ``[count, ranges..., x, y, theta, odom x, odom y, odom theta, ipc
        stamp, logger stamp]``. A group with anything unusual -- a non-numeric field, a different
        field count, a count that disagrees with the fields -- is left out and its lines go through
        the per-line path (``_laser``), which gives the located errors."""
        groups: dict[int, list[int]] = {}
        for i, line in enumerate(lines):
            # single spaces only (then fields = spaces + 1); anything else: the per-line path
            if line.startswith('FLASER ') and '\t' not in line and '  ' not in line and line[-1] != ' ':
                groups.setdefault(line.count(' '), []).append(i)
        out: dict[int, np.ndarray] = {}
        for seps, idx in groups.items():
            nf = seps + 1                       # fields, if single spaces separate them
            n = nf - 11
            if len(idx) < 8 or n < 1:
                continue
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter('ignore')
                    arr = np.loadtxt([lines[i] for i in idx], dtype=np.float64, comments=None,
                                     usecols=[c for c in range(1, nf) if c != nf - 2], ndmin=2)
            except ValueError:
                continue
            if arr.shape != (len(idx), nf - 2):
                continue
            ok = np.flatnonzero(arr[:, 0] == n)
            for k in ok.tolist():
                out[idx[k]] = arr[k]
        return out

    def _flaser_row(self, row: np.ndarray, spath: str, line_no: int, want_odom: bool) -> tuple[Record, ...]:
        """The records of a FLASER line parsed by ``_flaser_block`` (same rules as ``_laser``)."""
        n = int(row[0])
        ranges = row[1:n + 1].copy()        # a kept scan must not pin its block's array
        tail = row[n + 1:]
        checked = math.isfinite(_sum(row)) and _min(ranges) >= 0.0   # all finite, none < 0
        if not checked and not np.isfinite(tail).all():
            raise FormatError(f'{spath}:{line_no}: FLASER pose or stamp is not finite', path=spath, line=line_no)
        ox, oy, oth, stamp, logger = tail[3:8].tolist()
        key = (n, False)
        geo = self._geo_cache.get(key)
        if geo is None:     # cached: PARAM lines clear the cache
            geo = self._geo_cache[key] = (*beam_geometry(n, self._resolution_deg()), self._sensor_pose(False))
        amin, inc, sensor = geo
        src = source_at_line(spath, line_no)
        scan = make_scan(stamp, ranges, amin, inc, self.range_min, self.range_max, sensor, src, None, logger, 'laser')
        if not checked and not check_scan_values(scan, False, self.skips):
            return ()
        if want_odom:
            return make_odometry(stamp, np.array((ox, oy, (oth + math.pi) % _TWO_PI - math.pi)), src, logger), scan
        return (scan,)

    def _laser(self, kw: str, tokens: list[str], spath: str, line_no: int,
               want_odom: bool) -> tuple[Record, ...]:
        """The records of one laser line: (odometry, scan), (scan,), or () when the scan is skipped."""
        rear = kw in _REAR
        if kw in ('FLASER', 'RLASER'):
            if len(tokens) < 2:
                raise FormatError(f'{spath}:{line_no}: {kw} without a reading count', path=spath, line=line_no)
            n = _count(tokens[1], spath, line_no, kw)
            expected = n + 11
            if len(tokens) != expected:
                raise FormatError(f'{spath}:{line_no}: {kw} with {n} readings needs {expected} fields, '
                                  f'got {len(tokens)}', path=spath, line=line_no)
            tokens[n + 9] = tokens[n + 8]     # the host becomes a copy of the IPC stamp: all numeric
            v = self._floats(tokens[2:], spath, line_no, kw)     # ranges, 6 pose values, ipc, ipc, logger
            ranges = v[:n]
            tail = v[n:]
            checked = n > 0 and math.isfinite(_sum(v)) and _min(ranges) >= 0.0   # all finite, none < 0
            if not checked and not np.isfinite(tail).all():
                raise FormatError(f'{spath}:{line_no}: {kw} pose or stamp is not finite', path=spath, line=line_no)
            ox, oy, oth, stamp, _ipc, logger = tail[3:9].tolist()
            odom = np.array((ox, oy, (oth + math.pi) % _TWO_PI - math.pi))
            key = (n, rear)
            geo = self._geo_cache.get(key)
            if geo is None:     # cached: PARAM lines clear the cache
                geo = self._geo_cache[key] = (*beam_geometry(n, None if rear else self._resolution_deg()),
                                              self._sensor_pose(rear))
            amin, inc, sensor = geo
            rmax = self.range_max
            intens = None
        else:  # ROBOTLASER1/2
            if len(tokens) < 10:
                raise FormatError(f'{spath}:{line_no}: {kw} needs at least 10 fields, got {len(tokens)}',
                                  path=spath, line=line_no)
            n = _count(tokens[8], spath, line_no, kw)
            if len(tokens) < 10 + n:
                raise FormatError(f'{spath}:{line_no}: {kw} with {n} readings needs more than {9 + n} '
                                  f'fields, got {len(tokens)}', path=spath, line=line_no)
            nr = _count(tokens[9 + n], spath, line_no, kw)
            expected = n + nr + 24
            if len(tokens) != expected:
                raise FormatError(f'{spath}:{line_no}: {kw} with {n} readings and {nr} remissions needs '
                                  f'{expected} fields, got {len(tokens)}', path=spath, line=line_no)
            # one parse of every numeric field: the host becomes a copy of the IPC stamp and the
            # two fields that were never numbers by contract (laser type, remission mode) zeros
            q = 10 + n + nr                       # first field after the remissions: laser x
            tokens[q + 12] = tokens[q + 11]
            tokens[1] = tokens[7] = '0'
            v = self._floats(tokens[1:], spath, line_no, kw)     # v[i - 1] is field i
            total = _sum(v)
            finite = math.isfinite(total)
            if not finite:
                rest = v[9 + n:]
                if not (np.isfinite(v[1:6]).all() and np.isfinite(rest).all()):
                    raise FormatError(f'{spath}:{line_no}: {kw} has a non-finite number', path=spath,
                                      line=line_no)
            amin, fov, inc, rmax = float(v[1]), float(v[2]), float(v[3]), float(v[4])
            if not inc > 0:
                raise FormatError(f'{spath}:{line_no}: {kw} angular resolution {inc} must be > 0',
                                  path=spath, line=line_no)
            want_n = fov / inc + 1.0
            if n > 1 and abs(n - want_n) > 1.01:
                raise FormatError(f'{spath}:{line_no}: {kw} has {n} readings but fov {fov:.6g} rad at '
                                  f'{inc:.6g} rad steps implies {want_n:.1f}', path=spath, line=line_no)
            ranges = v[8:8 + n]
            intens = v[9 + n:9 + n + nr] if nr == n and nr > 0 else None
            lx, ly, lth, rx, ry, rth = v[q - 1:q + 5].tolist()
            stamp, logger = float(v[q + 10]), float(v[q + 12])
            # sensor = between(robot, laser), in scalars (geometry.between's formula)
            c, s_ = math.cos(rth), math.sin(rth)
            dx, dy = lx - rx, ly - ry
            sensor = np.array((c * dx + s_ * dy, -s_ * dx + c * dy,
                               (lth - rth + math.pi) % _TWO_PI - math.pi))
            odom = np.array((rx, ry, (rth + math.pi) % _TWO_PI - math.pi))
            if not rmax > 0:
                rmax = self.range_max
            checked = finite and n > 0 and _min(ranges) >= 0.0
        src = source_at_line(spath, line_no)
        scan = make_scan(stamp, ranges, amin, inc, self.range_min, rmax, sensor, src, intens, logger,
                         'rear_laser' if rear else 'laser')
        if not checked and not check_scan_values(scan, False, self.skips):
            return ()
        if want_odom:
            return make_odometry(stamp, odom, src, logger), scan
        return (scan,)

    # -- public ------------------------------------------------------------------------------
    def records(self) -> Iterator[Record]:
        """Scans and odometry poses in stamp order (module docstring for the policies)."""
        if not self._open:
            raise FormatError(f'{self.path}: reader is not open (use it as a context manager)',
                              path=str(self.path))
        self._new_skips()
        self.params = {}
        self.ignored = {}
        self.bytes_read = 0
        orderer = TimeOrderer(self.reorder_window_s, self.skips)
        yield from ordered(self._raw_records(), orderer)
        n = orderer.counter         # records released (every record pushed is released)
        self.reordered = orderer.reordered
        if n == 0 and not self.params and not self.ignored:
            what = 'the file is empty' if self.bytes_read == 0 else 'no CARMEN record found'
            err = FormatError(f'{self.path}:{max(self.lines_read, 1)}: {what} (no ODOM, FLASER, RLASER, '
                              'ROBOTLASER1 or PARAM lines)', path=str(self.path), line=max(self.lines_read, 1))
            if not self.lenient or self.skips.total == 0:
                raise err

    def metadata(self) -> LogMetadata:
        meta = self._base_metadata()
        meta.extra['ignored'] = dict(self.ignored)
        meta.extra['params'] = len(self.params)
        meta.extra['odometry_source'] = self.odometry_mode
        return meta


# the ufunc reductions themselves: ndarray.sum() / .min() go through numpy's Python-level wrappers
_sum, _min = np.add.reduce, np.minimum.reduce


def _is_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _count(tok: str, spath: str, line_no: int, kw: str) -> int:
    try:
        n = int(tok)
    except ValueError:
        raise FormatError(f'{spath}:{line_no}: {kw}: reading count {tok[:20]!r} is not an integer',
                          path=spath, line=line_no) from None
    if n < 0 or n > 100000:
        raise FormatError(f'{spath}:{line_no}: {kw}: reading count {n} out of range', path=spath, line=line_no)
    return n


# ---------------------------------------------------------------------------------------------
def _g(x: float) -> str:
    """Shortest text that reads back to the same float64."""
    return repr(float(x))


class CarmenWriter:
    """Writes ``ROBOTLASER1`` + ``ODOM`` lines (and ``FLASER`` too with ``flaser=True``).

    ROBOTLASER1 keeps the field of view, angular step, range limit and sensor pose. Its laser and
    robot poses are the odometry interpolated at the scan stamp: scans are held until an odometry
    record at or after their stamp arrives (so lines stay in time order); scans after the last
    odometry record take the last pose, scans in a log without odometry the origin. Ranges that are
    not finite (ROS no-returns) are written as ``range_max``, CARMEN's no-return. The file appears
    under its final name only when the writer closes without an exception.

    Args:
        path: output ``.clf``/``.log``; a ``.gz`` suffix writes gzip.
        flaser: also write an old-style ``FLASER`` line for every scan.
        host: the ``ipc_hostname`` field.
    """

    def __init__(self, path, *, flaser: bool = False, host: str = 'stsoslam', scan_topic=None,
                 odom_topic=None, **unknown) -> None:
        if unknown:
            raise FormatError(f'{path}: unknown CARMEN writer option(s): {", ".join(sorted(unknown))}',
                              path=str(path))
        self.path = Path(path)
        self.flaser = flaser
        self.host = host
        self.counts = {'scans': 0, 'odometry': 0}
        self._pending: list[Scan] = []
        self._last_odom: OdometryPose | None = None
        self._target: AtomicTarget | None = None
        self._f = None

    def __enter__(self) -> 'CarmenWriter':
        self._target = AtomicTarget(self.path)
        if self.path.suffix == '.gz':
            self._f = gzip.open(self._target.tmp, 'wt', encoding='ascii', newline='\n')
        else:
            self._f = open(self._target.tmp, 'w', encoding='ascii', newline='\n')
        self._f.write('# CARMEN log written by stsoslam-offline\n'
                      '# message formats: ROBOTLASER1 ODOM' + (' FLASER' if self.flaser else '') + '\n')
        return self

    def write(self, record: Record) -> None:
        if isinstance(record, OdometryPose):
            flush = [s for s in self._pending if s.stamp <= record.stamp]
            if flush:
                self._pending = [s for s in self._pending if s.stamp > record.stamp]
                for s in flush:
                    self._write_scan(s, self._pose_at(s.stamp, record))
            self._last_odom = record
            self._write_odom(record)
        elif isinstance(record, Scan):
            if self._last_odom is not None and record.stamp <= self._last_odom.stamp:
                self._write_scan(record, self._last_odom.pose)
            else:
                self._pending.append(record)
        else:
            raise TypeError(f'cannot write {type(record).__name__}')

    def _pose_at(self, stamp: float, nxt: OdometryPose) -> np.ndarray:
        prev = self._last_odom
        if prev is None or nxt.stamp <= prev.stamp:
            return nxt.pose
        f = (stamp - prev.stamp) / (nxt.stamp - prev.stamp)
        return interpolate_pose(prev.pose, nxt.pose, min(max(f, 0.0), 1.0))

    def _write_odom(self, o: OdometryPose) -> None:
        x, y, th = o.pose
        lg = o.stamp if o.logger_stamp is None else o.logger_stamp
        self._f.write(f'ODOM {_g(x)} {_g(y)} {_g(th)} 0 0 0 {_g(o.stamp)} {self.host} {_g(lg)}\n')
        self.counts['odometry'] += 1

    def _write_scan(self, s: Scan, robot: np.ndarray) -> None:
        n = s.ranges.shape[0]
        r = np.where(np.isfinite(s.ranges), s.ranges, s.range_max)
        rtxt = ' '.join(map(_g, r.tolist()))
        if s.intensities is not None and s.intensities.shape[0] == n:
            rem = f'{n} ' + ' '.join(map(_g, np.asarray(s.intensities, float).tolist()))
            mode = 1
        else:
            rem, mode = '0', 0
        laser = compose(robot, s.sensor_pose)
        lg = s.stamp if s.logger_stamp is None else s.logger_stamp
        fov = s.angle_increment * (n - 1)
        poses = ' '.join(map(_g, list(laser) + list(robot)))
        self._f.write(f'ROBOTLASER1 0 {_g(s.angle_min)} {_g(fov)} {_g(s.angle_increment)} '
                      f'{_g(s.range_max)} 0.01 {mode} {n} {rtxt} {rem} {poses} 0 0 0 0 0 '
                      f'{_g(s.stamp)} {self.host} {_g(lg)}\n')
        if self.flaser:
            self._f.write(f'FLASER {n} {rtxt} {poses} {_g(s.stamp)} {self.host} {_g(lg)}\n')
        self.counts['scans'] += 1

    def __exit__(self, exc_type, *rest) -> None:
        try:
            if exc_type is None:
                last = self._last_odom.pose if self._last_odom is not None else np.zeros(3)
                for s in self._pending:
                    self._write_scan(s, last)
                self._pending = []
            self._f.close()
        except BaseException:
            self._target.abort()
            raise
        if exc_type is None:
            self._target.commit()
        else:
            self._target.abort()
