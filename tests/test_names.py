"""Stage files named once: the records (tasks.artifacts, flows.robustness.RobustnessFiles) own
their file names; flows and tasks use them, and the published names are the committed ones."""

from __future__ import annotations

import ast
from pathlib import Path

from tasks.artifacts import (
    BASIS_ARRAYS,
    MODEL_TRACE,
    RANDOM_SEARCH,
    REPERTOIRE_TABLE,
    STAGE_SUMMARY,
    EvaluationFiles,
)


def _owned_names() -> set[str]:
    files = EvaluationFiles(Path())
    evaluation = {
        getattr(files, n).name
        for n in ("actions", "cases", "episodes", "case_metrics", "calibration")
    }
    return evaluation | {BASIS_ARRAYS, MODEL_TRACE, RANDOM_SEARCH, REPERTOIRE_TABLE}


def test_no_flow_or_task_spells_a_file_name_a_record_owns(repo):
    owned = _owned_names() | {STAGE_SUMMARY, "results.md"}
    found = []
    for folder in ("flows", "tasks"):
        for path in sorted((repo / folder).glob("*.py")):
            if path.name == "artifacts.py":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and node.value in owned:
                    found.append(f"{path.relative_to(repo)}:{node.lineno}: {node.value!r}")
    # the study's own folder names its summary and results in RobustnessFiles, once
    allowed = {"flows/robustness.py"}
    assert [f for f in found if f.split(":")[0] not in allowed] == []
    assert sum(f.startswith("flows/robustness.py") for f in found) == 2


def test_published_names_are_the_committed_files(tmp_path, repo):
    from flows.provenance import RUN_FILES
    from flows.robustness import RobustnessFiles

    committed = {p.name for p in (repo / "docs" / "results").iterdir()}
    files = RobustnessFiles(tmp_path)
    assert len(files.published()) == 5  # no dose-response written: not published
    for path in (files.dose_response, files.dose_response_draws, files.dose_response_plot):
        path.touch()
    published = [(p, dst.format(name="robustness")) for p, dst in files.published()]
    assert {dst for _, dst in published} <= committed and len(published) == 8
    assert all(p.parent == tmp_path for p, _ in published)
    for _, dst in RUN_FILES:
        assert dst.format(name="quick") in committed
