"""Re-clustering: the one routine behind the scheduled re-clustering and the fleet fractions.

It reads nothing and writes nothing: experiences in, a :class:`~clusterte.priors.ClusterModel`
and its Gibbs trace out. Versioning is :class:`clusterte.model_store.ModelStore`'s job.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

from clusterte.adapt.calibration import calibrate
from clusterte.adapt.context import AdaptationContext, FleetKernels
from clusterte.basis_finetune import TooFewExperiences, finetune_basis
from clusterte.dp import (
    DPConfig,
    SubclusterConfig,
    fit_partition,
    fit_subclusters,
    gibbs_cluster,
)
from clusterte.gp import default_bounds
from clusterte.methods._spec import ModelPart
from clusterte.priors import (
    ClusterModel,
    PooledData,
    Subcluster,
    as_experiences,
    fit_shared_kernels,
)
from clusterte.seeding import experience_key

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
        default_kernels=ctx.cluster_kernels(q),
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
    vectors: np.ndarray | None = None,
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
    vectors : array of shape (3, r, K), optional
        A basis other than the context's (e.g. fine-tuned); recorded in the model.

    Returns
    -------
    The model of the best state and one trace record per sweep (see
    :func:`clusterte.dp.gibbs_cluster`).
    """
    model, trace = gibbs_cluster(
        experiences,
        ctx.features(),
        ctx.intact,
        ctx.vectors if vectors is None else vectors,
        ctx.sim_outcomes_filled(),
        dp_config(clustering, ctx, seed),
        init=init,
        progress=progress,
        repertoire_id=repertoire_id,
        feature_spec=feature_spec,
    )
    if vectors is not None:
        model.vectors = np.asarray(vectors, dtype=float)
    return model, trace


def robot_seed_keys(records: pd.DataFrame) -> dict[str, int]:
    """Each archived experience's seed key, from its robot and its ordinal (never its id).

    Parameters
    ----------
    records : experience_id, robot_id, ordinal, as
        :meth:`clusterte.archive.ExperienceArchive.records` returns them.
    """
    return {
        str(e): experience_key(str(r), int(o))
        for e, r, o in zip(
            records["experience_id"], records["robot_id"], records["ordinal"], strict=True
        )
    }


