"""Data types that cross a module boundary (CONVENTIONS §2).

Times are float seconds, angles radians wrapped to [-pi, pi), lengths metres.
Arrays keep their leading axis for the batch (particles, beams, observations).
All types are frozen; arrays inside are not copied, so producers must not
mutate an array after handing it over.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SourceRef:
    """Where a record came from, for error messages and anomaly reports.

    Text logs fill ``line`` (1-based); binary logs fill ``topic`` and ``index``
    (0-based message index within the topic) and, where known, ``offset`` (bytes).
    """
    path: str
    line: int | None = None
    topic: str | None = None
    index: int | None = None
    offset: int | None = None

    def __str__(self) -> str:
        if self.line is not None:
            return f'{self.path}:{self.line}'
        parts = [self.path]
        if self.topic is not None:
            parts.append(f"topic '{self.topic}'")
        if self.index is not None:
            parts.append(f'message #{self.index}')
        if self.offset is not None:
            parts.append(f'offset {self.offset}')
        return ': '.join(parts[:1]) + (': ' + ' '.join(parts[1:]) if len(parts) > 1 else '')


NO_SOURCE = SourceRef(path='<memory>')


@dataclass(frozen=True, slots=True)
class Scan:
    """One planar laser scan in the sensor frame.

    Beam i points at ``angle_min + i * angle_increment`` (counter-clockwise from
    the sensor x axis). Beams that are not finite or lie outside
    ``[range_min, range_max)`` are invalid: a return at or above ``range_max`` is a
    no-return (it may clear free space up to ``range_max`` but marks no hit).
    """
    stamp: float                        # acquisition time [s] (CARMEN: IPC stamp; ROS: header.stamp)
    ranges: F64                         # (N,) [m]
    angle_min: float                    # [rad]
    angle_increment: float              # [rad]
    range_min: float                    # [m]
    range_max: float                    # [m]
    sensor_pose: F64 = field(default_factory=lambda: np.zeros(3))  # (3,) sensor in robot frame
    source: SourceRef = NO_SOURCE
    intensities: F64 | None = None      # (N,) or None
    logger_stamp: float | None = None   # CARMEN logger time [s], when the log has one
    frame_id: str = 'laser'

    @property
    def angles(self) -> F64:
        """(N,) beam angles [rad] in the sensor frame."""
        return self.angle_min + self.angle_increment * np.arange(self.ranges.shape[0])

    @property
    def angle_max(self) -> float:
        return self.angle_min + self.angle_increment * (self.ranges.shape[0] - 1)

    @property
    def valid(self) -> NDArray[np.bool_]:
        """(N,) beams with a real return: finite and in [range_min, range_max)."""
        r = self.ranges
        with np.errstate(invalid='ignore'):
            return np.isfinite(r) & (r >= self.range_min) & (r < self.range_max)

    def points(self, frame: str = 'sensor') -> F64:
        """(K, 2) valid returns as points in the sensor frame or (``frame='robot'``) the robot frame."""
        ok = self.valid
        a = self.angles[ok]
        r = self.ranges[ok]
        pts = np.column_stack((r * np.cos(a), r * np.sin(a)))
        if frame == 'robot':
            x, y, th = self.sensor_pose
            c, s = np.cos(th), np.sin(th)
            pts = pts @ np.array([[c, s], [-s, c]]) + np.array([x, y])
        return pts


LaserScan = Scan  # the name for the same record


@dataclass(frozen=True, slots=True)
class OdometryPose:
    """Wheel odometry: the robot pose in the odometry frame at ``stamp``."""
    stamp: float   # [s]
    pose: F64      # (3,) x [m], y [m], theta [rad]
    source: SourceRef = NO_SOURCE
    logger_stamp: float | None = None

    @property
    def x(self) -> float:
        return float(self.pose[0])

    @property
    def y(self) -> float:
        return float(self.pose[1])

    @property
    def theta(self) -> float:
        return float(self.pose[2])


# -- cheap record construction (the log readers) -----------------------------------------------
# A reader hands out one Scan / OdometryPose per message; building a SourceRef for each as well
# doubled the objects (and the cyclic GC's work) of reading a ROS 2 sqlite3 bag. The readers'
# fast constructors (formats/common.py) may therefore store a *source token* in the ``source``
# slot: an int ``source_token_base(path, topic) + n`` naming message #n of ``topic`` in ``path``
# (topic None: line n of the text log ``path``). Reading ``record.source`` turns the token into
# the SourceRef it stands for (and keeps that in the slot), so the field's value, equality,
# ``str()``, ``repr``, pickling and ``dataclasses.replace`` / ``asdict`` are what they were.
_TOKEN_BITS = 40                       # message index / line number < 2**40
_TOKEN_MASK = (1 << _TOKEN_BITS) - 1
_TOKEN_PREFIXES: list[tuple[str, str | None]] = []       # token >> _TOKEN_BITS -> (path, topic)
_TOKEN_IDS: dict[tuple[str, str | None], int] = {}


def source_token_base(path: str, topic: str | None) -> int:
    """Base of the source tokens of ``path`` / ``topic`` (see above): ``base + n`` stands for
    ``SourceRef(path, topic=topic, index=n)``, or for ``SourceRef(path, line=n)`` when ``topic`` is
    None. One registry entry per distinct (path, topic), kept for the process's life."""
    key = (path, topic)
    k = _TOKEN_IDS.get(key)
    if k is None:
        _TOKEN_PREFIXES.append(key)
        k = _TOKEN_IDS.setdefault(key, len(_TOKEN_PREFIXES) - 1)
    return k << _TOKEN_BITS


