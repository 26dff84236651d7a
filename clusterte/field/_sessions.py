"""Adaptation sessions of field robots, journaled so that a restarted service continues them.

Layout of ``state_dir/sessions/<session_id>/``
==============================================

* ``open.json``: the session's request, its pinned model version and seed (written atomically
  before the open is answered).
* ``journal.jsonl``: one line per accepted ``act`` and ``observe`` (their inputs), appended
  durably (:func:`clusterte._io.append_durably`) before the request is answered.
* ``closed.json``: the archive's ingest report (written after the experience is in the
  archive; its presence makes a close a no-op that answers the same report).
* ``lock``: held (``flock``) by whichever process is changing the session, so that two
  processes serving one state directory (the workers of ``clusterte serve --workers N``, one
  taking over from another) never interleave a session's requests.

A session is rebuilt after a restart by replaying its journal through a fresh
:class:`~clusterte.adapt.AdaptationSession`: planning is deterministic given the session's
seed, so the replay ends in the state the killed service had, pending action included. A torn
last line (the service died while writing it, so that request was never answered) is dropped.
The same replay brings back a session evicted from memory (idle for ``evict_after`` seconds,
or the least recently used beyond ``max_live`` sessions or ``max_live_mb`` of their own
arrays), and catches up a session another process changed since this one last held it (its
journal grew). Sessions of one method and model version share one agent until their robots
observe a first action (:mod:`clusterte.field._agents`).

A session nobody touched for ``expire_after`` seconds (a robot that died, or forgot to close)
is closed by the service (:meth:`FieldSessions.expire_idle`): the actions it observed are
archived as a partial experience, an action it chose but never observed is dropped (it did
not happen as far as the archive knows), and a session that observed nothing archives
nothing. Its ``closed.json`` says ``"expired": true`` and what was dropped, so nothing is lost
silently; a later request on it answers 410.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import threading
import time
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clusterte._io import append_durably, atomic_write_bytes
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
from clusterte.field._agents import AgentTemplates, SharedAgent, array_buffers, owned_nbytes
from clusterte.field._common import (
    SESSION_KEY,
    FieldError,
    field_methods,
    last_activity,
    model_listing,
    open_session_ids,
    quote,
)
from clusterte.methods import method_spec
from clusterte.model_store import ModelStore
from clusterte.priors import ClusterModel
from clusterte.seeding import episode_rng

__all__ = [
    "FieldError",
    "FieldSessions",
    "FieldSettings",
    "SessionBusy",
    "open_session_ids",
]

_ROBOT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
# A session id is "<robot_id>-s<12 hex>" (at most 78 characters): anything else, a path or a
# name too long for the file system, is unknown before it is a path.
_SESSION_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
#: Model versions kept loaded (sessions hold their own agents; an older one reloads).
_MODEL_CACHE = 4
#: Agents kept for new sessions to share (a method on a model version each).
_TEMPLATE_CACHE = 8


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


@contextmanager
def _flocked(path: Path, wait: bool):
    """An exclusive ``flock`` on ``path`` (created if missing), across processes."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SessionBusy from None
        yield
    finally:
        os.close(fd)  # releases the lock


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
    max_live : int, default=64
        Sessions kept in memory by one process; the least recently used beyond it is evicted
        and rebuilt from its journal when needed.
    max_live_mb : float, default=512
        Megabytes (10^6 bytes) of the sessions' own arrays kept in memory by one process (a
        session that observed an action holds a copy of its agent's posterior state: about
        13 MB for ``proposed_hybrid`` on quick's fleet); the least recently used beyond it is
        evicted like one beyond ``max_live``. The agents sessions share are not counted
        (:meth:`FieldSessions.stats`: ``template_bytes``).
    keep_active : float, optional
        Seconds after its last request during which a session counts as active: the budgets
        above evict only sessions idle for longer. A robot between the requests of one action
        is not evicted to make room (its rebuild would replay every plan: about 1 s for a
        12-action ``proposed_hybrid`` session, so a fleet larger than the budget would spend
        its time rebuilding); when every session over the budget is active, memory runs over
        it and :meth:`FieldSessions.stats` counts ``over_budget``. Default: two action
        durations; 0: the budgets evict whatever is least recently used.
    evict_after : float, default=300
        Seconds without a request after which a session is evicted from memory (by
        :meth:`FieldSessions.sweep`).
    expire_after : float, default=3600
        Seconds without a request after which a session is closed by the service
        (:meth:`FieldSessions.expire_idle`); ``math.inf``: never.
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
    max_live: int = 64
    max_live_mb: float = 512.0
    keep_active: float | None = None
    evict_after: float = 300.0
    expire_after: float = 3600.0

    @property
    def active_seconds(self) -> float:
        """``keep_active``, or two action durations."""
        return 2.0 * self.action_duration if self.keep_active is None else self.keep_active

    def __post_init__(self) -> None:
        keep = self.keep_active
        if keep is not None and (
            isinstance(keep, bool) or not isinstance(keep, int | float) or not keep >= 0
        ):
            raise ValueError(f"keep_active must be >= 0 seconds, got {keep!r}")
        if isinstance(self.max_live, bool) or not isinstance(self.max_live, int):
            raise ValueError(f"max_live must be an integer, got {self.max_live!r}")
        if self.max_live < 1:
            raise ValueError(f"max_live must be >= 1 session, got {self.max_live}")
        for name in ("max_live_mb", "evict_after", "expire_after"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or math.isnan(value) or value <= 0:
                unit = "MB" if name == "max_live_mb" else "seconds"
                raise ValueError(f"{name} must be > 0 {unit} (inf: never), got {value!r}")


@dataclass
class _Live:
    record: dict[str, Any]
    session: AdaptationSession
    journal: Path
    lock: threading.Lock = field(default_factory=threading.Lock)
    closed: dict[str, Any] | None = None
    pending_inputs: tuple[list[float], list[float]] | None = None
    last_time: float = -math.inf  # of the last observed action (time must not go backwards)
    journal_size: int = 0  # bytes of journal this state reflects (another process may append)
    last_used: float = 0.0  # monotonic seconds of the last request
    nbytes: int = 0  # of the session's own arrays, at its last request

    @property
    def folder(self) -> Path:
        return self.journal.parent

    def take(self, other: _Live) -> None:
        """Become ``other`` (a fresher rebuild of the same session), keeping this lock."""
        for name in ("session", "closed", "pending_inputs", "last_time", "journal_size", "nbytes"):
            setattr(self, name, getattr(other, name))


def _write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` atomically and durably (the directory's sync must not
    fail; the file gets ``open(path, "w")``'s permissions)."""
    atomic_write_bytes(path, text.encode(), mode=0o666, strict=True)


#: The close report's fields of a session that archived nothing.
_NOTHING_ARCHIVED = {"experience_id": None, "archived": False, "rows_written": 0}


def _expired(idle: float, pending_dropped: int | None) -> dict[str, Any]:
    """What a close report adds when the service closed an idle session."""
    return {"expired": True, "idle_seconds": round(idle, 3), "pending_dropped": pending_dropped}


def _finite(name: str, values, n: int) -> list[float]:
    v = list(values)
    if len(v) != n or not all(isinstance(x, int | float) and math.isfinite(x) for x in v):
        raise FieldError(422, f"{name} must be {n} finite numbers, got {quote(values)}")
    return [float(x) for x in v]


class FieldSessions:
    """Open, drive and close field robots' sessions.

    Thread-safe, and safe with other processes on the same ``state_dir`` (each request holds
    its session's file lock and first catches up with what another process journaled); at most
    ``settings.max_live`` sessions and ``settings.max_live_mb`` of their arrays stay in
    memory.

    Parameters
    ----------
    settings : FieldSettings
    clock : callable, default=time.monotonic
        Seconds for eviction (tests pass a fake).
    wall : callable, default=time.time
        Wall-clock seconds for expiry (compared with the journals' modification times).
    """

    def __init__(self, settings: FieldSettings, clock=time.monotonic, wall=time.time) -> None:
        self.settings = settings
        self.context = AdaptationContext.load(settings.context_path)
        self.store = ModelStore(settings.models_root)
        self.root = Path(settings.state_dir) / "sessions"
        self.root.mkdir(parents=True, exist_ok=True)
        self._clock, self._wall = clock, wall
        self._lock = threading.Lock()
        self._live: OrderedDict[str, _Live] = OrderedDict()
        self._models: OrderedDict[int, ClusterModel] = OrderedDict()
        self.templates = AgentTemplates(self._template, _TEMPLATE_CACHE)
        # Arrays every session reads and none owns (the repertoire's parameters, the arena).
        self._common = frozenset(array_buffers((self.context, settings.arena)))
        self.counts = {
            "opened": 0,
            "evicted": 0,
            "over_budget": 0,
            "rebuilt": 0,
            "expired": 0,
            "archived": 0,
            "plans": 0,
        }
        self.rebuild_seconds = 0.0
        self.plan_seconds = 0.0

    # -- models -----------------------------------------------------------------------------

    def models(self) -> dict[str, Any]:
        """The model store's complete versions and the one ``current`` names."""
        return model_listing(self.settings.models_root)

    def _model(self, version: int) -> ClusterModel:
        with self._lock:
            if version not in self._models:
                self._models[version] = ClusterModel.load(self.store.path(version))
                while len(self._models) > _MODEL_CACHE:
                    self._models.popitem(last=False)
            self._models.move_to_end(version)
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
        session_key: str | None = None,
    ) -> dict[str, Any]:
        """A new session; its model version is pinned for its life. Returns its record.

        ``session_key``: the id's last 12 hex digits, chosen by a front that routes by them
        (:mod:`clusterte.field._front`); default random."""
        if not isinstance(robot_id, str) or not _ROBOT_ID.match(robot_id):
            raise FieldError(
                422,
                f"robot_id {quote(robot_id)}: 1-64 letters, digits, '_', '.', '-', starting with a "
                "letter or digit",
            )
        served = field_methods()
        if method not in served:
            raise FieldError(422, f"unknown field method {quote(method)}; one of {list(served)}")
        if repertoire_id != self.settings.repertoire_id:
            raise FieldError(
                409,
                f"the robot runs repertoire {quote(repertoire_id)}, this service "
                f"{self.settings.repertoire_id!r}: load this service's repertoire on the robot",
            )
        for name, value in (("seed", seed), ("replicate", replicate)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise FieldError(422, f"{name} must be a non-negative integer, got {quote(value)}")
        if session_key is None:
            session_key = uuid.uuid4().hex[:12]
        elif not isinstance(session_key, str) or not SESSION_KEY.fullmatch(session_key):
            raise FieldError(422, f"session_key must be 12 hex digits, got {quote(session_key)}")
        version = self._resolve(model) if method_spec(method).fleet_model else None
        record = {
            "session_id": f"{robot_id}-s{session_key}",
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
        try:
            folder.mkdir()
        except FileExistsError:
            raise FieldError(409, f"session {record['session_id']} exists already") from None
        live.journal.touch()
        _write_atomic(folder / "open.json", json.dumps(record))
        self.counts["opened"] += 1
        self._remember(live)
        return record

    def _template(self, key: tuple[str, int | None]):
        method, version = key
        return self.context.make_agent(method, None if version is None else self._model(version))

    def _build(self, record: dict[str, Any]) -> _Live:
        s = self.settings
        agent = self.templates.session_agent((record["method"], record["model_version"]))
        session = AdaptationSession(
            agent,
            self.context.params,
            s.arena,
            s.mcts,
            episode_rng(record["seed"], record["replicate"]),
        )
        return _Live(record, session, self.root / record["session_id"] / "journal.jsonl")

    def _remember(self, live: _Live) -> _Live:
        """Keep ``live`` in memory (or the copy another thread kept first), evicting the least
        recently used idle sessions beyond the limits (:meth:`_shrink`)."""
        sid = live.record["session_id"]
        live.last_used = self._clock()
        with self._lock:
            kept = self._live.setdefault(sid, live)
            self._live.move_to_end(sid)
        if kept is live:
            live.nbytes = self._nbytes_of(live)
        self._shrink()
        return kept

    def _nbytes_of(self, live: _Live) -> int:
        """Bytes of the arrays ``live`` holds of its own (not its shared agent's, nor the
        context's)."""
        agent = live.session.agent
        own = agent.nbytes if isinstance(agent, SharedAgent) else 0
        return own + owned_nbytes(
            live.session, self._common, skip=lambda o: isinstance(o, SharedAgent)
        )

    def _shrink(self) -> None:
        """Evict the least recently used sessions that are neither busy nor active
        (``keep_active``) while more than ``max_live`` are in memory or their arrays exceed
        ``max_live_mb`` (never the most recently used one); count it in ``over_budget`` when
        only active sessions are left over the budget."""
        s = self.settings
        recent = self._clock() - s.active_seconds
        with self._lock:
            count = len(self._live)
            total = sum(live.nbytes for live in self._live.values())
            for sid in list(self._live)[:-1]:
                if count <= s.max_live and total <= s.max_live_mb * 1e6:
                    return
                live = self._live[sid]
                if live.last_used > recent:
                    break  # this one and every more recent one are active
                if live.lock.locked():
                    continue
                del self._live[sid]
                self.counts["evicted"] += 1
                count, total = count - 1, total - live.nbytes
            if count > s.max_live or total > s.max_live_mb * 1e6:
                self.counts["over_budget"] += 1

    def _get(self, session_id: str) -> _Live:
        with self._lock:
            live = self._live.get(session_id)
            if live is not None:
                self._live.move_to_end(session_id)
        if live is not None:
            return live
        folder = self.root / str(session_id)
        if not _SESSION_ID.fullmatch(str(session_id)) or not (folder / "open.json").is_file():
            raise FieldError(404, f"unknown session {quote(session_id)}")
        with _flocked(folder / "lock", wait=True):
            live = self._recover(folder)
        return self._remember(live)

    @contextmanager
    def _session(self, session_id: str, wait: bool = True):
        """The session, held by this thread and process, and caught up with its journal."""
        live = self._get(session_id)
        with _holding(live.lock, wait), _flocked(live.folder / "lock", wait):
            self._catch_up(live)
            live.last_used = self._clock()
            try:
                yield live
            finally:
                live.nbytes = self._nbytes_of(live)
        self._shrink()

    def _catch_up(self, live: _Live) -> None:
        """Rebuild ``live`` if another process changed its session since this one held it."""
        size = live.journal.stat().st_size if live.journal.exists() else 0
        closed_elsewhere = live.closed is None and (live.folder / "closed.json").is_file()
        if size != live.journal_size or closed_elsewhere:
            live.take(self._recover(live.folder))

    def _recover(self, folder: Path) -> _Live:
        """Replay a session's journal (after a restart, an eviction, or another process's
        requests). The caller holds the session's file lock."""
        t0 = time.perf_counter()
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
        live.journal_size = kept
        self.counts["rebuilt"] += 1
        self.rebuild_seconds += time.perf_counter() - t0
        return live

    def _append(self, live: _Live, entry: dict[str, Any]) -> None:
        """Journal an accepted request before it is answered. If that fails, the session in
        memory is ahead of its journal: it is dropped, and the next request replays it."""
        try:
            live.journal_size = append_durably(live.journal, (json.dumps(entry) + "\n").encode())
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
        p, g = _finite("pose", pose, 3), _finite("target", target, 2)
        with self._session(session_id, wait) as live:
            self._check_open(live)
            pending = live.session.pending
            if pending is not None and live.pending_inputs == (p, g):
                return self._decision(live, pending)
            try:
                d = live.session.act(p, g, target_index)
            except SessionError as err:
                raise FieldError(409 if "not observed yet" in str(err) else 422, str(err)) from None
            self.counts["plans"] += 1
            self.plan_seconds += d.plan_seconds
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
        with self._session(session_id, wait) as live:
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
        with self._session(session_id) as live:
            pending = live.session.pending
            return {
                **live.record,
                "n_steps": live.session.n_steps,
                "pending": None if pending is None else self._decision(live, pending),
                "closed": live.closed,
            }

    def steps(self, session_id: str):
        """The session's log (a DataFrame, :meth:`AdaptationSession.steps`)."""
        with self._session(session_id) as live:
            return live.session.steps()

    def close(self, session_id: str) -> dict[str, Any]:
        """Validate the session's experience and ingest it into the archive; idempotent."""
        with self._session(session_id) as live:
            if live.closed is not None:
                return live.closed
            if live.session.pending is not None:
                raise FieldError(
                    409,
                    f"action {live.session.pending.step} is not observed yet: observe it (or "
                    "report it lost with outcome null) before closing",
                )
            return self._archive(live, {})

    def _archive(self, live: _Live, extra: dict[str, Any]) -> dict[str, Any]:
        """Ingest ``live``'s observed steps and write its ``closed.json`` (``extra`` added)."""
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
            report |= _NOTHING_ARCHIVED
        return self._closed(live, report | extra)

    def _closed(self, live: _Live, report: dict[str, Any]) -> dict[str, Any]:
        """Record ``report`` as ``live``'s close (``closed.json``, then memory)."""
        _write_atomic(live.folder / "closed.json", json.dumps(report))
        live.closed = report
        r = live.record
        self.counts["archived"] += bool(report["archived"])
        with self._lock:  # the first to leave memory (a retried close can rebuild it)
            if r["session_id"] in self._live:
                self._live.move_to_end(r["session_id"], last=False)
        return report

    def open_sessions(self) -> list[str]:
        """Ids of sessions not closed (in memory or journaled)."""
        return open_session_ids(self.settings.state_dir)

    # -- memory and expiry ------------------------------------------------------------------

    def evict_idle(self) -> int:
        """Drop from memory the sessions idle for ``evict_after`` seconds; how many."""
        cutoff = self._clock() - self.settings.evict_after
        with self._lock:
            idle = [
                sid
                for sid, live in self._live.items()
                if live.last_used <= cutoff and not live.lock.locked()
            ]
            for sid in idle:
                del self._live[sid]
            self.counts["evicted"] += len(idle)
        return len(idle)

    def expire_idle(self) -> list[dict[str, Any]]:
        """Close every open session without a request for ``expire_after`` seconds (the rule
        in the module's docstring); their close reports."""
        limit = self.settings.expire_after
        if math.isinf(limit):
            return []
        reports = []
        for sid in self.open_sessions():
            folder = self.root / sid
            if self._wall() - last_activity(folder) < limit:
                continue
            try:
                report = self._drop_unobserved(sid, limit)
                if report is None:
                    report = self._expire_replayed(sid, limit)
            except (SessionBusy, FieldError):
                continue  # in use right now, or gone: not idle
            if report is None:
                continue  # closed or used meanwhile
            self.counts["expired"] += 1
            reports.append(report)
            with self._lock:
                self._live.pop(sid, None)
        return reports

    def _expire_replayed(self, sid: str, limit: float) -> dict[str, Any] | None:
        """Expire a session that observed something: its observed steps archived (the archive
        refusing them is said in the report; the journal stays)."""
        with self._session(sid, wait=False) as live:
            idle = self._wall() - last_activity(live.folder)
            if live.closed is not None or idle < limit:
                return None
            pending = live.session.pending
            extra = _expired(idle, None if pending is None else pending.step)
            try:
                return self._archive(live, extra)
            except FieldError as err:
                report = {"session_id": sid, "n_steps": live.session.n_steps}
                return self._closed(
                    live, report | _NOTHING_ARCHIVED | {"refused": err.message} | extra
                )

    def _drop_unobserved(self, sid: str, limit: float) -> dict[str, Any] | None:
        """Expire a session that is not in memory and never observed an action without
        replaying it (nothing to archive); None if it has to be replayed."""
        with self._lock:
            if sid in self._live:
                return None
        folder = self.root / sid
        journal = folder / "journal.jsonl"
        with _flocked(folder / "lock", wait=False):
            idle = self._wall() - last_activity(folder)
            if (folder / "closed.json").is_file() or idle < limit:
                return None
            entries = journal.read_bytes() if journal.exists() else b""
            if b'"op": "observe"' in entries:
                return None
            pending = 0 if b'"op": "act"' in entries else None
            report = {"session_id": sid, "n_steps": 0} | _NOTHING_ARCHIVED
            report |= _expired(idle, pending)
            _write_atomic(folder / "closed.json", json.dumps(report))
            return report

    def sweep(self, expire: bool = True) -> dict[str, Any]:
        """:meth:`evict_idle`, then (with ``expire``) :meth:`expire_idle`."""
        evicted = self.evict_idle()
        expired = self.expire_idle() if expire else []
        return {"evicted": evicted, "expired": [r["session_id"] for r in expired]}

    def stats(self) -> dict[str, Any]:
        """This process's counters: sessions in memory (and the bytes of their own arrays),
        shared agents (and theirs), opened, evicted, rebuilt (and the seconds their replays
        took), expired, archived, plans (and their seconds), RSS."""
        import psutil

        with self._lock:
            live = len(self._live)
            live_bytes = sum(x.nbytes for x in self._live.values())
        return {
            "pid": os.getpid(),
            "live": live,
            "live_bytes": live_bytes,
            "templates": len(self.templates),
            "template_bytes": self.templates.nbytes,
            **self.counts,
            "rebuild_seconds": self.rebuild_seconds,
            "plan_seconds": self.plan_seconds,
            "rss_bytes": psutil.Process().memory_info().rss,
        }

    def info(self) -> dict[str, Any]:
        """What the service says about itself: repertoire and its size."""
        return {"repertoire_id": self.settings.repertoire_id, "n_policies": self.context.K}
