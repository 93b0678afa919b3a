"""Odometry at scan stamps: SE(2) interpolation between the neighbouring odometry poses.

Core module: it knows ``Scan`` and ``OdometryPose`` (types.py) but never imports ``formats``.

Interpolation: between the odometry poses ``a`` (at t_a <= t) and ``b`` (at t_b >= t), with
f = (t - t_a) / (t_b - t_a): x and y linearly, theta along the shorter arc
(``geometry.interpolate_pose``). Over one odometry period (10-100 ms) this equals the SE(2)
geodesic to well below the odometry's own resolution.

Never extrapolates silently. Policy (the same for the vectorised and the streaming function):

- t before the first odometry pose: that pose is used if t_first - t <= ``hold_s`` (default 0.5 s),
  otherwise the scan is not paired (``ok`` False / dropped and counted as ``before_first``);
- t after the last pose: held likewise within ``hold_s``, else not paired (``after_last``);
- t inside the span but the bracketing odometry interval is longer than ``max_gap_s``
  (default: no limit): the nearer end pose is held if within ``hold_s``, else not paired (``gap``):
  interpolating across a long dropout would guess the motion.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import StsoslamError
from .geometry import interpolate_pose
from .types import OdometryPose, Scan

DEFAULT_HOLD_S = 0.5
_TWO_PI = 2.0 * math.pi


class SyncError(StsoslamError):
    """The record stream handed to the pairer is not in time order."""


def odometry_at(stamps: ArrayLike, odom_stamps: ArrayLike, odom_poses: ArrayLike,
                hold_s: float = DEFAULT_HOLD_S, max_gap_s: float = math.inf
                ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Odometry poses at ``stamps`` (module docstring for the policy).

    Args:
        stamps: (N,) query times [s], any order.
        odom_stamps: (M,) odometry times [s], non-decreasing.
        odom_poses: (M, 3) odometry poses (x [m], y [m], theta [rad]).
        hold_s: how far outside the odometry span the end pose may be held [s].
        max_gap_s: longest odometry interval interpolated across [s].
    Returns:
        poses (N, 3), NaN where not paired; ok (N,) bool.
    Raises:
        ValueError: shapes disagree or odometry stamps decrease.
    """
    t = np.asarray(stamps, dtype=float).reshape(-1)
    ts = np.asarray(odom_stamps, dtype=float).reshape(-1)
    P = np.asarray(odom_poses, dtype=float).reshape(-1, 3)
    if ts.shape[0] != P.shape[0]:
        raise ValueError(f'{ts.shape[0]} odometry stamps but {P.shape[0]} poses')
    out = np.full((t.shape[0], 3), np.nan)
    ok = np.zeros(t.shape[0], dtype=bool)
    m = ts.shape[0]
    if m == 0 or t.shape[0] == 0:
        return out, ok
    if np.any(np.diff(ts) < 0):
        raise ValueError('odometry stamps must be non-decreasing')
    # j: index of the first odometry pose strictly after t  ->  bracket [j-1, j]
    j = np.searchsorted(ts, t, side='right')
    before = j == 0
    after = j == m
    inside = ~before & ~after
    exact_end = after & (t == ts[-1])          # exactly on the last pose: no hold needed
    hold_first = before & (ts[0] - t <= hold_s)
    hold_last = after & (t - ts[-1] <= hold_s)
    out[hold_first] = P[0]
    out[hold_last | exact_end] = P[-1]
    ok[hold_first | hold_last | exact_end] = True
    if inside.any():
        i1 = j[inside]
        i0 = i1 - 1
        dt = ts[i1] - ts[i0]
        good = dt <= max_gap_s
        with np.errstate(invalid='ignore', divide='ignore'):
            f = np.where(dt > 0, (t[inside] - ts[i0]) / np.where(dt > 0, dt, 1.0), 0.0)
        pose = interpolate_pose(P[i0], P[i1], f)
        # across a gap longer than max_gap_s: hold the nearer end within hold_s, else not paired
        near0 = ~good & (t[inside] - ts[i0] <= hold_s)
        near1 = ~good & ~near0 & (ts[i1] - t[inside] <= hold_s)
        pose[near0] = P[i0][near0]
        pose[near1] = P[i1][near1]
        good = good | near0 | near1
        idx = np.flatnonzero(inside)
        out[idx[good]] = pose[good]
        ok[idx[good]] = True
    return out, ok


@dataclass
class PairingStats:
    """What ``pair_scans_with_odometry`` did (filled while it runs)."""
    paired: int = 0
    interpolated: int = 0
    held: int = 0                # matched to the first / last pose within hold_s
    before_first: int = 0        # dropped: earlier than the first odometry pose by more than hold_s
    after_last: int = 0          # dropped: later than the last pose by more than hold_s
    gap: int = 0                 # dropped: bracketing odometry interval longer than max_gap_s
    no_odometry: int = 0         # dropped: no odometry at all near them (buffer limit reached)
    odometry: int = 0            # odometry records consumed
    max_pending: int = 0         # largest number of scans held waiting for odometry
    dropped_stamps: list[float] = field(default_factory=list)   # the first 20 dropped scan stamps

    @property
    def dropped(self) -> int:
        return self.before_first + self.after_last + self.gap + self.no_odometry


def _interp(a: OdometryPose, b: OdometryPose, t: float) -> np.ndarray:
    dt = b.stamp - a.stamp
    f = (t - a.stamp) / dt if dt > 0 else 0.0
    pa, pb = a.pose, b.pose
    dth = (pb[2] - pa[2] + math.pi) % _TWO_PI - math.pi
    th = (pa[2] + f * dth + math.pi) % _TWO_PI - math.pi
    return np.array((pa[0] + f * (pb[0] - pa[0]), pa[1] + f * (pb[1] - pa[1]), th))


