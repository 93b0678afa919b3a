"""Front end on the first scans of the real Intel Research Lab log (../shared/data)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.evaluation.relations import read_relations, relation_errors
from stsoslam_offline.frontend.extract import extract_features_batch, extract_observations
from stsoslam_offline.frontend.scanmatch import IcpOdometry
from stsoslam_offline.types import LandmarkKind, Trajectory

N_SCANS = 1500          # ~5 minutes of the log: a few rooms and the corridor


@pytest.fixture(scope='module')
def intel_head(shared_data):
    from conftest import intel_head as read_intel_head
    scans, stamps, odo, ok = read_intel_head(shared_data, N_SCANS)
    keep = np.flatnonzero(ok)
    return [scans[k] for k in keep], stamps[keep], odo[keep], shared_data


@pytest.mark.realdata
def test_intel_lines_per_scan_plausible(intel_head):
    scans, *_ = intel_head
    cfg = FrontendConfig()
    feats = extract_features_batch(scans, cfg)
    nl = np.array([len(f.lines) for f in feats])
    # office rooms and corridors seen over 180 deg: a few walls per scan, never dozens
    assert 2.0 < nl.mean() < 8.0
    assert (nl > 0).mean() > 0.95
    assert nl.max() <= 20
    assert sum(len(f.corners) for f in feats) > 0.1 * len(feats)
    lengths = np.concatenate([f.lines.length for f in feats])
    assert np.median(lengths) > 1.0
    obs = extract_observations(scans[200], cfg)
    lines = obs.kind == LandmarkKind.LINE
    assert np.all(obs.z[lines, 0] >= 0)
    assert np.all(np.linalg.eigvalsh(obs.R) > 0)


@pytest.mark.realdata
def test_intel_icp_beats_raw_odometry_on_short_relations(intel_head):
    scans, stamps, odo, data = intel_head
    icp = IcpOdometry(FrontendConfig())
    refined = np.array([icp.update(s, p) for s, p in zip(scans, odo)])
    rel = read_relations(data / 'intel-lab' / 'intel.relations')
    e_icp = relation_errors(Trajectory(stamps, refined), rel)
    e_raw = relation_errors(Trajectory(stamps, odo), rel)
    short = e_icp['used'] & (np.abs(rel.t2 - rel.t1) <= 30.0)
    assert short.sum() > 150
    rot_icp = np.median(e_icp['rot_deg'][short])
    rot_raw = np.median(e_raw['rot_deg'][short])
    trans_icp = np.median(e_icp['trans_m'][short])
    # measured: ICP ~0.2 deg / ~0.015 m median, raw odometry ~1.2 deg / ~0.016 m
    assert rot_icp < 0.5 * rot_raw
    assert rot_icp < 0.4
    assert trans_icp < 0.03
    assert icp.stats.matched > 0.5 * len(scans)


@pytest.mark.realdata
def test_intel_fast_paths_equal_reference(intel_head, monkeypatch):
    """On real scans: frontend_stream equals the scan-by-scan front end, and the ICP the
    frozen 5878d36 loop, bit for bit (first 600 scans: ~1 s)."""
    import frontend_reference as ref
    import stsoslam_offline.frontend.scanmatch as sm
    from stsoslam_offline.frontend.extract import frontend_stream
    from stsoslam_offline.geometry import between
    scans, stamps, odo, _ = intel_head
    scans, odo = scans[:600], odo[:600]
    cfg = FrontendConfig()
    items = list(frontend_stream(zip(scans, odo), cfg, IcpOdometry(cfg)))
    monkeypatch.setattr(sm, 'icp_point_to_line', ref.icp_point_to_line)
    slow = IcpOdometry(cfg)
    last, n_upd = None, 0
    for it, s, p in zip(items, scans, odo):
        pose = slow.update(s, p)
        assert np.array_equal(it.pose, pose)
        d = None if last is None else between(last, pose)
        upd = d is None or math.hypot(d[0], d[1]) >= cfg.min_update_distance_m \
            or abs(d[2]) >= math.radians(cfg.min_update_angle_deg)
        assert it.update == upd
        if upd:
            last, n_upd = pose, n_upd + 1
            o = extract_observations(s, cfg)
            for f in ('z', 'R', 'kind'):
                assert np.array_equal(getattr(it.observations, f), getattr(o, f))
            assert np.array_equal(it.observations.endpoints, o.endpoints, equal_nan=True)
    assert n_upd > 50
