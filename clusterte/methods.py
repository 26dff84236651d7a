"""The adaptation methods an experiment can compare, in report order.

- ``no_adapt``: the intact simulated outcomes, never updated.
- ``rte``: RTE, one GP per outcome dim on the 2-D intact descriptor, intact prior mean.
- ``aprol``: APROL-style selection of the best simulated condition as the prior.
- ``sim_mixture``: a mixture over the simulated conditions (no fleet data).
- ``proposed``: the mixture over the fleet's cluster priors (seed eqs. 25-28).
- ``oracle``: the test condition's own outcomes (from a reset) as the prior (a positive control).
- ``oracle_rf``: each policy's mean reset-free outcome in the test condition (a positive control).
"""

from __future__ import annotations

from typing import Literal

METHODS = ("no_adapt", "rte", "aprol", "sim_mixture", "proposed", "oracle", "oracle_rf")
Method = Literal["no_adapt", "rte", "aprol", "sim_mixture", "proposed", "oracle", "oracle_rf"]
#: Methods whose prior is the test condition's own outcomes.
ORACLES = ("oracle", "oracle_rf")
