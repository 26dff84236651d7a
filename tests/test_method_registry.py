"""The method registry (issue #31): one entry per method, read by every stage; a method added
from outside the package runs through smoke's evaluation and is served by the field service."""

from __future__ import annotations

import importlib
import json
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

TOY = "toy_half_prior"
TOY_MODULE = "toy_method_plugin"
TOY_SOURCE = f'''
"""A method defined outside clusterte: RTE's GP with half the intact outcome as its prior."""

from clusterte.adapt.agents import single_prior_agent
from clusterte.methods import MethodSpec, register


def build(ctx, name, inputs):
    kernels = ctx.rte_kernels(ctx.intact_noise)
    return single_prior_agent(name, 0.5 * ctx.intact, kernels, ctx.descriptor())


register(MethodSpec("{TOY}", build, "rte with half the intact prior mean", field=True))
'''


def test_every_stage_reads_one_table():
    from clusterte.methods import FleetPrior, OracleTable, Row, method_names, method_spec

    names = method_names()
    assert names[:2] == ("no_adapt", "rte") and names[-2:] == ("oracle", "oracle_rf")
    assert method_spec("proposed_cal").model_parts >= {"subclusters", "calibration"}
    assert method_spec("fleet_pooled").fleet_prior is FleetPrior.POOLED
    assert method_spec("oracle_rf").oracle is OracleTable.RESET_FREE
    assert method_spec("proposed_select").row is Row.ATTRIBUTION
    # Nothing the field cannot build is served: no oracle table, no evaluation-time fit.
    from clusterte.field import field_methods

    for m in field_methods():
        assert method_spec(m).oracle is None and method_spec(m).fleet_prior is None
    assert set(field_methods()) >= {"rte", "aprol", "sim_mixture", "proposed", "proposed_cal"}


def test_registration_is_checked():
    from clusterte.methods import MethodSpec, method_spec, register, unregister

    def build(ctx, name, inputs):  # pragma: no cover - never built
        raise AssertionError

    with pytest.raises(ValueError, match="already registered"):
        register(MethodSpec("rte", build, "a second rte"))
    with pytest.raises(ValueError, match="built in"):
        unregister("rte")
    with pytest.raises(ValueError, match="unknown method 'nope'; choose from no_adapt, rte"):
        method_spec("nope")
    with pytest.raises(ValueError, match="cannot serve an oracle"):
        MethodSpec("x", build, "x", oracle="reset", field=True)
    with pytest.raises(ValueError, match="model_parts need fleet_model"):
        MethodSpec("x", build, "x", model_parts=frozenset({"subclusters"}))
    with pytest.raises(ValueError, match="letters, digits"):
        MethodSpec("a:b", build, "x")
    register(MethodSpec("registry_test_tmp", build, "temporary"))
    try:
        assert method_spec("registry_test_tmp").summary == "temporary"
        with pytest.raises(ValueError, match="already registered"):
            register(MethodSpec("registry_test_tmp", build, "again"))
    finally:
        unregister("registry_test_tmp")


def test_config_validation_reads_the_registry():
    from clusterte.config import EvaluationConfig, ExperimentConfig

    with pytest.raises(ValueError, match="unknown method 'magic'"):
        EvaluationConfig(methods=["rte", "magic"])
    with pytest.raises(ValueError, match="does not adapt with the fleet's model"):
        ExperimentConfig(name="x", fleet={"waves": 2, "wave_agent": "rte"})
    with pytest.raises(ValueError, match="a fleet robot cannot adapt with it"):
        ExperimentConfig(name="x", fleet={"agent": "oracle"})
    assert ExperimentConfig(name="x", fleet={"agent": "sim_mixture"}).fleet.agent == "sim_mixture"


