"""The report's Markdown builders on the committed summaries (issue #31: the robustness study's
tables moved from the flow into :mod:`clusterte.report`, and ``markdown_table`` split into
per-section helpers, with the same output)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from clusterte import report
from clusterte.report._tables import _fmt_p

RESULTS = "docs/results"
DOSE_HEADING = "## Dose-response within worlds (robots per situation, nested subsets)"
POOLED_HEADING = "## Pooled (random effects over draws, Hartung-Knapp)"


@pytest.fixture(scope="module")
def robustness_inputs(repo):
    summary = json.loads((repo / RESULTS / "robustness-summary.json").read_text())
    diag = pd.read_parquet(repo / RESULTS / "robustness-diagnostics.parquet")
    return summary, diag


def _tables(lines: list[str]) -> list[list[str]]:
    """The Markdown tables of ``lines``: runs of lines starting with ``|``."""
    tables, current = [], []
    for line in [*lines, ""]:
        if line.startswith("|"):
            current.append(line)
        elif current:
            tables.append(current)
            current = []
    return tables


def _assert_well_formed(text: str) -> None:
    """Every table has a header, a separator and rows with the header's number of cells."""
    tables = _tables(text.split("\n"))
    assert tables
    for table in tables:
        assert set(table[1]) <= set("|-:"), table[:2]
        widths = {line.count("|") for line in table}
        assert len(widths) == 1, table[0]


def _section(lines: list[str], heading: str) -> list[str]:
    """The lines under ``heading`` up to the next heading."""
    start = lines.index(heading) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("#")), len(lines))
    return lines[start:end]


def test_p_values_keep_each_reports_spelling():
    assert _fmt_p(None) == "–" and _fmt_p(0.0004) == "<0.001" and _fmt_p(0.0421) == "0.042"
    assert _fmt_p(0.0004, below="< 0.001") == "< 0.001"
    assert _fmt_p(0.001, below="< 0.001") == "0.001"


def test_the_flow_keeps_its_names_and_composes_the_librarys_markdown(robustness_inputs):
    from flows import robustness as flow

    assert flow.markdown is report.robustness_markdown
    assert flow.diagnostics_markdown is report.robustness_diagnostics_markdown
    assert flow.ROBOT_BINS is report.ROBOT_BINS
    summary, diag = robustness_inputs
    text = report.robustness_results_markdown(summary, diag)
    diagnostics = report.robustness_diagnostics_markdown(diag)
    assert diagnostics
    assert text == report.robustness_markdown(summary) + "\n".join(diagnostics) + "\n"


def test_the_robustness_results_of_the_committed_study(robustness_inputs):
    summary, diag = robustness_inputs
    text = report.robustness_results_markdown(summary, diag)
    _assert_well_formed(text)
    lines = text.split("\n")
    headings = [line for line in lines if line.startswith("#")]
    # configs/robustness.yaml fits no mixture calibration (no row reads it), so its results
    # have no calibration table (a draw with one: test_a_draws_calibration_entry_and_its_table)
    assert all(d["calibration"] is None for d in summary["draws"])
    assert headings == [
        "# Robustness over drawn deployments",
        "## Draws",
        "## Gap closure per draw (Fieller 95 % interval, seen cases)",
        DOSE_HEADING,
        POOLED_HEADING,
        "## Where the fleet priors fall short (per situation, every draw)",
    ]
    draws = summary["draws"]
    draw_rows = [line for line in _section(lines, "## Draws") if line.startswith("| ")]
    assert len(draw_rows) == len(draws) + 1  # the header
    first = draws[0]
    cells = [c.strip() for c in draw_rows[1].strip("|").split("|")]
    assert cells[:3] == [
        str(first["spec"]["index"]),
        str(first["spec"]["seed"]),
        f"{first['spec']['gap_scale']:.2f}",
    ]
    control = first["primary"]["seen"]["oracle_vs_rte"]
    assert cells[5].startswith(f"{control['mean_difference']:+.2f} (")

    pooled = [line for line in _section(lines, POOLED_HEADING) if line.startswith("| ")]
    assert len(pooled) == len(summary["pooled"]) + 1
    name, e = "proposed_sub_vs_rte", summary["pooled"]["proposed_sub_vs_rte"]
    row = next(line for line in pooled if line.startswith("| proposed_sub − rte |"))
    lo, hi = e["gap_closure_ci"]
    assert f"| {e['estimate']:+.2f} [{e['ci'][0]:+.2f}, {e['ci'][1]:+.2f}] |" in row
    closure = f"{e['gap_closure']:+.2f} [{lo:+.2f}, {hi:+.2f}]"
    assert f"| {e['tau2']:.3f} | {e['i2']:.2f} | {closure} |" in row
    assert name.replace("_vs_", " − ") in row
    # The robustness report spells small p-values "< 0.001", the evaluation tables "<0.001".
    assert e["p_value"] < 0.001 and row.count("| < 0.001 |") >= 1 and "<0.001" not in text

    dose = summary["dose_response"]
    dose_rows = [line for line in _section(lines, DOSE_HEADING) if line.startswith("| ")]
    assert len(dose_rows) == len(dose["pooled"]) + 1
    assert any(line.startswith("Fewest robots per situation") for line in lines)

    closures = [line for line in _section(lines, headings[2]) if line.startswith("| ")]
    methods = list(dict.fromkeys(m for d in draws for m in d["gap_closure"]))
    assert closures[0] == "| draw | " + " | ".join(methods) + " |"
    assert len(closures) == len(draws) + 1


