"""The Intel Research Lab log end to end, scored by the SLAM benchmark's relations (issue 4).

Runs the default pipeline (STSOSLAM, ICP odometry) with loop closure switched on on the whole ROS 1 bag and
checks the relations error of the best particle's path against a bound a little looser than
the benchmarked figure (benchmarks/intel: 0.154 m seed 0, 0.180 m seed 1), with every one
of the 2,984 relations matched to a scan stamp.
"""
from __future__ import annotations

import pytest

from stsoslam_offline.config import load_config
from stsoslam_offline.evaluation.relations import evaluate_relations
from stsoslam_offline.mapjob import paired_scans
from stsoslam_offline.pipeline import run_slam


@pytest.mark.realdata
@pytest.mark.slow
def test_intel_relations_within_bound(shared_data):
    log = shared_data / 'intel-lab' / 'intel.orig.bag'
    rel = shared_data / 'intel-lab' / 'intel.relations'
    cfg = load_config(overrides=['frontend.loop_closure=true'])
    res = run_slam(paired_scans(log, cfg), cfg)
    assert res.counts['scans'] == 13631
    score = evaluate_relations(res.best_trajectory, rel)
    assert score['relations_used'] == score['relations_total'] == 2984
    assert score['translational_m']['mean'] < 0.25, score['translational_m']
    assert score['short']['translational_m']['mean'] < 0.08, score['short']['translational_m']
    # raw odometry scores 7.4 m on the same metric; the map must be far better than dead reckoning
    assert score['long']['translational_m']['mean'] < 0.6, score['long']['translational_m']
