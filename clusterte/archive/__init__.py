"""Experience archive: validated, append-only Parquet store of the fleet's adaptation experiences.

One *experience* is one robot's adaptation episode: the sequence of policies it executed and the
outcome measured for each, in step order. The archive stores one row per executed step.

Schema (``SCHEMA``; every column is required and must not contain nulls)
=========================================================================

==============  =======  =====================================================================
column          type     meaning
==============  =======  =====================================================================
robot_id        string   robot that ran the episode; constant within an experience
experience_id   string   unique id of the episode (the archive key); non-empty
step            int32    0-based step index, contiguous per experience: 0, 1, ..., n-1
policy_id       int32    repertoire policy executed at this step, ``0 <= policy_id < K``
dx              float64  outcome: forward displacement in the robot frame at the action's
                         start (metres, finite)
dy              float64  outcome: leftward displacement in that frame (metres, finite)
dyaw            float64  outcome: counter-clockwise yaw change (radians, finite, wrapped)
start_x         float64  arena pose at the action's start: x (metres, finite)
start_y         float64  arena pose at the action's start: y (metres, finite)
start_yaw       float64  arena pose at the action's start: yaw (radians, finite)
time            float64  time at the action's start: simulated seconds since the episode
                         start for simulated robots, or a unix timestamp (seconds since
                         1970-01-01 UTC) for uploads from real robots (finite)
upload_batch    string   id of the upload that delivered the row; one value per upload
repertoire_id   string   content hash of the repertoire the policy ids refer to; must equal
                         the archive's ``repertoire_id``
==============  =======  =====================================================================

Integer columns are accepted for float64 columns (they are cast); strings, booleans and floats
in integer columns are rejected. Rows may arrive in any order; they are stored and returned
sorted by ``(experience_id, step)``.

Physical plausibility (checked after the schema, before anything is written)
===========================================================================

* ``|dx|, |dy| <= OutcomeBounds.max_abs_displacement``: a multiple (default 3) of the reach of
  the archive's repertoire, the largest ``|dx|, |dy|`` among its policies' simulated intact
  outcomes (:meth:`OutcomeBounds.from_repertoire`). The bounds are recorded in the manifest
  by the archive's first accepted upload, so every later upload (``clusterte archive ingest``
  too) is checked against the same bounds without the repertoire at hand. An archive without
  recorded bounds (created before they existed, or without ``bounds=``) skips this check.
* ``-pi <= dyaw <= pi``: yaw changes are wrapped angles in radians.
* ``time`` non-decreasing within an experience, and steps contiguous ``0..n-1``.

A rejection names the row, the column, the value, the bound and where it comes from.

On-disk layout (``root/``)
==========================

* ``part-<sha>.parquet``: one immutable file per accepted upload (only the experiences that
  were new), ``<sha>`` is a prefix of the SHA-256 of the file's bytes.
* ``manifest.json``: the commit record. It lists the part files and maps every
  ``experience_id`` to its content hash, upload batch, part file, robot and number of steps, and
  records the plausibility bounds. Only files listed in the manifest belong to the archive;
  readers open the manifest once and then only the parts it lists.
* ``manifest.lock``: the writers' lock file (empty).

Ingest, concurrency and crash safety
====================================

An upload is validated completely before anything is written; the whole upload is accepted or
nothing is. The new part is staged under a temporary name (``.part-*.tmp``) and synced to disk
(:func:`clusterte._io.sync_file`) *outside* the lock. Then, holding ``manifest.lock`` (an OS
file lock via :mod:`filelock`: ``flock``, which the OS releases when its holder dies), the
writer re-reads the manifest, checks the upload again against it (another writer may have
archived some of its experiences meanwhile: identical ones are skipped, a conflict rejects),
moves the part to its final name (:func:`clusterte._io.replace_durably`) and replaces the
manifest atomically (:func:`clusterte._io.atomic_write_bytes`). So any number of concurrent
writers on one host, or on a shared filesystem whose file locks work across hosts, never lose
an update; readers always see a complete manifest whose parts exist.

A writer killed at any point (SIGKILL, power loss after a sync to disk) leaves the previous
manifest or the new one, never a mix. What it leaves behind (a staged ``.part-*.tmp``, a
``part-*.parquet`` no manifest lists, a ``.manifest-*.tmp``) is ignored by readers and removed
by the next writer. On any failure short of a kill the new files are removed again, so a
rejected or failed upload leaves the archive byte-identical.

Ingestion is idempotent: an experience already archived with identical content is skipped; one
with the same id but different content rejects the upload. The content hash covers
``robot_id`` and the ``step, policy_id, dx, dy, dyaw, start_x, start_y, start_yaw, time``
values in step order (not ``upload_batch``), so the same episode re-uploaded in a later batch
counts as a duplicate.

Testing hook (test only): with the environment variable ``CLUSTERTE_ARCHIVE_FAULT`` set to one
of :data:`FAULT_POINTS`, an ingest SIGKILLs its own process at that point.
"""

from clusterte.archive._bounds import DEFAULT_BOUNDS_MULTIPLE, YAW_LIMIT, OutcomeBounds
from clusterte.archive._fleet import episode_experience, upload_fleet_steps
from clusterte.archive._schema import (
    COLUMNS,
    FLOAT_COLUMNS,
    INT_COLUMNS,
    MANIFEST_NAME,
    OUTCOME_COLUMNS,
    POSE_COLUMNS,
    SCHEMA,
    STRING_COLUMNS,
    ArchiveValidationError,
    FileSummary,
    IngestReport,
    experience_frame,
)
from clusterte.archive._store import (
    FAULT_ENV,
    FAULT_POINTS,
    LOCK_NAME,
    ExperienceArchive,
    validate_file,
)
from clusterte.archive._validation import read_upload, validate_frame

__all__ = [
    "COLUMNS",
    "DEFAULT_BOUNDS_MULTIPLE",
    "FAULT_ENV",
    "FAULT_POINTS",
    "FLOAT_COLUMNS",
    "INT_COLUMNS",
    "LOCK_NAME",
    "MANIFEST_NAME",
    "OUTCOME_COLUMNS",
    "POSE_COLUMNS",
    "SCHEMA",
    "STRING_COLUMNS",
    "YAW_LIMIT",
    "ArchiveValidationError",
    "ExperienceArchive",
    "FileSummary",
    "IngestReport",
    "OutcomeBounds",
    "episode_experience",
    "experience_frame",
    "read_upload",
    "upload_fleet_steps",
    "validate_file",
    "validate_frame",
]
