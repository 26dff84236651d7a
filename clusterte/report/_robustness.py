"""The Markdown report of the robustness study (issue #23; moved here from the flow, issue #31).

:func:`robustness_results_markdown` is the study's ``results.md``: :func:`robustness_markdown`
(the draws, their gap closures, calibration and dose-response, the pooled comparisons) followed
by :func:`robustness_diagnostics_markdown` (where the fleet priors fall short, per situation).
The inputs are the robustness summary that :func:`flows.robustness.robustness` writes as
``summary.json`` and the per-(draw, method, situation) frame it writes as
``diagnostics.parquet`` (:func:`clusterte.report.situation_diagnostics` with a ``draw``
column).

P-values use the tables' formatter (:func:`clusterte.report._tables._fmt_p`) with the
robustness report's spelling ``< 0.001`` (the evaluation tables write ``<0.001``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import pandas as pd

from clusterte.comparisons import Comparison
from clusterte.methods import CONTROL, REFERENCE
from clusterte.report._tables import _fmt_p

__all__ = [
    "ROBOT_BINS",
    "robustness_diagnostics_markdown",
    "robustness_markdown",
    "robustness_results_markdown",
]

#: Fleet robots per situation, binned for the pooled diagnostics table: ``(lo, hi)`` inclusive.
ROBOT_BINS = ((0, 0), (1, 3), (4, 6), (7, 10**6))

_INTRO = (
    "Per draw: a fleet world, a systematic reality gap (severity g: 1 is the base config's "
    "gap), a number of fleet robots in each situation and a deployment seed of its own "
    "(fleet robots, test cases, targets, planner seeds, jitter; the design-time stages are "
    "the base config's); seen cases, actions per target, paired Wilcoxon per draw; pooled: "
    "random effects over the draws' mean differences (the draw a random effect: the "
    "question is the family of deployments, not these draws), DerSimonian-Laird tau², "
    "Hartung-Knapp interval and p (t with draws − 1 df: with few draws the normal interval "
    "is too narrow), Holm over the declared comparisons. Gap closure (rte − method) / "
    "(rte − oracle) with Fieller's 95 % interval: per draw from the paired cases (t with "
    "cases − 1 df, the covariance of the two differences from their shared rte), pooled "
    "from random effects on each draw's method − rte − closure × (oracle − rte); "
    "unbounded where the control (oracle − rte) is not significant."
)
_CALIBRATION_CAPTION = (
    "Leave-one-experience-out replay on the draw's own fleet experiences "
    "(`clusterte.adapt.calibration`): tau² as a multiple of the cluster noise, the "
    "evidence's temper, and the mean log predictive density per replayed step at the "
    "chosen point and at proposed_sub's own (tau² 0, temper 1)."
)
_DOSE_CAPTION = (
    "Each draw's fleet methods re-fitted on the first n fleet robots of every situation "
    "(a situation with fewer keeps all of them) and run on the draw's seen cases with "
    "its test robots, targets and planner seeds; gap closure against the draw's own "
    "rte and oracle episodes, pooled over draws (Fieller on random effects)."
)
_DIAGNOSTICS_CAPTION = (
    "Gap closure = (rte − method) / (rte − oracle) per situation; a (draw, situation) where "
    "the oracle does not beat rte has no closure and is left out of every column (counted "
    "below); prior error: the probe set's error before any action (m), the method's and "
    "rte's (the intact simulated prior)."
)


def _p(p) -> str:
    """A p-value: ``–`` (None), ``< 0.001`` or three decimals."""
    return _fmt_p(p, below="< 0.001")


def _opt(value, spec: str) -> str:
    """``value`` formatted with ``spec``, ``–`` when it is None (NaN stays ``nan``)."""
    return "–" if value is None else format(value, spec)


def _closure(value, ci) -> str:
    """A gap closure and its interval: ``0.43 [0.22, 0.64]``, ``[unbounded]`` without one."""
    if value is None:
        return "–"
    interval = "unbounded" if ci is None else f"{ci[0]:+.2f}, {ci[1]:+.2f}"
    return f"{value:+.2f} [{interval}]"


def _fleet(spec: Mapping) -> str:
    """A draw's fleet robots per situation: ``3-8 (mean 5.1)``."""
    counts = spec.get("robots_by_situation")
    if not counts:
        return str(spec["robots_per_situation"])
    return f"{min(counts)}–{max(counts)} (mean {sum(counts) / len(counts):.1f})"


