"""stsoslam_offline.helper: a forked helper returns what the caller would have computed,
raises its errors in the caller, takes late inputs, and is not used where it must not be."""
from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from stsoslam_offline import helper
from stsoslam_offline.errors import Interrupted, StsoslamError
from stsoslam_offline.helper import Forked, second_cpu_free

def _forkable() -> bool:
    import multiprocessing as mp
    return 'fork' in mp.get_all_start_methods() and len(os.sched_getaffinity(0)) >= 2


needs_fork = pytest.mark.skipif(not _forkable(), reason='no second CPU / fork here')


@pytest.fixture(autouse=True)
def _allow_fork(request, monkeypatch):
    """Earlier tests of the suite leave threads behind (test_batch: Dask's IO loop), which
    makes ``second_cpu_free`` refuse; the Forked tests below do not depend on that check
    (tested on its own in the last test), so they bypass it."""
    if request.node.get_closest_marker('skipif') is not None:
        monkeypatch.setattr(helper, 'second_cpu_free', lambda: True)


def _work(a, scale=1.0):
    return np.cumsum(a) * scale, os.getpid()


def _fails():
    raise StsoslamError('log.bag: topic /scan message #3: broken')


def _echo_twice(prefix, recv, reply):
    return [prefix + recv(), prefix + recv()]


def _dies():
    os._exit(3)


def _sleeps():
    import time
    time.sleep(30)


@needs_fork
def test_the_child_sees_the_inputs_and_returns_the_same_value():
    a = np.random.default_rng(0).normal(size=1000)
    job = Forked.start(_work, a, scale=2.0)
    assert job is not None
    value, pid = job.result()
    assert pid != os.getpid()
    assert np.array_equal(value, _work(a, 2.0)[0])


@needs_fork
def test_an_error_in_the_child_is_raised_in_the_caller():
    job = Forked.start(_fails)
    with pytest.raises(StsoslamError, match='message #3: broken'):
        job.result()


@needs_fork
def test_late_inputs_reach_the_child_in_order():
    job = Forked.start(_echo_twice, 'x', inbox=True)
    job.send('1')
    job.send('2')
    assert job.result() == ['x1', 'x2']


@needs_fork
def test_a_dead_child_is_an_error_and_a_stop_interrupts_the_wait():
    with pytest.raises(StsoslamError, match='ended'):
        Forked.start(_dies).result()
    job = Forked.start(_sleeps)
    with pytest.raises(Interrupted):
        job.result(should_stop=lambda: True)
    assert not job._proc.is_alive()


def test_no_helper_inside_a_batch_task_or_beside_another_thread(monkeypatch):
    import sys
    import types
    monkeypatch.setitem(sys.modules, 'stsoslam_offline.batch', types.SimpleNamespace(_IN_RUN=True))
    assert not second_cpu_free()
    assert Forked.start(_work, np.ones(3)) is None
    monkeypatch.undo()
    ev = threading.Event()
    t = threading.Thread(target=ev.wait)
    t.start()
    try:
        assert not second_cpu_free()
    finally:
        ev.set()
        t.join()
    monkeypatch.setattr(helper.os, 'sched_getaffinity', lambda pid: {0}, raising=False)
    assert not second_cpu_free()


def _replies(recv, reply):
    x = recv()
    reply(x * 2)
    reply(x * 3)
    return 'done'


@needs_fork
def test_replies_come_back_in_order_before_the_result():
    job = Forked.start(_replies, inbox=True)
    job.send(7)
    assert job.receive() == 14 and job.receive() == 21
    assert job.result() == 'done'
    job = Forked.start(_replies, inbox=True)       # replies nobody takes do not hide the result
    job.send(1)
    assert job.result() == 'done'
    job = Forked.start(_fails)
    with pytest.raises(StsoslamError, match='broken'):
        job.receive()
