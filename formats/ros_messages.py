"""ROS message -> ``Scan`` / ``OdometryPose`` conversion, shared by the bag and MCAP readers.

The fixed layouts of ``sensor_msgs/LaserScan``, ``nav_msgs/Odometry`` and ``tf2_msgs/TFMessage``
are decoded straight from the serialised bytes (``np.frombuffer`` at the computed offset of the
float32 ``ranges`` array), for ROS 1 and little-endian CDR (ROS 2). That is 5-10x faster than a
generic deserialiser building nested message objects. Anything the fast path does not recognise
(big-endian CDR, a buffer whose lengths disagree with the layout) goes to the generic
deserialiser the caller passes in, and its objects are converted by the same code.

Stamps are ``header.stamp`` in float seconds (CONVENTIONS §2: readers convert ROS time once).
"""
from __future__ import annotations

import math
import struct
from typing import Any, Callable, NamedTuple

import numpy as np

from stsoslam_offline.geometry import quaternion_to_yaw

SCAN_TYPES = ('sensor_msgs/msg/LaserScan',)
ODOM_TYPES = ('nav_msgs/msg/Odometry',)
TF_TYPES = ('tf2_msgs/msg/TFMessage',)

_u32 = struct.Struct('<I').unpack_from
_ii = struct.Struct('<iI').unpack_from
_II = struct.Struct('<II').unpack_from
_III = struct.Struct('<III').unpack_from
_f7 = struct.Struct('<7f').unpack_from
_d7 = struct.Struct('<7d').unpack_from
_EMPTY = np.zeros(0, np.float32)
_EMPTY.flags.writeable = False
_ODOM_TAIL = 8 * (7 + 36 + 6 + 36)     # pose, covariance, twist, covariance (float64)


class LayoutError(Exception):
    """The bytes do not fit the expected layout (the caller then tries the generic path)."""


class ScanFields(NamedTuple):
    stamp: float
    frame_id: str
    angle_min: float
    angle_max: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray          # float32 or float64 (N,), may be a view into the message buffer
    intensities: np.ndarray     # (N,) or (0,)


class PoseFields(NamedTuple):
    stamp: float
    frame_id: str
    child_frame_id: str
    x: float
    y: float
    yaw: float


class _LazyStr:
    """A frame name decoded only when used (odometry frames are read once per log, not per message)."""
    __slots__ = ('buf', 'a', 'b')

    def __init__(self, buf, a: int, b: int) -> None:
        self.buf, self.a, self.b = buf, a, b

    def __str__(self) -> str:
        return bytes(self.buf[self.a:self.b]).decode('utf-8', 'replace')

    def __bool__(self) -> bool:
        return self.b > self.a


def _string(buf, pos: int, cdr: bool) -> tuple[str, int]:
    n = _u32(buf, pos)[0]
    start = pos + 4
    end = start + n
    if end > len(buf):
        raise LayoutError('string runs past the end of the message')
    raw = bytes(buf[start:end - 1] if cdr and n > 0 else buf[start:end])
    return raw.decode('utf-8', 'replace'), end


def _align(pos: int, k: int) -> int:
    """CDR alignment relative to the end of the 4-byte encapsulation header."""
    return 4 + ((pos - 4 + k - 1) & ~(k - 1))


def _cdr_le(buf) -> bool:
    if len(buf) < 4:
        raise LayoutError('message shorter than its CDR header')
    if buf[1] == 1 and buf[0] == 0:
        return True
    raise LayoutError('not little-endian plain CDR')


# -- LaserScan ---------------------------------------------------------------------------------
def _frame_string(buf, pos: int, cdr: bool) -> tuple[str, int]:
    """Like ``_string`` with a cache: a log has one or two scan frame names."""
    n = _u32(buf, pos)[0]
    end = pos + 4 + n
    key = bytes(buf[pos + 4:end])
    s = _FRAMES.get(key)
    if s is None:
        if end > len(buf):
            raise LayoutError('string runs past the end of the message')
        s = (key[:-1] if cdr and n > 0 else key).decode('utf-8', 'replace')
        if len(_FRAMES) < 64:
            _FRAMES[key] = s
    return s, end


