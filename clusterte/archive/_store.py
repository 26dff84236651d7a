"""The on-disk archive: immutable part files, a manifest as commit record, a lock for writers."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import filelock
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from clusterte._io import FaultPoints, atomic_write_bytes, replace_durably, sync_file
from clusterte._locking import LOCK_TIMEOUT_S, create_flocked, holding, remove_if_abandoned
from clusterte.archive._bounds import OutcomeBounds
from clusterte.archive._schema import (
    COLUMNS,
    FLOAT_COLUMNS,
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    OUTCOME_COLUMNS,
    SCHEMA,
    ArchiveValidationError,
    FileSummary,
    IngestReport,
)
from clusterte.archive._validation import (
    _HASH_RECORD,
    _check_plausible,
    _content_hashes,
    _validate,
    _Validated,
    read_upload,
)

LOCK_NAME = "manifest.lock"
"""Lock file (in the archive root) held by a writer while it commits to the manifest."""

"""How long an ingest waits for the manifest lock before it gives up (a live holder only)."""

FAULT_ENV = "CLUSTERTE_ARCHIVE_FAULT"
"""TEST ONLY: name of a fault point at which an ingest SIGKILLs its own process.

Set it in the environment of a child process to simulate a crash at one point of the ingest;
see :data:`FAULT_POINTS`. Never set it in production.
"""

FAULT_POINTS = (
    "after-part-stage",  # the new part is written to a temporary file, before the lock
    "after-part-write",  # the part is in place as part-<sha>.parquet, the manifest not yet
    "during-manifest-write",  # half of the new manifest is in its temporary file
    "after-manifest-write",  # the new manifest is committed, before the ingest returns
)

_PART_PREFIX = "part-"
_PART_SUFFIX = ".parquet"
_STAGING_PREFIX = ".part-"
_STAGING_SUFFIX = ".tmp"
_MANIFEST_TMP_PREFIX = ".manifest-"
# Staging files of this process: a POSIX record lock (what flock becomes on NFS) cannot tell
# two descriptors of one process apart, so the debris sweep must skip these by name.
_LIVE_STAGING: set[str] = set()


#: TEST ONLY: ``_fault_point(name)`` SIGKILLs this process when ``$CLUSTERTE_ARCHIVE_FAULT`` is
#: ``name`` (the storage layer's :class:`~clusterte._io.FaultPoints`).
_fault_point = FaultPoints(FAULT_ENV, FAULT_POINTS)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write_manifest(root: Path, manifest: dict[str, Any]) -> None:
    """Atomically replace ``root/manifest.json`` (:func:`clusterte._io.atomic_write_bytes`).

    Called with the manifest lock held, so any ``.manifest-*.tmp`` left in ``root`` belongs to a
    writer that died and is removed by the next writer.
    """
    # json.dumps uses the C encoder (json.dump does not): ~10x faster on big manifests.
    data = (json.dumps(manifest, separators=(",", ":"), sort_keys=True) + "\n").encode()
    atomic_write_bytes(
        root / MANIFEST_NAME,
        data,
        prefix=_MANIFEST_TMP_PREFIX,
        fault=_fault_point.hook("during-manifest-write"),
    )


class _StagedPart:
    """A new part file written under a temporary name outside the manifest lock.

    The writer holds an exclusive flock on the temporary file for its whole life, so the debris
    sweep of another writer (see :meth:`ExperienceArchive._remove_debris`) can tell a live
    staging file from one left by a killed process.
    """

    def __init__(self, root: Path) -> None:
        fd, self.path = create_flocked(root, _STAGING_PREFIX, _STAGING_SUFFIX)
        self._fd: int | None = fd
        _LIVE_STAGING.add(str(self.path))
        self.digest = ""
        self.n_rows = 0

    def write(self, table: pa.Table) -> None:
        """(Re)write the staged part and sync it to disk; its SHA-256 goes to :attr:`digest`."""
        pq.write_table(table, self.path, compression="zstd")
        assert self._fd is not None
        sync_file(self._fd)  # the same inode: pq.write_table truncated and rewrote it in place
        self.digest = _sha256_file(self.path)
        self.n_rows = table.num_rows

    def publish(self) -> Path:
        """Move the staged part to its content-addressed name (call with the lock held)."""
        final = self.path.parent / f"{_PART_PREFIX}{self.digest[:32]}{_PART_SUFFIX}"
        # The part's name is durable before a manifest names it.
        return replace_durably(self.path, final)

    def close(self) -> None:
        """Release the staging lock and remove the temporary file if it was not published."""
        self.path.unlink(missing_ok=True)
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        _LIVE_STAGING.discard(str(self.path))


# --------------------------------------------------------------------------------------------
# Validation against an archive
# --------------------------------------------------------------------------------------------


def validate_file(
    path: str | os.PathLike[str],
    repertoire_id: str,
    n_policies: int,
    *,
    upload_batch: str | None = None,
    archive: ExperienceArchive | None = None,
    bounds: OutcomeBounds | None = None,
) -> FileSummary:
    """Validate an upload file (for ``clusterte archive validate FILE``) without writing anything.

    Raises :class:`ArchiveValidationError` (message prefixed with the path). With ``archive``, also
    checks for experiences already archived with different content, and applies the archive's
    plausibility bounds unless ``bounds`` are given.
    """
    p = Path(path)
    df = read_upload(p)
    origin = "given to validate_file"
    if bounds is None and archive is not None:
        bounds, origin = archive._bounds_for(archive._manifest())
    try:
        v = _validate(df, repertoire_id, n_policies, upload_batch)
        _check_plausible(v, bounds, origin)
        n_new = n_dup = None
        if archive is not None:
            v.hashes = _content_hashes(v)
            new = archive._classify(v, archive._manifest())
            n_new, n_dup = int(new.sum()), int((~new).sum())
    except ArchiveValidationError as e:
        raise e.with_prefix(str(p)) from None
    return FileSummary(
        path=str(p),
        n_rows=v.n_rows,
        n_experiences=v.n_experiences,
        n_robots=len(np.unique(v.robot_codes)),
        upload_batch=v.upload_batch,
        n_new=n_new,
        n_duplicates=n_dup,
    )


# --------------------------------------------------------------------------------------------
# The archive
# --------------------------------------------------------------------------------------------


class ExperienceArchive:
    """Append-only Parquet archive of experiences for one repertoire (see :mod:`clusterte.archive`).

    Parameters
    ----------
    root : path
        Archive directory; created on the first accepted upload.
    repertoire_id : str
        Content hash of the repertoire the policy ids refer to.
    n_policies : int
        Repertoire size K: valid policy ids are ``0..K-1``.
    bounds : OutcomeBounds, optional
        Plausibility bounds on ``|dx|, |dy|``. They are recorded in the manifest by the first
        accepted upload (also of an archive created before bounds existed) and apply to every
        later upload, also one that opens the archive without ``bounds``. Opening an archive
        whose manifest records other bounds raises ``ValueError``.

    Opening an existing archive built for a different repertoire (or repertoire size) raises
    ``ValueError``. Any number of processes may ingest concurrently (see the package docstring).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        repertoire_id: str,
        n_policies: int,
        *,
        bounds: OutcomeBounds | None = None,
    ) -> None:
        self.root = Path(root)
        self.repertoire_id = str(repertoire_id)
        if int(n_policies) <= 0:
            raise ValueError(f"n_policies must be positive, got {n_policies}")
        self.n_policies = int(n_policies)
        if bounds is not None and bounds.repertoire_id != self.repertoire_id:
            raise ValueError(
                f"the bounds come from repertoire {bounds.repertoire_id!r} but the archive is for "
                f"{self.repertoire_id!r}: derive them from the archive's repertoire"
            )
        self._given_bounds = bounds
        self._filelock = filelock.FileLock(str(self.root / LOCK_NAME), timeout=LOCK_TIMEOUT_S)
        self._cache: tuple[tuple[int, int, int, int], dict[str, Any]] | None = None
        m = self._manifest()
        if m["repertoire_id"] != self.repertoire_id or m["n_policies"] != self.n_policies:
            raise ValueError(
                f"archive at {self.root} holds experiences for repertoire "
                f"{m['repertoire_id']!r} with {m['n_policies']} policies, not "
                f"{self.repertoire_id!r} with {self.n_policies}; open it with the matching "
                f"repertoire or use another root"
            )
        self._check_given_bounds(m)

    def __repr__(self) -> str:
        return (
            f"ExperienceArchive({str(self.root)!r}, repertoire_id={self.repertoire_id!r}, "
            f"n_policies={self.n_policies}, n_experiences={self.n_experiences})"
        )

    # -- manifest ------------------------------------------------------------------------------

    def _empty_manifest(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "repertoire_id": self.repertoire_id,
            "n_policies": self.n_policies,
            "parts": [],
            "experiences": {},
        }

    def _manifest(self, fresh: bool = False) -> dict[str, Any]:
        """The committed manifest (cached while the file is unchanged; ``fresh`` re-reads it)."""
        path = self.root / MANIFEST_NAME
        try:
            f = path.open("rb")
        except FileNotFoundError:
            self._cache = None
            return self._empty_manifest()
        with f:
            # fstat of the open file: the key belongs to exactly the bytes read below, even if a
            # writer replaces the manifest meanwhile.
            st = os.fstat(f.fileno())
            key = (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)
            if not fresh and self._cache is not None and self._cache[0] == key:
                return self._cache[1]
            data = f.read()
        try:
            m = json.loads(data)
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"corrupt archive manifest {path}: {e}") from None
        if m.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"unsupported archive manifest format {m.get('format')!r} in {path}")
        self._cache = (key, m)
        return m

    def _part_paths(self) -> list[Path]:
        return [self.root / p["file"] for p in self._manifest()["parts"]]

    # -- bounds --------------------------------------------------------------------------------

    def _recorded_bounds(self, manifest: dict[str, Any]) -> OutcomeBounds | None:
        record = manifest.get("bounds")
        if record is None:
            return None
        try:
            return OutcomeBounds.from_json(record)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(
                f"corrupt plausibility bounds in {self.root / MANIFEST_NAME}: {e}"
            ) from None

    def _check_given_bounds(self, manifest: dict[str, Any]) -> None:
        recorded = self._recorded_bounds(manifest)
        given = self._given_bounds
        if given is not None and recorded is not None and given != recorded:
            raise ValueError(
                f"archive at {self.root} records the plausibility bounds {recorded.describe()} "
                f"(multiple {recorded.multiple:g}), not the given {given.describe()} (multiple "
                f"{given.multiple:g}); the bounds of an archive never change: open it without "
                f"bounds= to apply the recorded ones, or use another root"
            )

    def _bounds_for(self, manifest: dict[str, Any]) -> tuple[OutcomeBounds | None, str]:
        """(bounds that apply, where they come from) for an upload against ``manifest``."""
        recorded = self._recorded_bounds(manifest)
        if recorded is not None:
            return recorded, f"recorded in {self.root / MANIFEST_NAME}"
        if self._given_bounds is not None:
            return self._given_bounds, "given for this archive, recorded by its next upload"
        return None, ""

    @property
    def bounds(self) -> OutcomeBounds | None:
        """The plausibility bounds that apply: the manifest's, else those given, else None."""
        return self._bounds_for(self._manifest())[0]

    # -- ingest --------------------------------------------------------------------------------

    def _classify(self, v: _Validated, manifest: dict[str, Any]) -> np.ndarray:
        """is_new (E,) per experience of ``v``; raises on a conflicting duplicate."""
        known = manifest["experiences"]
        new = np.ones(v.n_experiences, dtype=bool)
        for g, (eid, h) in enumerate(zip(v.exp_ids.tolist(), v.hashes, strict=True)):
            entry = known.get(eid)
            if entry is None:
                continue
            if entry["hash"] != h:
                raise self._conflict(v, g, entry)
            new[g] = False
        return new

    def _conflict(self, v: _Validated, g: int, entry: dict[str, Any]) -> ArchiveValidationError:
        eid = str(v.exp_ids[g])
        a, b = int(v.starts[g]), int(v.ends[g])
        rows = np.sort(v.order[a:b])
        where = f"rows {int(rows[0])}..{int(rows[-1])}" if len(rows) > 1 else f"row {int(rows[0])}"
        detail = "content differs"
        row: int | None = int(v.order[a])
        column: str | None = None
        try:
            old = pq.read_table(
                self.root / entry["file"], filters=[("experience_id", "==", eid)]
            ).sort_by("step")
            if old.num_rows != b - a:
                detail = f"archived has {old.num_rows} steps, the upload has {b - a}"
                column = "step"
            elif old.column("robot_id")[0].as_py() != v.robot_of_exp[g]:
                detail = (
                    f"robot_id differs (archived {old.column('robot_id')[0].as_py()!r}, uploaded "
                    f"{v.robot_of_exp[g]!r})"
                )
                column = "robot_id"
            else:
                for c in _HASH_RECORD.names:
                    o = old.column(c).to_numpy()
                    u = v.arrays[c][a:b]
                    ob = np.ascontiguousarray(o, dtype=u.dtype).view(np.uint8).reshape(len(o), -1)
                    ub = np.ascontiguousarray(u).view(np.uint8).reshape(len(u), -1)
                    diff = np.flatnonzero((ob != ub).any(axis=1))
                    if len(diff):
                        k = int(diff[0])
                        row, column = int(v.order[a + k]), c
                        detail = f"first difference at step {k}, column {c!r}: archived {o[k].item()!r}, uploaded {u[k].item()!r}"
                        break
        except Exception:  # pragma: no cover - best-effort detail only
            pass
        return ArchiveValidationError(
            f"experience {eid!r} ({where} of the upload) is already archived (upload batch "
            f"{entry['upload_batch']!r}, file {entry['file']}) with different content: {detail}. "
            f"Archived experiences are immutable: give the new episode a new experience_id, or "
            f"re-upload exactly the archived data",
            row=row,
            column=column,
            experience_id=eid,
        )

    def append(self, df: pd.DataFrame, upload_batch: str) -> IngestReport:
        """Validate ``df`` and add its new experiences as one part file (all or nothing).

        Every row's ``upload_batch`` must equal ``upload_batch``. Experiences already archived with
        identical content are skipped (reported in ``skipped``); a different content under an
        archived experience_id rejects the whole upload. Raises :class:`ArchiveValidationError`;
        on any error the archive is left byte-identical. Safe to call from many processes at once.
        """
        v = _validate(df, self.repertoire_id, self.n_policies, str(upload_batch))
        return self._ingest(v)

    def ingest_file(
        self, path: str | os.PathLike[str], upload_batch: str | None = None
    ) -> IngestReport:
        """Validate and ingest a Parquet upload file (all or nothing, see :meth:`append`).

        ``upload_batch`` defaults to the file's (single) ``upload_batch`` value. Errors are
        :class:`ArchiveValidationError` with the path as a message prefix.
        """
        p = Path(path)
        df = read_upload(p)
        try:
            v = _validate(df, self.repertoire_id, self.n_policies, upload_batch)
            return self._ingest(v)
        except ArchiveValidationError as e:
            raise e.with_prefix(str(p)) from None

    def _new_rows(self, v: _Validated, is_new: np.ndarray) -> pa.Table:
        """The rows of the experiences flagged in ``is_new`` (E,), as a table of ``SCHEMA``."""
        sizes = v.ends - v.starts
        keep = np.repeat(is_new, sizes)
        n_keep = int(keep.sum())
        cols: dict[str, pa.Array] = {}
        exp_dict = pa.array(v.exp_ids[is_new], type=pa.string())
        new_code = np.cumsum(is_new) - 1  # experience group -> index among new experiences
        group = np.repeat(np.arange(v.n_experiences), sizes)
        cols["robot_id"] = pc.take(
            pa.array(v.robot_uniques, type=pa.string()), pa.array(v.robot_codes[keep])
        )
        cols["experience_id"] = pc.take(exp_dict, pa.array(new_code[group[keep]]))
        for c in ("step", "policy_id", *FLOAT_COLUMNS):
            cols[c] = pa.array(v.arrays[c][keep], type=SCHEMA.field(c).type)
        cols["upload_batch"] = pa.repeat(pa.scalar(v.upload_batch, pa.string()), n_keep)
        cols["repertoire_id"] = pa.repeat(pa.scalar(self.repertoire_id, pa.string()), n_keep)
        return pa.Table.from_arrays([cols[c] for c in COLUMNS], schema=SCHEMA)

    def _committed(
        self,
        manifest: dict[str, Any],
        v: _Validated,
        is_new: np.ndarray,
        part: Path,
        staged: _StagedPart,
    ) -> dict[str, Any]:
        """``manifest`` plus the part ``part`` holding the experiences flagged in ``is_new``."""
        sizes = v.ends - v.starts
        experiences = dict(manifest["experiences"])
        for g in np.flatnonzero(is_new).tolist():
            experiences[str(v.exp_ids[g])] = {
                "hash": v.hashes[g],
                "upload_batch": v.upload_batch,
                "file": part.name,
                "robot_id": str(v.robot_of_exp[g]),
                "n_steps": int(sizes[g]),
            }
        record = {
            "file": part.name,
            "upload_batch": v.upload_batch,
            "n_rows": staged.n_rows,
            "n_experiences": int(is_new.sum()),
            "sha256": staged.digest,
            "ingested_at": _now(),
        }
        committed = {**manifest, "parts": [*manifest["parts"], record], "experiences": experiences}
        if "bounds" not in manifest and self._given_bounds is not None:
            committed["bounds"] = self._given_bounds.to_json()
        return committed

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Hold the manifest lock (an OS file lock: released when the holder dies)."""
        with holding(self._filelock):
            yield

    def _remove_debris(self, manifest: dict[str, Any]) -> None:
        """Remove what killed writers left behind (call with the manifest lock held).

        * ``part-*.parquet`` not in the manifest: published by a writer killed before it
          committed (parts are published only under the lock, so none is in flight);
        * ``.manifest-*.tmp``: written only under the lock, so their writer is gone;
        * ``.part-*.tmp`` whose staging lock is free: their writer is gone (live writers stage
          outside the lock and hold it).
        """
        listed = {p["file"] for p in manifest["parts"]}
        for entry in os.scandir(self.root):
            name, path = entry.name, Path(entry.path)
            if name.startswith(_PART_PREFIX) and name.endswith(_PART_SUFFIX):
                if name not in listed:
                    path.unlink(missing_ok=True)
            elif name.startswith(_MANIFEST_TMP_PREFIX) and name.endswith(".tmp"):
                path.unlink(missing_ok=True)
            elif (
                name.startswith(_STAGING_PREFIX)
                and name.endswith(_STAGING_SUFFIX)
                and entry.path not in _LIVE_STAGING
            ):
                remove_if_abandoned(path)

    def _ingest(self, v: _Validated) -> IngestReport:
        v.hashes = _content_hashes(v)
        manifest = self._manifest()
        bounds, origin = self._bounds_for(manifest)
        _check_plausible(v, bounds, origin)
        is_new = self._classify(v, manifest)
        if not is_new.any():
            return self._report(v, is_new, None, 0)

        # Optimistic: the part is written outside the lock; under the lock the upload is checked
        # again against the then-current manifest, which other writers may have extended.
        self.root.mkdir(parents=True, exist_ok=True)
        staged = _StagedPart(self.root)
        try:
            staged.write(self._new_rows(v, is_new))
            _fault_point("after-part-stage")
            with self._locked():
                manifest = self._manifest(fresh=True)
                self._check_given_bounds(manifest)
                locked_bounds, origin = self._bounds_for(manifest)
                if locked_bounds != bounds:  # another writer recorded bounds meanwhile
                    _check_plausible(v, locked_bounds, origin)
                now_new = self._classify(v, manifest)
                if not now_new.any():
                    return self._report(v, now_new, None, 0)
                if not np.array_equal(now_new, is_new):  # some were archived meanwhile
                    is_new = now_new
                    staged.write(self._new_rows(v, is_new))
                self._remove_debris(manifest)
                part = staged.publish()
                try:
                    _fault_point("after-part-write")
                    _write_manifest(self.root, self._committed(manifest, v, is_new, part, staged))
                except BaseException:
                    # Remove the part unless the manifest got committed after all; if that cannot
                    # be told, the part stays as debris for the next writer's sweep.
                    with contextlib.suppress(Exception):
                        listed = {p["file"] for p in self._manifest(fresh=True)["parts"]}
                        if part.name not in listed:
                            part.unlink(missing_ok=True)
                    raise
                _fault_point("after-manifest-write")
                return self._report(v, is_new, part.name, staged.n_rows)
        finally:
            staged.close()

    @staticmethod
    def _report(
        v: _Validated, is_new: np.ndarray, file: str | None, n_written: int
    ) -> IngestReport:
        return IngestReport(
            v.upload_batch,
            file,
            v.n_rows,
            n_written,
            tuple(v.exp_ids[is_new].tolist()),
            tuple(v.exp_ids[~is_new].tolist()),
        )

    # -- reading -------------------------------------------------------------------------------

    def _table(self, columns: Iterable[str] | None = None) -> pa.Table:
        cols = list(COLUMNS) if columns is None else list(columns)
        unknown = [c for c in cols if c not in COLUMNS]
        if unknown:
            raise ValueError(f"unknown column(s) {unknown}; the archive has {list(COLUMNS)}")
        need = list(dict.fromkeys([*cols, "experience_id", "step"]))
        paths = self._part_paths()
        if not paths:
            table = SCHEMA.empty_table().select(need)
        else:
            table = pa.concat_tables([pq.read_table(p, columns=need) for p in paths])
            if len(paths) > 1:
                table = table.sort_by([("experience_id", "ascending"), ("step", "ascending")])
        return table.select(cols)

    def read(self, columns: Iterable[str] | None = None) -> pd.DataFrame:
        """All archived rows (or only ``columns``), sorted by (experience_id, step)."""
        return self._table(columns).to_pandas()

    def experiences(
        self, ids: Iterable[str] | None = None
    ) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """``[(experience_id, policy_ids (n,) int64, outcomes (n, 3) float64)]`` in step order.

        Sorted by experience_id. The arrays are views into one contiguous block per call.
        ``ids``: only these experiences (every one must be archived), e.g. those of the fleet
        waves a re-clustering may see; None: all.
        """
        t = self._table(["experience_id", "policy_id", *OUTCOME_COLUMNS]).combine_chunks()
        if ids is not None:
            wanted = sorted(set(ids))
            missing = sorted(set(wanted) - set(self._manifest()["experiences"]))
            if missing:
                raise KeyError(
                    f"{len(missing)} experience(s) not in the archive {self.root}, e.g. "
                    f"{missing[:3]}: was it deleted or is this another archive?"
                )
            t = t.filter(pc.is_in(t.column("experience_id"), pa.array(wanted, pa.string())))
        n = t.num_rows
        if n == 0:
            return []
        eid = t.column("experience_id")
        change = pc.not_equal(eid.slice(1), eid.slice(0, n - 1)).to_numpy(zero_copy_only=False)
        bounds = np.flatnonzero(change) + 1
        starts = np.concatenate([[0], bounds])
        ids = pc.take(eid, pa.array(starts)).to_pylist()
        pids = t.column("policy_id").to_numpy().astype(np.int64)
        outcomes = np.column_stack([t.column(c).to_numpy() for c in OUTCOME_COLUMNS])
        return list(zip(ids, np.split(pids, bounds), np.split(outcomes, bounds), strict=True))

    def records(self) -> pd.DataFrame:
        """One row per archived experience, in ingest order (from the manifest, no data read).

        Returns
        -------
        DataFrame with columns experience_id, robot_id, upload_batch, hash (its content hash),
        n_steps, ordinal (the experience's index among its robot's experiences, ingest order:
        parts in commit order, experience ids in order within a part).
        """
        m = self._manifest()
        order = {p["file"]: i for i, p in enumerate(m["parts"])}
        rows = [
            {
                "experience_id": eid,
                "robot_id": e["robot_id"],
                "upload_batch": e["upload_batch"],
                "hash": e["hash"],
                "n_steps": int(e["n_steps"]),
                "_part": order.get(e["file"], len(order)),
            }
            for eid, e in m["experiences"].items()
        ]
        columns = ["experience_id", "robot_id", "upload_batch", "hash", "n_steps"]
        if not rows:
            return pd.DataFrame({**{c: [] for c in columns}, "ordinal": []})
        df = pd.DataFrame(rows).sort_values(["_part", "experience_id"], kind="stable")
        df["ordinal"] = df.groupby("robot_id").cumcount()
        return df.drop(columns="_part").reset_index(drop=True)

    @property
    def n_experiences(self) -> int:
        return len(self._manifest()["experiences"])

    def experience_ids(self) -> list[str]:
        return sorted(self._manifest()["experiences"])

    def stats(self) -> dict[str, Any]:
        """Summary from the manifest (no data files are read)."""
        m = self._manifest()
        parts = m["parts"]
        batches: dict[str, dict[str, int]] = {}
        for p in parts:
            b = batches.setdefault(
                p["upload_batch"], {"n_rows": 0, "n_experiences": 0, "n_files": 0}
            )
            b["n_rows"] += p["n_rows"]
            b["n_experiences"] += p["n_experiences"]
            b["n_files"] += 1
        last = parts[-1] if parts else None
        bounds = self._recorded_bounds(m)
        return {
            "repertoire_id": m["repertoire_id"],
            "n_policies": m["n_policies"],
            "n_rows": sum(p["n_rows"] for p in parts),
            "n_experiences": len(m["experiences"]),
            "n_robots": len({e["robot_id"] for e in m["experiences"].values()}),
            "n_files": len(parts),
            "upload_batches": batches,
            "bounds": None if bounds is None else bounds.to_json(),
            "last_upload": None
            if last is None
            else {
                "upload_batch": last["upload_batch"],
                "file": last["file"],
                "ingested_at": last["ingested_at"],
                "n_rows": last["n_rows"],
                "n_experiences": last["n_experiences"],
            },
        }

    def verify(self) -> list[str]:
        """Re-read every listed part and check it against the manifest; ``[]`` when consistent.

        Checks that each part the manifest lists exists, has the recorded SHA-256 and row count,
        and holds exactly the experiences the manifest maps to it with their numbers of steps.
        Files the manifest does not list (debris of killed writers) are not part of the archive
        and are not reported.
        """
        m = self._manifest(fresh=True)
        problems: list[str] = []
        by_file: dict[str, dict[str, int]] = {}
        for eid, entry in m["experiences"].items():
            by_file.setdefault(entry["file"], {})[eid] = entry["n_steps"]
        seen: set[str] = set()
        for part in m["parts"]:
            name = part["file"]
            if name in seen:
                problems.append(f"{name} is listed twice")
                continue
            seen.add(name)
            path = self.root / name
            if not path.is_file():
                problems.append(f"{name} is listed but missing")
                continue
            if _sha256_file(path) != part["sha256"]:
                problems.append(f"{name} does not match its recorded sha256")
                continue
            ids = pq.read_table(path, columns=["experience_id"]).column("experience_id")
            if len(ids) != part["n_rows"]:
                problems.append(f"{name} has {len(ids)} rows, the manifest says {part['n_rows']}")
            counts = pc.value_counts(ids).to_pylist()
            found = {c["values"]: c["counts"] for c in counts}
            if found != by_file.get(name, {}):
                problems.append(f"{name} holds other experiences than the manifest maps to it")
        for name in sorted(set(by_file) - seen):
            problems.append(f"experiences are mapped to {name}, which no part record lists")
        return problems

    def checksum(self) -> str:
        """SHA-256 over the names and bytes of every file under ``root`` (stray files included)."""
        h = hashlib.sha256()
        if self.root.is_dir():
            for p in sorted(q for q in self.root.rglob("*") if q.is_file()):
                h.update(str(p.relative_to(self.root)).encode())
                h.update(b"\x00")
                h.update(_sha256_file(p).encode())
                h.update(b"\x00")
        return h.hexdigest()
