"""pipeline.run_slam with the front end in a child process (ProcessFrontend): the same
results bit for bit as the serial path, errors and stops come back to the parent, the child
never outlives the run, and batch tasks stay serial."""
from __future__ import annotations

import itertools
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from formats.errors import FormatError
from stsoslam_offline import pipeline
from stsoslam_offline.mapjob import paired_scans as _REAL_PAIRED_SCANS
from stsoslam_offline.config import load_config
from stsoslam_offline.errors import ConfigError, Interrupted, StsoslamError
from stsoslam_offline.mapjob import paired_scans
from stsoslam_offline.pipeline import PairSource, parallel_default, run_slam

SAMPLE = Path(__file__).resolve().parents[1] / 'sample_logs' / 'corridor.clf'


def _first_pairs(path: Path, cfg, n: int, meta_out: dict):
    yield from itertools.islice(paired_scans(path, cfg, meta_out), n)
    meta_out.setdefault('first_n', n)


def _failing_pairs(path: Path, cfg, n: int, meta_out: dict):
    yield from itertools.islice(paired_scans(path, cfg), n)
    raise FormatError(f'{path}:{n + 1}: broken record', path=path, line=n + 1)


def _dying_pairs(path: Path, cfg, n: int, meta_out: dict):
    yield from itertools.islice(paired_scans(path, cfg), n)
    os._exit(3)          # the child vanishes without a word


def _no_pairs(meta_out: dict):
    return iter(())


def _slow_pairs(path: Path, cfg, meta_out: dict):
    for pair in paired_scans(path, cfg):
        time.sleep(0.05)
        yield pair


def _cfg(**kv):
    base = {'filter.num_particles': 5}
    base.update(kv)
    return load_config(overrides=[f'{k}={v}' for k, v in base.items()])


@pytest.mark.parametrize('odometry', ['icp', 'raw'])
def test_front_end_process_gives_the_serial_result_bit_for_bit(odometry):
    cfg = _cfg(**{'frontend.odometry': odometry})
    meta_s: dict = {}
    meta_p: dict = {}
    ser = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 150), meta_s), cfg)
    par = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 150), meta_p), cfg, frontend_process=True)
    assert ser.counts == par.counts and ser.counts['scans'] == 150
    for a, b in [(ser.best_trajectory, par.best_trajectory), (ser.trajectory, par.trajectory),
                 (ser.odometry, par.odometry)]:
        assert a.stamps.tobytes() == b.stamps.tobytes()
        assert a.poses.tobytes() == b.poses.tobytes()
    assert ser.landmarks.means.tobytes() == par.landmarks.means.tobytes()
    assert ser.landmarks.covs.tobytes() == par.landmarks.covs.tobytes()
    assert ser.ess.tobytes() == par.ess.tobytes()
    assert ser.degenerate == par.degenerate and ser.pose_std.tobytes() == par.pose_std.tobytes()
    # the child's metadata comes back into the caller's dict
    assert meta_p['first_n'] == 150 and meta_p.keys() == meta_s.keys()
    assert par.timings_s['frontend_process_s'] > 0 and 'frontend_wait_s' in par.timings_s
    assert 'frontend_process_s' not in ser.timings_s


def test_a_front_end_error_is_raised_in_the_parent_with_its_message():
    cfg = _cfg()
    with pytest.raises(FormatError, match=r'corridor\.clf:31: broken record') as exc:
        run_slam(PairSource(_failing_pairs, (SAMPLE, cfg, 30)), cfg, frontend_process=True)
    assert exc.value.line == 31


def test_a_vanished_front_end_process_is_an_error_not_a_hang():
    cfg = _cfg()
    t0 = time.monotonic()
    with pytest.raises(StsoslamError, match='front-end process ended unexpectedly'):
        run_slam(PairSource(_dying_pairs, (SAMPLE, cfg, 20)), cfg, frontend_process=True)
    assert time.monotonic() - t0 < 30


def test_an_empty_log_is_the_serial_error():
    cfg = _cfg()
    with pytest.raises(ConfigError, match='no scans paired'):
        run_slam(PairSource(_no_pairs), cfg, frontend_process=True)
    with pytest.raises(ConfigError, match='no scans paired'):
        run_slam(PairSource(_no_pairs), cfg)


