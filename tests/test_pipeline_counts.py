"""pipeline.run_slam: the run's counts say what the front end's ICP gate refused."""
from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from stsoslam_offline.config import load_config
from stsoslam_offline.mapjob import paired_scans
from stsoslam_offline.pipeline import run_slam

SAMPLE = Path(__file__).resolve().parents[1] / 'sample_logs' / 'corridor.clf'


def _run(**overrides):
    cfg = load_config(overrides=[f'{k}={v}' for k, v in overrides.items()])
    return run_slam(itertools.islice(paired_scans(SAMPLE, cfg), 40), cfg)


@pytest.mark.parametrize('gate', [True, False])
def test_icp_gate_refusals_are_counted_only_when_the_gate_runs(gate):
    res = _run(**{'frontend.icp_gate': str(gate).lower(), 'filter.num_particles': 5})
    assert res.counts['scans'] == 40
    if gate:
        assert isinstance(res.counts['icp_gate_refused'], int) and res.counts['icp_gate_refused'] >= 0
    else:
        assert 'icp_gate_refused' not in res.counts


def test_raw_odometry_has_no_gate_count():
    res = _run(**{'frontend.odometry': 'raw', 'filter.num_particles': 5})
    assert 'icp_gate_refused' not in res.counts
