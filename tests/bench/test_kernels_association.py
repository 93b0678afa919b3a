"""bench.kernels_association's CSV and section; bench.repeated_log's closing motion."""
from __future__ import annotations

import numpy as np

from stsoslam_offline import geometry
from stsoslam_offline.bench.kernels_association import _append, section
from stsoslam_offline.bench.repeated_log import closing_from_trajectory


def test_section_from_csv(tmp_path):
    csv_path = tmp_path / 'k.csv'
    rows = []
    for k, step, assoc in (('numpy', 10.0, 4.0), ('numba', 8.0, 2.0)):
        rows += [{'measurement': 'replay', 'kernels': k, 'stage': 'filter_step', 'cpu_s': step,
                  'wall_s': step, 'calls': 100},
                 {'measurement': 'replay', 'kernels': k, 'stage': 'associate', 'cpu_s': assoc,
                  'wall_s': assoc, 'calls': 100}]
    _append(csv_path, rows)
    _append(csv_path, [{'measurement': 'map_run', 'kernels': 'numba', 'seed': 1, 'cpu_s': 60.0,
                        'wall_s': 61.0, 'calls': 600, 'value': 0.04,
                        'note': 'relations; calls: landmarks; trajectory.tum=ab'}])
    md = section(csv_path)
    assert '| **whole filter step** | 100 | 10.00 | 8.00 | 1.25× |' in md
    assert '| associate | 100 | 4.00 | 2.00 | 2.00× |' in md
    assert '| numba | 1 | 60.0 | 61.0 | 0.040 | 600 |' in md
    assert csv_path.read_text().count('\n') == 6          # header + 5 rows, appended


def test_closing_from_trajectory(tmp_path):
    first = np.array([1.0, 2.0, 0.3])
    last = np.array([-4.0, 0.5, 2.0])
    yaw = np.array([first[2], 0.0, last[2]])
    tum = np.column_stack(([0.0, 1.0, 2.0], [first[0], 0.0, last[0]], [first[1], 0.0, last[1]],
                           np.zeros(3), np.zeros(3), np.zeros(3), np.sin(yaw / 2), np.cos(yaw / 2)))
    np.savetxt(tmp_path / 't.tum', tum)
    c = closing_from_trajectory(tmp_path / 't.tum')
    np.testing.assert_allclose(geometry.compose(last, c), first, atol=1e-12)