def test_a_stop_ends_the_run_and_the_child_promptly(monkeypatch):
    cfg = _cfg(**{'frontend.odometry': 'raw'})
    started = []
    real_close = pipeline.ProcessFrontend.close

    def spy_close(self):
        real_close(self)
        started.append(self)

    monkeypatch.setattr(pipeline.ProcessFrontend, 'close', spy_close)
    t_stop = time.monotonic() + 1.0
    t0 = time.monotonic()
    with pytest.raises(Interrupted):
        run_slam(PairSource(_slow_pairs, (SAMPLE, cfg)), cfg, frontend_process=True,
                 should_stop=lambda: time.monotonic() > t_stop)
    assert time.monotonic() - t_stop < 1.0          # polled while waiting for the slow child
    assert started and not started[0]._proc.is_alive()
    assert time.monotonic() - t0 < 10


def test_parallel_default_switches(monkeypatch):
    monkeypatch.delenv('STSOSLAM_PARALLEL', raising=False)
    assert parallel_default(False) is False and parallel_default(True) is True
    monkeypatch.setattr(os, 'sched_getaffinity', lambda pid: {0, 1})
    assert parallel_default() is False                # serial unless asked for
    monkeypatch.setenv('STSOSLAM_PARALLEL', '0')
    assert parallel_default() is False
    monkeypatch.setenv('STSOSLAM_PARALLEL', '1')
    assert parallel_default() is True
    monkeypatch.setattr(os, 'sched_getaffinity', lambda pid: {0})
    assert parallel_default() is False                # one CPU: a second process only competes
    monkeypatch.setattr(os, 'sched_getaffinity', lambda pid: {0, 1})
    from stsoslam_offline import batch
    monkeypatch.setattr(batch, '_IN_RUN', True)      # inside a batch task (local or Dask)
    assert parallel_default() is False
    assert parallel_default(True) is True            # an explicit request still wins
    assert sys.modules['stsoslam_offline.batch'] is batch


def _stuck_pairs(meta_out: dict):
    time.sleep(60)
    yield from ()


def test_a_stop_before_the_first_scan_also_ends_the_child(monkeypatch):
    cfg = _cfg()
    closed = []
    real_close = pipeline.ProcessFrontend.close
    monkeypatch.setattr(pipeline.ProcessFrontend, 'close',
                        lambda self: (real_close(self), closed.append(self)))
    t_stop = time.monotonic() + 0.5
    with pytest.raises(Interrupted):
        run_slam(PairSource(_stuck_pairs), cfg, frontend_process=True,
                 should_stop=lambda: time.monotonic() > t_stop)
    assert time.monotonic() - t_stop < 1.5
    assert closed and not closed[0]._proc.is_alive()


def _render_here(cfg, poses, n):
    from stsoslam_offline.mapping.render_pass import RenderPass
    rp = RenderPass(cfg.map)
    for i, (scan, _p) in enumerate(itertools.islice(paired_scans(SAMPLE, cfg), n)):
        rp.add(scan, poses[i])
    stats: dict = {}
    grid, pts = rp.finish(stats)
    return grid, pts, stats


@pytest.mark.parametrize('particles', [5, 1])
def test_the_front_end_process_renders_the_serial_grid_and_cloud_while_the_filter_runs(particles):
    cfg = _cfg(**{'filter.num_particles': particles})
    out: dict = {}
    res = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 200)), cfg, frontend_process=True,
                   render_out=out)
    assert out, 'the child did not render'
    grid, pts, stats = _render_here(cfg, res.best_trajectory.poses, 200)
    assert out['grid'].log_odds.tobytes() == grid.log_odds.tobytes()
    assert np.array_equal(out['grid'].origin, grid.origin)
    assert out['points'].tobytes() == pts.tobytes()
    assert out['stats'] == stats and stats['grid']['scans_rendered'] == 200
    assert out['timings']['render_process_s'] > 0


@pytest.mark.parametrize('hold', [None, 7])
def test_the_child_renders_from_the_front_ends_scans_or_a_second_read(monkeypatch, hold):
    """The render takes the scans the front end read (held until their poses come); when more
    than the hold would wait it reads the log again from the next scan to render: the same
    grid and cloud either way."""
    if hold is not None:
        monkeypatch.setattr(pipeline, '_RENDER_BUFFER_SCANS', hold)   # passed to the child at start
    cfg = _cfg()
    out: dict = {}
    res = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 200)), cfg, frontend_process=True,
                   render_out=out)
    grid, pts, stats = _render_here(cfg, res.best_trajectory.poses, 200)
    assert out['grid'].log_odds.tobytes() == grid.log_odds.tobytes()
    assert out['grid'].observed.tobytes() == grid.observed.tobytes()
    assert out['points'].tobytes() == pts.tobytes() and out['stats'] == stats
    t = out['timings']
    if hold is None:
        assert t["second_read_from_scan"] is None and 0 < t["buffered_scans_max"] <= 200
    else:
        assert t['second_read_from_scan'] is not None and 0 <= t['second_read_from_scan'] < 200
        assert t['buffered_scans_max'] == hold + 1


