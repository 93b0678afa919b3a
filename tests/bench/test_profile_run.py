"""bench.profile_run's stage rules (the innermost matching frame wins; the refinement's own
reading / ICP is reported under 'refine: ...')."""
from stsoslam_offline.bench.profile_run import parse_raw, stage_of

_MAIN = ['run_map (stsoslam_offline/mapjob.py:160)', '_run_into (stsoslam_offline/mapjob.py:219)']
_REFINE = _MAIN + ['refine_run (stsoslam_offline/mapjob.py:400)',
                   'refine_result (stsoslam_offline/posegraph/refine.py:300)']
_ICP = 'icp_point_to_line (stsoslam_offline/frontend/scanmatch.py:465)'


def test_icp_outside_and_inside_the_refinement():
    assert stage_of(_MAIN + ['run_slam (stsoslam_offline/pipeline.py:150)', _ICP]) == 'ICP'
    assert stage_of(_REFINE + [_ICP]) == 'refine: ICP'
    assert stage_of(_REFINE) == 'refine: pose graph (posegraph/)'
    assert stage_of(_REFINE + ['solve (scipy/sparse/linalg.py:1)']) == 'refine: pose graph (posegraph/)'


def test_render_reading_and_other():
    read = 'parse_header (formats/rosbag1_chunks.py:99)'
    assert stage_of(_MAIN + ['render_grid (stsoslam_offline/mapjob.py:430)', read]) == \
        'render: reading the log again'
    assert stage_of(_MAIN + ['run_slam (stsoslam_offline/pipeline.py:150)', read]) == 'reading'
    assert stage_of(['main (somewhere/else.py:1)']) == 'other'


def test_parse_raw_splits_child_processes(tmp_path):
    f = tmp_path / 'raw.txt'
    main = 'process 1:"python";' + ';'.join(_MAIN + [_ICP])
    child = 'process 1:"python";process 2:"python";' + ';'.join(_REFINE)
    f.write_text(f'{main} 7\n{child} 3\nbroken line\n')
    assert parse_raw(f) == {'ICP': 7, '[child] refine: pose graph (posegraph/)': 3}


def test_summarise_run_folders_reads_run_json_and_time_logs(tmp_path):
    import csv
    import json

    from stsoslam_offline.bench.profile_run import summarise_run_folders
    run = tmp_path / 'a'
    run.mkdir()
    (run / 'trajectory.tum').write_text('0 0 0 0 0 0 0 1\n')
    (run / 'run.json').write_text(json.dumps({
        'seed': 1, 'config': {'frontend': {'loop_closure': False}, 'refine': {'posegraph': True}},
        'relations': {'translational_m': {'mean': 0.25, 'n': 9}},
        'timings_s': {'refine_cpu_s': 3.5}, 'counts': {'landmarks': 7}}))
    log = tmp_path / 'a.time'
    log.write_text('\tUser time (seconds): 10.50\n\tSystem time (seconds): 0.25\n'
                   '\tElapsed (wall clock) time (h:mm:ss or m:ss): 0:12.00\n'
                   '\tMaximum resident set size (kbytes): 204800\n')
    rows = summarise_run_folders([run], tmp_path / 'out.csv', {'a': log})
    assert rows[0]['relations_m'] == 0.25 and rows[0]['loop_closure'] is False
    assert rows[0]['cpu_s'] == 10.75 and rows[0]['max_rss_mib'] == 200.0
    assert rows[0]['refine_cpu_s'] == 3.5 and rows[0]['loop_checks'] is None
    back = list(csv.DictReader(open(tmp_path / 'out.csv')))
    assert back[0]['run'] == 'a' and back[0]['relations_n'] == '9'
