"""What one adaptation method is: :class:`MethodSpec` and the small types it is made of."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cache
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from clusterte.adapt.agents import MixtureAgent
    from clusterte.adapt.context import AdaptationContext, FleetKernels, OraclePrior
    from clusterte.priors import ClusterModel

__all__ = [
    "Builder",
    "FleetPrior",
    "LazyBuilder",
    "MethodInputs",
    "MethodSpec",
    "ModelPart",
    "OracleTable",
    "Row",
]


class Row(StrEnum):
    """The family of the report a method's rows are tested in (:func:`clusterte.report.summarize`).

    ``MAIN``: the main table (the baselines, and the headline fleet method tested against each
    of them); ``VARIANT``: the seed's §5 extensions and other fleet-method variants, drawn after
    the main rows and tested against :data:`clusterte.methods.FAMILY_REFERENCES`;
    ``ATTRIBUTION``: the rows that say what the gain comes from (issue #22), drawn last.
    """

    MAIN = "main"
    VARIANT = "variant"
    ATTRIBUTION = "attribution"


class ModelPart(StrEnum):
    """A part of the fleet's cluster model a method needs (and the config switch that fits it)."""

    FINETUNED = "finetuned"  # clustering.finetune: the fleet-fine-tuned SVD basis
    SUBCLUSTERS = "subclusters"  # clustering.subclusters: the second DP (seed §5)
    CALIBRATION = "calibration"  # fitted with the sub-clusters (clusterte.adapt.calibration)


class FleetPrior(StrEnum):
    """A prior learned from the fleet at evaluation time by an attribution baseline (issue #22)."""

    POOLED = "pooled"  # one cluster holding every experience, no Dirichlet process
    TRUTH = "truth"  # one cluster per hidden situation (evaluation data)
    EXPERIENCES = "experiences"  # the clusters with one singleton sub-cluster per experience
    KERNELS = "kernels"  # kernels only (FleetKernels), prior means unchanged


class OracleTable(StrEnum):
    """The test robot's own outcome table an oracle adapts with."""

    RESET = "reset"  # the repertoire from a reset plus its measured reset-free noise
    RESET_FREE = "reset_free"  # each policy's mean over reset-free chains


class MethodInputs(NamedTuple):
    """What a builder may read besides the context; each is None unless the spec asks for it.

    ``model``: the cluster model (the re-clustering's for a fleet method; the fitted baseline's
    for a :class:`FleetPrior` other than ``KERNELS``); ``oracle``: the test robot's table;
    ``fleet_kernels``: the kernels of a ``KERNELS`` baseline.
    """

    model: ClusterModel | None = None
    oracle: OraclePrior | None = None
    fleet_kernels: FleetKernels | None = None


#: A method's prior builder: the context and its inputs -> the agent (named after the method).
Builder = Callable[["AdaptationContext", str, MethodInputs], "MixtureAgent"]


@cache
def _resolve(module: str, name: str, kwargs: tuple[tuple[str, Any], ...], factory: bool) -> Builder:
    target = getattr(importlib.import_module(module), name)
    return target(**dict(kwargs)) if factory else target


@dataclass(frozen=True)
class LazyBuilder:
    """A builder named by module and attribute, imported on its first call (so that reading
    the registry imports no numerics); ``factory``: the attribute is called with ``kwargs``
    and returns the builder. Resolved once per process and (module, name, kwargs), so the
    ``kwargs`` values must be hashable (bools, numbers, strings, tuples)."""

    module: str
    name: str
    kwargs: tuple[tuple[str, Any], ...] = ()
    factory: bool = False

    def resolve(self) -> Builder:
        """The builder (imported, and made by the factory, once per process)."""
        return _resolve(self.module, self.name, self.kwargs, self.factory)

    def __call__(self, ctx: AdaptationContext, name: str, inputs: MethodInputs) -> MixtureAgent:
        return self.resolve()(ctx, name, inputs)


@dataclass(frozen=True)
class MethodSpec:
    """One adaptation method: its name, what it needs, where it is reported and its builder.

    Parameters
    ----------
    name : str
        The method's name in configs, tables and the field service.
    build : Builder
        ``build(context, name, inputs) -> MixtureAgent``.
    summary : str
        One line for ``clusterte methods`` and the docs.
    fleet_model : bool
        Adapts with the re-clustering's cluster model (a fleet method: may be a fleet wave's
        agent, runs on the left-out test set, is served by the field service on the store's
        model).
    model_parts : frozenset of ModelPart
        The parts of that model it needs; config validation asks for their switches.
    fleet_prior : FleetPrior or None
        A prior fitted on the fleet's experiences at evaluation (attribution baselines).
    oracle : OracleTable or None
        The test robot's own table it adapts with (positive controls).
    row : Row
        The report family its rows are tested in.
    field : bool
        The field service may serve it (a robot in the field has no oracle table and no
        evaluation-time baseline fit).
    fleet_fractions : bool
        Also run at the evaluation's fleet fractions < 1 (the collaboration curve).
    diagnosed : bool
        Its shortfall against the oracle is diagnosed per situation in a robustness study.
    default : bool
        In ``evaluation.methods`` when a config does not name them.
    """

    name: str
    build: Builder
    summary: str
    fleet_model: bool = False
    model_parts: frozenset[ModelPart] = field(default_factory=frozenset)
    fleet_prior: FleetPrior | None = None
    oracle: OracleTable | None = None
    row: Row = Row.MAIN
    field: bool = False
    fleet_fractions: bool = False
    diagnosed: bool = False
    default: bool = False

    def __post_init__(self):
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"method name {self.name!r}: letters, digits and '_' only")
        if sum((self.fleet_model, self.fleet_prior is not None, self.oracle is not None)) > 1:
            raise ValueError(
                f"method {self.name!r}: a fleet model, a fleet-fitted prior and an oracle table "
                "exclude each other"
            )
        if self.model_parts and not self.fleet_model:
            raise ValueError(f"method {self.name!r}: model_parts need fleet_model=True")
        if self.field and (self.oracle is not None or self.fleet_prior is not None):
            raise ValueError(
                f"method {self.name!r}: the field service cannot serve an oracle or an "
                "evaluation-time baseline"
            )

    @property
    def uses_fleet(self) -> bool:
        """Learned anything from the fleet (its model or a fleet-fitted prior)."""
        return self.fleet_model or self.fleet_prior is not None
