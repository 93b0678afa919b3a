"""Scan -> landmark observations (lines and corners) in the robot frame.

``extract_features`` returns the full detail (segments, fits, corners) for debugging and
plots; ``extract_observations`` packs it into the ``LandmarkObservations`` the filters take:
LINE rows first (z = (rho, alpha), rho >= 0, Hessian normal form relative to the robot
origin; ALGORITHM §5), then POINT rows (corners, z = (range, bearing)). Observation
covariances are the fitted ones plus the floors of ``FrontendConfig`` (see config.py).

Cost: one scan at a time is dominated by numpy's per-call overhead (~1.4 ms CPU for a 180-beam
Intel scan); ``extract_observations_batch`` shares it over many scans (~0.19 ms a scan in batches
of 64) with bitwise-identical results. ``frontend_stream`` gives a run the batch cost: it reads
ahead, refines the odometry by ICP and decides the filter updates scan by scan, and extracts the
pending updates' observations in batches (benchmarks/frontend).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import numpy as np
from numpy.typing import ArrayLike

from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend.corners import Corners, extract_corners
from stsoslam_offline.frontend.lines import LineSegments, lines_flat, split_by_scan
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, Scan


_LINE, _POINT = int(LandmarkKind.LINE), int(LandmarkKind.POINT)   # plain ints assign faster
# the update decision on Python floats is taken as final only this far from a threshold [m, rad]
# (it differs from geometry.between's numpy result by a few ulps)
_DECIDE_MARGIN = 1e-9


@dataclass(frozen=True, slots=True)
class Features:
    """Everything extracted from one scan (robot frame)."""
    stamp: float
    lines: LineSegments
    corners: Corners


def extract_features(scan: Scan, cfg: FrontendConfig) -> Features:
    """Lines (if ``cfg.use_lines`` or corners are wanted) and corners (if ``cfg.use_corners``).

    Args:
        scan: one scan; ``scan.sensor_pose`` maps it into the robot frame.
        cfg: the front-end section of the config.
    Returns:
        ``Features`` with all segments (even when ``use_lines`` is off, since corners need them).
    """
    return extract_features_batch([scan], cfg)[0]


def extract_features_batch(scans: Sequence[Scan], cfg: FrontendConfig) -> list[Features]:
    """``extract_features`` for a batch of scans (identical results, ~5-10x faster per scan).

    The front end does not depend on the filter state, so a pipeline can extract a few hundred
    scans at a time; numpy's per-call overhead is then shared by the whole batch.
    """
    n = len(scans)
    if not (cfg.use_lines or cfg.use_corners) or n == 0:
        return [Features(s.stamp, LineSegments.empty(), Corners.empty()) for s in scans]
    lines, sid = lines_flat(scans, cfg)
    if n == 1:
        # one scan: no cutting into scans (the same arrays)
        c = extract_corners(lines, cfg) if cfg.use_corners and len(lines) > 1 else Corners.empty()
        return [Features(scans[0].stamp, lines, c)]
    per_scan = split_by_scan(lines, sid, n)
    if cfg.use_corners and len(lines) > 1:
        c = extract_corners(lines, cfg, scan_of_line=sid)
        csid = sid[c.lines[:, 0]] if len(c) else np.zeros(0, np.int64)
        ccuts = np.searchsorted(csid, np.arange(n + 1))
        lcuts = np.searchsorted(sid, np.arange(n + 1))
        corners = []
        for k in range(n):
            a, b = ccuts[k], ccuts[k + 1]
            if b > a:
                corners.append(Corners(c.xy[a:b], c.cov_xy[a:b], c.z[a:b], c.R[a:b],
                                       c.lines[a:b] - lcuts[k], c.angle[a:b]))
            else:
                corners.append(Corners.empty())
    else:
        corners = [Corners.empty()] * n
    return [Features(s.stamp, l, c) for s, l, c in zip(scans, per_scan, corners)]


def features_to_observations(feat: Features, cfg: FrontendConfig) -> LandmarkObservations:
    """Pack ``Features`` into ``LandmarkObservations`` (noise floors added, ids = -1)."""
    L = len(feat.lines) if cfg.use_lines else 0
    C = len(feat.corners) if cfg.use_corners else 0
    M = L + C
    z = np.empty((M, 2))
    R = np.zeros((M, 2, 2))
    kind = np.empty(M, np.int8)
    ends = np.full((M, 2, 2), np.nan)
    if L:
        z[:L, 0] = feat.lines.rho
        z[:L, 1] = feat.lines.alpha
        R[:L] = feat.lines.cov
        R[:L, 0, 0] += cfg.line_rho_floor_m ** 2
        R[:L, 1, 1] += np.deg2rad(cfg.line_alpha_floor_deg) ** 2
        kind[:L] = _LINE
        ends[:L] = feat.lines.endpoints
    if C:
        z[L:] = feat.corners.z
        R[L:] = feat.corners.R
        R[L:, 0, 0] += cfg.corner_range_floor_m ** 2
        R[L:, 1, 1] += np.deg2rad(cfg.corner_bearing_floor_deg) ** 2
        kind[L:] = _POINT
    return LandmarkObservations(stamp=feat.stamp, z=z, R=R, kind=kind,
                                ids=np.full(M, -1, np.int64), endpoints=ends)


def extract_observations(scan: Scan, cfg: FrontendConfig) -> LandmarkObservations:
    """Line and corner observations of one scan in the robot frame (see the module docstring).

    Args:
        scan: one scan.
        cfg: the front-end section of the config.
    Returns:
        (M,) observations: LINE rows (rho [m] >= 0, alpha [rad]) with ``endpoints`` (2, 2)
        [m], then POINT rows (range [m], bearing [rad]) with NaN endpoints; ``R`` (M, 2, 2).
    """
    return features_to_observations(extract_features(scan, cfg), cfg)


def extract_observations_batch(scans: Sequence[Scan], cfg: FrontendConfig) -> list[LandmarkObservations]:
    """``extract_observations`` for a batch of scans (identical results, much faster per scan)."""
    return [features_to_observations(f, cfg) for f in extract_features_batch(scans, cfg)]


@dataclass(frozen=True, slots=True)
class FrontendItem:
    """One scan as it leaves ``frontend_stream``.

    Attributes:
        scan: the scan.
        raw_pose: (3,) raw odometry pose at the scan's stamp [m, m, rad].
        pose: (3,) the odometry pose the filter uses: ICP-refined when an ``IcpOdometry`` is
            given, else ``raw_pose``.
        update: whether the filter updates at this scan (the first scan, then GMapping-style
            thresholds ``min_update_distance_m`` / ``min_update_angle_deg`` on ``pose`` since
            the last update).
        control: (3,) ``geometry.between(pose at the last update, pose)`` at updates after the
            first (robot-frame increment), None otherwise.
        observations: the scan's ``extract_observations`` at updates, None otherwise.
        poor_matches: at updates, how many of the scans since the previous update (this one
            included) had a poor ICP match (``IcpOdometry.last_poor``: refused, or accepted
            with an RMS residual above ``frontend.icp_poor_rmse_m``); 0 elsewhere and with
            raw odometry. The loop closer's drift bound allows for the heading error such a
            scan may have added (``frontend.loop_drift_deg_per_poor_match``).
    """
    scan: Scan
    raw_pose: np.ndarray
    pose: np.ndarray
    update: bool
    control: np.ndarray | None
    observations: LandmarkObservations | None
    poor_matches: int = 0


def frontend_stream(pairs: Iterable[tuple[Scan, ArrayLike]], cfg: FrontendConfig, icp=None,
                    batch: int = 64, max_buffer: int = 512,
                    timings: dict | None = None) -> Iterator[FrontendItem]:
    """The front end of a run, scan by scan, with extraction in batches (identical results).

    ``run_slam``'s front end without the filter: ICP refinement of the odometry (when ``icp``,
    an ``IcpOdometry``, is given), the update decision and, at updates, the observations. None
    of it depends on the filter, so the stream reads ahead: it refines and decides scan by scan,
    and extracts the observations of ``batch`` pending updates (or of whatever is pending once
    ``max_buffer`` scans are buffered, or at the end of the log) in one
    ``extract_observations_batch`` call, ~8x cheaper per scan than ``extract_observations``
    (benchmarks/frontend). Items come out in input order; the results are those of
    ``extract_observations`` scan by scan, bit for bit.

    Args:
        pairs: (scan, raw odometry pose (3,)) in time order.
        cfg: the front-end config (``min_update_*``, extraction settings).
        icp: an ``IcpOdometry`` (``frontend.scanmatch``) or None for raw odometry.
        batch: pending updates that trigger an extraction batch (>= 1).
        max_buffer: scans buffered at most before the pending updates are extracted (>= 1).
        timings: optional dict; ``scan_matching_s`` / ``extraction_s`` (wall) and
            ``scan_matching_cpu_s`` / ``extraction_cpu_s`` (process CPU) are added to it.
    Yields:
        One ``FrontendItem`` per pair.
    """
    import math
    import time

    from stsoslam_offline.geometry import between

    if batch < 1 or max_buffer < 1:
        raise ValueError(f'batch and max_buffer must be >= 1, got {batch}, {max_buffer}')
    tm = timings if timings is not None else {}
    for k in ('scan_matching_s', 'scan_matching_cpu_s', 'extraction_s', 'extraction_cpu_s'):
        tm.setdefault(k, 0.0)
    min_d = cfg.min_update_distance_m
    min_a = math.radians(cfg.min_update_angle_deg)
    last = None
    buf: list[list] = []            # [scan, raw, pose, update, control]
    pending: list[int] = []         # buffer positions of updates

    def flush():
        obs = [None] * len(buf)
        if pending:
            w, c = time.perf_counter(), time.process_time()
            for k, o in zip(pending, extract_observations_batch([buf[k][0] for k in pending], cfg)):
                obs[k] = o
            tm['extraction_s'] += time.perf_counter() - w
            tm['extraction_cpu_s'] += time.process_time() - c
        out = [FrontendItem(b[0], b[1], b[2], b[3], b[4], o, b[5]) for b, o in zip(buf, obs)]
        buf.clear()
        pending.clear()
        return out

    poor = 0                        # poor ICP matches since the last update
    for scan, raw in pairs:
        raw = np.asarray(raw, float)
        pose = raw
        if icp is not None:
            w, c = time.perf_counter(), time.process_time()
            pose = np.asarray(icp.update(scan, raw), float)
            tm['scan_matching_s'] += time.perf_counter() - w
            tm['scan_matching_cpu_s'] += time.process_time() - c
            poor += icp.last_poor
        if last is None:
            update, control = True, None
        else:
            # the decision on Python floats first (geometry.between costs ~45 us a call); where
            # it is within _DECIDE_MARGIN of a threshold, and for every update's control, the
            # numpy expression decides and gives the increment, so the results are the same bits
            dx, dy = float(pose[0]) - lx, float(pose[1]) - ly
            fd = math.hypot(lc * dx + ls * dy, -ls * dx + lc * dy)
            fa = abs((float(pose[2]) - lt + math.pi) % (2.0 * math.pi) - math.pi)
            if fd >= min_d + _DECIDE_MARGIN or fa >= min_a + _DECIDE_MARGIN:
                update, control = True, between(last, pose)
            elif fd < min_d - _DECIDE_MARGIN and fa < min_a - _DECIDE_MARGIN:
                update, control = False, None
            else:
                d = between(last, pose)
                update = math.hypot(d[0], d[1]) >= min_d or abs(d[2]) >= min_a
                control = d if update else None
        if update:
            last = pose
            lx, ly, lt = float(pose[0]), float(pose[1]), float(pose[2])
            lc, ls = math.cos(lt), math.sin(lt)
            pending.append(len(buf))
        buf.append([scan, raw, pose, update, control, poor if update else 0])
        if update:
            poor = 0
        if len(pending) >= batch or len(buf) >= max_buffer:
            yield from flush()
    yield from flush()
