"""Batch machinery (issue 6): inputs, manifests, naming, index, resumption, failures,
worker deaths on the local pool and on a real Dask LocalCluster.

Most tests inject a task that runs the real ``batch.map_task`` with ``mapjob.run_map``
swapped (inside the worker process) for a small fake that writes a run folder the way
``run_map`` does; the integration tests at the end map the real sample logs.
"""
from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import pytest
from conftest import short_sample_copy

from stsoslam_offline import batch, mapjob
from stsoslam_offline.batch_inputs import collect_items, read_manifest, relations_for, run_name_for
from stsoslam_offline.config import SlamConfig, replace
from stsoslam_offline.errors import ConfigError, Interrupted, OutputError, StsoslamError


# --------------------------------------------------------------------------- fake run_map

def _fake_run_map(log_path, out, cfg, *, force=False, progress=None, should_stop=None,
                  relations=None, groundtruth=None, floorplan=None):
    """Stands in for mapjob.run_map: same folder protocol, trivial 'mapping'.

    The log's text decides: 'bad' → a located input error, 'bug' → a ValueError,
    'slow' → polls should_stop for up to 20 s, otherwise writes a straight trajectory
    with as many poses as the log has lines.
    """
    log_path, out = Path(log_path), Path(out)
    if not log_path.exists():
        raise StsoslamError(f'{log_path}: no such file or folder')
    text = log_path.read_text()
    work = mapjob.prepare_output(out, force)
    try:
        if 'bad' in text:
            raise StsoslamError(f'{log_path}:3: FLASER with 180 readings needs 189 fields,\n got 7')
        if 'bug' in text:
            raise ValueError('boom')
        if 'slow' in text:
            t_end = time.monotonic() + 20
            while time.monotonic() < t_end:
                if should_stop is not None and should_stop():
                    from stsoslam_offline.errors import Interrupted as Intr
                    raise Intr('interrupted: the run was stopped before the end of the log')
                time.sleep(0.02)
        n = len(text.splitlines())
        (work / 'trajectory.tum').write_text(''.join(f'{i}.0 {i * 0.5} 0 0 0 0 0 1\n' for i in range(n)))
        (work / 'map.png').write_bytes(b'\x89PNG fake')
        (work / 'report.html').write_text('<html></html>')
        summary = {'input': {'path': str(log_path), 'sha256': mapjob.input_checksum(log_path)},
                   'config_sha256': mapjob.config_checksum(cfg), 'seed': cfg.filter.seed,
                   'counts': {'scans': n, 'updates': n // 2, 'landmarks': 3},
                   'timings_s': {'total_s': 0.01}, 'pid': os.getpid()}
        if relations is not None:
            summary['relations'] = {'translational_m': {'mean': 0.1, 'std': 0.0},
                                    'rotational_deg': {'mean': 1.5, 'std': 0.0}, 'relations_used': 2}
        if floorplan is not None:
            summary['distance_checks'] = {'summary': {'found': 2, 'total': 3, 'rmse_mm': 12.0}}
        mapjob.atomic_write_text(work / 'run.json', json.dumps(summary))
        mapjob.finish_output(work, out)
        return summary
    except BaseException as err:
        mapjob.mark_partial(work, str(err))
        raise


def fake_task(spec: dict) -> dict:
    """The real map_task with run_map faked for this call only (Dask workers live on across
    tests: a lasting patch would fake the real-log runs that follow)."""
    real = mapjob.run_map
    mapjob.run_map = _fake_run_map
    try:
        return batch.map_task(spec)
    finally:
        mapjob.run_map = real


def dying_task(spec: dict) -> dict:
    """Kills its worker process the first time it meets a log with a '<log>.die-once' marker
    (renamed away atomically, so exactly one attempt dies), then behaves like fake_task."""
    marker = Path(spec['log'] + '.die-once')
    try:
        os.rename(marker, str(marker) + '.died')
    except FileNotFoundError:
        return fake_task(spec)
    os._exit(17)


def _logs(tmp_path: Path, texts: dict[str, str]) -> list[Path]:
    out = []
    for name, text in texts.items():
        p = tmp_path / 'logs' / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        out.append(p)
    return out


def _run_dirs(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir())


# --------------------------------------------------------------------------- inputs

def test_run_names_are_stable_and_distinct_for_same_stem(tmp_path):
    a = tmp_path / 'a' / 'run.bag'
    b = tmp_path / 'b' / 'run.bag'
    assert run_name_for(a) != run_name_for(b)
    assert run_name_for(a) == run_name_for(a)
    assert run_name_for(a).startswith('run-')
    assert run_name_for(tmp_path / 'x y#.log.gz').startswith('x_y-')


def test_folder_search_finds_every_format_and_ros2_folders(tmp_path):
    root = tmp_path / 'campaign'
    for rel in ('a.clf', 'sub/b.log', 'sub/c.log.gz', 'd.bag', 'e.mcap', 'notes.txt',
                'sub/deep/f.gz', 'archive.tar.gz', '.hidden.clf', 'README.txt', 'g.db3'):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b'x')
    bag2 = root / 'ros2run'
    bag2.mkdir()
    (bag2 / 'metadata.yaml').write_text('rosbag2_bagfile_information: {}\n')
    (bag2 / 'ros2run_0.db3').write_bytes(b'')
    items = collect_items([root], SlamConfig())
    names = sorted(Path(i.log).name for i in items)
    assert names == ['a.clf', 'b.log', 'c.log.gz', 'd.bag', 'e.mcap', 'f.gz', 'g.db3', 'ros2run']


