"""The Gibbs sampler's mutable state and its moves (rules in :mod:`clusterte.dp`).

Clusters live in *slots* of growable arrays (index ``z``); a slot with size 0 is free.
Per experience ``e`` and kernel set ``k`` (the 3 kernels a cluster uses) the sampler keeps
the GLS statistics of :class:`~clusterte.priors.BlockStats` stacked as ``stats_A[e, k]``
(3, R, R), ``stats_b[e, k]`` (3, R), ``stats_s[e, k]`` (3,), ``stats_c[e, k]`` (3,); per
slot it keeps the members' sums ``sum_A[z]``, ``sum_b[z]`` and the posterior-mean
coefficients ``alpha[z]`` (3, R) they give under the slot's coefficient prior
``N(prior_center[z], diag(prior_var))``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from scipy.special import gammaln

from clusterte.dp._config import DPConfig, default_kernels_for
from clusterte.dp._crp import log_crp_prior
from clusterte.gp import fit_kernel
from clusterte.priors import (
    D_OUT,
    BlockStats,
    ExperienceBlocks,
    coefficient_prior_variance,
    condition_coefficients,
    condition_logliks,
    loglik_from_stats,
)
from clusterte.priors._coefficients import collapsed_loglik_from_sums

__all__ = ["Sampler"]


class Sampler:
    """Mutable sampler state; clusters live in slots of growable arrays.

    Parameters
    ----------
    blocks : ExperienceBlocks
        The E experiences (``R = r + 1`` coefficients per output dimension).
    sim_outcomes : array of shape (M, K, 3)
    cfg : DPConfig
    rng : numpy.random.Generator
        The only source of randomness.
    """

    def __init__(
        self,
        blocks: ExperienceBlocks,
        sim_outcomes: np.ndarray,
        cfg: DPConfig,
        rng: np.random.Generator,
    ) -> None:
        self.blocks, self.cfg, self.rng = blocks, cfg, rng
        self.n_experiences, self.n_coef = blocks.E, blocks.R
        self.log_alpha = float(np.log(cfg.concentration))
        self.prior_var = coefficient_prior_variance(
            blocks.intact, blocks.vectors, sim_outcomes, cfg.coef_prior_scale, cfg.coef_prior_var
        )  # (3, R) diagonal Lambda
        self.prior_prec = 1.0 / self.prior_var
        self.prior_prec_eye = self.prior_prec[:, :, None] * np.eye(self.n_coef)  # (3, R, R)
        self.log_det_prior_var = np.log(self.prior_var).sum(axis=1)  # (3,) log|Lambda_d|
        # (M + 1, 3, R): row 0 = intact, row m = simulated condition m - 1
        self.condition_alpha = condition_coefficients(blocks.intact, blocks.vectors, sim_outcomes)
        kernels = cfg.default_kernels or default_kernels_for(
            blocks.features, blocks.intact, sim_outcomes, cfg.kernel_kind
        )
        self.default_kernels = tuple(kernels)
        self.theta_bounds = cfg.theta_bounds(blocks.q)
        self._stats_cache: dict[tuple, BlockStats] = {}
        self.kernel_sets: list[tuple] = []
        self.set_kernel_sets([self.default_kernels])
        # plug-in fit of each condition (pooled source choice) and the new-cluster score
        default_stats = self._stats_cache[self.default_kernels]
        self.condition_ll = condition_logliks(default_stats, self.condition_alpha)  # (E, M + 1)
        if cfg.new_cluster_likelihood == "marginal":
            new_ll = condition_logliks(default_stats, self.condition_alpha, self.prior_var)
        else:
            new_ll = self.condition_ll
        self.new_cluster_ll = new_ll.max(axis=1)  # (E,)
        self.new_cluster_source = new_ll.argmax(axis=1)  # (E,)
        self.assignment = np.full(self.n_experiences, -1, dtype=np.int64)  # slot of each e
        # fixed random priorities: a capped kernel MLE uses a subset that is stable while
        # the membership is, so warm-started kernels converge and statistics get reused
        self.mle_priority = rng.random(self.n_experiences)
        self.capacity = 0
        self.sizes: np.ndarray | None = None
        self.kernel_idx: np.ndarray | None = None
        self.source: np.ndarray | None = None
        self.sum_A: np.ndarray | None = None
        self.sum_b: np.ndarray | None = None
        self.alpha: np.ndarray | None = None
        self.prior_center: np.ndarray | None = None
        self.grow(8)

    # ------------------------------------------------------------- bookkeeping

    def grow(self, capacity: int) -> None:
        """Enlarge the slot arrays to ``capacity`` slots (existing slots are kept)."""
        R, old = self.n_coef, self.capacity

        def grown(a: np.ndarray | None, shape: tuple, dtype: Any = float) -> np.ndarray:
            new = np.zeros((capacity, *shape), dtype=dtype)
            if a is not None and old:
                new[:old] = a[:old]
            return new

        self.sizes = grown(self.sizes, (), np.int64)  # members per slot
        self.kernel_idx = grown(self.kernel_idx, (), np.int64)  # index into kernel_sets
        self.source = grown(self.source, (), np.int64)  # condition the prior is centred on
        self.sum_A = grown(self.sum_A, (D_OUT, R, R))
        self.sum_b = grown(self.sum_b, (D_OUT, R))
        self.alpha = grown(self.alpha, (D_OUT, R))
        self.prior_center = grown(self.prior_center, (D_OUT, R))
        self.capacity = capacity

    def set_kernel_sets(self, sets: list[tuple]) -> None:
        """Make ``sets`` the kernel sets in use (index = kernel_idx) and stack their
        statistics."""
        keep = {}
        for ks in sets:
            st = self._stats_cache.get(ks)
            if st is None:
                st = self.blocks.stats(ks)
            keep[ks] = st
        self._stats_cache = keep  # drop statistics of kernels no longer used
        self.kernel_sets = list(sets)
        stats = [keep[ks] for ks in sets]
        self.stats_A = np.stack([s.A for s in stats], axis=1)  # (E, n_sets, 3, R, R)
        self.stats_b = np.stack([s.b for s in stats], axis=1)  # (E, n_sets, 3, R)
        self.stats_s = np.stack([s.s for s in stats], axis=1)  # (E, n_sets, 3)
        self.stats_c = np.stack([s.c for s in stats], axis=1)  # (E, n_sets, 3)

    def _solve_alpha(self, z: int) -> None:
        # == solve_coefficients(sum_A, sum_b, prior_var, prior_center), minus the per-call
        # overhead
        rhs = self.sum_b[z] + self.prior_prec * self.prior_center[z]
        precision = self.sum_A[z] + self.prior_prec_eye
        self.alpha[z] = np.linalg.solve(precision, rhs[:, :, None])[:, :, 0]

    def _add(self, e: int, z: int) -> None:
        k = self.kernel_idx[z]
        self.sizes[z] += 1
        self.sum_A[z] += self.stats_A[e, k]
        self.sum_b[z] += self.stats_b[e, k]
        self._solve_alpha(z)
        self.assignment[e] = z

    def _remove(self, e: int, z: int) -> None:
        self.assignment[e] = -1
        self.sizes[z] -= 1
        if self.sizes[z] == 0:
            self.sum_A[z] = 0.0
            self.sum_b[z] = 0.0
            return
        k = self.kernel_idx[z]
        self.sum_A[z] -= self.stats_A[e, k]
        self.sum_b[z] -= self.stats_b[e, k]
        self._solve_alpha(z)

    def _open_slot(self, source: int) -> int:
        """A free slot (growing if none), set up as an empty cluster centred on ``source``."""
        free = np.flatnonzero(self.sizes[: self.capacity] == 0)
        if free.size == 0:
            z = self.capacity
            self.grow(2 * self.capacity)
        else:
            z = int(free[0])
        self.kernel_idx[z] = 0  # the default kernels
        self.source[z] = source
        self.prior_center[z] = self.condition_alpha[source]
        self.sum_A[z] = 0.0
        self.sum_b[z] = 0.0
        return z

    def active_slots(self) -> np.ndarray:
        """Indices of the non-empty slots, ascending."""
        return np.flatnonzero(self.sizes[: self.capacity] > 0)

    # ------------------------------------------------------------------- moves

    def gibbs_step(self, e: int) -> bool:
        """Resample ``z_e`` (seed eq. 22). Returns True if the assignment changed."""
        z_old = int(self.assignment[e])
        if z_old >= 0:
            saved = (self.sum_A[z_old].copy(), self.sum_b[z_old].copy(), self.alpha[z_old].copy())
            self._remove(e, z_old)
        active = self.active_slots()
        k = self.kernel_idx[active]
        ll = loglik_from_stats(
            self.stats_A[e, k],
            self.stats_b[e, k],
            self.stats_s[e, k],
            self.stats_c[e, k],
            self.alpha[active],
        )
        log_p = np.empty(active.size + 1)
        log_p[:-1] = np.log(self.sizes[active]) + ll
        log_p[-1] = self.log_alpha + self.new_cluster_ll[e]
        p = np.exp(log_p - log_p.max())
        cum = np.cumsum(p)
        j = int(np.searchsorted(cum, self.rng.random() * cum[-1], side="right"))
        j = min(j, active.size)
        if j < active.size and active[j] == z_old:  # stays: restore instead of re-solving
            self.sum_A[z_old], self.sum_b[z_old], self.alpha[z_old] = saved
            self.sizes[z_old] += 1
            self.assignment[e] = z_old
            return False
        new_cluster = j == active.size
        z = self._open_slot(int(self.new_cluster_source[e])) if new_cluster else int(active[j])
        self._add(e, z)
        return z != z_old

    # ----------------------------------------------------------------- refits

    def members(self) -> dict[int, np.ndarray]:
        """Member experience indices (sorted) of every non-empty cluster slot."""
        order = np.argsort(self.assignment, kind="stable")
        labels = self.assignment[order]
        cuts = np.flatnonzero(np.diff(labels)) + 1
        out = {}
        for part in np.split(order, cuts):
            if part.size and self.assignment[part[0]] >= 0:
                out[int(self.assignment[part[0]])] = np.sort(part)
        return out

    def refit_coefficients(self, members: dict[int, np.ndarray]) -> None:
        """Recompute the summed statistics from scratch (no drift) and the coefficients."""
        for z, idx in members.items():
            k = self.kernel_idx[z]
            self.sum_A[z] = self.stats_A[idx, k].sum(axis=0)
            self.sum_b[z] = self.stats_b[idx, k].sum(axis=0)
            self._solve_alpha(z)

    def _residual_blocks(
        self, idx: np.ndarray, alpha: np.ndarray, d: int
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Inputs (n_e, q) and residuals ``y - mu`` (n_e,) of dimension ``d`` under
        coefficients ``alpha`` (3, R), of the experiences ``idx``, for the kernel MLE."""
        selected = np.zeros(self.n_experiences, dtype=bool)
        selected[idx] = True
        X_blocks: list[np.ndarray] = []
        r_blocks: list[np.ndarray] = []
        for g in self.blocks.groups:
            m = selected[g.idx]
            if not m.any():
                continue
            res = g.res[d][m] - g.Phi[d][m] @ alpha[d]  # (G', n)
            X_blocks.extend(g.X[m])
            r_blocks.extend(res)
        return X_blocks, r_blocks

    # ------------------------------------------------------- split / merge search

    def _summed_stats(self, idx: np.ndarray, k: int) -> tuple[np.ndarray, ...]:
        """Sums of ``A`` (3, R, R), ``b`` (3, R), ``s``, ``c`` (3,) of experiences ``idx``
        under kernel set ``k``."""
        return (
            self.stats_A[idx, k].sum(axis=0),
            self.stats_b[idx, k].sum(axis=0),
            self.stats_s[idx, k].sum(axis=0),
            self.stats_c[idx, k].sum(axis=0),
        )

    def _best_condition(self, idx: np.ndarray) -> tuple[int, np.ndarray]:
        """The condition that best explains the pooled experiences ``idx`` (plug-in), and
        its coefficients (3, R)."""
        source = int(np.argmax(self.condition_ll[idx].sum(axis=0)))
        return source, self.condition_alpha[source]

    def _posterior_alpha(
        self, sum_A: np.ndarray, sum_b: np.ndarray, center: np.ndarray
    ) -> np.ndarray:
        rhs = sum_b + self.prior_prec * center
        return np.linalg.solve(sum_A + self.prior_prec_eye, rhs[:, :, None])[:, :, 0]

    def collapsed_loglik(self, idx: np.ndarray, k: int) -> float:
        """log p(Y_idx | kernel set k) with the coefficients integrated over their prior
        ``N(center, Lambda)`` (center = the group's best pooled condition); see
        :func:`clusterte.priors.collapsed_loglik`."""
        sum_A, sum_b, sum_s, sum_c = self._summed_stats(idx, k)
        _, center = self._best_condition(idx)
        return collapsed_loglik_from_sums(
            sum_A, sum_b, sum_s, sum_c, center, self.prior_prec_eye, self.log_det_prior_var
        )

    def try_split(self, z: int, idx: np.ndarray, max_iter: int = 10) -> bool:
        """Propose a 2-way split of cluster ``z`` (plug-in 2-means seeded at its worst-fit
        member; kernels stay the cluster's) and accept it if it raises the collapsed
        posterior ``log CRP + sum_c log p(Y_c)``."""
        n = idx.size
        if n < 2:
            return False
        k = int(self.kernel_idx[z])
        member_stats = (
            self.stats_A[idx, k],
            self.stats_b[idx, k],
            self.stats_s[idx, k],
            self.stats_c[idx, k],
        )
        ll = loglik_from_stats(*member_stats, self.alpha[z])
        in_second = np.zeros(n, dtype=bool)
        in_second[int(np.argmin(ll))] = True
        for _ in range(max_iter):
            fits = []
            for part in (~in_second, in_second):
                sum_A, sum_b, _, _ = self._summed_stats(idx[part], k)
                fits.append(self._posterior_alpha(sum_A, sum_b, self._best_condition(idx[part])[1]))
            prefers_second = loglik_from_stats(*member_stats, fits[1]) > loglik_from_stats(
                *member_stats, fits[0]
            )
            if prefers_second.all() or not prefers_second.any():
                return False
            if np.array_equal(prefers_second, in_second):
                break
            in_second = prefers_second
        first, second = idx[~in_second], idx[in_second]
        delta = (
            self.log_alpha
            + gammaln(first.size)
            + gammaln(second.size)
            - gammaln(n)
            + self.collapsed_loglik(first, k)
            + self.collapsed_loglik(second, k)
            - self.collapsed_loglik(idx, k)
        )
        if not delta > 0:
            return False
        z2 = self._open_slot(self._best_condition(second)[0])
        self.kernel_idx[z2] = k
        for slot, group in ((z, first), (z2, second)):
            source, center = self._best_condition(group)
            self.source[slot], self.prior_center[slot] = source, center
            self.sizes[slot] = group.size
            self.assignment[group] = slot
            self.sum_A[slot], self.sum_b[slot], _, _ = self._summed_stats(group, k)
            self._solve_alpha(slot)
        return True

    def try_merge(self, members: dict[int, np.ndarray]) -> bool:
        """Merge the pair of clusters (under the larger one's kernels) that most raises the
        collapsed posterior, if any does."""
        slots = sorted(members)
        own_ll = {z: self.collapsed_loglik(members[z], int(self.kernel_idx[z])) for z in slots}
        best, best_delta = None, 0.0
        for i, z1 in enumerate(slots):
            for z2 in slots[i + 1 :]:
                n1, n2 = members[z1].size, members[z2].size
                larger = z1 if n1 >= n2 else z2
                union = np.sort(np.concatenate([members[z1], members[z2]]))
                delta = (
                    gammaln(n1 + n2)
                    - gammaln(n1)
                    - gammaln(n2)
                    - self.log_alpha
                    + self.collapsed_loglik(union, int(self.kernel_idx[larger]))
                    - own_ll[z1]
                    - own_ll[z2]
                )
                if delta > best_delta:
                    best, best_delta = (larger, z2 if larger == z1 else z1, union), delta
        if best is None:
            return False
        larger, smaller, union = best
        self.sizes[smaller] = 0
        self.sum_A[smaller] = 0.0
        self.sum_b[smaller] = 0.0
        source, center = self._best_condition(union)
        self.source[larger], self.prior_center[larger] = source, center
        self.sizes[larger] = union.size
        self.assignment[union] = larger
        self.sum_A[larger], self.sum_b[larger], _, _ = self._summed_stats(
            union, int(self.kernel_idx[larger])
        )
        self._solve_alpha(larger)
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
            self.source[z] = int(np.argmax(self.condition_ll[idx].sum(axis=0)))
            self.prior_center[z] = self.condition_alpha[self.source[z]]
        self.refit_coefficients(members)
        t0 = time.perf_counter()
        if not fit_kernels or not members:
            return 0.0
        max_members = self.cfg.mle_max_experiences
        new_sets: dict[int, tuple] = {}
        for z, idx in members.items():
            fit_idx = idx
            if max_members is not None and idx.size > max_members:  # those of lowest priority
                by_priority = np.argsort(self.mle_priority[idx], kind="stable")
                fit_idx = np.sort(idx[by_priority[:max_members]])
            old = self.kernel_sets[self.kernel_idx[z]]
            kernels = []
            for d in range(D_OUT):
                X_blocks, r_blocks = self._residual_blocks(fit_idx, self.alpha[z], d)
                if not r_blocks:
                    kernels.append(old[d])
                    continue
                k_new = fit_kernel(
                    self.cfg.kernel_kind,
                    X_blocks,
                    r_blocks,
                    theta0=old[d].theta,
                    bounds=self.theta_bounds,
                    n_restarts=self.cfg.mle_restarts,
                    rng=self.rng,
                )
                if (
                    k_new.kind == old[d].kind
                    and np.max(np.abs(k_new.theta - old[d].theta)) < self.cfg.kernel_tol
                ):
                    k_new = old[d]  # negligible change: keep it, reuse cached statistics
                kernels.append(k_new)
            new_sets[z] = tuple(kernels)
        seconds = time.perf_counter() - t0
        sets = [self.default_kernels]
        for z in sorted(new_sets):
            if new_sets[z] not in sets:
                sets.append(new_sets[z])
        self.set_kernel_sets(sets)
        self.kernel_idx[:] = 0
        for z, kernels in new_sets.items():
            self.kernel_idx[z] = sets.index(kernels)
        self.refit_coefficients(members)
        return seconds

    # --------------------------------------------------------------- scoring

    def log_joint(self) -> tuple[float, float, float]:
        """(log joint, log CRP prior, log likelihood) of the current state."""
        z = self.assignment
        if self.n_experiences == 0:
            return 0.0, 0.0, 0.0
        k = self.kernel_idx[z]
        every = np.arange(self.n_experiences)
        ll = loglik_from_stats(
            self.stats_A[every, k],
            self.stats_b[every, k],
            self.stats_s[every, k],
            self.stats_c[every, k],
            self.alpha[z],
        )
        log_prior = log_crp_prior(self.sizes[self.active_slots()], float(np.exp(self.log_alpha)))
        log_lik = float(ll.sum())
        return log_prior + log_lik, log_prior, log_lik

    def snapshot(self) -> dict:
        """Copy of the state: ``assign`` (E,) slot per experience and, per active slot,
        ``(alpha (3, R), kernels, source, size)``."""
        active = self.active_slots()
        return {
            "assign": self.assignment.copy(),
            "clusters": {
                int(z): (
                    self.alpha[z].copy(),
                    self.kernel_sets[self.kernel_idx[z]],
                    int(self.source[z]),
                    int(self.sizes[z]),
                )
                for z in active
            },
        }
