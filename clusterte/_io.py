"""The durable-storage layer: the library's one implementation of crash-safe writing.

Every file the library must not lose or tear goes through here:

* :func:`atomic_write` / :func:`atomic_write_bytes`: a new file under a temporary name in the
  target's directory, flushed and fsynced, renamed over the target (``os.replace``), then the
  directory fsynced; the temporary file is removed on any failure. A reader sees the old file
  or the complete new one.
* :func:`replace_durably`: rename a file the caller staged (and synced) itself, then fsync the
  directory, so the new name is durable before anything refers to it.
* :func:`append_durably`: append to a journal and fsync it before returning.
* :func:`sync_file`, :func:`sync_dir`, :func:`sync_tree`: fsync an open file, a directory, or
  every file and directory under a root (before a directory rename publishes it).
* :class:`FaultPoints`: the TEST ONLY crash hook (SIGKILL at a named point) of the stores.
* :func:`jsonable`: the one converter to JSON-native values, with one rule for non-finite
  floats (NaN, +-inf become ``None``, i.e. ``null``, unless ``keep_non_finite``).

A directory fsync that the filesystem refuses is ignored (some filesystems do not support it)
unless ``strict``; the inter-process locks of the stores are in :mod:`clusterte._locking`.
"""

from __future__ import annotations

import math
import os
import secrets
import signal
import sys
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path, PurePath
from typing import IO, Any, BinaryIO

import numpy as np

__all__ = [
    "FaultPoints",
    "append_durably",
    "atomic_write",
    "atomic_write_bytes",
    "jsonable",
    "replace_durably",
    "sync_dir",
    "sync_file",
    "sync_tree",
]

_TEMP_SUFFIX = ".tmp"
_TEMP_FLAGS = (
    os.O_RDWR
    | os.O_CREAT
    | os.O_EXCL
    | getattr(os, "O_NOFOLLOW", 0)
    | getattr(os, "O_CLOEXEC", 0)
    | getattr(os, "O_BINARY", 0)
)
_TEMP_TRIES = 10000


class FaultPoints:
    """TEST ONLY crash hook: SIGKILL this process at a named point when ``$env`` names it.

    Parameters
    ----------
    env : str
        The environment variable a test sets in a child process (never set in production).
    points : tuple of str
        The names the writer may call; calling another name is a programming error.
    """

    def __init__(self, env: str, points: tuple[str, ...]) -> None:
        self.env = env
        self.points = tuple(points)

    def __call__(self, name: str) -> None:
        """SIGKILL this process when ``$env`` is ``name``."""
        if name not in self.points:
            raise ValueError(f"unknown fault point {name!r}; known: {', '.join(self.points)}")
        if os.environ.get(self.env) == name:
            os.kill(os.getpid(), signal.SIGKILL)

    def hook(self, name: str) -> Callable[[], None]:
        """A no-argument callable firing point ``name`` (for :func:`atomic_write_bytes`)."""
        if name not in self.points:
            raise ValueError(f"unknown fault point {name!r}; known: {', '.join(self.points)}")
        return partial(self, name)