def test_best_path_poses_are_sent_only_once_final(monkeypatch):
    """Every row the streamer sends early equals the final best path's row, bit for bit."""
    cfg = _cfg(**{'filter.num_particles': 8})
    sent = []
    real = pipeline.ProcessFrontend.send_poses
    monkeypatch.setattr(pipeline.ProcessFrontend, 'send_poses',
                        lambda self, p: (sent.append(np.array(p)), real(self, p)))
    out: dict = {}
    res = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 300)), cfg, frontend_process=True,
                   render_out=out)
    early = np.concatenate(sent[:-1]) if len(sent) > 1 else np.zeros((0, 3))
    assert len(early) > 30           # part of the path was final before the end
    assert early.tobytes() == res.best_trajectory.poses[:len(early)].tobytes()
    assert out


def test_loop_smoothing_renders_in_the_caller():
    cfg = _cfg(**{'frontend.loop_smoothing': 'true'})
    out: dict = {}
    run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 60)), cfg, frontend_process=True,
             render_out=out)
    assert out == {}


def test_map_run_parallel_writes_the_serial_products(tmp_path):
    """mapjob.run_map with the front-end process (render inside it, plots in a forked helper)
    against the serial run: every product byte-identical but the time-stamped DXF and the
    files that quote timings."""
    from conftest import short_sample_copy

    from stsoslam_offline.mapjob import run_map
    log = short_sample_copy(tmp_path / "in", scans=60)
    cfg = _cfg(**{'refine.posegraph': 'false'})     # the render moves into the child only unrefined
    s = run_map(log, tmp_path / 'serial', cfg, parallel=False)
    p = run_map(log, tmp_path / 'parallel', cfg, parallel=True)
    reused = s['execution'].pop('scans_reused')      # serial: the render replays the first read
    assert reused['complete'] and reused['pairs'] == 60
    # the figures are drawn in a forked helper in both modes (map.helper_process) when this
    # machine lets the run use a second CPU
    from stsoslam_offline.helper import second_cpu_free
    helper = second_cpu_free()
    assert s['execution'].pop('plots_in_helper_process', False) == helper
    assert p['execution'].pop('plots_in_helper_process', False) == helper
    assert s['execution'] == {'frontend_process': False, 'render_in_frontend_process': False}
    assert 'scans_reused' not in p['execution']
    assert p['execution']['frontend_process'] and p['execution']['render_in_frontend_process']
    names = sorted(f.name for f in (tmp_path / 'serial').iterdir())
    assert names == sorted(f.name for f in (tmp_path / 'parallel').iterdir())
    for name in names:
        if name in ('run.json', 'report.html', 'report.md', 'map.dxf'):
            continue
        assert (tmp_path / 'serial' / name).read_bytes() == (tmp_path / 'parallel' / name).read_bytes(), name
    assert s['map_products'] == p['map_products']
    assert s['counts'] == p['counts']


def test_a_multithreaded_caller_gets_a_forkserver_child_with_the_same_result(monkeypatch):
    """With other threads alive (e.g. a memory sampler) the child is not forked from this
    process but started by the forkserver: the recipe is pickled, the result the same."""
    import threading
    cfg = _cfg(**{'frontend.odometry': 'raw'})
    ser = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 80)), cfg)
    monkeypatch.setattr(threading, 'active_count', lambda: 2)
    out: dict = {}
    par = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 80)), cfg, frontend_process=True,
                   render_out=out)
    assert ser.best_trajectory.poses.tobytes() == par.best_trajectory.poses.tobytes()
    assert ser.landmarks.means.tobytes() == par.landmarks.means.tobytes()
    assert out and out['stats']['grid']['scans_rendered'] == 80


def _digest(out: Path) -> dict:
    import hashlib
    return {n: hashlib.sha256((out / n).read_bytes()).hexdigest()
            for n in ('trajectory.tum', 'landmarks.geojson', 'map.pgm', 'cloud.ply')}


_READS: list = []
_READER_PID: int | None = None      # set by the test in this process; None in a started child


def _counting_paired_scans(*args, **kwargs):
    """``mapjob.paired_scans`` that counts the reads of this process. Module level, so that the
    front-end process can be started by forkserver / spawn too (it gets this by reference and
    imports the module afresh: there ``_READER_PID`` is None and nothing is counted)."""
    if os.getpid() == _READER_PID:
        _READS.append(1)
    return _REAL_PAIRED_SCANS(*args, **kwargs)


