"""Re-clustering: the one routine behind the scheduled re-clustering and the fleet fractions.

It reads nothing and writes nothing: experiences in, a :class:`~clusterte.priors.ClusterModel`
and its Gibbs trace out. Versioning is :class:`clusterte.model_store.ModelStore`'s job.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

from clusterte.adapt.context import AdaptationContext
from clusterte.dp import DPConfig, gibbs_cluster
from clusterte.priors import ClusterModel

if TYPE_CHECKING:
    from clusterte.config import ClusteringConfig


def dp_config(clustering: ClusteringConfig, ctx: AdaptationContext, seed: int) -> DPConfig:
    """The Gibbs sampler's settings from the ``clustering:`` section of a config."""
    q = ctx.features().shape[1]
    return DPConfig(
        sweeps=clustering.sweeps,
        burn_in=clustering.burn_in,
        p0=clustering.p0,
        n0=clustering.n0,
        kernel_kind=clustering.kernel.kind,
        default_kernels=ctx.kernels("cluster", q),
        mle_restarts=clustering.mle_restarts,
        lengthscale_bounds=tuple(clustering.lengthscale_bounds),
        signal_var_bounds=tuple(clustering.signal_var_bounds),
        noise_var_bounds=tuple(clustering.noise_var_bounds),
        mle_max_experiences=clustering.mle_max_experiences,
        coef_prior_scale=clustering.coefficient_prior_scale,
        seed=seed,
    )


def cluster_experiences(
    experiences: Sequence[tuple[str, np.ndarray, np.ndarray]],
    ctx: AdaptationContext,
    clustering: ClusteringConfig,
    seed: int,
    *,
    init: ClusterModel | None = None,
    progress: Callable[[dict], None] | None = None,
    repertoire_id: str | None = None,
    feature_spec: Any = None,
) -> tuple[ClusterModel, list[dict]]:
    """Cluster archived experiences with the Dirichlet-process Gibbs sampler.

    Parameters
    ----------
    experiences : ``[(experience_id, policy_ids (n,), outcomes (n, 3))]`` as
        :meth:`clusterte.archive.ExperienceArchive.experiences` returns them.
    ctx : the adaptation context (policy features, intact outcomes (K, 3), basis (3, r, K),
        simulated outcomes (M, K, 3)).
    clustering : the ``clustering:`` config section.
    seed : the experiment seed.
    init : warm start from a previous model (matched by experience id).

    Returns
    -------
    The model of the best state and one trace record per sweep (see
    :func:`clusterte.dp.gibbs_cluster`).
    """
    return gibbs_cluster(
        experiences,
        ctx.features(),
        ctx.intact,
        ctx.vectors,
        ctx.sim_outcomes_filled(),
        dp_config(clustering, ctx, seed),
        init=init,
        progress=progress,
        repertoire_id=repertoire_id,
        feature_spec=feature_spec,
    )


def robot_of(experience_id: str) -> str:
    """The robot an experience id belongs to (``<robot_id>-ep<wave>``)."""
    return experience_id.rsplit("-ep", 1)[0]


def cluster_scores(
    model: ClusterModel, truth: pd.DataFrame
) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """Score a clustering against the hidden situations (evaluation only, never an input).

    Parameters
    ----------
    model : the cluster model.
    truth : robot_id, situation (the fleet's ground truth).

    Returns
    -------
    assignments : experience_id, cluster, situation.
    contingency : situation x cluster counts.
    scores : ari, nmi, n_clusters, n_situations, merged (cluster -> the situations it holds,
        for clusters holding several).
    """
    labels = model.assignment()
    situation = truth.set_index("robot_id")["situation"]
    df = pd.DataFrame({"experience_id": model.experience_ids, "cluster": labels})
    df["situation"] = [situation.get(robot_of(e), "unknown") for e in model.experience_ids]
    table = pd.crosstab(df["situation"], df["cluster"])
    merges = {
        int(c): sorted(table.index[table[c] > 0].tolist())
        for c in table.columns
        if (table[c] > 0).sum() > 1
    }
    scores = {
        "ari": float(adjusted_rand_score(df["situation"], df["cluster"])),
        "nmi": float(normalized_mutual_info_score(df["situation"], df["cluster"])),
        "n_clusters": int(model.n_clusters),
        "n_situations": int(df["situation"].nunique()),
        "merged": merges,
    }
    return df, table, scores
