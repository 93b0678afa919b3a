"""The real logs in ../shared/data (skipped with a reason when absent)."""
from __future__ import annotations

import math

import numpy as np
import pytest

import formats
from stsoslam_offline.sync import PairingStats, pair_scans_with_odometry
from stsoslam_offline.types import OdometryPose, Scan

from fmt_helpers import sha256

pytestmark = pytest.mark.realdata

RADISH = {  # file: (FLASER, beams) from ../shared/data/README.md
    'seattle-corrected.log.gz': (241, 361), 'orebro-corrected.log.gz': (237, 181),
    'belgioioso-corrected.log.gz': (395, 361), 'fhw-corrected.log.gz': (488, 180),
    'edmonton-corrected.log.gz': (340, 180), 'acapulco-corrected.log.gz': (861, 181),
    'freiburg-101-corrected.log.gz': (292, 360),
}


@pytest.fixture(scope='module')
def intel_bag(shared_data):
    """One streaming pass over the Intel bag for the whole module: describe + stamps + pairing."""
    path = shared_data / 'intel-lab' / 'intel.orig.bag'
    before = sha256(path)
    scans_t, odo_t, first = [], [], None
    stats = PairingStats()
    paired = []
    with formats.open_log(path) as r:
        def tee():
            nonlocal first
            for rec in r.records():
                if isinstance(rec, Scan):
                    scans_t.append(rec.stamp)
                    if first is None:
                        first = rec
                else:
                    odo_t.append(rec.stamp)
                yield rec
        for s, pose in pair_scans_with_odometry(tee(), stats=stats):
            paired.append(pose)
        meta = r.metadata()
    return dict(path=path, meta=meta, scans_t=np.array(scans_t), odo_t=np.array(odo_t), first=first,
                stats=stats, paired=np.array(paired), sha_before=before)


def test_intel_bag_counts_span_fov(intel_bag):
    m, first = intel_bag['meta'], intel_bag['first']
    assert len(intel_bag['scans_t']) == 13631 and len(intel_bag['odo_t']) == 26915
    assert m.scans == 13631 and m.odometry == 26915
    span = intel_bag['scans_t'][-1] - intel_bag['odo_t'][0]
    assert m.duration_s == pytest.approx(2691.3, abs=0.05) and span == pytest.approx(2691.3, abs=0.05)
    assert first.ranges.shape == (180,)
    assert math.degrees(first.angle_increment * 179) == pytest.approx(180.0, abs=1e-3)
    assert first.range_max == 80.0 and first.range_min == pytest.approx(0.1)
    assert (first.ranges >= 81.0).any() and not first.valid[first.ranges >= 80.0].any()
    np.testing.assert_array_equal(first.sensor_pose, np.zeros(3))      # identity /tf_static
    assert sha256(intel_bag['path']) == intel_bag['sha_before']


def test_intel_bag_reordering_reported(intel_bag):
    m = intel_bag['meta']
    assert m.backward_pairs == 631             # consecutive scan pairs going back in file order
    assert m.reordered == 999                  # scans delivered before one stored earlier in the file
    assert np.all(np.diff(intel_bag['scans_t']) >= 0) and np.all(np.diff(intel_bag['odo_t']) >= 0)


def test_intel_relations_stamps_are_scan_stamps(intel_bag, shared_data):
    rel = np.loadtxt(shared_data / 'intel-lab' / 'intel.relations', usecols=(0, 1))
    want = np.unique(rel.ravel())
    t = intel_bag['scans_t']
    j = np.clip(np.searchsorted(t, want), 1, len(t) - 1)
    err = np.minimum(np.abs(t[j] - want), np.abs(t[j - 1] - want))
    assert len(rel) == 2984 and len(want) > 1000 and err.max() < 1e-6


def test_intel_pairing_covers_every_scan(intel_bag):
    st = intel_bag['stats']
    assert st.paired == 13631 and st.dropped == 0 and st.max_pending <= 10
    assert np.isfinite(intel_bag['paired']).all()


def test_intel_copies_agree_on_beam_angles(intel_bag, shared_data):
    with formats.open_log(shared_data / 'intel-lab' / 'intel-corrected.log.gz', odometry='laser') as r:
        s = next(r.scans())
    b = intel_bag['first']
    np.testing.assert_allclose(s.angles, b.angles, atol=1e-6)


@pytest.mark.parametrize('name', sorted(RADISH))
def test_corrected_logs_flaser_counts(shared_data, name):
    m = formats.describe(shared_data / 'radish-corrected-logs' / name, odometry='laser')
    assert (m.scans, m.beams) == RADISH[name]
    assert m.odometry == m.scans and m.skipped_total == 0


def test_intel_corrected_log_policy(shared_data):
    """GMapping's corrected log echoes each scan pose as an ODOM with stamp 0: strict reading stops
    there with the line; lenient skips exactly those 910 echoes."""
    p = shared_data / 'intel-lab' / 'intel-corrected.log.gz'
    with pytest.raises(formats.FormatError, match=r'intel-corrected\.log\.gz:176: timestamp 0\.000000 s goes back'):
        formats.describe(p)
    m = formats.describe(p, lenient=True)
    assert m.scans == 910 and m.skipped_total == 910 and m.odometry == 14541
    assert m.extra['ignored'] == {'NEFF': 910}
