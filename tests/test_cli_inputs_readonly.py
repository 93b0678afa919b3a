"""Inputs are opened read-only and never modified by any CLI command (issue 6).

A sample log (with its floor plan and ground truth) is copied to tmp; every command
runs on the copy. Around each command the sha256 and mtime of every input are
compared, and every ``open``/``os.open`` in this process is watched for a write mode
on an input path (worker processes of ``batch`` are covered by the checksums).
"""
from __future__ import annotations

import builtins
import hashlib
import io
import os
import shutil
from pathlib import Path

import pytest

from stsoslam_offline import cli, mapjob

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / 'sample_logs'
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_APPEND | os.O_TRUNC | os.O_CREAT


def _sample() -> tuple[Path, Path | None, Path | None]:
    """The smallest CARMEN sample log, its floor plan and ground truth (when present)."""
    logs = sorted(SAMPLES.glob('*.clf'), key=lambda p: p.stat().st_size) if SAMPLES.is_dir() else []
    if not logs:
        pytest.skip(f'no CARMEN sample log in {SAMPLES} yet')
    log = logs[0]
    stem = log.name[: -len('.clf')]
    fp = SAMPLES / f'{stem}.floorplan.geojson'
    gt = SAMPLES / f'{stem}.groundtruth.tum'
    return log, (fp if fp.is_file() else None), (gt if gt.is_file() else None)


@pytest.fixture(scope='module')
def inputs(tmp_path_factory):
    """Copies of the sample log, plan and ground truth, and one finished run made from them."""
    log, fp, gt = _sample()
    d = tmp_path_factory.mktemp('inputs')
    copies = {'log': d / log.name}
    # the first 80 scans (CARMEN is line-oriented, so this is a valid log): every command
    # still has real work to do, in a fraction of the time
    lines, n = [], 0
    with open(log, encoding='utf-8') as fh:
        for line in fh:
            if line.startswith(('ROBOTLASER1', 'FLASER')):
                n += 1
                if n > 80:
                    break
            lines.append(line)
    copies['log'].write_text(''.join(lines), encoding='utf-8')
    for key, src in (('floorplan', fp), ('groundtruth', gt)):
        if src is not None:
            copies[key] = d / src.name
            shutil.copy2(src, copies[key])
    run = tmp_path_factory.mktemp('runs') / 'run'
    args = ['-q', 'map', str(copies['log']), '-o', str(run)]
    assert cli.main(args) == 0, 'map failed on the sample log; see the map tests'
    copies['run'] = run
    return copies


def _fingerprint(paths: list[Path]) -> dict[str, tuple[str, int]]:
    out = {}
    for p in paths:
        out[str(p)] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
    return out


@pytest.fixture
def watch_writes(monkeypatch):
    """Records every write-mode open of a watched path in this process."""
    watched: set[str] = set()
    hits: list[str] = []
    real_open, real_os_open = builtins.open, os.open

    def _name(file) -> str | None:
        if isinstance(file, (str, os.PathLike)):
            try:
                return os.path.realpath(os.fspath(file))
            except (TypeError, ValueError):
                return None
        return None

    def guarded_open(file, mode='r', *a, **k):
        n = _name(file)
        if n in watched and any(c in mode for c in 'wax+'):
            hits.append(f'open({n!r}, {mode!r})')
        return real_open(file, mode, *a, **k)

    def guarded_os_open(path, flags, *a, **k):
        n = _name(path)
        if n in watched and flags & _WRITE_FLAGS:
            hits.append(f'os.open({n!r}, {flags:#o})')
        return real_os_open(path, flags, *a, **k)

    monkeypatch.setattr(builtins, 'open', guarded_open)
    monkeypatch.setattr(io, 'open', guarded_open)
    monkeypatch.setattr(os, 'open', guarded_os_open)

    def watch(paths):
        watched.update(os.path.realpath(p) for p in paths)
        return hits
    return watch


def _commands(inp: dict, tmp: Path) -> dict[str, list[str] | None]:
    log, run = str(inp['log']), str(inp['run'])
    fp, gt = inp.get('floorplan'), inp.get('groundtruth')
    cmds: dict[str, list[str] | None] = {
        'info': ['info', log],
        'map': ['map', log, '-o', str(tmp / 'm')]
               + (['--floorplan', str(fp)] if fp else []) + (['--groundtruth', str(gt)] if gt else []),
        'render': ['render', run],
        'check': ['check', run, '--floorplan', str(fp)] if fp else None,
        'evaluate': ['evaluate', run, '--groundtruth', str(gt)] if gt else None,
        'features': ['features', log, '--scan', '0', '-o', str(tmp / 'f.png')],
        'convert': ['convert', log, str(tmp / 'c.bag')],
        'batch': ['batch', log, '-o', str(tmp / 'b'), '--jobs', '1']
                 + (['--floorplan', str(fp)] if fp else []),
    }
    return cmds


@pytest.mark.parametrize('command', ['info', 'map', 'render', 'check', 'evaluate', 'features',
                                     'convert', 'batch'])
def test_command_leaves_inputs_untouched(command, inputs, tmp_path, watch_writes, capsys):
    args = _commands(inputs, tmp_path)[command]
    if args is None:
        pytest.skip(f'the sample log has no floor plan / ground truth for {command!r}')
    files = [inputs['log']] + [inputs[k] for k in ('floorplan', 'groundtruth') if k in inputs]
    if command in ('render', 'check', 'evaluate'):
        # the run folder is an output of map, but its trajectory is the input here
        files.append(inputs['run'] / 'trajectory.tum')
    before = _fingerprint(files)
    hits = watch_writes(files)
    rc = cli.main(['-q', *args])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert hits == [], f'{command} opened an input for writing: {hits}'
    assert _fingerprint(files) == before, f'{command} changed an input'
    if command == 'map':
        assert mapjob.is_complete(tmp_path / 'm')