def _sync_path(path: str | os.PathLike, *, directory: bool, strict: bool) -> None:
    """fsync ``path``; a path that cannot be opened, or a directory whose fsync the filesystem
    refuses, is skipped unless ``strict`` (a file's failed fsync always raises)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platform dependent
        if strict:
            raise
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on directories
        if strict or not directory:
            raise
    finally:
        os.close(fd)


def sync_file(f: int | IO[Any]) -> None:
    """Flush (a file object) and fsync an open file, given as file object or descriptor."""
    if isinstance(f, int):
        os.fsync(f)
        return
    f.flush()
    os.fsync(f.fileno())


def sync_dir(path: str | os.PathLike, *, strict: bool = False) -> None:
    """fsync directory ``path``, so the names created, renamed or removed in it are durable.

    Without ``strict`` a directory that cannot be opened or whose fsync the filesystem refuses
    is skipped; with it the ``OSError`` is raised.
    """
    _sync_path(path, directory=True, strict=strict)


def sync_tree(root: str | os.PathLike) -> None:
    """fsync every file and directory under ``root`` (a rename must not outrun the data)."""
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            _sync_path(Path(dirpath) / name, directory=False, strict=False)
        _sync_path(dirpath, directory=True, strict=False)


def replace_durably(
    src: str | os.PathLike, dst: str | os.PathLike, *, strict: bool = False
) -> Path:
    """Rename ``src`` over ``dst`` (``os.replace``, atomic) and fsync ``dst``'s directory.

    The caller has synced ``src``'s content (:func:`sync_file`) before. ``strict``: as in
    :func:`sync_dir`. Returns ``dst``.
    """
    dst = Path(dst)
    os.replace(src, dst)
    sync_dir(dst.parent, strict=strict)
    return dst


def _create_temp(directory: Path, prefix: str, mode: int) -> tuple[int, Path]:
    """A new file ``<prefix><random>.tmp`` in ``directory``, created exclusively (``O_EXCL``,
    like :func:`tempfile.mkstemp`) with permissions ``mode`` (less the umask)."""
    for _ in range(_TEMP_TRIES):
        path = directory / f"{prefix}{secrets.token_hex(4)}{_TEMP_SUFFIX}"
        try:
            return os.open(path, _TEMP_FLAGS, mode), path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name {prefix}*{_TEMP_SUFFIX} in {directory}")


def atomic_write(
    path: str | os.PathLike,
    write: Callable[[BinaryIO], object],
    *,
    prefix: str | None = None,
    mode: int = 0o600,
    strict: bool = False,
) -> Path:
    """Replace ``path`` atomically with what ``write`` writes to a binary file object.

    ``write(fh)`` writes into a temporary file ``<prefix><random>.tmp`` next to ``path``, which
    is then flushed, fsynced and renamed over ``path`` (``os.replace``); then the directory is
    fsynced. A reader sees either the old file or the complete new one; a crash leaves at most
    the temporary file. The temporary file is removed on any failure (including one raised by
    ``write``).

    Parameters
    ----------
    path : path-like
        Destination; its directory must exist.
    write : callable
        Called once with the open binary file object (e.g. ``lambda fh: np.savez(fh, **a)``).
    prefix : str, optional
        Of the temporary file's name; default ``.<name>.`` (a store that sweeps the temporary
        files of killed writers names its own).
    mode : int, default=0o600
        Permissions of the new file, less the umask (0o600: :func:`tempfile.mkstemp`'s;
        0o666: what ``open(path, "w")`` creates).
    strict : bool, default=False
        Raise when the directory's fsync fails (else it is skipped, see :func:`sync_dir`).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    fd, tmp = _create_temp(path.parent, f".{path.name}." if prefix is None else prefix, mode)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            sync_file(fh)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    sync_dir(path.parent, strict=strict)
    return path


def atomic_write_bytes(
    path: str | os.PathLike,
    data: bytes,
    *,
    prefix: str | None = None,
    mode: int = 0o600,
    strict: bool = False,
    fault: Callable[[], None] | None = None,
) -> Path:
    """Replace ``path`` atomically with ``data`` (:func:`atomic_write` of ``fh.write(data)``).

    Parameters
    ----------
    path : path-like
        Destination; its directory must exist.
    data : bytes
        The whole new content.
    prefix, mode, strict
        As in :func:`atomic_write`.
    fault : callable, optional
        TEST ONLY crash hook (e.g. :meth:`FaultPoints.hook`): called once the first half of
        ``data`` is written and flushed to the temporary file, before the rest is written (a
        crash there leaves a torn temporary file and the old ``path``).

    Returns
    -------
    Path
        ``path``.
    """

    def write(fh: BinaryIO) -> None:
        if fault is None:
            fh.write(data)
            return
        half = len(data) // 2
        fh.write(data[:half])
        fh.flush()
        fault()
        fh.write(data[half:])

    return atomic_write(path, write, prefix=prefix, mode=mode, strict=strict)


def append_durably(path: str | os.PathLike, data: bytes) -> int:
    """Append ``data`` to ``path`` (created if missing), flush and fsync it before returning.

    Returns
    -------
    int
        The file's size in bytes after the append.
    """
    with open(path, "ab") as f:
        f.write(data)
        sync_file(f)
        return f.tell()


def _pandas_missing(obj: Any) -> bool:
    """``pandas.NA`` or ``pandas.NaT`` (without importing pandas when nobody has)."""
    pd = sys.modules.get("pandas")
    return pd is not None and (obj is pd.NA or obj is pd.NaT)


def jsonable(obj: Any, *, keep_non_finite: bool = False) -> Any:
    """``obj`` converted to JSON-native values, recursively.

    Mappings become dicts with ``str`` keys; lists, tuples and arrays become lists; numpy
    scalars become ``bool`` / ``int`` / ``float`` (others via ``.item()``); paths become
    ``str``; ``pandas.NA`` / ``NaT`` become ``None``. Other values are returned as they are.

    The NaN rule: a non-finite float (NaN, +inf, -inf) becomes ``None`` (strict JSON ``null``),
    unless ``keep_non_finite``, which keeps it (for ``json.dumps(..., allow_nan=True)``, which
    writes ``NaN`` / ``Infinity``).
    """
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v, keep_non_finite=keep_non_finite) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v, keep_non_finite=keep_non_finite) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), keep_non_finite=keep_non_finite)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        obj = float(obj)
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if keep_non_finite or math.isfinite(obj) else None
    if isinstance(obj, PurePath):
        return str(obj)
    if _pandas_missing(obj):
        return None
    return obj