def source_from_token(token: int) -> SourceRef:
    """The SourceRef a source token (``source_token_base(...) + n``) stands for."""
    path, topic = _TOKEN_PREFIXES[token >> _TOKEN_BITS]
    n = token & _TOKEN_MASK
    if topic is None:
        return SourceRef(path, line=n)
    return SourceRef(path, topic=topic, index=n)


class _SourceSlot:
    """The ``source`` attribute of Scan / OdometryPose: the slot, with a token (an int) resolved
    to its SourceRef on first read. ``slot`` is the slot's own descriptor (readers set it)."""
    __slots__ = ('slot',)

    def __init__(self, slot) -> None:
        self.slot = slot

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        v = self.slot.__get__(obj, cls)
        if type(v) is int:
            v = source_from_token(v)
            self.slot.__set__(obj, v)
        return v

    def __set__(self, obj, value) -> None:
        self.slot.__set__(obj, value)

    def __delete__(self, obj) -> None:
        self.slot.__delete__(obj)


class _DefaultSlot:
    """A record field the pipeline never reads (``intensities``, ``logger_stamp``, ``frame_id``:
    only the writers do): the readers' batch constructors may leave its slot unset when the value
    is the field's default, which reading the field then gives (and keeps in the slot) -- one slot
    write fewer per record for the readers; ``__init__`` sets it as before."""
    __slots__ = ('slot', 'default')

    def __init__(self, slot, default) -> None:
        self.slot = slot
        self.default = default

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        try:
            return self.slot.__get__(obj, cls)
        except AttributeError:
            self.slot.__set__(obj, self.default)
            return self.default

    def __set__(self, obj, value) -> None:
        self.slot.__set__(obj, value)

    def __delete__(self, obj) -> None:
        self.slot.__delete__(obj)


def slot_setter(cls, name: str):
    """``setter(obj, value)`` writing field ``name`` of the slotted record class ``cls`` directly
    (its slot descriptor's ``__set__``; for ``source`` the raw slot, which accepts a token)."""
    d = cls.__dict__[name]
    return (d.slot if isinstance(d, (_SourceSlot, _DefaultSlot)) else d).__set__


def slot_default(cls, name: str):
    """(True, default) when the readers may leave field ``name`` of ``cls`` unset for its default
    value (``_DefaultSlot``), else (False, None)."""
    d = cls.__dict__[name]
    return (True, d.default) if isinstance(d, _DefaultSlot) else (False, None)


for _cls in (Scan, OdometryPose):
    setattr(_cls, 'source', _SourceSlot(_cls.__dict__['source']))
for _cls, _name, _default in ((Scan, 'intensities', None), (Scan, 'logger_stamp', None),
                              (Scan, 'frame_id', 'laser'), (OdometryPose, 'logger_stamp', None)):
    setattr(_cls, _name, _DefaultSlot(_cls.__dict__[_name], _default))
del _cls, _name, _default


@dataclass(frozen=True, slots=True)
class ControlInput:
    """The control that moves every particle from t-1 to t.

    ``u`` is interpreted by the motion model: for the odometry model it is the
    robot-frame increment (dx [m], dy [m], dtheta [rad]); for the ACFR car model
    it is (V [m/s], G [rad]). (CONVENTIONS names it ``delta``; the car model's
    control is not an increment, hence the neutral name.)
    """
    u: F64          # (r,)
    dt: float       # [s]


class LandmarkKind(enum.IntEnum):
    """What a landmark / observation parameterises."""
    POINT = 0   # corner or beacon: world (x, y); observed as (range, bearing)
    LINE = 1    # wall: world Hessian normal form (rho, alpha); observed as (rho', alpha')


