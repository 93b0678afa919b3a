"""The Intel Research Lab log end to end, scored by the SLAM benchmark's relations (issue 4).

Runs the default pipeline (STSOSLAM, ICP odometry with its local-map quality gate, loop closure)
on the whole ROS 1 bag and checks the relations error of the best particle's path against bounds
a little looser than the benchmarked figures (benchmarks/intel_acceptance, seed 0: 0.153 m all,
0.033 m short, 0.328 m long; seed 1: 0.194 m; ~60 s CPU per run), with every one of the 2,984
relations matched to a scan stamp. Also
checks that loop closure corrected something and stayed cheap (10 s CPU measured), and that the
pose-graph refinement (``refine.posegraph``, benchmarks/intel/REFINE.md) of the same run meets
issue 4's 0.070 m (0.036 m measured; bound 0.05 m). Single
Intel runs move with small code changes (0.16-2.58 m for the same loop-closure code with
another ICP setting), so a breach of these bounds means: measure before changing them.
"""
from __future__ import annotations

import pytest

from stsoslam_offline.config import load_config
from stsoslam_offline.evaluation.relations import evaluate_relations
from stsoslam_offline.mapjob import paired_scans, refine_run
from stsoslam_offline.pipeline import run_slam

# the filter's own path: session 9 turned on the occlusion-aware landmark pruning
# (filter.landmark_occlusion), which bounds the landmark list on repeated surveys and leaves the
# refined path as good, but costs the unrefined one: seed 0 0.306 m all, 0.037 m short, 0.700 m
# long (off: 0.204 / 0.036 / 0.451 m); seeds 1, 4-7 0.245-0.476 m all (benchmarks/filters/SECTION.md)
ALL_M, SHORT_M, LONG_M = 0.40, 0.05, 0.9
# with the pose-graph refinement (benchmarks/intel/REFINE.md: 0.0364 m seed 0, 0.0390 m seed 1;
# issue 4's target is 0.070 m)
REFINED_ALL_M = 0.05


@pytest.mark.realdata
@pytest.mark.slow
def test_intel_relations_within_bound(shared_data):
    log = shared_data / 'intel-lab' / 'intel.orig.bag'
    rel = shared_data / 'intel-lab' / 'intel.relations'
    cfg = load_config()
    assert cfg.frontend.odometry == 'icp' and cfg.frontend.loop_closure
    res = run_slam(paired_scans(log, cfg), cfg)
    assert res.counts['scans'] == 13631
    score = evaluate_relations(res.best_trajectory, rel)
    assert score['relations_used'] == score['relations_total'] == 2984
    assert score['translational_m']['mean'] < ALL_M, score['translational_m']
    assert score['short']['translational_m']['mean'] < SHORT_M, score['short']['translational_m']
    # raw odometry scores 7.4 m on the same metric
    assert score['long']['translational_m']['mean'] < LONG_M, score['long']['translational_m']
    assert res.counts['loop_corrections'] > 0
    assert res.timings_s['loop_closure_cpu_s'] < 40.0     # measured 10 s

    # the same filter run, refined by the pose graph (about 14 s CPU more)
    cfg_refine = load_config(overrides=['refine.posegraph=true'])
    refined, unrefined, stats, pending = refine_run(log, cfg_refine, res)
    assert pending is None                         # landmarks_later off: moved already
    assert unrefined is res.best_trajectory and len(refined.best_trajectory) == 13631
    assert stats['loop_edges_kept'] > 0, stats
    score = evaluate_relations(refined.best_trajectory, rel)
    assert score['relations_used'] == score['relations_total'] == 2984
    assert score['translational_m']['mean'] < REFINED_ALL_M, score['translational_m']
    assert score['short']['translational_m']['mean'] < SHORT_M, score['short']['translational_m']
