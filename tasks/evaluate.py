"""Tasks of the evaluation stage: oracle priors and the fleet models the methods adapt with
(the report: :mod:`tasks.report`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from prefect import task

from clusterte.adapt.context import AdaptationContext, OraclePrior
from clusterte.condition_outcomes import DIMS
from clusterte.methods import FleetPrior, method_spec
from clusterte.priors import ClusterModel
from clusterte.reclustering import (
    cluster_experiences,
    experiences_model,
    extend_model,
    fleet_kernels,
    pooled_model,
    robot_of,
    robot_seed_keys,
)
from tasks.artifacts import FleetArtifact
from tasks.caching import STAGE_CACHE
from tasks.common import write_json
from tasks.conditions import read_reset_free
from tasks.experiences import FIT_RECORD, experiences_digest, read_experiences

if TYPE_CHECKING:
    from clusterte.config import ClusteringConfig


@task(name="oracle-prior", cache_policy=STAGE_CACHE, persist_result=True)
def oracle_prior(
    condition_table: Path, noise_table: Path | None, noise_var: tuple, out_path: Path
) -> Path:
    """The ``oracle`` prior: the test condition's own outcomes from a reset (flipped rollouts
    keep their measured displacement, non-finite ones are NaN) and its measured reset-free
    noise (``noise_var`` when not measured)."""
    table = pd.read_parquet(condition_table).sort_values("policy_id")
    outcomes = table[list(DIMS)].to_numpy(copy=True)
    outcomes[table["nonfinite"].to_numpy(bool)] = np.nan
    noise = read_reset_free(noise_table).noise_var() if noise_table else np.asarray(noise_var)
    return OraclePrior(outcomes, noise).save(out_path)


@task(name="oracle-rf-prior", cache_policy=STAGE_CACHE, persist_result=True)
def oracle_rf_prior(chains_table: Path, out_path: Path) -> Path:
    """The ``oracle_rf`` prior: each policy's mean outcome over reset-free chains in the test
    condition, and the chains' spread as its noise."""
    rf = read_reset_free(chains_table)
    return OraclePrior(rf.mean(), rf.noise_var()).save(out_path)


@task(name="fraction-model", cache_policy=STAGE_CACHE, persist_result=True)
def fraction_model(
    fleet: FleetArtifact,
    clustering: ClusteringConfig,
    seed: int,
    fraction: float,
    parts: tuple[str, ...],
    out_dir: Path,
) -> Path | None:
    """A cluster model fitted on the first ``fraction`` of the fleet's experiences (robot order),
    with the §5 extensions among ``parts`` (sorted :class:`~clusterte.methods.ModelPart`
    values: what the ``fleet_fractions`` methods read) that the clustering enables, and its fit record (``fit.json``: experience count and
    content hash)."""
    experiences, records = read_experiences(fleet)
    n = math.ceil(fraction * len(experiences))
    if n == 0:
        return None
    ctx = AdaptationContext.load(fleet.context.path)
    model, _ = cluster_experiences(
        experiences[:n], ctx, clustering, seed, repertoire_id=fleet.repertoire.repertoire_id
    )
    used = records[records["experience_id"].isin({e[0] for e in experiences[:n]})]
    if parts:
        seed_keys = robot_seed_keys(used)
        extend_model(
            model, experiences[:n], ctx, clustering, seed, seed_keys=seed_keys, parts=parts
        )
    model.save(out_dir)
    record = {"experiences_hash": experiences_digest(used), "n_experiences": n}
    write_json(record, Path(out_dir) / FIT_RECORD)
    return Path(out_dir)


@task(name="left-out-model", cache_policy=STAGE_CACHE, persist_result=True)
def left_out_model(
    fleet: FleetArtifact, clustering: ClusteringConfig, seed: int, situation: str, out_dir: Path
) -> Path | None:
    """The cluster model (with the §5 extensions the clustering enables) re-fitted on the
    fleet's experiences without those of hidden situation ``situation`` (the ground truth
    decides which: evaluation only); None if no other experience is left."""
    experiences, records = read_experiences(fleet)
    truth = pd.read_parquet(fleet.ground_truth).set_index("robot_id")["situation"]
    keep = [e for e in experiences if truth.get(robot_of(e[0]), "unknown") != situation]
    if not keep:
        return None
    records = records[records["experience_id"].isin({e[0] for e in keep})]
    ctx = AdaptationContext.load(fleet.context.path)
    rep_id = fleet.repertoire.repertoire_id
    model, _ = cluster_experiences(keep, ctx, clustering, seed, repertoire_id=rep_id)
    extend_model(model, keep, ctx, clustering, seed, seed_keys=robot_seed_keys(records))
    model.save(out_dir)
    record = {"experiences_hash": experiences_digest(records), "n_experiences": len(keep)}
    write_json({**record, "left_out": situation}, Path(out_dir) / FIT_RECORD)
    return Path(out_dir)


@task(name="fleet-baselines", cache_policy=STAGE_CACHE, persist_result=True)
def fleet_baseline_priors(
    fleet: FleetArtifact,
    model_dir: Path,
    clustering: ClusteringConfig,
    rte_lengthscale_bounds: tuple[float, float],
    seed: int,
    methods: tuple[str, ...],
    out_dir: Path,
) -> dict[str, str]:
    """The fleet-learned priors of the attribution baselines in ``methods`` (issue #22), fitted
    on the fleet's experiences: method -> a cluster model directory (``fleet_pooled``,
    ``proposed_truth``, ``fleet_experiences``) or ``fleet_kernels.json`` (``rte_fleet``,
    ``sim_mixture_fleet``). ``proposed_truth`` is fitted on the hidden situations' labels
    (evaluation data: no other method sees them). Each directory holds its fit record."""
    experiences, records = read_experiences(fleet)
    ctx = AdaptationContext.load(fleet.context.path)
    out, paths = Path(out_dir), {}
    rep_id = fleet.repertoire.repertoire_id
    record = {"experiences_hash": experiences_digest(records), "n_experiences": len(experiences)}
    models = {}
    for method in methods:
        kind = method_spec(method).fleet_prior
        if kind is FleetPrior.POOLED:
            models[method] = pooled_model(experiences, ctx, clustering, seed, None, rep_id)
        elif kind is FleetPrior.TRUTH:
            situation = pd.read_parquet(fleet.ground_truth).set_index("robot_id")["situation"]
            names = [situation.get(robot_of(e[0]), "unknown") for e in experiences]
            labels = pd.factorize(pd.Series(names))[0]
            models[method] = pooled_model(experiences, ctx, clustering, seed, labels, rep_id)
        elif kind is FleetPrior.EXPERIENCES:
            models[method] = experiences_model(ClusterModel.load(model_dir), experiences)
    for method, model in models.items():
        model.save(out / method)
        write_json(record, out / method / FIT_RECORD)
        paths[method] = str(out / method)
    kernel_methods = [m for m in methods if method_spec(m).fleet_prior is FleetPrior.KERNELS]
    if kernel_methods:
        kernels = fleet_kernels(experiences, ctx, clustering, rte_lengthscale_bounds, seed)
        path = kernels.save(out / "fleet_kernels" / "fleet_kernels.json")
        write_json(record, out / "fleet_kernels" / FIT_RECORD)
        paths.update({m: str(path) for m in kernel_methods})
    return paths
