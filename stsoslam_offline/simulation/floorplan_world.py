"""Ray-cast 2-D worlds built from floor plans: a robot drives a loop, a laser and wheel odometry log it.

The worlds themselves (walls, surveyed spans, drive paths, sensor settings) are defined in
:mod:`stsoslam_offline.simulation.worlds`. This module holds the machinery:

* :func:`raycast` — vectorised ray/segment intersection for all beams and walls at once.
* :func:`simulate` — a unicycle robot (pure pursuit along the world's waypoint loop) sampled at the
  odometry rate; the laser scans at the scan rate with range noise, dropouts (no-return, written as
  ``range_max``) and spurious short returns (dust); the wheel odometry integrates noisy increments
  whose noise grows with the motion, with wheel-slip stretches over-reporting the distance
  travelled (mine). Returns the time-ordered :class:`~stsoslam_offline.types.Scan` /
  :class:`~stsoslam_offline.types.OdometryPose` stream, the true trajectory at the scan stamps and
  the floor plan.
* :func:`simulate_world` — the above, written as CARMEN / ROS 1 / ROS 2 / MCAP logs plus
  ``floorplan.geojson``, ``groundtruth.tum`` and ``README.txt``.

Every random draw comes from one ``np.random.default_rng(seed)``: same seed, same logs.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import OutputError, StsoslamError
from stsoslam_offline.evaluation.floorplan import FloorPlan, SurveySpan, floorplan_to_geojson
from stsoslam_offline.geometry import compose, wrap_angle
from stsoslam_offline.types import OdometryPose, Scan, SourceRef, Trajectory

F64 = NDArray[np.float64]
SIM_SOURCE = '<sim>'
FORMAT_SUFFIX = {'carmen': '.clf', 'rosbag1': '.bag', 'rosbag2': '_ros2', 'mcap': '.mcap'}


# --------------------------------------------------------------------------- ray casting

def raycast(origin: F64, angles: F64, walls: F64, max_range: float) -> F64:
    """Distance to the nearest wall along each ray.

    Args:
        origin: (2,) ray origin [m].
        angles: (N,) world-frame ray directions [rad].
        walls: (K, 2, 2) wall segments [m].
        max_range: rays with no hit closer than this return ``inf``.
    Returns:
        (N,) ranges [m]; ``inf`` where nothing is hit within ``max_range``.
    """
    d = np.column_stack((np.cos(angles), np.sin(angles)))          # (N, 2)
    a = walls[:, 0]                                                  # (K, 2)
    e = walls[:, 1] - walls[:, 0]                                    # (K, 2)
    w = a - origin                                                   # (K, 2)
    # origin + r d = a + t e  ->  r (d x e) = w x e,  t (d x e) = w x d
    den = d[:, 0:1] * e[None, :, 1] - d[:, 1:2] * e[None, :, 0]     # (N, K)
    wxe = w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]                      # (K,)
    wxd = w[None, :, 0] * d[:, 1:2] - w[None, :, 1] * d[:, 0:1]      # (N, K)
    with np.errstate(divide='ignore', invalid='ignore'):
        r = wxe[None, :] / den
        t = wxd / den
    hit = (np.abs(den) > 1e-12) & (r > 1e-9) & (t >= 0.0) & (t <= 1.0)
    r = np.where(hit, r, np.inf)
    out = r.min(axis=1)
    out[out > max_range] = np.inf
    return out


def polylines_to_segments(polylines: Sequence[F64]) -> F64:
    """(K, 2, 2) segments of a list of (n_i, 2) polylines."""
    segs = [np.stack([np.asarray(p, float)[:-1], np.asarray(p, float)[1:]], axis=1) for p in polylines]
    out = np.concatenate(segs) if segs else np.zeros((0, 2, 2))
    return out[np.hypot(*(out[:, 1] - out[:, 0]).T) > 1e-12]


def span_from_probe(name: str, walls: F64, probe: Sequence[float], heading_deg: float,
                    tolerance_mm: float | None = None) -> SurveySpan:
    """The wall-to-wall span through ``probe`` along ``heading_deg`` (both directions), as surveyed.

    Raises:
        StsoslamError: a direction hits no wall (a world-definition bug).
    """
    p = np.asarray(probe, float)
    th = math.radians(heading_deg)
    r = raycast(p, np.array([th, th + math.pi]), walls, 1e6)
    if not np.all(np.isfinite(r)):
        raise StsoslamError(f'span {name}: probe {tuple(p)} at {heading_deg} deg does not hit walls both ways')
    u = np.array([math.cos(th), math.sin(th)])
    a = p - r[1] * u
    b = p + r[0] * u
    a, b = np.round(a, 4), np.round(b, 4)
    return SurveySpan(name, a, b, round(float(np.hypot(*(b - a))) * 1000.0, 1), tolerance_mm)


# --------------------------------------------------------------------------- world parameters

@dataclass(frozen=True)
class LaserParams:
    beams: int = 181
    fov_deg: float = 180.0
    range_min_m: float = 0.1
    range_max_m: float = 30.0
    sigma_range_m: float = 0.02
    dropout_prob: float = 0.005         # beam returns nothing (written as range_max)
    dust_prob: float = 0.0              # spurious short return, uniform in [range_min, true range)
    rate_hz: float = 5.0
    quantum_m: float = 0.001            # ranges rounded to the scanner's resolution


@dataclass(frozen=True)
class OdometryParams:
    rate_hz: float = 20.0
    alpha_trans_per_m: float = 0.03     # translational std per metre travelled
    alpha_trans_per_rad: float = 0.005
    alpha_rot_per_m: float = 0.01       # rotational std [rad] per metre travelled
    alpha_rot_per_rad: float = 0.02
    slip_mean_interval_s: float = 0.0   # 0: no slip stretches; else mean time between them
    slip_duration_s: tuple[float, float] = (3.0, 8.0)
    slip_overreport: tuple[float, float] = (0.10, 0.40)   # odometry reports (1 + f) x distance


@dataclass(frozen=True)
class World:
    """A simulated world: walls, the surveyed spans, the drive loop and the sensors."""
    name: str
    wall_polylines: tuple[F64, ...]
    spans: tuple[SurveySpan, ...]
    path: F64                           # (M, 2) waypoints; the robot starts at path[0] facing path[1]
    speed_mps: float = 0.8
    lookahead_m: float = 0.8
    max_turn_rate: float = 1.2          # [rad/s]
    laser: LaserParams = field(default_factory=LaserParams)
    odometry: OdometryParams = field(default_factory=OdometryParams)
    description: str = ''
    t0: float = 1_700_000_000.0         # first stamp [s] (epoch-like, as real logs have)

    @property
    def walls(self) -> F64:
        return polylines_to_segments(self.wall_polylines)

    @property
    def start_pose(self) -> F64:
        d = self.path[1] - self.path[0]
        return np.array([self.path[0, 0], self.path[0, 1], math.atan2(d[1], d[0])])

    def floorplan(self) -> FloorPlan:
        return FloorPlan(self.walls, self.spans, {}, self.start_pose, f'<{self.name} world>')

    def floorplan_geojson(self) -> dict:
        return floorplan_to_geojson(self.walls, self.spans, self.start_pose,
                                    wall_polylines=self.wall_polylines)


@dataclass(frozen=True)
class SimulatedLog:
    """What :func:`simulate` returns."""
    records: list                       # time-ordered Scan / OdometryPose
    truth: Trajectory                   # true robot poses at the scan stamps
    plan: FloorPlan
    world: World
    seed: int
    slip_stretches: list[tuple[float, float, float]]   # (t_start, t_end, over-report fraction)
    path_length_m: float

    @property
    def scans(self) -> list[Scan]:
        return [r for r in self.records if isinstance(r, Scan)]

    @property
    def odometry(self) -> list[OdometryPose]:
        return [r for r in self.records if isinstance(r, OdometryPose)]


# --------------------------------------------------------------------------- simulation

def _densify(path: F64, step: float) -> tuple[F64, F64]:
    pts = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(math.ceil(np.hypot(*(b - a)) / step)))
        f = np.arange(1, n + 1)[:, None] / n
        pts.extend(a + f * (b - a))
    pts = np.asarray(pts)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    return pts, s


def _slip_stretches(p: OdometryParams, duration: float, rng: np.random.Generator
                    ) -> list[tuple[float, float, float]]:
    out: list[tuple[float, float, float]] = []
    if p.slip_mean_interval_s <= 0:
        return out
    t = float(rng.exponential(p.slip_mean_interval_s))
    while t < duration:
        d = float(rng.uniform(*p.slip_duration_s))
        f = float(rng.uniform(*p.slip_overreport))
        out.append((t, t + d, f))
        t += d + float(rng.exponential(p.slip_mean_interval_s))
    return out


def simulate(world: World, seed: int, duration_s: float | None = None) -> SimulatedLog:
    """Drive ``world``'s loop and log it.

    Args:
        world: the world.
        seed: seed of the one generator behind every draw.
        duration_s: stop after this long (default: when the loop's end is reached).
    Returns:
        The :class:`SimulatedLog` (records in time order; odometry before a scan at equal stamps).
    """
    rng = np.random.default_rng(seed)
    walls = world.walls
    lp, op = world.laser, world.odometry
    dt = 1.0 / op.rate_hz
    scan_every = max(1, int(round(op.rate_hz / lp.rate_hz)))
    dense, s_cum = _densify(np.asarray(world.path, float), 0.05)
    est_duration = s_cum[-1] / world.speed_mps * 1.3 + 10.0
    limit = est_duration if duration_s is None else float(duration_s)
    slips = _slip_stretches(op, limit, rng)
    fov = math.radians(lp.fov_deg)
    angle_min = -fov / 2.0
    angle_inc = fov / (lp.beams - 1)
    beam_angles = angle_min + angle_inc * np.arange(lp.beams)

    pose = world.start_pose.copy()
    odo = np.zeros(3)
    idx = 0
    look = max(1, int(round(world.lookahead_m / 0.05)))
    records: list = []
    truth_t: list[float] = []
    truth_p: list[F64] = []
    travelled = 0.0
    k = 0
    while True:
        t = round(world.t0 + k * dt, 6)
        if k > 0:
            # ---- motion: pure pursuit on the densified loop, unicycle integration
            lo, hi = idx, min(len(dense), idx + 200)
            idx = lo + int(np.argmin(np.hypot(*(dense[lo:hi] - pose[:2]).T)))
            target = dense[min(idx + look, len(dense) - 1)]
            err = float(wrap_angle(math.atan2(target[1] - pose[1], target[0] - pose[0]) - pose[2]))
            omega = float(np.clip(2.5 * err, -world.max_turn_rate, world.max_turn_rate))
            v = world.speed_mps * max(0.15, math.cos(err)) ** 2
            # exact unicycle step (arc)
            dth = omega * dt
            if abs(dth) > 1e-9:
                rad = v / omega
                dx_r, dy_r = rad * math.sin(dth), rad * (1 - math.cos(dth))
            else:
                dx_r, dy_r = v * dt, 0.0
            delta = np.array([dx_r, dy_r, dth])
            pose = compose(pose, delta)
            travelled += math.hypot(dx_r, dy_r)
            # ---- odometry: noisy increment, noise growing with the motion, slip over-reports
            trans = math.hypot(dx_r, dy_r)
            f_slip = next((f for (a, b, f) in slips if a <= k * dt < b), 0.0)
            st = op.alpha_trans_per_m * trans + op.alpha_trans_per_rad * abs(dth)
            sr = op.alpha_rot_per_m * trans + op.alpha_rot_per_rad * abs(dth)
            n = rng.normal(size=3)
            odelta = np.array([dx_r * (1.0 + f_slip) + st * n[0], dy_r + 0.3 * st * n[1], dth + sr * n[2]])
            odo = compose(odo, odelta)
        opose = np.round(odo, 6)
        opose[2] = wrap_angle(opose[2])
        records.append(OdometryPose(t, opose, SourceRef(SIM_SOURCE, topic='/odom', index=k)))
        if k % scan_every == 0:
            r = raycast(pose[:2], pose[2] + beam_angles, walls, lp.range_max_m)
            noisy = r + lp.sigma_range_m * rng.normal(size=lp.beams)
            u = rng.random(size=(2, lp.beams))
            dust = u[0] < lp.dust_prob
            noisy = np.where(dust, lp.range_min_m + (np.minimum(r, lp.range_max_m) - lp.range_min_m)
                             * rng.random(size=lp.beams), noisy)
            drop = u[1] < lp.dropout_prob
            noisy = np.where(~np.isfinite(r) | drop | (noisy >= lp.range_max_m), lp.range_max_m, noisy)
            noisy = np.maximum(noisy, lp.range_min_m)
            # decimal rounding (not x/q*q) so text logs read back bit-identical with short fields
            noisy = np.round(noisy, max(0, int(round(-math.log10(lp.quantum_m)))))
            j = k // scan_every
            records.append(Scan(t, noisy.astype(np.float64), angle_min, angle_inc, lp.range_min_m,
                                lp.range_max_m, np.zeros(3), SourceRef(SIM_SOURCE, topic='/scan', index=j)))
            truth_t.append(t)
            truth_p.append(pose.copy())
        k += 1
        at_end = idx >= len(dense) - 2 or (np.hypot(*(dense[-1] - pose[:2])) < 0.3 and idx > len(dense) - 40)
        if (duration_s is None and at_end) or k * dt > limit:
            break
    truth = Trajectory(np.asarray(truth_t), np.asarray(truth_p))
    end = k * dt
    slips = [(a, min(b, end), f) for a, b, f in slips if a < end]
    return SimulatedLog(records, truth, world.floorplan(), world, seed, slips, travelled)


# --------------------------------------------------------------------------- writing

def _atomic_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path`` (default permissions), then rename."""
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.tmp')
    try:
        with open(tmp, 'w', encoding='utf-8', newline='\n') as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as err:
        if tmp.exists():
            tmp.unlink()
        raise OutputError(f'{path}: cannot write: {err.strerror or err}', path=str(path)) from err


def _tum_text(traj: Trajectory) -> str:
    lines = ['# timestamp tx ty tz qx qy qz qw (ground truth, simulated)']
    for t, (x, y, th) in zip(traj.stamps, traj.poses):
        lines.append(f'{t:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 '
                     f'{math.sin(th / 2):.9f} {math.cos(th / 2):.9f}')
    return '\n'.join(lines) + '\n'


def write_groundtruth(path: Path, traj: Trajectory) -> None:
    """TUM ground truth: evaluation.trajectory.write_tum when available, else the same format here."""
    try:
        from stsoslam_offline.evaluation.trajectory import write_tum  # type: ignore
    except ImportError:
        write_tum = None
    if write_tum is not None:
        write_tum(traj, path)
    else:
        _atomic_text(path, _tum_text(traj))


def write_log(path: Path, fmt: str, records: list, options: dict | None = None) -> None:
    """Write records with the formats package's writer (``formats.open_writer(path, format, **options)``)."""
    import formats  # the core never imports formats/ at module level (CONVENTIONS §1)
    open_writer = getattr(formats, 'open_writer', None)
    if open_writer is None:
        raise OutputError(f'{path}: the formats package has no open_writer yet; cannot write {fmt}')
    with open_writer(path, format=fmt, **(options or {})) as w:
        for r in records:
            w.write(r)


def _readme(log: SimulatedLog, files: dict[str, str], duration_s: float | None,
            sample: bool = False) -> str:
    w = log.world
    lines = [f'Simulated {w.name} world (stsoslam_offline.simulation.floorplan_world), seed {log.seed}.',
             '', w.description, '',
             f'scans: {len(log.scans)}, odometry poses: {len(log.odometry)}, '
             f'duration: {log.truth.stamps[-1] - log.truth.stamps[0]:.1f} s, '
             f'path length: {log.path_length_m:.1f} m'
             + ('' if duration_s is None else f' (cut at {duration_s} s)'),
             f'start pose (plan frame): x={w.start_pose[0]:.3f} m y={w.start_pose[1]:.3f} m '
             f'heading={math.degrees(w.start_pose[2]):.2f} deg',
             f'robot: unicycle, {w.speed_mps} m/s nominal, pure pursuit (lookahead {w.lookahead_m} m)',
             'laser: ' + json.dumps(asdict(w.laser)),
             'odometry: ' + json.dumps(asdict(w.odometry)),
             'wheel-slip stretches (t_start_s, t_end_s, over-report): '
             + (', '.join(f'({a:.1f}, {b:.1f}, {f:.2f})' for a, b, f in log.slip_stretches) or 'none'),
             'no-return beams are written as range = range_max; laser at the robot origin.',
             '', 'files:']
    lines += [f'  {k}: {Path(v).name}' for k, v in files.items()]
    lines += ['', f'regenerate: stsoslam-offline simulate --world {w.name} --seed {log.seed} -o DIR'
              + ('' if duration_s is None else f' --duration {duration_s:g}')
              + ' (file names there: <world>.<ext>, floorplan.geojson, groundtruth.tum)']
    if sample:
        lines.append('the bundled samples: python -m stsoslam_offline.simulation.samples')
    return '\n'.join(lines) + '\n'


def simulate_world(world: str, seed: int, out_dir: str | os.PathLike,
                   formats: Sequence[str] = ('carmen', 'rosbag1', 'rosbag2', 'mcap'),
                   duration_s: float | None = None, stem: str | None = None,
                   writer_options: dict[str, dict] | None = None) -> dict:
    """Simulate a named world and write its logs, floor plan, ground truth and README.

    Args:
        world: 'corridor', 'mine' or 'office' (see :data:`worlds.WORLDS`).
        seed: generator seed.
        out_dir: output folder (created).
        formats: any of 'carmen' (``.clf``), 'rosbag1' (``.bag``), 'rosbag2' (folder), 'mcap'.
        duration_s: cut the drive after this long.
        stem: file-name stem (default: the world's name); with a stem the plan, ground truth and
            README are named ``<stem>.floorplan.geojson`` etc., without it ``floorplan.geojson``.
        writer_options: per-format options for ``formats.open_writer`` (e.g.
            ``{'rosbag2': {'storage': 'mcap'}, 'rosbag1': {'compression': 'bz2'}}``).
    Returns:
        dict with the written paths (``carmen``, ``rosbag1``, …, ``floorplan``, ``groundtruth``,
        ``readme``) as strings, and ``scans``, ``odometry``, ``duration_s``, ``path_length_m``.
    Raises:
        StsoslamError: unknown world or format; OutputError: unwritable folder.
    """
    from stsoslam_offline.simulation.worlds import make_world
    w = make_world(world)
    bad = [f for f in formats if f not in FORMAT_SUFFIX]
    if bad:
        raise StsoslamError(f'unknown log format(s) {bad}; expected some of {list(FORMAT_SUFFIX)}')
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f'{out}: cannot create: {err.strerror or err}', path=str(out)) from err
    log = simulate(w, seed, duration_s)
    # Stand-alone folder: floorplan.geojson, groundtruth.tum, README.txt beside <world>.<ext>;
    # with a stem (sample_logs/ holds several worlds): <stem>.floorplan.geojson etc.
    prefix = '' if stem is None else f'{stem}.'
    stem = stem or w.name
    files: dict[str, str] = {}
    for fmt in formats:
        p = out / f'{stem}{FORMAT_SUFFIX[fmt]}'
        write_log(p, fmt, log.records, (writer_options or {}).get(fmt))
        files[fmt] = str(p)
    fp = out / f'{prefix}floorplan.geojson'
    _atomic_text(fp, json.dumps(w.floorplan_geojson(), indent=1) + '\n')
    files['floorplan'] = str(fp)
    gt = out / f'{prefix}groundtruth.tum'
    write_groundtruth(gt, log.truth)
    files['groundtruth'] = str(gt)
    rd = out / f'{prefix}README.txt'
    files['readme'] = str(rd)
    _atomic_text(rd, _readme(log, files, duration_s, sample=bool(prefix)))
    return {**files, 'scans': len(log.scans), 'odometry': len(log.odometry),
            'duration_s': round(float(log.truth.stamps[-1] - log.truth.stamps[0]), 3),
            'path_length_m': round(log.path_length_m, 2), 'seed': seed, 'world': w.name}
