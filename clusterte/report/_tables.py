"""The Markdown report of a summary (:func:`~clusterte.report.summarize`)."""

from __future__ import annotations

import math

from clusterte.methods import FAMILY_REFERENCES, Row
from clusterte.report._metrics import PROBE_PREFIX, probe_columns

__all__ = ["markdown_table"]

_METHOD_METRICS = (
    ("actions_per_target", "Actions / target ↓"),
    ("actions_per_reached_target", "Actions / reached target ↓"),
    ("success_rate", "Success rate ↑"),
    ("miss_rate", "Miss rate ↓"),
    ("capability_recovered", "Capability recovered ↑"),
    ("collisions", "Collisions ↓"),
    ("flips", "Flips ↓"),
    ("prediction_error", "Prediction error, on-policy (m) ↓"),
)
_CONDITION_METRICS = (
    ("actions_per_target", "Actions / target", 2),
    ("actions_per_reached_target", "Actions / reached target", 2),
    ("miss_rate", "Miss rate", 2),
    ("flips", "Flips", 2),
    ("prediction_error", "Prediction error, on-policy (m)", 3),
    ("prediction_error_first5", "Prediction error, first 5, on-policy (m)", 3),
)
_CALIBRATION_DIMS = ("dx", "dy", "dyaw")


