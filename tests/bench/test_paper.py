"""The paper study, the speed and the mismatch benches: files, columns, pairing, and (with the real
filters) accuracy on a short seeded simulation."""
from __future__ import annotations

import csv
import importlib
from pathlib import Path

import numpy as np
import pytest

from stsoslam_offline.bench.mismatch import run_mismatch_bench
from stsoslam_offline.bench.paper import (RMSE_COLUMNS, RUNTIME_COLUMNS, run_estimator, run_paper_bench)
from stsoslam_offline.bench.speed import run_speed_bench
from stsoslam_offline.bench.stats import paired_ci
from stsoslam_offline.simulation.acfr import generated_world, paper_config, simulate

from .standin import standin_factory


def _read(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline='') as fh:
        rows = list(csv.DictReader(fh))
    with open(path, newline='') as fh:
        header = next(csv.reader(fh))
    return header, rows


def _real_filters() -> bool:
    try:
        mod = importlib.import_module('stsoslam_offline.filters')
    except ImportError:
        return False
    return all(a in getattr(mod, 'FILTERS', {}) for a in ('fastslam1', 'fastslam2', 'cdfastslam', 'stsoslam'))


needs_filters = pytest.mark.skipif(not _real_filters(), reason='filters.FILTERS not available yet')


def _check_paper_outputs(out: Path, res: dict, algorithms: tuple[str, ...]) -> None:
    for name in ('rmse_by_noise.csv', 'rmse_by_particles.csv', 'runtime.csv', 'error_over_time.csv',
                 'comparisons.csv', 'runs.csv', 'summary.md', 'fig8_error_over_time.png', 'fig9_rmse_by_noise.png',
                 'fig10_rmse_by_particles.png', 'fig11_error_by_particles.png', 'fig12_runtime.png'):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    header, rows = _read(out / 'rmse_by_noise.csv')
    assert header == RMSE_COLUMNS
    assert len(rows) == 4 * len(algorithms)
    assert {(r['sigma_r_m'], r['sigma_b_deg']) for r in rows} == {('0.1', '3'), ('0.3', '3'), ('0.4', '5'), ('0.4', '8')}
    for r in rows:
        assert float(r['ci95_low_m']) <= float(r['rmse_mean_m']) <= float(r['ci95_high_m'])
        assert int(r['runs']) == 2 and float(r['rmse_mean_m']) > 0
    header, rows = _read(out / 'rmse_by_particles.csv')
    assert header == RMSE_COLUMNS and {r['particles'] for r in rows} == {'10', '20', '40'}
    header, rows = _read(out / 'runtime.csv')
    assert header == RUNTIME_COLUMNS and all(float(r['wall_s']) > 0 for r in rows)
    header, rows = _read(out / 'error_over_time.csv')
    assert header[:6] == ['algorithm', 'particles', 'step', 'time_s', 'error_mean_m', 'error_std_m']
    assert float(rows[0]['error_mean_m']) == 0.0      # every estimator starts at the true pose
    summary = (out / 'summary.md').read_text()
    assert 'QUICK MODE' in summary and 'Fig. 9' in summary and 'paired' in summary.lower()
    assert set(res['claims']) >= {'fig9_stsoslam_lowest_at_every_level', 'fig10_knee_near_40'}


def test_quick_paper_bench_writes_every_file(tmp_path):
    res = run_paper_bench(tmp_path, quick=True, jobs=2, factory=standin_factory)
    _check_paper_outputs(tmp_path, res, ('fastslam2', 'cdfastslam', 'stsoslam'))
    # the stand-in ignores the algorithm name: paired runs must then give identical RMSEs
    _, rows = _read(tmp_path / 'runs.csv')
    by = {}
    for r in rows:
        by.setdefault((r['sigma_r_m'], r['sigma_b_deg'], r['particles'], r['run']), set()).add(r['rmse_m'])
    assert all(len(v) == 1 for v in by.values())
    assert res['claims']['fig9_stsoslam_lowest_at_every_level'] == 'not shown'


def test_generated_world_is_announced(tmp_path):
    res = run_paper_bench(tmp_path, quick=True, jobs=1, data_dir=tmp_path / 'nowhere', factory=standin_factory,
                          noise_levels=[(0.4, 5.0)], particle_counts=[20], algorithms=('stsoslam',))
    assert 'generated' in res['world']
    assert 'NOT the paper' in (tmp_path / 'summary.md').read_text()


