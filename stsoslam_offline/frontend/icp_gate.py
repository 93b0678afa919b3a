"""A local-map quality gate for ICP odometry (``frontend.icp_gate``, on by default).

Scan-to-local-map ICP (``frontend.scanmatch.IcpOdometry``) corrects the odometry guess of each
scan. On Intel most large rotation corrections are right: the raw odometry interpolated at a burst
of late scan stamps jumps by up to ~19 deg and comes back, and ICP undoes the jump. But when the
local map has gone stale (keyframes are only added after a good fit, so a map that fits poorly
stays poor), single matches can turn the path by 10-13 deg that nothing turns back (Intel,
t = 2,646 s: benchmarks/intel/FINDINGS.md). The fit quality of the recent matches tells the two
cases apart: while the median RMS point-to-line residual of the last ``icp_gate_window`` matches
is above ``icp_gate_rmse_m``, the map is "unhealthy" and a match that turns the odometry guess by
more than ``icp_gate_max_turn_deg`` is refused; the scan keeps the odometry increment.

The decision is a pure function (``gate_refuses``); ``IcpGate`` only keeps the recent residuals.

Measured (benchmarks/intel_acceptance, one code snapshot, defaults otherwise): ICP odometry alone
over Intel refuses 2 of 13,631 matches, both at t = 2,646.1 s (the +10.2 deg turn and the next
scan's), and the ICP-minus-odometry turn over 2,643-2,652 s goes from +30.8 to +1.3 deg. The full
default run: relations error 0.1643 -> 0.1526 m (seed 0) and 0.2064 -> 0.1942 m (seed 1), all
of it on the 49 relations ending after t = 2,645 s (mean 2.38 -> 1.67 m, 15.8 -> 2.6 deg on seed
0); the simulated office and mine refuse nothing (identical ICP poses). Cost: a median of 10
floats per match (ICP over Intel 8.0 vs 8.1 s CPU).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from stsoslam_offline.geometry import wrap_angle


def map_unhealthy(recent_rmse_m: ArrayLike, window: int, rmse_threshold_m: float) -> bool:
    """Whether the local map fits poorly: median of the last ``window`` residuals above threshold.

    Args:
        recent_rmse_m: (N,) RMS point-to-line residuals [m] of the previous matches, oldest first
            (NaN entries are ignored).
        window: number of most recent matches the median is taken over; with fewer finite
            residuals than ``window`` the map counts as healthy (not enough evidence).
        rmse_threshold_m: median residual above which the map is unhealthy [m].
    Returns:
        True when the map is unhealthy.
    """
    r = np.asarray(recent_rmse_m, float)[-window:]
    r = r[np.isfinite(r)]
    if r.shape[0] < window:
        return False
    return bool(np.median(r) > rmse_threshold_m)


def gate_refuses(recent_rmse_m: ArrayLike, correction_rad: float, window: int,
                 rmse_threshold_m: float, max_turn_deg: float) -> bool:
    """Whether a match's rotation correction is refused by the gate.

    Args:
        recent_rmse_m: (N,) residuals [m] of the previous matches, oldest first.
        correction_rad: rotation of the match relative to the odometry guess [rad] (any branch;
            wrapped here).
        window, rmse_threshold_m: see ``map_unhealthy``.
        max_turn_deg: largest rotation correction accepted while the map is unhealthy [deg].
    Returns:
        True when the map is unhealthy and |wrap(correction)| exceeds ``max_turn_deg``.
    """
    c = abs(float(wrap_angle(correction_rad)))
    if c <= math.radians(max_turn_deg):
        return False
    return map_unhealthy(recent_rmse_m, window, rmse_threshold_m)


@dataclass
class IcpGate:
    """Recent match residuals and the gate's counters.

    ``admit(rmse_m, correction_rad)`` decides on one match (True: keep it) and then records its
    residual, so that the decision only uses the matches before it.
    """
    window: int = 10
    rmse_threshold_m: float = 0.04
    max_turn_deg: float = 5.0
    refused: int = 0
    refused_stamps: list = field(default_factory=list)
    _recent: deque = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._recent = deque(maxlen=self.window)     # the residuals the next decision sees

    def admit(self, rmse_m: float, correction_rad: float, stamp: float = math.nan) -> bool:
        """Keep (True) or refuse (False) a match; ``stamp`` [s] is recorded for refused ones."""
        refuse = gate_refuses(self._recent, correction_rad, self.window, self.rmse_threshold_m,
                              self.max_turn_deg)
        self._recent.append(float(rmse_m))
        if refuse:
            self.refused += 1
            self.refused_stamps.append(float(stamp))
        return not refuse

    def as_dict(self) -> dict:
        """Counters for run.json."""
        return {'refused': self.refused, 'refused_stamps': list(self.refused_stamps)}
