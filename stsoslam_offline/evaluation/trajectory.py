"""TUM trajectory files and ground-truth metrics (ATE, RPE) following evo's definitions.

evo (M. Grupp, github.com/MichaelGrupp/evo) conventions reproduced here for planar poses:

- association (``evo.core.sync.associate_trajectories``): each reference stamp is paired with
  the nearest estimate stamp when they differ by less than ``t_max_diff`` (default 0.01 s),
  one-to-one;
- alignment (``--align``, optionally ``--correct_scale``): Umeyama's least-squares similarity
  of the estimate's positions onto the reference's (S. Umeyama, "Least-squares estimation of
  transformation parameters between two point patterns", IEEE TPAMI 13(4), 1991). With z = 0
  the SE(3) solution is the SE(2) one computed here;
- APE (translation part): |p_ref,i - p_est,i|; rotation: |wrap(theta_est - theta_ref)|;
- RPE: E_i = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) over pairs (i, j); ``delta_unit='frames'`` uses
  consecutive pairs (0, d), (d, 2d), ...; ``'m'`` uses evo's ``filter_pairs_by_path``
  (consecutive indices at which the estimate's travelled path has grown by >= delta);
  translation part |t(E_i)|, rotation part |angle(E_i)|;
- statistics: rmse, mean, median, std, min, max, sse.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.geometry import between, compose, inverse, quaternion_to_yaw, wrap_angle, yaw_to_quaternion
from stsoslam_offline.types import Trajectory

F64 = NDArray[np.float64]


# --------------------------------------------------------------------------- TUM files

def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (``t x y z qx qy qz qw`` per line; ``#`` comments skipped).

    z and the roll/pitch of the quaternion are dropped (planar trajectory: yaw only). Rows are
    returned in file order.

    Raises:
        EvaluationError: unreadable file, wrong field count, non-numeric or non-finite values or a
            zero quaternion (message names file:line), or no poses at all.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as err:
        raise EvaluationError(f'{path}: cannot read trajectory: {getattr(err, "strerror", None) or err}',
                              path=str(path)) from err
    rows: list[list[float]] = []
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith('#'):
            continue
        tok = s.replace(',', ' ').split()
        if len(tok) != 8:
            raise EvaluationError(f'{path}:{no}: a TUM pose needs 8 fields (t x y z qx qy qz qw), '
                                  f'got {len(tok)}', path=str(path), line=no)
        try:
            vals = [float(t) for t in tok]
        except ValueError as err:
            raise EvaluationError(f'{path}:{no}: not a number: {err}', path=str(path), line=no) from err
        if not all(np.isfinite(vals)):
            raise EvaluationError(f'{path}:{no}: non-finite value', path=str(path), line=no)
        if sum(v * v for v in vals[4:]) < 1e-12:
            raise EvaluationError(f'{path}:{no}: zero quaternion', path=str(path), line=no)
        rows.append(vals)
    if not rows:
        raise EvaluationError(f'{path}: no poses in trajectory file', path=str(path))
    a = np.asarray(rows)
    yaw = quaternion_to_yaw(a[:, 4], a[:, 5], a[:, 6], a[:, 7])
    return Trajectory(stamps=a[:, 0].copy(), poses=np.column_stack((a[:, 1], a[:, 2], yaw)))


def format_tum(traj: Trajectory) -> str:
    """TUM text of a planar trajectory (z = 0, quaternion about z; 9 decimals for stamps)."""
    q = yaw_to_quaternion(traj.poses[:, 2])
    out = ['# timestamp x y z qx qy qz qw']
    for t, p, qq in zip(traj.stamps.tolist(), traj.poses.tolist(), q.tolist()):
        out.append(f'{t:.9f} {p[0]:.9f} {p[1]:.9f} 0 {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}')
    return '\n'.join(out) + '\n'


def write_tum(traj: Trajectory, path: str | Path) -> Path:
    """Write ``traj`` as TUM atomically (temp file in the same folder, then rename).

    Raises:
        OutputError: the file cannot be written.
    """
    from stsoslam_offline.atomic import atomic_open
    path = Path(path)
    with atomic_open(path, 'w') as fh:
        fh.write(format_tum(traj))
    return path


# --------------------------------------------------------------------------- association, alignment

def associate(ref: Trajectory, est: Trajectory, t_max_diff: float = 0.01,
              t_offset: float = 0.0) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """One-to-one nearest-stamp pairs (ref index, est index) differing by less than ``t_max_diff``.

    ``t_offset`` is added to the estimate's stamps first (evo's ``--t_offset``).
    """
    est_t = est.stamps + t_offset
    order = np.argsort(est_t, kind='stable')
    st = est_t[order]
    if st.shape[0] == 0 or len(ref) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    k = np.searchsorted(st, ref.stamps)
    lo = np.clip(k - 1, 0, st.shape[0] - 1)
    hi = np.clip(k, 0, st.shape[0] - 1)
    pick = np.where(np.abs(st[hi] - ref.stamps) < np.abs(st[lo] - ref.stamps), hi, lo)
    diff = np.abs(st[pick] - ref.stamps)
    ok = diff < t_max_diff
    ri = np.flatnonzero(ok)
    ei = order[pick[ok]]
    d = diff[ok]
    # one-to-one: an estimate pose claimed by several reference poses keeps the closest
    o = np.lexsort((d, ei))
    first = np.ones(o.shape[0], bool)
    first[1:] = ei[o][1:] != ei[o][:-1]
    keep = np.sort(o[first])
    return ri[keep].astype(np.int64), ei[keep].astype(np.int64)


def umeyama_2d(src: F64, dst: F64, with_scale: bool = False) -> tuple[F64, F64, float]:
    """Least-squares R (2, 2), t (2,), s with dst ≈ s R src + t (Umeyama 1991, eqs. 40-42).

    Raises:
        EvaluationError: fewer than 2 points, or all points coincide.
    """
    n = src.shape[0]
    if n < 2:
        raise EvaluationError(f'alignment needs at least 2 associated poses, got {n}')
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum() / n)
    if var_s < 1e-18:
        raise EvaluationError('alignment impossible: the estimated positions all coincide')
    C = xd.T @ xs / n
    U, D, Vt = np.linalg.svd(C)
    S = np.eye(2)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[1, 1] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def align(est: Trajectory, ref: Trajectory, with_scale: bool = False) -> tuple[Trajectory, dict]:
    """Estimate moved onto the reference (both already associated, same length)."""
    R, t, s = umeyama_2d(est.poses[:, :2], ref.poses[:, :2], with_scale)
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    xy = s * est.poses[:, :2] @ R.T + t
    poses = np.column_stack((xy, wrap_angle(est.poses[:, 2] + yaw)))
    return Trajectory(est.stamps, poses), {'rotation_deg': float(np.degrees(yaw)),
                                           'translation_m': t.tolist(), 'scale': s}


# --------------------------------------------------------------------------- metrics

def error_statistics(err: F64) -> dict:
    """evo's statistics of an error array: rmse, mean, median, std, min, max, sse, n."""
    if err.size == 0:
        nan = float('nan')
        return {'rmse': nan, 'mean': nan, 'median': nan, 'std': nan, 'min': nan, 'max': nan,
                'sse': 0.0, 'n': 0}
    return {'rmse': float(np.sqrt(np.mean(err ** 2))), 'mean': float(np.mean(err)),
            'median': float(np.median(err)), 'std': float(np.std(err)), 'min': float(np.min(err)),
            'max': float(np.max(err)), 'sse': float(np.sum(err ** 2)), 'n': int(err.size)}


