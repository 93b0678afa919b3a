"""The relations metric of Kümmerle et al. 2009.

R. Kümmerle, B. Steder, C. Dornhege, M. Ruhnke, G. Grisetti, C. Stachniss, A. Kleiner,
"On measuring the accuracy of SLAM algorithms", Autonomous Robots 27(4):387-407, 2009.

A relations file lists reference relative motions delta*_ij = x*_i ⊖ x*_j between pairs of
scan stamps (``t1 t2 x y z roll pitch yaw``: the pose at t2 in the frame of the pose at t1).
For each relation the estimate's relative motion delta_ij = between(x_t1, x_t2) is compared
with it (the paper's eq. 1 with the error delta_ij ⊖ delta*_ij):

    e_ij = delta*_ij^-1 ⊕ delta_ij,   trans_ij = |(e_x, e_y)|,   rot_ij = |wrap(e_theta)|

reported as mean ± std of the absolute errors and of the squared errors (the paper's Table
gives both), overall and split into short (|t2 - t1| <= 30 s) and long relations.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from stsoslam_offline.errors import EvaluationError
from stsoslam_offline.geometry import between, compose, inverse, wrap_angle
from stsoslam_offline.types import Trajectory

F64 = NDArray[np.float64]

SHORT_RELATION_S = 30.0


@dataclass(frozen=True, slots=True)
class Relations:
    """Reference relative motions (planar part of the file's 6-DoF relations)."""
    t1: F64            # (N,) [s]
    t2: F64            # (N,) [s]
    delta: F64         # (N, 3) pose at t2 in the frame of the pose at t1 (x, y, yaw)
    lines: NDArray[np.int64]   # (N,) 1-based line numbers in the file
    path: str

    def __len__(self) -> int:
        return int(self.t1.shape[0])


def read_relations(path: str | Path) -> Relations:
    """Read a Freiburg relations file (``t1 t2 x y z roll pitch yaw`` per line).

    Blank lines and lines starting with ``#`` are skipped.

    Raises:
        EvaluationError: the file cannot be read, or a line is malformed (message names file:line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8', errors='strict')
    except (OSError, UnicodeDecodeError) as err:
        raise EvaluationError(f'{path}: cannot read relations file: {getattr(err, "strerror", None) or err}',
                              path=str(path)) from err
    rows: list[list[float]] = []
    line_nos: list[int] = []
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith('#'):
            continue
        tok = s.split()
        if len(tok) != 8:
            raise EvaluationError(f'{path}:{no}: a relation needs 8 fields '
                                  f'(t1 t2 x y z roll pitch yaw), got {len(tok)}', path=str(path), line=no)
        try:
            vals = [float(t) for t in tok]
        except ValueError as err:
            raise EvaluationError(f'{path}:{no}: not a number in relation: {err}',
                                  path=str(path), line=no) from err
        if not all(np.isfinite(vals)):
            raise EvaluationError(f'{path}:{no}: non-finite value in relation', path=str(path), line=no)
        rows.append(vals)
        line_nos.append(no)
    if not rows:
        raise EvaluationError(f'{path}: no relations in file', path=str(path))
    a = np.asarray(rows)
    return Relations(t1=a[:, 0], t2=a[:, 1], delta=np.column_stack((a[:, 2], a[:, 3], wrap_angle(a[:, 7]))),
                     lines=np.asarray(line_nos, np.int64), path=str(path))


def match_stamps(stamps: F64, query: F64, tol_s: float) -> NDArray[np.int64]:
    """Index of the trajectory stamp nearest each query stamp, or -1 when none is within ``tol_s``.

    Args:
        stamps: (T,) trajectory stamps [s] (any order).
        query: (N,) stamps to look up [s].
        tol_s: largest accepted difference [s].
    """
    order = np.argsort(stamps, kind='stable')
    st = stamps[order]
    if st.shape[0] == 0:
        return np.full(query.shape[0], -1, np.int64)
    k = np.clip(np.searchsorted(st, query), 1, max(st.shape[0] - 1, 1))
    lo = np.clip(k - 1, 0, st.shape[0] - 1)
    hi = np.clip(k, 0, st.shape[0] - 1)
    pick = np.where(np.abs(st[hi] - query) < np.abs(st[lo] - query), hi, lo)
    ok = np.abs(st[pick] - query) <= tol_s
    return np.where(ok, order[pick], -1).astype(np.int64)


def _stats(v: F64) -> dict:
    if v.size == 0:
        return {'mean': float('nan'), 'std': float('nan'), 'max': float('nan'), 'n': 0}
    return {'mean': float(v.mean()), 'std': float(v.std()), 'max': float(v.max()), 'n': int(v.size)}


def _summary(trans: F64, rot_deg: F64) -> dict:
    return {
        'translational_m': _stats(trans),
        'rotational_deg': _stats(rot_deg),
        'translational_sq_m2': _stats(trans ** 2),
        'rotational_sq_deg2': _stats(rot_deg ** 2),
        'relations_used': int(trans.size),
    }


def relation_errors(traj: Trajectory, rel: Relations, tol_s: float = 1e-3) -> dict:
    """Per-relation errors of ``traj`` (arrays) and which relations could be matched.

    Returns:
        dict with ``used`` (N,) bool, ``trans_m`` and ``rot_deg`` (N,) (NaN where unmatched),
        ``i1``, ``i2`` (N,) trajectory indices (-1 where unmatched).
    """
    i1 = match_stamps(traj.stamps, rel.t1, tol_s)
    i2 = match_stamps(traj.stamps, rel.t2, tol_s)
    used = (i1 >= 0) & (i2 >= 0)
    trans = np.full(len(rel), np.nan)
    rot = np.full(len(rel), np.nan)
    if used.any():
        est = between(traj.poses[i1[used]], traj.poses[i2[used]])       # (U, 3)
        e = compose(inverse(rel.delta[used]), est)
        trans[used] = np.hypot(e[:, 0], e[:, 1])
        rot[used] = np.degrees(np.abs(wrap_angle(e[:, 2])))
    return {'used': used, 'trans_m': trans, 'rot_deg': rot, 'i1': i1, 'i2': i2}


def evaluate_relations(traj: Trajectory, relations_path: str | Path, tol_s: float = 1e-3,
                       short_s: float = SHORT_RELATION_S) -> dict:
    """Score a trajectory with the relations metric (see the module docstring).

    Args:
        traj: estimated trajectory; its stamps must include the relations' scan stamps.
        relations_path: the relations file.
        tol_s: a relation stamp matches a trajectory stamp within this difference [s].
        short_s: relations with |t2 - t1| <= short_s are "short", the rest "long".
    Returns:
        dict with ``translational_m`` / ``rotational_deg`` ({mean, std, max, n}) of the absolute
        errors, ``translational_sq_m2`` / ``rotational_sq_deg2`` of the squared errors,
        ``relations_used``, ``relations_total``, ``unmatched`` (count) and
        ``unmatched_first`` (up to 5 ``file:line`` of unmatched relations), and ``short`` /
        ``long`` sub-dicts with the same statistics.
    Raises:
        EvaluationError: unreadable or malformed file, or no relation matches the trajectory.
    """
    rel = read_relations(relations_path)
    err = relation_errors(traj, rel, tol_s)
    used = err['used']
    if not used.any():
        span = (f'{traj.stamps.min():.3f} .. {traj.stamps.max():.3f} s' if len(traj) else 'empty')
        raise EvaluationError(f'{rel.path}: none of the {len(rel)} relations matches a trajectory stamp '
                              f'within {tol_s * 1e3:g} ms (relations {rel.t1.min():.3f} .. '
                              f'{rel.t2.max():.3f} s; trajectory {span})', path=rel.path)
    dt = np.abs(rel.t2 - rel.t1)
    out = _summary(err['trans_m'][used], err['rot_deg'][used])
    out['relations_total'] = len(rel)
    out['unmatched'] = int((~used).sum())
    out['unmatched_first'] = [f'{rel.path}:{n}' for n in rel.lines[~used][:5].tolist()]
    out['tolerance_s'] = tol_s
    out['short_threshold_s'] = short_s
    for name, sel in (('short', used & (dt <= short_s)), ('long', used & (dt > short_s))):
        out[name] = _summary(err['trans_m'][sel], err['rot_deg'][sel])
    return out
