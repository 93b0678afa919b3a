"""The bundled corridor sample mapped at many seeds: floor-plan spans and ATE per seed.

    python -m stsoslam_offline.bench.corridor_seeds --seeds 0-29 --out CSV [--set k=v ...]
            [--work DIR] [--label L]
    python -m stsoslam_offline.bench.corridor_seeds --score 'DIR/c_off_{seed}' --seeds 0-29 --out CSV
    python -m stsoslam_offline.bench.corridor_seeds --compare BEFORE.csv AFTER.csv [--md FILE]

The first form runs the README's main job (``map sample_logs/corridor.clf``, the defaults,
``--seed N`` and the ``--set`` overrides) into ``WORK/seed_<N>`` with ``mapjob.run_map``, one seed
at a time, then scores each folder. ``--score`` scores finished map folders instead (the
pattern's ``{seed}`` is replaced; nothing is written into them). Per seed: the floor-plan check
of ``sample_logs/corridor.floorplan.geojson`` (``evaluation.floorplan.check_run_folder``, the
``check`` command's default ``cloud`` surface rule: spans found, RMSE and max |error| [mm]), the
ATE [m] of ``trajectory_unrefined.tum`` (the filter) and of ``trajectory.tum`` (refined) against
``sample_logs/corridor.groundtruth.tum`` — positions interpolated at the run's stamps, a 2-D
rigid alignment (Kabsch, no scale), RMSE — and run.json's refinement counts (loops kept /
proposed, shifted-start rounds). ``--compare`` joins two such CSVs by seed (a Markdown table,
failures = span RMSE > 60 mm or refined ATE > 0.06 m). Benchmark entry point: it prints.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

SAMPLES = Path(__file__).resolve().parents[2] / 'sample_logs'
FIELDS = ['label', 'seed', 'spans_found', 'span_rmse_mm', 'span_max_abs_mm', 'ate_unrefined_m',
          'ate_refined_m', 'loops_kept', 'loops_proposed', 'shifted_rounds', 'landmarks',
          'run_wall_s', 'run_cpu_s']
FAIL_SPAN_MM = 60.0
FAIL_ATE_M = 0.06


def parse_seeds(text: str) -> list[int]:
    """'0-29' / '4,11,13' / '0-3,7' → sorted unique seeds."""
    out: set[int] = set()
    for part in text.split(','):
        part = part.strip()
        if '-' in part:
            a, b = part.split('-', 1)
            out.update(range(int(a), int(b) + 1))
        elif part:
            out.add(int(part))
    return sorted(out)


def ate_rmse(traj, gt) -> float:
    """ATE RMSE [m] of ``traj`` (Trajectory) against ``gt``: gt positions interpolated at
    traj's stamps, a 2-D rigid alignment of traj onto them (``evaluation.trajectory.umeyama_2d``,
    reflection excluded), the RMS of the position differences."""
    from stsoslam_offline.evaluation.trajectory import umeyama_2d
    g = np.stack([np.interp(traj.stamps, gt.stamps, gt.poses[:, i]) for i in (0, 1)], axis=1)
    xy = traj.poses[:, :2]
    R, t, _ = umeyama_2d(xy, g)
    e = np.linalg.norm(xy @ R.T + t - g, axis=1)
    return float(np.sqrt(np.mean(e ** 2)))


def score_folder(folder: Path, label: str, seed: int) -> dict:
    """One CSV row for a finished map folder (nothing is written into it)."""
    from stsoslam_offline.evaluation.floorplan import check_run_folder
    from stsoslam_offline.evaluation.trajectory import read_tum
    gt = read_tum(SAMPLES / 'corridor.groundtruth.tum')
    rep = check_run_folder(folder, SAMPLES / 'corridor.floorplan.geojson').to_dict()
    found = sum(bool(c.get('found')) for c in rep['checks'])
    j = json.loads((folder / 'run.json').read_text())
    ref = j.get('refine') or {}
    row = {'label': label, 'seed': seed, 'spans_found': f"{found}/{len(rep['checks'])}",
           'span_rmse_mm': rep.get('rmse_mm'), 'span_max_abs_mm': rep.get('max_abs_error_mm'),
           'ate_unrefined_m': round(ate_rmse(read_tum(folder / 'trajectory_unrefined.tum'), gt), 4),
           'ate_refined_m': round(ate_rmse(read_tum(folder / 'trajectory.tum'), gt), 4),
           'loops_kept': ref.get('loop_edges_kept'), 'loops_proposed': ref.get('loop_edges_proposed'),
           'shifted_rounds': ref.get('loop_shifted_rounds', 0),
           'landmarks': (j.get('counts') or {}).get('landmarks')}
    return row


def run_seed(seed: int, work: Path, overrides: list[str], label: str) -> dict:
    """Map the corridor sample at ``seed`` into ``work/seed_<seed>`` and score it."""
    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import run_map
    cfg = load_config(None, overrides=list(overrides), extra={'filter': {'seed': seed}})
    out = work / f'seed_{seed}'
    w0, c0 = time.perf_counter(), time.process_time()
    run_map(SAMPLES / 'corridor.clf', out, cfg, force=True)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    row = score_folder(out, label, seed)
    row.update(run_wall_s=round(wall, 2), run_cpu_s=round(cpu, 2))
    return row


def _fails(r: dict) -> bool:
    return (float(r['span_rmse_mm']) > FAIL_SPAN_MM if r.get('span_rmse_mm') not in (None, '') else True) \
        or float(r['ate_refined_m']) > FAIL_ATE_M


def summary(rows: list[dict]) -> str:
    """'failures n of N, span RMSE mean / max, refined ATE mean / max'."""
    sp = [float(r['span_rmse_mm']) for r in rows if r.get('span_rmse_mm') not in (None, '')]
    at = [float(r['ate_refined_m']) for r in rows]
    return (f"failures {sum(_fails(r) for r in rows)} of {len(rows)}; span RMSE mean "
            f"{np.mean(sp):.1f} / max {np.max(sp):.1f} mm; refined ATE mean {np.mean(at):.3f} / "
            f"max {np.max(at):.3f} m")


def compare_table(before: list[dict], after: list[dict]) -> str:
    """Markdown: per seed span RMSE, refined ATE and loops kept before → after, and a summary."""
    b = {int(r['seed']): r for r in before}
    a = {int(r['seed']): r for r in after}
    seeds = sorted(set(a) & set(b))
    out = ['| seed | span RMSE mm before → after | refined ATE m before → after | loops kept before → after | filter ATE m |',
           '|---|---|---|---|---|']
    for s in seeds:
        rb, ra = b[s], a[s]
        mark = lambda r: '**' if _fails(r) else ''          # noqa: E731
        out.append(f"| {s} | {mark(rb)}{float(rb['span_rmse_mm']):.0f}{mark(rb)} → "
                   f"{mark(ra)}{float(ra['span_rmse_mm']):.0f}{mark(ra)} | "
                   f"{float(rb['ate_refined_m']):.3f} → {float(ra['ate_refined_m']):.3f} | "
                   f"{rb['loops_kept']} → {ra['loops_kept']} | {float(ra['ate_unrefined_m']):.3f} |")
    out += ['', f"before: {summary([b[s] for s in seeds])}",
            f"after: {summary([a[s] for s in seeds])}", '']
    return '\n'.join(out)


def _read(path: Path) -> list[dict]:
    with open(path, newline='') as fh:
        return list(csv.DictReader(fh))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seeds', default='0-29', help="e.g. '0-29' or '4,11,13'")
    ap.add_argument('--out', type=Path, help='CSV to write (with --append: add to it)')
    ap.add_argument('--append', action='store_true')
    ap.add_argument('--set', dest='overrides', action='append', default=[], metavar='KEY=VALUE')
    ap.add_argument('--work', type=Path, default=Path('/tmp/corridor_seeds'))
    ap.add_argument('--label', default=None, help="the rows' label (default: the overrides)")
    ap.add_argument('--score', help="score finished folders instead: a path with '{seed}'")
    ap.add_argument('--compare', nargs=2, type=Path, metavar=('BEFORE', 'AFTER'))
    ap.add_argument('--md', type=Path, help='with --compare: write the table here too')
    a = ap.parse_args(argv)
    if a.compare:
        text = compare_table(_read(a.compare[0]), _read(a.compare[1]))
        print(text)
        if a.md is not None:
            a.md.write_text(text)
        return 0
    if a.out is None:
        ap.error('--out is required')
    label = a.label if a.label is not None else (' '.join(a.overrides) or 'defaults')
    rows = _read(a.out) if a.append and a.out.is_file() else []
    for seed in parse_seeds(a.seeds):
        row = (score_folder(Path(a.score.format(seed=seed)), label, seed) if a.score
               else run_seed(seed, a.work, a.overrides, label))
        rows.append(row)
        print(', '.join(f'{k}={row.get(k)}' for k in FIELDS if row.get(k) not in (None, '')),
              flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS, extrasaction='ignore')
        w.writeheader()
        w.writerows(rows)
    print(summary(rows))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
