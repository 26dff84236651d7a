"""Atomic file writes: write a temporary file in the target's directory, then rename it."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "atomic_write_bytes"]


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Replace ``path`` atomically with what ``write`` writes to a binary file object.

    ``write(fh)`` writes into a temporary file ``.<name>.<random>.tmp`` next to ``path``,
    which is then flushed, fsynced and renamed over ``path`` (``os.replace``), so a reader
    sees either the old file or the complete new one. The temporary file is removed on any
    failure (including one raised by ``write``).

    Parameters
    ----------
    path : path-like
        Destination; its directory must exist.
    write : callable
        Called once with the open binary file object (e.g. ``lambda fh: np.savez(fh, **a)``).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Replace ``path`` atomically with ``data`` (:func:`atomic_write` of ``fh.write(data)``).

    Parameters
    ----------
    path : path-like
        Destination; its directory must exist.
    data : bytes
        The whole new content.

    Returns
    -------
    Path
        ``path``.
    """
    return atomic_write(path, lambda fh: fh.write(data))
