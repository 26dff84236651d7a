"""The built-in methods' prior builders (their entries: :mod:`clusterte.methods._builtin`).

A builder gets the :class:`~clusterte.adapt.context.AdaptationContext`, the method's name and
its :class:`MethodInputs` and returns the agent; it raises ``ValueError`` saying what to
enable when an input it needs is missing. Factories (``intact_prior``, ``simulated_library``,
``cluster_mixture``) return a builder for their keyword arguments.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from clusterte.adapt.agents import (
    MixtureAgent,
    condition_components,
    experience_components,
    proposed_components,
    single_prior_agent,
    subcluster_components,
    with_sim_fallback,
)
from clusterte.adapt.calibration import MixtureCalibration
from clusterte.methods._spec import Builder, MethodInputs
from clusterte.priors import ClusterModel

if TYPE_CHECKING:
    from clusterte.adapt.context import AdaptationContext

__all__ = [
    "build_calibrated",
    "build_fleet_baseline",
    "build_fleet_experiences",
    "build_oracle",
    "build_rte_fleet",
    "build_sim_mixture_fleet",
    "cluster_mixture",
    "intact_prior",
    "simulated_library",
]

_EMPTY = ClusterModel(clusters=[], rank=0)


def intact_prior(learn: bool = True) -> Builder:
    """RTE's prior (``learn=False``: never updated): the intact outcome on the descriptor."""

    def build(ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
        kernels = ctx.rte_kernels(ctx.intact_noise)
        return single_prior_agent(name, ctx.intact, kernels, ctx.descriptor(), learn=learn)

    return build


def build_rte_fleet(ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
    """RTE's prior with the kernels learned from the fleet."""
    if inputs.fleet_kernels is None:
        raise ValueError(f"{name} needs the kernels learned from the fleet")
    return single_prior_agent(name, ctx.intact, inputs.fleet_kernels.rte, ctx.descriptor())


def simulated_library(select: str = "mixture") -> Builder:
    """The intact prior and every simulated condition's, mixed (``"argmax"``: APROL's rule)."""

    def build(ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
        feats = ctx.features()
        return MixtureAgent(name, ctx.simulated_components(feats.shape[1]), feats, select=select)

    return build


def build_sim_mixture_fleet(
    ctx: AdaptationContext, name: str, inputs: MethodInputs
) -> MixtureAgent:
    """``sim_mixture``'s priors with the kernels learned from the fleet."""
    if inputs.fleet_kernels is None:
        raise ValueError(f"{name} needs the kernels learned from the fleet")
    comps = condition_components(ctx.intact, ctx.sim_outcomes_filled(), inputs.fleet_kernels.sim)
    return MixtureAgent(name, comps, ctx.features())


def build_oracle(ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
    """The test robot's own outcomes as the prior, on proposed's GP inputs with the configured
    cluster kernel (not the hyperparameters proposed's clusters learn from the fleet)."""
    if inputs.oracle is None:
        raise ValueError(f"{name} needs the test condition's outcomes")
    feats = ctx.features()
    kernels = ctx.cluster_kernels(feats.shape[1], inputs.oracle.noise_var)
    return single_prior_agent(name, ctx.filled(inputs.oracle.outcomes), kernels, feats)


def _fitted_model(name: str, inputs: MethodInputs) -> ClusterModel:
    if inputs.model is None or inputs.model.n_clusters == 0:
        raise ValueError(f"{name} needs its fleet model (fitted at evaluation)")
    return inputs.model


def _fleet_fitted(
    ctx: AdaptationContext, name: str, inputs: MethodInputs, components, weighting: str
):
    """A fleet-fitted model's components (``components(means, kernels, model.<weighting>,
    intact, intact_kernels, w0)``) as a mixture."""
    model = _fitted_model(name, inputs)
    feats = ctx.features()
    comps = components(
        *ctx.cluster_priors(model),
        getattr(model, weighting),
        ctx.intact,
        ctx.cluster_kernels(feats.shape[1], ctx.intact_noise),
        ctx.intact_prior_weight,
    )
    return MixtureAgent(name, comps, feats)


def build_fleet_baseline(ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
    """A fleet-fitted cluster model (pooled, or on the hidden labels) mixed as ``proposed``."""
    return _fleet_fitted(ctx, name, inputs, proposed_components, "weights")


def build_fleet_experiences(
    ctx: AdaptationContext, name: str, inputs: MethodInputs
) -> MixtureAgent:
    """Every fleet experience's own posterior, weighted by likelihood."""
    return _fleet_fitted(ctx, name, inputs, experience_components, "subclusters")


def _calibration(name: str, model: ClusterModel) -> MixtureCalibration:
    if model.calibration is None:
        raise ValueError(
            f"{name} needs a calibrated model: enable clustering.subclusters and its "
            "calibration, and re-cluster (the calibration is fitted with the sub-clusters)"
        )
    return MixtureCalibration.from_json(model.calibration)


def cluster_mixture(
    *,
    finetuned: bool = False,
    subclusters: bool = False,
    sim_fallback: bool = False,
    tempered: bool = False,
    select: str = "mixture",
) -> Builder:
    """The fleet's cluster model as a mixture (seed eqs. 25-28) and its §5 / issue #23 / #30
    variants: on the fine-tuned basis, clusters x sub-clusters, the simulated library as the
    fallback of the mass ``w0``, the calibrated between-robot variance and temper."""

    def build(ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
        model = inputs.model
        if finetuned:
            if model is None or model.finetuned is None:
                raise ValueError(
                    f"{name} needs a model with a fine-tuned basis: enable "
                    "clustering.finetune and re-cluster"
                )
            model = model.finetuned
        feats = ctx.features()
        q = feats.shape[1]
        intact_k = ctx.cluster_kernels(q, ctx.intact_noise)
        if model is None or model.n_clusters == 0:
            comps = proposed_components(
                np.zeros((0, ctx.K, 3)), [], np.zeros(0), ctx.intact, intact_k, 1.0
            )
            if sim_fallback:
                comps = with_sim_fallback([], ctx.simulated_components(q), 1.0)
            return MixtureAgent(name, comps, feats)
        args = (*ctx.cluster_priors(model), model.weights)
        cal = None
        if not subclusters:
            comps = proposed_components(*args, ctx.intact, intact_k, ctx.intact_prior_weight)
            if select != "mixture":
                return MixtureAgent(name, comps, feats, select=select)
        elif model.subcluster_alpha is None:
            raise ValueError(
                f"{name} needs a model with sub-clusters: enable clustering.subclusters "
                "and re-cluster"
            )
        else:
            cal = _calibration(name, model) if tempered else None
            comps = subcluster_components(
                *args,
                model.subclusters,
                model.subcluster_alpha,
                ctx.intact,
                intact_k,
                ctx.intact_prior_weight,
                0.0 if cal is None else cal.tau_scale,
            )
        if sim_fallback:
            comps = with_sim_fallback(comps, ctx.simulated_components(q), ctx.intact_prior_weight)
        if cal is not None:
            return MixtureAgent(name, comps, feats, temper=cal.temper)
        return MixtureAgent(name, comps, feats)

    return build


def build_calibrated(ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
    """``proposed_sub`` with the calibration and the CRP's new-situation mass on the simulated
    library (:meth:`~clusterte.adapt.context.AdaptationContext.calibrated_components`)."""
    model = inputs.model
    feats = ctx.features()
    if model is None or model.n_clusters == 0:
        return MixtureAgent(name, ctx.calibrated_components(_EMPTY, 0.0), feats)
    cal = _calibration(name, model)
    comps = ctx.calibrated_components(model, cal.tau_scale)
    return MixtureAgent(name, comps, feats, temper=cal.temper)