def robot_order(
    experiences: Sequence[tuple[str, np.ndarray, np.ndarray]], records: pd.DataFrame
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``experiences`` sorted by (robot id, ordinal): the Gibbs sampler's order follows robots,
    not experience ids (for fleet robots, whose id starts with the robot's, this is id order)."""
    rank = {
        e: (r, int(o))
        for e, r, o in zip(
            records["experience_id"], records["robot_id"], records["ordinal"], strict=True
        )
    }
    return sorted(experiences, key=lambda x: rank[x[0]])


def add_subclusters(
    model: ClusterModel,
    experiences: Sequence[tuple[str, np.ndarray, np.ndarray]],
    ctx: AdaptationContext,
    clustering: ClusteringConfig,
    seed: int,
    seed_keys: Mapping[str, int] | None = None,
) -> ClusterModel:
    """``model`` with the second DP's sub-clusters (``clustering.subclusters``; in place)."""
    sc = clustering.subclusters
    config = SubclusterConfig(alpha=sc.alpha, sweeps=sc.sweeps, max_pooled=sc.max_pooled, seed=seed)
    vectors = ctx.vectors if model.vectors is None else model.vectors
    model.subclusters = fit_subclusters(
        model, experiences, ctx.features(), ctx.intact, vectors, config, seed_keys=seed_keys
    )
    model.subcluster_alpha = sc.alpha
    return model


def extend_model(
    model: ClusterModel,
    experiences: Sequence[tuple[str, np.ndarray, np.ndarray]],
    ctx: AdaptationContext,
    clustering: ClusteringConfig,
    seed: int,
    *,
    init: ClusterModel | None = None,
    progress: Callable[[dict], None] | None = None,
    seed_keys: Mapping[str, int] | None = None,
    parts: Collection[ModelPart] | None = None,
) -> ClusterModel:
    """The seed's §5 extensions that ``clustering`` enables, added to ``model`` (in place);
    ``parts`` (e.g. :func:`clusterte.methods.model_parts_of` the methods that will read the
    model): only those of them (None: all).

    ``clustering.finetune``: the basis fine-tuned on the experiences
    (:func:`clusterte.basis_finetune.finetune_basis`), the experiences clustered again on it
    (warm-started from ``init.finetuned``) into ``model.finetuned`` (its ``vectors`` and
    ``basis_fit`` say how; with fewer than 4 usable experiences the SVD basis is kept).
    ``clustering.subclusters``: sub-clusters of ``model`` (and of
    ``model.finetuned``), and, with ``subclusters.calibration``, ``model.calibration`` for
    ``proposed_temper`` and ``proposed_cal`` (:func:`clusterte.adapt.calibration.calibrate`, on
    these experiences only). ``seed_keys`` (:func:`robot_seed_keys`) seed every order and split
    per experience; without them the experience ids do.
    """
    wanted = set(ModelPart) if parts is None else set(parts)
    if clustering.finetune.enabled and ModelPart.FINETUNED in wanted:
        ft = clustering.finetune
        try:
            fit = finetune_basis(
                ctx.intact,
                ctx.vectors,
                experiences,
                penalties=ft.penalties,
                holdout_fraction=ft.holdout_fraction,
                iterations=ft.iterations,
                seed=seed,
                seed_keys=seed_keys,
            )
            vectors, basis_fit = fit.vectors, fit.to_json()
        except TooFewExperiences as exc:  # a young archive: keep the SVD basis for now
            vectors, basis_fit = (
                ctx.vectors,
                {"penalty": None, "svd_kept": True, "reason": str(exc)},
            )
        finetuned, _ = cluster_experiences(
            experiences,
            ctx,
            clustering,
            seed,
            init=init.finetuned if init is not None else None,
            progress=progress,
            repertoire_id=model.repertoire_id,
            feature_spec=model.feature_spec,
            vectors=vectors,
        )
        finetuned.basis_fit = basis_fit
        model.finetuned = finetuned
    if clustering.subclusters.enabled and wanted & {ModelPart.SUBCLUSTERS, ModelPart.CALIBRATION}:
        add_subclusters(model, experiences, ctx, clustering, seed, seed_keys)
        if model.finetuned is not None:
            add_subclusters(model.finetuned, experiences, ctx, clustering, seed, seed_keys)
    sub = clustering.subclusters
    if sub.enabled and sub.calibration and ModelPart.CALIBRATION in wanted:
        model.calibration = calibrate(
            model, experiences, ctx.calibrated_components, ctx.features(), seed=seed
        ).to_json()
    return model


def pooled_model(
    experiences: Sequence[tuple[str, np.ndarray, np.ndarray]],
    ctx: AdaptationContext,
    clustering: ClusteringConfig,
    seed: int,
    labels: np.ndarray | None = None,
    repertoire_id: str | None = None,
) -> ClusterModel:
    """Cluster priors for a fixed partition of ``experiences`` (no Dirichlet process), fitted
    exactly as the DP's clusters are (parametric mean on the basis, coefficient prior, kernel
    and noise MLE, ``clustering.sweeps`` refits): with ``labels`` None one prior for the whole
    fleet (``fleet_pooled``); with the hidden situations' labels ``proposed_truth``."""
    labels = np.zeros(len(experiences), dtype=np.int64) if labels is None else labels
    return fit_partition(
        experiences,
        labels,
        ctx.features(),
        ctx.intact,
        ctx.vectors,
        ctx.sim_outcomes_filled(),
        dp_config(clustering, ctx, seed),
        repertoire_id=repertoire_id,
        feature_spec={"kind": ctx.features_kind},
    )


def experiences_model(
    model: ClusterModel, experiences: Sequence[tuple[str, np.ndarray, np.ndarray]]
) -> ClusterModel:
    """``model`` with one singleton sub-cluster per experience (``fleet_experiences``): each
    experience's own observations, under its cluster's prior (CRP weights with alpha = 1)."""
    out = copy.deepcopy(model)
    by_id = {e.id: e for e in as_experiences(experiences)}
    subs = []
    for c, cluster in enumerate(model.clusters):
        members = [m for m in cluster.members if m in by_id]
        subs += [
            Subcluster(
                c, (m,), (m,), PooledData.from_experiences([by_id[m]]), 1.0 / (len(members) + 1)
            )
            for m in members
        ]
    out.subclusters, out.subcluster_alpha, out.finetuned = subs, 1.0, None
    return out


def fleet_kernels(
    experiences: Sequence[tuple[str, np.ndarray, np.ndarray]],
    ctx: AdaptationContext,
    clustering: ClusteringConfig,
    rte_lengthscale_bounds: tuple[float, float],
    seed: int,
) -> FleetKernels:
    """The kernels of ``rte_fleet`` and ``sim_mixture_fleet``: their configured kernels'
    hyperparameters refitted by marginal likelihood on every fleet experience, the prior means
    unchanged (RTE's intact outcome on the 2-D descriptor; the intact and simulated
    conditions' outcomes on the cluster features, each experience's residuals from the one that
    explains it best). Signal and noise bounds are the clustering's."""
    signal, noise = clustering.signal_var_bounds, clustering.noise_var_bounds
    desc, feats = ctx.descriptor(), ctx.features()
    rte = fit_shared_kernels(
        experiences,
        desc,
        ctx.intact[None],
        ctx.rte_kernels(ctx.intact_noise, desc.shape[1]),
        default_bounds(desc.shape[1], tuple(rte_lengthscale_bounds), signal, noise),
        n_restarts=clustering.mle_restarts,
        seed=seed,
    )
    sim = fit_shared_kernels(
        experiences,
        feats,
        np.concatenate([ctx.intact[None], ctx.sim_outcomes_filled()]),
        ctx.cluster_kernels(feats.shape[1], ctx.intact_noise),
        default_bounds(feats.shape[1], tuple(clustering.lengthscale_bounds), signal, noise),
        n_restarts=clustering.mle_restarts,
        seed=seed,
    )
    return FleetKernels(rte.kernels, sim.kernels)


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


def subcluster_table(model: ClusterModel, truth: pd.DataFrame) -> pd.DataFrame:
    """Members of each sub-cluster per hidden situation (evaluation only).

    Returns
    -------
    DataFrame with columns cluster, subcluster (index within its cluster), situation, n,
    pooled (members its posterior conditions on).
    """
    situation = truth.set_index("robot_id")["situation"]
    rows, index = [], {}
    for sub in model.subclusters:
        j = index[sub.cluster] = index.get(sub.cluster, -1) + 1
        labels = pd.Series([situation.get(robot_of(e), "unknown") for e in sub.members])
        for name, n in labels.value_counts().sort_index().items():
            rows.append(
                {
                    "cluster": sub.cluster,
                    "subcluster": j,
                    "situation": str(name),
                    "n": int(n),
                    "pooled": len(sub.pooled_members),
                }
            )
    return pd.DataFrame(rows, columns=["cluster", "subcluster", "situation", "n", "pooled"])


def subcluster_purity(model: ClusterModel, truth: pd.DataFrame) -> float:
    """Fraction of experiences whose sub-cluster's most common hidden situation is their own
    (evaluation only; NaN without sub-clusters).

    Parameters
    ----------
    model : the cluster model.
    truth : robot_id, situation (the fleet's ground truth).
    """
    situation = truth.set_index("robot_id")["situation"]
    total = agree = 0
    for sub in model.subclusters:
        labels = pd.Series([situation.get(robot_of(e), "unknown") for e in sub.members])
        total += len(labels)
        agree += int(labels.value_counts().iloc[0]) if len(labels) else 0
    return agree / total if total else float("nan")
