"""Test cases of the evaluation and the robot jobs that run every method on them.

Test cases are (a) new draws of the fleet's hidden situations ("seen") and (b) novel conditions
no fleet robot met ("novel"). Every method of a case faces the same condition, targets and
seeds (common random numbers), and each case also runs the intact robot with the intact prior
("reference", the denominator of capability recovered).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import pandas as pd

from clusterte.fleet import RobotJob, TaskSettings
from clusterte.methods import INTACT_REFERENCE, method_spec
from clusterte.seeding import TEST_SITUATIONS, test_case_seed
from clusterte.sim.conditions import ConditionDistribution, ConditionSpec
from clusterte.sim.reality import RealityModel
from clusterte.sim.world import SimSettings
from clusterte.test_sets import LEFT_OUT, NOVEL, REFERENCE, SEEN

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
                "test_set": case_test_set(SEEN, spec),
                "condition": world.names[src],
                "spec": spec.model_dump_json(),
            }
        )
    for i, spec in enumerate(novel):
        for s in range(novel_seeds):
            rows.append(
                {
                    "case": f"novel-{i:02d}-{s}",
                    "test_set": case_test_set(NOVEL, spec),
                    "condition": spec.name,
                    "spec": spec.model_dump_json(),
                }
            )
    cases = pd.DataFrame(rows, columns=["case", "test_set", "condition", "spec"])
    cases["seed"] = [test_case_seed(seed, i) for i in range(len(cases))]
    return cases


@dataclass(frozen=True)
class CaseSetup:
    """What every test case of one evaluation shares: the methods and where their priors are.

    Parameters
    ----------
    methods : the methods to run, in order.
    context_path, settings, task, mcts : the adaptation context file, the design physics, the
        arena task and the planner settings (a dict of :class:`~clusterte.adapt.MCTSConfig`).
    models : cluster model directory per fleet fraction (1.0 = the whole archive).
    collab_fractions : fleet fractions < 1 to run the ``fleet_fractions`` methods at too (seen
        cases only).
    planner_seeds : replicates of every method with another planner draw (same condition and
        targets); the intact reference runs once.
    reality, reality_seed : the test robots' reality (None: the design simulator), drawn from
        each case's seed: every job of a case, the reference too, is the same robot.
    baseline_paths : a method with a fleet-fitted prior (its spec's ``fleet_prior``) -> its
        fleet model directory or ``FleetKernels`` JSON.
    left_out_models : situation -> the cluster model fitted without that situation's fleet
        experiences: a seen case of that situation also runs every fleet method with it, as
        test set ``left_out`` (the other methods' left-out rows are their seen rows: they do
        not use the fleet, see :func:`left_out_rows`).
    probe_policies : the size of each case's probe set (:func:`clusterte.fleet.robot_probe`).
    """

    methods: Sequence[str]
    context_path: str
    settings: SimSettings
    task: TaskSettings
    mcts: dict
    models: Mapping[float, str | None] = field(default_factory=dict)
    collab_fractions: Sequence[float] = ()
    planner_seeds: int = 1
    reality: RealityModel | None = None
    reality_seed: int = 0
    baseline_paths: Mapping[str, str] = field(default_factory=dict)
    left_out_models: Mapping[str, str] = field(default_factory=dict)
    probe_policies: int = 0

    def __post_init__(self):
        missing = [
            m
            for m in self.methods
            if method_spec(m).fleet_prior is not None and m not in self.baseline_paths
        ]
        if missing:
            raise ValueError(f"no fleet-learned prior given for {', '.join(missing)}")

    def model_of(self, method: str, fraction: float) -> str | None:
        """The model directory (or kernels file) ``method`` adapts with at ``fraction``."""
        if method_spec(method).fleet_model:
            return self.models.get(fraction)
        return self.baseline_paths.get(method)


def case_jobs(
    case, setup: CaseSetup, oracle_paths: Mapping[str, str], probe_path: str | None = None
) -> list[RobotJob]:
    """Every job of one test case (a row of :func:`sample_test_cases`: case, test_set,
    condition, spec, seed).

    ``oracle_paths``: method -> ``.npz`` of its :class:`~clusterte.adapt.context.OraclePrior`
    for this case's test robot (every method with an ``oracle`` table needs one);
    ``probe_path``: the test robot's oracle table, the reference of the case's probe set (every
    job of the case but the intact reference is scored on the same policies).

    Returns
    -------
    The jobs: per replicate each method and the ``fleet_fractions`` methods at each fraction
    < 1 (and the fleet methods on the left-out set); then the intact reference.
    """
    specs = {m: method_spec(m) for m in setup.methods}
    missing = [m for m, s in specs.items() if s.oracle is not None and m not in oracle_paths]
    if missing:
        raise ValueError(f"no oracle prior given for {', '.join(missing)}")

    def job(method, test_set, spec_json, fraction=1.0, replicate=0, model_dir=None) -> RobotJob:
        return _job(case, setup, oracle_paths, probe_path, method, test_set, spec_json,
                    fraction, replicate, model_dir)  # fmt: skip

    jobs = []
    for r in range(setup.planner_seeds):
        jobs += [job(m, case.test_set, case.spec, replicate=r) for m in setup.methods]
        if case.test_set.startswith(SEEN):
            jobs += [
                job(m, case.test_set, case.spec, f, replicate=r)
                for m in setup.methods
                if specs[m].fleet_fractions
                for f in setup.collab_fractions
                if f < 1.0
            ]
        left_out = setup.left_out_models.get(case.condition)
        if case.test_set == SEEN and left_out:
            jobs += [
                job(m, LEFT_OUT, case.spec, replicate=r, model_dir=left_out)
                for m in setup.methods
                if specs[m].fleet_model
            ]
    jobs.append(job(INTACT_REFERENCE, REFERENCE, ConditionSpec().model_dump_json()))
    return jobs


def _job(
    case,
    setup: CaseSetup,
    oracle_paths: Mapping[str, str],
    probe_path: str | None,
    method: str,
    test_set: str,
    spec_json: str,
    fraction: float,
    replicate: int,
    model_dir: str | None,
) -> RobotJob:
    """One robot job of ``case``: ``method`` on test set ``test_set`` at ``fraction``."""
    tags = (
        ("test_set", test_set),
        ("condition", case.condition if test_set != REFERENCE else "intact"),
        ("case", case.case),
        ("fleet_fraction", f"{fraction:.2f}"),
        ("replicate", str(replicate)),
    )
    suffix = (f"-r{replicate}" if replicate else "") + ("-lo" if test_set == LEFT_OUT else "")
    probe = test_set != REFERENCE and probe_path is not None
    return RobotJob(
        f"test-{case.case}",
        f"{case.case}-{method}-{fraction:.2f}{suffix}",
        spec_json,
        int(case.seed),
        method,
        setup.context_path,
        setup.settings,
        setup.task,
        setup.mcts,
        model_dir or setup.model_of(method, fraction),
        oracle_paths.get(method) if method_spec(method).oracle is not None else None,
        tags,
        replicate,
        setup.reality,
        setup.reality_seed,
        probe_path if probe else None,
        setup.probe_policies if probe else 0,
    )


def left_out_rows(actions: pd.DataFrame) -> pd.DataFrame:
    """The ``left_out`` test set complete: its fleet methods' own rows, plus, for the same cases,
    the seen rows of every method that does not use the fleet, relabelled (their episode on a
    left-out case is their seen episode, bit for bit). The fleet baselines
    (methods with a ``fleet_prior``) are left out of it: their priors were learned on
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
        (actions["test_set"] == SEEN)
        & actions["case"].isin(cases)
        & ~actions["method"].isin(fleet)
        & ~actions["method"].map(lambda m: method_spec(m).fleet_prior is not None)
        & (actions["fleet_fraction"] == actions.loc[lo, "fleet_fraction"].iloc[0])
    ]
    return pd.concat([actions, seen.assign(test_set=LEFT_OUT)], ignore_index=True)
