"""Turning decoded ROS messages into records: shared by the bag and MCAP readers.

- ``Scan.sensor_pose`` is the ``base -> <scan frame_id>`` transform from the static TF tree
  (``/tf_static``; chains of several static transforms are composed). The base frame is the
  ``base_frame`` option, else the Odometry ``child_frame_id``, else the first of ``base_link``,
  ``base_footprint`` found above the laser frame. With no such transform the pose is identity and
  ``metadata().anomalies`` says "missing TF".
- Odometry from TF (no Odometry topic): transforms ``odom_frame -> base`` (defaults ``odom`` and
  ``base_link``/``base_footprint``) on the dynamic TF topic.
- Frame names are compared without a leading '/' (ROS 1 bags often have '/base_link').
"""
from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from stsoslam_offline.geometry import compose
from stsoslam_offline.types import OdometryPose, Scan, SourceRef

from .base import Record
from .common import (ReaderBase, SkipLog, TimeOrderer, check_scan_values, make_odometry, make_scan,
                     ordered_batches, source_at_message)
from .errors import FormatError
from .ros_messages import PoseFields, ScanFields

BASE_CANDIDATES = ('base_link', 'base_footprint')
_TWO_PI = 2.0 * math.pi


def _frame(name) -> str:
    name = str(name)
    return name[1:] if name.startswith('/') else name


class RosConverter:
    """Stateful conversion of decoded messages (one per reader pass)."""

    def __init__(self, path: str, skips: SkipLog, *, odom_frame: str = 'odom',
                 base_frame: str | None = None) -> None:
        self.path = path
        self.skips = skips
        self.odom_frame = _frame(odom_frame)
        self.base_frame = None if base_frame is None else _frame(base_frame)
        self.static: dict[str, tuple[str, np.ndarray]] = {}     # child -> (parent, pose)
        self._sensor_cache: dict[str, np.ndarray] = {}
        self._frame_cache: dict[str, tuple[np.ndarray, str]] = {}
        self.missing_tf: set[str] = set()
        self.scan_frames: set[str] = set()
        self.where: str | None = None       # container location of the message being converted

    # -- TF ---------------------------------------------------------------------------------
    def add_static(self, transforms: list[PoseFields]) -> None:
        for t in transforms:
            self.static[_frame(t.child_frame_id)] = (_frame(t.frame_id), np.array([t.x, t.y, t.yaw]))
        self._sensor_cache.clear()
        self._frame_cache.clear()

    def sensor_pose(self, frame_id: str) -> np.ndarray:
        f = _frame(frame_id)
        pose = self._sensor_cache.get(f)
        if pose is not None:
            return pose
        bases = (self.base_frame,) if self.base_frame else BASE_CANDIDATES
        chain = []
        cur = f
        found = cur in bases
        seen = {cur}
        while not found and cur in self.static:
            parent, p = self.static[cur]
            chain.append(p)
            cur = parent
            if cur in bases:
                found = True
            if cur in seen:
                break
            seen.add(cur)
        if found:
            pose = np.zeros(3)
            for p in reversed(chain):       # base -> ... -> laser
                pose = compose(pose, p)
        else:
            pose = np.zeros(3)
            self.missing_tf.add(f)
        self._sensor_cache[f] = pose
        return pose

    def set_base_from_odometry(self, child_frame_id: str) -> None:
        if self.base_frame is None and child_frame_id:
            self.base_frame = _frame(child_frame_id)
            self._sensor_cache.clear()
            self._frame_cache.clear()

    # -- records ----------------------------------------------------------------------------
    def scan(self, f: ScanFields, topic: str, index: int) -> Scan | None:
        src = source_at_message(self.path, topic, index)
        ranges = f.ranges
        n = ranges.shape[0]
        inc = f.angle_increment
        msg = None
        if n == 0:
            msg = 'LaserScan has 0 ranges'
        elif not (inc != 0.0 and math.isfinite(inc) and math.isfinite(f.angle_min)
                  and math.isfinite(f.angle_max)):
            msg = (f'LaserScan angles are unusable (angle_min={f.angle_min}, angle_max={f.angle_max}, '
                   f'angle_increment={inc})')
        elif n > 1 and abs((f.angle_max - f.angle_min) / inc + 1.0 - n) > 1.01:
            msg = (f'LaserScan has {n} ranges but angle_min {f.angle_min:.6g} .. angle_max '
                   f'{f.angle_max:.6g} at {inc:.6g} rad implies {(f.angle_max - f.angle_min) / inc + 1.0:.1f}')
        elif not (f.range_max > 0 and math.isfinite(f.range_max) and math.isfinite(f.range_min)):
            msg = f'LaserScan range limits are unusable (range_min={f.range_min}, range_max={f.range_max})'
        if msg is not None:
            self._bad(src, f.stamp, msg)
            return None
        frame = f.frame_id
        cached = self._frame_cache.get(frame)
        if cached is None:
            cached = self._frame_cache[frame] = (self.sensor_pose(frame), _frame(frame) or 'laser')
            self.scan_frames.add(frame)
        sensor, frame_name = cached
        intens = f.intensities
        intens = intens.astype(np.float64) if intens.shape[0] == n else None
        scan = make_scan(f.stamp, ranges.astype(np.float64), float(f.angle_min), float(inc),
                         float(f.range_min), float(f.range_max), sensor, src,
                         intens, None, frame_name)
        # ROS allows NaN / inf (REP 117); only negative ranges are corrupt
        if not ranges.min() >= 0.0 and not check_scan_values(scan, True, _Prefixed(self.skips, f.stamp,
                                                                                   self.where)):
            return None
        return scan

    def odometry(self, f: PoseFields, topic: str, index: int) -> OdometryPose | None:
        x, y, yaw, stamp = f.x, f.y, f.yaw, f.stamp
        if not (x - x == 0.0 and y - y == 0.0 and yaw - yaw == 0.0 and stamp - stamp == 0.0):
            self._bad(source_at_message(self.path, topic, index), f.stamp, 'Odometry pose is not finite')
            return None
        if self.base_frame is None:
            self.set_base_from_odometry(f.child_frame_id)
        return make_odometry(stamp, np.array((x, y, (yaw + math.pi) % _TWO_PI - math.pi)),
                             source_at_message(self.path, topic, index), None)

    def tf_odometry(self, transforms: list[PoseFields], topic: str, index: int) -> Iterator[OdometryPose]:
        bases = (self.base_frame,) if self.base_frame else BASE_CANDIDATES
        for t in transforms:
            if _frame(t.frame_id) == self.odom_frame and _frame(t.child_frame_id) in bases:
                o = self.odometry(t, topic, index)
                if o is not None:
                    yield o

    def _bad(self, src: SourceRef, stamp: float, msg: str) -> None:
        loc = f'; {self.where}' if self.where else ''
        self.skips.bad(FormatError(f'{src} (t={stamp:.3f} s{loc}): {msg}', path=self.path, offset=src.offset),
                       f'{src} (t={stamp:.3f} s)')