class Pairer:
    """The iterator ``pair_scans_with_odometry`` returns: (scan, pose) pairs, plus ``.stats``
    (a ``PairingStats`` filled while it runs, complete once it is exhausted)."""

    def __init__(self, gen: Iterator[tuple[Scan, np.ndarray]], stats: PairingStats) -> None:
        self._gen = gen
        self.stats = stats

    def __iter__(self) -> 'Pairer':
        return self

    def __next__(self) -> tuple[Scan, np.ndarray]:
        return next(self._gen)


def pair_scans_with_odometry(records: Iterable[Scan | OdometryPose], hold_s: float = DEFAULT_HOLD_S,
                             max_gap_s: float = math.inf, max_pending: int = 10000,
                             stats: PairingStats | None = None) -> Pairer:
    """Stream (scan, odometry pose (3,)) pairs from a time-ordered merged record stream.

    A scan is held until the first odometry record at or after its stamp arrives (so the buffer holds
    the scans of one odometry interval); then it gets the interpolated pose. Scans outside the
    odometry span or across a gap longer than ``max_gap_s`` follow the module policy: dropped and
    counted in ``stats`` (pass a ``PairingStats`` to see them). Yields in scan order.

    Args:
        records: ``Scan`` and ``OdometryPose`` in non-decreasing stamp order (what ``formats``
            readers' ``records()`` yield); other record types are ignored.
        hold_s, max_gap_s: module docstring.
        max_pending: scans held at most while no odometry arrives; beyond it the oldest are
            resolved at once (held or dropped), so memory stays bounded on logs without odometry.
        stats: filled in place (also available as the returned iterator's ``.stats``).
    Returns:
        a ``Pairer``: iterate it for (scan, pose (3,)) pairs.
    Raises:
        SyncError: a record is older than its predecessor (the stream is not time-ordered).
    """
    st = stats if stats is not None else PairingStats()
    return Pairer(_pair(records, hold_s, max_gap_s, max_pending, st), st)


def _pair(records, hold_s: float, max_gap_s: float, max_pending: int,
          st: PairingStats) -> Iterator[tuple[Scan, np.ndarray]]:
    prev: OdometryPose | None = None
    pending: deque[Scan] = deque()
    last_t = -math.inf

    def drop(scan: Scan, why: str) -> None:
        setattr(st, why, getattr(st, why) + 1)
        if len(st.dropped_stamps) < 20:
            st.dropped_stamps.append(scan.stamp)

    for rec in records:
        t = rec.stamp
        if t < last_t:
            raise SyncError(f'{rec.source}: record at t={t:.6f} s comes after one at t={last_t:.6f} s; '
                            'pairing needs a time-ordered stream (formats readers provide one)')
        last_t = t
        if isinstance(rec, OdometryPose):
            st.odometry += 1
            while pending and pending[0].stamp <= t:
                s = pending.popleft()
                if prev is None:
                    if t - s.stamp <= hold_s:
                        st.held += 1
                        st.paired += 1
                        yield s, rec.pose.copy()
                    else:
                        drop(s, 'before_first')
                elif rec.stamp - prev.stamp > max_gap_s:
                    if s.stamp - prev.stamp <= hold_s:      # still close to the last good pose
                        st.held += 1
                        st.paired += 1
                        yield s, prev.pose.copy()
                    elif t - s.stamp <= hold_s:
                        st.held += 1
                        st.paired += 1
                        yield s, rec.pose.copy()
                    else:
                        drop(s, 'gap')
                else:
                    st.interpolated += 1
                    st.paired += 1
                    yield s, _interp(prev, rec, s.stamp)
            prev = rec
        elif isinstance(rec, Scan):
            if prev is not None and t == prev.stamp:
                st.interpolated += 1
                st.paired += 1
                yield rec, prev.pose.copy()
                continue
            pending.append(rec)
            if len(pending) > st.max_pending:
                st.max_pending = len(pending)
            # Bounded buffer: resolve the oldest waiting scans as soon as their fate is known. The
            # next odometry record is at or after t, so a scan older than t - hold_s cannot be held
            # to it: before the first pose it is dropped; across a gap longer than max_gap_s it is
            # held to prev within hold_s or dropped.
            while pending:
                s = pending[0]
                if len(pending) > max_pending:
                    pending.popleft()
                    if prev is not None and s.stamp - prev.stamp <= hold_s:
                        st.held += 1
                        st.paired += 1
                        yield s, prev.pose.copy()
                    else:
                        drop(s, 'no_odometry')
                elif t - s.stamp > hold_s and prev is None:
                    pending.popleft()
                    drop(s, 'before_first')
                elif t - s.stamp > hold_s and t - prev.stamp > max_gap_s:
                    pending.popleft()
                    if s.stamp - prev.stamp <= hold_s:
                        st.held += 1
                        st.paired += 1
                        yield s, prev.pose.copy()
                    else:
                        drop(s, 'gap')
                else:
                    break
    while pending:       # after the last odometry record
        s = pending.popleft()
        if prev is None:
            drop(s, 'no_odometry')
        elif s.stamp - prev.stamp <= hold_s:
            st.held += 1
            st.paired += 1
            yield s, prev.pose.copy()
        else:
            drop(s, 'after_last')


__all__ = ['DEFAULT_HOLD_S', 'Pairer', 'PairingStats', 'SyncError', 'odometry_at', 'pair_scans_with_odometry']
