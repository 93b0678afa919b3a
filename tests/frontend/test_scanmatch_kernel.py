"""ICP's compiled correspondence loop (``_grid_correspond_kernel``) against its numpy reference
(``_grid_correspond_numpy``): the same rows bit for bit, on ray-cast scans, degenerate cases and
real Intel scans; whole registrations give the same IcpResult either way."""
from __future__ import annotations

import math

import numpy as np
import pytest

from frontend_scenes import raycast, room
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.frontend import scanmatch as sm
from stsoslam_offline.frontend.scanmatch import (GridMap, IcpOdometry, icp_point_to_line,
                                                 scan_normals, scan_points)
from stsoslam_offline.geometry import transform_points
from stsoslam_offline.types import Scan

WALLS = np.concatenate((room(10.0, 7.0), [[[4.0, 3.0], [5.0, 3.0]], [[5.0, 3.0], [5.0, 4.0]],
                                          [[5.0, 4.0], [4.0, 4.0]], [[4.0, 4.0], [4.0, 3.0]]]))
W_RES = 1.0 / 0.03 ** 2


def _map(pose, oriented=False, cell=0.1):
    scan = raycast(WALLS, pose)
    pts = scan_points(scan, 30.0)
    nrm, good = scan_normals(pts, viewpoint=(0.0, 0.0) if oriented else None)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    m = GridMap(8, cell, oriented=oriented)
    m.add(transform_points(pose, pts[good]), nrm[good] @ np.array([[c, s], [-s, c]]))
    return m


def _both(src, m, pose, gate, sensor=(0.0, 0.0)):
    """(A, Aw) from the numpy reference and from the kernel, for one iteration at ``pose``."""
    x, y, t = (float(v) for v in pose)
    c, s = math.cos(t), math.sin(t)
    rot = src @ np.array([[c, s], [-s, c]])
    xy = np.array([x, y])
    reach = m.cell * 1.5
    inv = 1.0 / m.cell
    A0, Aw0 = sm._grid_correspond_numpy(rot, xy, m.table, m._grid, m._origin, m._shape, inv, gate,
                                        reach, m.oriented, c, s, sensor, W_RES)
    K = src.shape[0]
    A_buf, Aw_buf = np.full((K, 4), np.nan), np.full((K, 3), np.nan)
    n = sm._grid_correspond_kernel(rot, x, y, m.table, m._grid, m._origin[0], m._origin[1],
                                   m._shape[0], m._shape[1], inv, gate, gate + reach, m.oriented,
                                   x + c * sensor[0] - s * sensor[1],
                                   y + s * sensor[0] + c * sensor[1], W_RES, W_RES * sm._HUBER_M,
                                   A_buf, Aw_buf)
    return (A0, Aw0), (A_buf[:n], Aw_buf[:n])


def _assert_same_bits(a, b):
    assert a.shape == b.shape
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize('oriented', [False, True])
def test_kernel_rows_equal_numpy_on_random_poses(rng, oriented):
    m = _map(np.array([2.0, 2.0, 0.3]), oriented=oriented)
    for _ in range(40):
        true = np.array([rng.uniform(1.5, 2.5), rng.uniform(1.5, 2.5), rng.uniform(0.0, 0.6)])
        src = scan_points(raycast(WALLS, true), 30.0)
        guess = true + rng.normal(0.0, [0.15, 0.15, 0.08])
        for gate in (0.5, 0.3, 1.0 / 6.0):
            ref, ker = _both(src, m, guess, gate, sensor=tuple(rng.normal(0, 0.2, 2)))
            assert ref[0].shape[0] > 0
            _assert_same_bits(ref[0], ker[0])
            _assert_same_bits(ref[1], ker[1])


def test_kernel_degenerate_cases(rng):
    m = _map(np.array([2.0, 2.0, 0.0]))
    # every point far outside the map (clamped to border cells holding the sentinel or far
    # elements): no inliers in both
    far = rng.uniform(100.0, 200.0, (50, 2))
    ref, ker = _both(far, m, np.zeros(3), 0.5)
    assert ref[0].shape[0] == 0 and ker[0].shape[0] == 0
    # one point exactly on a map element (r = 0: the Huber weight's floor |r| >= 1e-12), and
    # points at the element's centroid from the far negative side of the grid
    on = m.points[:5].copy()
    ref, ker = _both(on, m, np.zeros(3), 0.5)
    assert ref[0].shape[0] == 5
    _assert_same_bits(ref[0], ker[0])
    _assert_same_bits(ref[1], ker[1])
    assert np.all(ref[1][:, :2] == ref[0][:, :2] * W_RES)     # the weight is capped at w_res
    # no point at all
    ref, ker = _both(np.zeros((0, 2)), m, np.zeros(3), 0.5)
    assert ref[0].shape == ker[0].shape == (0, 4)


