"""Sub-clusters of a cluster and the observations they pool (seed §5).

A sub-cluster is a set of experiences of one cluster taken to come from the *same*
environment: they share one latent outcome function ``f ~ GP(mu_c, k_c)`` (the cluster's
prior mean and kernel), instead of one function each (seed Fig. 1). Its observations are
pooled per policy: ``n_p`` observations of policy ``p`` with iid noise ``sigma^2`` tell the
GP exactly what their mean does with noise ``sigma^2 / n_p``, so the pooled data are the
distinct policies, their mean outcome and their count.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from clusterte.priors._experience import D_OUT, Experience

__all__ = ["PooledData", "Subcluster"]


@dataclass(frozen=True, eq=False)
class PooledData:
    """Observations of several experiences, pooled per policy.

    Parameters
    ----------
    policy_ids : int array of shape (n,)
        Distinct policies, ascending.
    mean : array of shape (n, 3)
        Mean observed outcome of each.
    count : int array of shape (n,)
        Number of observations behind each mean (>= 1).
    """

    policy_ids: np.ndarray
    mean: np.ndarray
    count: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.policy_ids, dtype=np.int64).reshape(-1)
        m = np.asarray(self.mean, dtype=float).reshape(-1, D_OUT)
        c = np.asarray(self.count, dtype=np.int64).reshape(-1)
        if not (len(p) == len(m) == len(c)):
            raise ValueError(
                f"policy_ids ({len(p)}), mean ({len(m)}) and count ({len(c)}) differ in length"
            )
        if len(c) and c.min() < 1:
            raise ValueError("every pooled policy needs at least one observation")
        if len(np.unique(p)) != len(p):
            raise ValueError("pooled policy ids must be distinct")
        if not np.all(np.isfinite(m)):
            raise ValueError("pooled means must be finite")
        object.__setattr__(self, "policy_ids", p)
        object.__setattr__(self, "mean", m)
        object.__setattr__(self, "count", c)

    @classmethod
    def from_experiences(cls, experiences: Sequence[Experience]) -> PooledData:
        """Pool the finite observations of ``experiences`` per policy."""
        ids = [e.policy_ids for e in experiences]
        ys = [e.outcomes for e in experiences]
        if not ids:
            return cls(np.zeros(0, np.int64), np.zeros((0, D_OUT)), np.zeros(0, np.int64))
        p, y = np.concatenate(ids), np.concatenate(ys)
        ok = np.all(np.isfinite(y), axis=1)
        p, y = p[ok], y[ok]
        uniq, inverse, count = np.unique(p, return_inverse=True, return_counts=True)
        sums = np.zeros((len(uniq), D_OUT))
        np.add.at(sums, inverse, y)
        return cls(uniq, sums / count[:, None], count)

    @property
    def n(self) -> int:
        """Number of distinct policies ``n``."""
        return int(len(self.policy_ids))

    @property
    def n_observations(self) -> int:
        """Number of observations pooled."""
        return int(self.count.sum())

    def noise_var(self, noise_var: np.ndarray, between_var: np.ndarray | None = None) -> np.ndarray:
        """Noise variance of each pooled mean, shape (n, 3), for per-observation
        ``noise_var`` (3,).

        ``between_var`` (3,): the variance between robots of one sub-cluster around their
        shared function, added to every mean (``noise / count + tau^2``): however many robots
        observed a policy, a new robot's own outcome differs from their mean by at least that.
        """
        var = np.asarray(noise_var, dtype=float)[None, :] / self.count[:, None]
        if between_var is not None:
            var = var + np.asarray(between_var, dtype=float)[None, :]
        return var


@dataclass(frozen=True, eq=False)
class Subcluster:
    """One sub-cluster of a cluster.

    Parameters
    ----------
    cluster : int
        Index of its cluster in :attr:`ClusterModel.clusters`.
    members : tuple of str
        Ids of its experiences.
    pooled_members : tuple of str
        The members whose observations :attr:`pooled` holds (at most ``max_pooled``).
    pooled : PooledData
    weight : float
        ``N_s / (N_c + alpha)``: the CRP probability that a new experience of the cluster
        joins it (the cluster's remaining ``alpha / (N_c + alpha)`` is a new sub-cluster).
    """

    cluster: int
    members: tuple[str, ...]
    pooled_members: tuple[str, ...]
    pooled: PooledData
    weight: float

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Subcluster):
            return NotImplemented
        return (
            self.cluster == other.cluster
            and self.members == other.members
            and self.pooled_members == other.pooled_members
            and self.weight == other.weight
            and np.array_equal(self.pooled.policy_ids, other.pooled.policy_ids)
            and np.array_equal(self.pooled.mean, other.pooled.mean)
            and np.array_equal(self.pooled.count, other.pooled.count)
        )

    __hash__ = None  # type: ignore[assignment]
