"""The compiled association and life-cycle kernels (``filter.kernels = 'numba'``) give exactly
the numpy reference's results: association codes, d², drift bookkeeping, missed counters and
pruning — on random scenes with ties and NaN scores, empty maps, full capacity, both landmark
kinds, the drift gate on and off, and on the first steps of the real Intel log."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stsoslam_offline.config import FilterConfig
from stsoslam_offline.filters import association_kernels as ak
from stsoslam_offline.filters import make_filter
from stsoslam_offline.filters.association import (IGNORE, NEW, associate_unknown,
                                                  greedy_assign_candidates)
from stsoslam_offline.filters.landmarks import mutable_copy
from stsoslam_offline.models.motion import OdometryModel
from stsoslam_offline.models.observation import LineModel, RangeBearingModel
from stsoslam_offline.types import LandmarkKind, LandmarkObservations, LandmarkSet

from .assoc_cases import random_candidate_tables
from .test_association_fast import _scene

MODELS = {LandmarkKind.LINE: LineModel(), LandmarkKind.POINT: RangeBearingModel()}


def _U(rng, filt, P):
    if filt.sqrt_form:
        return np.tril(rng.normal(0, 0.05, (P, 3, 3)))
    A = rng.normal(0, 0.05, (P, 3, 3))
    return A @ np.swapaxes(A, -1, -2)


def _both(xbar, U, lm, obs, filt, K=3, **kw):
    """(assoc, d2, lm after) of the numpy and the numba association on copies of ``lm``."""
    out = []
    for kernels in ('numpy', 'numba'):
        lmc = mutable_copy(lm)
        a, d2 = associate_unknown(xbar, U, lmc, obs, MODELS, filt._innovation, 4.0, 25.0, K, 1.0,
                                  3.0, kernels=kernels, **kw)
        out.append((a, d2, lmc))
    return out


def _assert_same(ref, new):
    (a0, d0, l0), (a1, d1, l1) = ref, new
    np.testing.assert_array_equal(a1, a0)
    assert a1.dtype == a0.dtype
    # the same arithmetic in the same order: bitwise equal here (libm's atan2 / hypot in both);
    # allow the last bits where numpy's SIMD maths differs from libm (other CPUs)
    np.testing.assert_array_equal(np.isinf(d1), np.isinf(d0))
    np.testing.assert_allclose(d1, d0, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(l1.last_seen, l0.last_seen)
    np.testing.assert_array_equal(l1.odometer, l0.odometer)


def _drifted(lm, rng):
    """``lm`` with odometer and last-seen stamps as after some travel (some slots fresh)."""
    lm.odometer[:, 0] = rng.uniform(5, 50, lm.odometer.shape[0])
    lm.odometer[:, 1:] = rng.normal(0, 0.3, (lm.odometer.shape[0], 2))
    last = lm.odometer[:, :1] - rng.uniform(0, 40, lm.last_seen.shape)
    lm.last_seen[:] = np.where(rng.random(lm.last_seen.shape) < 0.2, np.nan, last)
    return lm


@pytest.mark.parametrize('algorithm', ['stsoslam', 'fastslam2'])
def test_numba_association_equals_numpy_random_scenes(algorithm):
    rng = np.random.default_rng(11)
    filt = make_filter(FilterConfig(algorithm=algorithm, num_particles=12), OdometryModel())
    n_assoc = n_new = 0
    for trial in range(8):
        xbar, lm, obs = _scene(rng)
        U = _U(rng, filt, 12)
        for K in (1, 3, 5):
            for kw in ({}, {'ambiguity_margin': 2.0},
                       {'drift_m_per_m': 0.01, 'drift_rad_per_m': 0.002, 'drift_max_m': 0.5,
                        'drift_max_rad': 0.05}):
                lm_in = _drifted(mutable_copy(lm), rng) if 'drift_m_per_m' in kw else lm
                ref, new = _both(xbar, U, lm_in, obs, filt, K, **kw)
                _assert_same(ref, new)
                n_assoc += int((ref[0] >= 0).sum())
                n_new += int((ref[0] == NEW).sum())
                if 'drift_m_per_m' in kw:       # the drift gate did its bookkeeping
                    assert not np.array_equal(ref[2].odometer, lm_in.odometer)
    assert n_assoc > 100 and n_new > 10        # the comparison covers associations and new ones


def test_numba_association_ties_and_nan_scores():
    # every landmark duplicated in several slots (exact ties of the pre-selection score and of
    # d²), one active slot with a NaN mean (numpy's argmin takes NaN first: it uses a place)
    rng = np.random.default_rng(5)
    filt = make_filter(FilterConfig(num_particles=6), OdometryModel())
    for trial in range(6):
        xbar, lm, obs = _scene(rng, P=6, L=48, n_lines=8, n_pts=4)
        for p in range(6):
            act = np.flatnonzero(lm.active[p])
            free = np.flatnonzero(~lm.active[p])[: act.size]
            dup = act[: free.size]
            for name in ('means', 'covs', 'kind', 'extents'):
                getattr(lm, name)[p, free] = getattr(lm, name)[p, dup]
            lm.active[p, free] = True
        xbar[:] = xbar[0]                       # identical particles: identical rows as well
        lm.means[2, np.flatnonzero(lm.active[2])[3]] = np.nan
        U = _U(rng, filt, 6)
        for K in (1, 2, 3, 6):
            ref, new = _both(xbar, U, lm, obs, filt, K)
            _assert_same(ref, new)
    assert (ref[0] >= 0).any()


def test_numba_association_empty_map_other_kind_and_full_capacity():
    filt = make_filter(FilterConfig(num_particles=3), OdometryModel())
    rng = np.random.default_rng(2)
    _, _, obs = _scene(rng, P=3)
    U = _U(rng, filt, 3)
    # empty map: every observation is new
    lm = LandmarkSet.empty(3, 8)
    ref, new = _both(np.zeros((3, 3)), U, lm, obs, filt)
    _assert_same(ref, new)
    assert (new[0] == NEW).all()
    # only lines in the map: the points are new
    xbar, lm, obs = _scene(rng, P=3, L=48)
    lm.active[lm.kind != LandmarkKind.LINE] = False
    ref, new = _both(xbar, U, lm, obs, filt)
    _assert_same(ref, new)
    pts = obs.kind == LandmarkKind.POINT
    assert (new[0][:, pts] == NEW).all() and (new[0][:, ~pts] >= 0).any()
    # full capacity: every slot active, K ≥ C (all columns are candidates)
    xbar, lm, obs = _scene(rng, P=3, L=44, n_lines=30, n_pts=14)
    lm.active[:] = True
    lm.means[~np.isfinite(lm.means)] = 0.0
    for K in (3, 44):
        ref, new = _both(xbar, U, lm, obs, filt, K)
        _assert_same(ref, new)
    # no observations
    none = LandmarkObservations(0.0, np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0, np.int8),
                                np.zeros(0, np.int64), np.zeros((0, 2, 2)))
    a, _ = associate_unknown(xbar, U, lm, none, MODELS, filt._innovation, 4.0, 25.0,
                             kernels='numba')
    assert a.shape == (3, 0)


def test_greedy_kernel_equals_numpy_with_ties_nan_and_margin():
    rng = np.random.default_rng(3)
    for _ in range(200):
        P, M, L = 4, int(rng.integers(1, 7)), int(rng.integers(1, 9))
        K = int(rng.integers(1, L + 1))
        slots, d2c, _ = random_candidate_tables(rng, P, M, L, K,
                                                [0.5, 1.0, 1.0, 2.0, 3.9, 10.0, 30.0, np.nan])
        for margin in (0.0, 0.6, 3.0):
            ref = greedy_assign_candidates(slots, d2c, 4.0, 25.0, min(M, L), margin)
            new = ak.greedy(slots.astype(np.int64), d2c, 4.0, 25.0, min(M, L), margin)
            np.testing.assert_array_equal(new, ref)
    assert set(np.unique(ref)) & {NEW, IGNORE}


def _life_cycle_both(filt_np, filt_nb, lm, poses, has, slot):
    out = []
    for f in (filt_np, filt_nb):
        lmc = mutable_copy(lm)
        f._life_cycle(lmc, poses, has, slot)
        out.append(lmc)
    return out


@pytest.mark.parametrize('fov_deg, prune_confirmed', [(180.0, False), (360.0, True), (90.0, True)])
def test_numba_life_cycle_equals_numpy(fov_deg, prune_confirmed):
    rng = np.random.default_rng(int(fov_deg))
    cfg = FilterConfig(num_particles=12, sensor_max_range_m=8.0, sensor_fov_deg=fov_deg,
                       landmark_prune_confirmed=prune_confirmed)
    f_np = make_filter(cfg, OdometryModel())
    f_nb = make_filter(dataclasses.replace(cfg, kernels='numba'), OdometryModel())
    n_miss = n_pruned = 0
    for trial in range(10):
        xbar, lm, obs = _scene(rng)
        lm.seen[:] = rng.integers(0, 4, lm.seen.shape)
        lm.missed[:] = rng.integers(0, 8, lm.missed.shape)
        lm.active[:, -3:] = False                          # C < L: the slots after the last used
        a, _ = associate_unknown(xbar, _U(rng, f_np, 12), lm, obs, MODELS, f_np._innovation,
                                 4.0, 25.0)
        has = a >= 0
        slot = np.where(has, a, 0)
        ref, new = _life_cycle_both(f_np, f_nb, lm, xbar, has, slot)
        for name in ('missed', 'active', 'seen', 'means'):
            np.testing.assert_array_equal(getattr(new, name), getattr(ref, name))
        n_miss += int((ref.missed != lm.missed).sum())
        n_pruned += int((ref.active != lm.active).sum())
    assert n_miss > 20 and n_pruned > 5              # counters moved and slots were pruned


# ---------------------------------------------------------------- real data: Intel's first steps

N_SCANS = 260


@pytest.mark.realdata
def test_numba_association_and_life_cycle_equal_numpy_on_intel(shared_data, monkeypatch):
    """Step the default filter over the first Intel scans; at every step the numba association
    (and life cycle) is run beside the numpy one on the same inputs and must agree exactly."""
    from conftest import intel_head

    import stsoslam_offline.filters.framework as fw
    from stsoslam_offline.config import FrontendConfig
    from stsoslam_offline.frontend.extract import extract_observations_batch
    from stsoslam_offline.geometry import between
    from stsoslam_offline.types import ControlInput

    scans, stamps, odo, ok = intel_head(shared_data, N_SCANS)
    keep = np.flatnonzero(ok)
    obs_all = extract_observations_batch([scans[k] for k in keep], FrontendConfig())
    cfg = FilterConfig(num_particles=20, sensor_max_range_m=30.0, sensor_fov_deg=180.0)
    filt = make_filter(cfg, OdometryModel())
    f_nb = make_filter(dataclasses.replace(cfg, kernels='numba'), OdometryModel())
    real = fw.associate_unknown
    calls = {'assoc': 0, 'pairs': 0, 'life': 0}

    def checked(xbar, U, lm, obs, *a, **kw):
        kw = dict(kw, return_d2=True)
        lm_nb = mutable_copy(lm)
        ref = real(xbar, U, lm, obs, *a, **kw)
        new = real(xbar, U, lm_nb, obs, *a, **dict(kw, kernels='numba'))
        np.testing.assert_array_equal(new[0], ref[0])
        np.testing.assert_array_equal(np.isinf(new[1]), np.isinf(ref[1]))
        np.testing.assert_allclose(new[1], ref[1], rtol=1e-12, atol=0)
        calls['assoc'] += 1
        calls['pairs'] += int((ref[0] >= 0).sum())
        return ref

    life = filt._life_cycle

    def checked_life(lm, poses, has, slot):
        lm_nb = mutable_copy(lm)
        f_nb._line_trig = filt._line_trig
        f_nb._life_cycle(lm_nb, poses, has, slot)
        life(lm, poses, has, slot)
        np.testing.assert_array_equal(lm_nb.missed, lm.missed)
        np.testing.assert_array_equal(lm_nb.active, lm.active)
        calls['life'] += 1

    monkeypatch.setattr(fw, 'associate_unknown', checked)
    monkeypatch.setattr(filt, '_life_cycle', checked_life)
    rng = np.random.default_rng(0)
    state = filt.initial_state(cfg.num_particles)
    for k in range(1, len(keep)):
        u = ControlInput(between(odo[k - 1], odo[k]), float(stamps[keep[k]] - stamps[keep[k - 1]]))
        state, _ = filt.step(state, u, obs_all[k], rng)
    assert calls['assoc'] > 200 and calls['life'] == calls['assoc']
    assert calls['pairs'] > 20 * 200                  # the map is re-observed: real associations
    assert int(state.landmarks.active.sum(axis=1).max()) > 10


def test_wrap_kernel_equals_numpy_remainder():
    rng = np.random.default_rng(0)
    a = np.concatenate((rng.normal(0, 4, 200_000), rng.uniform(-30, 30, 100_000),
                        np.array([0.0, -0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi,
                                  -2 * np.pi, 5 * np.pi, np.nextafter(np.pi, 0), np.nextafter(-np.pi, 0),
                                  np.nextafter(-3 * np.pi, 0), 1e-300, -1e-300, np.inf, np.nan])))
    with np.errstate(invalid='ignore'):                     # inf: NaN, as the kernel's
        ref = (a + np.pi) % (2 * np.pi) - np.pi
    new = ak.wrap_array(a)
    np.testing.assert_array_equal(new[0], ref)
    np.testing.assert_array_equal(new[1], ref)


def test_scatter_updates_kernel_equals_numpy_branch():
    """The landmark updates written back as ``_observe``'s numpy branch writes them."""
    from stsoslam_offline.filters.framework import ParticleFilter
    from stsoslam_offline.filters.landmarks import allocate_slots
    rng = np.random.default_rng(4)
    filt = make_filter(FilterConfig(num_particles=12, kernels='numba'), OdometryModel())
    for trial in range(20):
        xbar, lm, obs = _scene(rng)
        lm.seen[:] = rng.integers(1, 5, lm.seen.shape)
        poses = xbar + rng.normal(0, 0.01, xbar.shape)
        for model in (LineModel(), RangeBearingModel()):
            J = np.flatnonzero(obs.kind == model.kind)
            a, _ = associate_unknown(xbar, np.zeros((12, 3, 3)), lm, obs, MODELS,
                                     filt._innovation, 25.0, 25.0)      # accept widely
            m_has = a[:, J] >= 0
            pp, jj = np.nonzero(m_has)
            Jj = J[jj]
            s_pj = a[pp, Jj]
            mu_n = lm.means[pp, s_pj] + rng.normal(0, 0.01, (pp.size, 2))
            Sig_n = lm.covs[pp, s_pj] * 0.9
            ref = mutable_copy(lm)
            ref.means[pp, s_pj] = mu_n
            ref.covs[pp, s_pj] = Sig_n
            ref.seen[pp, s_pj] += 1
            if model.kind == LandmarkKind.LINE:
                t = ParticleFilter._segment_coords(poses[pp], obs.endpoints[Jj], mu_n)
                ext = ref.extents[pp, s_pj]
                ref.extents[pp, s_pj, 0] = np.fmin(ext[:, 0], t.min(axis=-1))
                ref.extents[pp, s_pj, 1] = np.fmax(ext[:, 1], t.max(axis=-1))
            new = mutable_copy(lm)
            filt._scatter_numba(new, poses, obs, pp, s_pj, Jj, mu_n, Sig_n, model)
            for name in ('means', 'covs', 'seen', 'extents', 'active'):
                np.testing.assert_array_equal(getattr(new, name), getattr(ref, name))
            assert pp.size > 0
        # new-landmark slots: the lowest free ones in observation order
        new_mask = rng.random((12, obs.count)) < 0.4
        lm_free = mutable_copy(lm)
        ref_slots = allocate_slots(lm_free.active, new_mask)
        new_slots = ak.allocate_slots(lm_free.active, new_mask)
        np.testing.assert_array_equal(new_slots[new_mask], ref_slots[new_mask])