def test_quick_mismatch_and_speed_benches(tmp_path):
    res = run_mismatch_bench(tmp_path / 'mm', runs=2, quick=True, jobs=2, factory=standin_factory,
                             algorithms=('fastslam2', 'stsoslam'))
    header, rows = _read(tmp_path / 'mm' / 'mismatch_rmse.csv')
    assert header[0] == 'scenario' and header[1:] == RMSE_COLUMNS
    assert set(res['claims']) == {'noise_x2_stsoslam_best', 'wheel_slip_stsoslam_best', 'outliers_stsoslam_best'}
    assert all(v == 'not shown' for v in res['claims'].values())     # identical estimators cannot differ
    rm = {(r['scenario'], r['algorithm']): float(r['rmse_mean_m']) for r in rows}
    # dead reckoning is hurt by doubled control noise and by slip, not by observation outliers
    assert rm[('noise_x2', 'stsoslam')] > rm[('matched', 'stsoslam')]
    assert rm[('outliers', 'stsoslam')] == pytest.approx(rm[('matched', 'stsoslam')])
    _, nees_rows = _read(tmp_path / 'mm' / 'mismatch_nees.csv')
    assert {r['scenario'] for r in nees_rows} == {'matched', 'noise_x2', 'wheel_slip', 'outliers'}
    assert all(float(r['anees_median']) > 0 for r in nees_rows)
    assert (tmp_path / 'mm' / 'summary.md').is_file() and (tmp_path / 'mm' / 'mismatch_nees.png').is_file()
    rows = run_speed_bench(tmp_path / 'sp', algorithms=['dr'], particles=[10, 40], max_steps=300,
                           factory=standin_factory)
    header, srows = _read(tmp_path / 'sp' / 'speed.csv')
    assert header == ['algorithm', 'particles', 'steps', 'wall_s'] and len(srows) == 2
    assert all(int(r['steps']) == 300 for r in srows)
    assert (tmp_path / 'sp' / 'SECTION.md').read_text().startswith('### Speed')


def test_standin_with_zero_noise_reproduces_the_truth():
    """The harness feeds controls and observations in the right order: with the true controls and a
    noise-free dead reckoning the estimate is the truth (RMSE ~ 0)."""
    world = generated_world(0)
    cfg = paper_config(max_steps=800, sigma_v_mps=0.0, sigma_g_deg=0.0)
    sim = simulate(world, cfg, 0)
    np.testing.assert_allclose(sim.controls, sim.true_controls)
    r = run_estimator(sim, 'dr', 5, 0, factory=standin_factory)
    assert not r.failed and r.rmse_m < 1e-9


@needs_filters
@pytest.mark.slow
def test_end_to_end_filters_on_a_short_seeded_simulation():
    """Each estimator's RMSE stays below a bound; STSOSLAM (known association) is not worse than
    FastSLAM 1.0 over paired runs."""
    world = generated_world(0)
    cfg = paper_config(max_steps=1200)
    res = {a: [] for a in ('fastslam1', 'fastslam2', 'cdfastslam', 'stsoslam')}
    dr = []
    for i in range(3):
        sim = simulate(world, cfg, i)
        dr.append(run_estimator(sim, 'dr', 20, i, factory=standin_factory).rmse_m)
        for a in res:
            r = run_estimator(sim, a, 20, i)
            assert not r.failed, r.failed
            res[a].append(r.rmse_m)
    for a, v in res.items():
        assert np.mean(v) < 2.5, (a, v)
    # landmarks must help: FastSLAM 2.0 beats dead reckoning fed the same noisy controls
    assert np.mean(res['fastslam2']) < np.mean(dr), (res['fastslam2'], dr)
    # STSOSLAM is not significantly worse than FastSLAM 1.0 on the same paired runs
    c = paired_ci(res['stsoslam'], res['fastslam1'])
    assert c.verdict != 'higher', (res['stsoslam'], res['fastslam1'])


