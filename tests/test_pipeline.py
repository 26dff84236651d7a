"""End-to-end on configs/smoke.yaml: the whole pipeline, its caches, MLflow, the schedule, Dask."""

from __future__ import annotations

import asyncio
import json
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import smoke_copy

pytestmark = pytest.mark.slow


def test_pipeline_outputs(first_run):
    results, _ = first_run
    out = results.evaluation.out_dir
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) >= {"methods", "tests"}
    assert {"rte", "proposed", "oracle", "oracle_rf"} <= set(summary["methods"]["seen"])
    assert set(summary["controls"]["seen"]) == {"oracle_vs_rte", "oracle_rf_vs_rte"}
    actions = pd.read_parquet(out / "actions.parquet")
    # Slope cases (novel weak_downhill) are reported apart from the primary test sets.
    assert set(actions["test_set"]) == {"seen", "novel", "novel_slope", "reference"}
    assert (actions.loc[actions["test_set"] == "novel_slope", "condition"] == "weak_downhill").all()
    # Two planner seeds per case (smoke.yaml); the reference runs once.
    assert set(actions.loc[actions["test_set"] == "seen", "replicate"]) == {"0", "1"}
    assert set(actions.loc[actions["test_set"] == "reference", "replicate"]) == {"0"}
    noise = pd.read_parquet(results.conditions.noise)
    assert set(noise["condition_id"]) == {"intact", "train-000", "train-001", "train-002"}
    assert (noise[["noise_var_dx", "noise_var_dy", "noise_var_dyaw"]] > 0).all().all()
    # Every method faced the same cases and targets.
    targets = (
        actions[actions["test_set"] != "reference"]
        .groupby(["case", "method"])["target_x"]
        .first()
        .unstack()
    )
    assert targets.nunique(axis=1).max() == 1
    for png in (
        "learning_curves.png",
        "prediction_error.png",
        "paths_seen.png",
        "method_means.png",
    ):
        assert (out / png).stat().st_size > 1000
    assert "| proposed |" in (out / "results.md").read_text()
    # The probe set (issue #22): every method scored before its first action on every case.
    n_seen = summary["methods"]["seen"]["rte"]["n"]
    probe = summary["probe"]["seen"]
    assert set(probe) == set(summary["methods"]["seen"])
    assert {e["probe_error_0"]["n"] for e in probe.values()} == {n_seen}
    scored = actions[actions["test_set"] != "reference"].dropna(subset=["probe_error"])
    assert set(scored["step"]) <= {0, 5, 10, 20} and 0 in set(scored["step"])
    assert actions.loc[actions["test_set"] == "reference", "probe_error"].isna().all()


def test_seed_section5_variants_end_to_end(first_run):
    """Sub-clusters and the fine-tuned basis reach the model, the agents and the report."""
    from clusterte.priors import ClusterModel

    results = first_run[0]
    model = ClusterModel.load(results.clusters.model_dir)
    assert model.subclusters and model.subcluster_alpha == 1.0
    members = sorted(m for s in model.subclusters for m in s.members)
    assert members == sorted(model.experience_ids)  # a partition of every experience
    ft = model.finetuned
    assert ft is not None and ft.vectors is not None and ft.subclusters
    assert set(ft.basis_fit) >= {"penalty", "heldout_error", "heldout_error_svd"}
    summary = json.loads((results.evaluation.out_dir / "summary.json").read_text())
    seen = summary["methods"]["seen"]
    assert {
        "proposed_sub",
        "proposed_hybrid",
        "proposed_cal",
        "proposed_ft",
        "proposed_ft_sub",
    } <= set(seen)
    # proposed_cal's calibration: fitted with the sub-clusters, on the fleet's experiences
    from clusterte.adapt.calibration import TAU_SCALES, TEMPERS

    cal = model.calibration
    assert cal is not None and len(cal["table"]) == len(TAU_SCALES) * len(TEMPERS)
    assert (cal["tau_scale"], cal["temper"]) in {
        (r["tau_scale"], r["temper"]) for r in cal["table"]
    }
    # the variants are tested against the headline fleet method (proposed_hybrid) and rte
    tests = summary["variants"]["seen"]
    expected = {
        "proposed_vs_proposed_hybrid",
        "proposed_sub_vs_proposed_hybrid",
        "proposed_cal_vs_proposed_hybrid",
        "proposed_ft_sub_vs_rte",
    }
    assert expected <= set(tests)
    assert "prediction_error_first5" in tests["proposed_vs_proposed_hybrid"]
    # the headline's own tests do not list the variants as baselines
    assert summary["proposed"] == "proposed_hybrid"
    headline_tests = summary["tests"]["seen"]
    assert not any(name.startswith("proposed_hybrid_vs_proposed") for name in headline_tests)


