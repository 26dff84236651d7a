"""Everything an agent needs, in one picklable bundle, and the factory of every method's agent."""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from clusterte._io import atomic_write
from clusterte.adapt.agents import (
    Component,
    MixtureAgent,
    condition_components,
    kernels_from,
    subcluster_components,
    with_sim_fallback,
)
from clusterte.gp import Kernel
from clusterte.methods import MethodInputs, method_spec
from clusterte.priors import ClusterModel


@dataclass(frozen=True)
class OraclePrior:
    """A test condition's own outcomes: the oracles' prior.

    Parameters
    ----------
    outcomes : array of shape (K, 3)
        From a reset (``oracle``) or the mean over reset-free chains (``oracle_rf``);
        non-finite entries are treated as a zero move.
    noise_var : array of shape (3,)
        The condition's measured reset-free noise variance per dim.
    """

    outcomes: np.ndarray
    noise_var: np.ndarray

    def save(self, path: Path | str) -> Path:
        """Write one ``.npz`` atomically (creating its directory); returns ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(
            path, lambda fh: np.savez(fh, outcomes=self.outcomes, noise_var=self.noise_var)
        )
        return path

    @classmethod
    def load(cls, path: Path | str) -> OraclePrior:
        with np.load(path) as z:
            return cls(z["outcomes"], z["noise_var"])


@dataclass(frozen=True)
class FleetKernels:
    """Kernels learned from the fleet for priors whose means stay fixed (issue #22).

    Parameters
    ----------
    rte : tuple of 3 Kernel
        ``rte_fleet``: on the 2-D intact descriptor, residuals from the intact outcome.
    sim : tuple of 3 Kernel
        ``sim_mixture_fleet``: on the cluster priors' features, shared by the intact and every
        simulated condition's prior.
    """

    rte: tuple[Kernel, ...]
    sim: tuple[Kernel, ...]

    def to_json(self) -> dict:
        return {
            name: [
                {
                    "kind": k.kind,
                    "lengthscales": k.lengthscales.tolist(),
                    "signal_var": k.signal_var,
                    "noise_var": k.noise_var,
                }
                for k in kernels
            ]
            for name, kernels in ((f.name, getattr(self, f.name)) for f in fields(self))
        }

    def save(self, path: Path | str) -> Path:
        """Write one JSON file atomically (creating its directory); returns ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(self.to_json(), indent=2, sort_keys=True)
        atomic_write(path, lambda fh: fh.write(text.encode()))
        return path

    @classmethod
    def load(cls, path: Path | str) -> FleetKernels:
        data = json.loads(Path(path).read_text())

        def kernels(name: str) -> tuple[Kernel, ...]:
            return tuple(
                Kernel(k["kind"], np.asarray(k["lengthscales"]), k["signal_var"], k["noise_var"])
                for k in data[name]
            )

        return cls(*(kernels(f.name) for f in fields(cls)))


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
    # Measured reset-free observation noise variance per dim (clusterte.sim.reset_free); None:
    # the kernels' configured noise_var.
    intact_noise: np.ndarray | None = None  # (3,)
    sim_noise: np.ndarray | None = None  # (M, 3)
    # The deployed robots' odometry sds (m, m, rad), ``reality.odometry_noise``: the sensor spec
    # every method knows. Its variance is added to every measured noise (simulated chains have
    # exact odometry); the fleet-fitted kernels learn it from the robots' data instead.
    odometry_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def K(self) -> int:
        return len(self.intact)

    @staticmethod
    def filled(outcomes: np.ndarray) -> np.ndarray:
        """``outcomes`` (..., K, 3) with non-finite entries replaced by a zero move.

        A flipped rollout keeps its measured displacement (flips are data: where the robot
        ended up); only a rollout whose pose went non-finite has none, and then the robot is
        put back where it started, which is what a zero move predicts.
        """
        return np.where(np.isfinite(outcomes), outcomes, 0.0)

    def sim_outcomes_filled(self) -> np.ndarray:
        """(M, K, 3) simulated outcomes, non-finite rollouts as a zero move."""
        return self.filled(self.sim_outcomes)

    def descriptor(self) -> np.ndarray:
        return self.intact[:, :2].copy()

    def features(self) -> np.ndarray:
        """GP inputs of the cluster priors: the intact descriptor or the SVD loadings."""
        if self.features_kind == "descriptor":
            return self.descriptor()
        coords = np.concatenate([self.vectors[d].T for d in range(3)], axis=1)
        return coords * np.sqrt(self.K)  # unit-norm vectors -> O(1) loadings

    def odometry_var(self) -> np.ndarray:
        """Variance (3,) of the deployed robots' odometry noise per dim."""
        return np.asarray(self.odometry_noise, float) ** 2

    @staticmethod
    def _kernels(config: dict, q: int, noise_var: np.ndarray | None, odometry: np.ndarray):
        noise = (
            config["noise_var"] if noise_var is None else np.asarray(noise_var, float) + odometry
        )
        return kernels_from(config["kind"], config["lengthscale"], q, config["signal_var"], noise)

    def rte_kernels(self, noise_var: np.ndarray | None = None, q: int = 2):
        """Three kernels of RTE's configuration on the ``q``-D descriptor.

        ``noise_var`` (3,), a measured (simulated, exact-odometry) noise, if given replaces the
        configured noise variances, plus :meth:`odometry_var`.
        """
        return self._kernels(self.rte_kernel, q, noise_var, self.odometry_var())

    def cluster_kernels(self, q: int, noise_var: np.ndarray | None = None):
        """Three kernels of the cluster priors' configuration on ``q`` inputs (``noise_var``
        as in :meth:`rte_kernels`)."""
        return self._kernels(self.cluster_kernel, q, noise_var, self.odometry_var())

    def sim_noise_of(self, m: int) -> np.ndarray | None:
        """Measured noise (3,) of simulated condition ``m``, or None."""
        return None if self.sim_noise is None else self.sim_noise[m]

    def save(self, path: Path | str) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "rte_kernel": self.rte_kernel,
            "cluster_kernel": self.cluster_kernel,
            "features_kind": self.features_kind,
            "intact_prior_weight": self.intact_prior_weight,
            "odometry_noise": list(self.odometry_noise),
        }
        noise = {}
        if self.intact_noise is not None and self.sim_noise is not None:
            noise = {"intact_noise": self.intact_noise, "sim_noise": self.sim_noise}
        atomic_write(
            path,
            lambda fh: np.savez(
                fh,
                params=self.params,
                intact=self.intact,
                sim_outcomes=self.sim_outcomes,
                vectors=self.vectors,
                meta=json.dumps(meta),
                **noise,
            ),
        )

    @classmethod
    def load(cls, path: Path | str) -> AdaptationContext:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            meta["odometry_noise"] = tuple(meta.get("odometry_noise", (0.0, 0.0, 0.0)))
            noise = {k: z[k] for k in ("intact_noise", "sim_noise") if k in z.files}
            return cls(z["params"], z["intact"], z["sim_outcomes"], z["vectors"], **meta, **noise)

    def simulated_components(self, q: int) -> list[Component]:
        """``sim_mixture``'s priors: the intact outcome and each simulated condition, each with
        the configured cluster kernel on ``q`` inputs and its own measured noise."""
        return condition_components(
            self.intact,
            self.sim_outcomes_filled(),
            [
                self.cluster_kernels(q, noise)
                for noise in [self.intact_noise]
                + [self.sim_noise_of(m) for m in range(len(self.sim_outcomes))]
            ],
        )

    def cluster_priors(self, model: ClusterModel) -> tuple[np.ndarray, list]:
        """Each cluster's prior mean (C, K, 3), on the model's basis (its fine-tuned one, if it
        has one) or the context's, and its three kernels."""
        vectors = self.vectors if model.vectors is None else model.vectors
        return model.prior_means(self.intact, vectors), [c.kernels for c in model.clusters]

    def calibrated_components(self, model: ClusterModel, tau_scale: float) -> list[Component]:
        """``proposed_cal``'s components: clusters x sub-clusters whose pooled means carry a
        between-robot variance ``tau_scale`` times their cluster's noise, cluster ``c`` weighted ``N_c / (N + alpha)`` and the DP's
        new-situation mass ``alpha / (N + alpha)`` shared by the simulated library (the
        intact prior and every simulated condition). ``alpha``: the model's DP concentration
        (the configured ``intact_prior_weight`` as the mass if it has none)."""
        q = self.features().shape[1]
        intact_k = self.cluster_kernels(q, self.intact_noise)
        simulated = self.simulated_components(q)
        if model.n_clusters == 0:
            return with_sim_fallback([], simulated, 1.0)
        n = float(sum(len(c.members) for c in model.clusters))
        alpha = float(model.dp_alpha)
        new = alpha / (n + alpha) if np.isfinite(alpha) and alpha > 0 else self.intact_prior_weight
        comps = subcluster_components(
            *self.cluster_priors(model),
            model.weights,
            model.subclusters,
            model.subcluster_alpha,
            self.intact,
            intact_k,
            new,
            tau_scale,
        )
        return with_sim_fallback(comps, simulated, new)

    def make_agent(
        self,
        method: str,
        model: ClusterModel | None = None,
        oracle: OraclePrior | None = None,
        fleet_kernels: FleetKernels | None = None,
    ) -> MixtureAgent:
        """The agent of ``method``, built by its registry entry (:mod:`clusterte.methods`).

        Parameters
        ----------
        method : a registered method (:func:`clusterte.methods.method_names`).
        model : the fleet's cluster model (a fleet method), or the model of an attribution
            baseline: one pooled cluster (``fleet_pooled``), the clusters of the hidden
            situations (``proposed_truth``), the clusters with one singleton sub-cluster per
            experience (``fleet_experiences``).
        oracle : the test condition's own outcomes and noise (the oracles).
        fleet_kernels : kernels learned from the fleet (the ``KERNELS`` fleet priors).
        """
        spec = method_spec(method)
        return spec.build(self, method, MethodInputs(model, oracle, fleet_kernels))
