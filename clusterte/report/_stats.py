"""Statistics of the main comparison: bootstrap intervals, paired tests, the summary."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from clusterte.report._metrics import (
    _fractions,
    _mean,
    _order_methods,
    _order_test_sets,
    capability_recovered,
    main_fraction,
)

__all__ = [
    "HIGHER_IS_BETTER",
    "LOWER_IS_BETTER",
    "SUMMARY_METRICS",
    "TEST_METRICS",
    "bootstrap_ci",
    "paired_test",
    "summarize",
]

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
TEST_METRICS = ("actions_per_target", "success_rate", "capability_recovered")
ALPHA = 0.05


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


def bootstrap_ci(
    values, n_boot: int, rng: np.random.Generator, level: float = 0.95
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean of ``values`` (NaN dropped).

    ``(nan, nan)`` for no finite values; ``(v, v)`` for a single value.

    Parameters
    ----------
    values : array-like of shape (n,)
    n_boot : int
        Bootstrap resamples (>= 1).
    rng : numpy.random.Generator
        Advanced by ``n_boot * n`` integer draws.
    level : float, default=0.95

    Returns
    -------
    (lo, hi) : tuple of 2 float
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

    Parameters
    ----------
    episodes : DataFrame
        Output of :func:`~clusterte.report.episode_metrics`.
    metric : str
        One of :data:`LOWER_IS_BETTER` or :data:`HIGHER_IS_BETTER`.
    method_a, method_b : str
    test_set : str
    n_boot : int, default=2000
        Bootstrap resamples of the mean difference's interval.
    rng : numpy.random.Generator, optional
    level : float, default=0.95

    Returns
    -------
    dict
        JSON-able: ``n_pairs``, ``mean_a``, ``mean_b``, ``mean_difference`` (a - b), ``ci``,
        ``statistic``, ``p_value``, ``test``, ``all_zero``, ``better``, ``significant``, ...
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

    Parameters
    ----------
    episodes : DataFrame
        Output of :func:`~clusterte.report.episode_metrics` (or
        :func:`~clusterte.report.capability_recovered`).
    baseline_methods : sequence of str
        Methods ``proposed`` is tested against.
    proposed : str, default="proposed"
    n_boot : int, default=2000
    seed : int, default=0
        Seed of the one Generator shared by every interval and test, in order.

    Returns
    -------
    dict
        JSON-able (NaN as None).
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
