"""Raising a stop (SIGINT / SIGTERM / a batch stop) from a signal handler, but not inside numba.

A Python signal handler runs at the next bytecode of the main thread, wherever that is. When it
is numba's own Python code called back from C — loading a cached kernel
(``ExecutionEngine._raw_object_cache_getbuffer``, a ctypes callback) or boxing a kernel's
results — the exception is lost ("Exception ignored on calling ctypes callback function") or
turned into ``SystemError: ... returned a result with an exception set`` (both seen in CI).

:func:`raise_when_safe` raises at once unless the interrupted frame (or its caller) belongs to
numba or llvmlite; then it re-arms a 20 ms ``ITIMER_REAL`` and tries again from the SIGALRM
handler, so the stop lands in the project's code (or numpy's, scipy's) a moment later.
"""
from __future__ import annotations

import os
import signal
from types import FrameType
from typing import Callable

RETRY_S = 0.02
_FRAMES_CHECKED = 2


def _package_dirs() -> tuple[str, ...]:
    dirs = []
    for name in ('numba', 'llvmlite'):
        try:
            mod = __import__(name)
        except ImportError:
            continue
        dirs.append(os.path.dirname(os.path.abspath(mod.__file__)) + os.sep)
    return tuple(dirs)


_UNSAFE_DIRS = _package_dirs()


def in_compiled_machinery(frame: FrameType | None) -> bool:
    """True when ``frame`` or its caller is numba's or llvmlite's Python code."""
    for _ in range(_FRAMES_CHECKED):
        if frame is None:
            return False
        if frame.f_code.co_filename.startswith(_UNSAFE_DIRS):
            return True
        frame = frame.f_back
    return False


def raise_when_safe(make_stop: Callable[[], BaseException], frame: FrameType | None) -> None:
    """Raise ``make_stop()`` now, or from SIGALRM after :data:`RETRY_S` when ``frame`` is inside
    numba / llvmlite (repeatedly, until it is not). Main thread only (signal handlers)."""
    if not in_compiled_machinery(frame):
        cancel_retry()
        raise make_stop()

    def retry(_signum, retry_frame):
        raise_when_safe(make_stop, retry_frame)

    signal.signal(signal.SIGALRM, retry)
    signal.setitimer(signal.ITIMER_REAL, RETRY_S)


def cancel_retry() -> None:
    """Disarm a pending retry (the stop was raised, or the guarded block is left)."""
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
