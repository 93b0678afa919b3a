"""The mapping bench's rows, CSV and SECTION.md on a small synthetic log (no real data)."""
from __future__ import annotations

import csv
import io

import numpy as np

from stsoslam_offline.bench import mapping as mb
from stsoslam_offline.config import MapConfig
from stsoslam_offline.mapping.occupancy import OccupancyBuilder
from stsoslam_offline.types import Scan


def room_scan(pose, n=180, half=5.02) -> Scan:
    """A 360-degree scan of the square room |x|, |y| <= half from robot ``pose``."""
    x, y, th = pose
    inc = 2 * np.pi / n
    a = th - np.pi + inc * np.arange(n)
    ca, sa = np.cos(a), np.sin(a)
    with np.errstate(divide='ignore'):
        tx = np.where(ca > 0, (half - x) / ca, np.where(ca < 0, (-half - x) / ca, np.inf))
        ty = np.where(sa > 0, (half - y) / sa, np.where(sa < 0, (-half - y) / sa, np.inf))
    return Scan(0.0, np.minimum(tx, ty), -np.pi, inc, 0.05, 30.0)


def test_rows_csv_and_section_agree():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [-1.0, 2.0, 2.0]])
    scans = [room_scan(p, n=180) for p in poses]
    row = mb._render_row('synthetic', scans, poses, 0.5, 0.1, 1)
    assert row['scans'] == 3 and row['beams'] == 540 and row['scans_rendered'] == 3
    assert row['render_cpu_s'] >= 0 and row['cpu_us_per_beam'] >= 0
    text = mb._csv_text(mb.RENDER_COLUMNS, [row])
    back = list(csv.DictReader(io.StringIO(text)))
    assert back[0]['log'] == 'synthetic' and int(back[0]['beams']) == 540
    cfg = MapConfig()
    b = OccupancyBuilder(cfg)
    b.add_many(scans, poses)
    grid = b.grid()
    cons = mb.map_consistency(grid, scans, poses, cfg, every=1)
    assert cons['returns_within_1_cell'] > 0.95          # a perfect room, exact poses
    exports = [{'product': 'map.pgm + map.yaml', 'wall_s': 0.1, 'cpu_s': 0.05, 'bytes': 1234}]
    md = mb._section([row], exports, grid, 100, 1.5, [{'noreturn_beams': 'clear', **cons}])
    assert '| synthetic | 3 | 540 | 0.1 | 1 | 3 |' in md
    assert '| map.pgm + map.yaml | 0.1 | 0.05 | 1,234 |' in md
    assert 'load average 1.5' in md
    assert '| clear | ' in md and 'returns within 1 cell' in md
