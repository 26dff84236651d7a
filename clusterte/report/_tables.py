"""The Markdown report of a summary (:func:`~clusterte.report.summarize`)."""

from __future__ import annotations

import math

__all__ = ["markdown_table"]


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
    """Markdown: per test set a methods table (mean [95% CI]) and a paired-tests table.

    Parameters
    ----------
    summary : dict
        Output of :func:`~clusterte.report.summarize`.

    Returns
    -------
    str
    """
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
