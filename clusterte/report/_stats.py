"""Statistics of the main comparison: bootstrap intervals, paired tests, the summary."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import optimize, stats

from clusterte._io import jsonable as _jsonable
from clusterte.comparisons import Comparison
from clusterte.methods import FAMILY_REFERENCES, HEADLINE, REFERENCE, Row, methods_where
from clusterte.report._metrics import (
    _duplicated_cases,
    _fractions,
    _mean,
    _order_methods,
    _order_test_sets,
    by_condition,
    calibration_summary,
    capability_recovered,
    main_fraction,
    probe_columns,
)

__all__ = [
    "CONTROL_METRICS",
    "HIGHER_IS_BETTER",
    "LOWER_IS_BETTER",
    "SUMMARY_METRICS",
    "TEST_METRICS",
    "VARIANT_METRICS",
    "ATTRIBUTION_REFERENCES",
    "bootstrap_ci",
    "holm",
    "detectable_difference",
    "paired_test",
    "summarize",
]

LOWER_IS_BETTER = frozenset(
    {
        "actions_per_target",
        "actions_per_reached_target",
        "miss_rate",
        "flips",
        "collisions",
        "prediction_error",
        "prediction_error_first5",
        "n_actions",
    }
)
HIGHER_IS_BETTER = frozenset({"success_rate", "capability_recovered", "progress_per_action"})
SUMMARY_METRICS = (
    "actions_per_target",
    "actions_per_reached_target",
    "success_rate",
    "miss_rate",
    "capability_recovered",
    "collisions",
    "flips",
    "prediction_error",
    "progress_per_action",
    "n_actions",
)
TEST_METRICS = ("actions_per_target", "success_rate", "capability_recovered")
#: Metrics of the positive controls (each oracle against ``rte``).
CONTROL_METRICS = (*TEST_METRICS, "prediction_error")
CONTROL_BASELINE = REFERENCE
#: Metrics of each ``proposed`` variant against ``proposed`` and ``rte`` (seed §5).
VARIANT_METRICS = (*TEST_METRICS, "prediction_error_first5", "prediction_error")
VARIANT_REFERENCES = FAMILY_REFERENCES[Row.VARIANT]
#: What each attribution row (the registry's ``Row.ATTRIBUTION``) is tested against (rte too:
#: rte_fleet - rte asks whether fleet-fitted hyperparameters alone help).
ATTRIBUTION_REFERENCES = FAMILY_REFERENCES[Row.ATTRIBUTION]
ALPHA = 0.05
_CASE_HINT = "average the replicates with report.case_metrics first"


def holm(p_values: Sequence[float | None]) -> list[float | None]:
    """Holm-Bonferroni adjusted p-values (step-down, monotone), in the input order.

    The i-th smallest of m p-values becomes ``max_{j <= i} min(1, (m - j + 1) p_(j))``.
    ``None`` / NaN entries stay None and do not count in m.
    """
    finite = [(p, i) for i, p in enumerate(p_values) if p is not None and math.isfinite(p)]
    m = len(finite)
    out: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(sorted(finite)):
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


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


def _t_power(ncp: float, df: int, t_crit: float) -> float:
    """Power of the two-sided t-test with critical value ``t_crit`` at noncentrality ``ncp``.

    The lower tail ``nct.cdf(-t_crit, df, ncp)`` is computed as ``nct.sf(t_crit, df, -ncp)``
    (the same by symmetry); scipy's ``cdf`` returns NaN where that tail is below ~1e-15.
    """
    return float(stats.nct.sf(t_crit, df, ncp) + stats.nct.sf(t_crit, df, -ncp))


def detectable_difference(
    sd: float, n: int, alpha: float = ALPHA, power_level: float = 0.8
) -> float:
    """Smallest true mean difference a two-sided paired t-test detects with ``power_level``.

    With ``n`` pairs whose differences have standard deviation ``sd``, the t statistic of a true
    mean difference ``delta`` follows a noncentral t with ``df = n - 1`` and noncentrality
    ``lambda = delta * sqrt(n) / sd``.  With ``t_c = t.ppf(1 - alpha / 2, df)`` the power is
    ``P(lambda) = nct.sf(t_c, df, lambda) + nct.cdf(-t_c, df, lambda)``; ``lambda*`` solves
    ``P(lambda*) = power_level`` (``brentq``; ``P`` increases from ``alpha`` at 0) and the result
    is ``lambda* * sd / sqrt(n)``.  For large ``n`` it tends to the normal approximation
    ``(z_{1-alpha/2} + z_{power}) * sd / sqrt(n)``; for small ``n`` it is larger.  The paired
    tests themselves are Wilcoxon, whose efficiency relative to the t-test is about 0.95 for
    normal differences, so this is a (slightly optimistic) guide to what the study can resolve.

    Parameters
    ----------
    sd : float
        Standard deviation of the paired differences (ddof=1).
    n : int
        Number of pairs.
    alpha : float, default=0.05
        Two-sided significance level.
    power_level : float, default=0.8
        Required power, in ``(alpha, 1)``.

    Returns
    -------
    float
        >= 0; NaN if ``n < 2`` or ``sd`` is not finite or negative; 0.0 if ``sd`` is 0.
    """
    if not 0 < alpha < 1:
        raise ValueError("alpha must be in (0, 1)")
    if not alpha < power_level < 1:
        raise ValueError("power_level must be in (alpha, 1)")
    sd = float(sd)
    if n < 2 or not math.isfinite(sd) or sd < 0:
        return math.nan
    if sd == 0:
        return 0.0
    df = int(n) - 1
    t_crit = float(stats.t.ppf(1 - alpha / 2, df))
    hi = t_crit + float(stats.norm.ppf(power_level)) + 1.0
    while _t_power(hi, df, t_crit) < power_level:
        hi *= 2
    ncp = optimize.brentq(
        lambda lam: _t_power(lam, df, t_crit) - power_level, 0.0, hi, xtol=1e-12, rtol=1e-12
    )
    return float(ncp * sd / math.sqrt(n))


def _better(metric: str, diff: float, method_a: str, method_b: str) -> str | None:
    if not math.isfinite(diff):
        return None
    if diff == 0:
        return "tie"
    lower = metric in LOWER_IS_BETTER
    return method_a if (diff < 0) == lower else method_b


def _case_pairs(
    episodes: pd.DataFrame, metric: str, method_a: str, method_b: str, test_set: str
) -> pd.DataFrame:
    """Columns ``a``, ``b``: the methods' finite values on their shared cases, by case."""
    if metric == "capability_recovered" and metric not in episodes.columns:
        episodes = capability_recovered(episodes)
    df = main_fraction(episodes[episodes["test_set"] == test_set])
    vals = {}
    for m in (method_a, method_b):
        sub = df[df["method"] == m]
        if sub["case"].duplicated().any():
            raise ValueError(f"several episodes per case for {m!r} in {test_set!r}; {_CASE_HINT}")
        vals[m] = sub.set_index("case")[metric].astype(float)
    pair = pd.concat([vals[method_a].rename("a"), vals[method_b].rename("b")], axis=1, join="inner")
    return pair[np.isfinite(pair["a"]) & np.isfinite(pair["b"])].sort_index()


