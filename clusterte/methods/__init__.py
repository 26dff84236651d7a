"""The adaptation methods an experiment can compare: one registry, one entry per method.

Each method is a :class:`MethodSpec`: its name, what it needs (the fleet's cluster model and
which of its parts, a prior fitted on the fleet at evaluation, the test robot's oracle table),
the report family it is tested in, whether the field service serves it, and its prior builder.
The fleet, the evaluation, the field service, config validation and the reports read the
table; none keeps a list of its own. ``clusterte methods`` prints it.

* :func:`method_spec`, :func:`method_names`, :func:`methods_where`, :func:`specs` -- lookup;
  :func:`model_parts_of` -- the cluster-model parts some methods read.
* :func:`register` -- add a method (in process; ``CLUSTERTE_METHOD_PLUGINS`` names modules that
  register theirs in every process, workers and the field service included).
* :data:`REFERENCE`, :data:`HEADLINE`, :data:`CONTROL`, :data:`INTACT_REFERENCE` -- the roles
  the reports give particular methods; :data:`FAMILY_REFERENCES` -- what a variant or an
  attribution row is tested against.

The built-in methods (:mod:`clusterte.methods._builtin`, report order): ``no_adapt``, ``rte``,
``rte_fleet``, ``aprol``, ``sim_mixture``, ``sim_mixture_fleet``, ``fleet_pooled``,
``fleet_experiences``, ``proposed``, ``proposed_select``, ``proposed_sub``,
``proposed_hybrid``, ``proposed_temper``, ``proposed_cal``, ``proposed_ft``,
``proposed_ft_sub``, ``proposed_truth``, ``oracle``, ``oracle_rf``; each entry's ``summary``
says what it is.
"""

from collections.abc import Iterable

from clusterte.methods import _builtin  # noqa: F401  (registers the built-in methods)
from clusterte.methods._registry import (
    PLUGINS_ENV,
    method_names,
    method_spec,
    methods_where,
    plugin_fingerprint,
    register,
    specs,
    unregister,
)
from clusterte.methods._spec import (
    Builder,
    FleetPrior,
    LazyBuilder,
    MethodInputs,
    MethodSpec,
    ModelPart,
    OracleTable,
    Row,
)

#: The baseline every comparison is made against (and the positive control's).
REFERENCE = "rte"
#: The headline fleet method: tested against every baseline of the main table.
HEADLINE = "proposed_hybrid"
#: The positive control: the test robot's own outcomes as the prior.
CONTROL = "oracle"
#: The method of each test case's intact reference episode.
INTACT_REFERENCE = "no_adapt"
#: What the rows of each later report family are tested against, in order.
FAMILY_REFERENCES: dict[Row, tuple[str, ...]] = {
    Row.VARIANT: (HEADLINE, REFERENCE),
    Row.ATTRIBUTION: (HEADLINE, "proposed", "sim_mixture", REFERENCE),
}

__all__ = [
    "CONTROL",
    "FAMILY_REFERENCES",
    "HEADLINE",
    "INTACT_REFERENCE",
    "PLUGINS_ENV",
    "REFERENCE",
    "Builder",
    "FleetPrior",
    "LazyBuilder",
    "MethodInputs",
    "MethodSpec",
    "ModelPart",
    "OracleTable",
    "Row",
    "default_methods",
    "method_names",
    "method_spec",
    "methods_where",
    "model_parts_of",
    "plugin_fingerprint",
    "register",
    "specs",
    "unregister",
]


def model_parts_of(methods: Iterable[str]) -> frozenset[ModelPart]:
    """The parts of the fleet's cluster model that ``methods`` read (the union of their specs')."""
    return frozenset().union(*(method_spec(m).model_parts for m in methods))


def default_methods() -> tuple[str, ...]:
    """``evaluation.methods`` when a config names none: the built-ins marked ``default``."""
    return methods_where(lambda s: s.default)