def test_fleet_archive_and_ground_truth_are_separate(first_run):
    from clusterte.archive import SCHEMA, ExperienceArchive

    fleet = first_run[0].fleet
    rep = fleet.repertoire
    archive = ExperienceArchive(fleet.archive_root, rep.repertoire_id, rep.n_policies)
    df = archive.read()
    assert list(df.columns) == SCHEMA.names and "situation" not in df.columns
    truth = pd.read_parquet(fleet.ground_truth)
    assert set(df["robot_id"]) <= set(truth["robot_id"])


def test_mlflow_runs_and_registered_model(first_run, smoke_config):
    from mlflow.tracking import MlflowClient

    from flows.tracking import tracking_uri

    client = MlflowClient(tracking_uri())
    exp = client.get_experiment_by_name("clusterte-smoke")
    runs = client.search_runs([exp.experiment_id])
    stages = {r.data.tags.get("stage") for r in runs}
    assert {
        "pipeline",
        "evolve",
        "conditions",
        "basis",
        "fleet",
        "recluster",
        "evaluate",
        "method=proposed",
    } <= stages
    child = next(r for r in runs if r.data.tags.get("stage") == "method=rte")
    assert "seen.actions_per_target" in child.data.metrics
    version = client.get_model_version_by_alias("clusterte-smoke-clusters", "current")
    assert int(version.version) >= 1


def test_second_run_is_cached_and_identical(first_run, smoke_config):
    from flows.pipeline import pipeline

    results, t_first = first_run
    started = datetime.now(UTC)
    t0 = time.perf_counter()
    again = pipeline(smoke_config)
    t_second = time.perf_counter() - t0
    assert again.repertoire.repertoire_id == results.repertoire.repertoire_id
    assert again.evaluation.summary == results.evaluation.summary
    assert again.clusters.skipped  # no new experiences: the re-clustering skipped
    assert again.clusters.model_dir == results.clusters.model_dir
    print(f"first run {t_first:.1f} s, cached rerun {t_second:.1f} s ({t_second / t_first:.0%})")
    # Cached means no stage task ran its body again: every task run of the rerun with the
    # stage cache policy is in the Cached state (a wall-clock ratio would depend on the machine).
    states = asyncio.run(_task_run_states(started))
    assert len(states) >= 5, f"too few stage tasks in the rerun: {sorted(states)}"
    recomputed = {name: s for name, s in states.items() if s != {"Cached"}}
    assert not recomputed, f"stage tasks that ran again: {recomputed}"


def _stage_tasks() -> dict[str, str]:
    """Task key -> name of every task under the stage cache policy (the tasks package's own;
    keyed by task key, as a subflow's call is a task run under the flow's name)."""
    import importlib
    import pkgutil

    import tasks
    from tasks.caching import STAGE_CACHE

    names = {}
    for info in pkgutil.iter_modules(tasks.__path__):
        module = importlib.import_module(f"tasks.{info.name}")
        for value in vars(module).values():
            if getattr(value, "cache_policy", None) is STAGE_CACHE:
                names[value.task_key] = value.name
    return names


