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
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.special import gammaln

from clusterte.gp import Kernel, fit_kernel
from clusterte.priors import (
    D_OUT,
    BlockStats,
    ClusterModel,
    ClusterPrior,
    Experience,
    ExperienceBlocks,
    coefficient_prior_variance,
    condition_coefficients,
    condition_logliks,
    loglik_from_stats,
)

__all__ = [
    "DPConfig",
    "SyntheticProblem",
    "concentration_from",
    "default_kernels_for",
    "gibbs_cluster",
    "log_crp_prior",
    "synthetic_problem",
]


def concentration_from(p0: float, n0: float) -> float:
    """DP concentration ``alpha`` with ``alpha / (n0 - 1 + alpha) = p0`` (seed eq. 14).

    ``p0`` is the probability of opening a new cluster once ``n0`` experiences are seated;
    the seed's ``p0 = 0.005, n0 = 1000`` give ``alpha = 0.005 * 999 / 0.995 ≈ 5.02``.
    """
    p0, n0 = float(p0), float(n0)
    if not 0.0 < p0 < 1.0:
        raise ValueError(f"p0 must be in (0, 1); got {p0}")
    if n0 < 1:
        raise ValueError(f"n0 must be >= 1; got {n0}")
    return p0 * (n0 - 1.0) / (1.0 - p0)


