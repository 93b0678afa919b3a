"""Front end on the first scans of the real Intel Research Lab log (../shared/data)."""
from __future__ import annotations

import numpy as np
import pytest

from stsoslam_offline.config import FrontendConfig
from stsoslam_offline.evaluation.relations import read_relations, relation_errors
from stsoslam_offline.frontend.extract import extract_features_batch, extract_observations
from stsoslam_offline.frontend.scanmatch import IcpOdometry
from stsoslam_offline.sync import odometry_at
from stsoslam_offline.types import LandmarkKind, Scan, Trajectory

N_SCANS = 1500          # ~5 minutes of the log: a few rooms and the corridor


@pytest.fixture(scope='module')
def intel_head(shared_data):
    from formats import open_log
    bag = shared_data / 'intel-lab' / 'intel.orig.bag'
    if not bag.is_file():
        pytest.skip(f'{bag} not found')
    scans, ot, op = [], [], []
    with open_log(bag) as reader:
        for rec in reader.records():
            if isinstance(rec, Scan):
                scans.append(rec)
                if len(scans) >= N_SCANS:
                    break
            else:
                ot.append(rec.stamp)
                op.append(rec.pose)
    stamps = np.array([s.stamp for s in scans])
    odo, ok = odometry_at(stamps, np.array(ot), np.array(op))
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
