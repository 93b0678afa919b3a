"""ROS 2 sqlite3 bags: a sparse topic (/tf_static) is found along the timestamp index, stopping at
the message count metadata.yaml declares (Ros2Bag._sparse_limit), with the same records."""
from __future__ import annotations

import sqlite3

import numpy as np

import formats
from formats.rosbag2_storage import Ros2Bag

from fmt_helpers import make_records


def _write(path, recs):
    with formats.open_writer(path) as w:
        for r in recs:
            w.write(r)


def _read(path):
    with formats.open_log(path) as r:
        return list(r.records())


def test_sparse_topic_limit_gives_the_same_records(tmp_path, monkeypatch):
    recs = make_records(n_scans=60, beams=31, sensor_pose=(0.3, -0.1, 0.25))    # 182 messages + /tf_static
    _write(tmp_path / 'b', recs)
    bag = Ros2Bag(tmp_path / 'b')
    bag.open()
    try:
        tf = [c for c in bag.connections if c.topic == '/tf_static']
        assert len(tf) == 1 and tf[0].msgcount == 1
        ids = {bag._topic_ids[0]['/tf_static']: tf[0].id}
        assert bag._sparse_limit(ids) == 1
        main = {bag._topic_ids[0][t]: c.id for c in bag.connections for t in ('/scan',) if c.topic == t}
        assert bag._sparse_limit(main) is None                    # the scans are not sparse
        assert len(list(bag.messages_ids(tf))) == 1
    finally:
        bag.close()
    fast = _read(tmp_path / 'b')
    monkeypatch.setattr(Ros2Bag, '_sparse_limit', lambda self, ids: None)
    plain = _read(tmp_path / 'b')
    assert len(fast) == len(plain) == len(recs)
    for a, b in zip(fast, plain):
        assert type(a) is type(b) and a.stamp == b.stamp and a.source == b.source
    scans = [r for r in fast if hasattr(r, 'ranges')]
    np.testing.assert_allclose(scans[0].sensor_pose, (0.3, -0.1, 0.25), atol=1e-12)   # from /tf_static


def test_without_the_timestamp_index_the_plain_query_is_used(tmp_path):
    recs = make_records(n_scans=60, beams=31, sensor_pose=(0.3, -0.1, 0.25))
    _write(tmp_path / 'b', recs)
    db3 = next((tmp_path / 'b').glob('*.db3'))
    con = sqlite3.connect(db3)
    con.execute('DROP INDEX timestamp_idx')
    con.commit()
    con.close()
    got = _read(tmp_path / 'b')
    assert len(got) == len(recs)
    scans = [r for r in got if hasattr(r, 'ranges')]
    np.testing.assert_allclose(scans[-1].sensor_pose, (0.3, -0.1, 0.25), atol=1e-12)