def test_the_cli_lists_the_methods(capsys):
    from flows.cli import main

    assert main(["methods", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["proposed_sub"]["needs"] == "fleet model, subclusters"
    assert rows["oracle"]["field"] == "no" and rows["rte"]["field"] == "yes"


@pytest.fixture()
def toy_plugin(tmp_path, monkeypatch):
    """The toy method's module on the path of this process and of every process it starts
    (the persistent worker pools are restarted, so that their workers see it too)."""
    from clusterte.methods import PLUGINS_ENV, unregister
    from clusterte.sim.evaluator import shutdown_pools

    plugin_dir = tmp_path / "plugins"
    plugin_dir.mkdir()
    (plugin_dir / f"{TOY_MODULE}.py").write_text(textwrap.dedent(TOY_SOURCE))
    monkeypatch.syspath_prepend(str(plugin_dir))
    monkeypatch.setenv("PYTHONPATH", f"{plugin_dir}:{Path.cwd()}")
    monkeypatch.setenv(PLUGINS_ENV, TOY_MODULE)
    shutdown_pools()
    yield TOY
    shutdown_pools()
    unregister(TOY)
    from clusterte.methods import _registry

    _registry._LOADED_PLUGINS.pop(TOY_MODULE, None)
    sys.modules.pop(TOY_MODULE, None)


def test_a_plugin_that_failed_to_import_is_retried(tmp_path, monkeypatch):
    """A plugin whose import raised is not recorded as loaded: once it imports, its methods
    are there (and its source is in the fingerprint)."""
    from clusterte.methods import (
        PLUGINS_ENV,
        _registry,
        method_names,
        plugin_fingerprint,
        unregister,
    )

    module = "flaky_method_plugin"
    (tmp_path / f"{module}.py").write_text(
        "raise RuntimeError('not yet')\n" + textwrap.dedent(TOY_SOURCE)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv(PLUGINS_ENV, module)
    try:
        with pytest.raises(RuntimeError, match="not yet"):
            method_names()
        assert module not in _registry._LOADED_PLUGINS
        (tmp_path / f"{module}.py").write_text(textwrap.dedent(TOY_SOURCE))
        sys.modules.pop(module, None)
        importlib.invalidate_caches()
        assert TOY in method_names()
        assert module in dict(plugin_fingerprint())
    finally:
        unregister(TOY)
        _registry._LOADED_PLUGINS.pop(module, None)
        sys.modules.pop(module, None)


@pytest.mark.slow
def test_a_method_registered_outside_runs_through_evaluation_and_the_field(
    toy_plugin, first_run, smoke_config, field_config, tmp_path, repo
):
    """One module that registers one entry: smoke's evaluation runs it beside rte (in worker
    processes), reports it, and the field service serves it, the robot's episode equal to the
    same job run in process."""
    from clusterte.config import load_config
    from clusterte.methods import method_names, plugin_fingerprint
    from flows.evaluate import evaluate

    assert toy_plugin in method_names() and plugin_fingerprint()[0][0] == TOY_MODULE
    results, _ = first_run
    data = yaml.safe_load(Path(smoke_config).read_text())
    data["evaluation"] = {**data["evaluation"], "methods": ["rte", toy_plugin]}
    config = Path(smoke_config).with_name("smoke_toy.yaml")
    config.write_text(yaml.safe_dump(data))
    cfg = load_config(config)
    ev = evaluate(cfg, results.fleet, results.clusters, out_dir=str(tmp_path / "toy-eval"))
    seen = ev.summary["methods"]["seen"]
    assert set(seen) == {"rte", toy_plugin}
    assert seen[toy_plugin]["n"] == seen["rte"]["n"] > 0
    assert toy_plugin not in json.dumps(ev.summary["tests"])  # a row, never a baseline
    assert toy_plugin in (tmp_path / "toy-eval" / "results.md").read_text()

    from test_field import Server, same_episode

    from clusterte.field import FieldClient
    from clusterte.field.robots import run_field_robot
    from clusterte.fleet import run_robot
    from flows.field import field_jobs

    server = Server(field_config, tmp_path / "field-state", repo).start()
    try:
        (job,), rep = field_jobs(field_config, 1, toy_plugin)
        with FieldClient(server.url) as client:
            assert toy_plugin in client.models()["methods"]
            steps, record = run_field_robot(job, client, rep)
        assert record["method"] == toy_plugin and record["closed"]["archived"]
        same_episode(steps, run_robot(job))
    finally:
        server.kill()
