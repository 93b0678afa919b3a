"""Per-particle landmark storage helpers: copy-on-write, capacity growth, insertion, export.

``types.LandmarkSet`` holds (P, L, ...) arrays with a shared capacity L. A filter step that
changes landmarks first takes a private copy (``mutable_copy``), so states handed out earlier
never change; predict-only steps share the set untouched.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.models.observation import line_point
from stsoslam_offline.types import FilterState, LandmarkKind, LandmarkSet, MapLandmarks

F64 = NDArray[np.float64]


def mutable_copy(lm: LandmarkSet) -> LandmarkSet:
    """A deep copy whose arrays the caller may modify in place."""
    return LandmarkSet(lm.means.copy(), lm.covs.copy(), lm.active.copy(), lm.kind.copy(),
                       lm.ids.copy(), lm.seen.copy(), lm.missed.copy(), lm.extents.copy(),
                       None if lm.last_seen is None else lm.last_seen.copy(),
                       None if lm.odometer is None else lm.odometer.copy())


def grow(lm: LandmarkSet, capacity: int) -> LandmarkSet:
    """The set with at least ``capacity`` slots (doubling); existing slots keep their index."""
    L = lm.capacity
    if capacity <= L:
        return lm
    new_L = max(L, 1)
    while new_L < capacity:
        new_L *= 2
    P = lm.means.shape[0]
    out = LandmarkSet.empty(P, new_L)
    for name in ('means', 'covs', 'active', 'kind', 'ids', 'seen', 'missed', 'extents'):
        getattr(out, name)[:, :L] = getattr(lm, name)
    if lm.last_seen is None or lm.odometer is None:
        return dataclasses.replace(out, last_seen=None, odometer=None)
    out.last_seen[:, :L] = lm.last_seen
    out.odometer[:] = lm.odometer
    return out


def ensure_free(lm: LandmarkSet, num_new: int) -> LandmarkSet:
    """Grow so that every particle has at least ``num_new`` free slots."""
    used = int(lm.active.sum(axis=1).max()) if lm.active.size else 0
    return grow(lm, used + num_new)


def allocate_slots(active: NDArray[np.bool_], new_mask: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Distinct free slots for the new landmarks of each particle.

    Args:
        active: (P, L) occupied slots.
        new_mask: (P, M) observations that create a landmark in each particle.
    Returns:
        (P, M) slot index per new observation (0 where ``new_mask`` is False). The caller must
        have ensured enough free slots (``ensure_free``).
    """
    order = np.argsort(active, axis=1, kind='stable')            # free slots first, in order
    rank = np.cumsum(new_mask, axis=1) - 1
    rank = np.where(new_mask, rank, 0)
    return np.take_along_axis(order, rank, axis=1)


def line_segments(means: F64, extents: F64) -> F64:
    """(..., 2, 2) world segment ends of lines from their (ρ, α) and extents [t_min, t_max]."""
    return np.stack((line_point(means, extents[..., 0]), line_point(means, extents[..., 1])), axis=-2)


def best_particle_landmarks(state: FilterState) -> MapLandmarks:
    """The highest-weight particle's active landmarks, lines with ρ ≥ 0 and segments from extents.

    Lines are stored internally on either branch of the double cover (ρ, α) ≡ (−ρ, α + π)
    (observation.py); here they are normalised to ρ ≥ 0, flipping the extent coordinates.
    """
    lm = state.landmarks
    b = int(np.argmax(state.log_weights))
    sel = np.flatnonzero(lm.active[b])
    kind = lm.kind[b, sel].copy()
    means = lm.means[b, sel].copy()
    covs = lm.covs[b, sel].copy()
    ext = lm.extents[b, sel].copy()
    flip = (kind == LandmarkKind.LINE) & (means[:, 0] < 0)
    if flip.any():
        means[flip, 0] = -means[flip, 0]
        means[flip, 1] = (means[flip, 1] + 2 * np.pi) % (2 * np.pi) - np.pi  # α + π, wrapped
        covs[flip, 0, 1] = -covs[flip, 0, 1]
        covs[flip, 1, 0] = -covs[flip, 1, 0]
        ext[flip] = -ext[flip][:, ::-1]
    is_line = kind == LandmarkKind.LINE
    segments = np.full((sel.size, 2, 2), np.nan)
    if is_line.any():
        segments[is_line] = line_segments(means[is_line], ext[is_line])
    ids = lm.ids[b, sel]
    ids = np.where(ids >= 0, ids, sel).astype(np.int64)
    return MapLandmarks(kind=kind, means=means, covs=covs, seen=lm.seen[b, sel].copy(),
                        segments=segments, ids=ids)
