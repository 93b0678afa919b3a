"""Figures for the map products and the run report (matplotlib, Agg backend, no display).

matplotlib is imported inside each function (CONVENTIONS §6) and only the non-interactive
Agg canvas is used, so plotting works on a headless survey laptop or a cluster node.
Every figure is written atomically (temp file + ``os.replace``).
"""
from __future__ import annotations

import gc
import math
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from stsoslam_offline.config import MapConfig
from stsoslam_offline.atomic import atomic_path
from stsoslam_offline.mapping.occupancy import FREE, OCCUPIED, UNKNOWN, classify_cells
from stsoslam_offline.types import LandmarkKind, OccupancyGrid, SlamResult


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig


def _margins(fig, left_in: float, right_in: float, top_in: float, bottom_in: float,
             hspace_in: float = 0.0) -> None:
    """Subplot margins [in] fixed in inches (room for tick labels of up to ~6 characters, the
    axis labels, a title on top and, below, a legend): what ``tight_layout`` would find for
    these figures, without drawing every tick label once more to measure it."""
    w, h = fig.get_size_inches()
    rows = max(1, len(fig.axes))
    avail = h - top_in - bottom_in
    ax_h = max((avail - hspace_in * (rows - 1)) / rows, 0.1 * h)
    fig.subplots_adjust(left=left_in / w, right=1.0 - right_in / w, bottom=bottom_in / h,
                        top=1.0 - top_in / h, hspace=hspace_in / ax_h if rows > 1 else 0.0)


def _save(fig, out_png: Path, dpi: int) -> Path:
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=dpi, format='png')
    # artists hold reference cycles: without this a long run's figures (hundreds of MB at
    # 136k scans) stay allocated until the next automatic collection
    fig.clear()
    gc.collect()
    return out_png


def _first_per_bin(bins: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Indices of the first True of ``mask`` in each run of equal ``bins`` (sorted)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return idx
    _, first = np.unique(bins[idx], return_index=True)
    return idx[first]


def envelope_indices(t: np.ndarray, y: np.ndarray, n_bins: int) -> np.ndarray:
    """Indices of a time series (``t`` ascending) that draw the same line at ``n_bins``
    pixel columns: per column its first and last sample, its minimum and maximum (and its
    first NaN, so gaps stay gaps). All indices when there are few samples anyway."""
    n = t.shape[0]
    if n <= 4 * n_bins:
        return np.arange(n)
    span = float(t[-1] - t[0]) or 1.0
    bins = np.minimum(((t - t[0]) / span * n_bins).astype(np.int64), n_bins - 1)
    starts = np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]])
    ends = np.r_[starts[1:], n] - 1
    with np.errstate(invalid='ignore'):
        lo = np.fmin.reduceat(y, starts)
        hi = np.fmax.reduceat(y, starts)
    run = np.repeat(np.arange(starts.shape[0]), np.diff(np.r_[starts, n]))
    keep = np.concatenate((starts, ends, _first_per_bin(run, y == lo[run]),
                           _first_per_bin(run, y == hi[run]), _first_per_bin(run, np.isnan(y))))
    return np.unique(keep)


def thin_polyline(xy: np.ndarray, cell: float) -> np.ndarray:
    """(K, 2) subset of the (N, 2) polyline ``xy`` for drawing: a vertex is dropped when it
    lies in the same ``cell``-sized square as the vertex before it (``cell`` well below a
    pixel, so the drawn line does not change visibly); first and last are kept."""
    n = xy.shape[0]
    if n <= 2 or not cell > 0:
        return xy
    q = np.floor(xy / cell)
    keep = np.r_[True, np.any(q[1:] != q[:-1], axis=1)]
    keep[-1] = True
    return xy[keep]


def _nice_length(span_m: float) -> float:
    """A round scale-bar length (1, 2 or 5 × 10^k m) of about a fifth of ``span_m``."""
    target = max(span_m / 5.0, 1e-3)
    k = math.floor(math.log10(target))
    for m in (5, 2, 1):
        if m * 10 ** k <= target:
            return m * 10 ** k
    return 10 ** k


def _scale_bar(ax, x0: float, x1: float, y0: float, y1: float) -> None:
    length = _nice_length(x1 - x0)
    bx = x0 + 0.04 * (x1 - x0)
    by = y0 + 0.05 * (y1 - y0)
    ax.plot([bx, bx + length], [by, by], color='k', lw=4, solid_capstyle='butt', zorder=6)
    label = f'{length:g} m' if length >= 1 else f'{length * 100:g} cm'
    ax.text(bx + length / 2, by + 0.015 * (y1 - y0), label, ha='center', va='bottom',
            fontsize=9, zorder=6, bbox={'facecolor': 'white', 'alpha': 0.7, 'lw': 0, 'pad': 1})


