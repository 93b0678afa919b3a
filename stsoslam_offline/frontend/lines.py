"""Line segments from one planar scan: adaptive breakpoints, split-and-merge, TLS fits.

Pipeline (all vectorised over beams; loops run only over split/merge *rounds*, each
round handling every segment of the scan at once):

1. Breakpoints — Borges & Aldon, "Line extraction in 2D range images for mobile robotics",
   J. Intell. Robot. Syst. 40 (2004): consecutive valid returns p_{n-1}, p_n are split when
   ``|p_n - p_{n-1}| > r_{n-1} sin(dphi) / sin(lambda - dphi) + 3 sigma_r`` (dphi the angle
   between the two beams, lambda the worst incidence angle accepted on a wall). A run of
   invalid beams (no return, beyond ``max_range_m``) is always a breakpoint.
2. Split — iterative end-point fit: a segment is cut at its point farthest from the chord
   through its end points while that distance exceeds max(split_threshold_m, 4 sigma_r).
3. Merge — adjacent pieces of one breakpoint run are joined while their joint total-least-
   squares fit keeps every point within max(that threshold, 5 sigma_r); the cut between
   pieces that still touch is then moved to where the points change line.
4. Fit — total least squares in Hessian normal form ``x cos(alpha) + y sin(alpha) = rho``
   (rho >= 0), with the closed-form first-order covariance of (rho, alpha) from per-point
   noise perpendicular to the line (Pfister, Roumeliotis & Burdick, "Weighted line fitting
   algorithms for mobile robot map building and efficient data representation", ICRA 2003,
   Sec. III; Arras & Siegwart 1997 give the same propagation). With e_i the perpendicular
   offsets, s_i the along-line coordinates about the centroid c and sigma_i^2 the variance
   of e_i (range noise projected on the normal, ``sigma_r^2 cos^2(beam - alpha)``):

       d_alpha = -sum(s_i e_i) / sum(s_i^2)            d_rho_c = mean(e_i)
       rho = c . n(alpha)  =>  d_rho = d_rho_c + s_c d_alpha,  s_c = c . (-sin a, cos a)

   so var(alpha) = sum(s^2 sigma^2)/S2^2, var(rho_c) = sum(sigma^2)/n^2,
   cov(rho_c, alpha) = -sum(s sigma^2)/(n S2), then J = [[1, s_c], [0, 1]].

Lines are fitted in the ROBOT frame (points mapped through ``scan.sensor_pose``), so
(rho, alpha) are directly the observation of ALGORITHM §5.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.types import Scan

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class LineSegments:
    """Lines extracted from one scan, robot frame, ordered by beam index.

    Attributes:
        rho: (L,) distance of the line from the robot origin [m], >= 0.
        alpha: (L,) direction of the line normal [rad], wrapped.
        cov: (L, 2, 2) covariance of (rho, alpha) [m^2, m rad, rad^2].
        endpoints: (L, 2, 2) first and last point of the segment projected on the line [m].
        n_points: (L,) number of returns fitted.
        length: (L,) distance between the end points [m].
        rms: (L,) RMS perpendicular residual of the fit [m].
        first_beam: (L,) beam index of the first point (into ``scan.ranges``).
        last_beam: (L,) beam index of the last point.
    """
    rho: F64
    alpha: F64
    cov: F64
    endpoints: F64
    n_points: I64
    length: F64
    rms: F64
    first_beam: I64
    last_beam: I64

    def __len__(self) -> int:
        return int(self.rho.shape[0])

    @staticmethod
    def empty() -> 'LineSegments':
        z = np.zeros(0)
        zi = np.zeros(0, np.int64)
        return LineSegments(z, z, np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), zi, z, z, zi, zi)


def usable_beams(scan: Scan, cfg: FrontendConfig) -> NDArray[np.bool_]:
    """(N,) beams used for features: a real return closer than ``cfg.max_range_m``."""
    with np.errstate(invalid='ignore'):
        return scan.valid & (scan.ranges <= cfg.max_range_m)


def breakpoints(ranges: F64, angles: F64, beam_idx: I64, cfg: FrontendConfig) -> NDArray[np.bool_]:
    """Adaptive breakpoint test between consecutive usable returns (Borges & Aldon 2004).

    Args:
        ranges: (K,) ranges of the usable returns [m], in beam order.
        angles: (K,) their beam angles [rad].
        beam_idx: (K,) their indices in the scan (a jump > 1 means invalid beams between).
        cfg: front-end settings (``breakpoint_lambda_deg``, ``breakpoint_sigma_m``).
    Returns:
        (K - 1,) True where a new segment starts at return k + 1.
    """
    if ranges.shape[0] < 2:
        return np.zeros(0, bool)
    dphi = np.abs(angles[1:] - angles[:-1])        # np.diff, without its wrapper's cost
    lam = np.deg2rad(cfg.breakpoint_lambda_deg)
    # sin(lambda - dphi) <= 0 would mean any gap is acceptable: clip so that the test stays finite.
    denom = np.maximum(np.sin(lam - dphi), 1e-6)
    d_max = ranges[:-1] * np.sin(dphi) / denom + 3.0 * cfg.breakpoint_sigma_m
    x = ranges * np.cos(angles)
    y = ranges * np.sin(angles)
    gap = np.hypot(x[1:] - x[:-1], y[1:] - y[:-1])
    return (gap > d_max) | ((beam_idx[1:] - beam_idx[:-1]) > 1)


def _segment_index(starts: I64, ends: I64) -> tuple[I64, I64, I64]:
    """Flattened point indices of segments [starts, ends), their segment id and offsets."""
    lens = ends - starts
    offsets = lens.cumsum()
    total = int(offsets[-1])
    offsets -= lens
    seg = np.repeat(np.arange(starts.shape[0]), lens)
    idx = np.repeat(starts - offsets, lens)
    idx += np.arange(total)
    return idx, seg, offsets


def _first_per_segment(mask: NDArray[np.bool_], seg: I64) -> I64:
    """Flat position of the first True of ``mask`` in each segment (every segment has one)."""
    hit = mask.nonzero()[0]
    hs = seg[hit]
    first = np.empty(hit.shape[0], bool)
    first[0] = True
    np.not_equal(hs[1:], hs[:-1], out=first[1:])
    return hit[first]


def _split(x: F64, y: F64, starts: I64, ends: I64, thr: float, min_pts: int) -> tuple[I64, I64]:
    """Iterative end-point fit over all segments at once; pieces under ``min_pts`` are not cut."""
    keep_s: list[I64] = []
    keep_e: list[I64] = []
    s, e = starts, ends
    while s.shape[0]:
        idx, seg, offsets = _segment_index(s, e)
        total = idx.shape[0]
        x0, y0 = x[s], y[s]
        cx, cy = x[e - 1] - x0, y[e - 1] - y0
        norm = np.hypot(cx, cy)
        ok = norm > 1e-9
        inv = 1.0 / np.where(ok, norm, 1.0)
        nx, ny = -cy * inv, cx * inv
        rx = x[idx] - x0[seg]
        ry = y[idx] - y0[seg]
        dist = np.abs(rx * nx[seg] + ry * ny[seg])
        if not ok.all():
            # a degenerate chord (both ends on one spot): distance to that spot instead
            bad = ~ok[seg]
            dist[bad] = np.hypot(rx[bad], ry[bad])
        dmax = np.maximum.reduceat(dist, offsets)
        # (S,) farthest point per segment (the first one on ties)
        k = np.minimum.reduceat(np.where(dist == dmax[seg], idx, total + x.shape[0]), offsets)
        cut = dmax > thr
        if not cut.any():
            keep_s.append(s)
            keep_e.append(e)
            break
        keep_s.append(s[~cut])
        keep_e.append(e[~cut])
        # Cut at k: the farthest point starts the right piece (disjoint pieces, so that two
        # lines meeting at a corner share no point and their fits stay independent).
        sc, ec, kc = s[cut], e[cut], k[cut]
        ns = np.empty(2 * sc.shape[0], np.int64)
        ne = np.empty_like(ns)
        ns[0::2] = sc
        ns[1::2] = kc
        ne[0::2] = kc
        ne[1::2] = ec
        # Pieces too short to be a line are not split further but kept: the merge step may
        # give their points back to a neighbouring wall (e.g. the last points before a corner).
        big = (ne - ns) >= min_pts
        keep_s.append(ns[~big])
        keep_e.append(ne[~big])
        s, e = ns[big], ne[big]
    s = np.concatenate(keep_s)
    e = np.concatenate(keep_e)
    order = np.argsort(s, kind='stable')
    return s[order], e[order]


def _segment_offsets(starts: I64, ends: I64) -> I64:
    lens = ends - starts
    return np.cumsum(lens) - lens


def _moments(x: F64, y: F64, starts: I64, ends: I64):
    """TLS line of each segment: centroid, alpha (rho >= 0), residual arrays and bookkeeping."""
    idx, seg, offsets = _segment_index(starts, ends)
    n = (ends - starts).astype(float)
    px, py = x[idx], y[idx]
    mx = np.add.reduceat(px, offsets) / n
    my = np.add.reduceat(py, offsets) / n
    dx = px - mx[seg]
    dy = py - my[seg]
    sxx = np.add.reduceat(dx * dx, offsets)
    syy = np.add.reduceat(dy * dy, offsets)
    sxy = np.add.reduceat(dx * dy, offsets)
    alpha = 0.5 * np.arctan2(-2.0 * sxy, syy - sxx)
    ca, sa = np.cos(alpha), np.sin(alpha)
    rho = mx * ca + my * sa
    neg = rho < 0
    # rho >= 0: flip the normal (alpha + pi) where the fit came out on the far side
    sign = np.where(neg, -1.0, 1.0)
    ca, sa, rho = ca * sign, sa * sign, rho * sign
    alpha = (np.arctan2(sa, ca) + np.pi) % (2.0 * np.pi) - np.pi     # wrapped to [-pi, pi)
    e = dx * ca[seg] + dy * sa[seg]                              # perpendicular residuals
    return idx, seg, offsets, n, mx, my, dx, dy, alpha, ca, sa, rho, e


def _max_residual(x: F64, y: F64, starts: I64, ends: I64) -> F64:
    """(S,) largest perpendicular residual of each segment's TLS fit [m].

    ``_moments`` up to the normal direction, without the rho >= 0 flip and the wrap of alpha:
    flipping the normal negates every residual exactly, so |e| is the same bit for bit.
    """
    idx, seg, offsets = _segment_index(starts, ends)
    n = (ends - starts).astype(float)
    px, py = x[idx], y[idx]
    dx = px - (np.add.reduceat(px, offsets) / n)[seg]
    dy = py - (np.add.reduceat(py, offsets) / n)[seg]
    sxx = np.add.reduceat(dx * dx, offsets)
    syy = np.add.reduceat(dy * dy, offsets)
    sxy = np.add.reduceat(dx * dy, offsets)
    alpha = 0.5 * np.arctan2(-2.0 * sxy, syy - sxx)
    e = dx * np.cos(alpha)[seg] + dy * np.sin(alpha)[seg]
    return np.maximum.reduceat(np.abs(e), offsets)


def _fit(x: F64, y: F64, beam_dir: F64, starts: I64, ends: I64, sigma_r: float) -> dict:
    """Total-least-squares fit and (rho, alpha) covariance of each segment [starts, ends)."""
    idx, seg, offsets, n, mx, my, dx, dy, alpha, ca, sa, rho, e = _moments(x, y, starts, ends)
    s_along = -dx * sa[seg] + dy * ca[seg]
    rms = np.sqrt(np.add.reduceat(e * e, offsets) / n)
    # per-point variance of the perpendicular offset: range noise projected on the normal
    var_i = sigma_r ** 2 * np.cos(beam_dir[idx] - alpha[seg]) ** 2
    ss = s_along * s_along
    s2 = np.maximum(np.add.reduceat(ss, offsets), 1e-12)
    var_a = np.add.reduceat(ss * var_i, offsets) / s2 ** 2
    var_rc = np.add.reduceat(var_i, offsets) / n ** 2
    cov_rc_a = -np.add.reduceat(s_along * var_i, offsets) / (n * s2)
    s_c = -mx * sa + my * ca
    S = starts.shape[0]
    cov = np.empty((S, 2, 2))
    cov[:, 0, 0] = var_rc + 2.0 * s_c * cov_rc_a + s_c ** 2 * var_a
    cov[:, 0, 1] = cov[:, 1, 0] = cov_rc_a + s_c * var_a
    cov[:, 1, 1] = var_a
    # end points: first and last return projected on the line
    ends_pts = np.empty((S, 2, 2))
    for k, j in ((0, starts), (1, ends - 1)):
        off = x[j] * ca + y[j] * sa - rho
        ends_pts[:, k, 0] = x[j] - off * ca
        ends_pts[:, k, 1] = y[j] - off * sa
    return dict(rho=rho, alpha=alpha, cov=cov, endpoints=ends_pts, rms=rms)


def _refine_boundaries(x: F64, y: F64, run_id: I64, s: I64, e: I64, fit: dict, half: int = 3) -> bool:
    """Move the cut between touching pieces to where the points change line (in place).

    The end-point fit cuts at the point farthest from the chord, which near a corner may be
    the first point of the next wall; each point within ``half`` of the cut goes to the piece
    whose fitted line it is closer to. Returns whether any cut moved.
    """
    lens = e - s
    adj = ((e[:-1] == s[1:]) & (run_id[s[:-1]] == run_id[s[1:]])
           & (lens[:-1] >= 2 * half) & (lens[1:] >= 2 * half)).nonzero()[0]
    if adj.size == 0:
        return False
    ra, aa = fit['rho'][adj], fit['alpha'][adj]
    rb, ab = fit['rho'][adj + 1], fit['alpha'][adj + 1]
    k = s[adj + 1]
    idx = k[:, None] + np.arange(-half, half)                       # (P, 2 half)
    idx = np.clip(idx, s[adj][:, None], e[adj + 1][:, None] - 1)
    px, py = x[idx], y[idx]
    res_a = np.abs(px * np.cos(aa)[:, None] + py * np.sin(aa)[:, None] - ra[:, None])
    res_b = np.abs(px * np.cos(ab)[:, None] + py * np.sin(ab)[:, None] - rb[:, None])
    to_b = res_b < res_a
    # the first point (from the left) that belongs to B becomes B's first point
    first = np.where(to_b.any(1), idx[np.arange(adj.size), np.argmax(to_b, 1)], idx[:, -1] + 1)
    # keep both pieces at least 2 points long
    first = np.clip(first, s[adj] + 2, e[adj + 1] - 2)
    moved = first != k
    if not moved.any():
        return False
    e[adj] = first
    s[adj + 1] = first
    return True


def _merge(x: F64, y: F64, run_id: I64, starts: I64, ends: I64, thr: float) -> tuple[I64, I64]:
    """Join adjacent pieces of the same breakpoint run while their joint fit stays within ``thr``."""
    while starts.shape[0] > 1:
        cand = ((ends[:-1] == starts[1:]) & (run_id[starts[:-1]] == run_id[starts[1:]])).nonzero()[0]
        if cand.size == 0:
            break
        ok = cand[_max_residual(x, y, starts[cand], ends[cand + 1]) <= thr]
        if ok.size == 0:
            break
        # Non-overlapping merges only: along a chain of mergeable pairs take every other one.
        take: list[int] = []
        last = -2
        for c in ok.tolist():          # a handful of candidates per scan
            if c != last + 1:
                take.append(c)
                last = c
            else:
                last = -2  # skip c; c + 1 may pair with c + 2 next round
        t = np.asarray(take, np.int64)
        ends = ends.copy()
        ends[t] = ends[t + 1]
        keep = np.ones(starts.shape[0], bool)
        keep[t + 1] = False
        starts, ends = starts[keep], ends[keep]
    return starts, ends


def extract_lines(scan: Scan, cfg: FrontendConfig) -> LineSegments:
    """Line segments of one scan in the robot frame (see the module docstring).

    Args:
        scan: one scan; invalid beams and beams beyond ``cfg.max_range_m`` are ignored and
            break segments.
        cfg: ``min_line_points``, ``min_line_length_m``, ``split_threshold_m``,
            ``breakpoint_*``, ``range_sigma_m``.
    Returns:
        The segments, ordered by beam index.
    """
    return extract_lines_batch([scan], cfg)[0]


def extract_lines_batch(scans: Sequence[Scan], cfg: FrontendConfig) -> list[LineSegments]:
    """``extract_lines`` for many scans at once (same result, scan by scan).

    All scans' returns are concatenated (a scan boundary is a breakpoint), so every numpy
    call of the split/merge rounds serves the whole batch: numpy's per-call overhead, not
    arithmetic, dominates on 180-beam scans (~0.8 ms per scan alone vs ~0.1 ms in batches
    of a few hundred on the development machine).

    Args:
        scans: scans of any beam counts and sensor poses.
        cfg: the front-end section of the config.
    Returns:
        One ``LineSegments`` per scan, in order.
    """
    lines, scan_of_seg = lines_flat(scans, cfg)
    return split_by_scan(lines, scan_of_seg, len(scans))


def split_by_scan(lines: LineSegments, scan_of_seg: I64, n_scans: int) -> list[LineSegments]:
    """Cut concatenated segments (sorted by scan) into one ``LineSegments`` per scan."""
    cuts = np.searchsorted(scan_of_seg, np.arange(n_scans + 1))
    fields = [getattr(lines, f) for f in LineSegments.__slots__]
    out = []
    for k in range(n_scans):
        a, b = cuts[k], cuts[k + 1]
        out.append(LineSegments(*(f[a:b] for f in fields)) if b > a else LineSegments.empty())
    return out


def lines_flat(scans: Sequence[Scan], cfg: FrontendConfig) -> tuple[LineSegments, I64]:
    """All scans' segments concatenated (sorted by scan, then beam) and the scan of each."""
    flat = _lines_flat(scans, cfg)
    if flat is None:
        return LineSegments.empty(), np.zeros(0, np.int64)
    sid, fields = flat
    return LineSegments(*fields), sid


