"""How far a fleet mixture may trust the fleet, fitted on the fleet's own experiences (issue #30).

The sub-cluster mixture (``proposed_sub``) commits early for two reasons the robustness study
measured: a sub-cluster's pooled means are conditioned on as if every robot of the
sub-cluster were the same robot (noise / count), and the evidence of a handful of observations
concentrates the weights on one component (0.83-0.98 after five actions). Two remedies, each
with its parameter estimated from the fleet and never from test cases:

- **Between-robot variance** ``tau^2`` (per output dim) added to every pooled mean's noise
  (``noise / count + tau^2``), as a multiple of the cluster kernel's noise variance
  (``tau^2 = tau_scale * sigma_c^2``). :func:`between_robot_variance` also estimates it by the
  method of moments from policies that several robots of one sub-cluster executed (reported,
  not used: on quick's fleet it is 0 in every dim, the clusters' fitted noise already covering
  the spread between robots, while the replay may still prefer a looser pooled posterior).
- **Tempered evidence** ``p(D | c) ** beta`` in the weights (:class:`MixtureAgent`'s
  ``temper``).

:func:`calibrate` chooses the scale of ``tau^2`` and ``beta`` on a small grid by
leave-one-experience-out replay: each fleet experience in turn is removed from the model
(:func:`model_without`: its cluster and sub-cluster lose it, the sub-cluster's pooled data are
recomputed, the clusters' coefficients are kept), the mixture is built without it and replays
the experience's own steps, scoring each observed outcome under the mixture's moment-matched
Gaussian predictive (what the planner sees) before learning it. The grid point with the best
mean log score per step wins. An experience whose situation no other robot met leaves an
empty sub-cluster behind: the replay then measures the fallback too.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from clusterte.adapt.agents import Component, MixtureAgent
from clusterte.priors import ClusterModel, PooledData, Subcluster, as_experiences

__all__ = [
    "MixtureCalibration",
    "TAU_SCALES",
    "TEMPERS",
    "between_robot_variance",
    "calibrate",
    "model_without",
    "replay_log_scores",
]

#: The grid :func:`calibrate` searches: ``tau^2`` as multiples of the cluster noise ...
TAU_SCALES: tuple[float, ...] = (0.0, 0.25, 1.0, 4.0)
#: ... and powers of the evidence.
TEMPERS: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.05)
_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class MixtureCalibration:
    """The chosen trust in the fleet and the replay scores behind the choice.

    Parameters
    ----------
    between_var : array of shape (3,)
        The moment estimate of the between-robot variance ``tau^2`` per dim (reported).
    tau_scale : float
        Chosen ``tau^2`` as a multiple of each cluster kernel's noise variance.
    temper : float
        Chosen power of the evidence, in (0, 1].
    table : list of dict
        One row per grid point: ``tau_scale``, ``temper``, ``log_score`` (mean log predictive
        density per replayed step), ``n_experiences``, ``n_steps``.
    """

    between_var: np.ndarray
    tau_scale: float
    temper: float
    table: tuple[dict, ...] = ()

    def to_json(self) -> dict:
        return {
            "between_var": [float(v) for v in self.between_var],
            "tau_scale": float(self.tau_scale),
            "temper": float(self.temper),
            "table": [dict(row) for row in self.table],
        }

    @classmethod
    def from_json(cls, data: Mapping) -> MixtureCalibration:
        return cls(
            np.asarray(data["between_var"], dtype=float),
            float(data["tau_scale"]),
            float(data["temper"]),
            tuple(dict(row) for row in data.get("table", ())),
        )


def between_robot_variance(
    model: ClusterModel, experiences: Sequence, min_robots: int = 2
) -> tuple[np.ndarray, int]:
    """Method-of-moments estimate of the variance between robots of one sub-cluster.

    For every sub-cluster and every policy that at least ``min_robots`` of its members
    executed, the sample variance of the members' mean outcomes has expectation
    ``tau^2 + sigma^2 * mean(1 / n_r)`` (``n_r``: the member's observations of the policy,
    ``sigma^2``: the cluster kernel's noise variance); the estimate is the average of
    ``variance - sigma^2 * mean(1 / n_r)`` over those (sub-cluster, policy) pairs, clipped at 0.

    Parameters
    ----------
    model : ClusterModel
        With sub-clusters.
    experiences : sequence of E experiences
        In any form :func:`~clusterte.priors.as_experiences` takes; at least the members.
    min_robots : int, default=2

    Returns
    -------
    tau2 : ndarray of shape (3,)
        Zero where no policy was executed by ``min_robots`` members of a sub-cluster.
    n_pairs : int
        How many (sub-cluster, policy) pairs the estimate averages.
    """
    by_id = {e.id: e for e in as_experiences(experiences)}
    excess: list[np.ndarray] = []
    for sub in model.subclusters:
        noise = np.array([k.noise_var for k in model.clusters[sub.cluster].kernels])
        per_policy: dict[int, list[tuple[np.ndarray, int]]] = {}
        for member in sub.members:
            exp = by_id.get(member)
            if exp is None or exp.n == 0:
                continue
            ids, inverse, counts = np.unique(
                exp.policy_ids, return_inverse=True, return_counts=True
            )
            sums = np.zeros((len(ids), 3))
            np.add.at(sums, inverse, exp.outcomes)
            for p, total, n in zip(ids.tolist(), sums, counts.tolist(), strict=True):
                per_policy.setdefault(p, []).append((total / n, n))
        for rows in per_policy.values():
            if len(rows) < min_robots:
                continue
            means = np.array([m for m, _ in rows])
            inv_n = np.mean([1.0 / n for _, n in rows])
            excess.append(means.var(axis=0, ddof=1) - noise * inv_n)
    if not excess:
        return np.zeros(3), 0
    return np.maximum(np.mean(excess, axis=0), 0.0), len(excess)


def model_without(model: ClusterModel, experience_id: str, experiences: Sequence) -> ClusterModel:
    """``model`` as if ``experience_id`` had never been archived (for the replay).

    Its cluster and sub-cluster lose it (and are dropped when empty), the weights ``N_c / N``
    and ``N_s / (N_c + alpha)`` follow the new counts, and a sub-cluster that pooled it pools
    its other members (the next unpooled one in its place). The clusters' coefficients and
    kernels are kept: refitting them is the sampler's work, too dear per experience, and
    they are the cluster's, shared by all its members.

    Parameters
    ----------
    model : ClusterModel
    experience_id : str
    experiences : sequence
        At least the members of the experience's sub-cluster
        (:func:`~clusterte.priors.as_experiences`).

    Returns
    -------
    ClusterModel
        Without ``finetuned`` and ``calibration``.
    """
    by_id = {e.id: e for e in as_experiences(experiences)}
    n_left = sum(len(c.members) for c in model.clusters) - (
        1 if any(experience_id in c.members for c in model.clusters) else 0
    )
    clusters, remap = [], {}
    for c, cluster in enumerate(model.clusters):
        members = tuple(m for m in cluster.members if m != experience_id)
        if not members:
            continue
        remap[c] = len(clusters)
        clusters.append(replace(cluster, members=members, weight=len(members) / max(n_left, 1)))
    kept: list[tuple[int, tuple[str, ...], tuple[str, ...], PooledData]] = []
    for sub in model.subclusters:
        members = tuple(m for m in sub.members if m != experience_id)
        if sub.cluster not in remap or not members:
            continue
        pooled, pooled_members = sub.pooled, sub.pooled_members
        if experience_id in pooled_members:
            pooled_members = tuple(m for m in pooled_members if m != experience_id)
            spare = [m for m in members if m not in pooled_members]
            pooled_members = pooled_members + tuple(spare[:1])
            pooled = PooledData.from_experiences([by_id[m] for m in pooled_members])
        kept.append((remap[sub.cluster], members, pooled_members, pooled))
    alpha = model.subcluster_alpha if model.subcluster_alpha is not None else 1.0
    n_cluster: dict[int, int] = {}
    for c, members, _, _ in kept:
        n_cluster[c] = n_cluster.get(c, 0) + len(members)
    subclusters = [
        Subcluster(c, members, pooled_members, pooled, len(members) / (n_cluster[c] + alpha))
        for c, members, pooled_members, pooled in kept
    ]
    return replace(
        model,
        clusters=clusters,
        subclusters=subclusters,
        experience_ids=[e for e in model.experience_ids if e != experience_id],
        finetuned=None,
        calibration=None,
    )


def replay_log_scores(
    agent: MixtureAgent, policy_ids: np.ndarray, outcomes: np.ndarray, tempers: Sequence[float]
) -> np.ndarray:
    """Log predictive density of each observed outcome before the agent learns it.

    The agent replays the steps in order (it learns every one); the weights are recomputed
    for each ``temper`` from the same component posteriors, so one replay scores the whole
    temper grid.

    Parameters
    ----------
    agent : MixtureAgent
        Fresh (no observations yet); its own ``temper`` is not used.
    policy_ids : int array of shape (T,)
    outcomes : array of shape (T, 3)
        Finite.
    tempers : sequence of B floats

    Returns
    -------
    ndarray of shape (B, T)
        ``log N(y_t | m_t, v_t)`` summed over the 3 dims, with ``m_t, v_t`` the mixture's
        moment-matched predictive of policy ``p_t`` given steps ``< t`` under each temper.
    """
    T, C = len(policy_ids), len(agent.components)
    means, variances, ll = np.empty((T, C, 3)), np.empty((T, C, 3)), np.empty((T, C))
    for t, (p, y) in enumerate(zip(np.asarray(policy_ids).tolist(), outcomes, strict=True)):
        for c, gps in enumerate(agent.gps):
            for d, gp in enumerate(gps):
                m, v = gp.predict()
                means[t, c, d], variances[t, c, d] = m[p], v[p] + agent.noise[c, d]
        resid = outcomes[t][None, :] - means[t]
        ll[t] = -0.5 * (resid**2 / variances[t] + np.log(variances[t]) + _LOG_2PI).sum(axis=1)
        agent.observe(int(p), y)
    evidence = np.vstack([np.zeros((1, C)), np.cumsum(ll, axis=0)[:-1]])  # (T, C) before step t
    scores = np.empty((len(tempers), T))
    for b, beta in enumerate(tempers):
        logw = agent.log_prior[None, :] + beta * evidence
        w = np.exp(logw - logw.max(axis=1, keepdims=True))
        w /= w.sum(axis=1, keepdims=True)
        mean = np.einsum("tc,tcd->td", w, means)
        var = np.einsum("tc,tcd->td", w, variances + means**2) - mean**2
        var = np.maximum(var, 1e-12)
        scores[b] = -0.5 * ((outcomes - mean) ** 2 / var + np.log(var) + _LOG_2PI).sum(axis=1)
    return scores


def calibrate(
    model: ClusterModel,
    experiences: Sequence,
    build: Callable[[ClusterModel, np.ndarray], list[Component]],
    features: np.ndarray,
    *,
    tau_scales: Sequence[float] = TAU_SCALES,
    tempers: Sequence[float] = TEMPERS,
    max_experiences: int = 48,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> MixtureCalibration:
    """Choose ``tau^2``'s scale and the evidence's temper by leave-one-experience-out replay.

    Parameters
    ----------
    model : ClusterModel
        With sub-clusters.
    experiences : sequence
        The experiences the model was fitted on (:func:`~clusterte.priors.as_experiences`).
    build : callable
        ``build(model, tau_scale)`` -> the mixture's components (the method's own builder,
        e.g. :meth:`clusterte.adapt.context.AdaptationContext.calibrated_components`).
    features : array of shape (K, q)
        The components' GP inputs.
    tau_scales, tempers : sequences of floats
        The grid (defaults :data:`TAU_SCALES`, :data:`TEMPERS`).
    max_experiences : int, default=48
        At most this many experiences are replayed (a seeded sample; the replay costs one
        mixture per experience and grid scale).
    seed : int, default=0
    progress : callable, optional
        ``progress(done, total)`` after each replayed experience.

    Returns
    -------
    MixtureCalibration
        The grid point with the best mean log score per step (the first in grid order on a
        tie); ``tau_scale = 1``, ``temper = 1`` with nothing to replay.
    """
    exps = [e for e in as_experiences(experiences) if e.n and e.id in set(model.experience_ids)]
    tau2, _ = between_robot_variance(model, exps)
    if len(exps) < 2 or not model.subclusters:
        return MixtureCalibration(tau2, 1.0, 1.0, ())
    if len(exps) > max_experiences:
        pick = np.random.default_rng(seed).choice(len(exps), max_experiences, replace=False)
        held = [exps[i] for i in sorted(pick.tolist())]
    else:
        held = exps
    totals = np.zeros((len(tau_scales), len(tempers)))
    n_steps = 0
    for j, exp in enumerate(held):
        reduced = model_without(model, exp.id, exps)
        for a, scale in enumerate(tau_scales):
            agent = MixtureAgent("calibration", build(reduced, scale), features)
            totals[a] += replay_log_scores(agent, exp.policy_ids, exp.outcomes, tempers).sum(axis=1)
        n_steps += exp.n
        if progress is not None:
            progress(j + 1, len(held))
    mean_score = totals / max(n_steps, 1)
    a, b = np.unravel_index(int(np.argmax(mean_score)), mean_score.shape)
    table = tuple(
        {
            "tau_scale": float(scale),
            "temper": float(beta),
            "log_score": float(mean_score[i, k]),
            "n_experiences": len(held),
            "n_steps": int(n_steps),
        }
        for i, scale in enumerate(tau_scales)
        for k, beta in enumerate(tempers)
    )
    return MixtureCalibration(tau2, float(tau_scales[a]), float(tempers[b]), table)