_FRAMES: dict[bytes, str] = {}


def laserscan_ros1(buf) -> ScanFields:
    sec, nsec = _II(buf, 4)
    frame, pos = _frame_string(buf, 12, False)
    amin, amax, ainc, _ti, _st, rmin, rmax = _f7(buf, pos)
    pos += 28
    n = _u32(buf, pos)[0]
    pos += 4
    if pos + 4 * n + 4 > len(buf):
        raise LayoutError('ranges run past the end of the message')
    ranges = np.frombuffer(buf, '<f4', n, pos)
    pos += 4 * n
    m = _u32(buf, pos)[0]
    pos += 4
    if pos + 4 * m != len(buf):
        raise LayoutError('intensities do not end the message')
    intens = np.frombuffer(buf, '<f4', m, pos) if m else _EMPTY
    return ScanFields(sec + nsec * 1e-9, frame, amin, amax, ainc, rmin, rmax, ranges, intens)


def laserscan_cdr(buf) -> ScanFields:
    _cdr_le(buf)
    sec, nsec = _ii(buf, 4)
    frame, pos = _frame_string(buf, 12, True)
    pos = _align(pos, 4)
    amin, amax, ainc, _ti, _st, rmin, rmax = _f7(buf, pos)
    pos += 28
    n = _u32(buf, pos)[0]
    pos += 4
    if pos + 4 * n + 4 > len(buf):
        raise LayoutError('ranges run past the end of the message')
    ranges = np.frombuffer(buf, '<f4', n, pos)
    pos += 4 * n
    m = _u32(buf, pos)[0]
    pos += 4
    end = pos + 4 * m
    if not (end <= len(buf) <= end + 3):     # CDR may pad to a multiple of 4
        raise LayoutError('intensities do not end the message')
    intens = np.frombuffer(buf, '<f4', m, pos) if m else _EMPTY
    return ScanFields(sec + nsec * 1e-9, frame, amin, amax, ainc, rmin, rmax, ranges, intens)


def laserscan_from_object(msg: Any) -> ScanFields:
    """Fields of a deserialised LaserScan (rosbags, mcap_ros1 or mcap_ros2 objects)."""
    h = msg.header
    return ScanFields(_stamp_of(h.stamp), str(h.frame_id), float(msg.angle_min), float(msg.angle_max),
                      float(msg.angle_increment), float(msg.range_min), float(msg.range_max),
                      np.asarray(msg.ranges, dtype=float), np.asarray(msg.intensities, dtype=float))


# -- Odometry ----------------------------------------------------------------------------------
def odometry_ros1(buf) -> PoseFields:
    sec, nsec, n1 = _III(buf, 4)
    pos = 16 + n1
    n2 = _u32(buf, pos)[0]
    pos += 4
    end = pos + n2
    if end + _ODOM_TAIL != len(buf):
        raise LayoutError('Odometry size does not match its layout')
    x, y, _z, qx, qy, qz, qw = _d7(buf, end)
    return PoseFields(sec + nsec * 1e-9, _LazyStr(buf, 16, 16 + n1), _LazyStr(buf, pos, end),
                      x, y, _yaw(qx, qy, qz, qw))


def odometry_cdr(buf) -> PoseFields:
    _cdr_le(buf)
    sec, nsec = _ii(buf, 4)
    frame, pos = _string(buf, 12, True)
    child, pos = _string(buf, _align(pos, 4), True)
    pos = _align(pos, 8)
    if pos + _ODOM_TAIL != len(buf):
        raise LayoutError('Odometry size does not match its layout')
    x, y, _z, qx, qy, qz, qw = _d7(buf, pos)
    return PoseFields(sec + nsec * 1e-9, frame, child, x, y, _yaw(qx, qy, qz, qw))


def odometry_from_object(msg: Any) -> PoseFields:
    h = msg.header
    p = msg.pose.pose
    q = p.orientation
    return PoseFields(_stamp_of(h.stamp), str(h.frame_id), str(msg.child_frame_id),
                      float(p.position.x), float(p.position.y), _yaw(q.x, q.y, q.z, q.w))