async def _task_run_states(after: datetime) -> dict[str, set[str]]:
    """Stage task name -> the state names of its runs created after ``after``."""
    from prefect.client.orchestration import get_client

    names = _stage_tasks()
    out: dict[str, set[str]] = {}
    async with get_client() as client:
        runs = await client.read_task_runs(limit=None)
    for run in runs:
        if run.task_key in names and run.created is not None and run.created >= after:
            out.setdefault(names[run.task_key], set()).add(run.state.name)
    return out


@pytest.mark.extended
def test_scheduled_recluster_deployment_runs(first_run, smoke_config, repo):
    """Apply the deployment to the test server and execute one of its runs to completion."""
    import asyncio
    import os
    import subprocess
    import sys

    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL

    from flows.deploy import recluster_deployment

    dep_id = recluster_deployment(smoke_config, name="recluster-smoke-test").apply()

    async def create():
        async with get_client() as client:
            d = await client.read_deployment(dep_id)
            limit = d.concurrency_limit or getattr(d.global_concurrency_limit, "limit", None)
            assert limit == 1 and d.schedules[0].schedule.cron == "0 * * * *"
            return (await client.create_flow_run_from_deployment(dep_id)).id

    async def read(fr_id):
        async with get_client() as client:
            return await client.read_flow_run(fr_id)

    fr_id = asyncio.run(create())
    # What a worker does with a scheduled run: execute it in a fresh process.
    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value()}
    proc = subprocess.run(
        [sys.executable, "-m", "prefect", "flow-run", "execute", str(fr_id)],
        cwd=repo,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    state = asyncio.run(read(fr_id)).state
    assert state.is_completed(), state


@pytest.mark.extended
def test_dask_runner_gives_identical_results(prefect_harness, repo, tmp_root, first_run):
    distributed = pytest.importorskip("distributed")
    from flows.pipeline import pipeline

    cfg = smoke_copy(repo, tmp_root / "smoke-dask", "smoke")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        res = pipeline(cfg, cluster.scheduler_address, until="basis")
    local = first_run[0]
    assert res.repertoire.repertoire_id == local.repertoire.repertoire_id
    with np.load(res.basis.path) as a, np.load(local.basis.path) as b:
        np.testing.assert_array_equal(a["vectors"], b["vectors"])


def test_adding_a_condition_evaluates_only_that_one(first_run, smoke_config, monkeypatch):
    import tasks.conditions as tc
    from clusterte.config import load_config
    from flows.conditions import evaluate_conditions

    calls = []
    real = tc.evaluate_batch
    monkeypatch.setattr(
        tc,
        "evaluate_batch",
        lambda params, spec, *a, **k: calls.append(spec.name) or real(params, spec, *a, **k),
    )
    data = yaml.safe_load(Path(smoke_config).read_text())
    data["conditions"]["n_conditions"] += 1
    bigger = Path(smoke_config).with_name("smoke_plus_one.yaml")
    bigger.write_text(yaml.safe_dump(data))
    out = evaluate_conditions(load_config(bigger), first_run[0].repertoire)
    conds = pd.read_parquet(out.conditions)
    assert len(conds[conds["split"] == "train"]) == data["conditions"]["n_conditions"]
    assert calls == [conds[conds["split"] == "train"]["name"].iloc[-1]]


def variant(smoke_config: str, name: str, **changes) -> str:
    """A copy of the smoke config with some sections changed (same output directory)."""
    data = yaml.safe_load(Path(smoke_config).read_text())
    for section, values in changes.items():
        data[section] = {**data.get(section, {}), **values}
    path = Path(smoke_config).with_name(f"{name}.yaml")
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_clustering_settings_change_makes_a_new_model(first_run, smoke_config):
    """Regression: the model store was keyed by the archive only, so new settings kept the old model."""
    from flows.recluster import recluster

    results = first_run[0]
    sweeps = yaml.safe_load(Path(smoke_config).read_text())["clustering"]["sweeps"]
    changed = variant(smoke_config, "smoke_more_sweeps", clustering={"sweeps": sweeps + 1})
    fresh = recluster(changed, results.fleet)
    assert not fresh.skipped
    assert fresh.model_dir.parent != results.clusters.model_dir.parent
    # Same settings, no new experience (what a scheduled run sees): skip, for either setting.
    assert recluster(changed, results.fleet).skipped
    same = recluster(smoke_config, results.fleet)
    assert same.skipped and same.model_dir == results.clusters.model_dir


@pytest.mark.extended
def test_evaluate_elsewhere_reuses_every_episode(first_run, smoke_config, tmp_path, monkeypatch):
    """Regression: `clusterte evaluate --out DIR` recomputed every episode."""
    import tasks.adapt as ta
    from flows.pipeline import pipeline

    calls = []
    real = ta.run_robots
    monkeypatch.setattr(
        ta, "run_robots", lambda jobs, **k: calls.append(len(jobs)) or real(jobs, **k)
    )
    res = pipeline(smoke_config, out_dir=str(tmp_path / "report"))
    assert calls == []
    assert res.evaluation.out_dir == tmp_path / "report"
    assert (tmp_path / "report" / "summary.json").is_file()
    assert res.evaluation.summary["methods"] == first_run[0].evaluation.summary["methods"]


def test_summary_records_its_provenance(first_run, smoke_config):
    from clusterte.config import load_config

    prov = first_run[0].evaluation.summary["provenance"]
    cfg = load_config(smoke_config)
    assert prov["config"] == "smoke" and len(prov["commit"]) >= 7
    assert prov["config_hash"] == cfg.section_hash(*type(cfg).model_fields.keys() - {"source"})
    machine = prov["machine"]
    assert machine["numerics"] == "portable" and machine["packages"]["numpy"] == np.__version__
    assert {"cpu", "simd_level", "numpy_dispatch_active", "blas", "python", "lock"} <= set(machine)


def test_smoke_reproduces_the_committed_summary_on_this_machine(first_run):
    """The cross-machine check (issue #29): CI runs smoke on whatever machine it gets, and the
    portable numerics must give the committed docs/results/smoke-summary.json bit for bit.
    After a change that moves smoke's numbers: `clusterte run configs/smoke.yaml --publish`."""
    ev = first_run[0].evaluation
    assert ev.reproduction == "identical", ev.reproduction_line


def test_a_second_wave_adapts_with_the_headline_agent_on_new_robots(first_run, smoke_config):
    """Fleet waves: wave 1 deploys the next robots with the model re-clustered after wave 0."""
    from clusterte.config import load_config
    from flows.fleet import deploy_fleet, wave_actions_per_target, wave_curve

    results = first_run[0]
    cfg = load_config(variant(smoke_config, "smoke_waves", fleet={"waves": 2}))
    n = cfg.fleet.n_robots
    second = deploy_fleet(
        cfg,
        results.repertoire,
        results.conditions,
        results.basis,
        results.clusters,
        wave=1,
        previous=results.fleet,
    )
    steps = pd.read_parquet(second.steps)
    assert set(steps["method"]) == {"proposed_hybrid"}  # fleet.wave_agent's default, the headline
    assert sorted(steps["robot_id"].unique()) == [f"robot-{k:05d}" for k in range(n // 2, n)]
    # The wave names the experiences before it and its own: what the re-clustering reads.
    before = results.fleet.experience_ids
    assert second.experience_ids[: len(before)] == before
    assert sorted(second.experience_ids[len(before) :]) == sorted(steps["experience_id"].unique())
    truth = pd.read_parquet(second.ground_truth)  # every robot deployed so far
    assert list(truth["robot_id"]) == [f"robot-{k:05d}" for k in range(n)]
    assert np.isfinite(wave_actions_per_target(second))
    png = wave_curve([results.fleet, second], Path(second.steps).parent / "waves.png")
    assert png.stat().st_size > 1000
    assert set(pd.read_parquet(png.with_suffix(".parquet"))["wave"]) == {0, 1}
    with pytest.raises(ValueError, match="no cluster model"):
        deploy_fleet(
            cfg,
            results.repertoire,
            results.conditions,
            results.basis,
            None,
            wave=1,
            previous=results.fleet,
        )
    with pytest.raises(ValueError, match="the wave before"):
        deploy_fleet(cfg, results.repertoire, results.conditions, results.basis, None, wave=1)
    with pytest.raises(ValueError, match="outside the fleet's 2 waves"):
        deploy_fleet(cfg, results.repertoire, results.conditions, results.basis, wave=2)


@pytest.mark.extended
def test_multi_wave_reruns_reproduce_and_only_the_schedule_sees_a_field_upload(
    first_run, smoke_config
):
    """Regression (#21): a rerun of a 2-wave config re-deployed wave 2 with the model fitted after
    the *last* wave and grew the archive (6 experiences, then 9). Each wave's re-clustering now
    reads the experiences of the waves so far: a rerun hits every cache, the archive keeps its
    experiences and the summary is identical; a later field upload is seen only by the scheduled
    re-clustering, which reads the whole archive."""
    from clusterte.archive import ExperienceArchive
    from flows.cli import main
    from flows.pipeline import pipeline
    from flows.recluster import recluster

    data = yaml.safe_load(Path(smoke_config).read_text())
    data["name"] = "smoke_two_waves"
    data["fleet"] = {**data["fleet"], "n_robots": 4, "batch_size": 2, "waves": 2}
    data["evaluation"] = {**data["evaluation"], "novel": None, "n_seen": 1}
    data["evaluation"]["methods"] = ["rte", "proposed", "proposed_sub"]
    config = Path(smoke_config).with_name("smoke_two_waves.yaml")
    config.write_text(yaml.safe_dump(data))

    def archive_of(res) -> ExperienceArchive:
        rep = res.fleet.repertoire
        return ExperienceArchive(res.fleet.archive_root, rep.repertoire_id, rep.n_policies)

    first = pipeline(str(config))
    ids = archive_of(first).experience_ids()
    assert len(ids) == 4 and sorted(first.fleet.experience_ids) == ids
    second = pipeline(str(config))
    assert archive_of(second).experience_ids() == ids
    assert second.clusters.skipped and second.clusters.model_dir == first.clusters.model_dir
    assert second.evaluation.summary["methods"] == first.evaluation.summary["methods"]
    assert second.evaluation.summary["tests"] == first.evaluation.summary["tests"]
    prov = second.evaluation.summary["provenance"]["models"]["fleet fraction 1"]
    assert prov["n_experiences"] == 4 and prov["experiences_hash"]
    assert "## Provenance" in (second.evaluation.out_dir / "results.md").read_text()

    # A field robot uploads one more episode through the CLI (another robot, its own batch).
    rows = archive_of(first).read()
    extra = rows[rows["experience_id"] == ids[0]].assign(
        robot_id="field-01", experience_id="field-01-ep0", upload_batch="field-upload-1"
    )
    upload = config.with_name("field-upload.parquet")
    extra.to_parquet(upload, index=False)
    assert main(["archive", "ingest", str(upload), "--config", str(config)]) == 0
    assert len(archive_of(first).experience_ids()) == 5

    third = pipeline(str(config))  # the waves' re-clusterings do not see it
    assert third.clusters.skipped and third.clusters.model_dir == first.clusters.model_dir
    assert third.evaluation.summary["methods"] == first.evaluation.summary["methods"]
    scheduled = recluster(str(config))  # the scheduled deployment reads the whole archive
    assert not scheduled.skipped and scheduled.n_experiences == 5
    assert scheduled.version > first.clusters.version
    assert recluster(str(config)).skipped


@pytest.mark.extended
def test_attribution_rows_run_end_to_end_with_holm_adjusted_primary_comparisons(
    first_run, smoke_config, tmp_path
):
    """Issue #22's rows: fleet baselines with priors learned from the fleet's archive, the
    ablations, tested against proposed_hybrid (the headline), proposed, sim_mixture and rte; the
    primary family."""
    from clusterte.adapt.context import FleetKernels
    from clusterte.config import load_config
    from clusterte.priors import ClusterModel
    from flows.evaluate import evaluate

    results = first_run[0]
    methods = [
        "rte",
        "rte_fleet",
        "sim_mixture",
        "sim_mixture_fleet",
        "fleet_pooled",
        "fleet_experiences",
        "proposed",
        "proposed_select",
        "proposed_hybrid",
        "proposed_truth",
    ]
    primary = ["proposed:fleet_pooled", "proposed_hybrid:fleet_experiences", "proposed:rte"]
    cfg = load_config(
        variant(
            smoke_config,
            "smoke_attribution",
            evaluation={
                "methods": methods,
                "novel": None,
                "primary": primary,
                "left_out": True,
            },
        )
    )
    ev = evaluate(cfg, results.fleet, results.clusters, out_dir=str(tmp_path / "attr"))
    s = ev.summary
    assert set(s["methods"]["seen"]) == set(methods)
    rows = s["attribution"]["seen"]
    for m in ("rte_fleet", "sim_mixture_fleet", "fleet_pooled", "fleet_experiences"):
        for ref in ("proposed", "proposed_hybrid", "sim_mixture"):
            assert rows[f"{m}_vs_{ref}"]["actions_per_target"]["n_pairs"] == 2
    assert "proposed_select_vs_proposed" in rows and "proposed_truth_vs_proposed_hybrid" in rows
    # the main family is the headline's (proposed_hybrid since issue #30) against the baselines
    assert set(s["tests"]["seen"]) == {"proposed_hybrid_vs_rte", "proposed_hybrid_vs_sim_mixture"}
    fam = s["primary"]["seen"]
    assert list(fam) == [p.replace(":", "_vs_") for p in primary]
    assert all(fam[k]["p_holm"] >= fam[k]["p_value"] for k in fam)
    used = s["provenance"]["models"]
    n = results.clusters.n_experiences
    for m in ("fleet_pooled", "proposed_truth", "fleet_experiences", "rte_fleet"):
        assert used[m]["n_experiences"] == n and used[m]["experiences_hash"]
    pooled = ClusterModel.load(used["fleet_pooled"]["model_dir"])
    assert pooled.n_clusters == 1 and len(pooled.clusters[0].members) == n
    truth = pd.read_parquet(results.fleet.ground_truth)
    assert ClusterModel.load(used["proposed_truth"]["model_dir"]).n_clusters == (
        truth["situation"].nunique()
    )
    singletons = ClusterModel.load(used["fleet_experiences"]["model_dir"]).subclusters
    assert sorted(m for sub in singletons for m in sub.members) == sorted(
        results.fleet.experience_ids
    )
    kernels = FleetKernels.load(used["rte_fleet"]["model_dir"])
    assert kernels.rte[0].lengthscales[0] != cfg.rte.kernel.lengthscale
    md = (ev.out_dir / "results.md").read_text()
    assert "Why it wins" in md and "Holm-adjusted" in md
    # Left out: each seen case's situation removed from the archive before clustering; the
    # methods that do not use the fleet keep their seen episodes.
    actions = pd.read_parquet(ev.out_dir / "actions.parquet")
    lo, seen = actions[actions["test_set"] == "left_out"], actions[actions["test_set"] == "seen"]
    assert set(lo["case"]) == set(seen["case"])
    assert set(lo["method"]) == {
        "rte",
        "sim_mixture",
        "proposed",
        "proposed_select",
        "proposed_hybrid",
    }
    for m in ("rte", "sim_mixture"):
        a = lo[lo["method"] == m].drop(columns="test_set").reset_index(drop=True)
        b = seen[(seen["method"] == m) & (seen["fleet_fraction"] == "1.00")]
        pd.testing.assert_frame_equal(a, b.drop(columns="test_set").reset_index(drop=True))
    assert "proposed_hybrid_vs_rte" in s["tests"]["left_out"]
    cases = pd.read_parquet(ev.out_dir / "cases.parquet")
    for situation in set(cases.loc[cases["test_set"] == "seen", "condition"]):
        record = used[f"left out: {situation}"]
        n_situation = int((truth["situation"] == situation).sum())
        assert record["n_experiences"] == n - n_situation


@pytest.mark.extended
def test_a_code_change_that_keeps_every_outcome_keeps_every_number(
    first_run, smoke_config, tmp_path, monkeypatch
):
    """Regression (#21): sub-cluster orders and the fine-tuning's splits were seeded by
    experience id, which carries the fleet stage's key (a hash of code). A code change that
    leaves every robot's outcomes as they were (here: the fleet's code hash, changed by hand)
    gives the fleet robots new experience ids, and must leave every number as it was."""
    import tasks.caching as caching
    from flows.pipeline import pipeline

    real = caching.code_hash

    def edited(module: str, root=caching.REPO) -> str:
        return real(module, root) + ("-edited" if module == "tasks.adapt" else "")

    monkeypatch.setattr(caching, "code_hash", edited)
    first = first_run[0]
    second = pipeline(smoke_config, out_dir=str(tmp_path / "edited"))
    assert second.fleet.key != first.fleet.key
    assert set(second.fleet.experience_ids).isdisjoint(first.fleet.experience_ids)
    strip = ["experience_id", "plan_seconds"]  # the planner's wall clock is not an outcome
    a = pd.read_parquet(first.fleet.steps).drop(columns=strip)
    b = pd.read_parquet(second.fleet.steps).drop(columns=strip)
    pd.testing.assert_frame_equal(a, b)
    for key in ("methods", "tests", "controls", "variants", "by_condition"):
        assert second.evaluation.summary[key] == first.evaluation.summary[key], key


@pytest.mark.extended
def test_robustness_runs_each_drawn_deployment_on_the_shared_design_stages_and_pools(
    first_run, smoke_config, tmp_path
):
    """Issue #23: two drawn deployments on smoke's design-time stages (reused, not re-run),
    each its own world, gap, fleet and evaluation; the summary holds both draws and the pooled
    comparisons; a rerun is a cache hit with the same summary."""
    from flows.pipeline import pipeline
    from flows.robustness import robustness

    config = tmp_path / "robustness.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "name": "smoke_robustness",
                "base": smoke_config,
                "seed": 3,
                "draws": 2,
                "ranges": {"n_situations": 3, "robots_per_situation": [2]},
                "evaluation": {
                    "n_seen": 3,
                    "novel": None,
                    "planner_seeds": 1,
                    "collab_fractions": [1.0],
                    "methods": ["rte", "proposed_sub", "oracle"],
                },
                "comparisons": ["oracle:rte", "proposed_sub:rte"],
                "density": {"levels": [1, 2], "methods": ["proposed_sub"]},
            }
        )
    )
    study = robustness(str(config))
    s = study.summary
    json.dumps(s, allow_nan=False)
    assert len(s["draws"]) == 2
    specs = [d["spec"] for d in s["draws"]]
    assert specs[0]["world"] != specs[1]["world"]
    assert specs[0]["systematic"] != specs[1]["systematic"]
    assert all(len(sp["world"]["conditions"]) == 3 and sp["n_robots"] == 6 for sp in specs)
    assert all(sp["situations"][0] == "intact" and len(set(sp["situations"])) == 3 for sp in specs)
    base = first_run[0]
    for d in s["draws"]:
        assert set(d["primary"]["seen"]) == {"oracle_vs_rte", "proposed_sub_vs_rte"}
        assert d["reality_gap"]["intact_prediction_error"] > 0
        assert (Path(d["results_dir"]) / "summary.json").is_file()
    for k in range(2):
        path = study.out_dir / f"draw-{k}" / "config.yaml"
        res = pipeline(str(path), until="basis")
        assert res.repertoire == base.repertoire and res.basis == base.basis
    for name in ("oracle_vs_rte", "proposed_sub_vs_rte"):
        assert s["pooled"][name]["n_draws"] == 2 and len(s["pooled"][name]["per_draw"]) == 2
    assert (study.out_dir / "forest.png").stat().st_size > 1000
    assert (study.out_dir / "gap_closure.png").stat().st_size > 1000
    results = (study.out_dir / "results.md").read_text()
    assert "Pooled (random effects" in results and specs[1]["situations"][1] in results
    diag = pd.read_parquet(study.out_dir / "diagnostics.parquet")
    assert set(diag["draw"]) == {0, 1} and set(diag["method"]) == {"proposed_sub"}
    assert "Where the fleet priors fall short" in results
    # The dose-response (issue #30): level 1 re-fits on one robot per situation, level 2 (every
    # situation's fleet) on all of them; each level's runs are the draw's seen cases.
    per_draw = pd.read_parquet(study.out_dir / "dose_response_draws.parquet")
    assert sorted(zip(per_draw["draw"], per_draw["robots_per_situation"], strict=True)) == [
        (0, 1), (0, 2), (1, 1), (1, 2)
    ]  # fmt: skip
    assert (per_draw["n_cases"] <= 3).all() and set(per_draw["method"]) == {"proposed_sub"}
    density_dirs = list(
        Path(first_run[0].fleet.archive_root).parents[1].glob("models/density/*/fit.json")
    )
    fits = sorted(json.loads(p.read_text())["n_experiences"] for p in density_dirs)
    assert fits == [3, 3, 6, 6]
    # each level's model has only the parts its methods read: sub-clusters, no fine-tuned basis
    # or calibration
    from clusterte.priors import ClusterModel

    for path in density_dirs:
        model = ClusterModel.load(path.parent)
        assert model.subcluster_alpha is not None and model.finetuned is None
        assert model.calibration is None
    assert {r["robots_per_situation"] for r in s["dose_response"]["pooled"]} == {1, 2}
    assert (study.out_dir / "dose_response.png").stat().st_size > 1000
    assert "Dose-response within worlds" in results
    again = robustness(str(config))
    assert again.summary["pooled"] == s["pooled"] and again.out_dir == study.out_dir
    assert again.summary["dose_response"] == s["dose_response"]


def test_a_fraction_model_fits_only_the_parts_its_methods_read(first_run, smoke_config, tmp_path):
    """The collaborative curve's models (a fleet fraction between 0 and 1): the sub-clusters the
    headline reads, no fine-tuned basis or calibration; no part asked: the clusters only."""
    from clusterte.config import load_config
    from clusterte.priors import ClusterModel
    from tasks.evaluate import fraction_model

    results, cfg = first_run[0], load_config(smoke_config)
    args = (results.fleet, cfg.clustering, cfg.deployment_stage_seed, 0.5)
    model = ClusterModel.load(fraction_model.fn(*args, ("subclusters",), tmp_path / "sub"))
    assert model.subcluster_alpha is not None and model.subclusters
    assert model.finetuned is None and model.calibration is None
    bare = ClusterModel.load(fraction_model.fn(*args, (), tmp_path / "bare"))
    assert bare.subcluster_alpha is None and bare.finetuned is None
    assert bare.experience_ids == model.experience_ids and len(bare.experience_ids) > 0