class _OneElementMap:
    """Every cell of a 40 x 40 grid of 0.1 m holds the same element (n = +y at ``e``), so the
    distance gate, not the cell lookup, decides (a GridMap's 3 x 3 dilation never reaches the
    default gates' distance limit)."""

    def __init__(self, e):
        self.cell = 0.1
        self.oriented = False
        self.table = np.array([[e[0], e[1], 0.0, 1.0], [sm._SENTINEL_M, sm._SENTINEL_M, 0.0, 0.0]])
        self._grid = np.zeros(40 * 40, np.int64)
        self._origin = np.array([e[0] - 2.0, e[1] - 2.0])
        self._shape = (40, 40)

    @staticmethod
    def line(x0):
        return np.column_stack((np.linspace(x0, x0 + 1.0, 21), np.zeros(21)))


def test_kernel_distance_gate_at_its_boundary(rng):
    # points around the element at distances within a few ulp of gate + reach, within 14 deg of
    # the wall (|r| under the gate): the kernel's squared-distance shortcut must decide as
    # hypot does in the reference (a plain d^2 <= (gate + reach)^2 would not)
    e = np.array([1.0, 0.5])
    m = _OneElementMap(e)
    gate = 0.05
    lim = gate + m.cell * 1.5
    phi = rng.uniform(-0.24, 0.24, 4000) + np.where(rng.random(4000) < 0.5, 0.0, np.pi)
    dist = lim * (1.0 + rng.integers(-8, 9, 4000) * 2.0 ** -53)
    src = e + dist[:, None] * np.column_stack((np.cos(phi), np.sin(phi)))
    ref, ker = _both(src, m, np.zeros(3), gate)
    dq = e - src
    d = np.hypot(dq[:, 0], dq[:, 1])
    assert 0 < ref[0].shape[0] < src.shape[0]
    # the sample straddles the boundary where rounding decides: squared and hypot disagree
    assert np.any((d <= lim) != ((dq[:, 0] ** 2 + dq[:, 1] ** 2) <= lim * lim))
    _assert_same_bits(ref[0], ker[0])
    _assert_same_bits(ref[1], ker[1])


@pytest.mark.parametrize('oriented', [False, True])
def test_registration_identical_with_either_kernel(rng, oriented):
    m = _map(np.array([2.0, 2.0, 0.3]), oriented=oriented)
    for _ in range(15):
        true = np.array([rng.uniform(1.5, 2.5), rng.uniform(1.5, 2.5), rng.uniform(0.0, 0.6)])
        src = scan_points(raycast(WALLS, true), 30.0)
        guess = true + rng.normal(0.0, [0.1, 0.1, 0.05])
        a = icp_point_to_line(src, m, guess, kernel='numpy')
        b = icp_point_to_line(src, m, guess, kernel='numba')
        assert a.pose.tobytes() == b.pose.tobytes()
        assert (a.inliers, a.iterations, a.converged, a.weak_directions) == \
               (b.inliers, b.iterations, b.converged, b.weak_directions)
        assert np.array_equal(a.rmse_m, b.rmse_m, equal_nan=True)
        assert a.information.tobytes() == b.information.tobytes()
        assert np.linalg.norm(b.pose[:2] - true[:2]) < 0.02   # and it still registers


def _grids(frames, monkeypatch):
    out = {}
    for kernel in ('numpy', 'numba'):
        monkeypatch.setattr(sm, 'ICP_KERNEL', kernel)
        m = GridMap(3, 0.1)
        got = []
        for pts, nrm in frames:
            m.add(pts, nrm)
            got.append((m._grid.copy(), m.table.copy(), m._shape))
        out[kernel] = got
    return out


