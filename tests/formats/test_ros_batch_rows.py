"""ros_batch's per-batch conversions: float64 rows in blocks (a kept row pins at most ROW_BLOCK
rows) and shared constant columns."""
from __future__ import annotations

import numpy as np

from formats.ros_batch import ROW_BLOCK, _column, _rows64


def test_rows64_values_and_pinning():
    rng = np.random.default_rng(3)
    raw = rng.uniform(0, 30, (2 * ROW_BLOCK + 5, 181)).astype('<f4')
    buf = np.zeros((raw.shape[0], 4 * 181 + 3), np.uint8)
    buf[:, 3:3 + 4 * 181] = raw.view(np.uint8)
    view = buf[:, 3:3 + 4 * 181].view('<f4')           # strided, unaligned, as in a message batch
    rows = _rows64(view)
    assert len(rows) == raw.shape[0]
    for q, r in enumerate(rows):
        assert r.dtype == np.float64 and r.shape == (181,) and r.flags.writeable
        np.testing.assert_array_equal(r, raw[q].astype(np.float64))
        owner = r.base if r.base is not None else r
        assert owner.nbytes <= ROW_BLOCK * 181 * 8      # a block, never the whole batch
        assert not np.shares_memory(r, buf)
    assert len(_rows64(view[:3])) == 3


def test_column_shares_constant_values_only():
    v = np.full(5, -1.5707963705062866)
    assert list(_column(v, 5)) == v.tolist()
    w = np.array([0.1, 0.1, 0.2])
    assert list(_column(w, 3)) == w.tolist()