@dataclass(frozen=True, slots=True)
class ScanBeams:
    """The beams of the scan that produced a step's observations, for the occlusion-aware
    landmark life cycle (``filter.landmark_occlusion``; issue 6).

    Beam i points at ``angle_min + i * angle_increment`` in the sensor frame, whose pose in the
    robot frame is ``sensor_pose``. A beam is a return when finite and in
    ``[range_min, range_max)``; at or above ``range_max`` (or +inf) it is a no-return (free
    space up to ``range_max``); NaN or below ``range_min`` it says nothing.
    """
    ranges: F64                         # (N,) [m]
    angle_min: float                    # [rad]
    angle_increment: float              # [rad]
    range_min: float                    # [m]
    range_max: float                    # [m]
    sensor_pose: F64                    # (3,) sensor in the robot frame [m, m, rad]

    @staticmethod
    def of_scan(scan: 'Scan') -> 'ScanBeams':
        """The beam geometry and ranges of ``scan`` (arrays as float64, not copied when they are)."""
        return ScanBeams(np.ascontiguousarray(scan.ranges, dtype=np.float64), float(scan.angle_min),
                         float(scan.angle_increment), float(scan.range_min), float(scan.range_max),
                         np.ascontiguousarray(scan.sensor_pose, dtype=np.float64).reshape(3))


@dataclass(frozen=True, slots=True)
class LandmarkObservations:
    """Everything the front end extracted from one scan, in the robot frame.

    Row j is one observation: ``z[j]`` is (range, bearing) for a point or
    (rho, alpha) for a line (both relative to the robot pose, not the sensor),
    ``R[j]`` its 2x2 noise covariance. ``ids[j]`` is the true landmark id when the
    association is known (simulation) and -1 otherwise. ``endpoints[j]`` holds a
    line segment's two ends (robot frame, metres) and NaN for points, so that line
    association can check extents. ``beams``: the scan's beams when the occlusion-aware
    life cycle asks for them (``ScanBeams``), else None.
    """
    stamp: float
    z: F64                              # (M, 2)
    R: F64                              # (M, 2, 2)
    kind: NDArray[np.int8]              # (M,) LandmarkKind values
    ids: NDArray[np.int64]              # (M,) known landmark id or -1
    endpoints: F64                      # (M, 2, 2) segment ends [m], NaN for points
    # the scan's beams (``filter.landmark_occlusion``); None: not given (simulation, off)
    beams: ScanBeams | None = None

    @property
    def count(self) -> int:
        return int(self.z.shape[0])

    @staticmethod
    def empty(stamp: float = 0.0) -> 'LandmarkObservations':
        return LandmarkObservations(stamp, np.zeros((0, 2)), np.zeros((0, 2, 2)),
                                    np.zeros(0, np.int8), np.zeros(0, np.int64),
                                    np.zeros((0, 2, 2)))

    @staticmethod
    def points(stamp: float, z: F64, R: F64, ids: NDArray[np.int64] | None = None
               ) -> 'LandmarkObservations':
        """Point observations only (the simulator's range-bearing sightings)."""
        m = z.shape[0]
        return LandmarkObservations(
            stamp, np.asarray(z, float).reshape(m, 2), np.asarray(R, float).reshape(m, 2, 2),
            np.full(m, LandmarkKind.POINT, np.int8),
            np.full(m, -1, np.int64) if ids is None else np.asarray(ids, np.int64),
            np.full((m, 2, 2), np.nan))


@dataclass(frozen=True, slots=True)
class Trajectory:
    """Poses over time (TUM-compatible once z = 0 is added)."""
    stamps: F64    # (T,) [s]
    poses: F64     # (T, 3) x, y, theta

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass(frozen=True, slots=True)
class OccupancyGrid:
    """Log-odds grid; cell (row 0, col 0) is the lower-left corner at ``origin`` (ROS map_server)."""
    log_odds: F64          # (H, W); > 0 occupied, < 0 free, 0 unknown
    resolution: float      # [m / cell]
    origin: F64            # (3,) x, y, yaw of cell (0, 0)'s lower-left corner [m, m, rad]
    observed: NDArray[np.bool_] | None = None   # (H, W) cells touched by any beam


