"""Random candidate-list association cases shared by the association tests."""
from __future__ import annotations

import numpy as np


def random_candidate_tables(rng: np.random.Generator, P: int, M: int, L: int, K: int,
                            values) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(slots (P, M, K), d2 (P, M, K), dense d2 (P, M, L)) of the same random cases.

    Each observation gets up to K distinct candidate landmarks with d² drawn from ``values``
    (few distinct values: many exact ties); rows are padded with slot -1 / d² inf and sorted
    by slot, pads first, as a real candidate row is laid out."""
    slots = np.full((P, M, K), -1, np.intp)
    d2c = np.full((P, M, K), np.inf)
    dense = np.full((P, M, L), np.inf)
    for p in range(P):
        for j in range(M):
            k = int(rng.integers(0, K + 1))
            s = np.sort(rng.choice(L, k, replace=False))
            v = rng.choice(values, k)
            slots[p, j, :k] = s
            d2c[p, j, :k] = v
            dense[p, j, s] = v
    order = np.argsort(slots, axis=-1, kind='stable')
    return np.take_along_axis(slots, order, -1), np.take_along_axis(d2c, order, -1), dense
