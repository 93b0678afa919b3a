"""Odometry at scan stamps (stsoslam_offline.sync)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from stsoslam_offline.sync import PairingStats, SyncError, odometry_at, pair_scans_with_odometry
from stsoslam_offline.types import OdometryPose, Scan


def scan(t):
    return Scan(stamp=t, ranges=np.ones(3), angle_min=0.0, angle_increment=0.1, range_min=0.1, range_max=10.0)


def odo(t, x, y=0.0, th=0.0):
    return OdometryPose(t, np.array([x, y, th], float))


def test_interpolates_linearly_and_along_the_short_arc():
    ts = [0.0, 1.0, 2.0]
    poses = np.array([[0, 0, 3.0], [1, 2, -3.0], [3, 2, -3.0]])
    P, ok = odometry_at([0.5, 1.25], ts, poses)
    assert ok.all()
    np.testing.assert_allclose(P[0, :2], [0.5, 1.0])
    # 3.0 -> -3.0 is +0.283 rad across pi, not -6 rad: the midpoint is at +-pi
    assert abs(abs(P[0, 2]) - math.pi) < 1e-9
    np.testing.assert_allclose(P[1], [1.5, 2.0, -3.0])


def test_holds_end_poses_only_within_tolerance():
    ts = [10.0, 11.0]
    poses = np.array([[0, 0, 0], [1, 0, 0.0]])
    P, ok = odometry_at([9.6, 9.4, 11.0, 11.4, 11.6], ts, poses, hold_s=0.5)
    assert ok.tolist() == [True, False, True, True, False]
    np.testing.assert_allclose(P[0], [0, 0, 0])
    np.testing.assert_allclose(P[3], [1, 0, 0])
    assert np.isnan(P[1]).all() and np.isnan(P[4]).all()


def test_gap_limit():
    ts = [0.0, 10.0]
    poses = np.array([[0, 0, 0], [10, 0, 0.0]])
    P, ok = odometry_at([0.2, 5.0, 9.9], ts, poses, max_gap_s=2.0)
    assert ok.tolist() == [True, False, True]
    np.testing.assert_allclose(P[0], [0, 0, 0])      # held to the nearer end within hold_s
    np.testing.assert_allclose(P[2], [10, 0, 0])
    P, ok = odometry_at([5.0], ts, poses)              # no limit by default
    assert ok.all() and P[0, 0] == pytest.approx(5.0)


def test_streaming_drops_and_counts_scans_before_first_odometry():
    recs = [scan(0.0), scan(0.8), odo(1.0, 0), scan(1.5), odo(2.0, 1.0), scan(2.3), scan(2.9)]
    pairer = pair_scans_with_odometry(recs, hold_s=0.5)
    out = list(pairer)
    st_ = pairer.stats
    assert [s.stamp for s, _ in out] == [0.8, 1.5, 2.3]
    np.testing.assert_allclose(out[0][1], [0, 0, 0])
    np.testing.assert_allclose(out[1][1], [0.5, 0, 0])
    np.testing.assert_allclose(out[2][1], [1.0, 0, 0])
    assert (st_.before_first, st_.after_last, st_.held, st_.interpolated) == (1, 1, 2, 1)
    assert st_.dropped_stamps == [0.0, 2.9]


def test_streaming_buffer_is_bounded():
    """A long stretch of scans before any odometry must not pile up in memory."""
    def gen():
        for k in range(5000):
            yield scan(0.1 * k)
        yield odo(500.0, 0)
        yield scan(500.1)
    st_ = PairingStats()
    out = list(pair_scans_with_odometry(gen(), stats=st_))
    assert st_.max_pending <= 7              # hold_s = 0.5 s of 10 Hz scans (+ the new one)
    assert len(out) == 6 and st_.before_first == 4995 and st_.after_last == 0


def test_unordered_stream_is_an_error():
    with pytest.raises(SyncError, match='time-ordered'):
        list(pair_scans_with_odometry([odo(1.0, 0), scan(0.5)]))


@settings(max_examples=200, deadline=None)
@given(odo_t=st.lists(st.floats(0, 100), min_size=0, max_size=30),
       scan_t=st.lists(st.floats(-5, 105), min_size=0, max_size=30),
       gap=st.sampled_from([math.inf, 3.0]), seed=st.integers(0, 1000))
def test_streaming_equals_vectorised(odo_t, scan_t, gap, seed):
    rng = np.random.default_rng(seed)
    ts = np.sort(np.array(odo_t))
    poses = np.column_stack([rng.normal(size=(len(ts), 2)), rng.uniform(-math.pi, math.pi, len(ts))])
    recs = [odo(t, *p) for t, p in zip(ts, poses)] + [scan(t) for t in scan_t]
    recs.sort(key=lambda r: (r.stamp, isinstance(r, Scan)))     # odometry first at equal stamps
    P, ok = odometry_at(scan_t, ts, poses, max_gap_s=gap)
    want = {}
    for t, p, k in zip(scan_t, P, ok):
        if k:
            want.setdefault(t, p)
    got = list(pair_scans_with_odometry(recs, max_gap_s=gap))
    assert len(got) == int(ok.sum())
    for s, p in got:
        np.testing.assert_allclose(p[:2], want[s.stamp][:2], atol=1e-9)
        assert abs((p[2] - want[s.stamp][2] + math.pi) % (2 * math.pi) - math.pi) < 1e-9