def log_crp_prior(counts: np.ndarray, alpha: float) -> float:
    """Log probability of a partition with cluster sizes ``counts`` under CRP(alpha)."""
    counts = np.asarray(counts, dtype=float)
    counts = counts[counts > 0]
    n = counts.sum()
    return float(
        counts.size * np.log(alpha) + gammaln(counts).sum() + gammaln(alpha) - gammaln(alpha + n)
    )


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
    """Settings of :func:`gibbs_cluster`.

    Attributes
    ----------
    sweeps, burn_in : Gibbs sweeps, and how many first sweeps are excluded from the
        best-state selection.
    alpha : DP concentration; if None, :func:`concentration_from` ``(p0, n0)``.
    kernel_kind : "matern52" or "se".
    default_kernels : 3 kernels for new clusters (and the first sweep); None =
        :func:`default_kernels_for`.
    lengthscale_bounds, signal_var_bounds, noise_var_bounds : MLE box bounds (natural units).
    mle_restarts : random L-BFGS-B restarts per kernel fit (besides the warm start).
    mle_max_experiences : each kernel MLE uses at most this many member experiences (those
        with the lowest of a fixed seeded random priority, so the subset is stable while the
        membership is); None = all. Keeps the per-sweep MLE cost bounded as clusters grow
        (256 blocks of ~20 observations pin down q + 2 hyperparameters well).
    fit_kernels : refit kernels at the end of each sweep (False keeps the defaults).
    split_merge : after the Gibbs moves of each sweep, try a split of every cluster and
        greedy merges, accepted when the collapsed posterior improves (module docstring).
    kernel_tol : a refitted kernel whose log-hyperparameters all moved by less than this
        keeps the previous kernel (so its cached statistics are reused).
    coef_prior_scale : ``scale`` of :func:`clusterte.priors.coefficient_prior_variance`.
    coef_prior_var : explicit coefficient prior variance (overrides the scale rule).
    new_cluster_likelihood : "marginal" (default): a new cluster's likelihood integrates its
        coefficients over the prior centred on the best condition; "plugin": the best
        condition's prior mean as is (see the module docstring).
    blas_threads : BLAS threads while sampling (via threadpoolctl when installed); the work
        is many tiny matrices, for which threaded BLAS only adds contention (7x slower
        kernel MLE measured on a loaded 2-core machine). None leaves the setting alone.
    seed : seed of the numpy Generator.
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
        """Log-space bounds (q + 2, 2) for :func:`clusterte.gp.fit_kernel`."""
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


# --------------------------------------------------------------------------- sampler


class _Sampler:
    """Mutable sampler state; clusters live in slots of growable arrays."""

    def __init__(
        self,
        blocks: ExperienceBlocks,
        sim_outcomes: np.ndarray,
        cfg: DPConfig,
        rng: np.random.Generator,
    ) -> None:
        self.blocks, self.cfg, self.rng = blocks, cfg, rng
        self.E, self.R = blocks.E, blocks.R
        self.log_alpha = float(np.log(cfg.concentration))
        self.prior_var = coefficient_prior_variance(
            blocks.intact, blocks.vectors, sim_outcomes, cfg.coef_prior_scale, cfg.coef_prior_var
        )
        self.prec = 1.0 / self.prior_var
        self.prec_eye = self.prec[:, :, None] * np.eye(self.R)
        self.log_lam = np.log(self.prior_var).sum(axis=1)  # (3,) log|Lambda_d|
        self.cond_alpha = condition_coefficients(blocks.intact, blocks.vectors, sim_outcomes)
        kernels = cfg.default_kernels or default_kernels_for(
            blocks.features, blocks.intact, sim_outcomes, cfg.kernel_kind
        )
        self.default = tuple(kernels)
        self.bounds = cfg.theta_bounds(blocks.q)
        self._cache: dict[tuple, BlockStats] = {}
        self.kernel_sets: list[tuple] = []
        self._set_kernel_sets([self.default])
        # plug-in fit of each condition (pooled source choice) and the new-cluster score
        self.cond_ll = condition_logliks(self._cache[self.default], self.cond_alpha)
        if cfg.new_cluster_likelihood == "marginal":
            new_ll = condition_logliks(self._cache[self.default], self.cond_alpha, self.prior_var)
        else:
            new_ll = self.cond_ll
        self.new_ll = new_ll.max(axis=1)
        self.new_src = new_ll.argmax(axis=1)
        self.assign = np.full(self.E, -1, dtype=np.int64)
        # fixed random priorities: a capped kernel MLE uses a subset that is stable while
        # the membership is, so warm-started kernels converge and statistics get reused
        self.priority = rng.random(self.E)
        self.cap = 0
        self._grow(8)

    # ------------------------------------------------------------- bookkeeping

    def _grow(self, cap: int) -> None:
        R, old = self.R, self.cap

        def grown(a: np.ndarray | None, shape: tuple, dtype: Any = float) -> np.ndarray:
            new = np.zeros((cap, *shape), dtype=dtype)
            if a is not None and old:
                new[:old] = a[:old]
            return new

        g = getattr
        self.N = grown(g(self, "N", None), (), np.int64)
        self.kid = grown(g(self, "kid", None), (), np.int64)
        self.src = grown(g(self, "src", None), (), np.int64)
        self.SA = grown(g(self, "SA", None), (D_OUT, R, R))
        self.Sb = grown(g(self, "Sb", None), (D_OUT, R))
        self.alpha = grown(g(self, "alpha", None), (D_OUT, R))
        self.center = grown(g(self, "center", None), (D_OUT, R))
        self.cap = cap

    def _set_kernel_sets(self, sets: list[tuple]) -> None:
        """Make ``sets`` the kernel sets in use (index = kid) and stack their statistics."""
        keep = {}
        for ks in sets:
            st = self._cache.get(ks)
            if st is None:
                st = self.blocks.stats(ks)
            keep[ks] = st
        self._cache = keep  # drop statistics of kernels no longer used
        self.kernel_sets = list(sets)
        stats = [keep[ks] for ks in sets]
        self.stA = np.stack([s.A for s in stats], axis=1)  # (E, n_kid, 3, R, R)
        self.stb = np.stack([s.b for s in stats], axis=1)
        self.sts = np.stack([s.s for s in stats], axis=1)
        self.stc = np.stack([s.c for s in stats], axis=1)

    def _solve(self, z: int) -> None:
        # == solve_coefficients(SA, Sb, prior_var, center), minus the per-call overhead
        rhs = self.Sb[z] + self.prec * self.center[z]
        self.alpha[z] = np.linalg.solve(self.SA[z] + self.prec_eye, rhs[:, :, None])[:, :, 0]

    def _add(self, e: int, z: int) -> None:
        k = self.kid[z]
        self.N[z] += 1
        self.SA[z] += self.stA[e, k]
        self.Sb[z] += self.stb[e, k]
        self._solve(z)
        self.assign[e] = z

    def _remove(self, e: int, z: int) -> None:
        self.assign[e] = -1
        self.N[z] -= 1
        if self.N[z] == 0:
            self.SA[z] = 0.0
            self.Sb[z] = 0.0
            return
        k = self.kid[z]
        self.SA[z] -= self.stA[e, k]
        self.Sb[z] -= self.stb[e, k]
        self._solve(z)

    def _open(self, src: int) -> int:
        free = np.flatnonzero(self.N[: self.cap] == 0)
        if free.size == 0:
            z = self.cap
            self._grow(2 * self.cap)
        else:
            z = int(free[0])
        self.kid[z] = 0  # the default kernels
        self.src[z] = src
        self.center[z] = self.cond_alpha[src]
        self.SA[z] = 0.0
        self.Sb[z] = 0.0
        return z

    def active(self) -> np.ndarray:
        return np.flatnonzero(self.N[: self.cap] > 0)

    # ------------------------------------------------------------------- moves

    def step(self, e: int) -> bool:
        """Resample ``z_e`` (seed eq. 22). Returns True if the assignment changed."""
        z_old = int(self.assign[e])
        if z_old >= 0:
            saved = (self.SA[z_old].copy(), self.Sb[z_old].copy(), self.alpha[z_old].copy())
            self._remove(e, z_old)
        act = self.active()
        k = self.kid[act]
        ll = loglik_from_stats(
            self.stA[e, k], self.stb[e, k], self.sts[e, k], self.stc[e, k], self.alpha[act]
        )
        logp = np.empty(act.size + 1)
        logp[:-1] = np.log(self.N[act]) + ll
        logp[-1] = self.log_alpha + self.new_ll[e]
        p = np.exp(logp - logp.max())
        cum = np.cumsum(p)
        j = int(np.searchsorted(cum, self.rng.random() * cum[-1], side="right"))
        j = min(j, act.size)
        if j < act.size and act[j] == z_old:  # stays: restore instead of re-solving
            self.SA[z_old], self.Sb[z_old], self.alpha[z_old] = saved
            self.N[z_old] += 1
            self.assign[e] = z_old
            return False
        z = self._open(int(self.new_src[e])) if j == act.size else int(act[j])
        self._add(e, z)
        return z != z_old

    # ----------------------------------------------------------------- refits

    def members(self) -> dict[int, np.ndarray]:
        """Member experience indices (sorted) of every non-empty cluster slot."""
        order = np.argsort(self.assign, kind="stable")
        labels = self.assign[order]
        cuts = np.flatnonzero(np.diff(labels)) + 1
        out = {}
        for part in np.split(order, cuts):
            if part.size and self.assign[part[0]] >= 0:
                out[int(self.assign[part[0]])] = np.sort(part)
        return out

    def refit_coefficients(self, members: dict[int, np.ndarray]) -> None:
        """Recompute the summed statistics from scratch (no drift) and the coefficients."""
        for z, idx in members.items():
            k = self.kid[z]
            self.SA[z] = self.stA[idx, k].sum(axis=0)
            self.Sb[z] = self.stb[idx, k].sum(axis=0)
            self._solve(z)

    def _residual_blocks(
        self, idx: np.ndarray, alpha: np.ndarray, d: int
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        sel = np.zeros(self.E, dtype=bool)
        sel[idx] = True
        X_blocks: list[np.ndarray] = []
        r_blocks: list[np.ndarray] = []
        for g in self.blocks.groups:
            m = sel[g.idx]
            if not m.any():
                continue
            res = g.res[d][m] - g.Phi[d][m] @ alpha[d]  # (G', n)
            X_blocks.extend(g.X[m])
            r_blocks.extend(res)
        return X_blocks, r_blocks

    # ------------------------------------------------------- split / merge search

    def _group(self, idx: np.ndarray, k: int) -> tuple[np.ndarray, ...]:
        return (
            self.stA[idx, k].sum(axis=0),
            self.stb[idx, k].sum(axis=0),
            self.sts[idx, k].sum(axis=0),
            self.stc[idx, k].sum(axis=0),
        )

    def _center(self, idx: np.ndarray) -> tuple[int, np.ndarray]:
        src = int(np.argmax(self.cond_ll[idx].sum(axis=0)))
        return src, self.cond_alpha[src]

    def _fit(self, SA: np.ndarray, Sb: np.ndarray, center: np.ndarray) -> np.ndarray:
        rhs = Sb + self.prec * center
        return np.linalg.solve(SA + self.prec_eye, rhs[:, :, None])[:, :, 0]

    def collapsed(self, idx: np.ndarray, k: int) -> float:
        """log p(Y_idx | kernels k) with the coefficients integrated over their prior
        ``N(center, Lambda)`` (center = the group's best pooled condition)."""
        SA, Sb, ss, cc = self._group(idx, k)
        _, m = self._center(idx)
        P = SA + self.prec_eye
        bp = Sb - np.einsum("dij,dj->di", SA, m)
        sol = np.linalg.solve(P, bp[:, :, None])[:, :, 0]
        quad = ss - 2.0 * np.sum(m * Sb, axis=1) + np.einsum("di,dij,dj->d", m, SA, m)
        quad -= np.sum(bp * sol, axis=1)
        _, logdet_p = np.linalg.slogdet(P)
        return float(-0.5 * np.sum(quad + cc + logdet_p + self.log_lam))

    def try_split(self, z: int, idx: np.ndarray, max_iter: int = 10) -> bool:
        """Propose a 2-way split of cluster ``z`` (plug-in 2-means seeded at its worst-fit
        member; kernels stay the cluster's) and accept it if it raises the collapsed
        posterior ``log CRP + sum_c log p(Y_c)``."""
        n = idx.size
        if n < 2:
            return False
        k = int(self.kid[z])
        st = (self.stA[idx, k], self.stb[idx, k], self.sts[idx, k], self.stc[idx, k])
        ll = loglik_from_stats(*st, self.alpha[z])
        in2 = np.zeros(n, dtype=bool)
        in2[int(np.argmin(ll))] = True
        for _ in range(max_iter):
            fits = []
            for part in (~in2, in2):
                SA, Sb, _, _ = self._group(idx[part], k)
                fits.append(self._fit(SA, Sb, self._center(idx[part])[1]))
            new = loglik_from_stats(*st, fits[1]) > loglik_from_stats(*st, fits[0])
            if new.all() or not new.any():
                return False
            if np.array_equal(new, in2):
                break
            in2 = new
        g1, g2 = idx[~in2], idx[in2]
        delta = (
            self.log_alpha
            + gammaln(g1.size)
            + gammaln(g2.size)
            - gammaln(n)
            + self.collapsed(g1, k)
            + self.collapsed(g2, k)
            - self.collapsed(idx, k)
        )
        if not delta > 0:
            return False
        z2 = self._open(self._center(g2)[0])
        self.kid[z2] = k
        for zz, g in ((z, g1), (z2, g2)):
            src, m = self._center(g)
            self.src[zz], self.center[zz] = src, m
            self.N[zz] = g.size
            self.assign[g] = zz
            self.SA[zz], self.Sb[zz], _, _ = self._group(g, k)
            self._solve(zz)
        return True

    def try_merge(self, members: dict[int, np.ndarray]) -> bool:
        """Merge the pair of clusters (under the larger one's kernels) that most raises the
        collapsed posterior, if any does."""
        zs = sorted(members)
        own = {z: self.collapsed(members[z], int(self.kid[z])) for z in zs}
        best, best_delta = None, 0.0
        for i, z1 in enumerate(zs):
            for z2 in zs[i + 1 :]:
                n1, n2 = members[z1].size, members[z2].size
                big = z1 if n1 >= n2 else z2
                union = np.sort(np.concatenate([members[z1], members[z2]]))
                delta = (
                    gammaln(n1 + n2)
                    - gammaln(n1)
                    - gammaln(n2)
                    - self.log_alpha
                    + self.collapsed(union, int(self.kid[big]))
                    - own[z1]
                    - own[z2]
                )
                if delta > best_delta:
                    best, best_delta = (big, z2 if big == z1 else z1, union), delta
        if best is None:
            return False
        big, small, union = best
        self.N[small] = 0
        self.SA[small] = 0.0
        self.Sb[small] = 0.0
        src, m = self._center(union)
        self.src[big], self.center[big] = src, m
        self.N[big] = union.size
        self.assign[union] = big
        self.SA[big], self.Sb[big], _, _ = self._group(union, int(self.kid[big]))
        self._solve(big)
        return True

    def split_merge(self) -> tuple[int, int]:
        """One split attempt per cluster, then greedy merges. Returns (splits, merges)."""
        splits = merges = 0
        for z, idx in self.members().items():
            splits += self.try_split(z, idx)
        while len(self.members()) > 1 and self.try_merge(self.members()):
            merges += 1
        return splits, merges

    def refit(self, fit_kernels: bool) -> float:
        """End-of-sweep update: sources, coefficients, kernels (MLE), statistics.

        Returns the seconds spent in kernel MLE.
        """
        members = self.members()
        for z, idx in members.items():
            self.src[z] = int(np.argmax(self.cond_ll[idx].sum(axis=0)))
            self.center[z] = self.cond_alpha[self.src[z]]
        self.refit_coefficients(members)
        t0 = time.perf_counter()
        if not fit_kernels or not members:
            return 0.0
        cap = self.cfg.mle_max_experiences
        new_sets: dict[int, tuple] = {}
        for z, idx in members.items():
            fit_idx = idx
            if cap is not None and idx.size > cap:  # the cap members of lowest priority
                fit_idx = np.sort(idx[np.argsort(self.priority[idx], kind="stable")[:cap]])
            old = self.kernel_sets[self.kid[z]]
            ks = []
            for d in range(D_OUT):
                Xb, rb = self._residual_blocks(fit_idx, self.alpha[z], d)
                if not rb:
                    ks.append(old[d])
                    continue
                k_new = fit_kernel(
                    self.cfg.kernel_kind,
                    Xb,
                    rb,
                    theta0=old[d].theta,
                    bounds=self.bounds,
                    n_restarts=self.cfg.mle_restarts,
                    rng=self.rng,
                )
                if (
                    k_new.kind == old[d].kind
                    and np.max(np.abs(k_new.theta - old[d].theta)) < self.cfg.kernel_tol
                ):
                    k_new = old[d]  # negligible change: keep it, reuse cached statistics
                ks.append(k_new)
            new_sets[z] = tuple(ks)
        seconds = time.perf_counter() - t0
        sets = [self.default]
        for z in sorted(new_sets):
            if new_sets[z] not in sets:
                sets.append(new_sets[z])
        self._set_kernel_sets(sets)
        self.kid[:] = 0
        for z, ks in new_sets.items():
            self.kid[z] = sets.index(ks)
        self.refit_coefficients(members)
        return seconds

    # --------------------------------------------------------------- scoring

    def joint(self) -> tuple[float, float, float]:
        """(log joint, log CRP prior, log likelihood) of the current state."""
        z = self.assign
        if self.E == 0:
            return 0.0, 0.0, 0.0
        k = self.kid[z]
        ar = np.arange(self.E)
        ll = loglik_from_stats(
            self.stA[ar, k], self.stb[ar, k], self.sts[ar, k], self.stc[ar, k], self.alpha[z]
        )
        lp = log_crp_prior(self.N[self.active()], float(np.exp(self.log_alpha)))
        lik = float(ll.sum())
        return lp + lik, lp, lik

    def snapshot(self) -> dict:
        act = self.active()
        return {
            "assign": self.assign.copy(),
            "clusters": {
                int(z): (
                    self.alpha[z].copy(),
                    self.kernel_sets[self.kid[z]],
                    int(self.src[z]),
                    int(self.N[z]),
                )
                for z in act
            },
        }


def _as_labels(init: Any, ids: list[str]) -> np.ndarray:
    if isinstance(init, Mapping):
        raw = np.array([int(init.get(i, -1)) for i in ids], dtype=np.int64)
    else:
        raw = np.asarray(init, dtype=np.int64).reshape(-1)
        if raw.shape != (len(ids),):
            raise ValueError(f"init assignment must have shape ({len(ids)},); got {raw.shape}")
    out = np.full(len(ids), -1, dtype=np.int64)
    uniq = [u for u in dict.fromkeys(raw.tolist()) if u >= 0]  # first-appearance order
    for new, u in enumerate(uniq):
        out[raw == u] = new
    return out


def _build_model(
    snap: dict,
    blocks: ExperienceBlocks,
    sampler: _Sampler,
    cfg: DPConfig,
    trace: list[dict],
    best_sweep: int | None,
    repertoire_id: str | None,
    feature_spec: Any,
) -> ClusterModel:
    ids = blocks.ids
    assign = snap["assign"]
    E = max(len(ids), 1)
    items = []
    for z, (alpha, kernels, src, n) in snap["clusters"].items():
        idx = np.flatnonzero(assign == z)
        items.append((-n, int(idx[0]), alpha, kernels, src, idx))
    items.sort(key=lambda t: (t[0], t[1]))
    clusters = [
        ClusterPrior(
            alpha=alpha,
            kernels=kernels,
            weight=len(idx) / E,
            members=tuple(ids[i] for i in idx),
            source=src,
        )
        for _, _, alpha, kernels, src, idx in items
    ]
    return ClusterModel(
        clusters=clusters,
        rank=blocks.rank,
        kernel_kind=cfg.kernel_kind,
        feature_spec=feature_spec,
        repertoire_id=repertoire_id,
        experience_ids=ids,
        dp_alpha=cfg.concentration,
        trace=trace,
        prior_var=sampler.prior_var.copy(),
        best_sweep=best_sweep,
        config=cfg.to_dict(),
    )


def gibbs_cluster(
    experiences: Sequence[Any],
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    sim_outcomes: np.ndarray,
    config: DPConfig | None = None,
    init: ClusterModel | np.ndarray | Mapping[str, int] | None = None,
    progress: Callable[[dict], None] | None = None,
    *,
    repertoire_id: str | None = None,
    feature_spec: Any = None,
) -> tuple[ClusterModel, list[dict]]:
    """Cluster experiences with a DP mixture of GPs (rules in the module docstring).

    Parameters
    ----------
    experiences : experiences (see :func:`clusterte.priors.as_experiences`), unique ids
    features : (K, q) GP input features of the policies
    intact : (K, 3) intact outcomes
    vectors : (3, r, K) basis vectors
    sim_outcomes : (M, K, 3) outcomes in the simulated conditions (M may be 0)
    config : :class:`DPConfig` (default settings if None)
    init : warm start: a previous :class:`~clusterte.priors.ClusterModel` (matched by
        experience id), or an assignment ((E,) int labels, -1 = unassigned, or a mapping
        id -> label) whose clusters start with the default kernels
    progress : called after every sweep with that sweep's trace record
    repertoire_id, feature_spec : stored in the returned model

    Returns
    -------
    model : ClusterModel of the best state
    trace : one record per sweep: ``sweep``, ``log_prob``, ``log_prior``, ``log_lik``,
        ``n_clusters``, ``changed`` (moves that changed an assignment), ``seconds`` (whole
        sweep), ``seconds_moves`` (Gibbs moves), ``seconds_kernels`` (kernel MLE)
    """
    cfg = config or DPConfig()
    with _blas_limit(cfg.blas_threads):
        return _gibbs_cluster(
            experiences,
            features,
            intact,
            vectors,
            sim_outcomes,
            cfg,
            init,
            progress,
            repertoire_id,
            feature_spec,
        )


def _blas_limit(threads: int | None) -> contextlib.AbstractContextManager:
    if threads is None:
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl ships with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(limits=int(threads), user_api="blas")


def _gibbs_cluster(
    experiences: Sequence[Any],
    features: np.ndarray,
    intact: np.ndarray,
    vectors: np.ndarray,
    sim_outcomes: np.ndarray,
    cfg: DPConfig,
    init: ClusterModel | np.ndarray | Mapping[str, int] | None,
    progress: Callable[[dict], None] | None,
    repertoire_id: str | None,
    feature_spec: Any,
) -> tuple[ClusterModel, list[dict]]:
    rng = np.random.default_rng(cfg.seed)
    blocks = ExperienceBlocks(experiences, features, intact, vectors)
    sampler = _Sampler(blocks, sim_outcomes, cfg, rng)
    ids = blocks.ids

    # ---- initial state
    labels = np.full(blocks.E, -1, dtype=np.int64)
    init_kernels: dict[int, tuple] = {}
    init_src: dict[int, int | None] = {}
    if isinstance(init, ClusterModel):
        labels = init.assignment(ids)
        for c, cl in enumerate(init.clusters):
            init_kernels[c] = tuple(cl.kernels)
            init_src[c] = cl.source
        used = sorted(set(labels[labels >= 0].tolist()))
        remap = {c: i for i, c in enumerate(used)}
        init_kernels = {remap[c]: init_kernels[c] for c in used}
        init_src = {remap[c]: init_src[c] for c in used}
        labels = np.array([remap.get(int(v), -1) for v in labels], dtype=np.int64)
    elif init is not None:
        labels = _as_labels(init, ids)
    n_init = int(labels.max()) + 1 if labels.size and labels.max() >= 0 else 0
    if n_init:
        sets = [sampler.default]
        for c in range(n_init):
            ks = init_kernels.get(c, sampler.default)
            if ks not in sets:
                sets.append(ks)
        sampler._set_kernel_sets(sets)
        if sampler.cap < n_init:
            sampler._grow(max(n_init, 2 * sampler.cap))
        for c in range(n_init):
            idx = np.flatnonzero(labels == c)
            src = init_src.get(c)
            if src is None or not 0 <= src < sampler.cond_alpha.shape[0]:
                src = int(np.argmax(sampler.cond_ll[idx].sum(axis=0)))
            sampler.kid[c] = sets.index(init_kernels.get(c, sampler.default))
            sampler.src[c] = src
            sampler.center[c] = sampler.cond_alpha[src]
            sampler.N[c] = idx.size
            sampler.assign[idx] = c
        sampler.refit_coefficients(sampler.members())
    for e in rng.permutation(np.flatnonzero(labels < 0)):
        sampler.step(int(e))

    # ---- sweeps
    trace: list[dict] = []
    best: tuple[float, dict, int] | None = None  # set by sweep 0 or the last sweep
    if cfg.sweeps == 0:
        t0 = time.perf_counter()
        tk = sampler.refit(cfg.fit_kernels)
        lj, lp, lik = sampler.joint()
        trace.append(
            {
                "sweep": 0,
                "log_prob": lj,
                "log_prior": lp,
                "log_lik": lik,
                "n_clusters": int(sampler.active().size),
                "changed": 0,
                "splits": 0,
                "merges": 0,
                "seconds": time.perf_counter() - t0,
                "seconds_moves": 0.0,
                "seconds_kernels": tk,
            }
        )
        best = (lj, sampler.snapshot(), 0)
    for sweep in range(cfg.sweeps):
        t0 = time.perf_counter()
        changed = 0
        for e in rng.permutation(blocks.E):
            changed += sampler.step(int(e))
        splits, merges = sampler.split_merge() if cfg.split_merge else (0, 0)
        t_moves = time.perf_counter() - t0
        tk = sampler.refit(cfg.fit_kernels)
        lj, lp, lik = sampler.joint()
        rec = {
            "sweep": sweep,
            "log_prob": lj,
            "log_prior": lp,
            "log_lik": lik,
            "n_clusters": int(sampler.active().size),
            "changed": int(changed),
            "splits": int(splits),
            "merges": int(merges),
            "seconds": time.perf_counter() - t0,
            "seconds_moves": t_moves,
            "seconds_kernels": tk,
        }
        trace.append(rec)
        eligible = sweep >= cfg.burn_in or cfg.burn_in >= cfg.sweeps and sweep == cfg.sweeps - 1
        if eligible and (best is None or lj > best[0]):
            best = (lj, sampler.snapshot(), sweep)
        if progress is not None:
            progress(dict(rec))
    assert best is not None
    model = _build_model(best[1], blocks, sampler, cfg, trace, best[2], repertoire_id, feature_spec)
    return model, trace


# ------------------------------------------------------------------ synthetic data


@dataclass
class SyntheticProblem:
    """Data from the seed's linear model (eq. 15), for tests and benchmarks.

    Attributes
    ----------
    features : (K, 2) policy descriptors in [-1, 1]^2
    intact : (K, 3) intact outcomes
    vectors : (3, r, K) SVD basis of the simulated shifts
    singular_values : (3, min(M, K))
    sim_outcomes : (M, K, 3)
    experiences : list of :class:`~clusterte.priors.Experience`
    labels : (E,) hidden cluster of each experience
    cluster_outcomes : (C, K, 3) noise-free outcomes of the hidden situations
    """

    features: np.ndarray
    intact: np.ndarray
    vectors: np.ndarray
    singular_values: np.ndarray
    sim_outcomes: np.ndarray
    experiences: list[Experience] = field(default_factory=list)
    labels: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cluster_outcomes: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))


