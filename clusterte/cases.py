"""Test cases of the evaluation and the robot jobs that run every method on them.

Test cases are (a) new draws of the fleet's hidden situations ("seen") and (b) novel conditions
no fleet robot met ("novel"). Every method of a case faces the same condition, targets and
seeds (common random numbers), and each case also runs the intact robot with the intact prior
("reference", the denominator of capability recovered).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import pandas as pd

from clusterte.fleet import RobotJob, TaskSettings
from clusterte.methods import FLEET_BASELINES, FLEET_METHODS, LEFT_OUT, ORACLES
from clusterte.seeding import TEST_SITUATIONS, test_case_seed
from clusterte.sim.conditions import ConditionDistribution, ConditionSpec
from clusterte.sim.reality import RealityModel
from clusterte.sim.world import SimSettings

#: Suffix of the test sets of heading-dependent cases (on a slope).
SLOPE_SUFFIX = "_slope"


def case_test_set(base: str, spec: ConditionSpec) -> str:
    """``base`` (``seen`` / ``novel``), or ``base + "_slope"`` for a condition on a slope."""
    return base + SLOPE_SUFFIX if spec.slope_deg != 0 else base


def sample_test_cases(
    world: ConditionDistribution,
    novel: Sequence[ConditionSpec],
    n_seen: int,
    novel_seeds: int,
    seed: int,
) -> pd.DataFrame:
    """The test cases: ``n_seen`` draws of ``world``, ``novel_seeds`` cases per novel condition.

    Cases on a slope form their own test sets (``seen_slope``, ``novel_slope``), reported
    beside the primary ones: there the outcome of a policy depends on the robot's heading
    relative to the fall line, which no per-policy outcome model can hold (README, "Slopes").

    Returns
    -------
    One row per case: case (``seen-000``, ``novel-00-0``), test_set (seen / novel, with suffix
    ``_slope`` on a slope), condition (its name), spec (JSON), seed (shared by every method of
    the case).
    """
    rows = []
    for k in range(n_seen):
        src, spec = world.draw(seed, TEST_SITUATIONS, k)
        rows.append(
            {
                "case": f"seen-{k:03d}",
                "test_set": case_test_set("seen", spec),
                "condition": world.names[src],
                "spec": spec.model_dump_json(),
            }
        )
    for i, spec in enumerate(novel):
        for s in range(novel_seeds):
            rows.append(
                {
                    "case": f"novel-{i:02d}-{s}",
                    "test_set": case_test_set("novel", spec),
                    "condition": spec.name,
                    "spec": spec.model_dump_json(),
                }
            )
    cases = pd.DataFrame(rows, columns=["case", "test_set", "condition", "spec"])
    cases["seed"] = [test_case_seed(seed, i) for i in range(len(cases))]
    return cases


def case_jobs(
    case,
    methods: Sequence[str],
    context_path: str,
    settings: SimSettings,
    task: TaskSettings,
    mcts: dict,
    models: Mapping[float, str | None],
    oracle_paths: Mapping[str, str],
    collab_fractions: Sequence[float] = (),
    planner_seeds: int = 1,
    reality: RealityModel | None = None,
    reality_seed: int = 0,
    baseline_paths: Mapping[str, str] | None = None,
    left_out_models: Mapping[str, str] | None = None,
    probe_path: str | None = None,
    probe_policies: int = 0,
) -> list[RobotJob]:
    """Every job of one test case (a row of :func:`sample_test_cases`).

    Parameters
    ----------
    case : the case (an ``itertuples`` row: case, test_set, condition, spec, seed).
    methods : the methods to run, in order.
    models : cluster model directory per fleet fraction (1.0 = the whole archive).
    oracle_paths : method (``oracle``, ``oracle_rf``) -> ``.npz`` of its
        :class:`~clusterte.adapt.context.OraclePrior` for this case's condition.
    collab_fractions : fleet fractions < 1 to run ``proposed`` at too (seen cases only).
    planner_seeds : replicates of every method with another planner draw (same condition and
        targets); the intact reference runs once.
    reality, reality_seed : the test robot's reality (None: the design simulator), drawn from
        the case's seed: every job of the case, the reference too, is the same robot.
    baseline_paths : attribution baseline (:data:`clusterte.methods.FLEET_BASELINES`) -> its
        fleet model directory or ``FleetKernels`` JSON.
    left_out_models : situation -> the cluster model fitted without that situation's fleet
        experiences: a seen case of that situation also runs every fleet method with it, as
        test set ``left_out`` (the other methods' left-out rows are their seen rows: they do
        not use the fleet, see :func:`left_out_rows`).
    probe_path, probe_policies : the test robot's oracle table and the size of the case's probe
        set (:func:`clusterte.fleet.robot_probe`): every job of the case but the intact
        reference is scored on the same policies.

    Returns
    -------
    The jobs: per replicate each method and ``proposed`` at each fraction < 1; then the intact
    reference.
    """
    missing = [m for m in methods if m in ORACLES and m not in oracle_paths]
    if missing:
        raise ValueError(f"no oracle prior given for {', '.join(missing)}")
    baseline_paths = dict(baseline_paths or {})
    missing = [m for m in methods if m in FLEET_BASELINES and m not in baseline_paths]
    if missing:
        raise ValueError(f"no fleet-learned prior given for {', '.join(missing)}")

    def model_of(method: str, fraction: float) -> str | None:
        if method in FLEET_METHODS:
            return models.get(fraction)
        return baseline_paths.get(method)

    def job(
        method: str,
        test_set: str,
        spec_json: str,
        fraction: float = 1.0,
        replicate: int = 0,
        model_dir: str | None = None,
    ) -> RobotJob:
        tags = (
            ("test_set", test_set),
            ("condition", case.condition if test_set != "reference" else "intact"),
            ("case", case.case),
            ("fleet_fraction", f"{fraction:.2f}"),
            ("replicate", str(replicate)),
        )
        suffix = (f"-r{replicate}" if replicate else "") + ("-lo" if test_set == LEFT_OUT else "")
        probe = test_set != "reference" and probe_path is not None
        return RobotJob(
            f"test-{case.case}",
            f"{case.case}-{method}-{fraction:.2f}{suffix}",
            spec_json,
            int(case.seed),
            method,
            context_path,
            settings,
            task,
            mcts,
            model_dir or model_of(method, fraction),
            oracle_paths.get(method) if method in ORACLES else None,
            tags,
            replicate,
            reality,
            reality_seed,
            probe_path if probe else None,
            probe_policies if probe else 0,
        )

    jobs = []
    for r in range(planner_seeds):
        jobs += [job(m, case.test_set, case.spec, replicate=r) for m in methods]
        if case.test_set.startswith("seen") and "proposed" in methods:
            jobs += [
                job("proposed", case.test_set, case.spec, f, replicate=r)
                for f in collab_fractions
                if f < 1.0
            ]
        left_out = (left_out_models or {}).get(case.condition)
        if case.test_set == "seen" and left_out:
            jobs += [
                job(m, LEFT_OUT, case.spec, replicate=r, model_dir=left_out)
                for m in methods
                if m in FLEET_METHODS
            ]
    jobs.append(job("no_adapt", "reference", ConditionSpec().model_dump_json()))
    return jobs


def left_out_rows(actions: pd.DataFrame) -> pd.DataFrame:
    """The ``left_out`` test set complete: its fleet methods' own rows, plus, for the same cases,
    the seen rows of every method that does not use the fleet, relabelled (their episode on a
    left-out case is their seen episode, bit for bit). The fleet baselines
    (:data:`clusterte.methods.FLEET_BASELINES`) are left out of it: their priors were learned on
    the whole archive, the left-out situation included.

    Parameters
    ----------
    actions : the evaluation's action table (test_set, case, method, ...).

    Returns
    -------
    ``actions`` with the relabelled rows appended (unchanged without left-out rows).
    """
    lo = actions["test_set"] == LEFT_OUT
    if not lo.any():
        return actions
    cases = set(actions.loc[lo, "case"])
    fleet = set(actions.loc[lo, "method"])
    seen = actions[
        (actions["test_set"] == "seen")
        & actions["case"].isin(cases)
        & ~actions["method"].isin(fleet)
        & ~actions["method"].isin(FLEET_BASELINES)
        & (actions["fleet_fraction"] == actions.loc[lo, "fleet_fraction"].iloc[0])
    ]
    return pd.concat([actions, seen.assign(test_set=LEFT_OUT)], ignore_index=True)
