"""Session 8 (issue 6): rows of the occlusion-aware life cycle's measurements from ``map`` run
folders (``filter.landmark_occlusion``; benchmarks/filters/occlusion_s8*.csv).

``python -m stsoslam_offline.bench.occlusion collect OUT.csv LABEL=RUN_DIR ...`` reads each
folder's run.json and writes one row per folder: the seed, the run's non-default occlusion /
gate settings (from the effective config in run.json), the filter's landmarks, the relations
error of the refined path (if the run had relations) and the run's own stage times. The CPU and
wall time of a whole process come from ``repeated_log run`` (occlusion_s8_x1.csv), not from here.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from stsoslam_offline.config import FilterConfig

COLUMNS = ('label', 'seed', 'settings', 'landmarks', 'relations_mean_m', 'relations_std_m',
           'filter_s', 'total_s')
_KEYS = ('landmark_occlusion', 'landmark_occlusion_margin_m', 'landmark_occlusion_cap',
         'landmark_occlusion_free_weight', 'landmark_occlusion_hit_weight',
         'landmark_occlusion_surface_weight', 'landmark_occlusion_min_incidence_deg',
         'landmark_occlusion_explained', 'gate_augment', 'landmark_prune_missed')


def row_of(label: str, run_dir: Path) -> dict:
    """One ``COLUMNS`` row of the run folder ``run_dir`` (its run.json)."""
    j = json.loads((Path(run_dir) / 'run.json').read_text(encoding='utf-8'))
    fc = (j.get('config') or {}).get('filter') or {}
    default = FilterConfig()
    sets = [f'{k}={fc[k]}' for k in _KEYS if k in fc and fc[k] != getattr(default, k)]
    rel = (j.get('relations') or {}).get('translational_m') or {}
    t = j.get('timings_s') or {}
    return {'label': label, 'seed': j.get('seed'), 'settings': ' '.join(sets),
            'landmarks': j['counts']['landmarks'], 'relations_mean_m': rel.get('mean'),
            'relations_std_m': rel.get('std'), 'filter_s': t.get('slam.filter_s'),
            'total_s': t.get('total_s')}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.bench.occlusion')
    sub = ap.add_subparsers(dest='cmd', required=True)
    c = sub.add_parser('collect', help='one CSV row per run folder')
    c.add_argument('out')
    c.add_argument('runs', nargs='+', help='LABEL=RUN_DIR')
    a = ap.parse_args(argv)
    rows = []
    for spec in a.runs:
        label, _, d = spec.partition('=')
        rows.append(row_of(label, Path(d)))
    with open(a.out, 'w', newline='', encoding='utf-8') as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    for r in rows:
        print(json.dumps(r))
    return 0


if __name__ == '__main__':
    sys.exit(main())