def synthetic_problem(
    n_policies: int = 300,
    n_sim: int = 12,
    n_clusters: int = 4,
    per_cluster: int | Sequence[int] = 15,
    n_obs: tuple[int, int] = (15, 20),
    env_dim: int = 4,
    rank: int | None = None,
    env_scale: float = 0.1,
    noise: float = 0.02,
    seed: int = 0,
) -> SyntheticProblem:
    """Generate outcomes ``x_d = beta_d(pi)^T eps + beta0_d(pi) + eps0_d + c_d`` (seed eq. 15).

    ``beta`` (per policy, ``env_dim`` per dimension) and ``beta0`` are smooth random functions
    of the 2-D policy descriptor; the intact robot has ``eps = 0, eps0 = 0``. ``n_sim``
    simulated conditions and ``n_clusters`` hidden situations draw independent ``eps ~
    N(0, env_scale^2 I)`` and ``eps0 ~ N(0, (env_scale / 3)^2)``. The basis is the SVD of the
    simulated shifts per dimension (rank ``rank``, default ``min(n_sim, env_dim + 1)``).
    Each experience executes policies drawn uniformly from the repertoire and observes the
    hidden situation's outcome plus N(0, noise^2) noise; lengths are uniform in ``n_obs``
    (inclusive).
    """
    rng = np.random.default_rng(seed)
    K, h = n_policies, env_dim
    X = rng.uniform(-1.0, 1.0, size=(K, 2))

    def smooth(n_fun: int) -> np.ndarray:  # (K, n_fun) random smooth functions of X
        W = rng.normal(0.0, 1.5, size=(n_fun, 3, 2))
        ph = rng.uniform(0, 2 * np.pi, size=(n_fun, 3))
        amp = rng.normal(0.0, 1.0, size=(n_fun, 3)) / np.sqrt(3)
        return np.einsum("fj,kfj->kf", amp, np.sin(np.einsum("fjq,kq->kfj", W, X) + ph))

    beta = smooth(D_OUT * h).reshape(K, D_OUT, h)
    intact = 0.3 * smooth(D_OUT) + np.array([0.05, 0.0, 0.0])

    def outcome(eps: np.ndarray, eps0: np.ndarray) -> np.ndarray:
        return intact + np.einsum("kdh,dh->kd", beta, eps) + eps0

    def draw_env() -> tuple[np.ndarray, np.ndarray]:
        return (
            rng.normal(0.0, env_scale, size=(D_OUT, h)),
            rng.normal(0.0, env_scale / 3.0, size=D_OUT),
        )

    sim = np.stack([outcome(*draw_env()) for _ in range(n_sim)]) if n_sim else np.zeros((0, K, 3))
    r = min(n_sim, h + 1) if rank is None else int(rank)
    vectors = np.zeros((D_OUT, r, K))
    svals = np.zeros((D_OUT, min(n_sim, K)))
    for d in range(D_OUT):
        if n_sim:
            _, s, Vt = np.linalg.svd(sim[:, :, d] - intact[:, d], full_matrices=False)
            vectors[d] = Vt[:r]
            svals[d] = s
    truth = np.stack([outcome(*draw_env()) for _ in range(n_clusters)])
    sizes = [per_cluster] * n_clusters if np.isscalar(per_cluster) else list(per_cluster)
    exps, labels = [], []
    for c, size in enumerate(sizes):
        for _ in range(int(size)):
            n = int(rng.integers(n_obs[0], n_obs[1] + 1))
            p = rng.integers(0, K, size=n)
            y = truth[c, p] + rng.normal(0.0, noise, size=(n, D_OUT))
            exps.append(Experience(f"exp{len(exps):05d}", p, y))
            labels.append(c)
    return SyntheticProblem(
        features=X,
        intact=intact,
        vectors=vectors,
        singular_values=svals,
        sim_outcomes=sim,
        experiences=exps,
        labels=np.array(labels, dtype=np.int64),
        cluster_outcomes=truth,
    )