@needs_filters
@pytest.mark.slow
def test_quick_paper_bench_with_the_real_filters(tmp_path):
    """The CI version of the study with the real estimators: every file, right columns.

    Its run time is a benchmark figure (the study records ``wall_s``), not asserted here.
    """
    res = run_paper_bench(tmp_path, quick=True, jobs=2)
    _check_paper_outputs(tmp_path, res, ('fastslam2', 'cdfastslam', 'stsoslam'))
    _, rows = _read(tmp_path / 'runs.csv')
    assert all(r['failed'] == '' for r in rows)
    assert all(0.0 < float(r['rmse_m']) < 10.0 for r in rows)


@needs_filters
def test_task_cache_resumes_without_rerunning(tmp_path):
    from stsoslam_offline.bench.paper import Task, run_tasks
    world = generated_world(0)
    tasks = [Task(world, paper_config(max_steps=200), i, 'fastslam1', 5, key=('fastslam1', i)) for i in range(2)]
    lines: list[str] = []
    first, _ = run_tasks(tasks, jobs=1, progress=lines.append, cache_dir=tmp_path)
    assert len(lines) == 2 and len(list(tmp_path.glob('*.pkl'))) == 2
    lines.clear()
    again, _ = run_tasks(tasks, jobs=1, progress=lines.append, cache_dir=tmp_path)
    assert lines == []
    assert [again[k].rmse_m for k in sorted(again)] == [first[k].rmse_m for k in sorted(first)]


def test_deadline_summarises_the_whole_runs_that_finished(tmp_path, monkeypatch):
    """Run-major order + deadline: with time for exactly the tasks of run 0, the files hold run 0
    only and summary.md says 1 of 2 planned runs."""
    import types
    import time as _time
    from stsoslam_offline.bench import paper
    per_run = 4 * 3 + 2 * 3          # quick: 4 levels x 3 estimators at 20 particles + 10 and 40 particles
    calls = {'n': 0}

    def fake_time():
        calls['n'] += 1
        return 0.0 if calls['n'] <= per_run + 1 else 1e12

    monkeypatch.setattr(paper, 'time', types.SimpleNamespace(time=fake_time, perf_counter=_time.perf_counter,
                                                             process_time=_time.process_time))
    res = run_paper_bench(tmp_path, runs=2, quick=True, jobs=1, factory=standin_factory, deadline=1.0)
    assert res['runs_complete'] == 1 and res['sweep_runs_complete'] == 1
    _, rows = _read(tmp_path / 'rmse_by_noise.csv')
    assert {r['runs'] for r in rows} == {'1'}
    assert 'Stopped at its deadline: 1 of 2 planned runs' in (tmp_path / 'summary.md').read_text()


def test_deadline_already_past_without_results_is_an_error(tmp_path):
    from stsoslam_offline.errors import StsoslamError
    with pytest.raises(StsoslamError, match='no run finished'):
        run_paper_bench(tmp_path, runs=2, quick=True, jobs=1, factory=standin_factory, deadline=0.0)


@needs_filters
def test_recheck_runs_recomputes_committed_runs(tmp_path):
    """recheck_runs reproduces a study's own runs.csv (same code: identical RMSE and resampling
    counts) and reports a changed committed value as a relative difference."""
    import csv
    from stsoslam_offline.bench.paper import recheck_runs
    run_paper_bench(tmp_path, runs=1, quick=True, jobs=1, algorithms=('fastslam2',),
                    noise_levels=[(0.4, 5.0)], particle_counts=[10])
    rows = recheck_runs(tmp_path / 'runs.csv', runs=(0,), jobs=1)
    assert rows and all(r['rel_diff'] < 5e-6 and r['resamples_now'] == r['resamples_committed'] for r in rows)
    with open(tmp_path / 'runs.csv', newline='') as fh:
        data = list(csv.DictReader(fh))
    data[0]['rmse_m'] = str(2.0 * float(data[0]['rmse_m']))
    with open(tmp_path / 'runs.csv', 'w', newline='') as fh:
        w = csv.DictWriter(fh, list(data[0]))
        w.writeheader()
        w.writerows(data)
    changed = recheck_runs(tmp_path / 'runs.csv', runs=(0,), jobs=1)
    assert max(r['rel_diff'] for r in changed) == pytest.approx(0.5, rel=1e-4)