def _draw_row(d: Mapping) -> str:
    """One row of the draws table: spec, intact prediction error, the control and situations."""
    spec = d["spec"]
    ctrl = (
        (d["primary"]["seen"].get(Comparison(CONTROL, REFERENCE).key) or {}) if d["primary"] else {}
    )
    err = d["reality_gap"]["intact_prediction_error"]
    counts = spec.get("robots_by_situation") or [None] * len(spec["situations"])
    names = ", ".join(
        name if n is None else f"{name} ({n})"
        for name, n in zip(spec["situations"], counts, strict=True)
    )
    return (
        f"| {spec['index']} | {spec.get('seed', '–')} | {spec['gap_scale']:.2f} | "
        f"{_fleet(spec)} | {_opt(err, '.3f')} | "
        f"{_opt(ctrl.get('mean_difference'), '+.2f')} ({_p(ctrl.get('p_value'))}) | {names} |"
    )


def _draws_table(draws: Sequence[Mapping]) -> list[str]:
    lines = ["", "## Draws", ""]
    lines.append(
        "| draw | seed | g | fleet robots per situation | intact prediction error (m) | "
        "oracle − rte (p) | situations (fleet robots) |"
    )
    lines.append("|---:|---:|---:|---:|---:|---:|---|")
    return lines + [_draw_row(d) for d in draws]


def _closure_table(draws: Sequence[Mapping]) -> list[str]:
    """Each draw's gap closure per method (the methods in first-seen order); none: no table."""
    methods = list(dict.fromkeys(m for d in draws for m in d.get("gap_closure", {})))
    if not methods:
        return []
    lines = ["", "## Gap closure per draw (Fieller 95 % interval, seen cases)", ""]
    lines.append("| draw | " + " | ".join(methods) + " |")
    lines.append("|---:|" + "---:|" * len(methods))
    for d in draws:
        ci = d.get("gap_closure_ci") or {}
        cells = [_closure(d["gap_closure"].get(m), ci.get(m)) for m in methods]
        lines.append(f"| {d['spec']['index']} | " + " | ".join(cells) + " |")
    return lines


def _calibration_row(d: Mapping) -> str:
    c = d["calibration"]
    return (
        f"| {d['spec']['index']} | {c['tau_scale']:g} | {c['temper']:g} | "
        f"{_opt(c.get('log_score'), '.3f')} | {_opt(c.get('log_score_uncalibrated'), '.3f')} | "
        f"{c.get('n_experiences')} ({c.get('n_steps')}) | "
        + ", ".join(f"{v:.2g}" for v in c["between_var"])
        + " |"
    )


def _calibration_table(draws: Sequence[Mapping]) -> list[str]:
    """The calibration of the draws that have one (``calibration``); none: no table."""
    calibrated = [d for d in draws if d.get("calibration")]
    if not calibrated:
        return []
    lines = ["", "## The calibration each draw's fleet chose (proposed_temper, proposed_cal)", ""]
    lines.append(_CALIBRATION_CAPTION)
    lines += [
        "",
        "| draw | tau² scale | temper | log score | proposed_sub's | experiences (steps) "
        "| moment tau² (dx, dy, dyaw) |",
        "|---:|---:|---:|---:|---:|---:|---|",
    ]
    return lines + [_calibration_row(d) for d in calibrated]