def test_parallel_runs_replay_the_front_end_processs_scans_with_the_serial_products(
        tmp_path, monkeypatch):
    """With the refinement on, the front-end process keeps the pairs it read (ScanStore, the
    same budget) and sends them with its batches: the refinement and the render here replay
    them instead of reading the log again. Products: those of the serial run and of a parallel
    run without reuse, byte for byte; over budget the store drops them and the log is read."""
    from conftest import short_sample_copy

    from stsoslam_offline import mapjob
    log = short_sample_copy(tmp_path / 'in', scans=60)
    reads = _READS
    monkeypatch.setattr(sys.modules[__name__], '_READER_PID', os.getpid())
    monkeypatch.setattr(mapjob, 'paired_scans', _counting_paired_scans)
    got = {}
    for name, parallel, mib in (('serial', False, 64.0), ('reuse', True, 64.0),
                                ('none', True, 0.0), ('over', True, 0.01)):
        reads.clear()
        cfg = _cfg(**{'frontend.reuse_scans_mib': mib})
        s = mapjob.run_map(log, tmp_path / name, cfg, parallel=parallel)
        got[name] = (_digest(tmp_path / name), len(reads), s['execution'], s['map_products'])
    assert got['serial'][1] == 1 and got['none'][1] == 2 and got['over'][1] == 2
    assert got['reuse'][1] == 0          # the child read the log once; nothing here read it
    for name in ('reuse', 'none', 'over'):
        assert got[name][0] == got['serial'][0], name
        assert got[name][3] == got['serial'][3], name
        assert got[name][2]['frontend_process']
        assert not got[name][2]['render_in_frontend_process']
    assert got['reuse'][2]['scans_reused'] == got['serial'][2]['scans_reused']
    assert got['reuse'][2]['scans_reused']['complete']
    assert got['reuse'][2]['scans_reused']['pairs'] == 60
    over = got['over'][2]['scans_reused']
    assert not over['complete'] and over['pairs'] == 60 and 0 < over['dropped_at_pair'] < 60
    assert 'scans_reused' not in got['none'][2]


def test_the_child_keeps_its_store_within_the_budget_and_sends_every_row():
    """run_slam's process path: the parent's store ends with the serial store's rows, equal
    scan for scan; over budget it ends empty and says where the child dropped them."""
    cfg = _cfg()
    ser = pipeline.ScanStore(64.0)
    res_s = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 150)), cfg, scan_store=ser)
    par = pipeline.ScanStore(64.0)
    res_p = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 150)), cfg, frontend_process=True,
                     scan_store=par)
    assert res_s.best_trajectory.poses.tobytes() == res_p.best_trajectory.poses.tobytes()
    assert par.available and par.summary() == ser.summary()
    a, b = list(ser.replay()), list(par.replay())
    assert len(a) == len(b) == 150
    for (s0, p0), (s1, p1) in zip(a, b):
        assert p0.tobytes() == p1.tobytes() and s0.stamp == s1.stamp
        assert s0.ranges.dtype == s1.ranges.dtype and s0.ranges.tobytes() == s1.ranges.tobytes()
        assert s0.source == s1.source and s0.sensor_pose.tobytes() == s1.sensor_pose.tobytes()
    small = pipeline.ScanStore(0.05)
    run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 150)), cfg, frontend_process=True,
             scan_store=small)
    sm = small.summary()
    assert not small.available and not sm['complete'] and 0 < sm['dropped_at_pair'] < 150
    assert sm['pairs'] == 150 and small._kept is None


def test_occlusion_life_cycle_gets_the_scans_beams_serial_and_parallel_alike(monkeypatch):
    """``filter.landmark_occlusion``: the observations carry their scan's beams in both paths
    (the child attaches them before sending: the filter runs here), and the runs agree bit for
    bit."""
    from stsoslam_offline.filters.framework import ParticleFilter

    cfg = _cfg(**{'filter.landmark_occlusion': 'true', 'filter.landmark_occlusion_cap': 0})
    got = []
    real = ParticleFilter._life_cycle

    def spy(self, lm, poses, has, slot, beams=None):
        got.append(beams is not None and beams.ranges.shape[0] > 0)
        return real(self, lm, poses, has, slot, beams)

    monkeypatch.setattr(ParticleFilter, '_life_cycle', spy)
    ser = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 150), {}), cfg)
    n_ser = len(got)
    par = run_slam(PairSource(_first_pairs, (SAMPLE, cfg, 150), {}), cfg, frontend_process=True)
    assert n_ser > 20 and len(got) == 2 * n_ser and all(got)
    assert ser.best_trajectory.poses.tobytes() == par.best_trajectory.poses.tobytes()
    assert ser.landmarks.means.tobytes() == par.landmarks.means.tobytes()
    assert ser.counts == par.counts
