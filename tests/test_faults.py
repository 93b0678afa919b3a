"""Run-level faults (issue 6): SIGTERM during ``map`` and ``batch``, unwritable output,
full disk. Outputs of unfinished runs never look complete; inputs are never touched.

The signal tests start ``python -m stsoslam_offline`` in a subprocess on a sample log
with many particles (so the run is still going when the signal arrives), wait until the
run's ``OUT.partial`` folder exists plus a moment, send SIGTERM, and time the exit.
"""
from __future__ import annotations

import errno
import hashlib
import io
import builtins
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import short_sample_copy

from stsoslam_offline import cli, mapjob
from stsoslam_offline.batch_inputs import run_name_for

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / 'sample_logs'

# SIGTERM → exit: ``map`` raises at the next bytecode (cli._Stop(immediate=True)), a batch
# worker is interrupted by its stop watcher as soon as the parent (polling every 0.2 s)
# sets the event, and both skip the interpreter's finalisation. Measured beside two busy
# loops (load 13-17 on 2 cores): map 0.02-0.09 s, batch 0.40-0.53 s (before: 5.2-9.5 s and
# 5.3-6.1 s). The issue asks for "within a second"; 1.5 s leaves room for a loaded CI.
STOP_BUDGET_S = 1.5


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture
def log_copy(tmp_path) -> Path:
    (tmp_path / 'in').mkdir()
    return short_sample_copy(tmp_path / 'in')


def _env() -> dict:
    env = dict(os.environ)
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    return env


def _start(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'stsoslam_offline', '-q', *args], cwd=cwd,
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 90.0) -> None:
    t_end = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f'process ended (rc {proc.returncode}) before {path} appeared: {err[-800:]}')
        if time.monotonic() > t_end:
            proc.kill()
            pytest.fail(f'{path} did not appear within {timeout} s')
        time.sleep(0.05)


def _sigterm_and_time(proc: subprocess.Popen) -> tuple[int, float, str]:
    if proc.poll() is not None:
        pytest.fail('the run finished before the signal; the test needs a longer run')
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        _out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail('the process did not stop within 30 s of SIGTERM')
    return proc.returncode, time.monotonic() - t0, err


SLOW = ['--set', 'filter.num_particles=400']   # keeps a small sample log busy for seconds
# reruns need not write every product: skipping PLY/DXF saves the open3d import (~5 s)
FAST = ['--set', 'map.exports=pgm,png,geojson,csv,report']