def test_dilation_kernel_equals_numpy(rng, monkeypatch):
    # ray-cast keyframes of the room, then a grid of points whose element centroids sit exactly
    # between cell centres (equal distances: the tie rule decides)
    frames = []
    for _ in range(5):
        pose = np.array([rng.uniform(1.5, 2.5), rng.uniform(1.5, 2.5), rng.uniform(-1, 1)])
        pts = scan_points(raycast(WALLS, pose), 30.0)
        nrm, good = scan_normals(pts)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        frames.append((transform_points(pose, pts[good]), nrm[good] @ np.array([[c, s], [-s, c]])))
    out = _grids(frames, monkeypatch)
    # a sparse extent (two short walls 50 m apart, 20 m across: more grid cells than 64 per
    # point), where the kernel hands over to np.unique's sort
    far = np.vstack((_OneElementMap.line(0.0), _OneElementMap.line(50.0) + [0.0, 20.0]))
    sparse = {}
    for kernel in ('numpy', 'numba'):
        monkeypatch.setattr(sm, 'ICP_KERNEL', kernel)
        m = GridMap(1, 0.1)
        m.add(far, np.tile([0.0, 1.0], (far.shape[0], 1)))
        assert m._shape[0] * m._shape[1] > 64 * far.shape[0]
        sparse[kernel] = (m._grid.tobytes(), m.table.tobytes(), m._origin.tobytes())
    assert sparse['numpy'] == sparse['numba']
    # exact ties (dyadic coordinates, 0.125 m cells): the cell between two elements two cells
    # apart is exactly as far from both and goes to the first element
    tie = np.array([(0.0, 0.5), (1.0625 - 0.09375, 0.5), (1.0625 + 0.09375, 0.5)])
    tie_out = {}
    for kernel in ('numpy', 'numba'):
        monkeypatch.setattr(sm, 'ICP_KERNEL', kernel)
        m = GridMap(3, 0.125)
        m.add(tie, np.tile([0.0, 1.0], (3, 1)))
        tie_out[kernel] = m._grid.copy()
        H, W = m._shape
        mid = int(np.floor((1.0625 - m._origin[0]) / 0.125)) * W + 2       # the cell between
        assert m._grid[mid] == 1
    assert tie_out['numpy'].tobytes() == tie_out['numba'].tobytes()
    for (g0, t0, s0), (g1, t1, s1) in zip(out['numpy'], out['numba']):
        assert s0 == s1
        assert g0.tobytes() == g1.tobytes()
        assert t0.tobytes() == t1.tobytes()
    assert (out['numpy'][-1][0] >= 0).sum() > 0


@pytest.mark.parametrize('range_max,sensor', [(30.0, (0.0, 0.0, 0.0)), (8.0, (0.2, -0.1, 0.05)),
                                                (60.0, (-0.0, 0.0, 0.0))])
def test_points_kernel_equals_numpy(rng, monkeypatch, range_max, sensor):
    # NaN, +-inf, below range_min, exactly range_min / range_max / max_range_m (30 m): the
    # kernel keeps the same returns and computes the same points bit for bit
    r = rng.uniform(0.0, 40.0, 361)
    r[::17] = np.nan
    r[1::19] = np.inf
    r[2::23] = -np.inf
    r[3::29] = 0.02
    r[4::31] = 0.1
    r[5::37] = range_max
    r[6::41] = 30.0
    r[7::43] = np.nextafter(30.0, 40.0)
    scan = Scan(0.0, r, -np.pi / 2, np.pi / 360, 0.1, range_max, np.array(sensor))
    out = {}
    for kernel in ('numpy', 'numba'):
        monkeypatch.setattr(sm, 'ICP_KERNEL', kernel)
        icp = IcpOdometry(FrontendConfig())
        out[kernel] = icp._points(scan)
    assert out['numpy'].shape == out['numba'].shape and out['numpy'].shape[0] > 30
    assert out['numpy'].tobytes() == out['numba'].tobytes()
    assert out['numba'].flags.c_contiguous


def test_unknown_kernel_is_refused():
    m = _map(np.array([2.0, 2.0, 0.0]))
    with pytest.raises(ValueError, match='numba'):
        icp_point_to_line(m.points[:10], m, np.zeros(3), kernel='fortran')


@pytest.mark.realdata
def test_intel_icp_odometry_identical_with_either_kernel(shared_data, monkeypatch):
    from conftest import intel_head
    scans, _stamps, odo, ok = intel_head(shared_data, 600)
    out = {}
    for kernel in ('numpy', 'numba'):
        monkeypatch.setattr(sm, 'ICP_KERNEL', kernel)
        icp = IcpOdometry(FrontendConfig())
        poses = np.array([icp.update(s, p) for s, p, g in zip(scans, odo, ok) if g])
        out[kernel] = (poses, icp.stats.as_dict(), icp.map._grid.copy(), icp.map.table.copy())
    assert out['numpy'][1]['matched'] > 500
    assert out['numpy'][0].tobytes() == out['numba'][0].tobytes()
    assert out['numpy'][1] == out['numba'][1]
    assert out['numpy'][2].tobytes() == out['numba'][2].tobytes()     # the last local map
    assert out['numpy'][3].tobytes() == out['numba'][3].tobytes()
