"""Small synthetic logs for the format tests (made in the test, CONVENTIONS §9)."""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from stsoslam_offline.types import OdometryPose, Scan


def make_records(n_scans: int = 6, beams: int = 181, t0: float = 1000.0, seed: int = 0,
                 sensor_pose=(0.2, 0.0, 0.0), intensities: bool = False, range_max: float = 30.0):
    """A merged time-ordered list: odometry at 10 Hz, scans at 5 Hz (between odometry stamps)."""
    rng = np.random.default_rng(seed)
    recs = []
    amin = -math.pi / 2
    inc = math.pi / (beams - 1)
    for k in range(2 * n_scans + 2):
        t = t0 + 0.1 * k
        pose = np.array([0.3 * k, 0.05 * k, float((0.4 * k + math.pi) % (2 * math.pi) - math.pi)])
        recs.append(OdometryPose(t, pose))
        if k % 2 == 0 and k // 2 < n_scans:
            r = np.round(rng.uniform(0.2, range_max * 1.1, beams), 3)      # some no-returns
            recs.append(Scan(stamp=t + 0.05, ranges=r, angle_min=amin, angle_increment=inc,
                             range_min=0.1, range_max=range_max, sensor_pose=np.array(sensor_pose, float),
                             intensities=np.round(rng.uniform(0, 100, beams)) if intensities else None))
    return recs


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    p = Path(path)
    files = sorted(p.rglob('*')) if p.is_dir() else [p]
    for f in files:
        if f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()


def split(records):
    scans = [r for r in records if isinstance(r, Scan)]
    odom = [r for r in records if isinstance(r, OdometryPose)]
    return scans, odom
