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
- ``proposed_sub``: one component per sub-cluster (seed §5): the cluster's GP conditioned on the
  sub-cluster's pooled fleet observations, weight N_c / N * N_s / (N_c + alpha), and per cluster
  its plain prior for a new sub-cluster (weight N_c / N * alpha / (N_c + alpha)): a robot starts
  from what the fleet observed and falls back to the prior when that fails to explain it.
- ``proposed_hybrid``: ``proposed_sub`` with ``sim_mixture``'s components as its fallback: the
  prior mass ``w0`` that ``proposed`` gives the intact prior is shared equally by the intact
  prior and every simulated condition (:func:`with_sim_fallback`).
- ``proposed_ft``, ``proposed_ft_sub``: the same on the model clustered with the basis fine-tuned
  on fleet outcomes (:mod:`clusterte.basis_finetune`).
- ``oracle``: prior = the test condition's own outcomes from a reset (the positive control).
- ``oracle_rf``: prior = each policy's mean outcome over reset-free chains in the test condition.

Both oracles use the GP inputs of ``proposed`` and the configured cluster kernel (the one its
clusters start from; the clusters then learn their own hyperparameters, the oracles do not:
prior and hyperparameters both differ). Every fixed-kernel
prior's observation noise is the measured reset-free spread of its condition when the context
holds it (:mod:`clusterte.sim.reset_free`) plus the variance of the deployed robots' odometry
(``reality.odometry_noise``, the sensor spec every method knows); the fleet's kernels learn
theirs from fleet data, which carry that odometry.

:class:`MixtureAgent` implements :class:`~clusterte.adapt.Agent`; the factory that builds
each method's agent is :meth:`clusterte.adapt.context.AdaptationContext.make_agent`.
Shapes: ``K`` policies, ``q`` GP input features, ``C`` components.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clusterte.gp import GaussianProcess, Kernel
from clusterte.priors import PooledData, Subcluster

__all__ = [
    "Component",
    "MixtureAgent",
    "condition_components",
    "experience_components",
    "kernels_from",
    "proposed_components",
    "single_prior_agent",
    "subcluster_components",
    "with_sim_fallback",
]

D_OUT = 3


@dataclass(frozen=True)
class Component:
    """One prior of a mixture.

    Parameters
    ----------
    mean : array of shape (K, 3)
        Prior mean of the outcome of every policy.
    kernels : tuple of 3 Kernel
        One per output dimension.
    log_weight : float, default=0.0
        Prior log weight (unnormalised).
    label : str, default=""
    pooled : PooledData, optional
        Fleet observations the prior is conditioned on before the robot's own (a sub-cluster's
        posterior); its evidence is then ``p(robot's data | pooled)``.
    between_var : array of shape (3,), optional
        Between-robot variance added to every pooled mean's noise
        (:meth:`~clusterte.priors.PooledData.noise_var`); None: the pooled robots are taken
        to be one robot.
    """

    mean: np.ndarray
    kernels: tuple[Kernel, ...]
    log_weight: float = 0.0
    label: str = ""
    pooled: PooledData | None = None
    between_var: np.ndarray | None = None


