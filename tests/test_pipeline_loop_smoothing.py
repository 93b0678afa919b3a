"""pipeline: the best particle's lineage through resampling, and the loop-smoothed path."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from stsoslam_offline.frontend.loop_closure import LoopEvent, smooth_path
from stsoslam_offline.pipeline import _trace_ancestry


def test_lineage_is_the_index_before_each_step():
    # 3 particles, 3 updates; at update 1 particle 0 descends from 2, at update 2 from 1
    poses = [np.arange(9, dtype=float).reshape(3, 3) + 100 * k for k in range(3)]
    parents = [None, np.array([2, 2, 0]), np.array([1, 0, 0])]
    path, lineage = _trace_ancestry(poses, parents, 0, with_lineage=True)
    # after update 2 the particle is 0; before its step it was 1; after update 1 it was 1,
    # before that step 2; after update 0 it was 2 (no resampling at 0)
    assert lineage.tolist() == [2, 2, 1]
    assert np.array_equal(path[2], poses[2][0]) and np.array_equal(path[1], poses[1][1])
    assert np.array_equal(path[0], poses[0][2])
    assert np.array_equal(_trace_ancestry(poses, parents, 0), path)


def test_smoothing_follows_the_lineage_only():
    """A correction of the lineage's particle bends the path; one of a sibling does not."""
    U = 6
    path = np.zeros((U, 3))
    path[:, 0] = np.arange(U, dtype=float)
    lineage = np.array([0, 0, 2, 2, 1, 1])
    stamps = np.arange(U, dtype=float)
    ev = LoopEvent(4, 1, path[3, :2].copy(), np.array([0.0, 0.3, 0.0]), 0.0)
    sib = dataclasses.replace(ev, particle=2)
    out = smooth_path(path, lineage, [ev, sib], stamps)
    assert np.allclose(out[:, 1], [0.0, 0.1, 0.2, 0.3, 0.0, 0.0])
    assert np.array_equal(smooth_path(path, lineage, [sib], stamps), path)
    assert math.isnan(ev.travelled_m)
