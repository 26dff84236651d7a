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
from clusterte.seeding import TEST_SITUATIONS, test_case_seed
from clusterte.sim.conditions import ConditionDistribution, ConditionSpec
from clusterte.sim.world import SimSettings


def sample_test_cases(
    world: ConditionDistribution,
    novel: Sequence[ConditionSpec],
    n_seen: int,
    novel_seeds: int,
    seed: int,
) -> pd.DataFrame:
    """The test cases: ``n_seen`` draws of ``world``, ``novel_seeds`` cases per novel condition.

    Returns
    -------
    One row per case: case (``seen-000``, ``novel-00-0``), test_set (seen / novel), condition
    (its name), spec (JSON), seed (shared by every method of the case).
    """
    rows = []
    for k in range(n_seen):
        src, spec = world.draw(seed, TEST_SITUATIONS, k)
        rows.append(
            {
                "case": f"seen-{k:03d}",
                "test_set": "seen",
                "condition": world.names[src],
                "spec": spec.model_dump_json(),
            }
        )
    for i, spec in enumerate(novel):
        for s in range(novel_seeds):
            rows.append(
                {
                    "case": f"novel-{i:02d}-{s}",
                    "test_set": "novel",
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
    oracle_path: str | None,
    collab_fractions: Sequence[float] = (),
) -> list[RobotJob]:
    """Every job of one test case (a row of :func:`sample_test_cases`).

    Parameters
    ----------
    case : the case (an ``itertuples`` row: case, test_set, condition, spec, seed).
    methods : the methods to run, in order.
    models : cluster model directory per fleet fraction (1.0 = the whole archive).
    oracle_path : ``.npy`` of the case's own outcomes (K, 3), for the ``oracle`` method.
    collab_fractions : fleet fractions < 1 to run ``proposed`` at too (seen cases only).

    Returns
    -------
    The jobs: each method, the intact reference, then ``proposed`` at each fraction < 1.
    """

    def job(method: str, test_set: str, spec_json: str, fraction: float = 1.0) -> RobotJob:
        tags = (
            ("test_set", test_set),
            ("condition", case.condition if test_set != "reference" else "intact"),
            ("case", case.case),
            ("fleet_fraction", f"{fraction:.2f}"),
        )
        return RobotJob(
            f"test-{case.case}",
            f"{case.case}-{method}-{fraction:.2f}",
            spec_json,
            int(case.seed),
            method,
            context_path,
            settings,
            task,
            mcts,
            models.get(fraction) if method == "proposed" else None,
            oracle_path if method == "oracle" else None,
            tags,
        )

    jobs = [job(m, case.test_set, case.spec) for m in methods]
    jobs.append(job("no_adapt", "reference", ConditionSpec().model_dump_json()))
    if case.test_set == "seen" and "proposed" in methods:
        jobs += [job("proposed", "seen", case.spec, f) for f in collab_fractions if f < 1.0]
    return jobs
