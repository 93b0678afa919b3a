"""Record types: the readers' source tokens (types.source_token_base) read as the SourceRef they
stand for, so that a record built by a reader's fast constructor has the same field values,
equality, str / repr, pickling and dataclasses behaviour as one built through ``__init__``."""
from __future__ import annotations

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from formats.common import (make_odometries, make_odometry, make_scan, make_scans, source_at_line,
                            source_at_message, source_token_at_line, sources_at_messages)
from stsoslam_offline.types import (NO_SOURCE, OdometryPose, Scan, SourceRef, slot_setter,
                                    source_from_token, source_token_base)


def _scan(source):
    return Scan(1.5, np.arange(4.0), -0.5, 0.25, 0.1, 30.0, np.array([0.2, 0.0, 0.1]), source)


def test_token_stands_for_a_message_or_a_line():
    b = source_token_base('/bags/a', '/scan')
    assert source_from_token(b + 7) == SourceRef('/bags/a', topic='/scan', index=7)
    assert source_token_base('/bags/a', '/scan') == b                 # one entry per (path, topic)
    assert source_token_base('/bags/a', '/odom') != b
    assert source_from_token(source_token_at_line('/logs/x.clf', 12)) == SourceRef('/logs/x.clf', line=12)
    assert str(source_from_token(b + 7)) == "/bags/a: topic '/scan' message #7"


def test_batch_constructors_give_the_same_records_as_init():
    ranges = [np.arange(3.0), np.arange(3.0) + 1]
    sensor = np.zeros(3)
    fast = make_scans([1.0, 2.0], ranges, [-0.5, -0.5], [0.1, 0.1], [0.0, 0.0], [9.0, 9.0], sensor,
                      sources_at_messages('/b', '/scan', 40, 2), None, 'laser')
    for q, s in enumerate(fast):
        ref = Scan(float(q + 1), ranges[q], -0.5, 0.1, 0.0, 9.0, sensor,
                   SourceRef('/b', topic='/scan', index=40 + q), None, None, 'laser')
        assert type(s) is Scan
        assert s.source == source_at_message('/b', '/scan', 40 + q) == ref.source
        assert str(s.source) == f"/b: topic '/scan' message #{40 + q}"
        assert s == ref and repr(s) == repr(ref)
        assert dataclasses.astuple(s)[7] == dataclasses.astuple(ref.source)
    poses = [np.array([1.0, 2.0, 0.5]), np.array([1.5, 2.0, 0.5])]
    odo = make_odometries([1.0, 1.1], poses, sources_at_messages('/b', '/odom', 0, 2))
    assert [o.source for o in odo] == [SourceRef('/b', topic='/odom', index=i) for i in (0, 1)]
    assert odo[1] == OdometryPose(1.1, poses[1], SourceRef('/b', topic='/odom', index=1))


def test_per_record_constructors_take_tokens_and_sourcerefs():
    r = np.arange(2.0)
    tok = make_scan(1.0, r, 0.0, 0.1, 0.0, 5.0, np.zeros(3), source_token_at_line('/l.clf', 3), None, 0.9,
                    'laser')
    ref = make_scan(1.0, r, 0.0, 0.1, 0.0, 5.0, tok.sensor_pose, source_at_line('/l.clf', 3), None, 0.9, 'laser')
    assert tok == ref and tok.source == SourceRef('/l.clf', line=3) and str(tok.source) == '/l.clf:3'
    o = make_odometry(1.0, np.zeros(3), source_token_at_line('/l.clf', 4), 0.9)
    assert o.source.line == 4 and o.source.path == '/l.clf'


def test_token_is_resolved_once_and_record_stays_frozen():
    s = _scan(NO_SOURCE)
    slot_setter(Scan, 'source')(s, source_token_base('/p', '/scan') + 3)
    first = s.source
    assert first == SourceRef('/p', topic='/scan', index=3)
    assert s.source is first                          # kept in the slot after the first read
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.source = NO_SOURCE
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.stamp = 2.0


def test_token_records_pickle_copy_replace_asdict():
    s = _scan(NO_SOURCE)
    slot_setter(Scan, 'source')(s, source_token_base('/p', '/scan') + 9)
    want = SourceRef('/p', topic='/scan', index=9)
    for other in (pickle.loads(pickle.dumps(s)), copy.copy(s), copy.deepcopy(s),
                  dataclasses.replace(s, stamp=3.0)):
        assert type(other) is Scan and other.source == want
    assert dataclasses.asdict(s)['source'] == dataclasses.asdict(want)
    o = make_odometries([1.0], [np.zeros(3)], sources_at_messages('/p', '/odom', 5, 1))[0]
    assert pickle.loads(pickle.dumps(o)).source == SourceRef('/p', topic='/odom', index=5)


def test_init_still_takes_and_returns_sourcerefs():
    src = SourceRef('/x', line=2)
    s = _scan(src)
    assert s.source is src
    assert _scan(NO_SOURCE).source is NO_SOURCE
    assert OdometryPose(0.0, np.zeros(3)).source is NO_SOURCE
    assert [f.name for f in dataclasses.fields(Scan)][7] == 'source'


def test_fields_left_at_their_default_read_as_the_default():
    from stsoslam_offline.types import slot_default
    assert slot_default(Scan, 'frame_id') == (True, 'laser')
    assert slot_default(Scan, 'ranges') == (False, None)
    r = [np.arange(2.0)]
    sensor = np.zeros(3)
    for frame, inten in (('laser', None), ('base_laser_link', [np.ones(2)])):
        s = make_scans([1.0], r, [0.0], [0.5], [0.0], [4.0], sensor, sources_at_messages('/d', '/scan', 0, 1),
                       inten, frame)[0]
        ref = Scan(1.0, r[0], 0.0, 0.5, 0.0, 4.0, sensor, SourceRef('/d', topic='/scan', index=0),
                   None if inten is None else inten[0], None, frame)
        assert s.frame_id == frame and s.logger_stamp is None
        assert (s.intensities is None) == (inten is None)
        assert s == ref and repr(s) == repr(ref)
        back = pickle.loads(pickle.dumps(s))
        assert back.frame_id == frame and back.logger_stamp is None and back.source == ref.source
        assert dataclasses.replace(s, stamp=2.0).frame_id == frame
    o = make_odometries([1.0], [np.zeros(3)], sources_at_messages('/d', '/odom', 0, 1))[0]
    assert o.logger_stamp is None and o == OdometryPose(1.0, o.pose, SourceRef('/d', topic='/odom', index=0))
    fresh = make_odometries([2.0], [np.zeros(3)], sources_at_messages('/d', '/odom', 1, 1))[0]
    assert pickle.loads(pickle.dumps(fresh)).logger_stamp is None      # unread before pickling
