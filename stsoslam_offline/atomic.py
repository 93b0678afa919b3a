"""Atomic output files: write to a temporary file in the same folder, then ``os.replace``.

A reader never sees a half-written product, and a failure mid-write (an exception, a full
disk) leaves the previous file, if any, untouched and no temporary file behind.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from stsoslam_offline.errors import OutputError


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# read once: os.umask can only be read by setting it, which is not thread-safe later on
_UMASK = _current_umask()


def _tmp_path(path: Path) -> Path:
    # same folder (os.replace is atomic only within one file system); keep the suffix so
    # libraries that pick the format from the name (open3d) still do
    fd, name = tempfile.mkstemp(prefix=f'.{path.name}.', suffix=f'.tmp{path.suffix}',
                                dir=path.parent)
    # mkstemp creates the file 0600; a product should get the usual permissions (0644 with
    # the common umask), as a plain open() would give it
    os.fchmod(fd, 0o666 & ~_UMASK)
    os.close(fd)
    return Path(name)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed to ``path``.

    For libraries that write by file name (ezdxf ``saveas``, open3d ``write_*``).

    Raises:
        OutputError: the folder is not writable or the rename fails (names the file).
    """
    path = Path(path)
    try:
        tmp = _tmp_path(path)
    except OSError as err:
        raise OutputError(f'{path}: cannot create output file: {err.strerror or err}',
                          path=str(path)) from err
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as err:
        raise OutputError(f'{path}: cannot write output file: {err.strerror or err}',
                          path=str(path)) from err
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = 'w', encoding: str | None = 'utf-8',
                newline: str | None = None) -> Iterator[IO]:
    """``open`` for writing (``'w'`` or ``'wb'``) that appears under ``path`` only on success."""
    if mode not in ('w', 'wb'):
        raise ValueError(f'atomic_open: mode must be "w" or "wb", got {mode!r}')
    with atomic_path(path) as tmp:
        kw = {} if 'b' in mode else {'encoding': encoding, 'newline': newline}
        with open(tmp, mode, **kw) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
