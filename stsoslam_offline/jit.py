"""Compiled kernels: the project's one entry point to numba.

The filter's per-step work is many small arrays (tens of particles × a few observations ×
2-D / 3-D states): numpy's per-call overhead, not arithmetic, sets its cost. numba compiles
plain loops over particles into machine code, which removes that overhead while the numpy
code stays the reference the kernels are tested against (``filter.kernels``).

``njit`` is numba's with the project's settings:
- ``cache=True``: compiled once per machine into ``__pycache__`` (or numba's user cache when
  the package folder is read-only), so only the first run pays the compilation;
- ``fastmath=False`` (numba's default, kept explicit): IEEE arithmetic, so reruns are
  byte-identical;
- ``nogil=True``: kernels release the GIL (threads of a batch do not serialise on them).
"""
from __future__ import annotations

from numba import njit as _njit

__all__ = ['njit']


def njit(*args, **kwargs):
    """``numba.njit`` with ``cache=True, nogil=True, fastmath=False`` unless given."""
    kwargs.setdefault('cache', True)
    kwargs.setdefault('nogil', True)
    kwargs.setdefault('fastmath', False)
    return _njit(*args, **kwargs)