# -- TFMessage ---------------------------------------------------------------------------------
def tf_ros1(buf) -> list[PoseFields]:
    count = _u32(buf, 0)[0]
    pos = 4
    out = []
    for _ in range(count):
        sec, nsec = _II(buf, pos + 4)
        frame, pos = _string(buf, pos + 12, False)
        child, pos = _string(buf, pos, False)
        if pos + 56 > len(buf):
            raise LayoutError('transform runs past the end of the message')
        x, y, _z, qx, qy, qz, qw = _d7(buf, pos)
        pos += 56
        out.append(PoseFields(sec + nsec * 1e-9, frame, child, x, y, _yaw(qx, qy, qz, qw)))
    if pos != len(buf):
        raise LayoutError('TFMessage size does not match its layout')
    return out


def tf_cdr(buf) -> list[PoseFields]:
    _cdr_le(buf)
    count = _u32(buf, 4)[0]
    pos = 8
    out = []
    for _ in range(count):
        pos = _align(pos, 4)
        sec, nsec = _ii(buf, pos)
        frame, pos = _string(buf, pos + 8, True)
        child, pos = _string(buf, _align(pos, 4), True)
        pos = _align(pos, 8)
        if pos + 56 > len(buf):
            raise LayoutError('transform runs past the end of the message')
        x, y, _z, qx, qy, qz, qw = _d7(buf, pos)
        pos += 56
        out.append(PoseFields(sec + nsec * 1e-9, frame, child, x, y, _yaw(qx, qy, qz, qw)))
    if not (pos <= len(buf) <= pos + 7):
        raise LayoutError('TFMessage size does not match its layout')
    return out


def tf_from_object(msg: Any) -> list[PoseFields]:
    out = []
    for t in msg.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        out.append(PoseFields(_stamp_of(t.header.stamp), str(t.header.frame_id), str(t.child_frame_id),
                              float(tr.x), float(tr.y), _yaw(q.x, q.y, q.z, q.w)))
    return out


# -- helpers -----------------------------------------------------------------------------------
def _yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _stamp_of(t: Any) -> float:
    sec = getattr(t, 'sec', None)
    if sec is None:
        sec = getattr(t, 'secs')
    nsec = getattr(t, 'nanosec', None)
    if nsec is None:
        nsec = getattr(t, 'nsec', None)
    if nsec is None:
        nsec = getattr(t, 'nsecs', 0)
    return int(sec) + int(nsec) * 1e-9


FAST = {
    ('ros1', 'scan'): laserscan_ros1, ('cdr', 'scan'): laserscan_cdr,
    ('ros1', 'odom'): odometry_ros1, ('cdr', 'odom'): odometry_cdr,
    ('ros1', 'tf'): tf_ros1, ('cdr', 'tf'): tf_cdr,
}
FROM_OBJECT = {'scan': laserscan_from_object, 'odom': odometry_from_object, 'tf': tf_from_object}


def make_decoder(kind: str, encoding: str, generic: Callable[[bytes], Any] | None):
    """A function bytes -> fields for ``kind`` ('scan' | 'odom' | 'tf') and ``encoding`` ('ros1' | 'cdr').

    Tries the fast layout decoder, then ``generic`` (a deserialiser returning a message object).
    Raises whatever the generic deserialiser raises (the reader wraps it in a FormatError).
    """
    fast = FAST[(encoding, kind)]
    conv = FROM_OBJECT[kind]

    def decode(buf):
        try:
            return fast(buf)
        except (LayoutError, struct.error, ValueError, IndexError):
            if generic is None:
                raise LayoutError(f'message does not fit the {kind} layout') from None
            return conv(generic(buf))
    return decode


def yaw_to_quaternion_xyzw(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


__all__ = ['ScanFields', 'PoseFields', 'LayoutError', 'make_decoder', 'quaternion_to_yaw',
           'SCAN_TYPES', 'ODOM_TYPES', 'TF_TYPES']