_GREY_UNKNOWN = 205                  # map_server's unknown grey (as in map.pgm)


def reduce_classes(cls: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """(H, W) cell classes → (out_h, out_w) pixels (out_h ≤ H, out_w ≤ W), each pixel the
    most telling class of the cells it covers: OCCUPIED if any is occupied, else FREE if
    any is free, else UNKNOWN — so a wall one cell thick survives the reduction (picking
    one cell per pixel, as nearest-neighbour resampling does, drops part of it)."""
    h, w = cls.shape
    out_h, out_w = max(1, min(int(out_h), h)), max(1, min(int(out_w), w))
    if (out_h, out_w) == (h, w):
        return cls
    prio = (cls + 1).astype(np.uint8)                      # UNKNOWN 0 < FREE 1 < OCCUPIED 2
    rows = (np.arange(out_h) * h) // out_h                 # first cell row of every pixel row
    cols = (np.arange(out_w) * w) // out_w
    red = np.maximum.reduceat(np.maximum.reduceat(prio, rows, axis=0), cols, axis=1)
    return red.astype(np.int8) - 1


def _grey_image(cls: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey, the same three classes as map.pgm: free white (255), occupied
    black (0), unknown map_server's 205 grey (cells crossed by only a stray ray or two stay
    unknown, so the picture shows what the map asserts, not every dropout beam)."""
    grey = np.full(cls.shape, _GREY_UNKNOWN, np.uint8)
    grey[cls == FREE] = 255
    grey[cls == OCCUPIED] = 0
    return grey


def plot_map(out_png: Path, grid: OccupancyGrid | None, result: SlamResult, cfg: MapConfig,
             title: str | None = None, dpi: int = 150, stats_out: dict | None = None) -> Path:
    """``map.png``: the occupancy map with the SLAM trajectory, the raw odometry (faint),
    the wall (line) and corner landmarks, a scale bar in metres, a legend and a title.

    Args:
        out_png: file to write.
        grid: occupancy grid (``None``: landmarks and trajectories only).
        result: the run (``trajectory``, ``odometry``, ``landmarks``).
        cfg: ``map`` section (thresholds for the grey levels).
        title: figure title; the default names the scan count and path length.
        dpi: resolution of the PNG. The grid is drawn only inside the view, and where it
            has more cells than the axes have pixels it is reduced to about the axes' size
            (``reduce_classes``: occupied wins, then free), so memory and time follow the
            figure size, not the grid size.
        stats_out: if given, receives ``png_cells_per_pixel`` (grid cells per image pixel
            along x; 1.0 when not reduced).
    Returns:
        ``out_png``.
    """
    traj = result.trajectory.poses[:, :2] if len(result.trajectory) else np.zeros((0, 2))
    odom = result.odometry.poses[:, :2] if len(result.odometry) else np.zeros((0, 2))
    lms = result.landmarks
    # extent: the grid's confidently known cells (free or occupied; lone no-return rays
    # through doorways would otherwise zoom the view out to the sensor's range), the
    # trajectories and the landmarks
    boxes = []
    cls = None
    if grid is not None and grid.log_odds.size > 1:
        cls = classify_cells(grid, cfg.occupied_thresh, cfg.free_thresh)
        known = cls != UNKNOWN
        if known.any():
            rows, cols = np.flatnonzero(known.any(axis=1)), np.flatnonzero(known.any(axis=0))
            gx0, gy0, res = float(grid.origin[0]), float(grid.origin[1]), grid.resolution
            boxes.append([gx0 + cols[0] * res, gy0 + rows[0] * res,
                          gx0 + (cols[-1] + 1) * res, gy0 + (rows[-1] + 1) * res])
    pts = [traj]
    if len(lms):
        finite = np.isfinite(lms.segments).all(axis=(1, 2))
        pts.append(lms.segments[finite].reshape(-1, 2))
        pts.append(lms.means[lms.kind == LandmarkKind.POINT])
    allp = np.concatenate([p for p in pts if p.size] or [np.zeros((1, 2))])
    boxes.append([allp[:, 0].min(), allp[:, 1].min(), allp[:, 0].max(), allp[:, 1].max()])
    b = np.asarray(boxes)
    x0, y0, x1, y1 = b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max()
    pad = 0.03 * max(x1 - x0, y1 - y0, 1.0)
    x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    width = 10.0
    height = float(np.clip(width * aspect, 4.0, 14.0)) + 0.8
    fig = _figure(width, height)
    ax = fig.add_subplot(1, 1, 1)
    # fixed margins [in] (tight_layout would measure every tick label: a third of the figure's
    # cost); the legend's strip is reserved below the axes until we know there is none
    margins = dict(left_in=0.85, right_in=0.25, top_in=0.45, bottom_in=0.6)
    legend_in = 0.45
    # pixels per metre of the equal-aspect axes inside those margins (the smaller of the two
    # directions), so the grid image is never given more rows or columns than it gets pixels:
    # nearest-neighbour resampling would drop whole rows, and one-cell walls with them
    ax_w_px = (width - margins['left_in'] - margins['right_in']) * dpi
    ax_h_px = (height - margins['top_in'] - margins['bottom_in'] - legend_in) * dpi
    px_per_m = max(min(ax_w_px / max(x1 - x0, 1e-9), ax_h_px / max(y1 - y0, 1e-9)), 1e-9)
    if cls is not None:
        # only the cells inside the view
        res = float(grid.resolution)
        gx0, gy0 = float(grid.origin[0]), float(grid.origin[1])
        h, w = cls.shape
        c0 = int(np.clip(np.floor((x0 - gx0) / res), 0, w))
        c1 = int(np.clip(np.ceil((x1 - gx0) / res), c0, w))
        r0 = int(np.clip(np.floor((y0 - gy0) / res), 0, h))
        r1 = int(np.clip(np.ceil((y1 - gy0) / res), r0, h))
        view = cls[r0:r1, c0:c1]
        del cls
        if view.size:
            # matplotlib's memory follows the image's pixels: never hand it more rows or
            # columns than the axes have pixels along them (reduce_classes keeps occupied)
            px = view.shape[0] * res * px_per_m, view.shape[1] * res * px_per_m
            img = _grey_image(reduce_classes(view, int(min(view.shape[0], max(1.0, np.floor(px[0])))),
                                             int(min(view.shape[1], max(1.0, np.floor(px[1]))))))
            if stats_out is not None:
                stats_out['png_cells_per_pixel'] = round(view.shape[1] / img.shape[1], 3)
            # one grey channel resampled as data (~20 bytes per pixel in matplotlib; an RGB
            # image takes the RGBA path at ~90)
            ax.imshow(img, cmap='gray', vmin=0, vmax=255, origin='lower', interpolation='nearest',
                      interpolation_stage='data',
                      extent=(gx0 + c0 * res, gx0 + c1 * res, gy0 + r0 * res, gy0 + r1 * res),
                      zorder=1)
            del img, view
    else:
        ax.set_facecolor((0.8, 0.8, 0.8))
    # a quarter pixel of the 10 in wide figure: a long log's 10^5 vertices cost matplotlib
    # memory while drawing, not a visible difference
    cell = 0.25 * (x1 - x0) / (width * dpi)
    if odom.shape[0] >= 2:
        o = thin_polyline(odom, cell)
        ax.plot(o[:, 0], o[:, 1], color='tab:orange', lw=0.8, alpha=0.45,
                label='raw odometry', zorder=2)
    if traj.shape[0] >= 2:
        tr = thin_polyline(traj, cell)
        ax.plot(tr[:, 0], tr[:, 1], color='tab:blue', lw=1.2, label='SLAM trajectory',
                zorder=3)
        ax.plot(traj[0, 0], traj[0, 1], marker='o', color='tab:green', ms=7, ls='none',
                label='start', zorder=5)
        ax.plot(traj[-1, 0], traj[-1, 1], marker='s', color='tab:red', ms=6, ls='none',
                label='end', zorder=5)
    if len(lms):
        lines = (lms.kind == LandmarkKind.LINE) & np.isfinite(lms.segments).all(axis=(1, 2))
        if lines.any():
            from matplotlib.collections import LineCollection
            ax.add_collection(LineCollection(lms.segments[lines], colors='tab:purple',
                                             linewidths=1.4, zorder=4, alpha=0.9,
                                             label=f'walls (line landmarks: {int(lines.sum())})'))
        corners = lms.kind == LandmarkKind.POINT
        if corners.any():
            c = lms.means[corners]
            ax.plot(c[:, 0], c[:, 1], marker='+', color='tab:red', ms=7, mew=1.5, ls='none',
                    label=f'corners ({int(corners.sum())})', zorder=4)
    _scale_bar(ax, x0, x1, y0, y1)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    if title is None:
        n = len(result.trajectory)
        length = float(np.linalg.norm(np.diff(traj, axis=0), axis=1).sum()) if n > 1 else 0.0
        title = f'stsoslam-offline map: {n} scans, path {length:.1f} m'
    ax.set_title(title)
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        # below the axes, so it never hides a part of the map
        fig.legend(handles, labels, loc='lower center', ncol=min(len(handles), 4), fontsize=8,
                   frameon=False)
    margins['bottom_in'] += legend_in if handles else 0.0
    _margins(fig, **margins)
    return _save(fig, out_png, dpi)


def plot_uncertainty(out_png: Path, stamps: ArrayLike, pose_std: ArrayLike,
                     update_stamps: ArrayLike, ess: ArrayLike, fading: ArrayLike | None = None,
                     degenerate_stretches: list[tuple[float, float]] | None = None,
                     num_particles: int | None = None, dpi: int = 130) -> Path:
    """Pose uncertainty and effective particle count over time; degenerate stretches shaded.

    Args:
        out_png: file to write.
        stamps: (T,) scan stamps [s] (``result.trajectory.stamps``).
        pose_std: (T,) std of particle positions per scan [m] (``result.pose_std``).
        update_stamps: (U,) filter update stamps [s] (``result.update_stamps``).
        ess: (U,) effective sample size before resampling (``result.ess``).
        fading: (U,) mean STF fading factor lambda (``result.fading``); drawn when it is not
            identically 1.
        degenerate_stretches: (t_start, t_end) [s] where the scans constrain the pose in too
            few directions (e.g. a featureless drive) and the map leans on odometry alone.
        num_particles: P, drawn as the ESS ceiling when given.
    Returns:
        ``out_png``. Time on the x axis is in seconds from the first scan.
    """
    t = np.asarray(stamps, float)
    sd = np.asarray(pose_std, float)
    tu = np.asarray(update_stamps, float)
    e = np.asarray(ess, float)
    f = None if fading is None else np.asarray(fading, float)
    t0 = float(t[0]) if t.size else (float(tu[0]) if tu.size else 0.0)
    show_fading = f is not None and f.size and np.any(np.abs(f - 1.0) > 1e-9)
    nrows = 3 if show_fading else 2
    fig = _figure(10.0, 2.4 * nrows + 0.6)
    axes = [fig.add_subplot(nrows, 1, i + 1) for i in range(nrows)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    if degenerate_stretches:
        # one collection per axes (x in data, y spanning the axes), not one patch per stretch
        from matplotlib.collections import PolyCollection
        ab = np.asarray(degenerate_stretches, float).reshape(-1, 2) - t0
        verts = np.stack([np.column_stack((ab[:, 0], np.zeros(len(ab)))),
                          np.column_stack((ab[:, 1], np.zeros(len(ab)))),
                          np.column_stack((ab[:, 1], np.ones(len(ab)))),
                          np.column_stack((ab[:, 0], np.ones(len(ab))))], axis=1)
        for i, ax in enumerate(axes):
            ax.add_collection(PolyCollection(
                verts, transform=ax.get_xaxis_transform(), facecolors='tab:red', alpha=0.18,
                linewidths=0, label='degenerate: map leans on odometry' if i == 0 else None),
                autolim=False)
            ax.update_datalim(np.column_stack((ab.ravel(), np.zeros(ab.size))), updatey=False)
    # time series reduced to what 10 in at the figure's dpi can show (min/max per column)
    n_cols = int(10.0 * dpi)
    ax = axes[0]
    if t.size:
        k = envelope_indices(t, sd, n_cols)
        ax.plot(t[k] - t0, sd[k], color='tab:blue', lw=1.0, label='pose std (particles)')
    ax.set_ylabel('position std [m]')
    ax.set_title('Pose uncertainty and particle diversity over the run')
    ax.grid(True, alpha=0.3)
    ax = axes[1]
    ku = envelope_indices(tu, e, n_cols) if tu.size else np.zeros(0, np.int64)
    if tu.size:
        ax.plot(tu[ku] - t0, e[ku], color='tab:green', lw=1.0, label='effective particles (ESS)')
    if num_particles:
        ax.axhline(num_particles, color='k', lw=0.8, ls='--', label=f'P = {num_particles}')
    ax.set_ylabel('ESS [particles]')
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    if show_fading:
        ax = axes[2]
        kf = envelope_indices(tu, f, n_cols)
        ax.plot(tu[kf] - t0, f[kf], color='tab:purple', lw=1.0, label='STF fading factor (mean)')
        ax.set_ylabel('fading λ')
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel('time since first scan [s]')
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc='upper right', fontsize=8, framealpha=0.85)
    _margins(fig, left_in=0.85, right_in=0.25, top_in=0.4, bottom_in=0.55, hspace_in=0.35)
    return _save(fig, out_png, dpi)
