"""Flat per-scan / per-update storage for run_slam: same content, a fraction of the memory."""
from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from stsoslam_offline.pipeline import _trace_ancestry
from stsoslam_offline.trajectory_store import GrowableArray, SlamTrace


def test_growable_array_appends_extends_and_grows():
    g = GrowableArray((3,), capacity=2)
    rows = np.arange(30.0).reshape(10, 3)
    for r in rows[:7]:
        g.append(r)
    g.extend(rows[7:])
    assert len(g) == 10 and g.nbytes >= 10 * 24
    np.testing.assert_array_equal(g.view(), rows)
    c = g.to_array()
    c[0, 0] = -1.0
    assert g[0, 0] == 0.0                         # to_array copies
    s = GrowableArray((), np.int64)
    for k in range(5000):
        s.append(k)
    np.testing.assert_array_equal(s.view(), np.arange(5000))
    assert s.nbytes <= 2 * 5000 * 8 + 1024 * 8


def test_trace_ancestry_matches_the_pipeline(rng):
    p, u = 7, 60
    trace = SlamTrace(p)
    poses, parents = [], []
    for k in range(u):
        ps = rng.normal(size=(p, 3))
        par = None if k % 3 else rng.integers(0, p, p)
        poses.append(ps)
        parents.append(par)
        trace.add_update(float(k), np.zeros(3), ps.mean(axis=0), ps, par, 3.0, 1.0, 0.1, False)
    for last in range(p):
        want, want_lin = _trace_ancestry(poses, parents, last, with_lineage=True)
        got, got_lin = trace.trace_ancestry(last)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got_lin, want_lin)
    np.testing.assert_array_equal(trace.upd_resampled.view(), [par is not None for par in parents])


def test_per_scan_columns_and_update_index():
    trace = SlamTrace(3)
    for i in range(10):
        trace.add_scan(0.1 * i, [i, 0.0, 0.0], [i, 1.0, 0.0])
        if i % 4 == 0:
            trace.add_update(0.1 * i, [i, 0, 0], [i, 0, 0], np.zeros((3, 3)), None, 3.0, 1.0, 0.0,
                             i == 8)
        trace.close_scan()
    np.testing.assert_array_equal(trace.scan_update.view(), [0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    assert trace.num_scans == 10 and trace.num_updates == 3
    np.testing.assert_array_equal(trace.degenerate.view(), [False, False, True])
    np.testing.assert_allclose(trace.raw_odom.view()[:, 1], 1.0)


@pytest.mark.parametrize('n', [20_000])
def test_memory_is_a_fraction_of_lists_of_arrays(n):
    """What run_slam kept per scan as lists (stamp, two (3,) arrays, update index) against
    the flat columns, measured with tracemalloc."""
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    stamps, odom, raw, upd = [], [], [], []
    for i in range(n):
        stamps.append(float(i))
        odom.append(np.array([i, 0.0, 0.0]))
        raw.append(np.array([i, 0.0, 0.0]))
        upd.append(i // 4)
    lists = tracemalloc.get_traced_memory()[0] - base
    del stamps, odom, raw, upd
    base = tracemalloc.get_traced_memory()[0]
    trace = SlamTrace(5)
    for i in range(n):
        trace.add_scan(float(i), (i, 0.0, 0.0), (i, 0.0, 0.0))
        trace.close_scan()
    flat = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert flat < lists / 2.5, (flat, lists)
    assert flat <= 2 * 64 * n + 100_000                # 64 bytes per scan, doubling slack
