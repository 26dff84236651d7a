"""The field loop's commands: ``clusterte serve CONFIG`` and ``clusterte field-sim CONFIG``.

Both read what the pipeline left for the config's scheduled re-clustering (``<output_dir>/
<name>-current.json``): the archive, the adaptation context and the repertoire; the service
serves the re-clustering's model store, whose newest version is ``current``.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import pickle
import sys
from pathlib import Path

from clusterte.archive import OutcomeBounds
from clusterte.config import ExperimentConfig, load_config
from clusterte.field import FieldSessions, FieldSettings, open_session_ids
from clusterte.fleet import RobotJob, TaskSettings, draw_situations, fleet_jobs
from flows.field_process import TOKEN_ENV, hold_state_dir, run_http, service_log, token
from flows.recluster import model_store_root, pointer_path
from tasks.artifacts import FleetArtifact, load_pointer

DEFAULT_PORT = 8765
#: Field robots' indices start here, so they never replay a fleet robot's situation draw.
FIELD_ROBOT_START = 100_000
#: The field's simulated robots' id prefix (``field-100000``), apart from the fleet's ``robot``.
FIELD_ROBOT = "field"


def current_fleet(cfg: ExperimentConfig, config_path: str) -> FleetArtifact:
    pointer = pointer_path(cfg)
    if not pointer.is_file():
        raise SystemExit(
            f"{pointer} not found: run the pipeline once (`clusterte run {config_path}`) so "
            "there is an archive and a model to serve"
        )
    return load_pointer(pointer)


def field_settings(
    config_path: str, state_dir: str | None = None, archive_root: str | None = None, **limits
) -> FieldSettings:
    """What ``clusterte serve`` serves for a config; ``archive_root`` replaces the config's
    archive (e.g. a copy for a load test); ``limits``: ``max_live``, ``max_live_mb``,
    ``keep_active``, ``evict_after``, ``expire_after`` (:class:`FieldSettings`)."""
    cfg = load_config(config_path)
    fleet = current_fleet(cfg, config_path)
    rep = fleet.repertoire
    sim = cfg.sim.settings()
    return FieldSettings(
        context_path=Path(fleet.context.path),
        archive_root=Path(archive_root) if archive_root else Path(fleet.archive_root),
        models_root=model_store_root(cfg, fleet),
        repertoire_id=rep.repertoire_id,
        arena=TaskSettings.from_config(cfg.arena).arena(),
        mcts=cfg.mcts.planner(),
        action_duration=sim.policy_duration + sim.settle_duration,
        state_dir=Path(state_dir) if state_dir else Path(cfg.output_dir) / "field",
        bounds=OutcomeBounds.from_repertoire(rep.load(), rep.repertoire_id),
        **{k: v for k, v in limits.items() if v is not None},
    )


def serve(
    config_path: str,
    host: str,
    port: int,
    state_dir: str | None = None,
    workers: int = 0,
    address: str | None = None,
    ssl_keyfile: str | None = None,
    ssl_certfile: str | None = None,
    archive_root: str | None = None,
    **limits,
) -> None:
    """Run the service until interrupted. Off the loopback address it needs a token.

    ``workers`` > 0 plans in that many worker processes behind this one (each a whole service on
    its own port; robots are redirected to their session's worker), ``address`` on the workers
    of an existing Dask scheduler (other machines); otherwise in this process. ``ssl_keyfile``
    and ``ssl_certfile``: serve HTTPS (the token then never travels in clear)."""
    from clusterte._io import atomic_write_bytes
    from clusterte.field import DaskPool, LocalPool, create_app

    secret = token()
    loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    if not loopback and secret is None:
        raise SystemExit(
            f"binding {host} exposes the service beyond this machine: set {TOKEN_ENV} to a "
            "secret token (robots send it as 'Authorization: Bearer <token>')"
        )
    if (ssl_keyfile is None) != (ssl_certfile is None):
        raise SystemExit("HTTPS needs both --ssl-keyfile and --ssl-certfile")
    for path in (ssl_keyfile, ssl_certfile):
        if path is not None and not Path(path).is_file():
            raise SystemExit(f"{path} not found (--ssl-keyfile / --ssl-certfile)")
    if workers < 0:
        raise SystemExit(f"--workers must be >= 0, got {workers}")
    if workers and address:
        raise SystemExit(
            "--workers starts local worker processes, --address uses a Dask cluster: give one"
        )
    try:
        settings = field_settings(config_path, state_dir, archive_root, **limits)
    except ValueError as err:
        raise SystemExit(f"bad service limits: {err}") from None
    settings.state_dir.mkdir(parents=True, exist_ok=True)
    lock = hold_state_dir(settings.state_dir)
    log = service_log()
    scheme = "https" if ssl_certfile else "http"
    if workers:
        where = f"{workers} worker processes behind a front (logs: {settings.state_dir / 'logs'})"
    elif address:
        where = f"the workers of the Dask scheduler {address}"
    else:
        where = "this process"
    if secret and scheme == "http" and not loopback:
        log.warning(
            "the bearer token travels in clear over http: serve HTTPS (--ssl-keyfile, "
            "--ssl-certfile) or put a TLS reverse proxy in front (README, 'Field service')"
        )
    print(
        f"serving {config_path} on {scheme}://{host}:{port} (OpenAPI: /docs, metrics: "
        f"/metrics), planning in {where}: repertoire {settings.repertoire_id[:12]}, model "
        f"store {settings.models_root}, {len(open_session_ids(settings.state_dir))} open "
        f"sessions journaled in {settings.state_dir} (in memory: at most {settings.max_live} "
        f"sessions and {settings.max_live_mb:g} MB per process, but never one active in the "
        f"last {settings.active_seconds:g} s; evicted after {settings.evict_after:g} s idle, "
        f"expired after {settings.expire_after:g} s)"
        + (", bearer token required" if secret else ""),
        flush=True,
    )
    if workers:
        # The workers load these settings instead of the pipeline's flows (smaller processes).
        frozen = settings.state_dir / "service-settings.pkl"
        atomic_write_bytes(frozen, pickle.dumps(settings))
        tls = ["--ssl-keyfile", ssl_keyfile, "--ssl-certfile", ssl_certfile] if ssl_certfile else []
        front = [sys.executable, "-m", "flows.field_front", "--settings", str(frozen)]
        front += ["--state-dir", str(settings.state_dir)]
        front += ["--models-root", str(settings.models_root), "--workers", str(workers)]
        front += ["--host", host, "--port", str(port), *tls]
        lock.release()  # the front takes it again
        sys.stderr.flush()
        # In this process's place: what the pipeline's modules hold leaves memory.
        os.execv(sys.executable, front)
    if address:
        logging.getLogger("distributed").setLevel(logging.WARNING)
        pool = DaskPool(settings, address=address)
    else:
        pool = LocalPool(FieldSessions(settings))
    try:
        run_http(create_app(pool, secret), host, port, ssl_keyfile, ssl_certfile)
    finally:
        lock.release()


def field_jobs(
    config_path: str, n_robots: int, method: str, first: int = FIELD_ROBOT_START
) -> tuple[list[RobotJob], str]:
    """Jobs of ``n_robots`` deployed robots of the config's world and reality gap (robot
    indices from ``first``), and the repertoire id they run."""
    cfg = load_config(config_path)
    fleet = current_fleet(cfg, config_path)
    seed = cfg.deployment_stage_seed
    situations = draw_situations(
        cfg.world_distribution(), n_robots, seed, start=first, prefix=FIELD_ROBOT
    )
    reality = cfg.reality.model()
    jobs = fleet_jobs(
        situations,
        method,
        str(fleet.context.path),
        cfg.sim.settings(),
        TaskSettings.from_config(cfg.arena),
        cfg.mcts.model_dump(),
        seed,
        "field",
        reality=None if reality.is_identity else reality,
    )
    return jobs, fleet.repertoire.repertoire_id
