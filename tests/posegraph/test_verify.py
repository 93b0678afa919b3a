"""posegraph.verify: loop edges with a weak axis in the graph's own information are rejected."""
from __future__ import annotations

import math

import numpy as np
import pytest

from stsoslam_offline.config import ConfigError, RefineConfig
from stsoslam_offline.posegraph.verify import accept_loop, translation_sigma_max


def _info(sx, sy, sth_deg, rot=0.0):
    """Information of a covariance with σx, σy along axes turned by ``rot`` [rad]."""
    c, s = math.cos(rot), math.sin(rot)
    R = np.array([[c, -s], [s, c]])
    cov = np.zeros((3, 3))
    cov[:2, :2] = R @ np.diag([sx ** 2, sy ** 2]) @ R.T
    cov[2, 2] = math.radians(sth_deg) ** 2
    return np.linalg.inv(cov)


@pytest.mark.parametrize('rot', [0.0, 0.7, 2.0])
def test_sigma_max_is_the_weakest_translational_direction(rot):
    assert translation_sigma_max(_info(0.12, 0.015, 1.0, rot)) == pytest.approx(0.12, rel=1e-9)
    assert translation_sigma_max(_info(0.02, 0.03, 1.0, rot)) == pytest.approx(0.03, rel=1e-9)


def test_accept_loop_threshold_and_off():
    corridor_like = (3, 130, np.zeros(3), _info(0.115, 0.014, 0.5))   # slid along the axis
    pinned = (2, 128, np.zeros(3), _info(0.032, 0.014, 0.5))
    assert not accept_loop(corridor_like, 0.05)
    assert accept_loop(pinned, 0.05)
    assert accept_loop(corridor_like, None)                             # off: everything enters


def test_config_field():
    assert RefineConfig().verify_max_sigma_m == 0.05          # the default since session 5
    assert RefineConfig(verify_max_sigma_m=None).verify_max_sigma_m is None
    assert RefineConfig(verify_max_sigma_m=0.05).verify_max_sigma_m == 0.05
    with pytest.raises(ConfigError, match='verify_max_sigma_m'):
        RefineConfig(verify_max_sigma_m=0.0)


def test_refinement_rejects_weak_loops_on_a_corridor(monkeypatch):
    """In the refinement, a loop edge failing the check is counted as rejected, not added."""
    import stsoslam_offline.posegraph.constraints as C
    import stsoslam_offline.posegraph.refine as R
    seen = []

    def fake_accept(edge, max_sigma):
        seen.append(max_sigma)
        return False

    monkeypatch.setattr(C, 'accept_loop', fake_accept)
    from stsoslam_offline.simulation.floorplan_world import simulate
    from stsoslam_offline.simulation.worlds import make_world
    from stsoslam_offline.config import SlamConfig
    from stsoslam_offline.pipeline import run_slam
    import dataclasses
    w = make_world('corridor')
    log = simulate(w, 1)                      # the whole ring: a revisit of the start
    odo = {o.stamp: o.pose for o in log.odometry}
    pairs = [(s, odo[s.stamp]) for s in log.scans]
    cfg = SlamConfig()
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, num_particles=5, seed=1),
                              # every round accepts nothing: without loop_thin_below=0 each
                              # would be registered a second time from shifted starts, whose
                              # counts replace the first pass's (tests/posegraph/test_thin_rounds.py)
                              refine=dataclasses.replace(cfg.refine, verify_max_sigma_m=0.05,
                                                         loop_thin_below=0))
    res = run_slam(iter(pairs), cfg)
    out = R.refine_result(res, iter(pairs), cfg.refine, cfg.frontend.max_range_m)
    st = out.stats
    assert seen and all(s == 0.05 for s in seen)
    assert st['loop_edges_rejected'].get('weak (verify)', 0) == len(seen)
    assert st['loop_edges_kept'] == 0 and st['loop_edges_accepted'] == 0
