"""The built-in methods, one :class:`MethodSpec` entry each, in report order.

Adding a method is one entry in :data:`BUILTIN` and, unless an existing builder serves it, one
builder in :mod:`clusterte.methods._builders` (README, "Adding a method"). The entries name
their builders (:func:`lazy`, :func:`made`), so reading the table (config validation, the field service's
front, the CLI) imports no numerics.
"""

from __future__ import annotations

from clusterte.methods._registry import register
from clusterte.methods._spec import FleetPrior, LazyBuilder, MethodSpec, ModelPart, OracleTable, Row

__all__ = ["BUILTIN", "lazy", "made"]

# Imported by name on a builder's first call; listed so that every stage key that reads this
# table hashes the builders' code too (tasks.caching reads ``__lazy_imports__`` as imports).
__lazy_imports__ = ("clusterte.methods._builders",)
_BUILDERS = __lazy_imports__[0]


def lazy(name: str) -> LazyBuilder:
    """The builder ``name`` of :mod:`clusterte.methods._builders`."""
    return LazyBuilder(_BUILDERS, name)


def made(factory: str, **kwargs) -> LazyBuilder:
    """The builder that ``factory(**kwargs)`` of :mod:`clusterte.methods._builders` returns."""
    return LazyBuilder(_BUILDERS, factory, tuple(sorted(kwargs.items())), factory=True)


_SUB = frozenset({ModelPart.SUBCLUSTERS})
_CAL = frozenset({ModelPart.SUBCLUSTERS, ModelPart.CALIBRATION})

#: Every built-in method, in report order.
BUILTIN = (
    MethodSpec(
        "no_adapt",
        made("intact_prior", learn=False),
        "the intact simulated outcomes, never updated (the intact reference episode)",
        default=True,
    ),
    MethodSpec(
        "rte",
        made("intact_prior"),
        "RTE: one GP per outcome dim on the 2-D intact descriptor, intact prior mean",
        field=True,
        default=True,
    ),
    MethodSpec(
        "rte_fleet",
        lazy("build_rte_fleet"),
        "rte with its kernels learned by marginal likelihood on every fleet experience",
        fleet_prior=FleetPrior.KERNELS,
        row=Row.ATTRIBUTION,
    ),
    MethodSpec(
        "aprol",
        made("simulated_library", select="argmax"),
        "APROL-style selection of the best simulated condition as the prior",
        field=True,
        default=True,
    ),
    MethodSpec(
        "sim_mixture",
        made("simulated_library"),
        "a mixture over the simulated conditions (no fleet data)",
        field=True,
        default=True,
    ),
    MethodSpec(
        "sim_mixture_fleet",
        lazy("build_sim_mixture_fleet"),
        "sim_mixture with its kernels learned on every fleet experience",
        fleet_prior=FleetPrior.KERNELS,
        row=Row.ATTRIBUTION,
    ),
    MethodSpec(
        "fleet_pooled",
        lazy("build_fleet_baseline"),
        "one prior fitted to all fleet experiences as one cluster is, no Dirichlet process",
        fleet_prior=FleetPrior.POOLED,
        row=Row.ATTRIBUTION,
        diagnosed=True,
    ),
    MethodSpec(
        "fleet_experiences",
        lazy("build_fleet_experiences"),
        "a mixture over every fleet experience's own posterior, weighted by likelihood",
        fleet_prior=FleetPrior.EXPERIENCES,
        row=Row.ATTRIBUTION,
    ),
    MethodSpec(
        "proposed",
        made("cluster_mixture"),
        "the mixture over the fleet's cluster priors (seed eqs. 25-28)",
        fleet_model=True,
        row=Row.VARIANT,
        field=True,
        diagnosed=True,
    ),
    MethodSpec(
        "proposed_select",
        made("cluster_mixture", select="argmax"),
        "proposed with hard selection of the most probable component (APROL's, FAMLE's rule)",
        fleet_model=True,
        row=Row.ATTRIBUTION,
        field=True,
    ),
    MethodSpec(
        "proposed_sub",
        made("cluster_mixture", subclusters=True),
        "clusters x sub-clusters, each sub-cluster's prior conditioned on its pooled fleet "
        "observations (seed §5)",
        fleet_model=True,
        model_parts=_SUB,
        row=Row.VARIANT,
        field=True,
        diagnosed=True,
    ),
    MethodSpec(
        "proposed_hybrid",
        made("cluster_mixture", subclusters=True, sim_fallback=True),
        "proposed_sub whose fallback mass w0 goes to sim_mixture's components (issues #23, #30)",
        fleet_model=True,
        model_parts=_SUB,
        field=True,
        fleet_fractions=True,
        diagnosed=True,
        default=True,
    ),
    MethodSpec(
        "proposed_temper",
        made("cluster_mixture", subclusters=True, tempered=True),
        "proposed_sub with the calibrated between-robot variance and tempered evidence (#30)",
        fleet_model=True,
        model_parts=_CAL,
        row=Row.VARIANT,
        field=True,
    ),
    MethodSpec(
        "proposed_cal",
        lazy("build_calibrated"),
        "proposed_temper with CRP weights and the new-situation mass alpha / (N + alpha) on "
        "the simulated library (#30)",
        fleet_model=True,
        model_parts=_CAL,
        row=Row.VARIANT,
        field=True,
        diagnosed=True,
    ),
    MethodSpec(
        "proposed_ft",
        made("cluster_mixture", finetuned=True),
        "proposed on the model clustered with the basis fine-tuned on fleet outcomes (§5)",
        fleet_model=True,
        model_parts=frozenset({ModelPart.FINETUNED}),
        row=Row.VARIANT,
        field=True,
    ),
    MethodSpec(
        "proposed_ft_sub",
        made("cluster_mixture", finetuned=True, subclusters=True),
        "proposed_ft with sub-clusters",
        fleet_model=True,
        model_parts=frozenset({ModelPart.FINETUNED, ModelPart.SUBCLUSTERS}),
        row=Row.VARIANT,
        field=True,
    ),
    MethodSpec(
        "proposed_truth",
        lazy("build_fleet_baseline"),
        "the cluster model fitted on the hidden situations' labels (the clustering ceiling)",
        fleet_prior=FleetPrior.TRUTH,
        row=Row.ATTRIBUTION,
    ),
    MethodSpec(
        "oracle",
        lazy("build_oracle"),
        "the test condition's own outcomes from a reset as the prior (a positive control)",
        oracle=OracleTable.RESET,
        default=True,
    ),
    MethodSpec(
        "oracle_rf",
        lazy("build_oracle"),
        "each policy's mean reset-free outcome in the test condition (a positive control)",
        oracle=OracleTable.RESET_FREE,
        default=True,
    ),
)

for _spec in BUILTIN:
    register(_spec, _builtin=True)