def test_duplicates_are_mapped_once_and_output_root_is_not_searched(tmp_path):
    (a,) = _logs(tmp_path, {'a.clf': 'x\n'})
    root = tmp_path / 'logs' / 'out'
    (root / 'old').mkdir(parents=True)
    (root / 'old' / 'z.clf').write_text('x\n')
    items = collect_items([a, tmp_path / 'logs', a], SlamConfig(), exclude=root)
    assert [i.log.name for i in items] == ['a.clf']


def test_csv_manifest_with_overrides_and_relative_paths(tmp_path):
    _logs(tmp_path, {'a.clf': 'x\n', 'b.clf': 'x\n'})
    m = tmp_path / 'logs' / 'survey.csv'
    m.write_text('log,floorplan,relations,config\n'
                 '# a comment line\n'
                 'a.clf,plan.geojson,,filter.num_particles=7;filter.seed=3\n'
                 'b.clf,,b.relations,\n')
    items = read_manifest(m, SlamConfig())
    assert [i.log.name for i in items] == ['a.clf', 'b.clf']
    assert items[0].floorplan == tmp_path / 'logs' / 'plan.geojson'
    assert items[0].overrides == {'filter': {'num_particles': 7, 'seed': 3}}
    assert items[1].relations == tmp_path / 'logs' / 'b.relations'
    assert items[1].overrides == {}
    assert items[0].origin.endswith('survey.csv:3')


def test_yaml_manifest_mapping_overrides_and_line_numbers(tmp_path):
    _logs(tmp_path, {'a.clf': 'x\n', 'b.clf': 'x\n'})
    m = tmp_path / 'logs' / 'survey.yaml'
    m.write_text('logs:\n'
                 '  - a.clf\n'
                 '  - log: b.clf\n'
                 '    groundtruth: b.tum\n'
                 '    config: {filter: {num_particles: 5}, map.resolution_m: 0.1}\n')
    items = read_manifest(m, SlamConfig())
    assert items[0].overrides == {}
    assert items[1].groundtruth == tmp_path / 'logs' / 'b.tum'
    assert items[1].overrides == {'filter': {'num_particles': 5}, 'map': {'resolution_m': 0.1}}
    assert items[1].origin.endswith('survey.yaml:3')


def test_manifest_errors_name_file_and_line(tmp_path):
    m = tmp_path / 'm.csv'
    m.write_text('log,config\na.clf,\nb.clf,filter.num_partcles=3\n')
    with pytest.raises(ConfigError, match=r"m\.csv:3: unknown config key 'filter\.num_partcles'; "
                                          r"did you mean 'filter\.num_particles'"):
        read_manifest(m, SlamConfig())
    m.write_text('path,config\na.clf,\n')
    with pytest.raises(StsoslamError, match=r"m\.csv:1: the header needs a 'log' column"):
        read_manifest(m, SlamConfig())
    y = tmp_path / 'm.yaml'
    y.write_text('- a.clf\n- log: b.clf\n  floorplna: p.geojson\n')
    with pytest.raises(StsoslamError, match=r"m\.yaml:2: unknown manifest column 'floorplna'; "
                                            r"did you mean 'floorplan'"):
        read_manifest(y, SlamConfig())
    y.write_text('- a.clf\n- [unclosed\n')
    with pytest.raises(StsoslamError, match=r'm\.yaml:\d+: invalid YAML'):
        read_manifest(y, SlamConfig())


