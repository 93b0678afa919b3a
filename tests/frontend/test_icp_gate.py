"""Local-map quality gate of ICP odometry: the pure decision, its state, and the IcpOdometry hook."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from frontend_scenes import raycast, room
from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.errors import ConfigError
from stsoslam_offline.frontend.icp_gate import IcpGate, gate_refuses, map_unhealthy
from stsoslam_offline.frontend.scanmatch import IcpOdometry
from stsoslam_offline.geometry import compose, wrap_angle

WALLS = np.concatenate((room(10.0, 7.0), [[[4.0, 3.0], [5.0, 3.0]], [[5.0, 3.0], [5.0, 4.0]],
                                          [[5.0, 4.0], [4.0, 4.0]], [[4.0, 4.0], [4.0, 3.0]]]))


def test_map_unhealthy_needs_a_full_window_of_high_residuals():
    assert not map_unhealthy([0.1] * 9, 10, 0.04)              # too few to judge
    assert map_unhealthy([0.1] * 10, 10, 0.04)
    assert not map_unhealthy([0.01] * 6 + [0.1] * 4, 10, 0.04)   # median still low
    # only the last `window` count; NaN residuals are ignored (and then too few)
    assert not map_unhealthy([0.1] * 20 + [0.01] * 10, 10, 0.04)
    assert not map_unhealthy([0.1] * 9 + [math.nan], 10, 0.04)


def test_gate_refuses_only_big_turns_on_an_unhealthy_map():
    bad, good = [0.06] * 10, [0.015] * 10
    assert gate_refuses(bad, math.radians(8.0), 10, 0.04, 5.0)
    assert gate_refuses(bad, math.radians(-8.0), 10, 0.04, 5.0)
    assert not gate_refuses(bad, math.radians(4.0), 10, 0.04, 5.0)
    assert not gate_refuses(good, math.radians(15.0), 10, 0.04, 5.0)
    # the correction is wrapped: 2 pi + 3 deg is a 3 deg turn
    assert not gate_refuses(bad, 2 * math.pi + math.radians(3.0), 10, 0.04, 5.0)


def test_icp_gate_decides_on_the_matches_before():
    g = IcpGate(window=3, rmse_threshold_m=0.04, max_turn_deg=5.0)
    big = math.radians(10.0)
    for k in range(3):
        assert g.admit(0.08, big, stamp=float(k))       # not enough history yet
    assert not g.admit(0.01, big, stamp=3.0)             # history 0.08 x 3: refused
    assert g.admit(0.08, math.radians(2.0), stamp=4.0)   # small turns always pass
    assert g.refused == 1 and g.refused_stamps == [3.0]
    g2 = IcpGate(window=3)
    for _ in range(3):
        g2.admit(0.01, 0.0)
    assert g2.admit(0.01, big)                           # healthy map: big turns pass
    assert g2.as_dict() == {'refused': 0, 'refused_stamps': []}


def _run(cfg, sigma_r, rng, jump_at=25, n=40):
    """Robot creeping along x; the odometry heading jumps by +8 deg at scan ``jump_at``."""
    truth = np.column_stack((2.0 + 0.02 * np.arange(n), np.full(n, 2.0), np.full(n, 0.3)))
    odo = truth.copy()
    odo[jump_at:, 2] += math.radians(8.0)
    icp = IcpOdometry(cfg)
    out = np.array([icp.update(raycast(WALLS, truth[k], n_beams=181, sigma_r=sigma_r, rng=rng,
                                       stamp=0.2 * k), odo[k]) for k in range(n)])
    return icp, out, truth


def test_hook_refuses_the_turn_while_the_fit_is_poor(rng):
    cfg = FrontendConfig(icp_gate=True)
    icp, out, truth = _run(cfg, 0.06, rng)                      # 6 cm range noise: RMSE > 4 cm
    assert icp.gate.refused >= 1
    # refused: the path takes the odometry's 8 deg jump
    assert abs(math.degrees(wrap_angle(out[-1, 2] - truth[-1, 2])) - 8.0) < 1.5
    icp_off, out_off, _ = _run(dataclasses.replace(cfg, icp_gate=False), 0.06,
                               np.random.default_rng(12345))
    assert icp_off.gate is None
    assert abs(math.degrees(wrap_angle(out_off[-1, 2] - truth[-1, 2]))) < 1.5   # ICP undoes it


def test_hook_keeps_the_turn_on_a_good_fit(rng):
    icp, out, truth = _run(FrontendConfig(icp_gate=True), 0.005, rng)
    assert icp.gate.refused == 0
    assert abs(math.degrees(wrap_angle(out[-1, 2] - truth[-1, 2]))) < 0.5


def test_gate_is_on_by_default():
    assert FrontendConfig().icp_gate
    assert isinstance(IcpOdometry(FrontendConfig()).gate, IcpGate)


@pytest.mark.parametrize('key,value', [('icp_gate_window', 0), ('icp_gate_rmse_m', 0.0),
                                       ('icp_gate_max_turn_deg', -1.0)])
def test_config_rejects_bad_gate_settings(key, value):
    with pytest.raises(ConfigError):
        FrontendConfig(**{key: value})