def _fmt(v, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def _fmt_ci(mean, ci, digits: int = 2) -> str:
    s = _fmt(mean, digits)
    if mean is None or not ci or ci[0] is None or ci[1] is None:
        return s
    return f"{s} [{_fmt(ci[0], digits)}, {_fmt(ci[1], digits)}]"


def _fmt_p(p, below: str = "<0.001") -> str:
    """A p-value: ``–`` (None), ``below`` when under 0.001, else three decimals (the
    robustness report passes ``below="< 0.001"``)."""
    if p is None:
        return "–"
    return below if p < 0.001 else f"{p:.3f}"


def _paired_rows(comparisons: dict, holm: bool = False) -> list[str]:
    """The header and rows of a paired-tests table ``{name: {metric: paired_test(...)}}``;
    ``holm``: a column of Holm-adjusted p-values (``p_holm``, * when below 0.05)."""
    header = (
        "| Comparison | Metric | Mean difference | 95% CI | sd of differences | "
        "Detectable (80 % power) | Wilcoxon p | " + ("Holm p | " if holm else "") + "n | Better |"
    )
    lines = [header, "|---|---|---:|---|---:|---:|---:|" + ("---:|" if holm else "") + "---:|---|"]
    for name, per_metric in comparisons.items():
        for metric, t in (per_metric or {}).items():
            t = t or {}
            ci = t.get("ci") or [None, None]
            p = _fmt_p(t.get("p_value"))
            if t.get("all_zero"):
                p += " (all differences zero)"
            elif t.get("significant") and not holm:
                p += " *"
            adjusted = ""
            if holm:
                adjusted = _fmt_p(t.get("p_holm")) + (" *" if t.get("significant_holm") else "")
                adjusted += " | "
            lines.append(
                f"| {name} | {metric} | {_fmt(t.get('mean_difference'), 3)} | "
                f"[{_fmt(ci[0], 3)}, {_fmt(ci[1], 3)}] | {_fmt(t.get('sd_difference'), 3)} | "
                f"{_fmt(t.get('detectable_difference'), 3)} | {p} | {adjusted}"
                f"{t.get('n_pairs', 0)} | {t.get('better') or '–'} |"
            )
    return lines


_EXTRA_SECTIONS = (
    (
        "variants",
        "Beyond the seed: the fleet method's variants",
        "The cluster mixture's variants (sub-clusters ``_sub``, the basis fine-tuned on fleet "
        "outcomes ``_ft``, the issue #23 / #30 mixtures), each against the headline fleet method "
        "and rte; prediction_error_first5 averages the first 5 actions (the prior's quality).",
    ),
    (
        "attribution",
        "Why it wins: attribution rows",
        "Fleet baselines and ablations (issue #22), each against "
        + ", ".join(FAMILY_REFERENCES[Row.ATTRIBUTION][:-1])
        + f" and {FAMILY_REFERENCES[Row.ATTRIBUTION][-1]}: what the gain comes from.",
    ),
)


def _section(summary: dict, key: str, ts: str) -> dict:
    """``summary[key][ts]``, ``{}`` where either is missing (older summaries)."""
    return (summary.get(key) or {}).get(ts) or {}


def _intro_lines(summary: dict) -> list[str]:
    frac = summary.get("fleet_fraction")
    return [
        "# Evaluation results",
        "",
        "Means with 95% percentile-bootstrap CIs over test cases (replicates averaged per case)"
        + (f" (fleet fraction {frac:g})" if frac is not None else "")
        + ". Missed targets cost the full action budget. Paired tests: Wilcoxon signed-rank, "
        "two-sided, paired by case; difference = first − second method of the comparison; "
        "* p < 0.05; 'Better' compares means only. 'Detectable (80 % power)': the smallest true "
        "mean difference a paired t-test at α = 0.05 finds with 80 % power for this n and sd.",
    ]


def _methods_lines(ts: str, per_method: dict) -> list[str]:
    """The methods table of test set ``ts``: ``{method: summarize's entry}``."""
    metrics = _METHOD_METRICS
    lines = ["", f"## Test set: {ts}", ""]
    lines.append("| Method | n | " + " | ".join(label for _, label in metrics) + " |")
    lines.append("|---|---:|" + "---:|" * len(metrics))
    for m, e in (per_method or {}).items():
        cells = [
            _fmt_ci(e.get(k), e.get(f"{k}_ci"), 3 if k == "prediction_error" else 2)
            for k, _ in metrics
        ]
        lines.append(f"| {m} | {e.get('n', '–')} | " + " | ".join(cells) + " |")
    return lines


def _control_lines(summary: dict, ts: str) -> list[str]:
    controls = _section(summary, "controls", ts)
    if not controls:
        return []
    lines = ["", f"### Positive control ({ts})", ""]
    lines.append(
        "A comparison of priors means something only where the oracle significantly beats rte."
    )
    lines.append("")
    return lines + _paired_rows(controls)


def _tests_lines(summary: dict, ts: str) -> list[str]:
    tests = _section(summary, "tests", ts)
    if not tests:
        return []
    return ["", f"### Paired tests ({ts})", "", *_paired_rows(tests)]


def _extra_lines(summary: dict, ts: str, sections) -> list[str]:
    """The :data:`_EXTRA_SECTIONS` ``sections`` with rows for ``ts``: title, caption, tests."""
    lines: list[str] = []
    for key, title, caption in sections:
        rows = _section(summary, key, ts)
        if rows:
            lines += ["", f"### {title} ({ts})", "", caption, ""] + _paired_rows(rows)
    return lines


def _primary_lines(summary: dict, ts: str) -> list[str]:
    primary = _section(summary, "primary", ts)
    if not primary:
        return []
    rows = _paired_rows({n: {"actions_per_target": t} for n, t in primary.items()}, True)
    return ["", f"### Primary comparisons, Holm-adjusted ({ts})", "", *rows]


def _condition_lines(summary: dict, ts: str) -> list[str]:
    situations = _section(summary, "by_condition", ts)
    if not situations:
        return []
    lines = ["", f"### Per situation ({ts})", ""]
    lines.append(
        "| Condition | Method | "
        + " | ".join(label for _, label, _ in _CONDITION_METRICS)
        + " | n |"
    )
    lines.append("|---|---|" + "---:|" * (len(_CONDITION_METRICS) + 1))
    for cond, per_m in situations.items():
        for m, e in (per_m or {}).items():
            e = e or {}
            cells = [_fmt(e.get(k), d) for k, _, d in _CONDITION_METRICS]
            lines.append(f"| {cond} | {m} | " + " | ".join(cells) + f" | {e.get('n_cases', '–')} |")
    return lines


def _calibration_lines(summary: dict, ts: str) -> list[str]:
    cal = _section(summary, "calibration", ts)
    if not cal:
        return []
    lines = ["", f"### Calibration ({ts})", ""]
    lines.append(
        "rms of z = (observed − predicted) / predicted sd; 1 is calibrated, above 1 over-confident."
    )
    lines.append("")
    lines.append("| Method | " + " | ".join(f"rms z {d}" for d in _CALIBRATION_DIMS) + " |")
    lines.append("|---|" + "---:|" * len(_CALIBRATION_DIMS))
    for m, per_dim in cal.items():
        per_dim = per_dim or {}
        cells = [_fmt(per_dim.get(d), 2) for d in _CALIBRATION_DIMS]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


def _probe_lines(summary: dict, ts: str) -> list[str]:
    probe = _section(summary, "probe", ts)
    if not probe:
        return []
    cols = probe_columns({c for per in probe.values() for c in per})
    lines = ["", f"### Prediction error on a fixed probe set ({ts})", ""]
    lines.append(
        "Mean (dx, dy) error (m) on the same policies for every method of a case, against "
        "the test robot's own outcomes, after n actions (mean [95% CI], cases with that "
        "many actions); the tables above score each method on its own actions."
    )
    lines.append("")
    lines.append(
        "| Method | " + " | ".join(f"after {c.removeprefix(PROBE_PREFIX)}" for c in cols) + " |"
    )
    lines.append("|---|" + "---:|" * len(cols))
    for m, per in probe.items():
        cells = []
        for c in cols:
            e = per.get(c) or {}
            cell = _fmt_ci(e.get("mean"), e.get("ci"), 3)
            cells.append(cell + (f" ({e['n']})" if e else ""))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


def _test_set_lines(summary: dict, ts: str, per_method: dict) -> list[str]:
    """Every section of test set ``ts``, in the report's order."""
    return [
        *_methods_lines(ts, per_method),
        *_control_lines(summary, ts),
        *_tests_lines(summary, ts),
        *_extra_lines(summary, ts, _EXTRA_SECTIONS[:1]),
        *_primary_lines(summary, ts),
        *_extra_lines(summary, ts, _EXTRA_SECTIONS[1:]),
        *_condition_lines(summary, ts),
        *_calibration_lines(summary, ts),
        *_probe_lines(summary, ts),
    ]


def markdown_table(summary: dict) -> str:
    """Markdown: per test set a methods table (mean [95% CI]) and the paired-test tables.

    Per test set: the methods table; ``### Positive control`` (each oracle against ``rte``,
    from ``summary["controls"]``) before ``### Paired tests``, then the variants' tests
    (``summary["variants"]``), the Holm-adjusted primary comparisons (``summary["primary"]``)
    and the attribution rows (``summary["attribution"]``); ``### Per situation`` (condition x
    method, from ``summary["by_condition"]``), ``### Calibration`` (rms z of dx, dy, dyaw per
    method, from ``summary["calibration"]``) and the probe-set prediction errors
    (``summary["probe"]``) when present.  Keys missing from older summaries leave their
    section or cell out ('–').

    Parameters
    ----------
    summary : dict
        Output of :func:`~clusterte.report.summarize`: ``{"methods": {test_set: {method:
        {metric, metric_ci, n, ...}}}, "fleet_fraction": float, "controls" / "tests" /
        "variants" / "attribution": {test_set: {comparison: {metric: paired_test}}},
        "primary": {test_set: {comparison: paired_test with p_holm}}, "by_condition":
        {test_set: {condition: {method: {metric, n_cases}}}}, "calibration": {test_set:
        {method: {dx, dy, dyaw}}}, "probe": {test_set: {method: {column: {mean, ci, n}}}}}``
        (every key but ``methods`` optional).

    Returns
    -------
    str
    """
    lines = _intro_lines(summary)
    for ts, per_method in (summary.get("methods") or {}).items():
        lines += _test_set_lines(summary, ts, per_method)
    lines.append("")
    return "\n".join(lines)
