"""Cache keys follow the code a stage runs: an edit re-runs exactly the stages it can change."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from tasks.caching import code_hash, content_key, module_closure


def write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A miniature repository: two stages sharing a simulator, one of them also reporting."""
    write(tmp_path, "clusterte/__init__.py", "")
    write(tmp_path, "clusterte/sim/__init__.py", "from clusterte.sim.world import step\n")
    write(tmp_path, "clusterte/sim/world.py", "def step(x):\n    return x + 1\n")
    write(
        tmp_path,
        "clusterte/report.py",
        '''
        """Tables."""
        def table(x):
            """One row."""
            return [x]  # a comment
        ''',
    )
    write(tmp_path, "clusterte/config.py", "LIMIT = 3\n")
    write(tmp_path, "tasks/__init__.py", "")
    write(
        tmp_path,
        "tasks/evolve.py",
        """
        from typing import TYPE_CHECKING
        from clusterte.sim import step
        if TYPE_CHECKING:
            from clusterte.config import LIMIT
        """,
    )
    write(
        tmp_path,
        "tasks/evaluate.py",
        """
        import numpy
        from clusterte import report
        from clusterte.sim.world import step
        """,
    )
    return tmp_path


def hashes(root: Path) -> dict[str, str]:
    return {m: code_hash(m, root) for m in ("tasks.evolve", "tasks.evaluate")}


def test_closure_follows_imports_not_type_checking(tree):
    assert set(module_closure("tasks.evolve", tree)) == {
        "tasks.evolve",
        "clusterte.sim",
        "clusterte.sim.world",
    }
    assert set(module_closure("tasks.evaluate", tree)) == {
        "tasks.evaluate",
        "clusterte",
        "clusterte.report",
        "clusterte.sim.world",
    }


def test_report_edit_reruns_only_the_stage_that_reports(tree):
    before = hashes(tree)
    write(tree, "clusterte/report.py", "def table(x):\n    return [x, x]\n")
    after = hashes(tree)
    assert after["tasks.evolve"] == before["tasks.evolve"]
    assert after["tasks.evaluate"] != before["tasks.evaluate"]


def test_simulator_edit_reruns_every_stage_that_simulates(tree):
    before = hashes(tree)
    write(tree, "clusterte/sim/world.py", "def step(x):\n    return x + 2\n")
    after = hashes(tree)
    assert after["tasks.evolve"] != before["tasks.evolve"]
    assert after["tasks.evaluate"] != before["tasks.evaluate"]


def test_docstrings_and_comments_are_not_code(tree):
    before = hashes(tree)
    write(
        tree,
        "clusterte/report.py",
        '''
        """Tables, now documented at length."""
        def table(x):
            """One row, as a list."""
            # why: a list keeps the order
            return [x]
        ''',
    )
    assert hashes(tree) == before


def test_type_only_import_does_not_count(tree):
    before = hashes(tree)
    write(tree, "clusterte/config.py", "LIMIT = 4\n")
    assert hashes(tree) == before


def test_lazy_imports_are_code_of_the_module_that_names_them(tree):
    """A module imported by name at run time (``__lazy_imports__``) is in the closure of
    every stage that reads the module naming it, and editing it re-keys those stages."""
    write(tree, "clusterte/table.py", '__lazy_imports__ = ("clusterte.builders",)\n')
    write(tree, "clusterte/builders.py", "def build(x):\n    return x\n")
    write(tree, "tasks/evaluate.py", "from clusterte import table\n")
    assert "clusterte.builders" in module_closure("tasks.evaluate", tree)
    before = hashes(tree)
    write(tree, "clusterte/builders.py", "def build(x):\n    return 2 * x\n")
    after = hashes(tree)
    assert after["tasks.evaluate"] != before["tasks.evaluate"]
    assert after["tasks.evolve"] == before["tasks.evolve"]


def test_lazy_imports_must_be_literal_names(tree):
    write(tree, "clusterte/table.py", "NAME = 'clusterte.builders'\n__lazy_imports__ = (NAME,)\n")
    write(tree, "tasks/evaluate.py", "from clusterte import table\n")
    with pytest.raises(ValueError, match="__lazy_imports__"):
        module_closure("tasks.evaluate", tree)


def test_every_method_builder_is_in_the_stage_keys_that_build_agents():
    """The registry names its builders lazily (by module and attribute); the code of each
    module a registered builder lives in is part of the keys of the stages that run robots."""
    from clusterte.methods import LazyBuilder, specs

    modules = {s.build.module for s in specs() if isinstance(s.build, LazyBuilder)}
    assert modules
    for stage in ("tasks.adapt", "tasks.evaluate", "tasks.recluster", "tasks.density"):
        assert modules <= set(module_closure(stage)), stage


def test_real_stages_have_disjoint_concerns():
    """On this repository: MAP-Elites does not run the report or the Gibbs sampler."""
    evolve = module_closure("tasks.evolve")
    assert "clusterte.sim.world" in evolve and "clusterte.qd.map_elites" in evolve
    assert not {"clusterte.report", "clusterte.dp", "clusterte.config"} & set(evolve)
    conditions = module_closure("tasks.conditions")
    assert "clusterte.basis" not in conditions and "clusterte.report" not in conditions
    report = module_closure("tasks.report")
    assert "clusterte.report" in report and "clusterte.reclustering" in report


