"""Evaluation report: per-episode metrics, paired statistics, tables and plots.

Input is the *actions* frame: one row per executed action (see
:func:`clusterte.adapt.episode.run_episode`) plus the tags ``method``, ``test_set``,
``condition``, ``case`` and ``fleet_fraction``.

Rules decided here (and relied on by the tests):

* An **episode** is one ``(test_set, method, case, fleet_fraction)``.  ``test_set`` is part of
  the key because the reference runs (intact robot, intact prior, method ``no_adapt``) share
  their case id with the test case they belong to, so ``(method, case, fleet_fraction)`` alone
  would merge the reference episode into the damaged ``no_adapt`` episode of that case.
* **Actions per target**: a reached target costs the number of actions spent on it; a missed
  target, and a target the episode never started, costs the full budget ``max_actions``.
* **Prediction error**: Euclidean error of ``(pred_dx, pred_dy)`` against ``(dx, dy)`` over the
  actions with ``valid`` true (and finite numbers); NaN when an episode has none.
* **Capability recovered**: an episode's progress per action divided by the progress per action
  of the reference episode on the same case.  NaN when the case has no reference episode or
  the reference's progress is not positive (the ratio would be meaningless).  Not clipped: it
  can exceed 1 or be negative.  Reference episodes themselves get NaN (not a comparison).
* **Main comparison**: only episodes whose ``fleet_fraction`` equals the largest fraction present
  (normally 1.0) enter :func:`summarize`, :func:`paired_test`, the per-index errors and the
  plots except :func:`plot_collab_curve`; the other fractions only feed the collaboration curve.
* **Summary means** ignore NaN values; ``n`` is the number of episodes, ``<metric>_n`` the
  number of finite values behind that metric's mean.

Everything here is pure (no tracking/orchestration imports); plot functions return figures and
leave saving to the caller.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle
from scipy import stats

from clusterte.plotting import plt

__all__ = [
    "EPISODE_COLUMNS",
    "EPISODE_KEYS",
    "HIGHER_IS_BETTER",
    "LOWER_IS_BETTER",
    "METHOD_ORDER",
    "SUMMARY_METRICS",
    "TEST_METRICS",
    "bootstrap_ci",
    "capability_recovered",
    "episode_metrics",
    "main_fraction",
    "markdown_table",
    "paired_test",
    "plot_cluster_weights",
    "plot_collab_curve",
    "plot_learning_curves",
    "plot_paths",
    "plot_prediction_error",
    "prediction_error_by_index",
    "summarize",
]

EPISODE_KEYS = ("test_set", "method", "case", "fleet_fraction")
REFERENCE = "reference"
METHOD_ORDER = ("no_adapt", "rte", "aprol", "sim_mixture", "proposed", "oracle")
LOWER_IS_BETTER = frozenset({"actions_per_target", "collisions", "prediction_error", "n_actions"})
HIGHER_IS_BETTER = frozenset({"success_rate", "capability_recovered", "progress_per_action"})
SUMMARY_METRICS = (
    "actions_per_target",
    "success_rate",
    "capability_recovered",
    "collisions",
    "prediction_error",
    "progress_per_action",
    "n_actions",
)
EPISODE_COLUMNS = (
    "method",
    "case",
    "condition",
    "test_set",
    "fleet_fraction",
    "actions_per_target",
    "success_rate",
    "targets_reached",
    "targets_started",
    "collisions",
    "flips",
    "n_actions",
    "progress_per_action",
    "prediction_error",
)
TEST_METRICS = ("actions_per_target", "success_rate", "capability_recovered")
ALPHA = 0.05
TARGET_RADIUS = 0.25


# ---- helpers -----------------------------------------------------------------------------------
def _order_methods(methods: Iterable[str]) -> list[str]:
    methods = list(dict.fromkeys(methods))
    known = [m for m in METHOD_ORDER if m in methods]
    return known + sorted(m for m in methods if m not in METHOD_ORDER)


def _order_test_sets(test_sets: Iterable[str]) -> list[str]:
    preferred = ("seen", "novel", REFERENCE)
    test_sets = list(dict.fromkeys(test_sets))
    return [t for t in preferred if t in test_sets] + sorted(
        t for t in test_sets if t not in preferred
    )


def _method_colors(methods: Iterable[str]) -> dict[str, Any]:
    cmap = plt.get_cmap("tab10")
    names = list(METHOD_ORDER) + sorted(m for m in set(methods) if m not in METHOD_ORDER)
    return {m: cmap(i % 10) for i, m in enumerate(names)}


def _fractions(df: pd.DataFrame) -> pd.Series:
    return pd.to_numeric(df["fleet_fraction"], errors="coerce").astype(float)


def main_fraction(df: pd.DataFrame) -> pd.DataFrame:
    """Rows of ``df`` whose ``fleet_fraction`` equals the largest fraction present."""
    if "fleet_fraction" not in df.columns or df.empty:
        return df
    frac = _fractions(df)
    if frac.isna().all():
        return df
    return df[np.isclose(frac, frac.max())]


def _to_bool(s: pd.Series) -> np.ndarray:
    if s.dtype == bool:
        return s.to_numpy()
    if pd.api.types.is_numeric_dtype(s):
        return s.fillna(0).astype(float).to_numpy() != 0
    return s.astype(str).str.lower().isin(["true", "1", "yes"]).to_numpy()


def _action_errors(actions: pd.DataFrame) -> pd.Series:
    """Euclidean (dx, dy) prediction error per action; NaN for invalid or non-finite rows."""
    err = np.hypot(
        actions["pred_dx"].astype(float) - actions["dx"].astype(float),
        actions["pred_dy"].astype(float) - actions["dy"].astype(float),
    )
    err = err.where(_to_bool(actions["valid"]) & np.isfinite(err))
    return err


def _mean(values) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def _jsonable(obj: Any) -> Any:
    """Recursively convert to JSON-native types; NaN/inf become None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if math.isfinite(f) else None
    if obj is None or isinstance(obj, str):
        return obj
    if obj is pd.NA or obj is pd.NaT:
        return None
    return obj


