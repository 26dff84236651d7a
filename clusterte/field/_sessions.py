"""Adaptation sessions of field robots, journaled so that a restarted service continues them.

Layout of ``state_dir/sessions/<session_id>/``
==============================================

* ``open.json``: the session's request, its pinned model version and seed (written atomically
  before the open is answered).
* ``journal.jsonl``: one line per accepted ``act`` and ``observe`` (their inputs), appended and
  fsynced before the request is answered.
* ``closed.json``: the archive's ingest report (written after the experience is in the
  archive; its presence makes a close a no-op that answers the same report).

A session is rebuilt after a restart by replaying its journal through a fresh
:class:`~clusterte.adapt.AdaptationSession`: planning is deterministic given the session's
seed, so the replay ends in the state the killed service had, pending action included. A torn
last line (the service died while writing it, so that request was never answered) is dropped.
"""

from __future__ import annotations

import json
import math
import os
import re
import threading
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clusterte.adapt import AdaptationSession, MCTSConfig, SessionError
from clusterte.adapt.context import AdaptationContext
from clusterte.adapt.mcts import Arena
from clusterte.archive import (
    ArchiveValidationError,
    ExperienceArchive,
    OutcomeBounds,
    episode_experience,
    experience_frame,
    validate_frame,
)
from clusterte.methods import FLEET_METHODS
from clusterte.model_store import ModelStore
from clusterte.priors import ClusterModel
from clusterte.seeding import episode_rng

__all__ = ["FIELD_METHODS", "FieldError", "FieldSessions", "FieldSettings", "SessionBusy"]

#: Methods a field robot can adapt with: the simulated priors and the fleet's cluster model
#: (the oracles need the robot's own outcome table, the attribution baselines models of the
#: evaluation).
FIELD_METHODS: tuple[str, ...] = ("rte", "aprol", "sim_mixture", *FLEET_METHODS)
_ROBOT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class SessionBusy(Exception):
    """Another request holds the session (e.g. its close) and the caller would not wait."""


@contextmanager
def _holding(lock: threading.Lock, wait: bool):
    if not lock.acquire(blocking=wait):
        raise SessionBusy
    try:
        yield
    finally:
        lock.release()


QUOTE_LIMIT = 48


def cut(text: str) -> str:
    """``text`` cut to :data:`QUOTE_LIMIT` characters, saying how long it was: an error names a
    bad value without echoing a multi-megabyte one into the answer and the log."""
    if len(text) <= QUOTE_LIMIT:
        return text
    return f"{text[:QUOTE_LIMIT]}... ({len(text)} characters)"


def quote(value) -> str:
    """``repr(value)``, :func:`cut` short."""
    return cut(repr(value))


