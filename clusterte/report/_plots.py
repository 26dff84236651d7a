"""Figures of the report; each function returns a figure and leaves saving to the caller."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from clusterte.comparisons import Comparison
from clusterte.methods import HEADLINE
from clusterte.methods import REFERENCE as REFERENCE_METHOD
from clusterte.plotting import plt
from clusterte.report._metrics import (
    EPISODE_KEYS,
    METHOD_ORDER,
    REFERENCE,
    _duplicated_cases,
    _fractions,
    _mean,
    _order_methods,
    _order_test_sets,
    _to_bool,
    _with_replicate,
    case_metrics,
    main_fraction,
    prediction_error_by_index,
)
from clusterte.report._stats import bootstrap_ci

__all__ = [
    "plot_by_condition",
    "plot_cluster_weights",
    "plot_collab_curve",
    "plot_learning_curves",
    "plot_forest",
    "plot_method_means",
    "plot_paths",
    "plot_prediction_error",
    "plot_wave_curve",
]


def _method_colors(methods: Iterable[str]) -> dict[str, Any]:
    cmap = plt.get_cmap("tab10")
    names = list(METHOD_ORDER) + sorted(m for m in set(methods) if m not in METHOD_ORDER)
    return {m: cmap(i % 10) for i, m in enumerate(names)}


def _empty_figure(message: str) -> Figure:
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes)
    ax.set_axis_off()
    return fig


def _subplots(n: int, width: float = 5.0, height: float = 4.0, ncols_max: int = 3):
    ncols = min(n, ncols_max)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(width * ncols, height * nrows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_axis_off()
    return fig, flat[:n]


def _cumulative_reached(df: pd.DataFrame, horizon: int) -> np.ndarray:
    """(episodes, horizon) cumulative targets reached after each action index."""
    curves = []
    for _, ep in _with_replicate(df).groupby(list(EPISODE_KEYS), sort=True):
        ep = ep.sort_values("step")
        c = np.zeros(horizon)
        steps = ep["step"].astype(int).to_numpy()
        np.add.at(c, steps[steps < horizon], _to_bool(ep["reached"])[steps < horizon])
        curves.append(np.cumsum(c))
    return np.array(curves).reshape(-1, horizon)


def plot_learning_curves(actions: pd.DataFrame, n_targets: int) -> Figure:
    """Cumulative targets reached vs action index, one line per method (mean over episodes).

    One subplot per test set (the reference set is drawn as a dashed 'intact' line inside each
    test set's subplot, over the reference episodes of that set's cases).  An episode that ended
    keeps its final count.  Every replicate is an episode (``n`` in the legend counts them).

    Parameters
    ----------
    actions : DataFrame
        The actions frame (largest fleet fraction used).
    n_targets : int
        Targets per episode (the y-axis limit).

    Returns
    -------
    Figure
    """
    df = main_fraction(actions)
    test_sets = [t for t in _order_test_sets(df["test_set"].unique()) if t != REFERENCE]
    if df.empty or not test_sets:
        return _empty_figure("no episodes")
    horizon = int(df["step"].max()) + 1
    colors = _method_colors(df["method"].unique())
    ref = df[df["test_set"] == REFERENCE]
    fig, axes = _subplots(len(test_sets))
    x = np.arange(1, horizon + 1)
    for ax, ts in zip(axes, test_sets, strict=True):
        sub = df[df["test_set"] == ts]
        for m in _order_methods(sub["method"].unique()):
            curves = _cumulative_reached(sub[sub["method"] == m], horizon)
            ax.plot(x, curves.mean(axis=0), color=colors[m], label=f"{m} (n={len(curves)})")
        r = ref[ref["case"].isin(sub["case"].unique())]
        if len(r):
            curves = _cumulative_reached(r, horizon)
            ax.plot(x, curves.mean(axis=0), "k--", label=f"intact reference (n={len(curves)})")
        ax.axhline(n_targets, color="grey", lw=0.8, ls=":")
        ax.set_ylim(0, n_targets * 1.05)
        ax.set_xlabel("actions executed")
        ax.set_ylabel("targets reached (mean over cases)")
        ax.set_title(f"test set: {ts}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_prediction_error(actions: pd.DataFrame) -> Figure:
    """Prediction error of the executed action by action index, one line per method (log-y).

    Late indices average only the episodes still running there (fast finishers drop out).

    Parameters
    ----------
    actions : DataFrame
        The actions frame (largest fleet fraction used).

    Returns
    -------
    Figure
    """
    err = prediction_error_by_index(actions)
    if err.empty:
        return _empty_figure("no valid actions")
    test_sets = _order_test_sets(err["test_set"].unique())
    colors = _method_colors(err["method"].unique())
    fig, axes = _subplots(len(test_sets))
    for ax, ts in zip(axes, test_sets, strict=True):
        sub = err[err["test_set"] == ts]
        for m in _order_methods(sub["method"].unique()):
            s = sub[sub["method"] == m]
            y = s["error"].clip(lower=1e-6)
            ax.plot(s["action_index"] + 1, y, color=colors[m], label=m)
        ax.set_yscale("log")
        ax.set_xlabel("action index")
        ax.set_ylabel("|predicted − observed| (m), mean over cases")
        ax.set_title(f"test set: {ts}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_cluster_weights(actions: pd.DataFrame, method: str = HEADLINE) -> Figure:
    """``top_weight`` vs step for each case (thin lines) plus the mean, per test set.

    Parameters
    ----------
    actions : DataFrame
        The actions frame (largest fleet fraction used), with ``top_weight``.
    method : str, default: :data:`clusterte.methods.HEADLINE`

    Returns
    -------
    Figure
    """
    df = main_fraction(actions)
    df = df[df["method"] == method]
    if df.empty:
        return _empty_figure(f"no episodes of {method!r}")
    test_sets = _order_test_sets(df["test_set"].unique())
    fig, axes = _subplots(len(test_sets))
    for ax, ts in zip(axes, test_sets, strict=True):
        sub = df[df["test_set"] == ts]
        table = sub.pivot_table(
            index="step", columns="case", values="top_weight", aggfunc="mean"
        ).sort_index()
        for case in table.columns:
            ax.plot(table.index + 1, table[case], color="C0", lw=0.6, alpha=0.35)
        ax.plot(table.index + 1, table.mean(axis=1), color="k", lw=2, label="mean over cases")
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("action index")
        ax.set_ylabel("largest component weight")
        ax.set_title(f"{method}, test set: {ts} ({table.shape[1]} cases)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _bounds(bounds) -> tuple[tuple[float, float, float, float], tuple]:
    if all(hasattr(bounds, a) for a in ("xmin", "xmax", "ymin", "ymax")):
        box = (bounds.xmin, bounds.xmax, bounds.ymin, bounds.ymax)
        return tuple(float(v) for v in box), tuple(getattr(bounds, "obstacles", ()))
    xmin, xmax, ymin, ymax = (float(v) for v in bounds)
    return (xmin, xmax, ymin, ymax), ()


def plot_paths(
    actions: pd.DataFrame,
    case: str,
    bounds,
    *,
    target_radius: float = 0.25,
    replicate: str | None = None,
) -> Figure:
    """Top-down paths on one case, one subplot per method (largest fleet fraction, one replicate).

    Each action is a segment start → end; collisions are red crosses; targets are circles of
    radius ``target_radius`` (green if that method reached them), numbered in order.  A
    reference episode on the case gets its own '(reference)' subplot.

    Parameters
    ----------
    actions : DataFrame
        The actions frame (with ``target_x``, ``target_y``, ``start_x``, ``start_y``,
        ``end_x``, ``end_y``).
    case : str
    bounds : sequence of 4 float or Arena
        ``(xmin, xmax, ymin, ymax)`` or an object with those attributes (e.g. an
        :class:`~clusterte.adapt.mcts.Arena`, whose obstacles are drawn too).
    target_radius : float, default=0.25
        Radius of the drawn targets; pass the configured one (``cfg.arena.target_radius``).
        An ``Arena``'s own ``target_radius`` is not used.
    replicate : str, optional
        The replicate drawn (a frame without ``replicate`` is replicate ``"0"``); default the
        first one present on the case.

    Returns
    -------
    Figure
    """
    (xmin, xmax, ymin, ymax), obstacles = _bounds(bounds)
    df = _with_replicate(main_fraction(actions[actions["case"] == case]))
    if not df.empty:
        rep = str(replicate) if replicate is not None else sorted(df["replicate"].unique())[0]
        df = df[df["replicate"] == rep]
    if df.empty:
        return _empty_figure(f"no episodes on case {case!r}")
    targets = df.groupby("target_index")[["target_x", "target_y"]].first().sort_index()
    panels = []
    for ts in _order_test_sets(df["test_set"].unique()):
        for m in _order_methods(df.loc[df["test_set"] == ts, "method"].unique()):
            panels.append((ts, m))
    colors = _method_colors(df["method"].unique())
    fig, axes = _subplots(len(panels), width=4.0, height=4.0, ncols_max=4)
    for ax, (ts, m) in zip(axes, panels, strict=True):
        ep = df[(df["test_set"] == ts) & (df["method"] == m)].sort_values("step")
        reached = set(ep.loc[_to_bool(ep["reached"]), "target_index"].astype(int))
        ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, lw=2, color="k"))
        for cx, cy, hx, hy in obstacles:
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="grey", alpha=0.6))
        for ti, row in targets.iterrows():
            ok = int(ti) in reached
            ax.add_patch(
                Circle(
                    (row["target_x"], row["target_y"]),
                    target_radius,
                    fill=True,
                    alpha=0.25,
                    color="tab:green" if ok else "tab:grey",
                )
            )
            ax.annotate(
                str(int(ti)),
                (row["target_x"], row["target_y"]),
                ha="center",
                va="center",
                fontsize=8,
            )
        n = len(ep)
        xs = np.column_stack([ep["start_x"], ep["end_x"], np.full(n, np.nan)]).ravel()
        ys = np.column_stack([ep["start_y"], ep["end_y"], np.full(n, np.nan)]).ravel()
        ax.plot(xs, ys, "-", color=colors[m], lw=1.2)
        ax.plot(ep["end_x"], ep["end_y"], ".", color=colors[m], ms=3)
        if n:
            ax.plot(ep["start_x"].iloc[0], ep["start_y"].iloc[0], "k^", ms=6)
        hit = _to_bool(ep["collision"])
        if hit.any():
            ax.plot(ep.loc[hit, "end_x"], ep.loc[hit, "end_y"], "rx", ms=6)
        pad = 0.1 * max(xmax - xmin, ymax - ymin)
        ax.set_xlim(xmin - pad, xmax + pad)
        ax.set_ylim(ymin - pad, ymax + pad)
        ax.set_aspect("equal")
        label = f"{m} (reference)" if ts == REFERENCE else m
        ax.set_title(f"{label}: {len(reached)}/{len(targets)} in {n} actions", fontsize=9)
    fig.suptitle(f"case {case}")
    fig.tight_layout()
    return fig


def plot_collab_curve(
    episodes: pd.DataFrame,
    proposed: str = HEADLINE,
    reference_method: str = REFERENCE_METHOD,
    n_boot: int = 2000,
    seed: int = 0,
) -> Figure:
    """``proposed``'s actions per target (mean, bootstrap CI) vs fleet fraction, per test set,
    with ``reference_method``'s mean (largest fraction) as a dashed horizontal line.

    Parameters
    ----------
    episodes : DataFrame
        Output of :func:`~clusterte.report.case_metrics`, all fleet fractions (episode rows
        are averaged over replicates first: the intervals are over cases).
    proposed : str, default: :data:`clusterte.methods.HEADLINE`
    reference_method : str, default: :data:`clusterte.methods.REFERENCE`
    n_boot : int, default=2000
    seed : int, default=0

    Returns
    -------
    Figure
    """
    rng = np.random.default_rng(seed)
    if _duplicated_cases(episodes):
        episodes = case_metrics(episodes)
    prop = episodes[episodes["method"] == proposed]
    prop = prop[prop["test_set"] != REFERENCE]
    if prop.empty:
        return _empty_figure(f"no episodes of {proposed!r}")
    test_sets = _order_test_sets(prop["test_set"].unique())
    fig, axes = _subplots(len(test_sets))
    for ax, ts in zip(axes, test_sets, strict=True):
        sub = prop[prop["test_set"] == ts].assign(_f=_fractions(prop[prop["test_set"] == ts]))
        xs, means, lo, hi = [], [], [], []
        for f, g in sub.groupby("_f", sort=True):
            v = g["actions_per_target"].astype(float).to_numpy()
            a, b = bootstrap_ci(v, n_boot, rng)
            xs.append(f)
            means.append(_mean(v))
            lo.append(a)
            hi.append(b)
        means_a = np.array(means)
        err = np.vstack([means_a - np.array(lo), np.array(hi) - means_a])
        ax.errorbar(
            xs, means, yerr=err, fmt="o-", capsize=4, color="C0", label=f"{proposed} (95% CI)"
        )
        ref = main_fraction(
            episodes[(episodes["method"] == reference_method) & (episodes["test_set"] == ts)]
        )
        if len(ref):
            ax.axhline(
                _mean(ref["actions_per_target"]),
                color="C1",
                ls="--",
                label=f"{reference_method} mean",
            )
        ax.set_xlabel("fraction of fleet experience used")
        ax.set_ylabel("actions per target")
        ax.set_title(f"test set: {ts}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_by_condition(
    cases: pd.DataFrame, test_set: str = "seen", metric: str = "actions_per_target"
) -> Figure:
    """Grouped bars: ``metric`` per situation (rows) and method (bars), with the case count.

    Parameters
    ----------
    cases : DataFrame
        Case-level rows (:func:`~clusterte.report.case_metrics`); largest fleet fraction used.
    test_set : str, default="seen"
    metric : str, default="actions_per_target"

    Returns
    -------
    Figure
    """
    df = main_fraction(cases[cases["test_set"] == test_set])
    if df.empty or metric not in df:
        return _empty_figure(f"no {test_set} cases")
    table = df.pivot_table(index="condition", columns="method", values=metric, aggfunc="mean")
    counts = df.groupby("condition")["case"].nunique()
    methods = _order_methods(table.columns)
    colors = _method_colors(methods)
    n_rows, width = len(table), 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(7.5, 0.9 + 0.55 * n_rows * max(1, len(methods) / 4)))
    y = np.arange(n_rows)
    for i, m in enumerate(methods):
        ax.barh(y + i * width, table[m].to_numpy(), height=width, color=colors[m], label=m)
    ax.set_yticks(y + width * (len(methods) - 1) / 2)
    ax.set_yticklabels([f"{c} (n={counts[c]})" for c in table.index])
    ax.invert_yaxis()
    ax.set(xlabel=metric.replace("_", " "), title=f"{test_set}: per situation")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def plot_forest(summary: dict) -> Figure:
    """Forest plot of a robustness study: per comparison, each draw's mean difference with its
    95 % interval and the pooled random-effects estimate (a diamond).

    Parameters
    ----------
    summary : dict
        ``{"draws": [{"spec": {"index", "gap_scale", "robots_per_situation"}, "primary":
        {"seen": {"a_vs_b": paired test}}}, ...], "pooled": {"a_vs_b": {"estimate", "ci"}}}``
        (:func:`flows.robustness.robustness`).

    Returns
    -------
    Figure
    """
    pooled = summary.get("pooled") or {}
    draws = summary.get("draws") or []
    if not pooled or not draws:
        return _empty_figure("no draws")
    fig, axes = _subplots(len(pooled), width=4.0, height=1.2 + 0.4 * (len(draws) + 1))
    for ax, (name, entry) in zip(axes, pooled.items(), strict=True):
        labels = []
        for i, d in enumerate(draws):
            t = ((d.get("primary") or {}).get("seen") or {}).get(name) or {}
            spec = d["spec"]
            labels.append(
                f"draw {spec['index']} (g {spec['gap_scale']:.2f}, "
                f"{spec['robots_per_situation']}/sit.)"
            )
            m, ci = t.get("mean_difference"), t.get("ci")
            if m is None:
                continue
            err = None if not ci or None in ci else [[m - ci[0]], [ci[1] - m]]
            ax.errorbar(m, i, xerr=err, fmt="s", color="k", ms=4, capsize=2)
        y = len(draws)
        labels.append("pooled (random effects)")
        if "estimate" in entry:
            lo, hi = entry["ci"]
            est = entry["estimate"]
            ax.fill([lo, est, hi, est], [y, y - 0.3, y, y + 0.3], color="tab:red")
        ax.axvline(0.0, color="0.5", ls="--", lw=0.8)
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels(labels, fontsize=7)
        ax.invert_yaxis()
        ax.set(title=Comparison.from_key(name).label, xlabel="actions per target (95% CI)")
    fig.tight_layout()
    return fig


def plot_gap_closure(summary: dict) -> Figure:
    """Each draw's gap closure (rte - method) / (rte - oracle) of every method, against the
    draw's robots per situation and its reality gap (the intact robot's prediction error under
    the intact simulated prior): where a method helps and where it does not.

    Parameters
    ----------
    summary : dict
        A robustness summary (:func:`plot_forest`), each draw with ``"gap_closure"`` ``{method:
        float or None}`` and ``"reality_gap"`` ``{"intact_prediction_error": float}``.

    Returns
    -------
    Figure
    """
    draws = summary.get("draws") or []
    methods = list(dict.fromkeys(m for d in draws for m in d.get("gap_closure", {})))
    if not draws or not methods:
        return _empty_figure("no draws")
    fig, axes = _subplots(2, width=4.2, height=3.2)
    xs = (
        ("robots per situation", lambda d: d["spec"]["robots_per_situation"]),
        (
            "reality gap: intact prediction error (m)",
            lambda d: d["reality_gap"].get("intact_prediction_error"),
        ),
    )
    n = len(methods)
    for ax, (label, x_of) in zip(axes, xs, strict=True):
        spread = [x_of(d) for d in draws if x_of(d) is not None]
        width = 0.02 * (max(spread) - min(spread) or 1.0) if spread else 0.0
        for j, method in enumerate(methods):
            pts = [
                (x_of(d), d["gap_closure"].get(method))
                for d in draws
                if x_of(d) is not None and d["gap_closure"].get(method) is not None
            ]
            if pts:
                x, y = np.array(pts, dtype=float).T
                ax.plot(x + (j - (n - 1) / 2) * width, y, "o", ms=5, label=method, alpha=0.8)
        ax.axhline(0.0, color="0.5", ls="--", lw=0.8)
        ax.axhline(1.0, color="0.5", ls=":", lw=0.8)
        ax.set(xlabel=label, ylabel="gap closure (1 = oracle, 0 = rte)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Gap closure per draw", fontsize=10)
    fig.tight_layout()
    return fig


def plot_method_means(summary: dict, metric: str = "actions_per_target") -> Figure:
    """Every method's mean and 95 % CI of ``metric``, one panel per test set (the reference
    set left out), RTE's mean as a dashed line.

    Parameters
    ----------
    summary : dict
        Output of :func:`~clusterte.report.summarize` (``summary["methods"]``).
    metric : str, default="actions_per_target"

    Returns
    -------
    Figure
    """
    sets = {
        ts: per
        for ts, per in (summary.get("methods") or {}).items()
        if ts != REFERENCE and any((e or {}).get(metric) is not None for e in per.values())
    }
    if not sets:
        return _empty_figure(f"no {metric.replace('_', ' ')}")
    n_methods = max(len(per) for per in sets.values())
    fig, axes = _subplots(len(sets), width=4.2, height=0.8 + 0.32 * n_methods)
    colors = _method_colors(m for per in sets.values() for m in per)
    for ax, (ts, per) in zip(axes, sets.items(), strict=True):
        rows = [(m, e) for m, e in per.items() if (e or {}).get(metric) is not None]
        y = np.arange(len(rows))
        for i, (m, e) in enumerate(rows):
            lo, hi = e.get(f"{metric}_ci") or (None, None)
            err = None if lo is None or hi is None else [[e[metric] - lo], [hi - e[metric]]]
            ax.errorbar(e[metric], i, xerr=err, fmt="o", color=colors[m], capsize=3)
        rte = (per.get(REFERENCE_METHOD) or {}).get(metric)
        if rte is not None:
            ax.axvline(rte, color="0.5", ls="--", lw=0.8)
        ax.set_yticks(y)
        ax.set_yticklabels([f"{m} (n={e.get('n', '?')})" for m, e in rows], fontsize=8)
        ax.invert_yaxis()
        ax.set(title=ts, xlabel=metric.replace("_", " ") + " (95% CI)")
    fig.tight_layout()
    return fig


def plot_wave_curve(robots: pd.DataFrame) -> Figure:
    """The fleet's collaborative-learning curve over time: actions per target per wave.

    Parameters
    ----------
    robots : DataFrame
        One row per deployed robot: ``wave`` (0-based), ``situation``, ``actions_per_target``.

    Returns
    -------
    Figure
        The mean over each wave's robots (95 % bootstrap CI) and, thin, each situation's mean.
    """
    if robots.empty:
        return _empty_figure("no fleet robots")
    fig, ax = plt.subplots(figsize=(6, 4))
    rng = np.random.default_rng(0)
    waves = sorted(robots["wave"].unique())
    for situation, g in robots.groupby("situation"):
        per = g.groupby("wave")["actions_per_target"].mean()
        ax.plot(per.index + 1, per.to_numpy(), lw=0.8, alpha=0.5, label=situation)
    means, lo, hi = [], [], []
    for w in waves:
        v = robots.loc[robots["wave"] == w, "actions_per_target"].to_numpy(float)
        ci = bootstrap_ci(v, 1000, rng)
        means.append(v.mean())
        lo.append(v.mean() - ci[0])
        hi.append(ci[1] - v.mean())
    ax.errorbar(
        np.array(waves) + 1,
        means,
        yerr=[lo, hi],
        fmt="o-",
        color="k",
        lw=2,
        capsize=4,
        label="fleet (95% CI)",
    )
    ax.set(
        xlabel="deployment wave (1: fleet.agent; later: fleet.wave_agent on the previous model)",
        ylabel="actions per target",
        xticks=np.array(waves) + 1,
        title="collaborative learning over time",
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_contingency(table: pd.DataFrame) -> Figure:
    """Heat map of a hidden situation x cluster count table (its values written in)."""
    fig, ax = plt.subplots(figsize=(1.2 + 0.5 * table.shape[1], 0.6 + 0.4 * table.shape[0]))
    ax.imshow(table.to_numpy(), cmap="Blues")
    for (i, j), v in np.ndenumerate(table.to_numpy()):
        ax.text(j, i, str(v), ha="center", va="center", fontsize=8)
    ax.set(
        xticks=range(table.shape[1]),
        xticklabels=table.columns,
        yticks=range(table.shape[0]),
        yticklabels=table.index,
        xlabel="cluster",
        title="hidden situation x cluster",
    )
    return fig


def plot_subclusters(subs: pd.DataFrame) -> Figure:
    """Stacked bars: each sub-cluster's members by hidden situation, grouped by cluster
    (``subs``: :func:`clusterte.reclustering.subcluster_table`)."""
    wide = subs.pivot_table(
        index=["cluster", "subcluster"], columns="situation", values="n", fill_value=0
    )
    fig, ax = plt.subplots(figsize=(1.5 + 0.35 * len(wide), 3.6))
    bottom = np.zeros(len(wide))
    for k, situation in enumerate(wide.columns):
        ax.bar(
            range(len(wide)), wide[situation], bottom=bottom, label=situation, color=f"C{k % 10}"
        )
        bottom += wide[situation].to_numpy()
    ax.set_xticks(range(len(wide)), [f"{c}.{j}" for c, j in wide.index], rotation=90, fontsize=7)
    ax.set(
        xlabel="cluster.sub-cluster", ylabel="experiences", title="sub-clusters by hidden situation"
    )
    ax.legend(fontsize=6, ncol=2, loc="upper right")
    fig.tight_layout()
    return fig


def plot_gibbs_trace(trace: list[dict]) -> Figure:
    """The Gibbs sampler's joint log probability and cluster count per sweep."""
    t = pd.DataFrame(trace)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(t["sweep"], t["log_prob"], marker="o")
    ax[0].set(xlabel="sweep", ylabel="joint log probability")
    ax[1].plot(t["sweep"], t["n_clusters"], marker="o", color="C1")
    ax[1].set(xlabel="sweep", ylabel="clusters")
    fig.tight_layout()
    return fig