def _dose_response_section(dose: Mapping | None) -> list[str]:
    """The pooled dose-response table and each method's half-closure level; none: nothing."""
    if not dose:
        return []
    lines = ["", "## Dose-response within worlds (robots per situation, nested subsets)", ""]
    lines.append(_DOSE_CAPTION)
    lines += ["", "| method | robots per situation | draws | gap closure [95% CI] |",
              "|---|---:|---:|---:|"]  # fmt: skip
    for r in dose["pooled"]:
        ci = None if r["ci_low"] is None else (r["ci_low"], r["ci_high"])
        lines.append(
            f"| {r['method']} | {r['robots_per_situation']} | {r['draws']} | "
            f"{_closure(r['gap_closure'], ci)} |"
        )
    halves = ", ".join(
        f"{m}: {'not reached' if n is None else n}" for m, n in dose["half_closure_level"].items()
    )
    return lines + [
        "",
        f"Fewest robots per situation with a pooled closure of at least 0.5: {halves}.",
    ]


def _pooled_row(name: str, e: Mapping) -> str:
    per = ", ".join(_opt(v, "+.2f") for v in e["per_draw"])
    label = Comparison.from_key(name).label
    if "estimate" not in e:
        return f"| {label} | – | – | – | – | – | – | {per} |"
    return (
        f"| {label} | {e['estimate']:+.2f} [{e['ci'][0]:+.2f}, {e['ci'][1]:+.2f}] | "
        f"{_p(e['p_value'])} | {_p(e.get('p_holm'))} | {e['tau2']:.3f} | "
        f"{e['i2']:.2f} | {_closure(e.get('gap_closure'), e.get('gap_closure_ci'))} | "
        f"{per} |"
    )


def _pooled_table(pooled: Mapping[str, Mapping]) -> list[str]:
    lines = ["", "## Pooled (random effects over draws, Hartung-Knapp)", ""]
    lines.append(
        "| comparison | estimate [95% CI] | p | p (Holm) | tau² | I² | gap closure [95% CI] "
        "| per draw |"
    )
    lines.append("|---|---:|---:|---:|---:|---:|---:|---|")
    return lines + [_pooled_row(name, e) for name, e in pooled.items()]


def robustness_markdown(summary: Mapping) -> str:
    """The study's results.md without its diagnostics: the draws and their positive control
    first, each draw's gap closures, calibration and the dose-response, then every pooled
    comparison (Holm-adjusted p and gap closure with intervals).

    Parameters
    ----------
    summary : dict
        The robustness summary: ``{"draws": [draw, ...], "pooled": {name: entry},
        "dose_response": {...} (optional)}``.  A ``draw`` has ``"spec"`` (``index``,
        ``gap_scale``, ``situations``, ``robots_per_situation``; optional ``seed`` and
        ``robots_by_situation``, one count per situation), ``"reality_gap"``
        (``{"intact_prediction_error": float | None}``), ``"primary"`` (``{}`` or ``{"seen":
        {"oracle_vs_rte": {"mean_difference", "p_value"}}}``), ``"gap_closure"`` (``{method:
        float | None}``), optional ``"gap_closure_ci"`` (``{method: [lo, hi] | None}``) and
        optional ``"calibration"`` (``tau_scale``, ``temper``, ``between_var`` (3 floats),
        ``log_score``, ``log_score_uncalibrated``, ``n_experiences``, ``n_steps``).  A pooled
        ``entry`` (:func:`clusterte.robustness.pool_draws`) has ``per_draw`` and, when it has
        an estimate, ``estimate``, ``ci``, ``p_value``, ``p_holm``, ``tau2``, ``i2``,
        ``gap_closure``, ``gap_closure_ci``.  ``dose_response`` is ``{"pooled": [{"method",
        "robots_per_situation", "draws", "gap_closure", "ci_low", "ci_high"}, ...],
        "half_closure_level": {method: int | None}}``.

    Returns
    -------
    str
        The Markdown, ending in a newline.
    """
    draws = summary["draws"]
    lines = ["# Robustness over drawn deployments", "", _INTRO]
    lines += _draws_table(draws)
    lines += _closure_table(draws)
    lines += _calibration_table(draws)
    lines += _dose_response_section(summary.get("dose_response"))
    lines += _pooled_table(summary["pooled"])
    lines.append("")
    return "\n".join(lines)


