"""Dirichlet-process clustering of adaptation experiences by Gibbs sampling (seed §2.4, §3.3).

Each experience ``e`` (policies ``p_e``, outcomes ``y_e`` (n_e, 3)) belongs to one cluster
``z_e``. The prior over partitions is the Chinese restaurant process (seed eqs. 13-14)::

    p(z_e = c | z_-e) ∝ N_-e,c        p(z_e = new | z_-e) ∝ alpha

and the likelihood of an experience under cluster ``c`` is its GP log marginal under the
cluster's prior mean (:mod:`clusterte.priors`) and kernel, summed over the 3 output
dimensions (experiences are independent blocks sharing the cluster kernel).

Rules implemented by :func:`gibbs_cluster`:

* **New-cluster likelihood**: the experience's GP log marginal under the best-matching
  condition among the intact outcome (condition 0) and the ``M`` simulated conditions, each
  represented in the basis (:func:`clusterte.priors.condition_coefficients`), with the
  default kernels (seed §3.4). By default (``new_cluster_likelihood="marginal"``) the new
  cluster's coefficients are integrated over their Gaussian prior centred on that
  condition, ``N(r_e; Phi_e a_m, K_e + Phi_e Lambda Phi_e^T)`` -- the DP predictive of an
  empty table whose base measure is centred on condition ``m``; the condition maximising
  it is the new cluster's ``source``. With the plug-in rule (``"plugin"``, the condition's
  prior mean as is) a sub-population that no simulated condition matches can only leave a
  wrongly merged cluster by beating the raw simulated prior; the sampler then stays stuck
  in merged states whose per-experience GPs absorb the mismatch (synthetic recovery, 12
  problems: plug-in 8/12 exact, marginal 12/12). A newly opened cluster's coefficient prior
  is centred on its source's coefficients.
* **Moves**: one sweep visits every experience in a random order, removes it from its
  cluster (refitting that cluster's coefficients by subtracting the experience's cached
  statistics; an emptied cluster disappears), scores it under every remaining cluster (with
  the coefficients fitted without it) and under a new cluster, samples ``z_e`` from eq. 22,
  and refits the receiving cluster's coefficients (an add). Kernels stay fixed during the
  moves, so the per-(experience, cluster) statistics are computed once per sweep (batched
  Cholesky factors and triangular solves over experiences of equal length).
* **Split / merge search** (``split_merge=True``): single-site moves cannot separate two
  similar situations once merged (each member alone prefers the merged cluster, whose GP
  absorbs the difference, although the split state is hundreds of nats better). After the
  moves, every cluster gets one split proposal (plug-in 2-means seeded at its worst-fit
  member, same kernels) and then pairs are merged greedily (under the larger cluster's
  kernels); a proposal is accepted iff it raises the collapsed posterior
  ``log CRP + sum_c log p(Y_c | kernels_c)``, the coefficients integrated over their prior
  (the Occam factor that keeps homogeneous clusters whole). This is a deterministic search
  step, not a Metropolis-Hastings move.
* **End of sweep**: each cluster's source becomes the condition that best explains its
  pooled members; coefficients are refitted; each kernel (per dimension) is refitted by
  warm-started L-BFGS-B MLE (:func:`clusterte.gp.fit_kernel`) on the members' residual
  blocks ``y_e - mu_c(p_e)``; statistics and coefficients are recomputed under the new
  kernels (a kernel whose log-hyperparameters moved by less than ``kernel_tol`` is kept,
  so its statistics are reused; an MLE uses at most ``mle_max_experiences`` members).
* **Joint probability** (traced per sweep): ``log CRP(partition) + sum_e log p(y_e | c_e)``
  with ``log CRP = C log alpha + sum_c log Gamma(N_c) + log Gamma(alpha) - log Gamma(alpha + N)``.
* **Best state**: the end-of-sweep state with the highest joint log probability among the
  sweeps with index ``>= burn_in`` (0-based); if ``burn_in >= sweeps`` the last state; with
  ``sweeps == 0`` the initial state after one end-of-sweep refit.
* **Warm start**: experiences in the previous :class:`~clusterte.priors.ClusterModel` keep
  their cluster (and the cluster its kernels and source); the others are placed by a
  sequential CRP pass (each sampled from eq. 22 given those placed before), in random order.

All randomness comes from ``numpy.random.default_rng(config.seed)``.

Layout (private modules; import everything from ``clusterte.dp``):

* ``_crp``: :func:`concentration_from`, :func:`log_crp_prior`.
* ``_config``: :class:`DPConfig`, :func:`default_kernels_for`.
* ``_sampler``: the sampler state and its moves (internal).
* ``_gibbs``: :func:`gibbs_cluster`.
* ``_subclusters``: the second DP within each cluster (seed §5): :class:`SubclusterConfig`,
  :class:`PooledPosterior`, :func:`fit_subclusters`, :func:`batch_posterior`.
* ``_synthetic``: :class:`SyntheticProblem`, :func:`synthetic_problem` (one or
  several environments per situation).
"""

from clusterte.dp._config import DPConfig, default_kernels_for
from clusterte.dp._crp import concentration_from, log_crp_prior
from clusterte.dp._gibbs import fit_partition, gibbs_cluster
from clusterte.dp._subclusters import (
    PooledPosterior,
    SubclusterConfig,
    batch_posterior,
    fit_subclusters,
)
from clusterte.dp._synthetic import SyntheticProblem, synthetic_problem

__all__ = [
    "DPConfig",
    "PooledPosterior",
    "SubclusterConfig",
    "SyntheticProblem",
    "batch_posterior",
    "concentration_from",
    "default_kernels_for",
    "fit_partition",
    "fit_subclusters",
    "gibbs_cluster",
    "log_crp_prior",
    "synthetic_problem",
]
