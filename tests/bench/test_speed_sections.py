"""bench.speed SECTION extras: fixed / per-particle split, before/after table, PythonRobotics rows."""
from __future__ import annotations

from stsoslam_offline.bench.speed import DETAIL_COLUMNS, extra_sections, read_detail_csv
from stsoslam_offline.bench.paper import write_csv


def _rows(a, b, rmse=1.0):
    return [{'algorithm': 'fastslam2', 'particles': P, 'steps': 1000, 'observation_updates': 100,
             'sightings': 200, 'wall_s': a + b * P, 'cpu_s': a + b * P,
             'us_per_particle_sighting': 1e6 * (a + b * P) / (P * 200), 'rmse_m': rmse} for P in (10, 20, 40)]


def test_split_baseline_and_pythonrobotics(tmp_path):
    old = _rows(2.0, 0.02)
    write_csv(tmp_path / 'old.csv', DETAIL_COLUMNS, old)
    assert read_detail_csv(tmp_path / 'old.csv')[1]['particles'] == 20
    (tmp_path / 'pythonrobotics.csv').write_text(
        'implementation,particles,steps,sightings,cpu_s,wall_s,us_per_particle_sighting,us_per_particle_step,'
        'pos_rmse_m\nPythonRobotics FastSLAM 2.0,10,50,300,3.0,3.0,1000,6000,0.5\n'
        'stsoslam-offline FastSLAM 2.0,10,50,300,0.3,0.3,100,600,0.4\n')
    md = extra_sections(tmp_path, _rows(1.0, 0.01), {'steps': 1000, 'observations': 200},
                        ('old code', tmp_path / 'old.csv'))
    assert '| FastSLAM 2.0 | 1.00 | 1000 | 10.0 | 50.00 |' in md        # a = 1 s, b = 10 ms
    assert '| FastSLAM 2.0 | 20 | 2.40 | 1.20 | 2.00× |' in md           # before / after CPU
    assert 'identical' in md
    assert 'ours (FastSLAM 2.0) 10.0× less CPU than PythonRobotics' in md
    assert '10 particles, FastSLAM 2.0: ours 100.0 µs per particle per sighting' in md
    md2 = extra_sections(tmp_path / 'nothing', _rows(1.0, 0.01, 2.0), {'steps': 1000, 'observations': 200},
                         ('old code', tmp_path / 'old.csv'))
    assert '1.000 / 2.000' in md2 and 'PythonRobotics' not in md2


def test_interleaved_ab_runs_both_trees_alternately(tmp_path):
    from pathlib import Path

    from stsoslam_offline.bench.speed import interleaved_ab
    root = Path(__file__).resolve().parents[2]
    rows = interleaved_ab(root, root, tmp_path / 'ab.csv', ['fastslam1'], [3], reps=1,
                          data_dir=tmp_path / 'nowhere', max_steps=150)
    assert [r['code'] for r in rows] == ['before', 'after']
    assert len({r['rmse_m'] for r in rows}) == 1                     # same code, same seed: same run
    assert (tmp_path / 'ab.csv').read_text().startswith('algorithm,particles,rep,code,cpu_s')


def test_fold_section_sets_the_folds_side_by_side():
    from stsoslam_offline.bench.speed import fold_section
    seq, stk = _rows(1.0, 0.02), _rows(1.0, 0.01)
    counts = {'steps': 1000, 'observations': 200}
    assert fold_section({'sequential': seq}, counts) == ''
    md = fold_section({'sequential': seq, 'stacked': stk}, counts)
    assert '| FastSLAM 2.0 | 40 | 1.80 | 1.40 | 1.29× |' in md         # 1 + 0.02·40 vs 1 + 0.01·40
    assert '| FastSLAM 2.0 | stacked | 1.00 | 1000 | 50.00 |' in md       # b = 10 ms / 200 sightings
    assert '| FastSLAM 2.0 | sequential | 1.00 | 1000 | 100.00 |' in md


def test_speed_bench_times_both_kernels(tmp_path):
    """``kernels=('numpy', 'numba')``: a variant per kernels value, the same simulated run and
    filter seed, so the RMSE agrees (the kernels follow the reference's path); numba warmed up first."""
    from stsoslam_offline.bench.speed import run_speed_bench
    rows = run_speed_bench(tmp_path / 'sp', algorithms=['fastslam2'], particles=[5], max_steps=400,
                           data_dir=tmp_path / 'nowhere', kernels=('numpy', 'numba'))
    numba = read_detail_csv(tmp_path / 'sp' / 'speed_detail_numba.csv')
    assert len(rows) == len(numba) == 1
    assert numba[0]['rmse_m'] == rows[0]['rmse_m'] or \
        abs(numba[0]['rmse_m'] - float(rows[0]['rmse_m'])) < 1e-6 * float(rows[0]['rmse_m'])
    md = (tmp_path / 'sp' / 'SECTION.md').read_text()
    assert '`filter.kernels = numpy`' in md and 'numpy vs numba' in md and 'compiled or loaded' in md


def test_kernel_compile_times_in_child_processes(tmp_path):
    """Both children load the kernels (numba's default cache: compiled at most once, by the first)."""
    from stsoslam_offline.bench.speed import kernel_compile_times
    rows = kernel_compile_times(tmp_path / 'compile.csv', fresh=False)
    assert [r['cache'] for r in rows] == ['default', 'default'] and rows[0]['kernels'] == 8
    assert all(r['cpu_s'] > 0 and r['import_wall_s'] > 0 for r in rows)
    assert rows[1]['cpu_s'] < 2.0                            # loaded from the cache, not compiled
    assert (tmp_path / 'compile.csv').read_text().startswith('cache,kernels,wall_s,cpu_s')
