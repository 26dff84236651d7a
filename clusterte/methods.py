"""The adaptation methods an experiment can compare, in report order.

- ``no_adapt``: the intact simulated outcomes, never updated.
- ``rte``: RTE, one GP per outcome dim on the 2-D intact descriptor, intact prior mean.
- ``aprol``: APROL-style selection of the best simulated condition as the prior.
- ``sim_mixture``: a mixture over the simulated conditions (no fleet data).
- ``proposed``: the mixture over the fleet's cluster priors (seed eqs. 25-28).
- ``proposed_sub``: clusters x sub-clusters, each sub-cluster's prior conditioned on its pooled
  fleet observations (a second DP, seed §5; ``clustering.subclusters``).
- ``proposed_ft``: ``proposed`` on the model clustered with the SVD basis fine-tuned on fleet
  outcomes (seed §5; ``clustering.finetune``).
- ``proposed_ft_sub``: both.
- ``oracle``: the test condition's own outcomes (from a reset) as the prior (a positive control).
- ``oracle_rf``: each policy's mean reset-free outcome in the test condition (a positive control).
"""

from __future__ import annotations

from typing import Literal, get_args

#: Methods that adapt with the fleet's cluster model.
FleetMethod = Literal["proposed", "proposed_sub", "proposed_ft", "proposed_ft_sub"]
Method = Literal["no_adapt", "rte", "aprol", "sim_mixture", FleetMethod, "oracle", "oracle_rf"]
#: Every method, in report order (the one list: ``Method`` is its type).
METHODS: tuple[str, ...] = get_args(Method)
FLEET_METHODS: tuple[str, ...] = get_args(FleetMethod)
#: ``proposed`` built on the seed's §5 extensions: method -> (fine-tuned basis, sub-clusters).
VARIANTS = {
    "proposed_sub": (False, True),
    "proposed_ft": (True, False),
    "proposed_ft_sub": (True, True),
}
#: Methods whose prior is the test condition's own outcomes.
ORACLES = ("oracle", "oracle_rf")