def test_content_key_is_stable_and_sensitive():
    from clusterte.config import ClusteringConfig

    a = content_key(ClusteringConfig(), Path("x"), {"b": 1, "a": [1.5]})
    assert a == content_key(ClusteringConfig(), Path("x"), {"a": [1.5], "b": 1})
    assert a != content_key(ClusteringConfig(sweeps=11), Path("x"), {"b": 1, "a": [1.5]})
    json.dumps(a)


def test_provenance_line_says_whether_the_summary_moved(tmp_path):
    from flows.provenance import compare_with_committed

    summary = {"methods": {"seen": {"rte": {"actions_per_target": 5.05}}}, "provenance": {}}
    committed = {**summary, "provenance": {"commit": "abc123"}}
    (tmp_path / "quick-summary.json").write_text(json.dumps(committed))
    same = compare_with_committed(summary, "quick", tmp_path)
    assert same.verdict == "identical" and "identical" in same.line
    moved = {"methods": {"seen": {"rte": {"actions_per_target": 4.9}}}}
    res = compare_with_committed(moved, "quick", tmp_path)
    # no headline comparison in either: the values differ, nothing the README quotes moved
    assert res.verdict == "within" and "5.05 -> 4.9" in res.line and "abc123" in res.line
    assert compare_with_committed(summary, "paper", tmp_path).verdict == "missing"


def _headline(mean, ci):
    return {"mean_difference": mean, "ci": ci}


def test_reproduction_verdict_reads_the_headline_comparisons(tmp_path):
    from flows.provenance import compare_with_committed

    committed = {
        "primary": {"seen": {"proposed_vs_rte": _headline(-0.4, [-0.8, -0.1])}},
        "controls": {
            "seen": {"oracle_vs_rte": {"actions_per_target": _headline(-1.2, [-1.7, -0.8])}}
        },
        "provenance": {
            "commit": "abc123",
            "machine": {"cpu": "Some CPU", "simd_level": "x86-64-v4"},
        },
    }
    (tmp_path / "quick-summary.json").write_text(json.dumps(committed))

    def run(primary, control):
        return compare_with_committed(
            {
                "primary": {
                    "seen": {"proposed_vs_rte": _headline(primary, [primary - 0.3, primary + 0.3])}
                },
                "controls": {
                    "seen": {"oracle_vs_rte": {"actions_per_target": _headline(control, [0, 0])}}
                },
            },
            "quick",
            tmp_path,
        )

    inside = run(-0.3, -1.0)
    assert inside.verdict == "within" and "all 2 headline" in inside.line
    assert "Some CPU" in inside.line
    outside = run(-0.05, -1.0)  # same sign, outside the committed interval
    assert outside.verdict == "beyond" and outside.headline_off == ("seen/proposed_vs_rte",)
    flipped = run(0.2, 0.1)  # both change sign
    assert flipped.verdict == "beyond" and len(flipped.headline_off) == 2
    assert "DIFFERS" in flipped.line and "2 of 2" in flipped.line


def test_a_report_change_moves_no_fitted_model_or_episode():
    """The report (tables, tests, plots: ``clusterte.report``, ``tasks.report``) is in no key of
    a task that fits a model or runs episodes: regenerating results after a report change
    reruns only the report tasks (their models' paths, and so the episodes' keys, stay)."""
    from tasks.caching import module_closure

    fitting = ("tasks.adapt", "tasks.basis", "tasks.conditions", "tasks.density")
    for task in (*fitting, "tasks.evaluate", "tasks.evolve", "tasks.recluster"):
        closure = module_closure(task)
        assert not [m for m in closure if m.startswith("clusterte.report") or m == "tasks.report"]
    assert "clusterte.report" in module_closure("tasks.report")


def test_a_robustness_summary_is_checked_against_the_committed_one(tmp_path, repo):
    """Where a draw ran (its provenance, its results folder) is not what it says; a moved
    value is named by its place in the draws; a pooled estimate that leaves the committed
    interval is a headline that moved."""
    import copy

    from flows.provenance import compare_with_committed

    committed = json.loads((repo / "docs/results/robustness-summary.json").read_text())
    (tmp_path / "robustness-summary.json").write_text(json.dumps(committed))
    elsewhere = copy.deepcopy(committed)
    for k, draw in enumerate(elsewhere["draws"]):
        draw["provenance"] = {"commit": "another"}
        draw["results_dir"] = f"elsewhere/{k}"
    assert compare_with_committed(elsewhere, "robustness", tmp_path).verdict == "identical"

    moved = copy.deepcopy(committed)
    moved["draws"][3]["calibration"] = {"temperature": 0.5}
    res = compare_with_committed(moved, "robustness", tmp_path)
    assert res.verdict == "within" and res.differing == ("draws.3.calibration.temperature",)

    name, e = next((n, e) for n, e in committed["pooled"].items() if "estimate" in e)
    off = copy.deepcopy(committed)
    off["pooled"][name]["estimate"] = e["ci"][1] + 1.0
    res = compare_with_committed(off, "robustness", tmp_path)
    assert res.verdict == "beyond" and res.headline_off == (f"pooled/{name}",)
