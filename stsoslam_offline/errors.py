"""The project's one exception tree (CONVENTIONS §4).

Every error a user can cause (bad input, bad config, unwritable output) is a
``StsoslamError``; ``cli.main`` prints its one-line message and exits with 2.
Anything else escaping is a bug (exit 1).
"""
from __future__ import annotations


class StsoslamError(Exception):
    """Base of every error caused by input, configuration or environment."""

    def __init__(self, msg: str, *, path: str | None = None, line: int | None = None,
                 offset: int | None = None) -> None:
        super().__init__(msg)
        self.path = None if path is None else str(path)
        self.line = line
        self.offset = offset


class ConfigError(StsoslamError):
    """A configuration file or override is invalid."""


class FilterError(StsoslamError):
    """The filter cannot continue (e.g. every particle weight is -inf)."""


class OutputError(StsoslamError):
    """An output cannot be written (unwritable folder, full disk, existing results)."""


class EvaluationError(StsoslamError):
    """A ground-truth, relations or floor-plan file is invalid or does not match the run."""


class Interrupted(StsoslamError):
    """The run was stopped by SIGINT/SIGTERM; outputs are left marked partial."""


def stop_in_chain(err: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (Ctrl-C, SIGTERM, a batch stop) behind ``err``, if any.

    A stop signal's handler raises at the next bytecode; when that bytecode is Python code
    run by a compiled kernel's dispatcher (numba boxing its results), the dispatcher returns
    with the exception set and CPython reports ``SystemError: ... returned a result with an
    exception set`` with the stop as its ``__cause__``. Such an error is the stop, not a bug.
    """
    seen: set[int] = set()
    e: BaseException | None = err
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def picklable_error(err: BaseException, where: str) -> BaseException:
    """``err`` if it survives pickling (to go back from a child process to its parent), else a
    StsoslamError with its text or a RuntimeError naming ``where`` with its traceback."""
    import pickle
    import traceback
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001
        if isinstance(err, StsoslamError):
            return StsoslamError(str(err))
        return RuntimeError(f'{where}: {type(err).__name__}: {err}\n'
                            + ''.join(traceback.format_exception(err)))