class FieldError(Exception):
    """A request the service refuses; nothing changed. ``status`` is the HTTP status."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status, self.message = status, message


@dataclass(frozen=True)
class FieldSettings:
    """What the service serves: one experiment's context, archive and model store.

    Attributes
    ----------
    context_path : Path
        The fleet's ``context.npz`` (:class:`AdaptationContext`).
    archive_root : Path
        The experience archive closed sessions are ingested into.
    models_root : Path
        The :class:`ModelStore` of the re-clustering (``current``: its latest version).
    repertoire_id : str
    arena : Arena
    mcts : MCTSConfig
    action_duration : float
        Seconds per action (policy and settle), the archive's start times are ``time -
        action_duration``.
    state_dir : Path
        Where sessions are journaled.
    bounds : OutcomeBounds, optional
        The archive's plausibility bounds (checked at each observe, as the archive would).
    """

    context_path: Path
    archive_root: Path
    models_root: Path
    repertoire_id: str
    arena: Arena
    mcts: MCTSConfig
    action_duration: float
    state_dir: Path
    bounds: OutcomeBounds | None = None


@dataclass
class _Live:
    record: dict[str, Any]
    session: AdaptationSession
    journal: Path
    lock: threading.Lock = field(default_factory=threading.Lock)
    closed: dict[str, Any] | None = None
    pending_inputs: tuple[list[float], list[float]] | None = None
    last_time: float = -math.inf  # of the last observed action (time must not go backwards)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _finite(name: str, values, n: int) -> list[float]:
    v = list(values)
    if len(v) != n or not all(isinstance(x, int | float) and math.isfinite(x) for x in v):
        raise FieldError(422, f"{name} must be {n} finite numbers, got {quote(values)}")
    return [float(x) for x in v]


class FieldSessions:
    """Open, drive and close field robots' sessions (thread-safe; one service per state_dir).

    Parameters
    ----------
    settings : FieldSettings
    """

    def __init__(self, settings: FieldSettings) -> None:
        self.settings = settings
        self.context = AdaptationContext.load(settings.context_path)
        self.store = ModelStore(settings.models_root)
        self.root = Path(settings.state_dir) / "sessions"
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._live: dict[str, _Live] = {}
        self._models: dict[int, ClusterModel] = {}

    # -- models -----------------------------------------------------------------------------

    def models(self) -> dict[str, Any]:
        """The model store's complete versions and the one ``current`` names."""
        return {
            "store": str(self.settings.models_root),
            "versions": self.store.versions(),
            "current": self.store.latest_version(),
            "methods": list(FIELD_METHODS),
        }

    def _model(self, version: int) -> ClusterModel:
        with self._lock:
            if version not in self._models:
                self._models[version] = ClusterModel.load(self.store.path(version))
            return self._models[version]

    def _resolve(self, model: str | int) -> int:
        if model == "current":
            v = self.store.latest_version()
            if v is None:
                raise FieldError(
                    409, "no model is published yet: run a re-clustering (clusterte recluster)"
                )
            return v
        if isinstance(model, bool) or not isinstance(model, int):
            raise FieldError(
                422, f"model must be a version number or 'current', got {quote(model)}"
            )
        if model not in self.store.versions():
            raise FieldError(
                404, f"model version {model} not found; available: {self.store.versions()}"
            )
        return model

    # -- sessions ---------------------------------------------------------------------------

    def open(
        self,
        robot_id: str,
        method: str,
        repertoire_id: str,
        model: str | int = "current",
        seed: int = 0,
        replicate: int = 0,
    ) -> dict[str, Any]:
        """A new session; its model version is pinned for its life. Returns its record."""
        if not isinstance(robot_id, str) or not _ROBOT_ID.match(robot_id):
            raise FieldError(
                422,
                f"robot_id {quote(robot_id)}: 1-64 letters, digits, '_', '.', '-', starting with a "
                "letter or digit",
            )
        if method not in FIELD_METHODS:
            raise FieldError(
                422, f"unknown field method {quote(method)}; one of {list(FIELD_METHODS)}"
            )
        if repertoire_id != self.settings.repertoire_id:
            raise FieldError(
                409,
                f"the robot runs repertoire {quote(repertoire_id)}, this service "
                f"{self.settings.repertoire_id!r}: load this service's repertoire on the robot",
            )
        for name, value in (("seed", seed), ("replicate", replicate)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise FieldError(422, f"{name} must be a non-negative integer, got {quote(value)}")
        version = self._resolve(model) if method in FLEET_METHODS else None
        record = {
            "session_id": f"{robot_id}-s{uuid.uuid4().hex[:12]}",
            "robot_id": robot_id,
            "method": method,
            "model_version": version,
            "seed": int(seed),
            "replicate": int(replicate),
            "repertoire_id": repertoire_id,
        }
        try:
            live = self._build(record)
        except ValueError as err:  # e.g. proposed_sub on a model without sub-clusters
            raise FieldError(
                409, f"{method} cannot adapt with model version {version}: {err}"
            ) from None
        folder = self.root / record["session_id"]
        folder.mkdir()
        live.journal.touch()
        _write_atomic(folder / "open.json", json.dumps(record))
        with self._lock:
            self._live[record["session_id"]] = live
        return record

    def _build(self, record: dict[str, Any]) -> _Live:
        s = self.settings
        model = None if record["model_version"] is None else self._model(record["model_version"])
        agent = self.context.make_agent(record["method"], model)
        session = AdaptationSession(
            agent,
            self.context.params,
            s.arena,
            s.mcts,
            episode_rng(record["seed"], record["replicate"]),
        )
        return _Live(record, session, self.root / record["session_id"] / "journal.jsonl")

    def _get(self, session_id: str) -> _Live:
        with self._lock:
            live = self._live.get(session_id)
        if live is not None:
            return live
        folder = self.root / str(session_id)
        if (
            # a session id is "<robot_id>-s<12 hex>" (at most 78 characters): anything else,
            # a path or a name too long for the file system, is unknown before it is a path
            not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}", str(session_id))
            or not (folder / "open.json").is_file()
        ):
            raise FieldError(404, f"unknown session {quote(session_id)}")
        live = self._recover(folder)
        with self._lock:
            return self._live.setdefault(session_id, live)

    def _recover(self, folder: Path) -> _Live:
        """Replay a session's journal (after a restart)."""
        live = self._build(json.loads((folder / "open.json").read_text()))
        closed = folder / "closed.json"
        if closed.is_file():
            live.closed = json.loads(closed.read_text())
        good, kept = [], 0
        raw = live.journal.read_bytes() if live.journal.is_file() else b""
        for line in raw.splitlines(keepends=True):
            if not line.endswith(b"\n"):
                break  # torn: never answered
            good.append(json.loads(line))
            kept += len(line)
        if kept != len(raw):
            with open(live.journal, "r+b") as f:
                f.truncate(kept)
        for entry in good:
            if entry["op"] == "act":
                live.session.act(entry["pose"], entry["target"], entry["index"])
                live.pending_inputs = (entry["pose"], entry["target"])
            else:
                self._apply_observe(live, entry)
                live.pending_inputs = None
        return live

    def _append(self, live: _Live, entry: dict[str, Any]) -> None:
        """Journal an accepted request before it is answered. If that fails, the session in
        memory is ahead of its journal: it is dropped, and the next request replays it."""
        try:
            with open(live.journal, "a") as f:
                f.write(json.dumps(entry) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            with self._lock:
                self._live.pop(live.record["session_id"], None)
            raise FieldError(503, f"could not journal the request ({err}); retry it") from None

    def act(
        self,
        session_id: str,
        pose,
        target,
        target_index: int | None = None,
        wait: bool = True,
    ) -> dict[str, Any]:
        """The next policy for the robot at ``pose`` (3,) heading for ``target`` (2,).

        A repeated act with the same pose and target while its action is pending answers the
        same decision (a retry after a lost answer). ``wait=False``: raise
        :class:`SessionBusy` instead of waiting for another request on this session.
        """
        live = self._get(session_id)
        p, g = _finite("pose", pose, 3), _finite("target", target, 2)
        with _holding(live.lock, wait):
            self._check_open(live)
            pending = live.session.pending
            if pending is not None and live.pending_inputs == (p, g):
                return self._decision(live, pending)
            try:
                d = live.session.act(p, g, target_index)
            except SessionError as err:
                raise FieldError(409 if "not observed yet" in str(err) else 422, str(err)) from None
            self._append(live, {"op": "act", "pose": p, "target": g, "index": target_index})
            live.pending_inputs = (p, g)
            return self._decision(live, d)

    @staticmethod
    def _decision(live: _Live, d) -> dict[str, Any]:
        return {
            "session_id": live.record["session_id"],
            "step": d.step,
            "target_index": d.target_index,
            "policy_id": d.policy_id,
            "params": [float(x) for x in d.params],
            "prediction": {"mean": d.mean.tolist(), "sd": d.sd.tolist()},
            "plan_seconds": d.plan_seconds,
        }

    def observe(
        self,
        session_id: str,
        policy_id: int,
        outcome,
        start_pose,
        time: float,
        end_pose=None,
        collision: bool = False,
        flipped: bool = False,
        step: int | None = None,
        wait: bool = True,
    ) -> dict[str, Any]:
        """What the robot measured for the pending action (``outcome`` None: lost).

        With ``step`` of an action already observed, answers its recorded row (a retry).
        ``wait``: as :meth:`act`.
        """
        live = self._get(session_id)
        with _holding(live.lock, wait):
            self._check_open(live)
            if step is not None and 0 <= step < live.session.n_steps:
                return self._row(live, live.session.steps().iloc[step].to_dict())
            entry = {
                "op": "observe",
                "policy_id": int(policy_id),
                "outcome": None if outcome is None else _finite("outcome", outcome, 3),
                "start_pose": _finite("start_pose", start_pose, 3),
                "time": _finite("time", [time], 1)[0],
                "end_pose": None if end_pose is None else _finite("end_pose", end_pose, 3),
                "collision": bool(collision),
                "flipped": bool(flipped),
            }
            if live.session.pending is None:
                raise FieldError(409, "observe without act: no action is pending")
            self._check_archive_rules(live, entry)
            try:  # the session checks everything before it learns
                row = self._apply_observe(live, entry)
            except SessionError as err:
                raise FieldError(422, str(err)) from None
            self._append(live, entry)
            live.pending_inputs = None
            return self._row(live, row)

    def _check_archive_rules(self, live: _Live, entry: dict[str, Any]) -> None:
        """The archive's own checks on this step, so that close cannot reject it later."""
        s = self.settings
        pending = live.session.pending
        if entry["policy_id"] != pending.policy_id:
            return  # the session names the error
        last = live.last_time
        if entry["time"] < last:
            raise FieldError(
                422, f"time {entry['time']} is before the previous action's time {last}"
            )
        if entry["outcome"] is None:
            return
        frame = experience_frame(
            live.record["robot_id"],
            live.record["session_id"],
            [entry["policy_id"]],
            np.array([entry["outcome"]]),
            np.array([entry["start_pose"]]),
            [entry["time"] - s.action_duration],
            "check",
            s.repertoire_id,
        )
        try:
            validate_frame(frame, s.repertoire_id, self.context.K, bounds=s.bounds)
        except ArchiveValidationError as err:
            raise FieldError(422, f"the archive would reject this step: {err}") from None

    @staticmethod
    def _apply_observe(live: _Live, entry: dict[str, Any]) -> dict[str, Any]:
        session = live.session
        outcome = [math.nan] * 3 if entry["outcome"] is None else entry["outcome"]
        row = session.observe(
            entry["policy_id"],
            outcome,
            entry["start_pose"],
            entry["time"],
            entry["end_pose"],
            collision=entry["collision"],
            flipped=entry["flipped"],
        )
        live.last_time = max(live.last_time, entry["time"])
        return row

    @staticmethod
    def _row(live: _Live, row: dict[str, Any]) -> dict[str, Any]:
        out = {"session_id": live.record["session_id"]}
        for k, v in row.items():
            if isinstance(v, np.generic):
                v = v.item()
            out[k] = None if isinstance(v, float) and not math.isfinite(v) else v
        return out

    @staticmethod
    def _check_open(live: _Live) -> None:
        if live.closed is not None:
            raise FieldError(410, f"session {live.record['session_id']} is closed")

    def describe(self, session_id: str) -> dict[str, Any]:
        """The session's record, its step count, pending action and close report."""
        live = self._get(session_id)
        with live.lock:
            pending = live.session.pending
            return {
                **live.record,
                "n_steps": live.session.n_steps,
                "pending": None if pending is None else self._decision(live, pending),
                "closed": live.closed,
            }

    def steps(self, session_id: str):
        """The session's log (a DataFrame, :meth:`AdaptationSession.steps`)."""
        return self._get(session_id).session.steps()

    def close(self, session_id: str) -> dict[str, Any]:
        """Validate the session's experience and ingest it into the archive; idempotent."""
        live = self._get(session_id)
        with live.lock:
            if live.closed is not None:
                return live.closed
            if live.session.pending is not None:
                raise FieldError(
                    409,
                    f"action {live.session.pending.step} is not observed yet: observe it (or "
                    "report it lost with outcome null) before closing",
                )
            s, r = self.settings, live.record
            frame = episode_experience(
                live.session.steps(),
                r["robot_id"],
                r["session_id"],
                f"field-{r['session_id']}",
                s.repertoire_id,
                s.action_duration,
            )
            report = {"session_id": r["session_id"], "n_steps": live.session.n_steps}
            if len(frame):
                archive = ExperienceArchive(
                    s.archive_root, s.repertoire_id, self.context.K, bounds=s.bounds
                )
                try:
                    ingest = archive.append(frame, f"field-{r['session_id']}")
                except ArchiveValidationError as err:
                    raise FieldError(422, f"the archive rejected the experience: {err}") from None
                report |= {
                    "experience_id": r["session_id"],
                    "archived": ingest.n_added == 1 or ingest.n_skipped == 1,
                    "rows_written": ingest.n_rows_written,
                }
            else:
                report |= {"experience_id": None, "archived": False, "rows_written": 0}
            _write_atomic(self.root / r["session_id"] / "closed.json", json.dumps(report))
            live.closed = report
            return report

    def open_sessions(self) -> list[str]:
        """Ids of sessions not closed (in memory or journaled)."""
        ids = []
        for folder in sorted(self.root.iterdir()):
            if (folder / "open.json").is_file() and not (folder / "closed.json").is_file():
                ids.append(folder.name)
        return ids
