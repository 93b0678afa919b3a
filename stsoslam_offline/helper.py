"""A forked helper process for independent, deterministic pieces of a serial run.

A serial ``map`` run keeps one process for the log, the filter and the refinement (its memory
stays flat on long logs; ``pipeline.parallel_default``), but on a machine with a second CPU
some of its later stages split into pieces that need nothing from each other: half of the
refinement's registrations (``posegraph.refine``), the figures (``mapjob``). ``Forked.start``
runs such a piece in a child forked from this process — the child sees every input by
copy-on-write, nothing is pickled on the way in — and ``Forked.result`` takes its return value
back (pickled through a pipe). The child runs the same code on the same inputs in the same
binary, so what it returns is what the caller would have computed itself, bit for bit; callers
that get ``None`` from ``start`` (no second CPU, inside a batch task, a daemonic process,
another thread running, no ``fork``) simply compute the piece themselves.

Lives outside ``pipeline`` because both the refinement and the export stage use it and the
refinement must not import the pipeline.
"""
from __future__ import annotations

import os
import sys
from typing import Any, Callable

from stsoslam_offline.errors import Interrupted, StsoslamError, picklable_error


def second_cpu_free() -> bool:
    """Whether this process may fork a helper onto a second CPU: ``fork`` exists, this process
    may use at least two CPUs (``os.sched_getaffinity``), runs one thread, is not a daemonic
    multiprocessing child and not inside a batch task (``batch._IN_RUN``: a batch already runs
    one log per core)."""
    import multiprocessing as mp
    import threading

    if 'fork' not in mp.get_all_start_methods():
        return False
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):     # not on Linux
        cpus = os.cpu_count() or 1
    if cpus < 2:
        return False
    if threading.active_count() != 1 or mp.current_process().daemon:
        return False
    batch = sys.modules.get('stsoslam_offline.batch')
    if batch is not None and getattr(batch, '_IN_RUN', False):
        return False
    return True


def _child(fn: Callable, args: tuple, kwargs: dict, conn, inbox) -> None:
    """Forked child: ``fn(*args, **kwargs)`` (``recv=inbox.recv`` added when an inbox is open);
    sends ('ok', value) or ('error', exception) on ``conn``."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)       # the parent decides (it terminates us)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        if inbox is not None:
            kwargs = {**kwargs, 'recv': inbox.recv, 'reply': lambda obj: conn.send(('part', obj))}
        value = fn(*args, **kwargs)
        conn.send(('ok', value))
    except BaseException as err:  # noqa: BLE001 - everything goes back to the parent
        conn.send(('error', picklable_error(err, 'helper process')))
    finally:
        conn.close()


class Forked:
    """``fn(*args, **kwargs)`` running in a forked child (see the module docstring).

    With ``inbox=True`` the child's ``fn`` also gets ``recv`` (a callable returning the next
    object the parent passes to ``send``) and ``reply`` (sends an object back before the end,
    taken by the parent's ``receive``): a helper can start early (import matplotlib, draw
    what it already has), wait there for inputs the parent computes meanwhile and hand back
    intermediate results.
    """

    def __init__(self, proc, conn, inbox) -> None:
        self._proc, self._conn, self._inbox = proc, conn, inbox

    @classmethod
    def start(cls, fn: Callable, *args, inbox: bool = False, name: str = 'stsoslam-helper',
              **kwargs) -> 'Forked | None':
        """Fork the child, or None when ``second_cpu_free()`` says no (the caller runs ``fn``)."""
        if not second_cpu_free():
            return None
        import multiprocessing as mp
        ctx = mp.get_context('fork')
        recv, send = ctx.Pipe(duplex=False)
        in_recv = in_send = None
        if inbox:
            in_recv, in_send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child, name=name, daemon=True,
                           args=(fn, args, kwargs, send, in_recv))
        proc.start()
        send.close()
        if in_recv is not None:
            in_recv.close()
        return cls(proc, recv, in_send)

    def send(self, obj: Any) -> None:
        """Pass ``obj`` to the child's ``recv()`` (``inbox=True`` only)."""
        if self._inbox is None:
            raise RuntimeError('this helper was started without an inbox')
        self._inbox.send(obj)

    def _next(self, should_stop: Callable[[], bool] | None) -> tuple:
        while not self._conn.poll(0.1):
            if should_stop is not None and should_stop():
                raise Interrupted('interrupted while waiting for the helper process')
            if not self._proc.is_alive() and not self._conn.poll(0):
                raise StsoslamError(f'the helper process {self._proc.name} ended unexpectedly '
                                    f'(exit code {self._proc.exitcode})')
        try:
            return self._conn.recv()
        except EOFError:
            raise StsoslamError(f'the helper process {self._proc.name} ended without a '
                                'result') from None

    def receive(self, should_stop: Callable[[], bool] | None = None) -> Any:
        """The next object the child passed to ``reply`` (its exception is raised here)."""
        try:
            msg = self._next(should_stop)
        except BaseException:
            self.close()
            raise
        if msg[0] == 'error':
            self.close()
            raise msg[1]
        if msg[0] != 'part':
            self.close()
            raise StsoslamError(f'the helper process {self._proc.name} returned before replying')
        return msg[1]

    def result(self, should_stop: Callable[[], bool] | None = None) -> Any:
        """Wait for the child's return value (its exception is raised here).

        Raises:
            Interrupted: ``should_stop()`` returned True while waiting (polled every 0.1 s).
            StsoslamError: the child died without a result.
        """
        try:
            msg = self._next(should_stop)
            while msg[0] == 'part':              # replies nobody asked for
                msg = self._next(should_stop)
            self._proc.join(5.0)
        finally:
            self.close()
        if msg[0] == 'error':
            raise msg[1]
        return msg[1]

    def close(self) -> None:
        """Stop the child if it still runs (idempotent)."""
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(1.0)
        self._conn.close()
        if self._inbox is not None:
            self._inbox.close()


__all__ = ['Forked', 'second_cpu_free']