def test_relations_dir_lookup_strips_suffixes(tmp_path):
    d = tmp_path / 'rel'
    d.mkdir()
    (d / 'intel.relations').write_text('')
    (d / 'corridor.tum').write_text('')
    assert relations_for(Path('/x/intel.orig.bag'), d) == (d / 'intel.relations', None)
    assert relations_for(Path('/x/corridor.clf'), d) == (None, d / 'corridor.tum')
    assert relations_for(Path('/x/other.clf'), d) == (None, None)


def test_missing_input_and_empty_folder_are_errors(tmp_path):
    with pytest.raises(StsoslamError, match='nope.clf: no such file'):
        collect_items([tmp_path / 'nope.clf'], SlamConfig())
    (tmp_path / 'empty').mkdir()
    with pytest.raises(StsoslamError, match='empty: no logs found'):
        collect_items([tmp_path / 'empty'], SlamConfig())


# --------------------------------------------------------------------------- reuse (in-process)

def test_map_task_reuses_matching_run_and_redoes_changed_or_partial(tmp_path, monkeypatch):
    calls = []

    def counting(*a, **k):
        calls.append(a[0])
        return _fake_run_map(*a, **k)

    monkeypatch.setattr(mapjob, 'run_map', counting)
    (log,) = _logs(tmp_path, {'a.clf': 'l1\nl2\nl3\n'})
    out = tmp_path / 'root' / run_name_for(log)
    spec = {'log': str(log), 'out': str(out), 'run': out.name, 'cfg': SlamConfig(), 'force': False}
    r1 = batch.map_task(spec)
    assert (r1['status'], r1['reused'], r1['scans']) == ('ok', False, 3)
    assert r1['path_length_m'] == pytest.approx(1.0)
    assert r1['report'] == f'{out.name}/report.html' and r1['map'] == f'{out.name}/map.png'
    r2 = batch.map_task(spec)
    assert (r2['status'], r2['reused'], len(calls)) == ('ok', True, 1)
    # another effective config: recomputed
    r3 = batch.map_task({**spec, 'cfg': replace(SlamConfig(), filter={'seed': 9})})
    assert (r3['reused'], len(calls)) == (False, 2)
    # changed input bytes: recomputed
    log.write_text('l1\nl2\nl3\nl4\n')
    r4 = batch.map_task({**spec, 'cfg': replace(SlamConfig(), filter={'seed': 9})})
    assert (r4['reused'], r4['scans'], len(calls)) == (False, 4, 3)
    # --force: recomputed even though it matches
    r5 = batch.map_task({**spec, 'cfg': replace(SlamConfig(), filter={'seed': 9}), 'force': True})
    assert (r5['reused'], len(calls)) == (False, 4)
    # an interrupted run (PARTIAL marker) is never taken for finished
    (out / mapjob.PARTIAL_MARKER).write_text('unfinished\n')
    r6 = batch.map_task({**spec, 'cfg': replace(SlamConfig(), filter={'seed': 9})})
    assert (r6['reused'], len(calls)) == (False, 5)
    assert not (out / mapjob.PARTIAL_MARKER).exists()
    # a run folder without run.json is redone too
    (out / 'run.json').unlink()
    r7 = batch.map_task({**spec, 'cfg': replace(SlamConfig(), filter={'seed': 9})})
    assert (r7['reused'], len(calls)) == (False, 6)
    # asking for relations that the finished run lacks: redone
    rel = tmp_path / 'a.relations'
    rel.write_text('')
    r8 = batch.map_task({**spec, 'cfg': replace(SlamConfig(), filter={'seed': 9}), 'relations': str(rel)})
    assert (r8['reused'], r8['relations_trans_m'], len(calls)) == (False, 0.1, 7)


def test_map_task_turns_errors_into_one_line_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(mapjob, 'run_map', _fake_run_map)
    bad, bug = _logs(tmp_path, {'bad.clf': 'bad\n', 'bug.clf': 'bug\n'})
    for log, pat in ((bad, r'bad\.clf:3: FLASER with 180 readings needs 189 fields, got 7$'),
                     (bug, r'^internal error \(a bug\): ValueError: boom$')):
        out = tmp_path / 'root' / run_name_for(log)
        row = batch.map_task({'log': str(log), 'out': str(out), 'run': out.name,
                              'cfg': SlamConfig(), 'force': False})
        assert row['status'] == 'failed' and not row['reused']
        assert '\n' not in row['error']
        import re
        assert re.search(pat, row['error']), row['error']
        assert not out.exists() and (out.parent / (out.name + '.partial') / 'PARTIAL').is_file()


