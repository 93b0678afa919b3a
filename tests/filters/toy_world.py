"""A tiny self-contained toy world for end-to-end filter tests (the full ACFR simulator is elsewhere).

A car-like robot drives a circle of radius ~12 m among point landmarks (range-bearing, known ids)
or inside a square room (four walls as Hessian lines with segment endpoints, plus the corners as
points), all generated from a seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stsoslam_offline.geometry import wrap_angle
from stsoslam_offline.models.motion import CarModel
from stsoslam_offline.models.observation import LineModel, RangeBearingModel
from stsoslam_offline.types import ControlInput, LandmarkKind, LandmarkObservations

SIGMA_V = 0.2
SIGMA_G = np.deg2rad(2.0)
SIGMA_R = 0.1
SIGMA_B = np.deg2rad(1.0)
WHEELBASE = 2.0
DT = 0.1


@dataclass
class ToyRun:
    truth: np.ndarray                 # (T + 1, 3)
    steps: list                       # [(ControlInput, LandmarkObservations)] * T
    landmarks: np.ndarray             # (L, 2) points or lines (rho, alpha)


def car() -> CarModel:
    return CarModel(WHEELBASE, SIGMA_V, SIGMA_G)


def _drive(T: int, rng: np.random.Generator, noise: bool, scale: float = 1.0):
    model = car()
    V, G = 2.0, np.arctan(WHEELBASE / 12.0)         # circle of radius ~12 m
    truth = np.zeros((T + 1, 3))
    truth[0] = [0.0, -12.0, 0.0]
    controls = []
    for t in range(T):
        u = np.array([V, G])
        truth[t + 1] = model.f(truth[t], u, None, DT)
        un = u + (rng.normal(size=2) * [SIGMA_V, SIGMA_G] * scale if noise else 0.0)
        controls.append(ControlInput(un, DT))
    return truth, controls


def point_world(seed: int = 0, T: int = 300, obs_every: int = 4, noise: bool = True,
                max_range: float = 15.0, known: bool = True, control_noise_scale: float = 1.0
                ) -> ToyRun:
    """Point landmarks; ``control_noise_scale`` > 1 makes the true control noise larger than the
    filters assume (model mismatch)."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(-np.pi, np.pi, 12, endpoint=False)
    lms = np.column_stack((np.cos(ang), np.sin(ang))) * np.where(np.arange(12) % 2, 8.0, 16.0)[:, None]
    truth, controls = _drive(T, rng, noise, control_noise_scale)
    rb = RangeBearingModel()
    R = np.diag([SIGMA_R ** 2, SIGMA_B ** 2])
    steps = []
    for t in range(T):
        if (t + 1) % obs_every == 0:
            z = rb.h(truth[t + 1], lms)
            vis = np.flatnonzero((z[:, 0] < max_range) & (np.abs(z[:, 1]) < np.pi / 2))
            zn = z[vis] + (rng.normal(size=(vis.size, 2)) * [SIGMA_R, SIGMA_B] if noise else 0.0)
            zn[:, 1] = wrap_angle(zn[:, 1])
            obs = LandmarkObservations.points(t * DT, zn, np.tile(R, (vis.size, 1, 1)),
                                              vis if known else None)
        else:
            obs = LandmarkObservations.empty(t * DT)
        steps.append((controls[t], obs))
    return ToyRun(truth, steps, lms)


def room_world(seed: int = 0, T: int = 300, obs_every: int = 4, half: float = 16.0) -> ToyRun:
    """Square room [-half, half]²: four walls observed as lines with endpoints (unknown association)."""
    rng = np.random.default_rng(seed)
    truth, controls = _drive(T, rng, True)
    lines = np.array([[half, 0.0], [half, np.pi / 2], [half, np.pi], [half, -np.pi / 2]])
    corners = np.array([[half, half], [-half, half], [-half, -half], [half, -half]])
    seg = [(corners[3], corners[0]), (corners[0], corners[1]), (corners[1], corners[2]),
           (corners[2], corners[3])]
    lm = LineModel()
    sr, sa = 0.03, np.deg2rad(0.5)
    R = np.diag([sr ** 2, sa ** 2])
    steps = []
    for t in range(T):
        if (t + 1) % obs_every == 0:
            p = truth[t + 1]
            z = lm.h(p, lines) + rng.normal(size=(4, 2)) * [sr, sa]
            c, s = np.cos(p[2]), np.sin(p[2])
            Rt = np.array([[c, s], [-s, c]])
            ends = np.stack([(np.array(e) - p[:2]) @ Rt.T for e in seg])     # (4, 2, 2) robot frame
            obs = LandmarkObservations(t * DT, z, np.tile(R, (4, 1, 1)),
                                       np.full(4, LandmarkKind.LINE, np.int8), np.full(4, -1), ends)
        else:
            obs = LandmarkObservations.empty(t * DT)
        steps.append((controls[t], obs))
    return ToyRun(truth, steps, lines)


def run_filter(f, run: ToyRun, P: int, seed: int = 0):
    """(estimates (T + 1, 3), final state, infos)."""
    rng = np.random.default_rng(seed)
    state = f.initial_state(P, run.truth[0])
    est = [f.estimate(state)]
    infos = []
    for u, obs in run.steps:
        state, info = f.step(state, u, obs, rng)
        est.append(f.estimate(state))
        infos.append(info)
    return np.array(est), state, infos


def ate(est: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est[:, :2] - truth[:, :2]) ** 2, axis=1))))
