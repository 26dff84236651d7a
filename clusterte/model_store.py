"""Versioned store of cluster models: ``vNNNN/`` directories and a ``LATEST`` pointer.

Layout of ``root/`` (the one ``tasks/recluster.py`` has always written, so older stores read)
=============================================================================================

* ``v0001/``, ``v0002/``, ...: one directory per saved model version. A version is *complete*
  when its marker file (``model.json`` by default, which :meth:`ClusterModel.save` writes
  last) exists.
* ``LATEST``: a text file holding the directory name of the newest published version, e.g.
  ``v0007``.
* ``LATEST.lock``: the savers' lock file (empty).

Saving, concurrency and crash safety
====================================

:meth:`ModelStore.save` lets the caller write the model into a fresh temporary directory
(``.tmp-*``) outside any lock; the slow part runs in parallel. Then, holding ``LATEST.lock`` (an
OS file lock via :mod:`filelock`, released by the OS when its holder dies), it claims the next
free version number by renaming the temporary directory to ``vNNNN`` (a directory rename is
atomic: the version appears complete or not at all) and moves ``LATEST`` to it when it is newer
than what ``LATEST`` names, by :func:`clusterte._io.atomic_write_bytes`. So concurrent saves get
distinct versions, ``LATEST`` never goes backwards and always names a complete version.

A save killed before the rename leaves only a ``.tmp-*`` directory, which readers ignore and the
next save removes. A save killed after the rename but before ``LATEST`` moved leaves a complete
version that :meth:`ModelStore.versions` lists but :meth:`ModelStore.latest` does not return
(the caller never learnt of it); the next save takes a higher number and publishes that.

Testing hook (test only): with the environment variable ``CLUSTERTE_MODEL_STORE_FAULT`` set to
one of :data:`FAULT_POINTS`, a save SIGKILLs its own process at that point.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import filelock

from clusterte._io import FaultPoints, atomic_write_bytes, sync_dir, sync_tree
from clusterte._locking import LOCK_TIMEOUT_S, create_flocked, holding, remove_if_abandoned

__all__ = [
    "DEFAULT_MARKER",
    "FAULT_ENV",
    "FAULT_POINTS",
    "KEY_NAME",
    "LATEST_NAME",
    "LOCK_NAME",
    "ModelStore",
]

LATEST_NAME = "LATEST"
KEY_NAME = "store_key"  # in a version directory: the key it was saved under (see find)
LOCK_NAME = "LATEST.lock"
DEFAULT_MARKER = "model.json"  # ClusterModel.JSON_NAME: written last by ClusterModel.save

FAULT_ENV = "CLUSTERTE_MODEL_STORE_FAULT"
"""TEST ONLY: name of a fault point at which a save SIGKILLs its own process."""

FAULT_POINTS = (
    "after-write",  # the model is in the temporary directory, nothing claimed
    "after-claim",  # the version directory is in place, LATEST not yet moved
    "during-latest-write",  # half of the new LATEST is in its temporary file, not in place
)

_VERSION_RE = re.compile(r"v(\d{4,})")
_TMP_PREFIX = ".tmp-"
_OWNER_SUFFIX = ".owner"
_LATEST_TMP_PREFIX = ".LATEST-"


#: TEST ONLY: ``_fault_point(name)`` SIGKILLs this process when ``$CLUSTERTE_MODEL_STORE_FAULT``
#: is ``name`` (the storage layer's :class:`~clusterte._io.FaultPoints`).
_fault_point = FaultPoints(FAULT_ENV, FAULT_POINTS)


# Owner files of this process: a POSIX record lock (what flock becomes on NFS) cannot tell two
# descriptors of one process apart, so the sweep must skip these by name.
_LIVE_OWNERS: set[str] = set()


class _OwnerLock:
    """An exclusive flock on ``root/.tmp-XXXX.owner``, held while ``root/.tmp-XXXX/`` is written."""

    def __init__(self, root: Path) -> None:
        fd, self.path = create_flocked(root, _TMP_PREFIX, _OWNER_SUFFIX)
        self._fd: int | None = fd
        _LIVE_OWNERS.add(str(self.path))

    def release(self) -> None:
        self.path.unlink(missing_ok=True)
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        _LIVE_OWNERS.discard(str(self.path))

    @staticmethod
    def remove_if_abandoned(path: Path) -> bool:
        """Remove the owner file ``path`` if nobody holds it; True when its saver is gone.

        A missing owner file counts as abandoned (its saver finished or died). The file is
        unlinked while its lock is held, so a creator still waiting for the lock starts over.
        """
        if str(path) in _LIVE_OWNERS:
            return False
        return remove_if_abandoned(path, missing=True)


class ModelStore:
    """Versioned model directories ``root/vNNNN`` with a ``LATEST`` pointer (see module doc).

    Parameters
    ----------
    root : path
        The store directory (created by the first :meth:`save`).
    marker : str
        File whose presence makes a version directory complete; :meth:`save` refuses a model
        directory without it. Default ``model.json`` (``ClusterModel.JSON_NAME``).
    """

    def __init__(self, root: str | os.PathLike[str], *, marker: str = DEFAULT_MARKER) -> None:
        self.root = Path(root)
        self.marker = str(marker)
        self._filelock = filelock.FileLock(str(self.root / LOCK_NAME), timeout=LOCK_TIMEOUT_S)

    def __repr__(self) -> str:
        return f"ModelStore({str(self.root)!r}, latest={self.latest_version()})"

    def path(self, version: int) -> Path:
        """Directory of ``version`` (whether or not it exists)."""
        return self.root / f"v{int(version):04d}"

    def version_of(self, directory: str | os.PathLike[str]) -> int:
        """The version number of a version directory ``.../vNNNN`` (e.g. :meth:`latest`)."""
        m = _VERSION_RE.fullmatch(Path(directory).name)
        if m is None:
            raise ValueError(f"{directory} is not a version directory (vNNNN) of a model store")
        return int(m.group(1))

    def _is_complete(self, directory: Path) -> bool:
        return (directory / self.marker).is_file()

    def _numbered(self) -> list[int]:
        """Version numbers of every ``vNNNN`` directory, complete or not, ascending."""
        try:
            entries = list(os.scandir(self.root))
        except FileNotFoundError:
            return []
        found = []
        for e in entries:
            m = _VERSION_RE.fullmatch(e.name)
            if m and e.is_dir():
                found.append(int(m.group(1)))
        return sorted(found)

    def versions(self) -> list[int]:
        """Version numbers of the complete versions, ascending."""
        return [v for v in self._numbered() if self._is_complete(self.path(v))]

    def _published(self) -> tuple[int, Path] | None:
        """(version, directory) that ``LATEST`` names, when that version is complete."""
        try:
            name = (self.root / LATEST_NAME).read_text().strip()
        except FileNotFoundError:
            return None
        m = _VERSION_RE.fullmatch(name)
        if m is None or not self._is_complete(self.root / name):
            return None
        return int(m.group(1)), self.root / name

    def latest_version(self) -> int | None:
        """Number of the newest published complete version (what ``LATEST`` names), or None."""
        published = self._published()
        return None if published is None else published[0]

    def latest(self) -> Path | None:
        """Directory of the newest published complete version (what ``LATEST`` names), or None."""
        published = self._published()
        return None if published is None else published[1]

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the store's lock: serialises claims and ``LATEST`` updates.

        Also for the caller's own read-decide-write steps that must agree with ``LATEST``, such
        as pointing a registry alias at the newest version. Reentrant within one thread of one
        store object; other threads and processes wait.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        with holding(self._filelock):
            yield

    def find(self, key: str) -> tuple[int, Path] | None:
        """The oldest complete version saved under ``key`` (see :meth:`save`), or None."""
        for version in self.versions():
            path = self.path(version)
            try:
                if (path / KEY_NAME).read_text().strip() == key:
                    return version, path
            except FileNotFoundError:
                continue
        return None

    def save(self, write: Callable[[Path], None], key: str | None = None) -> tuple[int, Path]:
        """Write a new version with ``write(directory)`` and publish it.

        Parameters
        ----------
        write : callable
            Writes the model into the (empty, temporary) directory it is given, e.g.
            ``lambda d: model.save(d)``. It must write :attr:`marker`.
        key : str, optional
            What the model is a function of (its inputs' content key), recorded in the version
            as ``store_key``. If a complete version with this key exists when the save claims,
            nothing new is written and that version is returned: two processes fitting the same
            inputs at once agree on one version.

        Returns
        -------
        (version, path)
            The version number claimed (or found under ``key``) and its directory.

        Raises
        ------
        ValueError
            When ``write`` did not write :attr:`marker`; nothing is saved.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        # The owner file exists, locked, before its directory and outlives it, so another
        # saver's sweep never takes a live temporary directory for an abandoned one.
        owner = _OwnerLock(self.root)
        tmp = owner.path.with_name(owner.path.name[: -len(_OWNER_SUFFIX)])
        try:
            tmp.mkdir()
            write(tmp)
            if not self._is_complete(tmp):
                raise ValueError(
                    f"the model writer did not write {self.marker} into {tmp}: nothing saved"
                )
            if key is not None:
                (tmp / KEY_NAME).write_text(key)
            sync_tree(tmp)
            _fault_point("after-write")
            with self.lock():
                if key is not None and (found := self.find(key)) is not None:
                    return found
                self._remove_abandoned()
                version, target = self._claim(tmp)
                _fault_point("after-claim")
                current = self.latest_version()
                if current is None or version > current:
                    self._point_latest_to(target.name)
            return version, target
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
            owner.release()

    def _claim(self, tmp: Path) -> tuple[int, Path]:
        """Rename ``tmp`` to the next free ``vNNNN`` (with the lock held)."""
        numbered = self._numbered()
        version = (numbered[-1] if numbered else 0) + 1
        while True:
            target = self.path(version)
            # exists() first: rename() would silently replace an *empty* directory, e.g. one
            # that a writer without the lock has just made with mkdir.
            if not target.exists():
                try:
                    os.rename(tmp, target)
                except OSError:
                    if not target.exists():
                        raise
                else:
                    sync_dir(self.root)
                    return version, target
            version += 1

    def _point_latest_to(self, name: str) -> None:
        """Replace ``LATEST`` atomically with ``name`` (with the lock held)."""
        atomic_write_bytes(
            self.root / LATEST_NAME,
            name.encode("utf-8"),
            prefix=_LATEST_TMP_PREFIX,
            fault=_fault_point.hook("during-latest-write"),
        )

    def _remove_abandoned(self) -> None:
        """Remove temporary files and directories of killed savers (with the lock held)."""
        for entry in os.scandir(self.root):
            name, path = entry.name, Path(entry.path)
            if name.startswith(_LATEST_TMP_PREFIX) and name.endswith(".tmp"):
                path.unlink(missing_ok=True)  # written only under the lock: its writer is gone
            elif name.startswith(_TMP_PREFIX) and name.endswith(_OWNER_SUFFIX):
                if not path.with_name(name[: -len(_OWNER_SUFFIX)]).exists():
                    _OwnerLock.remove_if_abandoned(path)
            elif (
                name.startswith(_TMP_PREFIX)
                and entry.is_dir()
                # The owner file is created (locked) before the directory and removed after it.
                and _OwnerLock.remove_if_abandoned(path.with_name(name + _OWNER_SUFFIX))
            ):
                shutil.rmtree(path, ignore_errors=True)
