"""Settings of the Dirichlet-process sampler and its data-scaled default kernels."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from clusterte.dp._crp import concentration_from
from clusterte.gp import Kernel
from clusterte.priors import D_OUT

__all__ = ["DPConfig", "default_kernels_for"]


def default_kernels_for(
    features: np.ndarray,
    intact: np.ndarray,
    sim_outcomes: np.ndarray,
    kind: str = "matern52",
) -> tuple[Kernel, Kernel, Kernel]:
    """Data-scaled default kernels (new clusters, first sweep).

    Length scales = per-feature standard deviation of ``features``; for dimension ``d`` with
    ``s_d`` the mean squared simulated shift from the intact outcome (or the variance of the
    intact outcome if there are no simulated conditions): signal variance ``0.1 s_d``, noise
    variance ``0.01 s_d``. Heuristic; configs should normally set explicit defaults.

    Parameters
    ----------
    features : array of shape (K, q)
    intact : array of shape (K, 3)
    sim_outcomes : array of shape (M, K, 3)
    kind : {"matern52", "se"}, default="matern52"

    Returns
    -------
    tuple of 3 Kernel
        One per output dimension, each with ``q`` length scales.
    """
    features = np.asarray(features, dtype=float)
    intact = np.asarray(intact, dtype=float)
    sim = np.asarray(sim_outcomes, dtype=float)
    ls = features.std(axis=0) if features.shape[0] > 1 else np.ones(features.shape[1])
    ls = np.where(ls > 0, ls, 1.0)
    ms = np.mean((sim - intact[None]) ** 2, axis=(0, 1)) if sim.shape[0] else np.var(intact, 0)
    ms = np.where(ms > 0, ms, 1.0)
    return tuple(Kernel(kind, ls, 0.1 * float(m), 0.01 * float(m)) for m in ms)  # type: ignore[return-value]


def _kernel_dict(k: Kernel) -> dict:
    return {
        "kind": k.kind,
        "lengthscales": k.lengthscales.tolist(),
        "signal_var": k.signal_var,
        "noise_var": k.noise_var,
    }


@dataclass(frozen=True)
class DPConfig:
    """Settings of :func:`~clusterte.dp.gibbs_cluster`.

    Parameters
    ----------
    sweeps : int, default=20
        Gibbs sweeps.
    burn_in : int, default=5
        How many first sweeps are excluded from the best-state selection.
    alpha : float, optional
        DP concentration; if None, :func:`concentration_from` ``(p0, n0)``.
    p0 : float, default=0.005
    n0 : float, default=1000
    kernel_kind : {"matern52", "se"}, default="matern52"
    default_kernels : tuple of 3 Kernel, optional
        Kernels of new clusters (and of the first sweep); None = :func:`default_kernels_for`.
    lengthscale_bounds, signal_var_bounds, noise_var_bounds : tuple of 2 float
        MLE box bounds (natural units).
    mle_restarts : int, default=0
        Random L-BFGS-B restarts per kernel fit (besides the warm start).
    mle_max_experiences : int or None, default=256
        Each kernel MLE uses at most this many member experiences (those with the lowest of
        a fixed seeded random priority, so the subset is stable while the membership is);
        None = all. Keeps the per-sweep MLE cost bounded as clusters grow (256 blocks of ~20
        observations pin down q + 2 hyperparameters well).
    fit_kernels : bool, default=True
        Refit kernels at the end of each sweep (False keeps the defaults).
    split_merge : bool, default=True
        After the Gibbs moves of each sweep, try a split of every cluster and greedy merges,
        accepted when the collapsed posterior improves (see :mod:`clusterte.dp`).
    kernel_tol : float, default=1e-3
        A refitted kernel whose log-hyperparameters all moved by less than this keeps the
        previous kernel (so its cached statistics are reused).
    coef_prior_scale : float, default=2.0
        ``scale`` of :func:`clusterte.priors.coefficient_prior_variance`.
    coef_prior_var : float, optional
        Explicit coefficient prior variance (overrides the scale rule).
    new_cluster_likelihood : {"marginal", "plugin"}, default="marginal"
        "marginal": a new cluster's likelihood integrates its coefficients over the prior
        centred on the best condition; "plugin": the best condition's prior mean as is (see
        :mod:`clusterte.dp`).
    blas_threads : int or None, default=1
        BLAS threads while sampling (via threadpoolctl when installed); the work is many
        tiny matrices, for which threaded BLAS only adds contention (7x slower kernel MLE
        measured on a loaded 2-core machine). None leaves the setting alone.
    seed : int, default=0
        Seed of the numpy Generator.
    """

    sweeps: int = 20
    burn_in: int = 5
    alpha: float | None = None
    p0: float = 0.005
    n0: float = 1000
    kernel_kind: str = "matern52"
    default_kernels: tuple[Kernel, ...] | None = None
    lengthscale_bounds: tuple[float, float] = (1e-2, 1e2)
    signal_var_bounds: tuple[float, float] = (1e-6, 1e2)
    noise_var_bounds: tuple[float, float] = (1e-8, 1e1)
    mle_restarts: int = 0
    mle_max_experiences: int | None = 256
    fit_kernels: bool = True
    split_merge: bool = True
    kernel_tol: float = 1e-3
    coef_prior_scale: float = 2.0
    coef_prior_var: float | None = None
    new_cluster_likelihood: str = "marginal"
    blas_threads: int | None = 1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.new_cluster_likelihood not in ("marginal", "plugin"):
            raise ValueError(
                "new_cluster_likelihood must be 'marginal' or 'plugin'; "
                f"got {self.new_cluster_likelihood!r}"
            )
        if self.sweeps < 0 or self.burn_in < 0:
            raise ValueError(f"sweeps and burn_in must be >= 0; got {self.sweeps}, {self.burn_in}")
        if self.alpha is not None and not (np.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha must be > 0; got {self.alpha}")
        if self.default_kernels is not None:
            ks = tuple(self.default_kernels)
            if len(ks) != D_OUT or not all(isinstance(k, Kernel) for k in ks):
                raise ValueError(f"default_kernels must be {D_OUT} Kernel objects")
            object.__setattr__(self, "default_kernels", ks)
        if self.mle_max_experiences is not None and self.mle_max_experiences < 1:
            raise ValueError("mle_max_experiences must be >= 1 or None")
        self.concentration  # noqa: B018 -- validates p0 / n0

    @property
    def concentration(self) -> float:
        """The DP concentration ``alpha`` actually used."""
        return float(self.alpha) if self.alpha is not None else concentration_from(self.p0, self.n0)

    def theta_bounds(self, q: int) -> np.ndarray:
        """Log-space bounds of shape (q + 2, 2) for :func:`clusterte.gp.fit_kernel`."""
        b = np.array(
            [self.lengthscale_bounds] * q + [self.signal_var_bounds, self.noise_var_bounds],
            dtype=float,
        )
        return np.log(b)

    def to_dict(self) -> dict:
        """JSON-able form (kernels as dicts)."""
        out = asdict(self)
        out["default_kernels"] = (
            None
            if self.default_kernels is None
            else [_kernel_dict(k) for k in self.default_kernels]
        )
        out["concentration"] = self.concentration
        return out