# ---- metrics -----------------------------------------------------------------------------------
def _one_episode(ep: pd.DataFrame, n_targets: int, max_actions: int, key) -> dict:
    idx = ep["target_index"].astype(int).to_numpy()
    if idx.size and (idx.min() < 0 or idx.max() >= n_targets):
        raise ValueError(f"target_index outside [0, {n_targets}) in episode {key!r}")
    reached = _to_bool(ep["reached"])
    n_per = np.bincount(idx, minlength=n_targets)
    hit = np.zeros(n_targets, bool)
    np.logical_or.at(hit, idx, reached)
    cost = np.where(hit, n_per, max_actions)
    progress = ep["distance_before"].astype(float) - ep["distance_after"].astype(float)
    return {
        "condition": str(ep["condition"].iloc[0]) if "condition" in ep and len(ep) else "",
        "actions_per_target": float(cost.mean()),
        "success_rate": float(hit.mean()),
        "targets_reached": int(hit.sum()),
        "targets_started": int((n_per > 0).sum()),
        "collisions": int(_to_bool(ep["collision"]).sum()),
        "flips": int(_to_bool(ep["flipped"]).sum()) if "flipped" in ep else 0,
        "n_actions": len(ep),
        "progress_per_action": _mean(progress),
        "prediction_error": _mean(_action_errors(ep)),
    }


def episode_metrics(actions: pd.DataFrame, n_targets: int, max_actions: int) -> pd.DataFrame:
    """One row per episode ``(test_set, method, case, fleet_fraction)``.

    Columns: the keys, ``condition``, ``actions_per_target`` (missed or never-started targets
    cost ``max_actions``), ``success_rate``, ``targets_reached``, ``targets_started``,
    ``collisions``, ``flips``, ``n_actions``, ``progress_per_action`` (mean of
    ``distance_before - distance_after``) and ``prediction_error`` (mean over valid actions).
    """
    if n_targets < 1 or max_actions < 1:
        raise ValueError("n_targets and max_actions must be >= 1")
    rows = []
    if not actions.empty:
        for key, ep in actions.groupby(list(EPISODE_KEYS), sort=True, dropna=False):
            metrics = _one_episode(ep.sort_values("step"), n_targets, max_actions, key)
            rows.append(dict(zip(EPISODE_KEYS, key, strict=True)) | metrics)
    out = pd.DataFrame(rows, columns=list(EPISODE_COLUMNS))
    return out.reset_index(drop=True)