class _Prefixed:
    """SkipLog adaptor adding the message time (and container location) to check_scan_values'
    messages."""

    def __init__(self, skips: SkipLog, stamp: float, where: str | None = None) -> None:
        self.skips, self.stamp, self.where = skips, stamp, where

    def bad(self, err: FormatError, where: str) -> None:
        loc = f'; {self.where}' if self.where else ''
        msg = f'{where} (t={self.stamp:.3f} s{loc}): LaserScan {str(err)[len(where) + 2:]}'
        self.skips.bad(FormatError(msg, path=err.path), where)


def located_error(path, what: str, err: Exception) -> FormatError:
    """``err`` from a container library or our chunk walks as a FormatError naming ``path`` and
    ``what``; our own errors keep their byte offset."""
    if isinstance(err, FormatError):     # ours (rosbag1_chunks, mcap_chunks): already located
        return FormatError(f'{path}: {what}: {str(err).removeprefix(f"{path}: ")}', path=str(path),
                           offset=err.offset)
    return FormatError(f'{path}: {what}: {type(err).__name__}: {err}', path=str(path))


class RosReaderBase(ReaderBase):
    """What the ROS 1/2 bag and MCAP readers share: batches of decoded records from
    ``_raw_records()``, converted once (``RosConverter``) and released in stamp order."""

    def _report_unreadable(self, what: str):
        """``on_error(err, where)`` for ``ros_batch.raw_batches`` / ``items_until_error``: the
        unreadable rest of the container is recorded as one skip (lenient) or raised (strict)."""
        def on_error(err: Exception, where: str) -> None:
            e = located_error(self.path, f'{what} unreadable after {where}', err)
            if not self.lenient:
                e = FormatError(f'{e}; --lenient keeps the messages read before the damage', path=e.path,
                                line=e.line, offset=e.offset)
            self.skips.bad(e, f'{self.path}: after {where}')
        return on_error

    def records(self) -> Iterator[Record]:
        """Scans and odometry in header-stamp order."""
        if not self._open:
            raise FormatError(f'{self.path}: reader is not open (use it as a context manager)',
                              path=str(self.path))
        self._new_skips()
        self._conv = RosConverter(str(self.path), self.skips, odom_frame=self.odom_frame,
                                  base_frame=self.base_frame)
        orderer = TimeOrderer(self.reorder_window_s, self.skips)
        yield from ordered_batches(self._raw_records(), orderer)
        self.reordered = orderer.reordered
