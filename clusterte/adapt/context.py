"""Everything an agent needs, in one picklable bundle, and the factory of every method's agent."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clusterte._io import atomic_write
from clusterte.adapt.agents import (
    MixtureAgent,
    condition_components,
    kernels_from,
    proposed_components,
    single_prior_agent,
)
from clusterte.methods import METHODS
from clusterte.priors import ClusterModel


@dataclass
class AdaptationContext:
    params: np.ndarray  # (K, 36) repertoire policies
    intact: np.ndarray  # (K, 3) intact outcomes
    sim_outcomes: np.ndarray  # (M, K, 3) outcomes in the simulated (training) conditions
    vectors: np.ndarray  # (3, r, K) SVD basis
    rte_kernel: dict  # KernelConfig dump (RTE's fixed kernel on the 2-D descriptor)
    cluster_kernel: dict  # KernelConfig dump (default kernel of the cluster / sim priors)
    features_kind: str = "descriptor"
    intact_prior_weight: float = 0.05

    @property
    def K(self) -> int:
        return len(self.intact)

    def filled(self, outcomes: np.ndarray) -> np.ndarray:
        """``outcomes`` (..., K, 3) with invalid rollouts (NaN) replaced by the intact outcome."""
        return np.where(np.isfinite(outcomes), outcomes, self.intact)

    def sim_outcomes_filled(self) -> np.ndarray:
        """(M, K, 3) simulated outcomes with invalid rollouts replaced by the intact outcome."""
        return self.filled(self.sim_outcomes)

    def descriptor(self) -> np.ndarray:
        return self.intact[:, :2].copy()

    def features(self) -> np.ndarray:
        """GP inputs of the cluster priors: the intact descriptor or the SVD loadings."""
        if self.features_kind == "descriptor":
            return self.descriptor()
        coords = np.concatenate([self.vectors[d].T for d in range(3)], axis=1)
        return coords * np.sqrt(self.K)  # unit-norm vectors -> O(1) loadings

    def kernels(self, which: str, q: int):
        k = self.rte_kernel if which == "rte" else self.cluster_kernel
        return kernels_from(k["kind"], k["lengthscale"], q, k["signal_var"], k["noise_var"])

    def save(self, path: Path | str) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "rte_kernel": self.rte_kernel,
            "cluster_kernel": self.cluster_kernel,
            "features_kind": self.features_kind,
            "intact_prior_weight": self.intact_prior_weight,
        }
        atomic_write(
            path,
            lambda fh: np.savez(
                fh,
                params=self.params,
                intact=self.intact,
                sim_outcomes=self.sim_outcomes,
                vectors=self.vectors,
                meta=json.dumps(meta),
            ),
        )

    @classmethod
    def load(cls, path: Path | str) -> AdaptationContext:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            return cls(z["params"], z["intact"], z["sim_outcomes"], z["vectors"], **meta)

    def make_agent(
        self,
        method: str,
        model: ClusterModel | None = None,
        oracle_outcomes: np.ndarray | None = None,
    ) -> MixtureAgent:
        desc = self.descriptor()
        rte_k = self.kernels("rte", 2)
        if method == "no_adapt":
            return single_prior_agent(method, self.intact, rte_k, desc, learn=False)
        if method == "rte":
            return single_prior_agent(method, self.intact, rte_k, desc)
        if method == "oracle":
            if oracle_outcomes is None:
                raise ValueError("the oracle needs the test condition's outcomes")
            return single_prior_agent(
                method,
                self.filled(oracle_outcomes),
                rte_k,
                desc,
            )
        feats = self.features()
        if method in ("aprol", "sim_mixture"):
            comps = condition_components(
                self.intact, self.sim_outcomes_filled(), self.kernels("cluster", feats.shape[1])
            )
            return MixtureAgent(
                method, comps, feats, select="argmax" if method == "aprol" else "mixture"
            )
        if method == "proposed":
            if model is None or model.n_clusters == 0:
                comps = proposed_components(
                    np.zeros((0, self.K, 3)),
                    [],
                    np.zeros(0),
                    self.intact,
                    self.kernels("cluster", feats.shape[1]),
                    1.0,
                )
            else:
                means = model.prior_means(self.intact, self.vectors)
                comps = proposed_components(
                    means,
                    [c.kernels for c in model.clusters],
                    model.weights,
                    self.intact,
                    self.kernels("cluster", feats.shape[1]),
                    self.intact_prior_weight,
                )
            return MixtureAgent(method, comps, feats)
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
