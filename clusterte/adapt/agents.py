"""Adaptation agents: every method shares the planner and differs only in its outcome model.

An agent predicts the outcome (dx, dy, dyaw) of every repertoire policy and learns from the
outcomes of the policies it executes. All agents here are mixtures of per-dimension GPs over
the policies' features; a single-component mixture is RTE's GP.

- ``no_adapt``: the intact simulated outcomes, never updated.
- ``rte``: one GP per dim, prior mean = intact outcome, fixed kernel (Chatzilygeroudis 2018).
- ``aprol``: priors = the simulated conditions' outcomes (and the intact one); at each step the
  prior whose GP gives the observations the highest marginal likelihood is used alone (APROL's
  selection rule, Kaushik et al. 2020, with our simulated conditions in place of repertoires).
- ``sim_mixture``: the same priors as aprol, mixed with weights p(D | c) / C (seed eq. 25-27).
- ``proposed``: one component per fleet cluster (prior mean and kernel from the cluster model),
  weights p(D | c) N_c / N (seed eqs. 26-28), plus the intact prior as one more component.
- ``oracle``: prior = the test condition's own outcomes (an upper bound).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clusterte.gp import GaussianProcess, Kernel

D_OUT = 3


@dataclass(frozen=True)
class Component:
    """One prior: mean over all policies (K, 3), a kernel per dim, a prior log weight."""

    mean: np.ndarray
    kernels: tuple[Kernel, ...]
    log_weight: float = 0.0
    label: str = ""


class MixtureAgent:
    """A mixture of GP posteriors; ``select="argmax"`` uses the most likely component alone."""

    def __init__(
        self,
        name: str,
        components: list[Component],
        features: np.ndarray,
        select: str = "mixture",
        learn: bool = True,
    ):
        if not components:
            raise ValueError("an agent needs at least one prior component")
        if select not in ("mixture", "argmax"):
            raise ValueError(f"unknown selection rule {select!r}")
        self.name, self.select, self.learn = name, select, learn
        self.components = components
        self.gps = [
            [GaussianProcess(c.kernels[d], features, c.mean[:, d]) for d in range(D_OUT)]
            for c in components
        ]
        self.noise = np.array(
            [[c.kernels[d].noise_var for d in range(D_OUT)] for c in components]
        )  # (C, 3)
        self.log_prior = np.array([c.log_weight for c in components], dtype=float)
        self.n_obs = 0

    def log_evidence(self) -> np.ndarray:
        """(C,) log p(D | c) of the robot's own observations under each component."""
        return (
            np.array([sum(gp.log_marginal() for gp in gps) for gps in self.gps])
            if self.n_obs
            else np.zeros(len(self.gps))
        )

    def weights(self) -> np.ndarray:
        """(C,) posterior component probabilities (seed eq. 26)."""
        logp = self.log_prior + self.log_evidence()
        if self.select == "argmax":
            w = np.zeros(len(logp))
            w[int(np.argmax(logp))] = 1.0
            return w
        w = np.exp(logp - logp.max())
        return w / w.sum()

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Mixture predictive (seed eq. 25): mean (K, 3) and variance (K, 3) of the outcome."""
        w = self.weights()
        mean = np.zeros_like(self.components[0].mean)
        second = np.zeros_like(mean)
        for c in np.flatnonzero(w > 1e-12):
            m = np.empty_like(mean)
            v = np.empty_like(mean)
            for d, gp in enumerate(self.gps[c]):
                m[:, d], v[:, d] = gp.predict()
            v += self.noise[c]
            mean += w[c] * m
            second += w[c] * (v + m**2)
        return mean, np.maximum(second - mean**2, 1e-12)

    def observe(self, policy_id: int, outcome: np.ndarray) -> None:
        if not self.learn:
            return
        outcome = np.asarray(outcome, dtype=float)
        if outcome.shape != (D_OUT,) or not np.all(np.isfinite(outcome)):
            return  # an invalid rollout teaches nothing about the outcome model
        for gps in self.gps:
            for d, gp in enumerate(gps):
                gp.observe(int(policy_id), float(outcome[d]))
        self.n_obs += 1


def kernels_from(
    kind: str, lengthscale: float, q: int, signal_var, noise_var
) -> tuple[Kernel, ...]:
    sv = np.broadcast_to(np.asarray(signal_var, float), (D_OUT,))
    nv = np.broadcast_to(np.asarray(noise_var, float), (D_OUT,))
    return tuple(
        Kernel(kind, np.full(q, lengthscale), float(sv[d]), float(nv[d])) for d in range(D_OUT)
    )


def single_prior_agent(
    name: str, mean: np.ndarray, kernels, features, learn: bool = True
) -> MixtureAgent:
    return MixtureAgent(name, [Component(mean, tuple(kernels), 0.0, name)], features, learn=learn)


def condition_components(intact: np.ndarray, sim_outcomes: np.ndarray, kernels) -> list[Component]:
    """The intact outcome and each simulated condition's outcomes (no NaN), equally weighted."""
    means = [intact, *sim_outcomes]
    return [
        Component(m, tuple(kernels), 0.0, "intact" if i == 0 else f"sim{i - 1}")
        for i, m in enumerate(means)
    ]


def proposed_components(
    cluster_means: np.ndarray,
    cluster_kernels,
    cluster_weights: np.ndarray,
    intact: np.ndarray,
    intact_kernels,
    intact_weight: float,
) -> list[Component]:
    """Fleet clusters (weights N_c / N scaled by 1 - w0) plus the intact prior with weight w0.

    The intact component lets a robot whose situation no cluster explains fall back to RTE.
    """
    w = np.asarray(cluster_weights, float)
    w = (1.0 - intact_weight) * w / w.sum() if len(w) else w
    comps = [
        Component(
            cluster_means[c],
            tuple(cluster_kernels[c]),
            float(np.log(max(w[c], 1e-300))),
            f"cluster{c}",
        )
        for c in range(len(w))
    ]
    if intact_weight > 0 or not comps:
        comps.append(
            Component(
                intact,
                tuple(intact_kernels),
                float(np.log(max(intact_weight, 1e-300))) if comps else 0.0,
                "intact",
            )
        )
    return comps
