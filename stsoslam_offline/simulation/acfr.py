"""Tim Bailey's ACFR FastSLAM simulator, re-implemented (ALGORITHM §5–6, data/README §2).

The simulator of the STSOSLAM paper (Dai et al., RAS 116 (2019), section 4): a car-like
vehicle with wheelbase B follows waypoints with steering-angle and steering-rate limits, and
a range-bearing sensor with a range limit and a field of view sees point landmarks.
Following Bailey's ``fastslam2_sim.m``:

- the *true* vehicle is driven by the noise-free control (V, G) (``predict_true``);
- the filter receives the control with noise added (``SWITCH_CONTROL_NOISE``) and the
  observations with noise added (``SWITCH_SENSOR_NOISE``);
- observations are taken every ``observe_every`` control steps (DT_OBSERVE = 8 DT_CONTROLS).
  Bailey's MATLAB code accumulates a floating-point timer and so, under Octave, observes every
  9th step; ``observe_timer='float'`` reproduces that quirk, the default ``'integer'`` observes
  every 8th step as the paper states.

A whole run is generated up front as arrays (:class:`SimRun`) from a seed: every standard
normal draw is made once, independent of the noise level, so paired runs (every algorithm, every
noise level) see the same draws in run i. Model-mismatch variants (:class:`SimConfig`): true
noise k times the assumed, wheel-slip bursts (the reported speed over-reports the distance by
10-40 % for stretches) and occasional outlier observations.

Symbols: V speed [m/s], G steering angle [rad], B wheelbase [m]; Q = diag(sigma_V², sigma_G²)
the control noise, R = diag(sigma_r², sigma_b²) the observation noise (the filters' assumed
values; the true ones differ in the mismatch variants).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Iterator

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import ConfigError, StsoslamError
from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.types import ControlInput, LandmarkObservations, Trajectory

F64 = NDArray[np.float64]

WEBMAP_RELPATH = Path('acfr-sim-example-webmap') / 'example_webmap.mat'


# --------------------------------------------------------------------------- worlds

@dataclass(frozen=True)
class World:
    """Point landmarks and the waypoint route of one simulated environment."""
    landmarks: F64          # (L, 2) world x, y [m]
    waypoints: F64          # (W, 2) world x, y [m], visited in order
    source: str             # 'example_webmap.mat (<path>)' or 'generated (seed N)'
    generated: bool = False

    @property
    def num_landmarks(self) -> int:
        return int(self.landmarks.shape[0])


class SimulationError(StsoslamError):
    """A world file is malformed, or the vehicle cannot complete the route."""


def load_webmap(path: str | Path) -> World:
    """Read Bailey's map file in its plain-text form (``example_webmap.mat``, data/README §2).

    Format: comment lines starting with ``#``, then blocks ``<name> <rows> <cols>`` followed by
    ``cols`` lines of ``rows`` numbers; ``lm`` (2 x L) holds the landmarks, ``wp`` (2 x W) the
    waypoints. A header count that disagrees with the rows listed (``yglee/FastSLAM``'s copy says
    ``wp 2 10`` above 17 rows) is an error, not repaired.

    Raises:
        SimulationError: the file is unreadable or malformed (message names file and line).
    """
    p = Path(path)
    try:
        lines = p.read_text(encoding='utf-8').splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise SimulationError(f'{p}: cannot read ACFR map: {err}', path=str(p)) from err
    blocks: dict[str, list[list[float]]] = {}
    declared: dict[str, tuple[int, int, int]] = {}
    current: str | None = None
    for no, raw in enumerate(lines, start=1):
        text = raw.strip()
        if not text or text.startswith('#') or text.startswith('%'):
            continue
        tokens = text.split()
        if tokens[0][0].isalpha():
            if len(tokens) != 3:
                raise SimulationError(f'{p}:{no}: block header needs "<name> <rows> <cols>", got {text!r}',
                                      path=str(p), line=no)
            try:
                rows, cols = int(tokens[1]), int(tokens[2])
            except ValueError:
                raise SimulationError(f'{p}:{no}: block sizes must be integers, got {text!r}',
                                      path=str(p), line=no) from None
            current = tokens[0]
            declared[current] = (rows, cols, no)
            blocks[current] = []
            continue
        if current is None:
            raise SimulationError(f'{p}:{no}: numbers before any block header', path=str(p), line=no)
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            raise SimulationError(f'{p}:{no}: expected numbers, got {text!r}', path=str(p), line=no) from None
        if len(values) != declared[current][0]:
            raise SimulationError(f'{p}:{no}: block {current!r} has rows of {declared[current][0]} numbers, '
                                  f'got {len(values)}', path=str(p), line=no)
        blocks[current].append(values)
    for name in ('lm', 'wp'):
        if name not in blocks:
            raise SimulationError(f"{p}: no '{name}' block (found: {', '.join(blocks) or 'none'})", path=str(p))
        rows, cols, no = declared[name]
        if rows != 2:
            raise SimulationError(f"{p}:{no}: block '{name}' must have 2 rows (x, y), header says {rows}",
                                  path=str(p), line=no)
        if len(blocks[name]) != cols:
            raise SimulationError(f"{p}:{no}: block '{name}' declares {cols} columns but lists "
                                  f'{len(blocks[name])}', path=str(p), line=no)
    return World(np.array(blocks['lm'], float), np.array(blocks['wp'], float),
                 source=f'example_webmap.mat ({p})')


def generated_world(seed: int = 0, num_landmarks: int = 35, num_waypoints: int = 17) -> World:
    """A seeded world of the webmap's size, for clones without ``../shared/data``.

    Waypoints go counter-clockwise around the origin on a jittered ellipse of the webmap's
    extent (x about -127..99 m, y about -96..89 m); landmarks are scattered 4-25 m either side
    of the route, at least 8 m apart.
    """
    rng = np.random.default_rng(np.random.SeedSequence([0xACF2, seed]))
    ang = np.linspace(-0.45 * np.pi, 1.55 * np.pi, num_waypoints, endpoint=False)
    ang += rng.uniform(-0.08, 0.08, num_waypoints)
    rad = rng.uniform(0.75, 1.0, num_waypoints)
    wp = np.column_stack((-14.0 + 108.0 * rad * np.cos(ang), -4.0 + 88.0 * rad * np.sin(ang)))
    # closed route, including the leg from the last waypoint back to the first
    legs = np.vstack((wp, wp[:1]))
    seg_len = np.linalg.norm(np.diff(legs, axis=0), axis=1)
    cum = np.concatenate(([0.0], np.cumsum(seg_len)))
    lms: list[F64] = []
    tries = 0
    while len(lms) < num_landmarks:
        tries += 1
        if tries > 100_000:  # pragma: no cover - geometry makes this unreachable
            raise SimulationError('generated_world: cannot place landmarks 8 m apart')
        s = rng.uniform(0.0, cum[-1])
        i = min(int(np.searchsorted(cum, s, side='right')) - 1, num_waypoints - 1)
        f = (s - cum[i]) / seg_len[i]
        a, b = legs[i], legs[i + 1]
        d = (b - a) / seg_len[i]
        normal = np.array([-d[1], d[0]])
        pt = a + f * (b - a) + normal * rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 25.0)
        if np.all(np.linalg.norm(legs - pt, axis=1) > 3.0) and all(np.hypot(*(pt - q)) > 8.0 for q in lms):
            lms.append(pt)
    return World(np.array(lms), wp, source=f'generated (seed {seed}): ../shared/data not found', generated=True)


def default_world(data_dir: Path | None = None) -> World:
    """The paper's map (``example_webmap.mat`` under ``data_dir``) or, when absent, a generated one.

    Args:
        data_dir: the ``shared/data`` folder; None looks beside the repository checkout.
    """
    if data_dir is None:
        data_dir = Path(__file__).resolve().parents[2].parent / 'shared' / 'data'
    path = Path(data_dir) / WEBMAP_RELPATH
    if path.is_file():
        return load_webmap(path)
    return generated_world(0)


# --------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class SimConfig:
    """Simulator settings; defaults are the paper's (ALGORITHM §6), Bailey's where it is silent.

    The ``sigma_*`` values are the *assumed* noise, given to the filters; the true noise is
    ``control_noise_scale`` / ``observation_noise_scale`` times them (1 = matched models).
    """
    wheelbase_m: float = 4.0
    speed_mps: float = 3.0
    max_steer_deg: float = 30.0           # MAXG
    max_steer_rate_deg_s: float = 20.0    # RATEG
    at_waypoint_m: float = 1.0            # AT_WAYPOINT
    number_loops: int = 2                 # NUMBER_LOOPS
    dt_s: float = 0.025                   # DT_CONTROLS
    observe_every: int = 8                # DT_OBSERVE / DT_CONTROLS
    observe_timer: str = 'integer'        # 'integer' (every 8th step) | 'float' (Octave: every 9th)
    max_range_m: float = 40.0             # the paper's 40 m (Bailey's configfile: 30 m)
    fov_deg: float = 180.0
    sigma_v_mps: float = 0.3
    sigma_g_deg: float = 3.0
    sigma_r_m: float = 0.4
    sigma_b_deg: float = 5.0
    # model mismatch (1 / 0 = off)
    control_noise_scale: float = 1.0      # true control noise = scale x assumed
    observation_noise_scale: float = 1.0  # true observation noise = scale x assumed
    slip_bursts_per_min: float = 0.0      # wheel-slip bursts (Poisson rate)
    slip_duration_s: tuple[float, float] = (2.0, 6.0)
    slip_over_report: tuple[float, float] = (0.10, 0.40)   # reported distance / true distance - 1
    outlier_prob: float = 0.0             # chance an observation is replaced by a random one
    max_steps: int | None = None          # stop early (a fraction of the route, for quick runs)
    step_limit: int = 400_000             # the route must finish within this many steps

    def __post_init__(self) -> None:
        for name in ('wheelbase_m', 'speed_mps', 'max_steer_deg', 'max_steer_rate_deg_s',
                     'at_waypoint_m', 'dt_s', 'max_range_m', 'fov_deg'):
            if not getattr(self, name) > 0:
                raise ConfigError(f'simulation.{name} must be > 0, got {getattr(self, name)}')
        for name in ('sigma_v_mps', 'sigma_g_deg', 'sigma_r_m', 'sigma_b_deg', 'control_noise_scale',
                     'observation_noise_scale', 'slip_bursts_per_min'):
            if getattr(self, name) < 0:
                raise ConfigError(f'simulation.{name} must be >= 0, got {getattr(self, name)}')
        if self.number_loops < 1 or self.observe_every < 1:
            raise ConfigError('simulation.number_loops and simulation.observe_every must be >= 1')
        if self.observe_timer not in ('integer', 'float'):
            raise ConfigError(f"simulation.observe_timer must be 'integer' or 'float', got {self.observe_timer!r}")
        if not 0.0 <= self.outlier_prob <= 1.0:
            raise ConfigError(f'simulation.outlier_prob must be in [0, 1], got {self.outlier_prob}')
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f'simulation.max_steps must be >= 1, got {self.max_steps}')

    @property
    def Q(self) -> F64:
        """(2, 2) assumed control noise covariance [m²/s², rad²]."""
        return np.diag([self.sigma_v_mps ** 2, np.radians(self.sigma_g_deg) ** 2])

    @property
    def R(self) -> F64:
        """(2, 2) assumed observation noise covariance [m², rad²]."""
        return np.diag([self.sigma_r_m ** 2, np.radians(self.sigma_b_deg) ** 2])

    @property
    def mismatched(self) -> bool:
        return (self.control_noise_scale != 1.0 or self.observation_noise_scale != 1.0
                or self.slip_bursts_per_min > 0 or self.outlier_prob > 0)


# --------------------------------------------------------------------------- models

def car_model(poses: F64, V: F64 | float, G: F64 | float, dt: float, wheelbase: float) -> F64:
    """Bailey's ``vehicle_model`` for a batch of poses (ALGORITHM §5).

    x' = x + V dt cos(theta + G),  y' = y + V dt sin(theta + G),  theta' = wrap(theta + V dt sin(G) / B).

    Args:
        poses: (..., 3) x [m], y [m], theta [rad].
        V: speed [m/s], broadcastable to poses[..., 0].
        G: steering angle [rad], broadcastable likewise.
    Returns:
        (..., 3) poses after ``dt`` seconds.
    """
    poses = np.asarray(poses, float)
    th = poses[..., 2]
    x = poses[..., 0] + V * dt * np.cos(th + G)
    y = poses[..., 1] + V * dt * np.sin(th + G)
    return np.stack((x, y, wrap_angle(th + V * dt * np.sin(G) / wheelbase)), axis=-1)


def range_bearing(pose: F64, landmarks: F64) -> F64:
    """(L, 2) noise-free (range [m], bearing [rad]) of ``landmarks`` (L, 2) from ``pose`` (3,)."""
    d = landmarks - pose[:2]
    return np.column_stack((np.hypot(d[:, 0], d[:, 1]), wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[2])))


def visible(z_true: F64, max_range: float, fov: float) -> NDArray[np.bool_]:
    """(L,) landmarks strictly inside the range limit and the field of view ``fov`` [rad]."""
    return (z_true[:, 0] < max_range) & (np.abs(z_true[:, 1]) < fov / 2.0)


# --------------------------------------------------------------------------- the true route

@dataclass(frozen=True)
class Route:
    """The true drive: poses and the noise-free controls that produced them."""
    poses: F64          # (T + 1, 3) poses[0] = start; poses[t + 1] after control t
    controls: F64       # (T, 2) noise-free (V, G) of each step (V already reduced by slip)
    waypoint: NDArray[np.int64]    # (T,) index of the waypoint steered to at step t
    laps_completed: int


def drive(world: World, cfg: SimConfig, speed_factor: F64 | None = None,
          start: F64 | None = None) -> Route:
    """Follow the waypoints for ``cfg.number_loops`` laps (Bailey's ``compute_steering`` loop).

    Bailey's order per step: steer towards the current waypoint (switching to the next one within
    ``at_waypoint_m``; after the last, start the next lap or stop), then move with the noise-free
    control. The step on which the final waypoint is reached is still executed, as in MATLAB.

    Args:
        speed_factor: optional (step_limit,) true-speed multiplier per step (wheel slip < 1).
        start: (3,) start pose; default the origin heading along +x (Bailey's xtrue = 0).
    Raises:
        SimulationError: the route is not finished within ``cfg.step_limit`` steps.
    """
    x = np.zeros(3) if start is None else np.asarray(start, float).copy()
    wp = world.waypoints
    iwp, loops_left, G = 0, cfg.number_loops, 0.0
    max_g, rate = np.radians(cfg.max_steer_deg), np.radians(cfg.max_steer_rate_deg_s) * cfg.dt_s
    min_d2 = cfg.at_waypoint_m ** 2
    B, dt = cfg.wheelbase_m, cfg.dt_s
    limit = cfg.step_limit if cfg.max_steps is None else min(cfg.step_limit, cfg.max_steps)
    poses = [x.copy()]
    controls: list[tuple[float, float]] = []
    wps: list[int] = []
    laps = 0
    # Scalar loop: the steering law is sequential in time; math on floats is ~10x faster than numpy here.
    px, py, pth = float(x[0]), float(x[1]), float(x[2])
    done = False
    while not done:
        t = len(controls)
        if t >= limit:
            if cfg.max_steps is not None and t >= cfg.max_steps:
                break
            raise SimulationError(f'simulation: route not finished after {t} steps '
                                  f'(waypoint {iwp} of {len(wp)}, lap {laps + 1}); check the map')
        cx, cy = wp[iwp]
        if (cx - px) ** 2 + (cy - py) ** 2 < min_d2:
            iwp += 1
            if iwp >= len(wp):
                laps += 1
                loops_left -= 1
                if loops_left > 0:
                    iwp = 0
                else:
                    done = True       # Bailey: iwp = 0, G unchanged, this step still runs
            if not done:
                cx, cy = wp[iwp]
        if not done:
            dG = float(wrap_angle(np.arctan2(cy - py, cx - px) - pth - G))
            if abs(dG) > rate:
                dG = np.copysign(rate, dG)
            G += dG
            if abs(G) > max_g:
                G = np.copysign(max_g, G)
        V = cfg.speed_mps * (1.0 if speed_factor is None else float(speed_factor[t]))
        px, py = px + V * dt * np.cos(pth + G), py + V * dt * np.sin(pth + G)
        pth = float(wrap_angle(pth + V * dt * np.sin(G) / B))
        poses.append(np.array([px, py, pth]))
        controls.append((V, G))
        wps.append(min(iwp, len(wp) - 1))
    return Route(np.array(poses), np.array(controls), np.array(wps, np.int64), laps)


@lru_cache(maxsize=8)
def _cached_route(world_key: tuple, cfg: SimConfig) -> Route:
    lm, wp = world_key
    world = World(np.array(lm).reshape(-1, 2), np.array(wp).reshape(-1, 2), 'cache')
    return drive(world, cfg)


def _world_key(world: World) -> tuple:
    return (tuple(world.landmarks.ravel().tolist()), tuple(world.waypoints.ravel().tolist()))


# --------------------------------------------------------------------------- a whole run

@dataclass(frozen=True)
class SimRun:
    """One simulated run, generated up front (ALGORITHM §6).

    Step t (0-based) moves the vehicle from ``true_poses[t]`` to ``true_poses[t + 1]``; the filter
    gets ``controls[t]``; when ``t`` is an observation step (``obs_steps[k] == t``) the vehicle then
    observes from ``true_poses[t + 1]``: rows ``obs_offsets[k]:obs_offsets[k + 1]`` of ``obs_z``
    (range [m], bearing [rad]) and ``obs_ids`` (landmark index).
    """
    world: World
    config: SimConfig
    seed: int
    true_poses: F64                 # (T + 1, 3)
    true_controls: F64              # (T, 2) (V, G) that drove the truth
    controls: F64                   # (T, 2) noisy (V, G) the filter receives
    obs_steps: NDArray[np.int64]    # (K,) control-step index of each observation update
    obs_offsets: NDArray[np.int64]  # (K + 1,)
    obs_z: F64                      # (N, 2) noisy range-bearing
    obs_ids: NDArray[np.int64]      # (N,)
    obs_outlier: NDArray[np.bool_]  # (N,) replaced by an outlier
    slip: NDArray[np.bool_]         # (T,) steps inside a wheel-slip burst
    laps_completed: int
    stamps: F64 = field(repr=False, default=None)  # (T + 1,) [s]

    @property
    def num_steps(self) -> int:
        return int(self.controls.shape[0])

    @property
    def num_observation_updates(self) -> int:
        return int(self.obs_steps.shape[0])

    @property
    def R(self) -> F64:
        return self.config.R

    @property
    def Q(self) -> F64:
        return self.config.Q

    @property
    def landmarks_seen(self) -> int:
        return int(np.unique(self.obs_ids).shape[0])

    def control(self, t: int) -> ControlInput:
        return ControlInput(self.controls[t].copy(), self.config.dt_s)

    def observation(self, k: int) -> LandmarkObservations:
        """The k-th observation update as point observations with known ids."""
        a, b = self.obs_offsets[k], self.obs_offsets[k + 1]
        m = b - a
        return LandmarkObservations.points(float(self.stamps[self.obs_steps[k] + 1]), self.obs_z[a:b].copy(),
                                           np.broadcast_to(self.R, (m, 2, 2)).copy(), self.obs_ids[a:b].copy())

    def steps(self) -> Iterator[tuple[ControlInput, LandmarkObservations]]:
        """(control, observations) for every step, empty observations between sightings."""
        k = 0
        K = self.num_observation_updates
        obs_steps = self.obs_steps.tolist()
        stamps = self.stamps.tolist()
        dt = self.config.dt_s
        controls = self.controls
        # the empty observations share one set of (read-only, zero-length) arrays
        e = LandmarkObservations.empty(0.0)
        for a in (e.z, e.R, e.kind, e.ids, e.endpoints):
            a.setflags(write=False)
        for t in range(self.num_steps):
            if k < K and obs_steps[k] == t:
                obs = self.observation(k)
                k += 1
            else:
                obs = LandmarkObservations(stamps[t + 1], e.z, e.R, e.kind, e.ids, e.endpoints)
            yield ControlInput(controls[t].copy(), dt), obs

    def truth(self) -> Trajectory:
        return Trajectory(self.stamps.copy(), self.true_poses.copy())

    def counts(self) -> dict:
        return {'steps': self.num_steps, 'observation_updates': self.num_observation_updates,
                'observations': int(self.obs_z.shape[0]), 'landmarks': self.world.num_landmarks,
                'landmarks_seen': self.landmarks_seen, 'laps': self.laps_completed,
                'outliers': int(self.obs_outlier.sum()), 'slip_steps': int(self.slip.sum()),
                'world': self.world.source}


def _observation_steps(T: int, cfg: SimConfig) -> NDArray[np.int64]:
    if cfg.observe_timer == 'integer':
        return np.arange(cfg.observe_every - 1, T, cfg.observe_every, dtype=np.int64)
    # Bailey: dtsum = dtsum + dt; if dtsum >= DT_OBSERVE, observe and reset (float accumulation)
    dt_obs = cfg.observe_every * cfg.dt_s
    out, acc = [], 0.0
    for t in range(T):
        acc += cfg.dt_s
        if acc >= dt_obs:
            out.append(t)
            acc = 0.0
    return np.array(out, np.int64)


def simulate(world: World, cfg: SimConfig = SimConfig(), seed: int | np.random.SeedSequence = 0) -> SimRun:
    """Generate one run: true route, noisy controls, observation updates.

    Every random quantity is drawn from ``np.random.default_rng(SeedSequence(seed))`` as standard
    draws in a fixed order and only then scaled by the noise levels, so two calls with the same
    seed and different sigmas share their draws (paired noise levels), and every algorithm fed the
    same ``SimRun`` sees the same noise (paired algorithms).

    Args:
        world: landmarks and waypoints.
        cfg: settings (assumed noise, mismatch variants, quick truncation).
        seed: run seed (run index i in a Monte Carlo study).
    Returns:
        The whole run as arrays.
    """
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
    seed_int = int(ss.entropy) if isinstance(ss.entropy, int) else 0
    # separate streams, so a change in one variant leaves the others' draws untouched
    s_ctrl, s_obs, s_slip, s_out = (np.random.default_rng(s) for s in ss.spawn(4))
    dt = cfg.dt_s
    slip_flags: NDArray[np.bool_]
    if cfg.slip_bursts_per_min > 0:
        factor = np.ones(cfg.step_limit)
        slip_flags = np.zeros(cfg.step_limit, bool)
        t_s = s_slip.exponential(60.0 / cfg.slip_bursts_per_min)
        horizon = cfg.step_limit * dt
        while t_s < horizon:
            dur = s_slip.uniform(*cfg.slip_duration_s)
            over = s_slip.uniform(*cfg.slip_over_report)
            a, b = int(t_s / dt), min(int((t_s + dur) / dt), cfg.step_limit)
            # wheels report V but the car covers only V / (1 + over): odometry over-reports by `over`
            factor[a:b] = 1.0 / (1.0 + over)
            slip_flags[a:b] = True
            t_s += dur + s_slip.exponential(60.0 / cfg.slip_bursts_per_min)
        route = drive(world, cfg, speed_factor=factor)
        slip_flags = slip_flags[:route.controls.shape[0]]
    else:
        route = _cached_route(_world_key(world), cfg)
        slip_flags = np.zeros(route.controls.shape[0], bool)
    T = route.controls.shape[0]
    true_controls = route.controls.copy()
    # the wheel encoders report the commanded speed even while slipping
    reported = true_controls.copy()
    reported[:, 0] = cfg.speed_mps
    e_ctrl = s_ctrl.standard_normal((T, 2))
    sv = cfg.sigma_v_mps * cfg.control_noise_scale
    sg = np.radians(cfg.sigma_g_deg) * cfg.control_noise_scale
    controls = reported + e_ctrl * np.array([sv, sg])

    obs_steps = _observation_steps(T, cfg)
    L = world.num_landmarks
    K = obs_steps.shape[0]
    e_obs = s_obs.standard_normal((K, L, 2))            # one draw per (update, landmark), seen or not
    u_out = s_out.random((K, L))
    u_out_z = s_out.random((K, L, 2))
    sr = cfg.sigma_r_m * cfg.observation_noise_scale
    sb = np.radians(cfg.sigma_b_deg) * cfg.observation_noise_scale
    fov = np.radians(cfg.fov_deg)
    zs, ids, outl, offsets = [], [], [], [0]
    for k, t in enumerate(obs_steps):
        z_true = range_bearing(route.poses[t + 1], world.landmarks)
        vis = np.flatnonzero(visible(z_true, cfg.max_range_m, fov))   # Bailey: landmark index order
        z = z_true[vis] + e_obs[k, vis] * np.array([sr, sb])
        o = u_out[k, vis] < cfg.outlier_prob
        if o.any():
            # an outlier: a return anywhere in the sensor's range and field of view
            z[o, 0] = u_out_z[k, vis[o], 0] * cfg.max_range_m
            z[o, 1] = (u_out_z[k, vis[o], 1] - 0.5) * fov
        z[:, 1] = wrap_angle(z[:, 1])
        zs.append(z)
        ids.append(vis)
        outl.append(o)
        offsets.append(offsets[-1] + vis.shape[0])
    stamps = dt * np.arange(T + 1, dtype=float)
    return SimRun(world=world, config=cfg, seed=seed_int, true_poses=route.poses, true_controls=true_controls,
                  controls=controls, obs_steps=obs_steps, obs_offsets=np.array(offsets, np.int64),
                  obs_z=np.concatenate(zs) if zs else np.zeros((0, 2)),
                  obs_ids=np.concatenate(ids).astype(np.int64) if ids else np.zeros(0, np.int64),
                  obs_outlier=np.concatenate(outl) if outl else np.zeros(0, bool),
                  slip=slip_flags, laps_completed=route.laps_completed, stamps=stamps)


def paper_config(sigma_r_m: float = 0.4, sigma_b_deg: float = 5.0, **changes) -> SimConfig:
    """The paper's simulation settings (ALGORITHM §6) at one observation-noise level."""
    return replace(SimConfig(), sigma_r_m=sigma_r_m, sigma_b_deg=sigma_b_deg, **changes)