def test_sigterm_during_map_leaves_partial_and_rerun_completes(tmp_path, log_copy):
    out = tmp_path / 'out'
    sha0 = _sha(log_copy)
    proc = _start(['map', str(log_copy), '-o', str(out), *SLOW], tmp_path)
    _wait_for(tmp_path / 'out.partial', proc)
    time.sleep(1.0)
    rc, dt, err = _sigterm_and_time(proc)
    assert rc != 0, err
    assert dt < STOP_BUDGET_S, f'took {dt:.2f} s to stop'
    assert not mapjob.is_complete(out)
    assert not out.exists()
    assert (tmp_path / 'out.partial' / mapjob.PARTIAL_MARKER).is_file()
    assert 'PARTIAL' in err or 'interrupted' in err
    assert _sha(log_copy) == sha0
    # a rerun (no --force; default particles to keep the test short) completes it
    r = subprocess.run([sys.executable, '-m', 'stsoslam_offline', '-q', 'map', str(log_copy),
                        '-o', str(out), *FAST], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert mapjob.is_complete(out) and (out / 'trajectory.tum').is_file()
    assert not (tmp_path / 'out.partial').exists()
    assert _sha(log_copy) == sha0


def test_sigterm_during_batch_leaves_partial_and_rerun_completes(tmp_path, log_copy):
    root = tmp_path / 'root'
    run = root / run_name_for(log_copy)
    sha0 = _sha(log_copy)
    proc = _start(['batch', str(log_copy), '-o', str(root), '--jobs', '1', *SLOW], tmp_path)
    _wait_for(run.with_name(run.name + '.partial'), proc)
    time.sleep(1.0)
    rc, dt, err = _sigterm_and_time(proc)
    assert rc != 0, err
    # the batch parent polls every 0.2 s and sets the stop event; the worker's watcher
    # interrupts the run at once; the pool shuts down and the index is written.
    assert dt < STOP_BUDGET_S, f'took {dt:.2f} s to stop'
    assert not mapjob.is_complete(run)
    rows = json.loads((root / 'index.json').read_text())['rows']
    assert [r['status'] for r in rows] == ['failed'] and 'interrupted' in rows[0]['error']
    r = subprocess.run([sys.executable, '-m', 'stsoslam_offline', '-q', 'batch', str(log_copy),
                        '-o', str(root), '--jobs', '1', *FAST], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert mapjob.is_complete(run)
    rows = json.loads((root / 'index.json').read_text())['rows']
    assert [(x['status'], x['reused']) for x in rows] == [('ok', False)]
    assert _sha(log_copy) == sha0


# --------------------------------------------------------------------------- unwritable / full

def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count('\n') == 0, err
    return err


@pytest.mark.parametrize('command', ['map', 'batch'])
def test_output_under_a_regular_file_is_a_clear_error(tmp_path, log_copy, capsys, command):
    # CI runs as root, where chmod does not stop writes: a path under a regular FILE does.
    blocker = tmp_path / 'blocker'
    blocker.write_text('a file, not a folder\n')
    sha0 = _sha(log_copy)
    rc = cli.main(['-q', command, str(log_copy), '-o', str(blocker / 'out')])
    assert rc == 2
    err = _one_line_error(capsys)
    assert err.startswith('stsoslam-offline: error: ') and 'blocker/out' in err
    assert blocker.read_text() == 'a file, not a folder\n'
    assert _sha(log_copy) == sha0


def _no_final_files(out: Path) -> None:
    assert not out.exists(), f'{out} exists after a failed write'
    for p in out.parent.rglob('*'):
        assert '.tmp' not in p.name, f'temporary file left behind: {p}'


def test_full_disk_on_rename_is_a_clear_error(tmp_path, log_copy, capsys, monkeypatch):
    out = tmp_path / 'out'
    sha0 = _sha(log_copy)
    real_replace = os.replace

    def full(src, dst, *a, **k):
        if str(tmp_path / 'out') in str(dst):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(os, 'replace', full)
    rc = cli.main(['-q', 'map', str(log_copy), '-o', str(out), *FAST])
    err = _one_line_error(capsys)
    assert rc == 2, err
    assert 'No space left on device' in err
    _no_final_files(out)
    assert _sha(log_copy) == sha0


def test_full_disk_on_write_is_a_clear_error(tmp_path, log_copy, capsys, monkeypatch):
    """Every write into the run folder fails with ENOSPC except the PARTIAL marker."""
    out = tmp_path / 'out'
    work = str(tmp_path / 'out.partial')
    sha0 = _sha(log_copy)
    real_open = builtins.open

    def full_open(file, mode='r', *a, **k):
        name = os.fspath(file) if isinstance(file, (str, os.PathLike)) else ''
        if (isinstance(name, str) and name.startswith(work) and any(c in mode for c in 'wax+')
                and not name.endswith(mapjob.PARTIAL_MARKER)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), name)
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr(builtins, 'open', full_open)
    monkeypatch.setattr(io, 'open', full_open)
    rc = cli.main(['-q', 'map', str(log_copy), '-o', str(out), *FAST])
    err = _one_line_error(capsys)
    assert rc == 2, err
    assert 'No space left on device' in err
    _no_final_files(out)
    assert not mapjob.is_complete(out)
    assert _sha(log_copy) == sha0


def _stop_inside_a_kernel(stop: KeyboardInterrupt) -> SystemError:
    """What CPython raises when a stop signal's handler runs while a numba dispatcher boxes
    its results (seen in CI: ``SystemError: CPUDispatcher(<function preselect>) returned a
    result with an exception set``, the stop as its ``__cause__``)."""
    try:
        raise stop
    except KeyboardInterrupt as e:
        try:
            raise SystemError('CPUDispatcher(<function preselect>) returned a result with '
                              'an exception set') from e
        except SystemError as err:
            return err


def test_a_stop_surfacing_as_a_kernels_system_error_is_an_interruption(tmp_path, log_copy,
                                                                      monkeypatch):
    """``run_map`` re-raises the stop behind such an error, so ``map`` exits 130 and a batch
    row says 'interrupted' instead of 'internal error (a bug)'; the folder stays PARTIAL."""
    from stsoslam_offline import batch
    from stsoslam_offline.errors import stop_in_chain

    def stopped(*_a, **_k):
        raise _stop_inside_a_kernel(batch._TaskStopped('interrupted: the batch was stopped'))

    monkeypatch.setattr(mapjob, '_run_into', stopped)
    out = tmp_path / 'out'
    with pytest.raises(batch._TaskStopped):
        mapjob.run_map(log_copy, out, mapjob.SlamConfig(), force=True, progress=None)
    marker = (tmp_path / 'out.partial' / mapjob.PARTIAL_MARKER).read_text()
    assert '_TaskStopped' in marker and 'SystemError' not in marker
    assert not mapjob.is_complete(out)
    assert stop_in_chain(ValueError('no stop here')) is None


def test_cli_reports_a_stop_inside_a_kernel_as_interrupted(monkeypatch, capsys):
    def stopped(_args):
        raise _stop_inside_a_kernel(cli.StopRequested('stopped by SIGTERM'))

    monkeypatch.setitem(cli.COMMANDS, 'info', stopped)
    rc = cli.main(['info', 'whatever.clf'])
    err = capsys.readouterr().err
    assert rc == 130, err
    assert 'interrupted' in err and 'internal error' not in err
