"""``describe``: one streaming pass over a log that fills ``LogMetadata`` (what ``info`` shows)."""
from __future__ import annotations

import math


from stsoslam_offline.types import OdometryPose, Scan

from .base import LogMetadata

SCAN_GAP_S = 1.0     # scan gaps longer than this are reported (scanners run at 5-75 Hz)
ODOM_GAP_S = 1.0     # odometry gaps longer than this are reported


class _Gaps:
    def __init__(self, limit: float) -> None:
        self.limit, self.count, self.longest, self.at = limit, 0, 0.0, None
        self.prev = None

    def add(self, t: float) -> None:
        if self.prev is not None:
            d = t - self.prev
            if d > self.limit:
                self.count += 1
                if d > self.longest:
                    self.longest, self.at = d, self.prev
        self.prev = t


def describe_reader(reader) -> LogMetadata:
    """Iterate ``reader.records()`` once; returns its metadata with counts, span, geometry, anomalies."""
    n_scans = n_odom = 0
    t0 = t1 = None
    first: Scan | None = None
    beams_seen: set[int] = set()
    rmin, rmax = math.inf, -math.inf
    path_len = 0.0
    prev_xy = None
    scan_gaps, odom_gaps = _Gaps(SCAN_GAP_S), _Gaps(ODOM_GAP_S)
    dup_scan_stamps = 0
    prev_scan_t = None
    for rec in reader.records():
        t = rec.stamp
        if t0 is None:
            t0 = t
        t1 = t
        if isinstance(rec, Scan):
            n_scans += 1
            if first is None:
                first = rec
            beams_seen.add(rec.ranges.shape[0])
            rmin = min(rmin, rec.range_min)
            rmax = max(rmax, rec.range_max)
            scan_gaps.add(t)
            if prev_scan_t is not None and t == prev_scan_t:
                dup_scan_stamps += 1
            prev_scan_t = t
        elif isinstance(rec, OdometryPose):
            n_odom += 1
            x, y = float(rec.pose[0]), float(rec.pose[1])
            if prev_xy is not None:
                path_len += math.hypot(x - prev_xy[0], y - prev_xy[1])
            prev_xy = (x, y)
            odom_gaps.add(t)
    meta = reader.metadata()
    meta.scans, meta.odometry = n_scans, n_odom
    meta.start_s, meta.end_s = t0, t1
    meta.duration_s = 0.0 if t0 is None else float(t1 - t0)
    meta.path_length_m = path_len
    if first is not None:
        n = first.ranges.shape[0]
        meta.beams = n
        meta.angular_resolution_deg = math.degrees(first.angle_increment)
        # FOV as the angle covered by the beam directions, angle_max - angle_min
        meta.fov_deg = math.degrees(abs(first.angle_increment) * (n - 1))
        meta.min_range_m, meta.max_range_m = rmin, rmax
    an = meta.anomalies
    if n_scans == 0:
        an.append('no scans')
    if n_odom == 0:
        an.append('no odometry (the map needs a scan matcher: --odometry icp)')
    if len(beams_seen) > 1:
        an.append(f'beam count changes within the log: {sorted(beams_seen)}')
    if scan_gaps.count:
        an.append(f'{scan_gaps.count} scan gaps longer than {SCAN_GAP_S:g} s (longest {scan_gaps.longest:.3f} s '
                  f'after t={scan_gaps.at:.3f} s)')
    if odom_gaps.count:
        an.append(f'{odom_gaps.count} odometry gaps longer than {ODOM_GAP_S:g} s (longest '
                  f'{odom_gaps.longest:.3f} s after t={odom_gaps.at:.3f} s)')
    if dup_scan_stamps:
        an.append(f'{dup_scan_stamps} scans share the stamp of the previous scan')
    if meta.backward_pairs:
        an.append(f'{meta.backward_pairs} consecutive scan pairs go back in time in file order '
                  f'(delivered in stamp order)')
    if meta.reordered:
        an.append(f'{meta.reordered} records were moved to restore time order')
    if meta.skipped_total:
        an.append(f'{meta.skipped_total} bad records skipped (first at {meta.skipped[0].where})')
    meta.extra['scan_gaps'] = scan_gaps.count
    meta.extra['odometry_gaps'] = odom_gaps.count
    return meta
