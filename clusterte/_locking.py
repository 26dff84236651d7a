"""Inter-process locks of the on-disk stores (archive manifest, model store).

Two kinds: :func:`holding` an OS file lock (:mod:`filelock`) that serialises a store's writers,
and the flock-held temporary files (:func:`create_flocked`, :func:`remove_if_abandoned`) that
let a writer's sweep tell a live writer's temporary file from one a killed writer left.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import filelock

try:  # POSIX: used to tell a dead writer's temporary file from a live one
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_TIMEOUT_S", "create_flocked", "holding", "remove_if_abandoned"]

#: How long a writer waits for another live writer before giving up.
LOCK_TIMEOUT_S = 600.0


@contextlib.contextmanager
def holding(lock: filelock.BaseFileLock) -> Iterator[None]:
    """Hold ``lock`` (an OS file lock, released by the OS when its holder dies)."""
    try:
        lock.acquire()
    except filelock.Timeout:
        raise TimeoutError(
            f"could not lock {lock.lock_file} within {lock.timeout:g} s: another live process "
            "holds it (the lock of a killed process is released by the OS)"
        ) from None
    try:
        yield
    finally:
        lock.release()


def create_flocked(directory: Path, prefix: str, suffix: str) -> tuple[int, Path]:
    """A new temporary file in ``directory`` on which this process holds an exclusive flock.

    Another writer's sweep may find the file in the instant between its creation and the lock,
    take it for abandoned and remove it; then the name no longer leads to the locked inode and
    a new file is made. Without ``fcntl`` (Windows) the file is returned unlocked.
    """
    while True:
        fd, name = tempfile.mkstemp(dir=directory, prefix=prefix, suffix=suffix)
        if fcntl is None:  # pragma: no cover - no sweep of temporary files without fcntl
            return fd, Path(name)
        fcntl.flock(fd, fcntl.LOCK_EX)
        with contextlib.suppress(FileNotFoundError):
            if os.stat(name).st_ino == os.fstat(fd).st_ino:
                return fd, Path(name)
        os.close(fd)


def remove_if_abandoned(path: Path, *, missing: bool = False) -> bool:
    """Remove the temporary file ``path`` if no live process holds its flock.

    Returns True when the file was free (and is now removed), False when a live process holds
    it, it cannot be opened, or there is no ``fcntl`` to tell. A missing file returns
    ``missing``. The file is unlinked while its lock is held, so a creator that is still waiting
    for the lock (see :func:`create_flocked`) notices and starts over.

    A POSIX record lock (what flock becomes on NFS) cannot tell two descriptors of one process
    apart: the caller skips its own live files by name before calling this.
    """
    if fcntl is None:  # pragma: no cover - cannot tell: keep it
        return False
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return missing
    except OSError:  # not ours to judge
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return False  # held: a live writer is using it
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                os.unlink(path)
        return True
    finally:
        os.close(fd)