@dataclass(frozen=True, slots=True)
class LandmarkSet:
    """Per-particle landmark Gaussians with a shared capacity L (grows by doubling).

    Slot l of particle p is meaningful where ``active[p, l]``. For points the mean is
    world (x, y); for lines world (rho, alpha) with alpha wrapped.
    """
    means: F64                      # (P, L, 2)
    covs: F64                       # (P, L, 2, 2)
    active: NDArray[np.bool_]       # (P, L)
    kind: NDArray[np.int8]          # (P, L) LandmarkKind values
    ids: NDArray[np.int64]          # (P, L) known id (simulation) or -1
    seen: NDArray[np.int32]         # (P, L) times associated
    missed: NDArray[np.int32]       # (P, L) times expected in view but not associated (with
                                    # filter.landmark_occlusion: the net miss score, may be < 0)
    extents: F64                    # (P, L, 2) line extent along the line direction [m]; NaN for points
    last_seen: F64 | None = None    # (P, L) the particle's odometer at the last association [m];
                                    # NaN: not yet (kept by filters/association.py; None: not kept)
    odometer: F64 | None = None     # (P, 3) travelled distance [m] and the x, y it was last
                                    # advanced from [m] (NaN: not started; filters/association.py)

    @property
    def capacity(self) -> int:
        return int(self.means.shape[1])

    @staticmethod
    def empty(num_particles: int, capacity: int = 16) -> 'LandmarkSet':
        P, L = num_particles, capacity
        return LandmarkSet(np.zeros((P, L, 2)), np.zeros((P, L, 2, 2)), np.zeros((P, L), bool),
                           np.zeros((P, L), np.int8), np.full((P, L), -1, np.int64),
                           np.zeros((P, L), np.int32), np.zeros((P, L), np.int32),
                           np.full((P, L, 2), np.nan), np.full((P, L), np.nan),
                           np.full((P, 3), np.nan))

    def take(self, idx: NDArray[np.intp]) -> 'LandmarkSet':
        """Particles ``idx`` (resampling). Fancy indexing copies: clones never share arrays."""
        return LandmarkSet(self.means[idx], self.covs[idx], self.active[idx], self.kind[idx],
                           self.ids[idx], self.seen[idx], self.missed[idx], self.extents[idx],
                           None if self.last_seen is None else self.last_seen[idx],
                           None if self.odometer is None else self.odometer[idx])


@dataclass(frozen=True, slots=True)
class FilterState:
    """Particle filter state, particle axis first (CONVENTIONS §2)."""
    poses: F64                  # (P, 3)
    pose_covs: F64              # (P, 3, 3) proposal covariance (zero after sampling, ALGORITHM §4.1)
    log_weights: F64            # (P,) normalised: logsumexp == 0
    landmarks: LandmarkSet
    step: int = 0
    stf_v: F64 | None = None    # (P,) STSOSLAM's per-observation residual statistic v_t (§3)
    pose_sqrt: F64 | None = None  # (P, 3, 3) lower square-root factor of pose_covs (sigma-point filters)
    # Sigma-point filters defer the prediction between observation steps (filters/framework.py):
    # ``pending`` lists the controls applied since the pose uncertainty was last formed, ``poses``
    # then hold the noise-free propagation of ``base_poses`` and ``pose_covs`` is NaN;
    # ``filter.materialise(state)`` gives the exact predicted poses and covariances.
    pending: tuple = ()
    base_poses: F64 | None = None
    # FastSLAM 2.0 defers its EKF prediction the same way; ``pending_lin`` holds its private
    # linearisation terms of the pending steps (filters/fastslam2.py), () otherwise.
    pending_lin: tuple = ()

    @property
    def num_particles(self) -> int:
        return int(self.poses.shape[0])


@dataclass(frozen=True, slots=True)
class StepInfo:
    """Diagnostics of one filter step (for reports and benchmarks)."""
    ess: float                      # effective sample size before resampling
    resampled: bool
    num_observations: int
    num_associated: int             # over the best particle
    num_new_landmarks: int          # over the best particle
    fading_mean: float = 1.0        # mean STF lambda over particles (1 when not STSOSLAM)
    parents: NDArray[np.intp] | None = None   # (P,) index (before this step) each particle descends
                                              # from: the resampling indices, or None if not resampled


@dataclass(frozen=True, slots=True)
class SlamResult:
    """What ``pipeline.run_slam`` returns; no files, no prints."""
    trajectory: Trajectory              # one pose per scan of the log (the weighted-mean estimate)
    best_trajectory: Trajectory         # the best particle's poses at the same stamps
    odometry: Trajectory                # raw odometry interpolated at the scan stamps
    landmarks: 'MapLandmarks'
    ess: F64                            # (T_updates,)
    fading: F64                         # (T_updates,)
    update_stamps: F64                  # (T_updates,) stamps at which the filter updated
    pose_std: F64                       # (T,) std of particle positions at each scan [m]
    degenerate: list[tuple[float, float]]   # (t_start, t_end) stretches unconstrained along travel
    counts: dict
    timings_s: dict
    best_trajectory_filtered: Trajectory | None = None   # the best particle's path as filtered,
                                        # when best_trajectory is loop-smoothed (else None)


@dataclass(frozen=True, slots=True)
class MapLandmarks:
    """The exported map: the best particle's active landmarks (world frame)."""
    kind: NDArray[np.int8]      # (L,)
    means: F64                  # (L, 2)  point (x, y) or line (rho, alpha)
    covs: F64                   # (L, 2, 2)
    seen: NDArray[np.int32]     # (L,)
    segments: F64               # (L, 2, 2) line segment ends in the world [m]; NaN for points
    ids: NDArray[np.int64]      # (L,) stable ids (slot index, or the known id)

    def __len__(self) -> int:
        return int(self.means.shape[0])
