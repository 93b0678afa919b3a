"""mapjob: ``refine.posegraph`` replaces the best path, keeps the filter's as
trajectory_unrefined.tum and says what it did in run.json."""
from __future__ import annotations

import json

import numpy as np

from stsoslam_offline.config import load_config
from stsoslam_offline.evaluation.trajectory import read_tum
from stsoslam_offline.mapjob import run_map


def test_refined_run_folder(tmp_path):
    from tests.conftest import short_sample_copy
    log = short_sample_copy(tmp_path / 'log', scans=50)
    cfg = load_config(overrides=['refine.posegraph=true', 'map.exports=[geojson]'])
    out = tmp_path / 'out'
    summary = run_map(log, out, cfg)
    ref = summary['refine']
    assert ref['nodes'] >= 2 and ref['odometry_edges'] == ref['nodes'] - 1
    for key in ('loop_edges_proposed', 'loop_edges_accepted', 'loop_edges_rejected',
                'optimizer_iterations', 'landmarks_moved'):
        assert key in ref
    assert summary['timings_s']['refine_s'] > 0 and summary['timings_s']['refine_cpu_s'] > 0
    run = json.loads((out / 'run.json').read_text())
    assert run['refine']['nodes'] == ref['nodes']
    refined, unrefined = read_tum(out / 'trajectory.tum'), read_tum(out / 'trajectory_unrefined.tum')
    assert np.array_equal(refined.stamps, unrefined.stamps)
    assert len(refined) == 50
    # the first keyframe is the gauge: the first pose is the filter's
    assert np.allclose(refined.poses[0], unrefined.poses[0], atol=1e-6)