def _bin_label(lo: int, hi: int) -> str:
    return f"{lo}" if lo == hi else (f"{lo}-{hi}" if hi < 10**6 else f">= {lo}")


def _diagnostics_rows(with_data: pd.DataFrame) -> list[str]:
    """Per method and :data:`ROBOT_BINS` bin with data: count and the columns' means."""
    lines = []
    for method, g in with_data.groupby("method", sort=False):
        for lo, hi in ROBOT_BINS:
            b = g[(g["fleet_robots"] >= lo) & (g["fleet_robots"] <= hi)]
            if b.empty:
                continue
            lines.append(
                f"| {method} | {_bin_label(lo, hi)} | {len(b)} | {b['gap_closure'].mean():+.2f} | "
                f"{b['prior_error'].mean():.3f} | {b['prior_error_reference'].mean():.3f} | "
                f"{b['top_weight_5'].mean():.2f} |"
            )
    return lines


def _left_out(diag: pd.DataFrame) -> list[str]:
    """The sentence counting, per method, the (draw, situation)s without a closure."""
    rows = diag.groupby("method", sort=False)["gap_closure"]
    left_out = {m: (int(g.isna().sum()), len(g)) for m, g in rows}
    if not any(n for n, _ in left_out.values()):
        return []
    return [
        "",
        "Left out (no closure: the oracle does not beat rte there), of the (draw, "
        "situation)s with seen cases: "
        + ", ".join(f"{m} {n} of {total}" for m, (n, total) in left_out.items())
        + ".",
    ]


def robustness_diagnostics_markdown(diag: pd.DataFrame) -> list[str]:
    """Where the fleet priors fall short: per method and fleet robots per situation (binned,
    :data:`ROBOT_BINS`), the mean gap closure, prior errors (the method's, and the intact
    simulated prior's) and the mixture's top weight after 5 actions, over the (draw,
    situation)s with data: those where the oracle beats rte (a gap closure that is not NaN);
    every column and the count are over these, and the situations left out are counted below
    the table.

    Parameters
    ----------
    diag : pandas.DataFrame
        One row per (draw, method, situation) (:func:`clusterte.report.situation_diagnostics`
        with a ``draw`` column); read: ``method``, ``fleet_robots``, ``gap_closure`` (NaN: no
        closure), ``prior_error``, ``prior_error_reference``, ``top_weight_5``.

    Returns
    -------
    list of str
        The section's lines (none for an empty frame), to be joined with newlines.
    """
    if diag.empty:
        return []
    lines = [
        "",
        "## Where the fleet priors fall short (per situation, every draw)",
        "",
        _DIAGNOSTICS_CAPTION,
        "",
        "| method | fleet robots in the situation | situations with a closure | gap closure "
        "| prior error | rte's prior error | top weight after 5 |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    with_data = diag[diag["gap_closure"].notna()]
    if with_data.empty:
        lines = [*lines[:-2], "No (draw, situation) has a closure."]
    return lines + _diagnostics_rows(with_data) + _left_out(diag)


def robustness_results_markdown(summary: Mapping, diag: pd.DataFrame) -> str:
    """The study's whole ``results.md``: :func:`robustness_markdown` of ``summary``, then the
    lines of :func:`robustness_diagnostics_markdown` of ``diag``, and a final newline."""
    return robustness_markdown(summary) + "\n".join(robustness_diagnostics_markdown(diag)) + "\n"
