"""Batched SE(2) algebra. Poses are (..., 3) arrays (x, y, theta); angles wrapped to [-pi, pi)."""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


def wrap_angle(a: ArrayLike) -> F64:
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(a, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def compose(a: ArrayLike, b: ArrayLike) -> F64:
    """a ⊕ b: pose b (expressed in a's frame) mapped to the world. Broadcasts over leading axes."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    th = wrap_angle(a[..., 2] + b[..., 2])
    return np.stack((x, y, th), axis=-1)


def inverse(a: ArrayLike) -> F64:
    """⊖a, so that compose(a, inverse(a)) == 0."""
    a = np.asarray(a, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack((x, y, wrap_angle(-a[..., 2])), axis=-1)


def between(a: ArrayLike, b: ArrayLike) -> F64:
    """⊖a ⊕ b: pose b expressed in the frame of pose a (the odometry increment a → b)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    return np.stack((c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])), axis=-1)


def transform_points(pose: ArrayLike, pts: ArrayLike) -> F64:
    """Points (..., K, 2) in the frame of ``pose`` (..., 3) mapped to the world."""
    pose = np.asarray(pose, float)
    pts = np.asarray(pts, float)
    c = np.cos(pose[..., 2])[..., None]
    s = np.sin(pose[..., 2])[..., None]
    x = pose[..., 0][..., None] + c * pts[..., 0] - s * pts[..., 1]
    y = pose[..., 1][..., None] + s * pts[..., 0] + c * pts[..., 1]
    return np.stack((x, y), axis=-1)


def interpolate_pose(a: ArrayLike, b: ArrayLike, f: ArrayLike) -> F64:
    """Pose at fraction f ∈ [0, 1] between a and b: linear in x, y; shortest arc in theta."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    f = np.asarray(f, float)[..., None] if np.ndim(f) else float(f)
    out = a + f * (b - a)
    dth = wrap_angle(b[..., 2] - a[..., 2])
    fth = f[..., 0] if np.ndim(f) else f
    out[..., 2] = wrap_angle(a[..., 2] + fth * dth)
    return out


def circular_mean(angles: ArrayLike, weights: ArrayLike | None = None, axis: int = -1) -> F64:
    """Weighted circular mean of angles along ``axis``."""
    angles = np.asarray(angles, float)
    w = np.ones_like(angles) if weights is None else np.broadcast_to(np.asarray(weights, float), angles.shape)
    return wrap_angle(np.arctan2((w * np.sin(angles)).sum(axis), (w * np.cos(angles)).sum(axis)))


def rotation(theta: ArrayLike) -> F64:
    """(..., 2, 2) rotation matrices."""
    theta = np.asarray(theta, float)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack((np.stack((c, -s), -1), np.stack((s, c), -1)), -2)


def yaw_to_quaternion(theta: ArrayLike) -> F64:
    """(..., 4) quaternion (qx, qy, qz, qw) of a rotation about z."""
    theta = np.asarray(theta, float)
    z = np.zeros_like(theta)
    return np.stack((z, z, np.sin(theta / 2), np.cos(theta / 2)), -1)


def quaternion_to_yaw(qx: ArrayLike, qy: ArrayLike, qz: ArrayLike, qw: ArrayLike) -> F64:
    """Yaw of a quaternion (its rotation about z after projecting out roll and pitch)."""
    qx, qy, qz, qw = (np.asarray(v, float) for v in (qx, qy, qz, qw))
    return wrap_angle(np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))
