"""Cluster GP priors: basis-coefficient regression, the coefficient prior, the saved model.

Pure numpy / scipy. Shapes: ``K`` policies, ``q`` input features, ``r`` basis rank,
``R = r + 1`` coefficients per output dimension (``r`` basis weights and an offset),
``M`` simulated conditions, ``E`` experiences, 3 output dimensions ``(dx, dy, dyaw)``.

A cluster's prior mean for output dimension ``d`` over all policies is (seed eq. 23)::

    mu_d = intact[:, d] + alpha[d, :r] @ vectors[d] + alpha[d, r]

and each dimension has its own :class:`~clusterte.gp.Kernel`. The experiences of a cluster
are independent GP blocks sharing that kernel (seed Fig. 1), so every quantity needed to fit
``alpha`` or to score an experience reduces to per-experience sufficient statistics of the
whitened design ``Phi_e`` and residual ``r_e = y_e - intact[p_e]`` (see
:class:`BlockStats`); adding or removing an experience is an add / subtract.

Coefficient prior (the "regularised least squares" of DESIGN §4): ``alpha_d ~ N(m_d, diag(
lambda_d))``. The prior mean ``m_d`` is the basis projection of the cluster's *source*
condition (``0`` = intact, i.e. ``m_d = 0``; see :func:`condition_coefficients`). The prior
variance, by default (:func:`coefficient_prior_variance`), is the empirical second moment of
the simulated conditions' own coefficients times ``scale**2``: for SVD basis vectors this is
``scale**2 * s_dj**2 / M``, so strong basis directions are cheap and directions the
simulator barely uses are shrunk to zero; the offset gets ``scale**2`` times the mean squared
shift. The posterior mean (the GLS / MAP estimate) is::

    alpha_d = (sum_e Phi_e^T K_e^-1 Phi_e + Lambda_d^-1)^-1 (sum_e Phi_e^T K_e^-1 r_e + Lambda_d^-1 m_d)

Layout (private modules; import everything from ``clusterte.priors``):

* ``_experience``: :class:`Experience`, :func:`as_experiences`.
* ``_blocks``: :class:`ExperienceBlocks` (experiences grouped by length), their
  :class:`BlockStats`, :func:`design_matrix`, :func:`loglik_from_stats`.
* ``_coefficients``: :func:`condition_coefficients`, :func:`coefficient_prior_variance`,
  :func:`solve_coefficients`, :class:`CoefficientFit`, :func:`condition_logliks`,
  :func:`collapsed_loglik`.
* ``_model``: :class:`ClusterPrior`, :class:`ClusterModel` (save / load), :func:`prior_mean`.
* ``_pooled``: :class:`PooledData`, :class:`Subcluster` (the second DP's sub-clusters, seed §5).
"""

from clusterte.priors._blocks import BlockStats, ExperienceBlocks, design_matrix, loglik_from_stats
from clusterte.priors._coefficients import (
    CoefficientFit,
    coefficient_prior_variance,
    collapsed_loglik,
    condition_coefficients,
    condition_logliks,
    solve_coefficients,
)
from clusterte.priors._experience import D_OUT, Experience, as_experiences
from clusterte.priors._model import MODEL_FORMAT, ClusterModel, ClusterPrior, prior_mean
from clusterte.priors._pooled import PooledData, Subcluster
from clusterte.priors._shared import SharedKernels, fit_shared_kernels

__all__ = [
    "D_OUT",
    "MODEL_FORMAT",
    "BlockStats",
    "ClusterModel",
    "ClusterPrior",
    "CoefficientFit",
    "Experience",
    "ExperienceBlocks",
    "PooledData",
    "SharedKernels",
    "Subcluster",
    "as_experiences",
    "coefficient_prior_variance",
    "collapsed_loglik",
    "condition_coefficients",
    "condition_logliks",
    "design_matrix",
    "fit_shared_kernels",
    "loglik_from_stats",
    "prior_mean",
    "solve_coefficients",
]