def _lines_flat(scans: Sequence[Scan], cfg: FrontendConfig):
    """Segments of all scans as flat arrays sorted by (scan, beam), or None when there are none."""
    if len(scans) == 0:
        return None
    min_pts = max(int(cfg.min_line_points), 2)
    if len(scans) == 1:
        # one scan (run_slam's per-scan call): the same arrays without the batch bookkeeping
        scan = scans[0]
        r_all = scan.ranges
        with np.errstate(invalid='ignore'):
            use = np.isfinite(r_all) & (r_all >= scan.range_min) & (r_all < scan.range_max) \
                & (r_all <= cfg.max_range_m)
        beam = use.nonzero()[0]
        r = r_all[beam]
        if r.shape[0] < min_pts:
            return None
        a = scan.angle_min + scan.angle_increment * beam
        sid = np.zeros(beam.shape[0], np.int64)
        gbeam = beam
        sx, sy, sth = (float(v) for v in scan.sensor_pose[:3])
    else:
        rs, angs, beams, sids, sxs, sys_, sths = [], [], [], [], [], [], []
        gofs = []            # global beam offset of each scan: a jump > 1 marks the boundary
        g = 0
        for k, scan in enumerate(scans):
            r_all = scan.ranges
            with np.errstate(invalid='ignore'):
                use = np.isfinite(r_all) & (r_all >= scan.range_min) & (r_all < scan.range_max) \
                    & (r_all <= cfg.max_range_m)
            beam = use.nonzero()[0]
            rs.append(r_all[beam])
            angs.append(scan.angle_min + scan.angle_increment * beam)
            beams.append(beam)
            sids.append(np.full(beam.shape[0], k, np.int64))
            gofs.append(np.full(beam.shape[0], g, np.int64))
            g += r_all.shape[0] + 2
            sxs.append(float(scan.sensor_pose[0]))
            sys_.append(float(scan.sensor_pose[1]))
            sths.append(float(scan.sensor_pose[2]))
        r = np.concatenate(rs)
        if r.shape[0] < min_pts:
            return None
        a = np.concatenate(angs)
        beam = np.concatenate(beams)
        sid = np.concatenate(sids)
        gbeam = beam + np.concatenate(gofs)
        sx, sy, sth = np.asarray(sxs)[sid], np.asarray(sys_)[sid], np.asarray(sths)[sid]
    # sensor frame -> robot frame
    ang = a + sth
    x = sx + r * np.cos(ang)
    y = sy + r * np.sin(ang)
    bp = breakpoints(r, a, gbeam, cfg)
    brk = bp.nonzero()[0] + 1
    run_s = np.concatenate(([0], brk))
    run_e = np.concatenate((brk, [r.shape[0]]))
    big = (run_e - run_s) >= min_pts
    run_s, run_e = run_s[big], run_e[big]
    if run_s.shape[0] == 0:
        return None
    run_id = np.concatenate(([0], np.cumsum(bp)))          # (K,) breakpoint run of each return
    # A threshold near the noise would cut every wall into pieces (the largest of 100 Gaussian
    # residuals is ~3 sigma): split above 4 sigma_r, merge while every residual is under 5 sigma_r.
    thr = max(cfg.split_threshold_m, 4.0 * cfg.range_sigma_m)
    s, e = _split(x, y, run_s, run_e, thr, min_pts)
    s, e = _merge(x, y, run_id, s, e, max(thr, 5.0 * cfg.range_sigma_m))
    fit = _fit(x, y, ang, s, e, cfg.range_sigma_m)
    if _refine_boundaries(x, y, run_id, s, e, fit):
        fit = _fit(x, y, ang, s, e, cfg.range_sigma_m)
    ep = fit['endpoints']
    length = np.hypot(ep[:, 1, 0] - ep[:, 0, 0], ep[:, 1, 1] - ep[:, 0, 1])
    n = e - s
    keep = (n >= min_pts) & (length >= cfg.min_line_length_m) & (fit['rms'] <= thr)
    if not keep.any():
        return None
    s, e = s[keep], e[keep]
    fields = (fit['rho'][keep], fit['alpha'][keep], fit['cov'][keep], ep[keep],
              n[keep].astype(np.int64), length[keep], fit['rms'][keep],
              beam[s].astype(np.int64), beam[e - 1].astype(np.int64))
    return sid[s], fields
