"""Record-and-replay harness of the filter (bench/replay.py) on a short sample log."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.bench.replay import compare, load_inputs, record_inputs, replay, save_replay
from stsoslam_offline.config import load_config

from conftest import short_sample_copy


def test_record_then_replay_is_deterministic_and_compare_sees_changes(tmp_path):
    log = short_sample_copy(tmp_path / 'log', scans=60)
    npz = tmp_path / 'inputs.npz'
    cfg = load_config(overrides=['filter.num_particles=8'])
    info = record_inputs(log, npz, cfg)
    assert info['steps'] > 3 and info['observations'] > 0
    d = load_inputs(npz)
    assert d['num_particles'] == 8 and len(d['steps']) == info['steps']
    assert d['filter_cfg'].sensor_max_range_m is not None       # the pipeline's effective section
    a = replay(npz, inputs=d, stages=True)
    b = replay(npz, inputs=d)
    assert a['poses'].shape == (info['steps'], 8, 3)
    assert a['stage_calls']['associate'] == sum(o.count > 0 for _, o in d['steps'])
    same = compare(a, b)
    assert same['identical']
    save_replay(a, tmp_path / 'a.npz')
    assert compare(tmp_path / 'a.npz', b)['identical']
    d2 = dict(d, seed=d['seed'] + 1)
    c = replay(npz, inputs=d2)
    diff = compare(a, c)
    assert not diff['identical'] and not diff['poses']['equal'] and diff['poses']['max_abs_diff'] > 0


def test_fold_agreement_on_recorded_inputs(tmp_path):
    from stsoslam_offline.bench.replay import fold_agreement
    log = short_sample_copy(tmp_path / 'log', scans=60)
    npz = tmp_path / 'inputs.npz'
    record_inputs(log, npz, load_config(overrides=['filter.num_particles=6']))
    res = fold_agreement(npz)
    assert res['steps_compared'] > 0
    # the same update up to the change of linearisation point: sub-millimetre on a real log
    assert res['dxy_m']['max'] < 1e-3 and res['dlogw']['max'] < res['logw_spread']['max'] + 1.0