def capability_recovered(episodes: pd.DataFrame) -> pd.DataFrame:
    """``episodes`` plus ``reference_progress`` and ``capability_recovered``.

    ``capability_recovered`` = progress per action / the reference episode's progress per action
    on the same case (mean over reference episodes of the case if there are several).  NaN for
    reference rows, for cases without a reference, and where the reference progress is <= 0.
    """
    out = episodes.copy()
    is_ref = (out["test_set"] == REFERENCE).to_numpy()
    ref = out.loc[is_ref].groupby("case")["progress_per_action"].mean()
    ref_progress = out["case"].map(ref).astype(float)
    ref_progress[is_ref] = np.nan
    out["reference_progress"] = ref_progress
    ok = np.isfinite(ref_progress) & (ref_progress > 0)
    cap = out["progress_per_action"].astype(float) / ref_progress.where(ok)
    out["capability_recovered"] = cap.where(ok)
    return out


def prediction_error_by_index(actions: pd.DataFrame) -> pd.DataFrame:
    """Mean prediction error of the executed action by action index (``step``).

    Columns ``method, test_set, action_index, error, n`` (``n`` = valid actions averaged); only
    the largest fleet fraction's episodes.
    """
    cols = ["method", "test_set", "action_index", "error", "n"]
    df = main_fraction(actions)
    if df.empty:
        return pd.DataFrame(columns=cols)
    df = df.assign(error=_action_errors(df), action_index=df["step"].astype(int))
    df = df[np.isfinite(df["error"])]
    out = (
        df.groupby(["method", "test_set", "action_index"], sort=True)["error"]
        .agg(error="mean", n="size")
        .reset_index()
    )
    return out[cols]