# --------------------------------------------------------------------------- local pool

def test_local_batch_isolates_failures_and_writes_index(tmp_path):
    logs = _logs(tmp_path, {'a.clf': '1\n2\n', 'bad.clf': 'bad\n', 'c.clf': '1\n2\n3\n'})
    root = tmp_path / 'root'
    lines: list[str] = []
    res = batch.run_batch(logs, root, SlamConfig(), jobs=2,
                          progress=lines.append, task=fake_task)
    rows = res['rows']
    assert [Path(r['log']).name for r in rows] == ['a.clf', 'bad.clf', 'c.clf']
    assert [r['status'] for r in rows] == ['ok', 'failed', 'ok']
    assert (res['ok'], res['failed'], res['reused']) == (2, 1, 0)
    assert 'bad.clf:3:' in rows[1]['error']
    assert rows[2]['scans'] == 3
    assert sum('[3/3]' in ln for ln in lines) == 1
    # index files: one row per log, CSV columns, JSON rows, HTML links
    with open(root / 'index.csv', newline='') as fh:
        table = list(csv.DictReader(fh))
    assert [t['status'] for t in table] == ['ok', 'failed', 'ok']
    assert table[0]['reused'] == 'false' and table[0]['report'].endswith('/report.html')
    assert float(table[2]['path_length_m']) == pytest.approx(1.0)
    assert {'log', 'status', 'reused', 'error', 'duration_s', 'scans', 'path_length_m',
            'checks_rmse_mm', 'relations_trans_m', 'report', 'map'} <= set(table[0])
    js = json.loads((root / 'index.json').read_text())
    assert len(js['rows']) == 3 and js['rows'][1]['status'] == 'failed'
    html_text = (root / 'index.html').read_text()
    assert html_text.count(f'href="{rows[0]["run"]}/report.html"') == 1
    assert '2 of 3 logs ok' in html_text
    assert not list(root.glob('.index*')), 'temporary index files left behind'

    # rerun: finished runs reused, the failed one retried (and still failing)
    res2 = batch.run_batch(logs, root, SlamConfig(), jobs=2, task=fake_task)
    assert [r['reused'] for r in res2['rows']] == [True, False, True]
    assert [r['status'] for r in res2['rows']] == ['ok', 'failed', 'ok']
    res3 = batch.run_batch(logs, root, SlamConfig(), jobs=1, force=True, task=fake_task)
    assert [r['reused'] for r in res3['rows']] == [False, False, False]


def test_local_worker_death_is_retried_without_loss_or_duplicates(tmp_path):
    logs = _logs(tmp_path, {f'l{i}.clf': '1\n' * (i + 1) for i in range(4)})
    (tmp_path / 'logs' / 'l1.clf.die-once').write_text('')
    root = tmp_path / 'root'
    lines: list[str] = []
    res = batch.run_batch(logs, root, SlamConfig(), jobs=2, task=dying_task, progress=lines.append)
    assert [r['status'] for r in res['rows']] == ['ok'] * 4
    assert [r['scans'] for r in res['rows']] == [1, 2, 3, 4]
    assert (tmp_path / 'logs' / 'l1.clf.die-once.died').exists()
    assert any('worker process died' in ln for ln in lines)
    assert _run_dirs(root) == sorted(run_name_for(p) for p in logs)   # no .partial left
    assert len(json.loads((root / 'index.json').read_text())['rows']) == 4


def test_local_log_that_always_kills_its_worker_is_reported_failed(tmp_path):
    logs = _logs(tmp_path, {'ok.clf': '1\n', 'crash.clf': '1\n'})
    root = tmp_path / 'root'

    res = batch.run_batch(logs, root, SlamConfig(), jobs=1, task=always_dying_task)
    by = {Path(r['log']).name: r for r in res['rows']}
    assert by['ok.clf']['status'] == 'ok'
    assert by['crash.clf']['status'] == 'failed'
    assert 'worker process died 3 times' in by['crash.clf']['error']


def always_dying_task(spec: dict) -> dict:
    if spec['log'].endswith('crash.clf'):
        os._exit(9)
    return fake_task(spec)


