"""Fleet density held within a world: the dose-response of issue #30.

Between draws, fleet density travels with everything else that differs between worlds (their
situations, their gap, their size). Within one draw the world is fixed: the fleet methods are
re-fitted on nested subsets of the draw's own archive, the first ``n`` fleet robots of each
situation (robot order; a situation with fewer robots keeps all of them), and run again on the
draw's seen cases with the same test robots, targets and planner seeds as its evaluation
(common random numbers), so each level's gap closure ``(rte - method) / (rte - oracle)`` is
measured against the same rte and oracle episodes.

- :func:`nested_subset`: the experiences of level ``n``.
- :func:`density_rows`: a level's runs as rows the draw's own case table can hold.
- :func:`density_closures`: each (level, method)'s gap closure and its Fieller interval, and
  the :class:`~clusterte.robustness.ClosureData` to pool over draws.
- :func:`dose_response_table`, :func:`plot_dose_response`: pooled over draws.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import pandas as pd

from clusterte.fleet_subsets import nested_subset
from clusterte.robustness import (
    ClosureData,
    closure_data,
    draw_gap_closure,
    pooled_gap_closure,
)

__all__ = [
    "DENSITY_TEST_SET",
    "density_closures",
    "density_rows",
    "dose_response_table",
    "half_closure_level",
    "nested_subset",
    "plot_dose_response",
]

#: Test set of a level's runs (``density-<n>``), relabelled ``seen`` for the closures.
DENSITY_TEST_SET = "density"


def density_rows(cases: pd.DataFrame, level: int) -> pd.DataFrame:
    """A level's case rows (:func:`clusterte.report.case_metrics` of its runs, test set
    ``density-<level>``) as ``seen`` rows of ``<method>@<level>``."""
    rows = cases[cases["test_set"] == f"{DENSITY_TEST_SET}-{level}"].copy()
    rows["method"] = rows["method"] + f"@{level}"
    rows["test_set"] = "seen"
    return rows


def density_closures(
    main_cases: pd.DataFrame, level_cases: Mapping[int, pd.DataFrame], methods: Sequence[str]
) -> tuple[pd.DataFrame, dict[tuple[str, int], ClosureData | None]]:
    """Each (method, level)'s gap closure in one draw.

    Parameters
    ----------
    main_cases : DataFrame
        The draw's ``cases_metrics.parquet`` (its rte and oracle rows on seen cases).
    level_cases : mapping
        Level -> the case rows of its runs (:func:`density_rows`).
    methods : sequence of str
        The fleet methods re-fitted.

    Returns
    -------
    table : DataFrame
        One row per (method, level): ``method, robots_per_situation, n_cases, gap_closure,
        ci_low, ci_high, mean_difference`` (method - rte, actions per target).
    data : dict
        (method, level) -> its paired differences, to pool over draws.
    """
    rows, data = [], {}
    for level, cases in sorted(level_cases.items()):
        frame = pd.concat([main_cases, cases], ignore_index=True)
        for method in methods:
            d = closure_data(frame, f"{method}@{level}")
            data[(method, level)] = d
            g = draw_gap_closure(d)
            rows.append(
                {
                    "method": method,
                    "robots_per_situation": level,
                    "n_cases": 0 if d is None else d.n_cases,
                    "gap_closure": g.estimate,
                    "ci_low": None if g.ci is None else g.ci[0],
                    "ci_high": None if g.ci is None else g.ci[1],
                    "mean_difference": None if d is None else d.method_difference,
                }
            )
    return pd.DataFrame(rows), data


def dose_response_table(
    per_draw: Sequence[dict[tuple[str, int], ClosureData | None]],
) -> pd.DataFrame:
    """Each (method, level)'s gap closure pooled over draws (Fieller on random effects,
    :func:`clusterte.robustness.pooled_gap_closure`): ``method, robots_per_situation, draws,
    gap_closure, ci_low, ci_high``."""
    keys = sorted({k for d in per_draw for k in d})
    rows = []
    for method, level in keys:
        g = pooled_gap_closure([d.get((method, level)) for d in per_draw])
        rows.append(
            {
                "method": method,
                "robots_per_situation": level,
                "draws": g.n,
                "gap_closure": g.estimate,
                "ci_low": None if g.ci is None else g.ci[0],
                "ci_high": None if g.ci is None else g.ci[1],
            }
        )
    table = pd.DataFrame(rows).astype(object)
    return table.where(table.notna(), None)


def half_closure_level(pooled: pd.DataFrame, method: str) -> int | None:
    """The fewest robots per situation at which ``method``'s pooled closure is at least one
    half (None if no level reaches it)."""
    rows = pooled[(pooled["method"] == method) & (pooled["gap_closure"] >= 0.5)]
    return None if rows.empty else int(rows["robots_per_situation"].min())


def plot_dose_response(per_draw: pd.DataFrame, pooled: pd.DataFrame):
    """Gap closure against robots per situation: one thin line per draw, the pooled closure
    and its interval bold, one panel per method. ``per_draw`` has a ``draw`` column."""
    from clusterte.plotting import plt

    methods = list(dict.fromkeys(pooled["method"])) or list(dict.fromkeys(per_draw["method"]))
    fig, axes = plt.subplots(
        1, max(len(methods), 1), figsize=(4.2 * max(len(methods), 1), 3.6), squeeze=False
    )
    for ax, method in zip(axes[0], methods, strict=False):
        for draw, g in per_draw[per_draw["method"] == method].groupby("draw"):
            g = g.sort_values("robots_per_situation")
            ax.plot(g["robots_per_situation"], g["gap_closure"], "-o", lw=0.8, ms=3, alpha=0.5,
                    label=f"draw {draw}")  # fmt: skip
        p = pooled[pooled["method"] == method].sort_values("robots_per_situation")
        if not p.empty:
            x, y, lo, hi = (
                pd.to_numeric(p[c], errors="coerce").astype(float)
                for c in ("robots_per_situation", "gap_closure", "ci_low", "ci_high")
            )
            ax.fill_between(x, lo, hi, color="k", alpha=0.12)
            ax.plot(x, y, "-s", color="k", lw=2, label="pooled (Fieller 95 %)")
        ax.axhline(0.5, color="grey", ls=":", lw=1)
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_title(method)
        ax.set_xlabel("fleet robots per situation (within the draw)")
        ax.set_ylabel("gap closure (rte − method) / (rte − oracle)")
        ax.legend(fontsize=6)
    fig.tight_layout()
    return fig