# ---- statistics --------------------------------------------------------------------------------
def bootstrap_ci(
    values, n_boot: int, rng: np.random.Generator, level: float = 0.95
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean of ``values`` (NaN dropped).

    ``(nan, nan)`` for no finite values; ``(v, v)`` for a single value.
    """
    if not 0 < level < 1:
        raise ValueError("level must be in (0, 1)")
    if n_boot < 1:
        raise ValueError("n_boot must be >= 1")
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return (math.nan, math.nan)
    if v.size == 1:
        return (float(v[0]), float(v[0]))
    n = v.size
    chunk = max(1, 2_000_000 // n)
    means = np.empty(n_boot)
    for start in range(0, n_boot, chunk):
        stop = min(n_boot, start + chunk)
        means[start:stop] = v[rng.integers(0, n, size=(stop - start, n))].mean(axis=1)
    alpha = (1 - level) / 2
    lo, hi = np.quantile(means, [alpha, 1 - alpha])
    return (float(lo), float(hi))


def _better(metric: str, diff: float, method_a: str, method_b: str) -> str | None:
    if not math.isfinite(diff):
        return None
    if diff == 0:
        return "tie"
    lower = metric in LOWER_IS_BETTER
    return method_a if (diff < 0) == lower else method_b


def paired_test(
    episodes: pd.DataFrame,
    metric: str,
    method_a: str,
    method_b: str,
    test_set: str,
    n_boot: int = 2000,
    rng: np.random.Generator | None = None,
    level: float = 0.95,
) -> dict:
    """Paired comparison of ``method_a`` and ``method_b`` on ``metric`` over shared cases.

    Pairs by ``case`` within ``test_set`` (largest fleet fraction only; cases where either value
    is NaN are dropped).  Wilcoxon signed-rank, two-sided (scipy default ``zero_method='wilcox'``:
    zero differences are dropped).  If every difference is zero the test is undefined: then
    ``p_value = 1.0`` and ``test = 'all differences zero'``.  ``better`` names the method with the
    better mean for the metric ('tie' for equal means); ``significant`` is ``p_value < 0.05``.
    ``rng`` defaults to ``np.random.default_rng(0)``.
    """
    if metric not in LOWER_IS_BETTER and metric not in HIGHER_IS_BETTER:
        raise ValueError(f"no direction known for metric {metric!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    if metric == "capability_recovered" and metric not in episodes.columns:
        episodes = capability_recovered(episodes)
    df = main_fraction(episodes[episodes["test_set"] == test_set])
    vals = {}
    for m in (method_a, method_b):
        sub = df[df["method"] == m]
        if sub["case"].duplicated().any():
            raise ValueError(f"several episodes per case for {m!r} in {test_set!r}")
        vals[m] = sub.set_index("case")[metric].astype(float)
    pair = pd.concat([vals[method_a].rename("a"), vals[method_b].rename("b")], axis=1, join="inner")
    pair = pair[np.isfinite(pair["a"]) & np.isfinite(pair["b"])].sort_index()
    d = (pair["a"] - pair["b"]).to_numpy()
    out: dict[str, Any] = {
        "metric": metric,
        "test_set": test_set,
        "method_a": method_a,
        "method_b": method_b,
        "n_pairs": int(d.size),
        "mean_a": _mean(pair["a"]),
        "mean_b": _mean(pair["b"]),
        "mean_difference": _mean(d),
        "ci": list(bootstrap_ci(d, n_boot, rng, level)),
        "ci_level": level,
        "statistic": None,
        "p_value": None,
        "test": "wilcoxon",
        "all_zero": False,
        "lower_is_better": metric in LOWER_IS_BETTER,
    }
    if d.size == 0:
        out["test"] = "no pairs"
    elif np.all(d == 0):
        out.update(p_value=1.0, all_zero=True, test="all differences zero")
    else:
        try:
            res = stats.wilcoxon(d, alternative="two-sided")
            out["statistic"] = float(res.statistic)
            out["p_value"] = float(res.pvalue)
        except ValueError as exc:  # pragma: no cover - scipy edge cases
            out["test"] = f"wilcoxon failed: {exc}"
    out["better"] = _better(metric, out["mean_difference"], method_a, method_b)
    p = out["p_value"]
    out["significant"] = bool(p is not None and math.isfinite(p) and p < ALPHA)
    return _jsonable(out)


def summarize(
    episodes: pd.DataFrame,
    baseline_methods: Sequence[str],
    proposed: str = "proposed",
    n_boot: int = 2000,
    seed: int = 0,
) -> dict:
    """JSON-able summary of the main comparison (largest fleet fraction only).

    ``{"methods": {test_set: {method: {metric: mean, metric_ci: [lo, hi], metric_n: k, "n": n}}},
    "tests": {test_set: {"<proposed>_vs_<b>": {metric: paired_test(...)}}}, ...}``.  Means skip
    NaN.  Tests are made for every test set holding ``proposed`` and each baseline present there
    (the reference set has neither).  ``capability_recovered`` is computed if absent.
    """
    if "capability_recovered" not in episodes.columns:
        episodes = capability_recovered(episodes)
    main = main_fraction(episodes)
    rng = np.random.default_rng(seed)
    fractions = _fractions(main) if len(main) else pd.Series(dtype=float)
    summary: dict[str, Any] = {
        "methods": {},
        "tests": {},
        "fleet_fraction": float(fractions.max()) if len(fractions) else None,
        "n_boot": int(n_boot),
        "seed": int(seed),
        "proposed": proposed,
        "baselines": list(baseline_methods),
    }
    for ts in _order_test_sets(main["test_set"].unique()):
        sub = main[main["test_set"] == ts]
        per_method: dict[str, Any] = {}
        for m in _order_methods(sub["method"].unique()):
            ep = sub[sub["method"] == m]
            entry: dict[str, Any] = {"n": len(ep), "n_cases": int(ep["case"].nunique())}
            for metric in SUMMARY_METRICS:
                if metric not in ep.columns:
                    continue
                v = ep[metric].astype(float).to_numpy()
                entry[metric] = _mean(v)
                entry[f"{metric}_ci"] = list(bootstrap_ci(v, n_boot, rng))
                entry[f"{metric}_n"] = int(np.isfinite(v).sum())
            per_method[m] = entry
        summary["methods"][ts] = per_method
        present = set(sub["method"])
        if proposed not in present:
            continue
        tests: dict[str, Any] = {}
        for b in baseline_methods:
            if b == proposed or b not in present:
                continue
            tests[f"{proposed}_vs_{b}"] = {
                metric: paired_test(main, metric, proposed, b, ts, n_boot=n_boot, rng=rng)
                for metric in TEST_METRICS
            }
        summary["tests"][ts] = tests
    return _jsonable(summary)


# ---- markdown ----------------------------------------------------------------------------------
def _fmt(v, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def _fmt_ci(mean, ci, digits: int = 2) -> str:
    s = _fmt(mean, digits)
    if mean is None or not ci or ci[0] is None or ci[1] is None:
        return s
    return f"{s} [{_fmt(ci[0], digits)}, {_fmt(ci[1], digits)}]"


def _fmt_p(p) -> str:
    if p is None:
        return "–"
    return "<0.001" if p < 0.001 else f"{p:.3f}"


def markdown_table(summary: dict) -> str:
    """Markdown: per test set a methods table (mean [95% CI]) and a paired-tests table."""
    lines: list[str] = []
    frac = summary.get("fleet_fraction")
    lines.append("# Evaluation results")
    lines.append("")
    lines.append(
        "Means with 95% percentile-bootstrap CIs over test cases"
        + (f" (fleet fraction {frac:g})" if frac is not None else "")
        + ". Missed targets cost the full action budget. Paired tests: Wilcoxon signed-rank, "
        "two-sided, paired by case; difference = proposed − baseline; * p < 0.05; "
        "'Better' compares means only."
    )
    metrics = [
        ("actions_per_target", "Actions / target ↓"),
        ("success_rate", "Success rate ↑"),
        ("capability_recovered", "Capability recovered ↑"),
        ("collisions", "Collisions ↓"),
        ("prediction_error", "Prediction error (m) ↓"),
    ]
    for ts, per_method in summary.get("methods", {}).items():
        lines += ["", f"## Test set: {ts}", ""]
        lines.append("| Method | n | " + " | ".join(label for _, label in metrics) + " |")
        lines.append("|---|---:|" + "---:|" * len(metrics))
        for m, e in per_method.items():
            cells = [
                _fmt_ci(e.get(k), e.get(f"{k}_ci"), 3 if k == "prediction_error" else 2)
                for k, _ in metrics
            ]
            lines.append(f"| {m} | {e.get('n', '–')} | " + " | ".join(cells) + " |")
        tests = summary.get("tests", {}).get(ts) or {}
        if tests:
            lines += ["", f"### Paired tests ({ts})", ""]
            lines.append(
                "| Comparison | Metric | Mean difference | 95% CI | Wilcoxon p | n | Better |"
            )
            lines.append("|---|---|---:|---|---:|---:|---|")
            for name, per_metric in tests.items():
                for metric, t in per_metric.items():
                    t = t or {}
                    ci = t.get("ci") or [None, None]
                    p = _fmt_p(t.get("p_value"))
                    if t.get("all_zero"):
                        p += " (all differences zero)"
                    elif t.get("significant"):
                        p += " *"
                    lines.append(
                        f"| {name} | {metric} | {_fmt(t.get('mean_difference'), 3)} | "
                        f"[{_fmt(ci[0], 3)}, {_fmt(ci[1], 3)}] | {p} | {t.get('n_pairs', 0)} | "
                        f"{t.get('better') or '–'} |"
                    )
    lines.append("")
    return "\n".join(lines)


# ---- plots -------------------------------------------------------------------------------------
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
    for _, ep in df.groupby(list(EPISODE_KEYS), sort=True):
        ep = ep.sort_values("step")
        c = np.zeros(horizon)
        steps = ep["step"].astype(int).to_numpy()
        np.add.at(c, steps[steps < horizon], _to_bool(ep["reached"])[steps < horizon])
        curves.append(np.cumsum(c))
    return np.array(curves).reshape(-1, horizon)


def plot_learning_curves(actions: pd.DataFrame, n_targets: int) -> Figure:
    """Cumulative targets reached vs action index, one line per method (mean over cases).

    One subplot per test set (the reference set is drawn as a dashed 'intact' line inside each
    test set's subplot, over the reference episodes of that set's cases).  An episode that ended
    keeps its final count.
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


def plot_cluster_weights(actions: pd.DataFrame, method: str = "proposed") -> Figure:
    """``top_weight`` vs step for each case (thin lines) plus the mean, per test set."""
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


def plot_paths(actions: pd.DataFrame, case: str, bounds) -> Figure:
    """Top-down paths on one case, one subplot per method (largest fleet fraction).

    ``bounds`` is ``(xmin, xmax, ymin, ymax)`` or an object with those attributes (e.g. an
    ``Arena``, whose obstacles are drawn too).  Each action is a segment start → end; collisions
    are red crosses; targets are circles of radius 0.25 (green if that method reached them),
    numbered in order.  A reference episode on the case gets its own '(reference)' subplot.
    """
    (xmin, xmax, ymin, ymax), obstacles = _bounds(bounds)
    df = main_fraction(actions[actions["case"] == case])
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
                    TARGET_RADIUS,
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
    proposed: str = "proposed",
    reference_method: str = "rte",
    n_boot: int = 2000,
    seed: int = 0,
) -> Figure:
    """``proposed``'s actions per target (mean, bootstrap CI) vs fleet fraction, per test set,
    with ``reference_method``'s mean (largest fraction) as a dashed horizontal line."""
    rng = np.random.default_rng(seed)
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