def _difference_stats(
    pair: pd.DataFrame,
    d: np.ndarray,
    n_boot: int,
    rng: np.random.Generator,
    level: float,
    power_level: float,
) -> dict[str, Any]:
    """Means, bootstrap interval, spread and detectable size of the differences ``d``."""
    out: dict[str, Any] = {
        "n_pairs": int(d.size),
        "mean_a": _mean(pair["a"]),
        "mean_b": _mean(pair["b"]),
        "mean_difference": _mean(d),
        "ci": list(bootstrap_ci(d, n_boot, rng, level)),
        "ci_level": level,
        "sd_difference": float(np.std(d, ddof=1)) if d.size >= 2 else None,
        "detectable_difference": None,
        "power_level": power_level,
    }
    if d.size >= 2:
        out["detectable_difference"] = detectable_difference(
            out["sd_difference"], d.size, ALPHA, power_level
        )
    return out


def _signed_rank_test(d: np.ndarray) -> dict[str, Any]:
    """``statistic``, ``p_value``, ``test`` and ``all_zero`` of the Wilcoxon test of ``d``."""
    out: dict[str, Any] = {
        "statistic": None,
        "p_value": None,
        "test": "wilcoxon",
        "all_zero": False,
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
    return out


def paired_test(
    episodes: pd.DataFrame,
    metric: str,
    method_a: str,
    method_b: str,
    test_set: str,
    n_boot: int = 2000,
    rng: np.random.Generator | None = None,
    level: float = 0.95,
    power_level: float = 0.8,
) -> dict:
    """Paired comparison of ``method_a`` and ``method_b`` on ``metric`` over shared cases.

    Pairs by ``case`` within ``test_set`` (largest fleet fraction only; cases where either value
    is NaN are dropped); ``episodes`` must be case rows (:func:`~clusterte.report.case_metrics`:
    one row per case and method, replicates averaged).  Wilcoxon signed-rank, two-sided (scipy default ``zero_method='wilcox'``:
    zero differences are dropped).  If every difference is zero the test is undefined: then
    ``p_value = 1.0`` and ``test = 'all differences zero'``.  ``better`` names the method with the
    better mean for the metric ('tie' for equal means); ``significant`` is ``p_value < 0.05``.
    ``rng`` defaults to ``np.random.default_rng(0)``.  ``sd_difference`` is the standard
    deviation of the differences (ddof=1) and ``detectable_difference`` the smallest true mean
    difference a two-sided paired t-test at alpha=0.05 detects with ``power_level`` power for
    this ``n_pairs`` and sd (:func:`detectable_difference`); both None for fewer than 2 pairs.

    Parameters
    ----------
    episodes : DataFrame
        Output of :func:`~clusterte.report.case_metrics` (or of
        :func:`~clusterte.report.episode_metrics` with one replicate per case).
    metric : str
        One of :data:`LOWER_IS_BETTER` or :data:`HIGHER_IS_BETTER`.
    method_a, method_b : str
    test_set : str
    n_boot : int, default=2000
        Bootstrap resamples of the mean difference's interval.
    rng : numpy.random.Generator, optional
    level : float, default=0.95
    power_level : float, default=0.8
        Power behind ``detectable_difference``.

    Returns
    -------
    dict
        JSON-able: ``n_pairs``, ``mean_a``, ``mean_b``, ``mean_difference`` (a - b), ``ci``,
        ``sd_difference``, ``detectable_difference``, ``power_level``, ``statistic``,
        ``p_value``, ``test``, ``all_zero``, ``better``, ``significant``, ...

    Raises
    ------
    ValueError
        If ``metric`` has no known direction, or a method has several rows for one case
        (replicates not averaged).
    """
    if metric not in LOWER_IS_BETTER and metric not in HIGHER_IS_BETTER:
        raise ValueError(f"no direction known for metric {metric!r}")
    rng = np.random.default_rng(0) if rng is None else rng
    pair = _case_pairs(episodes, metric, method_a, method_b, test_set)
    d = (pair["a"] - pair["b"]).to_numpy()
    out: dict[str, Any] = {
        "metric": metric,
        "test_set": test_set,
        "method_a": method_a,
        "method_b": method_b,
        **_difference_stats(pair, d, n_boot, rng, level, power_level),
        **_signed_rank_test(d),
        "lower_is_better": metric in LOWER_IS_BETTER,
    }
    out["better"] = _better(metric, out["mean_difference"], method_a, method_b)
    p = out["p_value"]
    out["significant"] = bool(p is not None and math.isfinite(p) and p < ALPHA)
    return _jsonable(out)


def summarize(
    episodes: pd.DataFrame,
    baseline_methods: Sequence[str],
    proposed: str = HEADLINE,
    n_boot: int = 2000,
    seed: int = 0,
    *,
    calibration: pd.DataFrame | None = None,
    variants: Sequence[str] | None = None,
    attribution: Sequence[str] = (),
    primary: Sequence[tuple[str, str]] = (),
) -> dict:
    """JSON-able summary of the main comparison (largest fleet fraction only).

    ``{"methods": {test_set: {method: {metric: mean, metric_ci: [lo, hi], metric_n: k, "n": n}}},
    "tests": {test_set: {"<proposed>_vs_<b>": {metric: paired_test(...)}}},
    "controls": {test_set: {"<oracle>_vs_rte": {metric: paired_test(...)}}},
    "by_condition": by_condition(...), "calibration": {test_set: {method: {dim: rms_z}}}, ...}``.
    Means skip NaN; ``n`` counts cases.  Tests are made for every test set holding ``proposed``
    and each baseline present there (the reference set has neither) on :data:`TEST_METRICS`.
    The positive controls pair each oracle (a method with an ``oracle`` table) present together
    with ``rte`` in a test set against ``rte`` on :data:`CONTROL_METRICS`; a test set without
    such a pair has no ``controls`` entry.  A comparison of priors means something only where
    the oracle significantly beats ``rte``.  ``capability_recovered`` is computed if absent.
    ``variants`` (default: the registry's ``Row.VARIANT`` methods present) are each tested
    against :data:`VARIANT_REFERENCES` on
    :data:`VARIANT_METRICS`, under ``summary["variants"][test_set]["<variant>_vs_<ref>"]``.
    ``attribution`` rows (the registry's ``Row.ATTRIBUTION``) come after the variants, each
    tested against :data:`ATTRIBUTION_REFERENCES` under
    ``summary["attribution"][test_set]["<row>_vs_<ref>"]``. ``primary``: the declared primary
    comparisons ``(a, b)``, tested last on ``actions_per_target`` with Holm-adjusted p-values
    over the family of each test set (``summary["primary"][test_set]["<a>_vs_<b>"]``: the paired
    test plus ``p_holm``). With probe-set columns (``probe_error_<n>``) ``summary["probe"]
    [test_set][method][column]`` holds their mean, CI and n (cases with that many actions).
    Every interval and test draws from a stream of its own, named by what it draws (e.g. the
    test of ``a`` against ``b`` on a metric in a test set): adding or removing a method, a
    family or a comparison leaves every other number as it was, and a pair tested in two
    families (a main test and a primary comparison) gets the same interval in both.

    Parameters
    ----------
    episodes : DataFrame
        Case rows: output of :func:`~clusterte.report.case_metrics` (optionally through
        :func:`~clusterte.report.capability_recovered`); episode rows with one replicate per case
        work too.
    baseline_methods : sequence of str
        Methods ``proposed`` is tested against.
    proposed : str, default: :data:`clusterte.methods.HEADLINE`
    n_boot : int, default=2000
    seed : int, default=0
        Seed of every stream (with each stream's name).
    calibration : DataFrame, optional
        Output of :func:`~clusterte.report.calibration`, stored as ``summary["calibration"]``
        (via :func:`~clusterte.report.calibration_summary`); ``{}`` if not given.

    Returns
    -------
    dict
        JSON-able (NaN as None).

    Raises
    ------
    ValueError
        If the main fraction has several rows for one (test set, method, case): replicates not
        averaged.
    """
    if "capability_recovered" not in episodes.columns:
        episodes = capability_recovered(episodes)
    main = main_fraction(episodes)
    if _duplicated_cases(main):
        raise ValueError(f"several rows per (test_set, method, case); {_CASE_HINT}")
    if variants is None:
        variants = list(methods_where(lambda s: s.row is Row.VARIANT))
        variants = [v for v in variants if v in set(main["method"])]
    draws = _Draws(main, n_boot, seed)
    fractions = _fractions(main) if len(main) else pd.Series(dtype=float)
    summary: dict[str, Any] = {
        "methods": {},
        "tests": {},
        "controls": {},
        "by_condition": by_condition(main),
        "calibration": calibration_summary(calibration) if calibration is not None else {},
        "fleet_fraction": float(fractions.max()) if len(fractions) else None,
        "n_boot": int(n_boot),
        "seed": int(seed),
        "proposed": proposed,
        "baselines": list(baseline_methods),
    }
    for ts in draws.test_sets():
        _main_family(draws, summary, ts, baseline_methods, proposed, {*variants, *attribution})
    summary["variants"] = _extra_rows(draws, summary, variants, VARIANT_REFERENCES)
    if attribution:
        summary["attribution"] = _extra_rows(draws, summary, attribution, ATTRIBUTION_REFERENCES)
    if primary:
        summary["primary"] = _primary_family(draws, primary)
    probes = probe_columns(main.columns)
    if probes:
        summary["probe"] = _probe_table(draws, probes)
    return _jsonable(summary)


@dataclass
class _Draws:
    """The main fraction's case rows and the streams the intervals and tests draw from: one per
    number, named by what it draws (issue #31), so that no number depends on which others were
    drawn before it."""

    main: pd.DataFrame
    n_boot: int
    seed: int

    def stream(self, *name: str) -> np.random.Generator:
        """The Generator of the draws named ``name`` (e.g. ``("test", "seen", a, b, metric)``)."""
        digest = hashlib.sha256("\x1f".join(name).encode()).digest()
        words = np.frombuffer(digest[:16], dtype=np.uint32).tolist()
        return np.random.default_rng(np.random.SeedSequence([int(self.seed), *words]))

    def test_sets(self) -> list[str]:
        return _order_test_sets(self.main["test_set"].unique())

    def rows(self, test_set: str) -> pd.DataFrame:
        return self.main[self.main["test_set"] == test_set]

    def method_entry(self, ep: pd.DataFrame, test_set: str, method: str) -> dict[str, Any]:
        """Mean, bootstrap CI and count of every summary metric of one method's cases."""
        entry: dict[str, Any] = {"n": len(ep), "n_cases": int(ep["case"].nunique())}
        for metric in SUMMARY_METRICS:
            if metric not in ep.columns:
                continue
            v = ep[metric].astype(float).to_numpy()
            rng = self.stream("method", test_set, method, metric)
            entry[metric] = _mean(v)
            entry[f"{metric}_ci"] = list(bootstrap_ci(v, self.n_boot, rng))
            entry[f"{metric}_n"] = int(np.isfinite(v).sum())
        return entry

    def test(self, metric: str, a: str, b: str, test_set: str) -> dict:
        rng = self.stream("test", test_set, a, b, metric)
        return paired_test(self.main, metric, a, b, test_set, n_boot=self.n_boot, rng=rng)


def _main_family(
    draws: _Draws, summary: dict, ts: str, baselines, proposed: str, later: set[str]
) -> None:
    """One test set's method entries (all but the ``later`` rows), the headline method's tests
    against each baseline and the positive controls, into ``summary``."""
    sub = draws.rows(ts)
    summary["methods"][ts] = {
        m: draws.method_entry(sub[sub["method"] == m], ts, m)
        for m in _order_methods(sub["method"].unique())
        if m not in later
    }
    present = set(sub["method"])
    if proposed in present:
        summary["tests"][ts] = {
            Comparison(proposed, b).key: {
                metric: draws.test(metric, proposed, b, ts) for metric in TEST_METRICS
            }
            for b in baselines
            if b != proposed and b in present
        }
    if CONTROL_BASELINE in present:
        controls = {
            Comparison(o, CONTROL_BASELINE).key: {
                metric: draws.test(metric, o, CONTROL_BASELINE, ts)
                for metric in CONTROL_METRICS
                if metric in draws.main.columns
            }
            for o in methods_where(lambda s: s.oracle is not None)
            if o in present
        }
        if controls:
            summary["controls"][ts] = controls


def _extra_rows(
    draws: _Draws, summary: dict, rows: Sequence[str], references: Sequence[str]
) -> dict[str, Any]:
    """Method entries (into ``summary["methods"]``) and tests of rows drawn after the main
    table (variants, then attribution rows), so that adding them leaves every other number."""
    out: dict[str, Any] = {}
    for ts in draws.test_sets():
        sub = draws.rows(ts)
        present = set(sub["method"])
        entries = {**summary["methods"].get(ts, {})}
        for r in rows:
            if r in present:
                entries[r] = draws.method_entry(sub[sub["method"] == r], ts, r)
        summary["methods"][ts] = {m: entries[m] for m in _order_methods(entries)}
        tests = {
            Comparison(r, ref).key: {
                metric: draws.test(metric, r, ref, ts)
                for metric in VARIANT_METRICS
                if metric in draws.main.columns
            }
            for r in rows
            if r in present
            for ref in references
            if ref in present and ref != r
        }
        if tests:
            out[ts] = tests
    return out


def _primary_family(draws: _Draws, primary: Sequence[tuple[str, str]]) -> dict[str, Any]:
    """The declared primary comparisons per test set, Holm-adjusted over each set's family."""
    out: dict[str, Any] = {}
    for ts in draws.test_sets():
        present = set(draws.rows(ts)["method"])
        family = {
            Comparison(a, b).key: draws.test("actions_per_target", a, b, ts)
            for a, b in primary
            if a in present and b in present
        }
        adjusted = holm([t.get("p_value") for t in family.values()])
        for t, p in zip(family.values(), adjusted, strict=True):
            t["p_holm"] = p
            t["significant_holm"] = p is not None and p < ALPHA
        if family:
            out[ts] = family
    return out


def _probe_table(draws: _Draws, probes: Sequence[str]) -> dict[str, Any]:
    """Mean, CI and count of each probe-set column per test set and method (drawn last: a
    probe set leaves every other number as it was)."""
    out: dict[str, Any] = {}
    for ts in draws.test_sets():
        sub = draws.rows(ts)
        table = {}
        for m in _order_methods(sub["method"].unique()):
            rows = sub[sub["method"] == m]
            table[m] = {}
            for col in probes:
                v = rows[col].astype(float).to_numpy()
                if np.isfinite(v).any():
                    table[m][col] = {
                        "mean": _mean(v),
                        "ci": list(
                            bootstrap_ci(v, draws.n_boot, draws.stream("probe", ts, m, col))
                        ),
                        "n": int(np.isfinite(v).sum()),
                    }
        if any(table.values()):
            out[ts] = {m: t for m, t in table.items() if t}
    return out
