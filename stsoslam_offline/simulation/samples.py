"""The bundled sample logs (``sample_logs/``), regenerated with ``python -m stsoslam_offline.simulation.samples``.

Deterministic: fixed worlds, fixed seeds, fixed durations. Each sample is written in the four
formats (CARMEN ``.clf``, ROS 1 ``.bag``, ROS 2 bag folder ``_ros2/``, ``.mcap``) with its floor
plan (``<name>.floorplan.geojson``), ground truth (``<name>.groundtruth.tum``) and parameters
(``<name>.README.txt``); ``README.md`` lists the files with sizes and SHA-256 sums.
This module does not print (only ``cli.py`` does); ``main`` returns the written paths.
"""
from __future__ import annotations

import argparse
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from stsoslam_offline.simulation.floorplan_world import simulate_world

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DIR = REPO_ROOT / 'sample_logs'


@dataclass(frozen=True)
class Sample:
    name: str           # file stem in sample_logs/
    world: str
    seed: int
    duration_s: float | None
    what: str


SAMPLES: tuple[Sample, ...] = (
    Sample('corridor', 'corridor', 1, None,
           'ring corridor, one ~64 m loop plus a revisit of the start (~80 s); the flagship'),
    Sample('office_short', 'office', 3, 60.0,
           "office like the paper's, first 60 s of the corridor loop (spans C-H in view; the full "
           'run with the room visit: `stsoslam-offline simulate --world office`)'),
    Sample('mine_short', 'mine', 2, 40.0,
           'room-and-pillar panel, first 40 s (no loop closure): dust, dropouts, wheel slip'),
)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open('rb') as fh:
        for block in iter(lambda: fh.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


def _files(out: Path, stem: str) -> list[Path]:
    out_files = []
    for p in sorted(out.iterdir()):
        if p.name.startswith(stem + '.') or p.name.startswith(stem + '_ros2'):
            out_files.extend(sorted(q for q in p.rglob('*') if q.is_file()) if p.is_dir() else [p])
    return out_files


def _readme(out: Path, samples: tuple[Sample, ...]) -> str:
    lines = [
        '# Sample logs',
        '',
        'Small simulated survey logs made by this project\'s own floor-plan simulator',
        '(`stsoslam_offline/simulation/floorplan_world.py`, worlds in `worlds.py`), for trying the',
        'tool and for tests. They are regenerated, deterministically, by',
        '',
        '```',
        'python -m stsoslam_offline.simulation.samples        # writes sample_logs/',
        '```',
        '',
        'Try:',
        '',
        '```',
        'stsoslam-offline map sample_logs/corridor.clf -o out/corridor',
        'stsoslam-offline check out/corridor --floorplan sample_logs/corridor.floorplan.geojson',
        'stsoslam-offline evaluate out/corridor --groundtruth sample_logs/corridor.groundtruth.tum',
        '```',
        '',
        'Each log is the same recording in four formats: CARMEN (`.clf`, ROBOTLASER1 + ODOM lines),',
        'ROS 1 bag (`.bag`), ROS 2 bag (`_ros2/` folder) and MCAP (`.mcap`), all with `/scan`',
        '(sensor_msgs/LaserScan) and `/odom` (nav_msgs/Odometry; the bags add `/tf_static`).',
        'Beside each log: its floor plan (`.floorplan.geojson`: GeoJSON in metres with `wall`',
        'features, the surveyed `distance` spans with `name` and `surveyed_mm`, and the `start`',
        'pose), the true robot poses at the scan stamps (`.groundtruth.tum`, TUM format) and the',
        'simulation parameters (`.README.txt`: laser, odometry noise, wheel-slip stretches).',
        '',
        'The data are simulated, not recorded: ranges are exact ray casts against the plan\'s walls',
        'plus Gaussian noise, dropouts (written as range_max, i.e. no return) and, in the mine,',
        'spurious short returns (dust); wheel odometry integrates noisy increments and, in the',
        'mine, over-reports distance by 10-40 % during wheel-slip stretches.',
        '',
        '| sample | world | seed | duration | what |',
        '|---|---|---:|---|---|',
    ]
    for s in samples:
        dur = 'full loop' if s.duration_s is None else f'{s.duration_s:.0f} s'
        lines.append(f'| `{s.name}` | {s.world} | {s.seed} | {dur} | {s.what} |')
    lines += ['', '| file | bytes | sha256 |', '|---|---:|---|']
    total = 0
    for s in samples:
        for p in _files(out, s.name):
            size = p.stat().st_size
            total += size
            lines.append(f'| `{p.relative_to(out)}` | {size} | `{_sha256(p)[:16]}…` |')
    lines += ['', f'Total: {total / 1e6:.2f} MB.', '',
              'Regenerating gives byte-identical CARMEN logs, ROS 1 bags, MCAP files, plans and',
              'ground truth (checked by comparing SHA-256 sums of two generations); the ROS 2 bag',
              "folder's storage file carries a name chosen by the writer, so its name may differ.", '']
    return '\n'.join(lines)


# Compact containers keep the bundle small: a ROS 2 bag with MCAP storage, bz2 chunks in ROS 1.
WRITER_OPTIONS = {'rosbag2': {'storage': 'mcap'}, 'rosbag1': {'compression': 'bz2'}}


def generate(out_dir: str | os.PathLike = DEFAULT_DIR,
             formats: tuple[str, ...] = ('carmen', 'rosbag1', 'rosbag2', 'mcap'),
             samples: tuple[Sample, ...] = SAMPLES) -> dict[str, dict]:
    """Write every sample and ``README.md`` into ``out_dir``.

    Returns:
        ``{sample name: simulate_world's result dict}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    for s in samples:
        results[s.name] = simulate_world(s.world, s.seed, out, formats=formats, duration_s=s.duration_s,
                                         stem=s.name, writer_options=WRITER_OPTIONS)
    text = _readme(out, samples)
    tmp = out / f'.README.md.{os.getpid()}.tmp'
    tmp.write_text(text)
    os.replace(tmp, out / 'README.md')
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='python -m stsoslam_offline.simulation.samples',
                                 description='regenerate the bundled sample logs')
    ap.add_argument('-o', '--out', type=Path, default=DEFAULT_DIR)
    args = ap.parse_args(argv)
    generate(args.out)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
