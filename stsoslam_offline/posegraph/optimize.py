"""Sparse Levenberg-Marquardt on an SE(2) pose graph with a robust kernel on loop edges.

Minimises Σ_k w_k ½ e_kᵀ Ω_k e_k over the node poses (node 0 held fixed: the gauge), e_k the
edge residual of ``graph.edge_residuals``. Each iteration assembles the sparse normal
equations H Δ = -g from the analytic Jacobians of all edges at once (numpy, no per-edge
Python loop) and solves them with SuperLU (``scipy.sparse.linalg.spsolve``, COLAMD ordering);
the Marquardt damping scales diag(H). Loop edges carry a Cauchy kernel, ρ(s) = c²/2 ln(1 + s/c²)
of the squared Mahalanobis residual s, applied by iteratively re-weighting (w = 1 / (1 + s/c²)):
a false loop edge far from the consensus loses its pull instead of bending the map
(Agarwal et al., "Robust map optimization using dynamic covariance scaling", ICRA 2013, compare
the same family of kernels). After convergence, loop edges whose s exceeds ``prune_chi2`` are
switched off and the graph is re-optimised (a consistency check in the spirit of switchable
constraints, Sünderhauf & Protzel, IROS 2012, with the switch decided by the residual).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.linalg import spsolve

from stsoslam_offline.posegraph.graph import LOOP, ODOMETRY, PoseGraph, edge_residuals

F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class OptimizeReport:
    """What one ``optimize`` call did."""
    iterations: int               # LM iterations over all pruning rounds
    initial_cost: float           # robust cost at the start [-]
    final_cost: float
    loop_edges: int               # loop edges given
    loop_edges_pruned: int        # switched off by the residual check
    active: NDArray[np.bool_]     # (E,) edges left on


def _jacobians(nodes: F64, ei, ej, z) -> tuple[F64, F64, F64]:
    """Residuals (E, 3) and their Jacobians w.r.t. x_i and x_j, (E, 3, 3) each."""
    xi, xj = nodes[ei], nodes[ej]
    ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
    lx0 = ci * dx + si * dy
    ly0 = -si * dx + ci * dy
    e = edge_residuals(nodes, ei, ej, z)
    E = ei.shape[0]
    # A = Rzᵀ Riᵀ (2x2): rotation by -(θi + θz)
    ca, sa = cz * ci - sz * si, cz * si + sz * ci            # cos, sin of θi + θz
    Ji = np.zeros((E, 3, 3))
    Jj = np.zeros((E, 3, 3))
    Jj[:, 0, 0] = ca
    Jj[:, 0, 1] = sa
    Jj[:, 1, 0] = -sa
    Jj[:, 1, 1] = ca
    Ji[:, :2, :2] = -Jj[:, :2, :2]
    # d/dθi of Rzᵀ Riᵀ d = Rzᵀ (ly0, -lx0)
    Ji[:, 0, 2] = cz * ly0 - sz * lx0
    Ji[:, 1, 2] = -sz * ly0 - cz * lx0
    Ji[:, 2, 2] = -1.0
    Jj[:, 2, 2] = 1.0
    return e, Ji, Jj


def _chi2(e: F64, info: F64) -> F64:
    return np.einsum('ei,eij,ej->e', e, info, e)


def _cost(chi2: F64, loop: NDArray[np.bool_], c2: float) -> float:
    robust = np.where(loop, c2 * np.log1p(chi2 / c2), chi2)
    return 0.5 * float(robust.sum())


class _SpdSolver:
    """Solves the damped normal equations A Δ = b of one ``_solve_lm`` call (``refine.lm_solver``).

    ``'superlu'``: ``spsolve`` (SuperLU, COLAMD ordering and partial pivoting) every time, the
    reference. ``'spd'``: A is symmetric positive definite (JᵀWJ plus a positive damped
    diagonal) with one sparsity pattern for the whole call, so the fill-reducing ordering
    (minimum degree on A + Aᵀ) is found once, by the first factorisation, and later matrices are
    permuted to it and factorised without pivoting (SuperLU's symmetric mode, diagonal pivots:
    LU of an SPD matrix needs none). Measured on Intel's graph (5,595 unknowns): 41 → 19 ms a
    solve; the steps agree to ~1e-12 relative (round-off of a different elimination order).
    """

    def __init__(self, kind: str) -> None:
        if kind not in ('superlu', 'spd'):
            raise ValueError(f"lm_solver must be 'superlu' or 'spd', got {kind!r}")
        self.kind = kind
        self.order: NDArray[np.int64] | None = None

    def solve(self, A, b: F64) -> F64:
        if self.kind == 'superlu':
            return spsolve(A, b)
        from scipy.sparse.linalg import splu
        opts = dict(diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        try:
            if self.order is None:
                lu = splu(A, permc_spec='MMD_AT_PLUS_A', **opts)
                self.order = np.argsort(lu.perm_c)
                return lu.solve(b)
            q = self.order
            lu = splu(A[q][:, q].tocsc(), permc_spec='NATURAL', **opts)
            x = np.empty_like(b)
            x[q] = lu.solve(b[q])
            return x
        except RuntimeError:           # singular without pivoting: the caller raises λ
            return np.full_like(b, np.nan)


def _solve_lm(nodes: F64, ei, ej, z, info, loop, c2, lam0, max_iterations, tol, rel_tol,
              fixed: int = 1, solver: str = 'superlu'):
    N = nodes.shape[0]
    lin = _SpdSolver(solver)
    x = nodes.copy()
    e = edge_residuals(x, ei, ej, z)
    cost = _cost(_chi2(e, info), loop, c2)
    cost0 = cost
    lam = lam0
    # block index pattern of the four 3x3 blocks of every edge (rows, cols), fixed per graph
    bi = 3 * ei[:, None] + np.arange(3)          # (E, 3)
    bj = 3 * ej[:, None] + np.arange(3)
    rows = np.concatenate([np.repeat(a, 3, axis=1) for a in (bi, bi, bj, bj)], axis=1)
    cols = np.concatenate([np.tile(b, (1, 3)) for b in (bi, bj, bi, bj)], axis=1)
    rows, cols = rows.ravel(), cols.ravel()
    it = 0
    for it in range(1, max_iterations + 1):
        e, Ji, Jj = _jacobians(x, ei, ej, z)
        chi2 = _chi2(e, info)
        w = np.where(loop, 1.0 / (1.0 + chi2 / c2), 1.0)
        Wo = info * w[:, None, None]                  # (E, 3, 3) weighted information
        WJi = Wo @ Ji
        WJj = Wo @ Jj
        Jit = Ji.transpose(0, 2, 1)
        Jjt = Jj.transpose(0, 2, 1)
        blocks = np.concatenate([(Jit @ WJi).reshape(-1, 9), (Jit @ WJj).reshape(-1, 9),
                                 (Jjt @ WJi).reshape(-1, 9), (Jjt @ WJj).reshape(-1, 9)], axis=1)
        H = sp.coo_matrix((blocks.ravel(), (rows, cols)), shape=(3 * N, 3 * N)).tocsc()
        We = np.einsum('eij,ej->ei', Wo, e)
        g = np.zeros(3 * N)
        np.add.at(g, bi.ravel(), np.einsum('eji,ej->ei', Ji, We).ravel())
        np.add.at(g, bj.ravel(), np.einsum('eji,ej->ei', Jj, We).ravel())
        f3 = 3 * fixed
        H = H[f3:, f3:]                               # node 0 (the first ``fixed``) fixed
        g = g[f3:]
        d = H.diagonal()
        improved = False
        for _ in range(10):
            A = H + sp.diags(lam * np.maximum(d, 1e-9), format='csc')
            step = lin.solve(A, -g)
            if not np.all(np.isfinite(step)):
                lam *= 10.0
                continue
            xn = x.copy()
            xn[fixed:] += step.reshape(-1, 3)
            xn[:, 2] = (xn[:, 2] + np.pi) % (2 * np.pi) - np.pi
            en = edge_residuals(xn, ei, ej, z)
            cn = _cost(_chi2(en, info), loop, c2)
            if cn <= cost:
                improved = True
                rel = (cost - cn) / max(cost, 1e-12)
                x, cost = xn, cn
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 5.0
        if not improved:
            break
        if np.max(np.abs(step)) < tol or rel < rel_tol:
            break
    return x, it, cost0, cost


def optimize(graph: PoseGraph, *, cauchy_c: float = 2.0, prune_chi2: float | None = 16.0,
             max_iterations: int = 50, max_rounds: int = 4, tol: float = 1e-7,
             rel_tol: float = 1e-10,
             lambda0: float = 1e-4, fixed: int = 1, solver: str = 'superlu') -> OptimizeReport:
    """Optimise ``graph.nodes`` in place.

    Args:
        graph: the graph; its nodes are the initial guess and receive the solution.
        cauchy_c: Cauchy kernel scale on loop edges, in Mahalanobis units (c² compares to s).
        prune_chi2: after convergence, loop edges with s = eᵀΩe above this are switched off and
            the graph re-optimised (None: never). 16.3 is χ²(3) at 99.9 %.
        max_iterations: LM iterations per round.
        max_rounds: optimisation rounds (each after a pruning).
        tol: stop when no state component moves more than this [m or rad] ...
        rel_tol: ... or the cost falls by less than this fraction in an iteration.
        lambda0: initial Marquardt damping.
        fixed: the first this many nodes are held where they are (1: node 0, the gauge).
        solver: the linear solver of each LM step (``_SpdSolver``: 'superlu' | 'spd').
    Returns:
        OptimizeReport (iterations, costs, edges left on).
    """
    ei, ej, z, info, kind = graph.arrays()
    E = ei.shape[0]
    active = np.ones(E, bool)
    loop = kind == LOOP
    robust = kind != ODOMETRY          # loop and path edges carry the kernel; loops may be pruned
    c2 = float(cauchy_c) ** 2
    total_it = 0
    cost0 = cost = 0.0
    if E == 0 or graph.num_nodes <= fixed:
        return OptimizeReport(0, 0.0, 0.0, int(loop.sum()), 0, active)
    for rnd in range(max_rounds):
        a = active
        x, it, c0, cost = _solve_lm(graph.nodes, ei[a], ej[a], z[a], info[a], robust[a], c2,
                                    lambda0, max_iterations, tol, rel_tol, fixed, solver)
        if rnd == 0:
            cost0 = c0
        total_it += it
        graph.nodes = x
        if prune_chi2 is None:
            break
        chi2 = _chi2(edge_residuals(x, ei, ej, z), info)
        bad = active & loop & (chi2 > prune_chi2)
        if not bad.any():
            break
        active = active & ~bad
    return OptimizeReport(total_it, cost0, cost, int(loop.sum()), int((loop & ~active).sum()), active)


def optimize_windowed(graph: PoseGraph, window: int | None, **kw) -> OptimizeReport:
    """``optimize`` on graphs of at most ``window`` nodes; a longer graph in overlapping
    windows of ``window`` consecutive nodes (stride ``window // 2``), each window solved with
    the nodes before it held fixed (their edges into the window kept) and the edges reaching
    past it left to a later window. The nodes after a window are moved rigidly with its last
    node before the next window starts from them.

    Why: the sparse factor's fill grows faster than the graph when a long log revisits the
    same places many times (every revisit ties the copies together: Intel ×10, 18,541 nodes
    and 9,383 loops, SuperLU's factor held 366 / 474 MiB peak RSS in the two rounds, 344 s
    CPU); a window bounds it by the window's size. A graph of at most ``window`` nodes is
    solved as one (the same result as ``optimize``).

    Args:
        graph: as ``optimize``; its nodes receive the solution.
        window: nodes per window (None: always one solve).
        **kw: ``optimize``'s options.
    Returns:
        OptimizeReport over all edges (``active``: (E,) in the graph's order).
    """
    from stsoslam_offline.geometry import compose, inverse
    N = graph.num_nodes
    if window is None or N <= window:
        return optimize(graph, **kw)
    window = max(int(window), 2)
    ei, ej, z, info, kind = graph.arrays()
    E = ei.shape[0]
    active = np.ones(E, bool)
    lo, hi = np.minimum(ei, ej), np.maximum(ei, ej)
    x = graph.nodes.copy()
    total_it = 0
    cost0 = cost = None
    s = 0
    stride = max(window // 2, 1)
    while True:
        e_ = min(s + window, N)
        sel = np.flatnonzero(active & (hi >= s) & (hi < e_))
        past = np.unique(lo[sel][lo[sel] < s])                 # fixed nodes the window sees
        if s == 0:
            past = np.zeros(0, np.int64)
        members = np.concatenate((past, np.arange(s, e_)))
        nfix = past.size if past.size else 1    # the first window (or none seen): its first node
        remap = np.full(N, -1, np.int64)
        remap[members] = np.arange(members.size)
        sub = PoseGraph(x[members])
        sub.add_edges(remap[ei[sel]], remap[ej[sel]], z[sel], info[sel], kind[sel])
        rep = optimize(sub, fixed=nfix, **kw)
        total_it += rep.iterations
        cost0 = rep.initial_cost if cost0 is None else cost0 + rep.initial_cost
        cost = rep.final_cost
        active[sel[~rep.active]] = False
        old_last = x[e_ - 1].copy()
        x[s:e_] = sub.nodes[past.size:]
        if e_ >= N:
            break
        # the nodes after the window follow its last node rigidly until their own window
        x[e_:] = compose(compose(x[e_ - 1], inverse(old_last)), x[e_:])
        s += stride
    graph.nodes = x
    loop = kind == LOOP
    return OptimizeReport(total_it, float(cost0), float(cost), int(loop.sum()),
                          int((loop & ~active).sum()), active)