def test_the_diagnostics_section_on_the_committed_frame(robustness_inputs):
    _, diag = robustness_inputs
    lines = report.robustness_diagnostics_markdown(diag)
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| method")]
    with_data = diag[diag["gap_closure"].notna()]
    assert sum(int(line.split("|")[3]) for line in rows) == len(with_data)
    label = {(0, 0): "0", (1, 3): "1-3", (4, 6): "4-6", (7, 10**6): ">= 7"}
    for line in rows:
        method, bin_label = (c.strip() for c in line.strip("|").split("|")[:2])
        (lo, hi), *_ = [b for b in report.ROBOT_BINS if label[b] == bin_label]
        g = with_data[(with_data["method"] == method) & with_data["fleet_robots"].between(lo, hi)]
        assert f"| {g['gap_closure'].mean():+.2f} |" in line
    assert report.robustness_diagnostics_markdown(pd.DataFrame()) == []
    none = report.robustness_diagnostics_markdown(diag.assign(gap_closure=np.nan))
    assert "No (draw, situation) has a closure." in none
    assert not any(line.startswith("| ") for line in none)
    assert any(line.startswith("Left out") for line in none)


@pytest.mark.parametrize("name", ["quick", "study", "smoke", "ablation"])
def test_markdown_table_on_the_committed_summaries(repo, name):
    summary = json.loads((repo / RESULTS / f"{name}-summary.json").read_text())
    text = report.markdown_table(summary)
    _assert_well_formed(text)
    lines = text.split("\n")
    assert lines[0] == "# Evaluation results" and text.endswith("\n")
    assert f"(fleet fraction {summary['fleet_fraction']:g})." in lines[2]
    order = [
        ("controls", "### Positive control ({})"),
        ("tests", "### Paired tests ({})"),
        ("variants", "### Beyond the seed: the fleet method's variants ({})"),
        ("primary", "### Primary comparisons, Holm-adjusted ({})"),
        ("attribution", "### Why it wins: attribution rows ({})"),
        ("by_condition", "### Per situation ({})"),
        ("calibration", "### Calibration ({})"),
        ("probe", "### Prediction error on a fixed probe set ({})"),
    ]
    expected = []
    for ts, per_method in summary["methods"].items():
        expected.append(f"## Test set: {ts}")
        expected += [h.format(ts) for key, h in order if (summary.get(key) or {}).get(ts)]
        rows = [line for line in _section(lines, f"## Test set: {ts}") if line.startswith("| ")]
        assert [r.split("|")[1].strip() for r in rows[1:]] == list(per_method)
    assert [line for line in lines if line.startswith("#")] == ["# Evaluation results", *expected]
    for ts, family in (summary.get("primary") or {}).items():
        section = _section(lines, f"### Primary comparisons, Holm-adjusted ({ts})")
        rows = [line for line in section if line.startswith("| ")]
        assert "Holm p |" in rows[0] and len(rows) - 1 == len(family)
    # Older summaries: every optional section left out, the methods tables kept.
    bare = report.markdown_table({"methods": summary["methods"]})
    assert [line for line in bare.split("\n") if line.startswith("#")] == [
        "# Evaluation results",
        *(f"## Test set: {ts}" for ts in summary["methods"]),
    ]
