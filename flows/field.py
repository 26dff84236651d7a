"""The field loop's commands: ``clusterte serve CONFIG`` and ``clusterte field-sim CONFIG``.

Both read what the pipeline left for the config's scheduled re-clustering (``<output_dir>/
<name>-current.json``): the archive, the adaptation context and the repertoire; the service
serves the re-clustering's model store, whose newest version is ``current``.
"""

from __future__ import annotations

import ipaddress
import logging
import os
from pathlib import Path

from clusterte.adapt import MCTSConfig
from clusterte.archive import OutcomeBounds
from clusterte.config import ExperimentConfig, load_config
from clusterte.field import FieldSessions, FieldSettings
from clusterte.fleet import RobotJob, TaskSettings, draw_situations, fleet_jobs
from flows.recluster import model_store_root, pointer_path
from tasks.artifacts import FleetArtifact, load_pointer

TOKEN_ENV = "CLUSTERTE_TOKEN"
DEFAULT_PORT = 8765
#: Field robots' indices start here, so they never replay a fleet robot's situation draw.
FIELD_ROBOT_START = 100_000


def current_fleet(cfg: ExperimentConfig, config_path: str) -> FleetArtifact:
    pointer = pointer_path(cfg)
    if not pointer.is_file():
        raise SystemExit(
            f"{pointer} not found: run the pipeline once (`clusterte run {config_path}`) so "
            "there is an archive and a model to serve"
        )
    return load_pointer(pointer)


def field_settings(config_path: str, state_dir: str | None = None) -> FieldSettings:
    """What ``clusterte serve`` serves for a config."""
    cfg = load_config(config_path)
    fleet = current_fleet(cfg, config_path)
    rep = fleet.repertoire
    sim = cfg.sim.settings()
    return FieldSettings(
        context_path=Path(fleet.context.path),
        archive_root=Path(fleet.archive_root),
        models_root=model_store_root(cfg, fleet),
        repertoire_id=rep.repertoire_id,
        arena=TaskSettings.from_config(cfg.arena).arena(),
        mcts=MCTSConfig(**cfg.mcts.model_dump()),
        action_duration=sim.policy_duration + sim.settle_duration,
        state_dir=Path(state_dir) if state_dir else Path(cfg.output_dir) / "field",
        bounds=OutcomeBounds.from_repertoire(rep.load(), rep.repertoire_id),
    )


def serve(config_path: str, host: str, port: int, state_dir: str | None = None) -> None:
    """Run the service until interrupted. Off the loopback address it needs a token."""
    import filelock
    import uvicorn

    from clusterte.field import create_app

    token = os.environ.get(TOKEN_ENV) or None
    loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    if not loopback and token is None:
        raise SystemExit(
            f"binding {host} exposes the service beyond this machine: set {TOKEN_ENV} to a "
            "secret token (robots send it as 'Authorization: Bearer <token>')"
        )
    settings = field_settings(config_path, state_dir)
    settings.state_dir.mkdir(parents=True, exist_ok=True)
    lock = filelock.FileLock(str(settings.state_dir / "service.lock"))
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        raise SystemExit(
            f"another service already serves {settings.state_dir}: stop it, or pass "
            "--state-dir for a second one"
        ) from None
    # Its own handler: importing Prefect configures the root logger, so basicConfig is a no-op.
    log = logging.getLogger("clusterte.field")
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    sessions = FieldSessions(settings)
    reopened = sessions.open_sessions()
    models = sessions.models()
    print(
        f"serving {config_path} on http://{host}:{port} (OpenAPI: /docs): repertoire "
        f"{settings.repertoire_id[:12]}, model store {settings.models_root}, current model "
        f"{models['current']}, {len(reopened)} open sessions journaled in {settings.state_dir}"
        + (", bearer token required" if token else "")
    )
    try:
        uvicorn.run(create_app(sessions, token), host=host, port=port, log_level="warning")
    finally:
        lock.release()


def field_jobs(
    config_path: str, n_robots: int, method: str, first: int = FIELD_ROBOT_START
) -> tuple[list[RobotJob], str]:
    """Jobs of ``n_robots`` deployed robots of the config's world and reality gap (robot
    indices from ``first``), and the repertoire id they run."""
    cfg = load_config(config_path)
    fleet = current_fleet(cfg, config_path)
    situations = draw_situations(cfg.world_distribution(), n_robots, cfg.seed, start=first)
    situations["robot_id"] = situations["robot_id"].str.replace("robot-", "field-", regex=False)
    reality = cfg.reality.model()
    jobs = fleet_jobs(
        situations,
        method,
        str(fleet.context.path),
        cfg.sim.settings(),
        TaskSettings.from_config(cfg.arena),
        cfg.mcts.model_dump(),
        cfg.seed,
        "field",
        reality=None if reality.is_identity else reality,
    )
    return jobs, fleet.repertoire.repertoire_id
