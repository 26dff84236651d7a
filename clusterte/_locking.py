"""Inter-process locks of the on-disk stores (archive manifest, model store)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import filelock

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
