"""pipeline.ScanStore: the first read's pairs replayed for the refinement and the render pass
(the same scans, so the same products, with one read of the log instead of three)."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from stsoslam_offline import mapjob
from stsoslam_offline.config import load_config
from stsoslam_offline.pipeline import ScanStore
from stsoslam_offline.types import Scan, SourceRef

from conftest import short_sample_copy


def _scan(i, ranges, intensities=None):
    return Scan(float(i), ranges, -1.0, 0.01, 0.05, 30.0, np.array([0.1, 0.0, 0.02]),
                SourceRef('log.bag', topic='/scan', index=i), intensities)


def _pairs(rng, n=20):
    out = []
    for i in range(n):
        r32 = rng.uniform(0.1, 20.0, 50).astype(np.float32).astype(np.float64)   # ROS-like
        r32[3] = np.inf
        r32[4] = np.nan
        if i % 3 == 0:
            r = r32
            inten = None
        elif i % 3 == 1:
            r = rng.uniform(0.1, 20.0, 50)           # CARMEN-like: not float32-exact
            inten = rng.uniform(0, 1000, 50).astype(np.float32).astype(np.float64)
        else:
            r = r32.copy()
            r[7] = np.frombuffer(np.uint64(0x7FF8000000000123).tobytes(), np.float64)[0]  # NaN payload
            inten = rng.uniform(0, 1, 50)
        out.append((_scan(i, r, inten), rng.normal(size=3)))
    return out


def _same_scan(a: Scan, b: Scan):
    for f in Scan.__dataclass_fields__:
        va, vb = getattr(a, f), getattr(b, f)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            assert va.dtype == vb.dtype == np.float64
            assert va.tobytes() == vb.tobytes(), f
        else:
            assert va == vb, f


def test_record_passes_the_pairs_through_and_replay_gives_them_again(rng):
    pairs = _pairs(rng)
    store = ScanStore(8.0)
    seen = list(store.record(iter(pairs)))
    assert all(a[0] is b[0] and a[1] is b[1] for a, b in zip(seen, pairs))   # the very objects
    assert store.complete and store.available
    for _ in range(2):                                   # the refinement, then the render pass
        again = list(store.replay())
        assert len(again) == len(pairs)
        for (s0, p0), (s1, p1) in zip(pairs, again):
            _same_scan(s0, s1)
            assert p1.tobytes() == p0.tobytes()
    # float32-exact ranges are held as float32 (half the memory), the others as they are
    kinds = [k[0][store._slots[0]].dtype for k in store._kept]
    assert kinds.count(np.float32) == 7 and kinds.count(np.float64) == 13
    store.release()
    assert not store.available
    with pytest.raises(RuntimeError):
        next(store.replay())


def test_over_budget_the_store_gives_up_and_says_where(rng):
    pairs = _pairs(rng, 200)
    store = ScanStore(0.02)                              # ~20 KiB: a few dozen pairs
    seen = list(store.record(iter(pairs)))
    assert len(seen) == 200                              # the first pass is not affected
    assert not store.complete and not store.available
    s = store.summary()
    assert s['pairs'] == 200 and 0 < s['dropped_at_pair'] < 200
    with pytest.raises(RuntimeError):
        next(store.replay())
    zero = ScanStore(0.0)
    assert len(list(zero.record(iter(pairs)))) == 200 and not zero.available


def _digest(out):
    return {n: hashlib.sha256((out / n).read_bytes()).hexdigest()
            for n in ('trajectory.tum', 'landmarks.geojson', 'map.pgm', 'cloud.ply')}


def test_run_map_reads_the_log_once_and_writes_the_same_products(tmp_path, monkeypatch):
    log = short_sample_copy(tmp_path / 'in', scans=60)
    reads = []
    real = mapjob.paired_scans

    def counting(*args, **kwargs):
        reads.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(mapjob, 'paired_scans', counting)
    got = {}
    for mib in (0.0, 64.0):
        reads.clear()
        cfg = load_config(None, [f'frontend.reuse_scans_mib={mib}'])
        summary = mapjob.run_map(log, tmp_path / f'out_{mib}', cfg, parallel=False)
        got[mib] = (_digest(tmp_path / f'out_{mib}'), len(reads), summary['execution'])
    assert got[0.0][1] == 3                      # the filter, the refinement, the render pass
    assert got[64.0][1] == 1
    assert got[64.0][0] == got[0.0][0]
    reused = got[64.0][2]['scans_reused']
    assert reused['complete'] and reused['pairs'] == 60
    assert 'scans_reused' not in got[0.0][2]


def test_negative_budget_is_a_config_error():
    from stsoslam_offline.errors import ConfigError
    with pytest.raises(ConfigError, match='reuse_scans_mib'):
        load_config(None, ['frontend.reuse_scans_mib=-1'])


def test_keyframes_from_the_store_skip_building_the_other_scans():
    """posegraph.keyframes.collect_keyframe_scans asks a ScanStore replay for the keyframe
    positions alone (``select``): the same points as from the full stream."""
    from pathlib import Path

    from stsoslam_offline.config import load_config
    from stsoslam_offline.mapjob import paired_scans
    from stsoslam_offline.pipeline import ScanStore
    from stsoslam_offline.posegraph.keyframes import collect_keyframe_scans
    log = Path(__file__).resolve().parents[1] / 'sample_logs' / 'corridor.clf'
    cfg = load_config(None, ['frontend.odometry=raw'])
    store = ScanStore(64)
    pairs = list(store.record(paired_scans(log, cfg)))
    assert store.available
    idx = np.array([0, 3, 4, 50, len(pairs) - 1, len(pairs) + 7])      # the last: past the end
    got = collect_keyframe_scans(store.replay(), idx, 8.0, 150)
    ref = collect_keyframe_scans(iter(pairs), idx, 8.0, 150)
    assert np.array_equal(got.index, ref.index) and len(got.index) == 5
    for a, b in zip(got.points + got.normals + got.good, ref.points + ref.normals + ref.good):
        assert np.array_equal(a, b)
    sel = list(store.replay().select([2, 9]))
    assert [i for i, _, _ in sel] == [2, 9]
    assert np.array_equal(sel[1][1].ranges, pairs[9][0].ranges) and np.array_equal(sel[1][2], pairs[9][1])