class MixtureAgent:
    """A mixture of GP posteriors; ``select="argmax"`` uses the most likely component alone.

    Implements :class:`~clusterte.adapt.Agent` (and its optional ``weights``).

    Parameters
    ----------
    name : str
        The method's name.
    components : list of C Component
        At least one.
    features : array of shape (K, q)
        GP inputs of the policies (``q`` = the kernels' input dimension).
    select : {"mixture", "argmax"}, default="mixture"
    learn : bool, default=True
        False: :meth:`observe` is a no-op (the prior stays the prediction).
    temper : float, default=1.0
        Power of the evidence in the weights, ``w_c ~ prior_c * p(D | c) ** temper`` in
        (0, 1]: below 1 the mixture commits more slowly to the component that explains the
        first few observations best (tempered, or "safe", Bayes).
    """

    def __init__(
        self,
        name: str,
        components: list[Component],
        features: np.ndarray,
        select: str = "mixture",
        learn: bool = True,
        temper: float = 1.0,
    ):
        if not components:
            raise ValueError("an agent needs at least one prior component")
        if select not in ("mixture", "argmax"):
            raise ValueError(f"unknown selection rule {select!r}")
        if not 0.0 < temper <= 1.0:
            raise ValueError(f"temper must be in (0, 1]; got {temper}")
        self.name, self.select, self.learn, self.temper = name, select, learn, float(temper)
        self.components = components
        self.gps = [
            [GaussianProcess(c.kernels[d], features, c.mean[:, d]) for d in range(D_OUT)]
            for c in components
        ]
        self.noise = np.array(
            [[c.kernels[d].noise_var for d in range(D_OUT)] for c in components]
        )  # (C, 3)
        self.log_prior = np.array([c.log_weight for c in components], dtype=float)
        self._pooled_lml = np.zeros(len(components))
        for c, comp in enumerate(components):
            if comp.pooled is not None and comp.pooled.n:
                noise = comp.pooled.noise_var(self.noise[c], comp.between_var)
                for d, gp in enumerate(self.gps[c]):
                    for j, i in enumerate(comp.pooled.policy_ids):
                        gp.observe(int(i), float(comp.pooled.mean[j, d]), float(noise[j, d]))
                self._pooled_lml[c] = sum(gp.log_marginal() for gp in self.gps[c])
        self.n_obs = 0

    def log_evidence(self) -> np.ndarray:
        """Log evidence ``log p(D | c)`` of the robot's own observations, shape (C,) (given a
        component's pooled fleet observations, if it has any)."""
        return (
            np.array([sum(gp.log_marginal() for gp in gps) for gps in self.gps]) - self._pooled_lml
            if self.n_obs
            else np.zeros(len(self.gps))
        )

    def weights(self) -> np.ndarray:
        """Posterior component probabilities (seed eq. 26; the evidence to the power
        ``temper``), shape (C,); one-hot for ``select="argmax"``."""
        evidence = self.log_evidence()
        logp = self.log_prior + (evidence if self.temper == 1.0 else self.temper * evidence)
        if self.select == "argmax":
            w = np.zeros(len(logp))
            w[int(np.argmax(logp))] = 1.0
            return w
        w = np.exp(logp - logp.max())
        return w / w.sum()

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Mixture predictive of every policy's outcome (seed eq. 25).

        Returns
        -------
        mean : ndarray of shape (K, 3)
        var : ndarray of shape (K, 3)
            Including each component's observation noise; at least 1e-12.
        """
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
        """Condition every component's GPs on ``outcome`` (3,) of policy ``policy_id``.

        A no-op if ``learn`` is False or ``outcome`` is not 3 finite numbers.
        """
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
    """Three isotropic kernels, one per output dimension.

    Parameters
    ----------
    kind : {"matern52", "se"}
    lengthscale : float
        The same length scale for all ``q`` features.
    q : int
    signal_var, noise_var : float or array-like of shape (3,)

    Returns
    -------
    tuple of 3 Kernel
    """
    sv = np.broadcast_to(np.asarray(signal_var, float), (D_OUT,))
    nv = np.broadcast_to(np.asarray(noise_var, float), (D_OUT,))
    return tuple(
        Kernel(kind, np.full(q, lengthscale), float(sv[d]), float(nv[d])) for d in range(D_OUT)
    )


def single_prior_agent(
    name: str, mean: np.ndarray, kernels, features, learn: bool = True
) -> MixtureAgent:
    """A one-component agent (RTE's GP): prior ``mean`` (K, 3), 3 ``kernels``, ``features``
    (K, q)."""
    return MixtureAgent(name, [Component(mean, tuple(kernels), 0.0, name)], features, learn=learn)


def condition_components(intact: np.ndarray, sim_outcomes: np.ndarray, kernels) -> list[Component]:
    """The intact outcome and each simulated condition's outcomes, equally weighted.

    Parameters
    ----------
    intact : array of shape (K, 3)
    sim_outcomes : array of shape (M, K, 3)
        No NaN (fill invalid rollouts first).
    kernels : sequence of 3 Kernel, or a sequence of M + 1 of them
        Shared by every component, or one triple per component (intact first), e.g. with
        each condition's measured noise.

    Returns
    -------
    list of M + 1 Component
        Labels ``"intact"``, ``"sim0"``, ...
    """
    means = [intact, *sim_outcomes]
    if len(kernels) and isinstance(kernels[0], Kernel):
        kernels = [kernels] * len(means)
    if len(kernels) != len(means):
        raise ValueError(f"need 1 or {len(means)} kernel triples; got {len(kernels)}")
    return [
        Component(m, tuple(k), 0.0, "intact" if i == 0 else f"sim{i - 1}")
        for i, (m, k) in enumerate(zip(means, kernels, strict=True))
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

    Parameters
    ----------
    cluster_means : array of shape (C, K, 3)
    cluster_kernels : sequence of C sequences of 3 Kernel
    cluster_weights : array of shape (C,)
        ``N_c / N`` (renormalised here).
    intact : array of shape (K, 3)
    intact_kernels : sequence of 3 Kernel
    intact_weight : float
        ``w0``; the intact component is left out if 0 and there are clusters.

    Returns
    -------
    list of Component
        ``"cluster<c>"`` components, then ``"intact"``.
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


def subcluster_components(
    cluster_means: np.ndarray,
    cluster_kernels,
    cluster_weights: np.ndarray,
    subclusters: list[Subcluster],
    alpha: float,
    intact: np.ndarray,
    intact_kernels,
    intact_weight: float,
    between_scale: float = 0.0,
) -> list[Component]:
    """Clusters x sub-clusters (seed §5), plus the intact prior with weight ``w0``.

    Cluster ``c`` (weight ``w_c = (1 - w0) N_c / N``) contributes one component per
    sub-cluster ``s``: its prior conditioned on the pooled observations of ``s``, weight
    ``w_c N_s / (N_c + alpha)``; and its plain prior (a new sub-cluster), weight
    ``w_c alpha / (N_c + alpha)``.

    Parameters
    ----------
    cluster_means : array of shape (C, K, 3)
    cluster_kernels : sequence of C sequences of 3 Kernel
    cluster_weights : array of shape (C,)
    subclusters : list of Subcluster
        Their ``weight`` is ``N_s / (N_c + alpha)``.
    alpha : float
        The second DP's concentration.
    intact, intact_kernels, intact_weight : as :func:`proposed_components`.
    between_scale : float, default=0
        Between-robot variance of a sub-cluster's pooled means (:class:`Component`) as a
        multiple of its cluster kernels' noise variance; 0: none.

    Returns
    -------
    list of Component
        ``"cluster<c>.sub<j>"`` and ``"cluster<c>.new"`` components, then ``"intact"``.
    """
    base = proposed_components(
        cluster_means, cluster_kernels, cluster_weights, intact, intact_kernels, intact_weight
    )
    comps: list[Component] = []
    for c, comp in enumerate(base[: len(cluster_weights)]):
        subs = [s for s in subclusters if s.cluster == c]
        n_c = sum(len(s.members) for s in subs)
        between = (
            between_scale * np.array([k.noise_var for k in comp.kernels]) if between_scale else None
        )
        for j, sub in enumerate(subs):
            comps.append(
                Component(
                    comp.mean,
                    comp.kernels,
                    comp.log_weight + float(np.log(max(sub.weight, 1e-300))),
                    f"{comp.label}.sub{j}",
                    sub.pooled,
                    between,
                )
            )
        new = alpha / (n_c + alpha) if subs else 1.0
        if not np.isclose(new + sum(s.weight for s in subs), 1.0):
            raise ValueError(
                f"cluster {c}: sub-cluster weights do not match alpha = {alpha} (re-cluster)"
            )
        comps.append(
            Component(
                comp.mean, comp.kernels, comp.log_weight + float(np.log(new)), comp.label + ".new"
            )
        )
    return comps + base[len(cluster_weights) :]


def experience_components(
    cluster_means: np.ndarray,
    cluster_kernels,
    experiences: list[Subcluster],
    intact: np.ndarray,
    intact_kernels,
    intact_weight: float,
) -> list[Component]:
    """One component per fleet experience (``fleet_experiences``), plus the intact prior.

    Experience ``e`` of cluster ``c`` is the cluster's prior conditioned on that one robot's
    observations, with prior weight ``(1 - w0) / E``; the robot's own observations then weight
    the experiences by how well each explains them (``p(D | e's posterior)``, the likelihood
    weighting of Bayesian model averaging). Against ``proposed_sub`` this asks whether grouping
    experiences into sub-clusters beats using each on its own.

    Parameters
    ----------
    cluster_means : array of shape (C, K, 3)
    cluster_kernels : sequence of C sequences of 3 Kernel
    experiences : list of E Subcluster
        One per experience (``members`` its id, ``pooled`` its observations, ``cluster`` its
        cluster).
    intact, intact_kernels, intact_weight : as :func:`proposed_components`.

    Returns
    -------
    list of Component
        ``"exp<e>"`` components, then ``"intact"``.
    """
    E = len(experiences)
    if E == 0:
        raise ValueError("fleet_experiences needs at least one fleet experience")
    log_w = float(np.log((1.0 - intact_weight) / E))
    comps = [
        Component(
            cluster_means[s.cluster],
            tuple(cluster_kernels[s.cluster]),
            log_w,
            f"exp{e}",
            s.pooled,
        )
        for e, s in enumerate(experiences)
    ]
    if intact_weight > 0:
        comps.append(
            Component(intact, tuple(intact_kernels), float(np.log(intact_weight)), "intact")
        )
    return comps


def with_sim_fallback(
    fleet: list[Component], simulated: list[Component], fallback_weight: float
) -> list[Component]:
    """A fleet mixture whose fallback is the simulated mixture (``proposed_hybrid``).

    The fleet's own fallback (its ``"intact"`` component, prior weight ``w0``) is replaced by
    ``simulated``, each with prior weight ``w0 / S``: a robot that no cluster explains falls
    back to ``sim_mixture`` rather than to RTE's prior. The fleet components keep their weights
    (they sum to ``1 - w0``), so the prior weights still sum to one.

    Parameters
    ----------
    fleet : list of Component
        From :func:`proposed_components` or :func:`subcluster_components` (``"intact"`` last
        when ``w0 > 0``).
    simulated : list of S Component
        From :func:`condition_components` (the intact outcome and each simulated condition).
    fallback_weight : float
        ``w0``; with no fleet components the simulated ones share all the mass.

    Returns
    -------
    list of Component
        The fleet components, then ``"sim:<label>"`` ones.
    """
    if not simulated:
        raise ValueError("the simulated fallback needs at least one component")
    kept = [c for c in fleet if c.label != "intact"]
    mass = fallback_weight if kept else 1.0
    if mass <= 0:
        return kept
    log_w = float(np.log(mass / len(simulated)))
    return kept + [
        Component(c.mean, c.kernels, log_w, f"sim:{c.label}", c.pooled) for c in simulated
    ]
