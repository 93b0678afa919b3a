"""posegraph: a search round that leaves the graph with too few loops registers its pairs again
from shifted starts (``refine.loop_thin_below``, ``constraints.loop_edge(shifts=...)``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stsoslam_offline.config import RefineConfig, load_config
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.frontend.scanmatch import IcpResult
from stsoslam_offline.posegraph import constraints as C

SAMPLES = Path(__file__).resolve().parents[2] / 'sample_logs'


def _res(x: float, y: float, inliers: int, rmse: float = 0.02, converged: bool = True,
         info=None) -> IcpResult:
    return IcpResult(np.array([x, y, 0.0]), inliers, rmse, 5, converged, info)


def test_shift_axis_is_the_weakest_direction_with_a_fixed_sign():
    # a corridor along x: strong across (y), weak along (x)
    info = np.diag([4.0, 900.0, 50.0])
    assert np.allclose(C.shift_axis(_res(0, 0, 80, info=info), np.zeros(3)), [1.0, 0.0])
    # the same corridor turned by 120 deg: its axis, pointing to +x
    a = np.deg2rad(120.0)
    R = np.eye(3)
    R[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    u = C.shift_axis(_res(0, 0, 80, info=R @ info @ R.T), np.zeros(3))
    assert np.allclose(u, -np.array([np.cos(a), np.sin(a)])) and u[0] > 0
    # no information: the query keyframe's heading
    u = C.shift_axis(_res(0, 0, 0, converged=False), np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(u, [0.0, 1.0], atol=1e-12)


def test_best_of_shifted_takes_most_inliers_and_refuses_ambiguous_scenes(monkeypatch):
    st = RefineConfig()
    guess = np.zeros(3)
    first = _res(0.0, 0.0, 60, info=np.diag([4.0, 900.0, 50.0]))     # kept the guess's error
    starts = []

    def fake(kfs, k, gm, start, st_, min_info, prior=None):
        starts.append(start.copy())
        # every start from the +x side ends in the true minimum 1 m along the axis
        return _res(1.0, 0.0, 79) if start[0] > 0.25 else _res(start[0], 0.0, 55)

    monkeypatch.setattr(C, '_register', fake)
    stats = C.EdgeStats()
    best = C._best_of_shifted(None, 0, None, guess, first, (0.5, 1.0), st, 1.0, stats)
    assert best is not None and np.allclose(best.pose[:2], [1.0, 0.0]) and best.inliers == 79
    assert stats.loop_shifted_starts == 4
    # the starts: ± each shift along the weak axis (x), the heading and y untouched
    assert np.allclose(sorted(s[0] for s in starts), [-1.0, -0.5, 0.5, 1.0])
    assert np.allclose([s[1:] for s in starts], 0.0)

    # a repeating scene: a second minimum 1 m away matched as well -> ambiguous (None)
    monkeypatch.setattr(C, '_register', lambda *a, **kw: _res(-1.0, 0.0, 60))
    assert C._best_of_shifted(None, 0, None, guess, first, (1.0,), st, 1.0, C.EdgeStats()) is None
    # ... unless the check is off; then the earliest of the best (the first registration)
    st_off = RefineConfig(loop_ambiguous_fraction=None)
    b = C._best_of_shifted(None, 0, None, guess, first, (1.0,), st_off, 1.0, C.EdgeStats())
    assert b is first
    # nothing converged from the shifted starts: the first registration stands
    monkeypatch.setattr(C, '_register', lambda *a, **kw: _res(3.0, 0.0, 0, converged=False))
    assert C._best_of_shifted(None, 0, None, guess, first, (1.0,), st, 1.0, C.EdgeStats()) is first


def test_thin_round_settings_are_validated():
    assert load_config().refine.loop_thin_below == 4
    assert load_config(overrides=['refine.loop_shifts_m=0.4,0.8']).refine.loop_shifts_m == (0.4, 0.8)
    for bad in ('refine.loop_thin_below=-1', 'refine.loop_shifts_m=0.5,0',
                'refine.loop_ambiguous_m=0', 'refine.loop_ambiguous_fraction=1.5'):
        with pytest.raises(ConfigError):
            load_config(overrides=[bad])


def test_corridor_seed_4_recovers_its_loop():
    """Corridor sample, seed 4, the filter without the occlusion-aware pruning (the filter
    path of this failure; the pruning is on by default since session 9, and its own failing
    seeds, e.g. 13, are fixed alike): before session 9 the first round's only loop kept
    the filter's ~1 m error along the corridor (refined ATE 0.29 m, span RMSE 258 mm, one loop
    kept); the shifted starts find the right minimum and the second round closes the loop."""
    log = SAMPLES / 'corridor.clf'
    if not log.is_file():
        pytest.skip(f'{log} not found')
    import dataclasses

    from stsoslam_offline.bench.corridor_seeds import ate_rmse
    from stsoslam_offline.evaluation.trajectory import read_tum
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.pipeline import run_slam
    from stsoslam_offline.posegraph import refine_result
    cfg = load_config(extra={'filter': {'seed': 4, 'landmark_occlusion': False}})
    result = run_slam(paired_scans(log, cfg), cfg)
    gt = read_tum(SAMPLES / 'corridor.groundtruth.tum')
    out = refine_result(result, paired_scans(log, cfg), cfg.refine, cfg.frontend.max_range_m)
    old = refine_result(result, paired_scans(log, cfg),
                        dataclasses.replace(cfg.refine, loop_thin_below=0), cfg.frontend.max_range_m)
    ate_new, ate_old = ate_rmse(out.trajectory, gt), ate_rmse(old.trajectory, gt)
    # measured: 0.285 m with one loop kept (the failure) -> 0.033 m with 13
    assert old.stats['loop_edges_kept'] <= 2 and ate_old > 0.15, (old.stats, ate_old)
    assert out.stats['loop_edges_kept'] >= 8 and ate_new < 0.06, (out.stats, ate_new)
    # only the first round was thin: after it the graph had its loop and the second round
    # added a dozen, so the rule stays off (it counts the graph's loops, not the round's)
    assert out.stats['loop_shifted_rounds'] == 1 and out.stats['loop_shifted_starts'] > 0
    assert out.stats['rounds'][0].get('shifted_starts') and 'shifted_starts' not in out.stats['rounds'][1]
    assert old.stats['loop_shifted_rounds'] == 0 and old.stats['loop_shifted_starts'] == 0
    # with the bound never reached every round is re-registered
    every = refine_result(result, paired_scans(log, cfg),
                          dataclasses.replace(cfg.refine, loop_thin_below=10 ** 6),
                          cfg.frontend.max_range_m)
    assert every.stats['loop_shifted_rounds'] == len(every.stats['rounds']) >= 2
