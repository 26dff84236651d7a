"""The adaptation methods an experiment can compare, in report order.

- ``no_adapt``: the intact simulated outcomes, never updated.
- ``rte``: RTE, one GP per outcome dim on the 2-D intact descriptor, intact prior mean.
- ``aprol``: APROL-style selection of the best simulated condition as the prior.
- ``sim_mixture``: a mixture over the simulated conditions (no fleet data).
- ``proposed``: the mixture over the fleet's cluster priors (seed eqs. 25-28).
- ``proposed_sub``: clusters x sub-clusters, each sub-cluster's prior conditioned on its pooled
  fleet observations (a second DP, seed §5; ``clustering.subclusters``).
- ``proposed_hybrid``: ``proposed_sub`` whose fallback (the prior mass ``w0`` of a situation no
  cluster explains) is ``sim_mixture``'s components instead of the intact prior alone: where the
  fleet is thin or a cluster merges situations, the simulated conditions stay available
  (issue #23).
- ``proposed_tau``: ``proposed_sub`` whose pooled means carry the between-robot variance
  ``tau^2`` the fleet shows (``noise / count + tau^2``, a moment estimate): robots of one
  sub-cluster are not one robot (issue #30).
- ``proposed_cal``: ``proposed_sub`` that earns its confidence (issue #30): ``tau^2``'s scale
  and a temper of the evidence chosen by leave-one-experience-out replay on the fleet's own
  experiences (:mod:`clusterte.adapt.calibration`), and CRP weights: cluster ``c`` gets
  ``N_c / (N + alpha)``, a situation the fleet has not met ``alpha / (N + alpha)`` (the DP's
  own new-cluster mass, not a fixed ``w0``), shared by the simulated library's components.
- ``proposed_ft``: ``proposed`` on the model clustered with the SVD basis fine-tuned on fleet
  outcomes (seed §5; ``clustering.finetune``).
- ``proposed_ft_sub``: both.
- ``rte_fleet``, ``sim_mixture_fleet``: ``rte`` and ``sim_mixture`` with their kernels'
  length scales, signal variance and noise learned by marginal likelihood on every fleet
  experience (prior means unchanged): is the gain the prior means or the hyperparameters?
- ``fleet_pooled``: one prior fitted to all fleet experiences exactly as one cluster is, no
  Dirichlet process: does clustering matter?
- ``fleet_experiences``: a mixture over every fleet experience's own posterior (its cluster's
  prior conditioned on that robot's observations), weighted by likelihood: do sub-clusters beat
  using each experience on its own?
- ``proposed_select``: ``proposed`` with hard selection of the most probable component
  (APROL's and FAMLE's rule) instead of the mixture.
- ``proposed_truth``: the cluster model fitted on the hidden situations' labels (evaluation
  data, used by no other method): the ceiling of what clustering can give.
- ``oracle``: the test condition's own outcomes (from a reset) as the prior (a positive control).
- ``oracle_rf``: each policy's mean reset-free outcome in the test condition (a positive control).
"""

from __future__ import annotations

from typing import Literal, get_args

#: Methods that adapt with the fleet's cluster model.
FleetMethod = Literal[
    "proposed",
    "proposed_select",
    "proposed_sub",
    "proposed_hybrid",
    "proposed_temper",
    "proposed_cal",
    "proposed_ft",
    "proposed_ft_sub",
]
#: Attribution baselines with a prior of their own learned from the fleet (issue #22).
FleetBaseline = Literal[
    "rte_fleet", "sim_mixture_fleet", "fleet_pooled", "fleet_experiences", "proposed_truth"
]
Method = Literal[
    "no_adapt",
    "rte",
    "rte_fleet",
    "aprol",
    "sim_mixture",
    "sim_mixture_fleet",
    "fleet_pooled",
    "fleet_experiences",
    FleetMethod,
    "proposed_truth",
    "oracle",
    "oracle_rf",
]
#: Every method, in report order (the one list: ``Method`` is its type).
METHODS: tuple[str, ...] = get_args(Method)
FLEET_METHODS: tuple[str, ...] = get_args(FleetMethod)
FLEET_BASELINES: tuple[str, ...] = get_args(FleetBaseline)
#: ``proposed`` built on the seed's §5 extensions: method -> (fine-tuned basis, sub-clusters).
VARIANTS = {
    "proposed_sub": (False, True),
    "proposed_hybrid": (False, True),
    "proposed_temper": (False, True),
    "proposed_cal": (False, True),
    "proposed_ft": (True, False),
    "proposed_ft_sub": (True, True),
}
#: Fleet methods whose fallback is the simulated mixture, not the intact prior alone.
SIM_FALLBACK = ("proposed_hybrid", "proposed_cal")
#: Fleet methods calibrated on the fleet's experiences (``ClusterModel.calibration``): a
#: between-robot variance and a tempered evidence ...
TEMPERED = ("proposed_temper", "proposed_cal")
#: ... and of those, the ones with the DP's new-situation mass on the simulated library.
CALIBRATED = ("proposed_cal",)
#: The rows that say what the gain comes from (issue #22), each tested against
#: ``clusterte.report.ATTRIBUTION_REFERENCES``.
ATTRIBUTION = (*FLEET_BASELINES, "proposed_select")
#: Fleet baselines whose fleet-learned part is only kernels (``FleetKernels``), not a model.
KERNEL_BASELINES = ("rte_fleet", "sim_mixture_fleet")
#: The test set of seen cases whose fleet methods adapt with a cluster model fitted without
#: their situation's experiences (issue #22).
LEFT_OUT = "left_out"
#: Methods whose prior is the test condition's own outcomes.
ORACLES = ("oracle", "oracle_rf")
