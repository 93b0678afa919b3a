"""The per-step cost study writes consistent CSV and Markdown (timings themselves are not asserted)."""
from __future__ import annotations

import csv

from stsoslam_offline.bench.filter_steps import COLUMNS, run_filter_steps_bench


def test_filter_steps_bench_quick(tmp_path):
    rows = run_filter_steps_bench(tmp_path, algorithms=['fastslam2', 'stsoslam'], particles=(4, 8),
                                  max_steps=600, data_dir=tmp_path / 'no-data')
    assert len(rows) == 4
    with open(tmp_path / 'filter_steps.csv') as fh:
        read = list(csv.DictReader(fh))
    assert list(read[0]) == COLUMNS
    for r in read:
        assert int(r['predict_steps']) + int(r['observation_steps']) == int(r["steps"]) == 600
        assert int(r['observation_steps']) > 0
        assert float(r['cpu_s']) > 0 and float(r['rmse_m']) >= 0
    text = (tmp_path / 'SECTION.md').read_text()
    assert '| stsoslam | 8 |' in text