def rpe_pairs(poses: F64, delta: float, delta_unit: str = 'frames', all_pairs: bool = False,
              rel_delta_tol: float = 0.1) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index pairs (i, j) for the RPE, as evo's ``id_pairs_from_delta`` chooses them.

    Args:
        poses: (T, 3) the trajectory whose path length decides metre deltas.
        delta: step in frames (integer) or metres.
        delta_unit: 'frames' or 'm'.
        all_pairs: every start index instead of consecutive pairs.
        rel_delta_tol: with all_pairs and metres, accept |path - delta| <= tol * delta.
    Raises:
        EvaluationError: bad delta or unit.
    """
    T = poses.shape[0]
    if delta_unit == 'frames':
        if delta < 1 or float(delta) != int(delta):
            raise EvaluationError(f'RPE delta in frames must be a positive integer, got {delta}')
        d = int(delta)
        if all_pairs:
            i = np.arange(max(T - d, 0))
            return i.astype(np.int64), (i + d).astype(np.int64)
        ids = np.arange(0, T, d)
        return ids[:-1].astype(np.int64), ids[1:].astype(np.int64)
    if delta_unit != 'm':
        raise EvaluationError(f"RPE delta unit must be 'frames' or 'm', got {delta_unit!r}")
    if delta <= 0:
        raise EvaluationError(f'RPE delta in metres must be > 0, got {delta}')
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    path = np.concatenate(([0.0], np.cumsum(steps)))
    if all_pairs:
        tol = rel_delta_tol * delta
        i_list, j_list = [], []
        for i in range(T - 1):       # evo's search; T is a few thousand poses at most
            rest = path[i + 1:] - path[i]
            c = int(np.argmin(np.abs(rest - delta)))
            if abs(rest[c] - delta) <= tol:
                i_list.append(i)
                j_list.append(i + 1 + c)
        return np.asarray(i_list, np.int64), np.asarray(j_list, np.int64)
    ids = []
    acc = 0.0
    for k in range(T):               # sequential by definition (the path restarts at each pick)
        if k:
            acc += steps[k - 1]
        if acc >= delta:
            ids.append(k)
            acc = 0.0
    ids_a = np.asarray(ids, np.int64)
    return ids_a[:-1], ids_a[1:]


def ate(ref: Trajectory, est: Trajectory) -> dict:
    """Absolute errors of associated, aligned trajectories: translation [m] and rotation [deg]."""
    d = est.poses[:, :2] - ref.poses[:, :2]
    trans = np.hypot(d[:, 0], d[:, 1])
    rot = np.degrees(np.abs(wrap_angle(est.poses[:, 2] - ref.poses[:, 2])))
    return {'translation_m': error_statistics(trans), 'rotation_deg': error_statistics(rot)}


def rpe(ref: Trajectory, est: Trajectory, delta: float = 1, delta_unit: str = 'frames',
        all_pairs: bool = False, pairs_from_reference: bool = False) -> dict:
    """Relative errors E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) of associated trajectories."""
    i, j = rpe_pairs(ref.poses if pairs_from_reference else est.poses, delta, delta_unit, all_pairs)
    if i.size == 0:
        raise EvaluationError(f'RPE: no pose pairs for delta = {delta} {delta_unit} '
                              f'({len(est)} associated poses)')
    q = between(ref.poses[i], ref.poses[j])
    p = between(est.poses[i], est.poses[j])
    E = compose(inverse(q), p)
    return {'translation_m': error_statistics(np.hypot(E[:, 0], E[:, 1])),
            'rotation_deg': error_statistics(np.degrees(np.abs(wrap_angle(E[:, 2])))),
            'pairs': int(i.size), 'delta': delta, 'delta_unit': delta_unit}


def evaluate_groundtruth(traj: Trajectory, gt: Trajectory, *, t_max_diff: float = 0.01,
                         t_offset: float = 0.0, align_trajectories: bool = True,
                         correct_scale: bool = False, rpe_delta: float = 1,
                         rpe_delta_unit: str = 'frames', rpe_all_pairs: bool = False) -> dict:
    """ATE and RPE of an estimate against a ground-truth trajectory, evo-compatible.

    Args:
        traj: the estimate.
        gt: the reference.
        t_max_diff: association tolerance [s] (evo's ``--t_max_diff``).
        t_offset: added to the estimate's stamps before association [s].
        align_trajectories: Umeyama-align the estimate first (evo's ``--align``) for the ATE;
            the RPE is invariant to it (without scale correction).
        correct_scale: also estimate a scale (evo's ``--correct_scale``).
        rpe_delta, rpe_delta_unit, rpe_all_pairs: the RPE pairs (evo's ``--delta``,
            ``--delta_unit f|m``, ``--all_pairs``).
    Returns:
        dict ``{'associated', 'reference_poses', 'estimate_poses', 'alignment',
        'ate': {'translation_m': stats, 'rotation_deg': stats},
        'rpe': {'translation_m': stats, 'rotation_deg': stats, 'pairs', 'delta', 'delta_unit'}}``
        with stats = {rmse, mean, median, std, min, max, sse, n}.
    Raises:
        EvaluationError: fewer than 2 associated poses, or no RPE pair.
    """
    ri, ei = associate(gt, traj, t_max_diff, t_offset)
    if ri.size < 2:
        raise EvaluationError(f'ground truth: only {ri.size} of {len(gt)} reference poses have an '
                              f'estimate within {t_max_diff} s (estimate {len(traj)} poses); '
                              'check the stamps or --t_max_diff')
    ref = Trajectory(gt.stamps[ri], gt.poses[ri])
    est = Trajectory(traj.stamps[ei], traj.poses[ei])
    alignment = None
    est_al = est
    if align_trajectories or correct_scale:
        est_al, alignment = align(est, ref, with_scale=correct_scale)
    # the RPE is taken on the unaligned estimate unless the scale is corrected (evo aligns
    # first too; SE(2) alignment does not change relative poses)
    rpe_est = est_al if correct_scale else est
    return {'associated': int(ri.size), 'reference_poses': len(gt), 'estimate_poses': len(traj),
            't_max_diff': t_max_diff, 'alignment': alignment, 'ate': ate(ref, est_al),
            'rpe': rpe(ref, rpe_est, rpe_delta, rpe_delta_unit, rpe_all_pairs)}
