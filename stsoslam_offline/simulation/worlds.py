"""World definitions for the floor-plan simulator (:mod:`.floorplan_world`).

* ``corridor`` — a rectangular ring corridor (22 m × 12 m outside, 2.0–2.2 m wide) with door
  niches: a ~75 m loop that revisits its start; the sample logs' flagship.
* ``mine`` — a room-and-pillar coal-mine panel: 3 × 2 pillars of 20 m × 30 m, entries and
  crosscuts 4.6–5.6 m wide, irregular ribs (±0.15 m, fixed world seed), rubble heaps; the robot
  loops around two pillars and drives the middle entry again. Laser 271 beams / 270°, 40 m, dust;
  odometry with wheel-slip stretches (10–40 % over-reported distance).
* ``office`` — an office like the paper's section 5: a ring corridor (2.0–2.4 m wide) around two
  rooms (walls 0.15 m thick, doors 1.2 m); the robot loops the corridor and visits a room.
  Surveyed spans 2–13.4 m. Laser 181 beams / 180°, 30 m.

Every world's spans are made with :func:`~.floorplan_world.span_from_probe` (a ray cast both ways
from a point inside), so their ends lie exactly on the plan's walls, as a surveyor's would.
The worlds are deterministic (their irregularities use a fixed seed, not the run's).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from stsoslam_offline.errors import StsoslamError
from stsoslam_offline.simulation.floorplan_world import (
    LaserParams, OdometryParams, World, polylines_to_segments, span_from_probe)

F64 = np.ndarray


def _rect(x0: float, y0: float, x1: float, y1: float) -> F64:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], float)


def _jagged(poly: F64, step: float, amp: float, rng: np.random.Generator) -> F64:
    """A closed polyline with each side cut into ~``step`` pieces displaced ±``amp`` normal to it."""
    out = []
    for a, b in zip(poly[:-1], poly[1:]):
        L = float(np.hypot(*(b - a)))
        n = max(1, int(round(L / step)))
        u = (b - a) / L
        nrm = np.array([-u[1], u[0]])
        for i in range(n):
            f = i / n
            off = 0.0 if i == 0 else float(rng.uniform(-amp, amp))
            out.append(a + f * (b - a) + off * nrm)
    out.append(out[0])
    return np.asarray(out)


def _spans(walls: F64, defs: list[tuple[str, tuple[float, float], float]]) -> tuple:
    return tuple(span_from_probe(name, walls, probe, hd) for name, probe, hd in defs)


# --------------------------------------------------------------------------- corridor

def corridor_world() -> World:
    W, H = 22.0, 12.0
    # outer wall with two door niches (1.2 m wide, 0.4 m deep) in the south and north walls
    outer = np.array([[0, 0], [7.0, 0], [7.0, -0.4], [8.2, -0.4], [8.2, 0], [W, 0], [W, H],
                      [15.2, H], [15.2, H + 0.4], [14.0, H + 0.4], [14.0, H], [0, H], [0, 0]], float)
    inner = _rect(2.2, 2.0, W - 2.2, H - 2.0)
    # a cabinet against the inner block in the east corridor and a pillar-like bump in the west
    bump = np.array([[2.2, 7.0], [1.8, 7.0], [1.8, 8.0], [2.2, 8.0]], float)
    cabinet = np.array([[W - 2.2, 4.0], [W - 1.8, 4.0], [W - 1.8, 5.2], [W - 2.2, 5.2]], float)
    polylines = (outer, inner, bump, cabinet)
    walls = polylines_to_segments(polylines)
    spans = _spans(walls, [
        ('A', (5.0, 1.0), 90.0),      # south corridor width
        ('B', (7.6, 1.0), 90.0),      # south corridor width at the niche
        ('C', (W - 1.1, 8.0), 0.0),   # east corridor width
        ('D', (11.0, H - 1.0), 90.0),  # north corridor width
        ('E', (1.1, 4.0), 0.0),       # west corridor width
        ('F', (11.0, 0.5), 0.0),      # south corridor length, wall to wall
        ('G', (W - 0.5, 2.5), 90.0),  # east corridor length
    ])
    path = np.array([[3.5, 1.0], [W - 1.1, 1.0], [W - 1.1, H - 1.0], [1.1, H - 1.0], [1.1, 1.0],
                     [9.0, 1.0]], float)
    return World('corridor', polylines, spans, path, speed_mps=0.8, lookahead_m=0.9,
                 laser=LaserParams(beams=181, fov_deg=180.0, range_max_m=30.0, sigma_range_m=0.015,
                                   dropout_prob=0.005, dust_prob=0.0, rate_hz=5.0),
                 odometry=OdometryParams(rate_hz=20.0),
                 description='Ring corridor 22 m x 12 m (outside), 2.0 m (south/north) and 2.2 m '
                             '(west/east) wide, two door niches, a cabinet and a wall bump; one '
                             'loop plus a revisit of the start.')


# --------------------------------------------------------------------------- mine

def mine_world() -> World:
    rng = np.random.default_rng(20240517)      # the world's shape, not the run's noise
    entries = (5.0, 4.6, 5.4, 5.0)             # x gaps: west boundary | p | p | p | east boundary
    crosscuts = (5.2, 5.6, 4.8)                # y gaps
    pw, ph = 20.0, 30.0
    xs, x = [], entries[0]
    for i in range(3):
        xs.append(x)
        x += pw + entries[i + 1]
    width = x
    ys, y = [], crosscuts[0]
    for j in range(2):
        ys.append(y)
        y += ph + crosscuts[j + 1]
    height = y
    polylines = [_jagged(_rect(0.0, 0.0, width, height), 2.0, 0.12, rng)]
    for x0 in xs:
        for y0 in ys:
            polylines.append(_jagged(_rect(x0, y0, x0 + pw, y0 + ph), 2.0, 0.15, rng))
    # rubble heaps against ribs (irregular pentagons, 0.6-1.2 m), off the drive line
    for cx, cy in ((entries[0] + pw + 0.8, 14.0), (15.0, crosscuts[0] + ph + 0.7),
                   (entries[0] * 0.3, 50.0), (40.0, 0.9)):
        r = rng.uniform(0.3, 0.6)
        ang = np.sort(rng.uniform(0, 2 * math.pi, 5))
        pts = np.column_stack((cx + r * np.cos(ang), cy + r * np.sin(ang)))
        polylines.append(np.vstack([pts, pts[:1]]))
    polylines = tuple(polylines)
    walls = polylines_to_segments(polylines)
    e0 = entries[0] / 2
    e1 = xs[0] + pw + entries[1] / 2
    e2 = xs[1] + pw + entries[2] / 2
    c0 = crosscuts[0] / 2
    c1 = ys[0] + ph + crosscuts[1] / 2
    spans = _spans(walls, [
        ('A', (e0, 8.0), 0.0),         # entry 0 width, near the start
        ('B', (e1, 10.0), 0.0),        # entry 1 width
        ('C', (e2, 25.0), 0.0),        # entry 2 width
        ('D', (12.0, c0), 90.0),       # crosscut 0 width
        ('E', (40.0, c1), 90.0),       # crosscut 1 width
        ('F', (36.0, c0), 90.0),       # crosscut 0 width, east of the first pillar
        ('G', (e0, 30.0), 0.0),        # entry 0 width near crosscut 1
        ('H', (30.0, c0), 0.0),        # crosscut 0 length, boundary to boundary (80 m)
    ])
    path = np.array([[e0, 10.0], [e0, c0], [e2, c0], [e2, c1], [e0, c1], [e0, c0 + 3.0],
                     [e0, c0], [e1, c0], [e1, c1], [e1 + 6.0, c1]], float)
    return World('mine', polylines, spans, path, speed_mps=1.0, lookahead_m=1.5, max_turn_rate=0.8,
                 laser=LaserParams(beams=271, fov_deg=270.0, range_max_m=40.0, sigma_range_m=0.03,
                                   dropout_prob=0.02, dust_prob=0.01, rate_hz=5.0),
                 odometry=OdometryParams(rate_hz=20.0, alpha_trans_per_m=0.05, alpha_rot_per_m=0.02,
                                         slip_mean_interval_s=25.0),
                 description='Room-and-pillar coal-mine panel: 3 x 2 pillars of 20 m x 30 m, entries '
                             f'{", ".join(map(str, entries))} m and crosscuts '
                             f'{", ".join(map(str, crosscuts))} m wide, irregular ribs (+-0.15 m), '
                             'rubble heaps; the robot loops around two pillars, then drives the middle '
                             'entry. Dust returns, dropouts and wheel-slip stretches.')


# --------------------------------------------------------------------------- office

def _wall_with_doors(a: tuple[float, float], b: tuple[float, float], doors: list[tuple[float, float]]
                     ) -> list[F64]:
    """Polylines of the straight wall a→b minus door gaps [(s0, s1), ...] along it [m]."""
    a_, b_ = np.asarray(a, float), np.asarray(b, float)
    L = float(np.hypot(*(b_ - a_)))
    u = (b_ - a_) / L
    cuts = [0.0]
    for s0, s1 in sorted(doors):
        cuts += [s0, s1]
    cuts.append(L)
    return [np.stack([a_ + cuts[i] * u, a_ + cuts[i + 1] * u]) for i in range(0, len(cuts), 2)]


def office_world() -> World:
    W, H = 13.05, 13.36
    cw_s, cw_n, cw_w, cw_e = 2.26, 2.0, 2.4, 2.26      # corridor widths
    t = 0.15                                            # wall thickness
    bx0, bx1, by0, by1 = cw_w, W - cw_e, cw_s, H - cw_n  # the central block (corridor side)
    xm = 0.5 * (bx0 + bx1)                              # partition between the two rooms
    door1 = (3.4, 4.6)                                  # door of room 1 in the south wall (x range)
    door2 = (8.6, 9.8)                                  # door of room 2
    pl: list[F64] = [_rect(0.0, 0.0, W, H)]
    # block outline (corridor faces) with the two doors in its south side
    south = _wall_with_doors((bx0, by0), (bx1, by0), [(door1[0] - bx0, door1[1] - bx0),
                                                      (door2[0] - bx0, door2[1] - bx0)])
    pl += south
    pl.append(np.array([[bx1, by0], [bx1, by1], [bx0, by1], [bx0, by0]]))
    # room 1 interior faces
    for x0, x1, door in ((bx0 + t, xm - t / 2, door1), (xm + t / 2, bx1 - t, door2)):
        y0, y1 = by0 + t, by1 - t
        pl += _wall_with_doors((x0, y0), (x1, y0), [(door[0] - x0, door[1] - x0)])
        pl.append(np.array([[x1, y0], [x1, y1], [x0, y1], [x0, y0]]))
        # door jambs through the wall thickness
        pl.append(np.array([[door[0], by0], [door[0], y0]]))
        pl.append(np.array([[door[1], by0], [door[1], y0]]))
    # a cabinet in room 1 against its north wall and one in the north corridor
    pl.append(_rect(3.0, by1 - t - 0.6, 4.6, by1 - t))
    pl.append(np.array([[9.0, H], [9.0, H - 0.5], [10.2, H - 0.5], [10.2, H]]))
    polylines = tuple(pl)
    walls = polylines_to_segments(polylines)
    spans = _spans(walls, [
        ('A', (0.5 * (bx0 + t + xm - t / 2), 6.0), 0.0),   # room 1 width
        ('B', (5.5, 6.0), 90.0),                           # room 1 depth
        ('C', (6.0, cw_s / 2), 0.0),                       # south corridor length (13.05)
        ('D', (cw_w / 2, 6.0), 90.0),                      # west corridor length (13.36)
        ('E', (7.0, cw_s / 2), 90.0),                      # south corridor width (2.26)
        ('F', (W - cw_e / 2, 6.0), 0.0),                   # east corridor width
        ('G', (W - cw_e / 2, 6.0), 90.0),                  # east corridor length
        ('H', (5.0, H - cw_n / 2), 90.0),                  # north corridor width
    ])
    ys = cw_s / 2
    xe = W - cw_e / 2
    yn = H - cw_n / 2
    xw = cw_w / 2
    xd = 0.5 * (door1[0] + door1[1])
    path = np.array([[6.0, ys], [xe, ys], [xe, yn], [xw, yn], [xw, ys], [xd, ys], [xd, by0 + 1.2],
                     [5.6, 4.6], [5.6, 9.0], [3.4, 9.0], [3.4, 5.2], [xd, by0 + 1.2], [xd, ys],
                     [8.0, ys]], float)
    return World('office', polylines, spans, path, speed_mps=0.6, lookahead_m=0.6, max_turn_rate=1.2,
                 laser=LaserParams(beams=181, fov_deg=180.0, range_max_m=30.0, sigma_range_m=0.01,
                                   dropout_prob=0.005, dust_prob=0.0, rate_hz=5.0),
                 odometry=OdometryParams(rate_hz=20.0),
                 description='Office like the paper\'s section 5: a ring corridor (2.0-2.4 m wide) '
                             'around two rooms (0.15 m walls, 1.2 m doors); the robot loops the '
                             'corridor and visits room 1. Spans A-H of 2-13.4 m.')


WORLDS: dict[str, Callable[[], World]] = {'corridor': corridor_world, 'mine': mine_world,
                                          'office': office_world}


def make_world(name: str) -> World:
    """The named world.

    Raises:
        StsoslamError: unknown name (the message lists the worlds).
    """
    try:
        return WORLDS[name]()
    except KeyError:
        raise StsoslamError(f"unknown world {name!r}; expected one of {', '.join(WORLDS)}") from None
