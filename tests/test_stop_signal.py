"""stop_signal.raise_when_safe: a stop is not raised inside numba's Python code, but soon after."""
from __future__ import annotations

import sys
import time

import numba.core.codegen as numba_codegen
import pytest

from stsoslam_offline import stop_signal


class _Stop(KeyboardInterrupt):
    pass


def _numba_frame():
    """A frame whose code is numba's (compiled with numba's file name), like the ctypes
    callback ``ExecutionEngine._raw_object_cache_getbuffer`` that once swallowed a stop."""
    code = compile('import sys\nframe = sys._getframe()\n', numba_codegen.__file__, 'exec')
    scope: dict = {}
    exec(code, scope)
    return scope['frame']


def test_frames_of_numba_are_unsafe_and_the_projects_are_not():
    assert stop_signal.in_compiled_machinery(_numba_frame())
    assert not stop_signal.in_compiled_machinery(sys._getframe())
    assert not stop_signal.in_compiled_machinery(None)


def test_a_stop_outside_numba_is_raised_at_once():
    with pytest.raises(_Stop):
        stop_signal.raise_when_safe(lambda: _Stop('now'), sys._getframe())


def test_a_stop_inside_numba_is_deferred_then_raised_from_the_retry_timer():
    stop_signal.raise_when_safe(lambda: _Stop('later'), _numba_frame())   # returns: deferred
    t0 = time.monotonic()
    with pytest.raises(_Stop):
        while time.monotonic() - t0 < 2.0:
            sum(range(1000))                      # project code: the retry lands here
    assert time.monotonic() - t0 < 0.5
    stop_signal.cancel_retry()
