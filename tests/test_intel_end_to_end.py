"""The Intel Research Lab log end to end, scored by the SLAM benchmark's relations (issue 4).

Runs the default pipeline (STSOSLAM, ICP odometry) with loop closure switched on on the whole
ROS 1 bag and checks the relations error of the best particle's path against bounds a little
looser than the benchmarked figures (benchmarks/intel_acceptance, seed 0: 2.583 m all,
0.040 m short, 6.31 m long), with every one of the 2,984 relations matched to a scan stamp.
Also checks that loop closure corrected something and stayed cheap (10-12 s CPU measured).
Single Intel runs move a lot with small code changes (0.72-2.58 m for the same loop-closure
code in this session), so the bounds only guard against a breakdown.
"""
from __future__ import annotations

import pytest

from stsoslam_offline.config import load_config
from stsoslam_offline.evaluation.relations import evaluate_relations
from stsoslam_offline.mapjob import paired_scans
from stsoslam_offline.pipeline import run_slam

ALL_M, SHORT_M, LONG_M = 3.0, 0.05, 7.0


@pytest.mark.realdata
@pytest.mark.slow
def test_intel_relations_within_bound(shared_data):
    log = shared_data / 'intel-lab' / 'intel.orig.bag'
    rel = shared_data / 'intel-lab' / 'intel.relations'
    cfg = load_config(overrides=['frontend.loop_closure=true'])
    assert cfg.frontend.odometry == 'icp'
    res = run_slam(paired_scans(log, cfg), cfg)
    assert res.counts['scans'] == 13631
    score = evaluate_relations(res.best_trajectory, rel)
    assert score['relations_used'] == score['relations_total'] == 2984
    assert score['translational_m']['mean'] < ALL_M, score['translational_m']
    assert score['short']['translational_m']['mean'] < SHORT_M, score['short']['translational_m']
    # raw odometry scores 7.4 m on the same metric
    assert score['long']['translational_m']['mean'] < LONG_M, score['long']['translational_m']
    assert res.counts['loop_corrections'] > 0
    assert res.timings_s['loop_closure_cpu_s'] < 40.0     # measured 10-12 s
