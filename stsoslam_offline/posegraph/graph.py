"""Pose-graph nodes and edges (SE(2)), as flat arrays.

A node is a pose x_i = (x, y, θ) in the world. An edge (i, j, z, Ω) says "pose j seen from
pose i is z" with information Ω (3×3, SPD): its residual is e = z⁻¹ ⊕ (x_i⁻¹ ⊕ x_j)
(g2o's EdgeSE2; Grisetti et al., "A tutorial on graph-based SLAM", 2010, eq. 30), angle
wrapped, and the cost ½ eᵀ Ω e.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

ODOMETRY = 0     # consecutive keyframes
LOOP = 1         # a revisit (scan-to-submap registration)
PATH = 2         # the filter path's relative pose over a few keyframes (robust, never pruned)


@dataclass
class PoseGraph:
    """Nodes (N, 3) and a growing set of edges, stored as array chunks (one per ``add_edges``
    call; ``add_edge`` adds a chunk of one).

    Attributes:
        nodes: (N, 3) current pose estimates [m, m, rad].
    """
    nodes: F64
    _chunks: list = field(default_factory=list)    # (i (E,), j (E,), z (E, 3), info (E, 3, 3), kind (E,))
    _count: int = 0

    def __post_init__(self) -> None:
        self.nodes = np.array(self.nodes, float).reshape(-1, 3)

    @property
    def num_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def num_edges(self) -> int:
        return self._count

    def add_edge(self, i: int, j: int, z: ArrayLike, info: ArrayLike, kind: int = ODOMETRY) -> int:
        """Add edge i → j with measurement z (3,) and information (3, 3); returns its index.

        Raises:
            ValueError: node index out of range, i == j, or information not SPD.
        """
        return int(self.add_edges([i], [j], np.asarray(z, float).reshape(1, 3),
                                  np.asarray(info, float).reshape(1, 3, 3), kind)[0])

    def add_edges(self, i: ArrayLike, j: ArrayLike, z: ArrayLike, info: ArrayLike,
                  kind: int | ArrayLike = ODOMETRY) -> NDArray[np.int64]:
        """Add edges i[e] → j[e] with measurements z (E, 3) and information (E, 3, 3) at once
        (symmetrised, angles of z wrapped, as ``add_edge``); returns their indices (E,).

        Raises:
            ValueError: a node index out of range, i == j, or an information not SPD.
        """
        i = np.asarray(i, np.int64).reshape(-1)
        j = np.asarray(j, np.int64).reshape(-1)
        E = i.shape[0]
        if E == 0:
            return np.zeros(0, np.int64)
        n = self.num_nodes
        bad = (i < 0) | (i >= n) | (j < 0) | (j >= n) | (i == j)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f'edge {i[k]} -> {j[k]}: nodes must be distinct and in [0, {n})')
        om = np.asarray(info, float).reshape(E, 3, 3)
        om = 0.5 * (om + om.transpose(0, 2, 1))
        notpd = np.linalg.eigvalsh(om)[:, 0] <= 0
        if notpd.any():
            k = int(np.flatnonzero(notpd)[0])
            raise ValueError(f'edge {i[k]} -> {j[k]}: information matrix is not positive definite')
        z = np.array(z, float).reshape(E, 3)
        z[:, 2] = (z[:, 2] + np.pi) % (2 * np.pi) - np.pi
        kinds = np.broadcast_to(np.asarray(kind, np.int8), (E,)).copy()
        self._chunks.append((i.copy(), j.copy(), z, om, kinds))
        self._count += E
        return np.arange(self._count - E, self._count, dtype=np.int64)

    def arrays(self) -> tuple[NDArray[np.int64], NDArray[np.int64], F64, F64, NDArray[np.int8]]:
        """(i (E,), j (E,), z (E, 3), info (E, 3, 3), kind (E,)) of all edges."""
        if self._count == 0:
            return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)),
                    np.zeros((0, 3, 3)), np.zeros(0, np.int8))
        if len(self._chunks) > 1:
            self._chunks = [tuple(np.concatenate(parts) for parts in zip(*self._chunks))]
        return self._chunks[0]


def edge_residuals(nodes: F64, ei: NDArray[np.int64], ej: NDArray[np.int64], z: F64) -> F64:
    """(E, 3) residuals e = z⁻¹ ⊕ (x_i⁻¹ ⊕ x_j), angle wrapped to [-π, π)."""
    xi, xj = nodes[ei], nodes[ej]
    ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    dx, dy = xj[:, 0] - xi[:, 0], xj[:, 1] - xi[:, 1]
    # x_i⁻¹ ⊕ x_j in i's frame, then minus z in z's frame
    lx = ci * dx + si * dy - z[:, 0]
    ly = -si * dx + ci * dy - z[:, 1]
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    e = np.empty((ei.shape[0], 3))
    e[:, 0] = cz * lx + sz * ly
    e[:, 1] = -sz * lx + cz * ly
    e[:, 2] = (xj[:, 2] - xi[:, 2] - z[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return e
