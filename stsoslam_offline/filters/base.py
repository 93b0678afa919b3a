"""The interface every estimator implements, so the pipeline and the benchmarks can swap them.

FastSLAM 1.0, FastSLAM 2.0, CDFastSLAM and STSOSLAM all follow it (ALGORITHM §1).
"""
from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.types import ControlInput, FilterState, LandmarkObservations, StepInfo


class SlamFilter(Protocol):
    """A Rao-Blackwellised particle filter step for all particles at once."""

    name: str

    def initial_state(self, num_particles: int, pose: NDArray[np.float64] | None = None) -> FilterState:
        """All particles at ``pose`` (default the origin), equal weights, no landmarks."""
        ...

    def step(self, state: FilterState, u: ControlInput, obs: LandmarkObservations,
             rng: np.random.Generator) -> tuple[FilterState, StepInfo]:
        """Move by ``u``, fold in ``obs`` (may be empty), resample if needed."""
        ...

    def estimate(self, state: FilterState) -> NDArray[np.float64]:
        """(3,) weighted mean pose, circular mean for theta."""
        ...
