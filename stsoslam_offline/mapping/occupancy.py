"""Log-odds occupancy grid from a trajectory and the raw scans (streaming, vectorised).

The grid is a by-product of the landmark SLAM: the filter estimates one robot pose per
scan, and every scan is then ray-cast from that pose into a log-odds grid (the classic
inverse sensor model, Thrun, Burgard & Fox, *Probabilistic Robotics* §9.2 — the paper
behind this project maps landmarks only, so this module cites no equation of it).

Model (per beam, in the world frame; beam = ``compose(robot_pose, scan.sensor_pose)``
then polar):

- a valid return at range ``r <= cfg.max_range_m`` adds ``cfg.log_odds_hit`` to the cell
  holding the endpoint and ``cfg.log_odds_miss`` once to every other cell the beam crosses;
- a valid return beyond ``cfg.max_range_m`` clears space up to ``cfg.max_range_m`` and
  marks no hit;
- a no-return (``r >= scan.range_max`` or ``+inf``) clears space up to
  ``min(cfg.max_range_m, scan.range_max)`` without a hit when ``cfg.noreturn_beams ==
  'clear'`` (the default; set 'ignore' for a scanner whose max-range readings are dropouts
  on dark or wet surfaces, which would otherwise erase the walls behind them);
- other invalid beams (NaN, ``-inf``, below ``range_min``) clear up to that same range when
  ``cfg.invalid_beams == 'clear'`` (the default) and are dropped when it is ``'ignore'``;
- log-odds are clamped to ``±cfg.log_odds_clamp``.

Ray casting is a DDA (the Bresenham stepping rule): every ray advances exactly one cell
along its major axis per sample and the minor coordinate follows the ray, so each beam
updates each cell it crosses once and never its own endpoint cell as a miss. The per-beam
set-up is vectorised over a batch; the samples' cells are keyed tile-major and counted over
the tiles the batch touched only (memory follows the area a batch of scans touched, not its
bounding box), then added to those tiles whole. The counting and the tile updates run as
numba loops (``_count_ray_samples``, ``_apply_tile``; Intel: 159 M samples at ~3.7 ns each);
the numpy reference (``_RAY_KERNEL = 'numpy'``: rays sorted by length in padded (beams ×
steps) blocks of ~10^5 samples, ``np.bincount``) gives the same grid bit for bit (the same
float32 sample positions, integer counts, the same float32 accumulation and clamp).

Clamping is applied after every batch of scans (``_FLUSH_BEAMS`` beams, a few hundred
scans) rather than after every single scan: a deviation from the textbook's per-update
clamp that only matters for cells hit or missed more than ``clamp/|l|`` times within one
batch (12+ hits at the defaults, e.g. a person standing still, then walking away), and buys
an order of magnitude in speed because the grid is touched once per batch.

Memory is bounded by the observed area, not the log's length nor the bounding box of the
paths: ``OccupancyBuilder`` keeps ``_TILE`` × ``_TILE`` tiles (float32 log-odds + observed
flag, 5 bytes a cell) allocated only where beams fell, plus a buffer of at most one batch of
beams; the dense (H, W) array exists only in ``grid()``'s result, cropped to the observed
cells.
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stsoslam_offline.config import MapConfig
from stsoslam_offline.errors import StsoslamError
from stsoslam_offline.jit import njit
from stsoslam_offline.types import OccupancyGrid, Scan

F64 = NDArray[np.float64]

_FLUSH_BEAMS = 50_000          # beams buffered before the grid is updated (~280 Intel scans)
_BLOCK_SAMPLES = 65_536        # padded samples per vectorised block (keeps arrays in cache)
_COUNT_CHUNK = 1 << 20         # ray samples counted per np.bincount call
_TILE_SHIFT = 7
_TILE = 1 << _TILE_SHIFT       # grid tiles of _TILE x _TILE cells (6.4 m at 0.05 m), 80 KiB each
_TILE_BITS = 2 * _TILE_SHIFT   # cell bits of a tile-major key
_MAX_CELLS = 300_000_000       # ~1.5 GB of grid: beyond it a pose is surely wild, not a mine

OCCUPIED, FREE, UNKNOWN = 1, 0, -1

# How a batch's ray samples are counted: 'numba' (the compiled loop, the default) or 'numpy'
# (the reference the kernel is tested against; the same grid bit for bit)
_RAY_KERNEL = 'numba'


class OccupancyBuilder:
    """Streaming occupancy-grid renderer: ``add(scan, robot_pose)`` per scan, then ``grid()``.

    Args:
        cfg: the ``map`` config section (resolution, max range, log-odds, clamp, every-k).
        every_k: render only every k-th scan added (``None``: ``cfg.render_every_k``); the
            first scan is always used.

    Example::

        b = OccupancyBuilder(cfg.map)
        for scan, pose in zip(scans, result.trajectory.poses):
            b.add(scan, pose)
        grid = b.grid()
    """

    def __init__(self, cfg: MapConfig, every_k: int | None = None) -> None:
        self.cfg = cfg
        self.every_k = int(cfg.render_every_k if every_k is None else every_k)
        if self.every_k < 1:
            raise StsoslamError(f'occupancy: every_k must be >= 1, got {self.every_k}')
        self.res = float(cfg.resolution_m)
        self.scans_seen = 0         # scans passed to add()
        self.scans_used = 0         # scans actually ray-cast
        self.beams_used = 0
        # grid state: _TILE x _TILE tiles of world cells, allocated where beams fall;
        # (tile row, tile col) -> (flat float32 log-odds, flat bool observed), row-major
        self._tiles: dict[tuple[int, int], tuple[NDArray[np.float32], NDArray[np.bool_]]] = {}
        self._buf: list[tuple] = []      # per scan: origin x, y, angle_min (world), increment,
        self._buf_beams = 0              #   range_min, range_max, ranges (N,)

    # ------------------------------------------------------------------ input
    def add(self, scan: Scan, robot_pose: ArrayLike) -> None:
        """Queue one scan taken at ``robot_pose`` (3,) world [m, m, rad] for ray casting."""
        k = self.scans_seen
        self.scans_seen += 1
        if k % self.every_k:
            return
        x, y, th = (float(v) for v in np.asarray(robot_pose, dtype=float).reshape(3))
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(th)):
            raise StsoslamError(f'{scan.source}: occupancy: robot pose is not finite: '
                                f'({x}, {y}, {th})')
        sx, sy, sth = (float(v) for v in np.asarray(scan.sensor_pose, dtype=float).reshape(3))
        c, s = np.cos(th), np.sin(th)
        r = np.asarray(scan.ranges, dtype=float)
        # per-scan scalars only: the per-beam work happens vectorised in _flush
        self._buf.append((x + c * sx - s * sy, y + s * sx + c * sy,
                          th + sth + scan.angle_min, scan.angle_increment,
                          float(scan.range_min), float(scan.range_max), r))
        self._buf_beams += r.shape[0]
        self.scans_used += 1
        if self._buf_beams >= _FLUSH_BEAMS:
            self._flush()

    def add_many(self, scans: Iterable[Scan], robot_poses: ArrayLike) -> None:
        """``add`` for each (scan, pose) pair; ``robot_poses`` is (T, 3) with one pose per scan."""
        poses = np.asarray(robot_poses, dtype=float)
        for n, scan in enumerate(scans):
            if n >= poses.shape[0]:
                raise StsoslamError(f'{scan.source}: occupancy: more scans than poses '
                                    f'({poses.shape[0]} poses)')
            self.add(scan, poses[n])

    # ------------------------------------------------------------------ output
    def grid(self, crop: bool = True) -> OccupancyGrid:
        """The grid so far (a dense copy of the tiles), cropped to the observed cells (+1
        cell) when ``crop``, else spanning the allocated tiles.

        Returns:
            ``OccupancyGrid`` with float64 log-odds (H, W), row 0 at the bottom, the
            ``observed`` mask, and ``origin`` the world position of cell (0, 0)'s
            lower-left corner (yaw 0). With no scan rendered: a 1×1 unknown grid at 0.

        Raises:
            StsoslamError: the grid would exceed ``_MAX_CELLS`` cells (a wild pose).
        """
        self._flush()
        t = _TILE
        keys = [k for k, (_lo, ob) in self._tiles.items() if ob.any()]
        if not keys:
            return OccupancyGrid(np.zeros((1, 1)), self.res, np.zeros(3), np.zeros((1, 1), bool))
        if crop:
            r0 = c0 = np.iinfo(np.int64).max
            r1 = c1 = np.iinfo(np.int64).min
            for tj, ti in keys:
                ob = self._tiles[tj, ti][1].reshape(t, t)
                rows = np.flatnonzero(ob.any(axis=1))
                cols = np.flatnonzero(ob.any(axis=0))
                r0, r1 = min(r0, tj * t + rows[0]), max(r1, tj * t + rows[-1])
                c0, c1 = min(c0, ti * t + cols[0]), max(c1, ti * t + cols[-1])
            r0, c0, r1, c1 = int(r0) - 1, int(c0) - 1, int(r1) + 2, int(c1) + 2
        else:
            tjs, tis = zip(*self._tiles)
            r0, r1 = min(tjs) * t, (max(tjs) + 1) * t
            c0, c1 = min(tis) * t, (max(tis) + 1) * t
        self._check_size(r1 - r0, c1 - c0)
        lo = np.zeros((r1 - r0, c1 - c0))
        obs = np.zeros(lo.shape, bool)
        for (tj, ti), (tlo, tob) in self._tiles.items():
            # the part of tile (tj, ti) inside rows [r0, r1) x cols [c0, c1), world cells
            a0, a1 = max(tj * t, r0), min((tj + 1) * t, r1)
            b0, b1 = max(ti * t, c0), min((ti + 1) * t, c1)
            if a0 >= a1 or b0 >= b1:
                continue
            src = (slice(a0 - tj * t, a1 - tj * t), slice(b0 - ti * t, b1 - ti * t))
            dst = (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0))
            lo[dst] = tlo.reshape(t, t)[src]
            obs[dst] = tob.reshape(t, t)[src]
        origin = np.array([c0 * self.res, r0 * self.res, 0.0])
        return OccupancyGrid(lo, self.res, origin, obs)

    @property
    def tiles(self) -> int:
        """Tiles allocated so far (each ``_TILE``² cells, 5 bytes a cell)."""
        return len(self._tiles)

    # ------------------------------------------------------------------ internals
    def _check_size(self, h: int, w: int) -> None:
        if h * w > _MAX_CELLS:
            raise StsoslamError(
                f'occupancy: the map would span {w * self.res:.0f} m x {h * self.res:.0f} m at '
                f'{self.res} m per cell (more than {_MAX_CELLS:,} cells); a robot pose is '
                'probably far off the rest (check the trajectory), or raise map.resolution_m')

    def _beams(self) -> tuple[F64, F64, F64, F64, F64, NDArray[np.bool_]]:
        """The buffered scans as beams: origin x, y [m], cos, sin, free length [m], hit."""
        ox_s, oy_s, a0_s, inc_s, rmin_s, rmax_s, rs = zip(*self._buf)
        counts = np.fromiter((len(r) for r in rs), np.int64, len(rs))
        r = np.concatenate(rs)
        rep = lambda v: np.repeat(np.asarray(v, dtype=float), counts)   # noqa: E731
        first = np.repeat(np.cumsum(counts) - counts, counts)
        ang = rep(a0_s) + rep(inc_s) * (np.arange(r.shape[0]) - first)
        rmin, rmax = rep(rmin_s), rep(rmax_s)
        with np.errstate(invalid='ignore'):
            valid = np.isfinite(r) & (r >= rmin) & (r < rmax)
            hit = valid & (r <= self.cfg.max_range_m)
            noreturn = (r >= rmax) & ~np.isnan(r)                    # includes +inf
        clear_m = np.minimum(rmax, float(self.cfg.max_range_m))
        free_m = np.where(hit, r, clear_m)
        ox, oy = rep(ox_s), rep(oy_s)
        if self.cfg.invalid_beams != 'clear' or self.cfg.noreturn_beams != 'clear':
            use = np.ones(r.shape[0], bool)
            if self.cfg.invalid_beams != 'clear':
                use &= valid | noreturn
            if self.cfg.noreturn_beams != 'clear':
                use &= ~noreturn
            ox, oy, ang, free_m, hit = ox[use], oy[use], ang[use], free_m[use], hit[use]
        self.beams_used += int(free_m.shape[0])
        return ox, oy, np.cos(ang), np.sin(ang), free_m, hit

    def _flush(self) -> None:
        """Ray-cast the buffered beams into the tiles (vectorised DDA, see the module doc)."""
        if not self._buf:
            return
        ox, oy, c, s, free_m, hit = self._beams()
        self._buf, self._buf_beams = [], 0
        if ox.shape[0] == 0:
            return
        res = self.res
        ex, ey = ox + free_m * c, oy + free_m * s                     # far end of every ray
        # world cell bounds of this batch (+1 cell against rounding at the edges), the low
        # corner aligned to the tiles so that batch tiles are world tiles
        t = _TILE
        i_lo = int(np.floor(min(ox.min(), ex.min()) / res)) - 1
        j_lo = int(np.floor(min(oy.min(), ey.min()) / res)) - 1
        i_hi = int(np.floor(max(ox.max(), ex.max()) / res)) + 2
        j_hi = int(np.floor(max(oy.max(), ey.max()) / res)) + 2
        # the DDA runs in batch-local coordinates from (i_lo, j_lo) (float32 samples: the
        # same frame as ever, so the same cells); keys are taken from the tile corner below
        ia, ja = (i_lo // t) * t, (j_lo // t) * t
        di, dj = np.int32(i_lo - ia), np.int32(j_lo - ja)
        ntx, nty = -(-(i_hi - ia) // t), -(-(j_hi - ja) // t)          # tiles across, up
        self._check_size(nty * t, ntx * t)  # also keeps the tile-major keys below 2**31
        # batch-local cell coordinates, all >= 0
        gx, gy = ox / res - i_lo, oy / res - j_lo
        hx, hy = np.floor(ex / res) - i_lo, np.floor(ey / res) - j_lo   # far-end cell
        # DDA: step exactly one cell along the major axis per sample (as Bresenham does);
        # sample k sits on the centre line of major cell m0 + k*sgn, so every sample is in a
        # different cell and the far-end cell is reached after |m_end - m0| steps.
        xmajor = np.abs(c) >= np.abs(s)
        cm = np.where(xmajor, np.abs(c), np.abs(s))                   # > 0.7
        dx, dy = c / cm, s / cm                                       # (±1, slope) or (slope, ±1)
        g_major = np.where(xmajor, gx, gy)
        m0 = np.floor(g_major)
        m_end = np.where(xmajor, hx, hy)
        sgn = np.where(xmajor, np.sign(c), np.sign(s))
        off = (m0 + 0.5 - g_major) * sgn                              # steps to the first centre
        # hits stop before their endpoint's cell; clearing rays include their last cell
        n_samp = (np.abs(m_end - m0) + np.where(hit, 0, 1)).astype(np.int64)
        sx0 = (gx + off * dx).astype(np.float32)
        sy0 = (gy + off * dy).astype(np.float32)
        dx32, dy32 = dx.astype(np.float32), dy.astype(np.float32)
        # The tiles the batch may touch: the union of every ray's bounding box in tiles (a
        # superset of the tiles its cells fall in), marked with a 2-D difference array;
        # samples are keyed by their slot among those tiles (compact: memory follows the
        # area the batch's rays cover, not the batch's bounding box).
        n_tiles = ntx * nty
        # (one cell of margin each way against the float32 sample positions)
        lim_r, lim_c = nty * t - 1, ntx * t - 1
        r0 = np.clip(np.floor(np.minimum(gy, hy)).astype(np.int64) + (dj - 1), 0, lim_r) >> _TILE_SHIFT
        r1 = np.clip(np.floor(np.maximum(gy, hy)).astype(np.int64) + (dj + 1), 0, lim_r) >> _TILE_SHIFT
        c0 = np.clip(np.floor(np.minimum(gx, hx)).astype(np.int64) + (di - 1), 0, lim_c) >> _TILE_SHIFT
        c1 = np.clip(np.floor(np.maximum(gx, hx)).astype(np.int64) + (di + 1), 0, lim_c) >> _TILE_SHIFT
        w1 = ntx + 1
        diff = np.bincount(r0 * w1 + c0, minlength=(nty + 1) * w1)
        diff -= np.bincount(r0 * w1 + c1 + 1, minlength=(nty + 1) * w1)
        diff -= np.bincount((r1 + 1) * w1 + c0, minlength=(nty + 1) * w1)
        diff += np.bincount((r1 + 1) * w1 + c1 + 1, minlength=(nty + 1) * w1)
        cover = diff.reshape(nty + 1, w1).cumsum(axis=0).cumsum(axis=1)[:nty, :ntx] > 0
        touched = cover.ravel()
        tile_ids = np.flatnonzero(touched)
        rank = np.full(n_tiles, -1, np.int32)
        rank[tile_ids] = np.arange(tile_ids.shape[0], dtype=np.int32)   # batch tile -> slot
        area = t * t
        length = tile_ids.shape[0] * area
        hit_key = _slot_key(hy[hit].astype(np.int32) + dj, hx[hit].astype(np.int32) + di,
                            ntx, rank)
        del gx, gy, hx, hy, ex, ey, xmajor, cm, dx, dy, g_major, m0, m_end, sgn, off
        del r0, r1, c0, c1, diff, cover

        if _RAY_KERNEL == 'numba':
            # a beam crosses a cell once, so a count is at most the batch's beams: 16 bits
            # whenever they fit (half the memory the increments walk), else 32
            n_miss = np.zeros(length, np.uint16 if n_samp.shape[0] <= 0xFFFF else np.int32)
            _count_ray_samples(np.ascontiguousarray(sx0), np.ascontiguousarray(sy0),
                               np.ascontiguousarray(dx32), np.ascontiguousarray(dy32), n_samp,
                               int(di), int(dj), int(ntx), rank, _TILE_SHIFT, n_miss)
        else:
            n_miss = _count_ray_samples_numpy(sx0, sy0, dx32, dy32, n_samp, di, dj, ntx, rank,
                                              length)
        n_hit = np.bincount(hit_key, minlength=length)
        l_hit, l_miss = self.cfg.log_odds_hit, self.cfg.log_odds_miss
        clamp = self.cfg.log_odds_clamp
        tj0, ti0 = ja // t, ia // t
        kernel = _RAY_KERNEL == 'numba'
        if kernel:
            any_seen = _slots_seen(n_miss, n_hit, area)
            lo32, hi32 = np.float32(-clamp), np.float32(clamp)   # np.clip's bounds on float32
        for slot, tid in enumerate(tile_ids.tolist()):
            if kernel:
                if not any_seen[slot]:               # inside a ray's box, crossed by none
                    continue
            else:
                hm = n_miss[slot * area:(slot + 1) * area]
                hh = n_hit[slot * area:(slot + 1) * area]
                seen = (hh + hm) > 0
                if not seen.any():                   # inside a ray's box, crossed by none
                    continue
            tkey = (tj0 + tid // ntx, ti0 + tid % ntx)
            tile = self._tiles.get(tkey)
            if tile is None:
                tile = (np.zeros(area, np.float32), np.zeros(area, bool))
                self._tiles[tkey] = tile
            tlo, tob = tile
            if kernel:
                _apply_tile(n_miss, n_hit, slot * area, float(l_hit), float(l_miss), lo32, hi32,
                            tlo, tob)
                continue
            # a cell both crossed and hit within one batch gets both updates (sum of log-odds)
            tlo += (hh * l_hit + hm * l_miss).astype(np.float32)
            np.clip(tlo, -clamp, clamp, out=tlo)
            tob |= seen


def _slot_key(row: NDArray[np.int32], col: NDArray[np.int32], ntx: int,
              rank: NDArray[np.int32]) -> NDArray[np.int32]:
    """Compact cell keys: slot of the cell's tile (``rank`` of its row-major index over
    ``ntx`` tiles across) × _TILE² + (row, col) inside the tile; ``row``, ``col`` are
    batch-local (>= 0, tile-aligned); a cell outside the ray boxes gets a garbage key (only
    the padding past a ray's end does, which the caller drops)."""
    tile = row >> _TILE_SHIFT
    tile *= np.int32(ntx)
    tile += col >> _TILE_SHIFT
    key = rank.take(tile, mode='clip')   # padding samples past a ray's end: discarded later
    key <<= _TILE_BITS
    row &= _TILE - 1
    row <<= _TILE_SHIFT
    key |= row
    col &= _TILE - 1
    key |= col
    return key


def _count_ray_samples_numpy(sx0: NDArray[np.float32], sy0: NDArray[np.float32],
                             dx32: NDArray[np.float32], dy32: NDArray[np.float32],
                             n_samp: NDArray[np.int64], di: np.int32, dj: np.int32, ntx: int,
                             rank: NDArray[np.int32], length: int) -> NDArray[np.int64]:
    """Misses per cell of one batch (numpy reference of ``_count_ray_samples``).

    Ray b's sample k (0 <= k < ``n_samp[b]``) sits at batch-local cell coordinates
    ``(sx0[b] + k dx32[b], sy0[b] + k dy32[b])`` in float32 (truncated to cells, offset by
    ``di`` / ``dj`` to the tile corner); every sample adds one miss to its cell's slot key
    (``_slot_key``). Rays are processed longest first in padded (rays × steps) blocks of
    ``_BLOCK_SAMPLES`` samples and counted with ``np.bincount``.

    Returns:
        (length,) int64 misses per slot key.
    """
    order = np.argsort(-n_samp, kind='stable')                     # longest rays first
    n_sorted = n_samp[order]
    n_miss = np.zeros(length, np.int64)
    chunk: list[NDArray[np.int32]] = []
    n_chunk = 0
    a, nb = 0, order.shape[0]
    while a < nb and n_sorted[a] > 0:
        w = int(n_sorted[a])
        b = min(nb, a + max(1, _BLOCK_SAMPLES // w))
        idx = order[a:b]
        k = np.arange(w, dtype=np.float32)                          # (w,)
        px = dx32[idx, None] * k
        px += sx0[idx, None]                                        # (n, w) cells
        py = dy32[idx, None] * k
        py += sy0[idx, None]
        row = py.astype(np.int32)
        row += dj
        col = px.astype(np.int32)
        col += di
        key = _slot_key(row, col, ntx, rank)
        chunk.append(key[k < n_sorted[a:b, None]])
        n_chunk += chunk[-1].shape[0]
        if n_chunk >= _COUNT_CHUNK:             # bincount copies its input to int64
            n_miss += np.bincount(np.concatenate(chunk), minlength=length)
            chunk, n_chunk = [], 0
        a = b
    if chunk:
        n_miss += np.bincount(np.concatenate(chunk), minlength=length)
    return n_miss


@njit
def _count_ray_samples(sx0, sy0, dx32, dy32, n_samp, di, dj, ntx, rank, tile_shift, n_miss):
    """``_count_ray_samples_numpy`` as one loop over rays and samples, adding into ``n_miss``
    (zeros, (length,) uint16 or int32: the caller picks a type that holds the batch's beams):
    the same float32 sample positions (one multiply, one add, each rounded to float32), the
    same truncation to cells and slot keys; counts are integers, so the order of the loop does
    not change them. A ray's tile slot is looked up again only when the ray enters a new tile.
    ``tile_shift``: log2 of the tile side (``_TILE_SHIFT``, an argument rather than a
    compiled-in global so that tests may shrink the tiles).

    Raises:
        ValueError: a sample falls outside the batch's tiles (cannot happen for the DDA's
            samples; a guard instead of a silent wrap-around).
    """
    n_tiles = rank.shape[0]
    mask = (1 << tile_shift) - 1
    bits = 2 * tile_shift
    di32 = np.int32(di)
    dj32 = np.int32(dj)
    for b in range(sx0.shape[0]):
        x0 = sx0[b]
        y0 = sy0[b]
        ddx = dx32[b]
        ddy = dy32[b]
        last_tile = -1
        base = 0
        for k in range(n_samp[b]):
            kf = np.float32(k)
            px = ddx * kf + x0
            py = ddy * kf + y0
            row = np.int32(py) + dj32
            col = np.int32(px) + di32
            tile = (row >> tile_shift) * ntx + (col >> tile_shift)
            if tile != last_tile:
                t = tile
                if t < 0:                            # rank.take(tile, mode='clip')
                    t = 0
                elif t > n_tiles - 1:
                    t = n_tiles - 1
                slot = rank[t]
                if slot < 0:
                    raise ValueError('occupancy: a ray sample fell outside the batch tiles')
                base = np.int64(slot) << bits
                last_tile = tile
            n_miss[base | ((row & mask) << tile_shift) | (col & mask)] += 1


@njit
def _slots_seen(n_miss, n_hit, area):
    """(slots,) bool: does any cell of the slot's tile have a miss or a hit this batch."""
    n = n_miss.shape[0] // area
    out = np.zeros(n, np.bool_)
    for slot in range(n):
        for i in range(slot * area, (slot + 1) * area):
            if n_miss[i] != 0 or n_hit[i] != 0:
                out[slot] = True
                break
    return out


@njit
def _apply_tile(n_miss, n_hit, start, l_hit, l_miss, lo32, hi32, tlo, tob):
    """One tile's batch update, as ``_flush``'s numpy lines do it cell by cell: the float64
    sum hits * l_hit + misses * l_miss rounded to float32, added to the float32 log-odds,
    clamped to [lo32, hi32] (np.clip: max, then min), observed |= any count."""
    for i in range(tlo.shape[0]):
        hh = n_hit[start + i]
        hm = n_miss[start + i]
        d = np.float32(np.float64(hh) * l_hit + np.float64(hm) * l_miss)
        v = tlo[i] + d
        if v < lo32:
            v = lo32
        if v > hi32:
            v = hi32
        tlo[i] = v
        if hh + hm > 0:
            tob[i] = True

def render_occupancy(scans: Iterable[Scan], robot_poses: ArrayLike, cfg: MapConfig,
                     every_k: int | None = None) -> OccupancyGrid:
    """Occupancy grid of ``scans`` taken at ``robot_poses`` (T, 3), one pose per scan.

    Args:
        scans: the log's scans in order (a generator is fine: memory stays flat).
        robot_poses: (T, 3) world robot poses [m, m, rad], e.g. ``result.trajectory.poses``.
        cfg: the ``map`` config section.
        every_k: render every k-th scan only (``None``: ``cfg.render_every_k``).
    Returns:
        The cropped ``OccupancyGrid``.
    """
    b = OccupancyBuilder(cfg, every_k=every_k)
    b.add_many(scans, robot_poses)
    return b.grid()


def probabilities(grid: OccupancyGrid) -> F64:
    """(H, W) occupancy probability p = 1 - 1 / (1 + exp(l)) of every cell (0.5 = unknown)."""
    return 1.0 / (1.0 + np.exp(-np.clip(grid.log_odds, -50.0, 50.0)))


def _logit(p: float) -> float:
    """log(p / (1 - p)): the log-odds of probability p (0 < p < 1)."""
    return float(np.log(p) - np.log1p(-p))


def classify_cells(grid: OccupancyGrid, occupied_thresh: float, free_thresh: float
                   ) -> NDArray[np.int8]:
    """(H, W) ``OCCUPIED`` (1) where p > occupied_thresh, ``FREE`` (0) where p < free_thresh,
    ``UNKNOWN`` (-1) otherwise and wherever no beam touched the cell (map_server trinary).

    p is the logistic function of the log-odds, which is strictly increasing, so the
    thresholds are compared on the log-odds (``l > logit(occupied_thresh)``): the same
    classes as ``probabilities(grid) > occupied_thresh`` with no (H, W) float temporaries.
    """
    lo = grid.log_odds
    out = np.full(lo.shape, UNKNOWN, np.int8)
    out[lo > _logit(occupied_thresh)] = OCCUPIED
    out[lo < _logit(free_thresh)] = FREE
    if grid.observed is not None:
        out[~grid.observed] = UNKNOWN
    return out


def occupied_mask(grid: OccupancyGrid, occupied_thresh: float) -> NDArray[np.bool_]:
    """(H, W) True where p > occupied_thresh (compared on the log-odds, see classify_cells)."""
    return grid.log_odds > _logit(occupied_thresh)


def occupied_points(grid: OccupancyGrid, occupied_thresh: float) -> F64:
    """(K, 2) world centres [m] of the occupied cells (yaw of the origin applied), row by row."""
    rows, cols = np.nonzero(occupied_mask(grid, occupied_thresh))
    local = np.column_stack(((cols + 0.5) * grid.resolution, (rows + 0.5) * grid.resolution))
    x0, y0, yaw = (float(v) for v in grid.origin)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack((x0 + c * local[:, 0] - s * local[:, 1],
                            y0 + s * local[:, 0] + c * local[:, 1]))


def scan_points_world(scans: Iterable[Scan], robot_poses: ArrayLike, max_points: int | None = None,
                      rng: np.random.Generator | None = None, every_k: int = 1) -> F64:
    """(K, 2) all valid returns of ``scans`` in the world (map) frame, for ``cloud.ply``.

    Args:
        scans: scans in order, one per row of ``robot_poses``.
        robot_poses: (T, 3) robot poses [m, m, rad].
        max_points: cap on K; beyond it a uniform random subset (``rng``) is kept.
        rng: generator for the decimation (required when the cap is exceeded).
        every_k: use only every k-th scan.
    """
    poses = np.asarray(robot_poses, dtype=float)
    parts: list[F64] = []
    for n, scan in enumerate(scans):
        if n % every_k:
            continue
        pts = scan.points('robot')
        if pts.shape[0] == 0:
            continue
        x, y, th = poses[n]
        c, s = np.cos(th), np.sin(th)
        parts.append(np.column_stack((x + c * pts[:, 0] - s * pts[:, 1],
                                      y + s * pts[:, 0] + c * pts[:, 1])))
    out = np.concatenate(parts) if parts else np.zeros((0, 2))
    if max_points is not None and out.shape[0] > max_points:
        if rng is None:
            raise StsoslamError('scan_points_world: rng is required to decimate to max_points')
        keep = np.sort(rng.choice(out.shape[0], size=max_points, replace=False))
        out = out[keep]
    return out
