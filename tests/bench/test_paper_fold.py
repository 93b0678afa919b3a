"""bench.paper_fold: both proposal folds on the same simulated runs, paired."""
from __future__ import annotations

import csv

import numpy as np

from stsoslam_offline.bench.paper import filter_configs
from stsoslam_offline.bench.paper_fold import run_fold_study
from stsoslam_offline.config import ProposalFold
from stsoslam_offline.simulation.acfr import paper_config


def test_the_paper_study_pins_the_sequential_fold():
    fcfg, _ = filter_configs(paper_config(), 'stsoslam', 20, 0)
    assert fcfg.proposal_fold == ProposalFold.SEQUENTIAL
    fcfg, _ = filter_configs(paper_config(), 'stsoslam', 20, 0, proposal_fold='stacked')
    assert fcfg.proposal_fold == ProposalFold.STACKED


def test_fold_study_pairs_the_runs(tmp_path):
    rows = run_fold_study(tmp_path, runs=2, particles=5, algorithms=('fastslam2', 'stsoslam'),
                          max_steps=300, data_dir=tmp_path / 'absent')
    assert [r['algorithm'] for r in rows] == ['fastslam2', 'stsoslam']
    runs = list(csv.DictReader(open(tmp_path / 'fold_runs.csv')))
    assert len(runs) == 2 * 2 * 2
    assert {(r['fold'], r['run']) for r in runs} == {(f, str(i)) for f in ('sequential', 'stacked') for i in (0, 1)}
    for r in rows:
        assert r['runs'] == 2
        seq = [float(x['rmse_m']) for x in runs if x['algorithm'] == r['algorithm'] and x['fold'] == 'sequential']
        stk = [float(x['rmse_m']) for x in runs if x['algorithm'] == r['algorithm'] and x['fold'] == 'stacked']
        assert np.isclose(r['diff_mean_m'], np.mean(np.array(stk) - np.array(seq)), rtol=1e-5, atol=1e-9)
        assert r['cpu_sequential_s'] > 0 and r['cpu_stacked_s'] > 0
    md = (tmp_path / 'FOLD.md').read_text()
    assert 'generated' in md and 'STSOSLAM' in md
