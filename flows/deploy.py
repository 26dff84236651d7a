"""The scheduled re-clustering deployment (cron from the config, one run at a time)."""

from __future__ import annotations

from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy

from clusterte.config import load_config
from flows.recluster import recluster

WORK_POOL = "clusterte-pool"


def recluster_deployment(config_path: str, name: str | None = None, work_pool: str | None = None):
    """A deployment of :func:`flows.recluster.recluster` on ``clustering.schedule_cron``.

    The concurrency limit of one (new runs wait) keeps two runs from writing the model
    registry at once.
    """
    cfg = load_config(config_path)
    return recluster.to_deployment(
        name=name or f"recluster-{cfg.name}",
        cron=cfg.clustering.schedule_cron,
        parameters={"config_path": config_path},
        concurrency_limit=ConcurrencyLimitConfig(
            limit=1, collision_strategy=ConcurrencyLimitStrategy.ENQUEUE
        ),
        work_pool_name=work_pool,
        tags=["clusterte", cfg.name],
        description=f"Re-cluster the {cfg.name} experience archive ({cfg.clustering.schedule_cron}).",
    )
