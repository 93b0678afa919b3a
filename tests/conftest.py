"""Shared fixtures (CONVENTIONS §9)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / 'shared' / 'data'


def shared_data_path() -> Path | None:
    """../shared/data beside the checkout, or None when this is a user's fresh clone."""
    return SHARED_DATA if SHARED_DATA.is_dir() else None


def short_sample_copy(dst_dir: Path, scans: int = 60) -> Path:
    """The first ``scans`` scans of the smallest CARMEN sample log, written to ``dst_dir``
    (a valid log: CARMEN is line-oriented); keeps each run to a second or two."""
    samples = REPO_ROOT / 'sample_logs'
    logs = sorted(samples.glob('*.clf'), key=lambda p: p.stat().st_size) if samples.is_dir() else []
    if not logs:
        pytest.skip(f'no CARMEN sample log in {samples} yet')
    out, n = [], 0
    with open(logs[0], encoding='utf-8') as fh:
        for line in fh:
            if line.startswith(('ROBOTLASER1', 'FLASER')):
                n += 1
                if n > scans:
                    break
            out.append(line)
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / logs[0].name
    dst.write_text(''.join(out), encoding='utf-8')
    return dst



def intel_head(shared_data: Path, n: int):
    """The first ``n`` scans of the Intel bag with the wheel odometry interpolated at their
    stamps: (scans, stamps (n,), odometry (n, 3), ok (n,) bool — odometry available there).
    Skips the test when the bag is absent."""
    from formats import open_log
    from stsoslam_offline.sync import odometry_at
    from stsoslam_offline.types import Scan

    bag = shared_data / 'intel-lab' / 'intel.orig.bag'
    if not bag.is_file():
        pytest.skip(f'{bag} not found')
    scans, ot, op = [], [], []
    with open_log(bag) as reader:
        for rec in reader.records():
            if isinstance(rec, Scan):
                scans.append(rec)
                if len(scans) >= n:
                    break
            else:
                ot.append(rec.stamp)
                op.append(rec.pose)
    stamps = np.array([s.stamp for s in scans])
    odo, ok = odometry_at(stamps, np.array(ot), np.array(op))
    return scans, stamps, odo, ok

@pytest.fixture(scope='session')
def shared_data() -> Path:
    """The real public logs (../shared/data); skips with a reason when absent."""
    path = shared_data_path()
    if path is None:
        pytest.skip(f'real-data test: {SHARED_DATA} not found beside the checkout '
                    '(only CI and the developers have ../shared/data)')
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def write_carmen(tmp_path):
    """Write CARMEN text lines to a file in tmp_path and return its path."""
    def _write(lines: list[str] | str, name: str = 'log.clf') -> Path:
        p = tmp_path / name
        text = lines if isinstance(lines, str) else '\n'.join(lines) + '\n'
        p.write_text(text)
        return p
    return _write