def test_stop_request_interrupts_leaves_partial_and_writes_index(tmp_path):
    logs = _logs(tmp_path, {'slow1.clf': 'slow\n', 'slow2.clf': 'slow\n', 'slow3.clf': 'slow\n'})
    root = tmp_path / 'root'
    t_stop = time.monotonic() + 1.5
    t0 = time.monotonic()
    with pytest.raises(Interrupted, match='batch interrupted: 0 of 3'):
        batch.run_batch(logs, root, SlamConfig(), jobs=2, task=fake_task,
                        should_stop=lambda: time.monotonic() > t_stop)
    assert time.monotonic() - t0 < 8.0
    rows = json.loads((root / 'index.json').read_text())['rows']
    assert [r['status'] for r in rows] == ['failed'] * 3
    assert all('interrupted' in r['error'] for r in rows)
    for p in logs:
        out = root / run_name_for(p)
        assert not mapjob.is_complete(out)
    partial = [p for p in root.iterdir() if p.name.endswith('.partial')]
    assert partial and all((p / 'PARTIAL').is_file() for p in partial)
    # a rerun completes them (the fake 'slow' run takes ~20 s unless stopped: swap the logs)
    for p in logs:
        p.write_text('1\n')
    res = batch.run_batch(logs, root, SlamConfig(), jobs=2, task=fake_task)
    assert [r['status'] for r in res['rows']] == ['ok'] * 3
    assert not [p for p in root.iterdir() if p.name.endswith('.partial')]


def test_unwritable_root_is_a_clear_error(tmp_path):
    (log,) = _logs(tmp_path, {'a.clf': '1\n'})
    blocker = tmp_path / 'file'
    blocker.write_text('not a folder')
    with pytest.raises(OutputError, match=r'file/root: cannot create the batch folder'):
        batch.run_batch([log], blocker / 'root', SlamConfig(), jobs=1, task=fake_task)
    assert blocker.read_text() == 'not a folder'


# --------------------------------------------------------------------------- Dask

@pytest.fixture(scope='module')
def dask_client():
    distributed = pytest.importorskip('distributed')
    import logging
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host='127.0.0.1', dashboard_address=None,
                                       silence_logs=logging.ERROR)
    client = distributed.Client(cluster)
    yield client
    client.close()
    cluster.close()


def test_dask_worker_death_is_rescheduled_nothing_lost_or_duplicated(tmp_path, dask_client):
    logs = _logs(tmp_path, {f'd{i}.clf': '1\n' * (i + 1) for i in range(5)} | {'bad.clf': 'bad\n'})
    (tmp_path / 'logs' / 'd2.clf.die-once').write_text('')
    root = tmp_path / 'root'
    res = batch.run_batch(logs, root, SlamConfig(), task=dying_task, dask_client=dask_client)
    rows = res['rows']
    assert [Path(r['log']).name for r in rows] == [p.name for p in logs]
    assert [r['status'] for r in rows] == ['ok'] * 5 + ['failed']
    assert [r['scans'] for r in rows[:5]] == [1, 2, 3, 4, 5]
    assert (tmp_path / 'logs' / 'd2.clf.die-once.died').exists(), 'the worker did not die'
    ok_runs = sorted(run_name_for(p) for p in logs[:5])
    assert sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.endswith('.partial')) == ok_runs
    index = json.loads((root / 'index.json').read_text())['rows']
    assert sorted(r['run'] for r in index) == sorted(run_name_for(p) for p in logs)
    # the same batch again on Dask: every finished run is reused
    res2 = batch.run_batch(logs, root, SlamConfig(), task=fake_task, dask_client=dask_client)
    assert [r['reused'] for r in res2['rows']] == [True] * 5 + [False]


def test_dask_stop_request_reaches_running_tasks(tmp_path, dask_client):
    logs = _logs(tmp_path, {'s1.clf': 'slow\n', 's2.clf': 'slow\n', 's3.clf': 'slow\n'})
    root = tmp_path / 'root'
    t_stop = time.monotonic() + 1.5
    t0 = time.monotonic()
    with pytest.raises(Interrupted, match='batch interrupted: 0 of 3'):
        batch.run_batch(logs, root, SlamConfig(), task=fake_task, dask_client=dask_client,
                        should_stop=lambda: time.monotonic() > t_stop)
    # the fake run polls should_stop (a scheduler Event, asked every 0.5 s) and stops;
    # without the event each task would run for 20 s
    assert time.monotonic() - t0 < 8.0
    rows = json.loads((root / 'index.json').read_text())['rows']
    assert [r['status'] for r in rows] == ['failed'] * 3
    assert sum('interrupted' in r['error'] for r in rows) == 3
    assert not any(mapjob.is_complete(root / run_name_for(p)) for p in logs)
    # the runs that had started are left marked partial (how many started depends on how
    # many workers are up: the previous test killed one and its nanny restarts it)
    partial = [p for p in root.iterdir() if p.name.endswith('.partial')]
    assert partial and all((p / 'PARTIAL').is_file() for p in partial)


