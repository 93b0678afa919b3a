"""Ray-cast scans of known geometry for the front-end tests."""
from __future__ import annotations

import numpy as np

from stsoslam_offline.types import Scan


def raycast(walls: np.ndarray, pose, n_beams: int = 361, fov_deg: float = 180.0,
            sigma_r: float = 0.0, rng: np.random.Generator | None = None,
            range_max: float = 30.0, sensor_pose=(0.0, 0.0, 0.0), stamp: float = 0.0) -> Scan:
    """Scan of wall segments ``walls`` (W, 2, 2) [m] from robot ``pose`` (x, y, theta).

    Beams that hit nothing get ``range_max`` (a no-return). Gaussian range noise ``sigma_r``.
    """
    x, y, th = pose
    sx, sy, sth = sensor_pose
    c, s = np.cos(th), np.sin(th)
    ox, oy = x + c * sx - s * sy, y + s * sx + c * sy
    amin = -np.deg2rad(fov_deg) / 2
    inc = np.deg2rad(fov_deg) / (n_beams - 1)
    ang = th + sth + amin + inc * np.arange(n_beams)
    u = np.stack((np.cos(ang), np.sin(ang)), -1)                   # (N, 2)
    a = walls[:, 0]
    d = walls[:, 1] - walls[:, 0]                                 # (W, 2)
    # o + t u = a + s d  ->  [u, -d] [t, s]^T = a - o
    det = u[:, None, 0] * (-d[None, :, 1]) - u[:, None, 1] * (-d[None, :, 0])
    rhs = a[None] - np.array([ox, oy])
    with np.errstate(divide='ignore', invalid='ignore'):
        t = (rhs[..., 0] * (-d[None, :, 1]) - rhs[..., 1] * (-d[None, :, 0])) / det
        sp = (u[:, None, 0] * rhs[..., 1] - u[:, None, 1] * rhs[..., 0]) / det
    hit = (np.abs(det) > 1e-12) & (t > 1e-6) & (sp >= 0) & (sp <= 1)
    t = np.where(hit, t, np.inf).min(1)
    r = np.where(np.isfinite(t), t, range_max)
    if sigma_r > 0:
        noise = rng.normal(0.0, sigma_r, n_beams)
        r = np.where(np.isfinite(t), r + noise, r)
    return Scan(stamp=stamp, ranges=r, angle_min=amin, angle_increment=inc, range_min=0.05,
                range_max=range_max, sensor_pose=np.asarray(sensor_pose, float))


def room(w: float = 8.0, h: float = 6.0) -> np.ndarray:
    """(4, 2, 2) walls of a w x h room with its lower-left corner at the origin."""
    p = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    return np.stack((p, np.roll(p, -1, axis=0)), 1)


def line_in_robot_frame(wall: np.ndarray, pose) -> tuple[float, float]:
    """(rho >= 0, alpha) of the infinite line through ``wall`` seen from robot ``pose``."""
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    pts = (wall - [x, y]) @ np.array([[c, -s], [s, c]])       # world -> robot frame
    d = pts[1] - pts[0]
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    rho = float(n @ pts[0])
    if rho < 0:
        rho, n = -rho, -n
    return rho, float(np.arctan2(n[1], n[0]))