# --------------------------------------------------------------------------- real sample logs

REPO = Path(__file__).resolve().parents[1]


def test_real_log_local_dask_and_direct_runs_are_byte_identical(tmp_path, dask_client):
    log = short_sample_copy(tmp_path / 'in')
    cfg = SlamConfig()
    res_l = batch.run_batch([log], tmp_path / 'local', cfg, jobs=1)
    res_d = batch.run_batch([log], tmp_path / 'dask', cfg, dask_client=dask_client)
    (row_l,), (row_d,) = res_l['rows'], res_d['rows']
    assert (row_l['status'], row_d['status']) == ('ok', 'ok'), (row_l['error'], row_d['error'])
    assert row_l['run'] == row_d['run'] == run_name_for(log)
    assert row_l['scans'] == row_d['scans'] > 0
    direct = tmp_path / 'direct'
    mapjob.run_map(log, direct, cfg)
    for name in ('trajectory.tum', 'landmarks.geojson'):
        a = (tmp_path / 'local' / row_l['run'] / name).read_bytes()
        b = (tmp_path / 'dask' / row_d['run'] / name).read_bytes()
        c = (direct / name).read_bytes()
        assert a == b == c, f'{name} differs between local, Dask and a direct run'
    # resumable: the same batch again reuses the finished run without touching it
    run_json = tmp_path / 'local' / row_l['run'] / 'run.json'
    mtime = run_json.stat().st_mtime_ns
    again = batch.run_batch([log], tmp_path / 'local', cfg, jobs=1)
    assert [(r['status'], r['reused']) for r in again['rows']] == [('ok', True)]
    assert run_json.stat().st_mtime_ns == mtime
    assert again['rows'][0]['scans'] == row_l['scans']


def test_cli_batch_exit_code_and_index_with_one_bad_log(tmp_path, capsys):
    from stsoslam_offline import cli
    good = short_sample_copy(tmp_path / 'in')
    src = good
    bad = tmp_path / 'in' / 'broken.clf'
    bad.write_text('FLASER 180 1.0 2.0\nODOM x y\n')
    root = tmp_path / 'root'
    rc = cli.main(['-q', 'batch', str(tmp_path / 'in'), '-o', str(root), '--jobs', '2'])
    out = capsys.readouterr().out
    assert rc == 2
    assert 'batch: 1/2 ok, 0 reused' in out
    with open(root / 'index.csv', newline='') as fh:
        table = {Path(r['log']).name: r for r in csv.DictReader(fh)}
    assert table[src.name]['status'] == 'ok' and table['broken.clf']['status'] == 'failed'
    assert 'broken.clf' in table['broken.clf']['error']
    assert mapjob.is_complete(root / table[src.name]['run'])
    assert not (root / table['broken.clf']['run']).exists()
    # only the good log → exit 0, reused
    rc = cli.main(['-q', 'batch', str(good), '-o', str(root)])
    assert rc == 0
    assert 'batch: 1/1 ok, 1 reused' in capsys.readouterr().out


def test_scheduler_local_starts_and_closes_its_own_cluster(tmp_path):
    pytest.importorskip('distributed')
    logs = _logs(tmp_path, {'a.clf': '1\n2\n', 'b.clf': 'bad\n'})
    lines: list[str] = []
    res = batch.run_batch(logs, tmp_path / 'root', SlamConfig(), jobs=1, scheduler='local',
                          task=fake_task, progress=lines.append)
    assert [r['status'] for r in res['rows']] == ['ok', 'failed']
    assert 'Dask (local)' in lines[0]
    assert len({r['pid'] for r in res['rows']}) == 1       # one worker process did both


def test_unreachable_scheduler_is_a_clear_error(tmp_path, monkeypatch):
    pytest.importorskip('distributed')
    import socket
    monkeypatch.setattr(batch, 'CONNECT_TIMEOUT_S', 1.0)
    with socket.socket() as s:           # a loopback port nobody listens on
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    (log,) = _logs(tmp_path, {'a.clf': '1\n'})
    with pytest.raises(StsoslamError, match=rf'--scheduler tcp://127\.0\.0\.1:{port}: cannot reach'):
        batch.run_batch([log], tmp_path / 'root', SlamConfig(), scheduler=f'tcp://127.0.0.1:{port}',
                        task=fake_task)
