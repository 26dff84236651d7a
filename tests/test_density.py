"""The within-world dose-response (issue #30): nested subsets and closures per level."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from clusterte.density import (
    density_closures,
    density_rows,
    dose_response_table,
    half_closure_level,
    nested_subset,
)
from clusterte.robustness import closure_data, draw_gap_closure


def test_nested_subsets_take_the_first_robots_of_each_situation():
    robots = [f"robot-{k:05d}" for k in range(7)]
    situation = dict(zip(robots, ["a", "b", "a", "a", "b", "c", "a"], strict=True))
    pairs = [(f"{r}-ep{j}", r) for r in robots for j in range(2)]  # two experiences each
    one, two = nested_subset(pairs, situation, 1), nested_subset(pairs, situation, 2)
    assert {e.split("-ep")[0] for e in one} == {"robot-00000", "robot-00001", "robot-00005"}
    assert set(one) <= set(two) and len(two) == 2 * 5  # a: 0, 2; b: 1, 4; c: 5
    assert nested_subset(pairs, situation, 10) == [e for e, _ in pairs]
    with pytest.raises(ValueError, match=">= 1"):
        nested_subset(pairs, situation, 0)


def _cases(method, values, test_set="seen"):
    return pd.DataFrame(
        {
            "method": method,
            "case": [f"seen-{i:03d}" for i in range(len(values))],
            "test_set": test_set,
            "fleet_fraction": "1.00",
            "actions_per_target": values,
        }
    )


def test_each_levels_closure_is_against_the_draws_own_rte_and_oracle():
    rng = np.random.default_rng(0)
    rte = 6 + rng.normal(size=12)
    oracle = rte - 2 + 0.3 * rng.normal(size=12)
    main = pd.concat([_cases("rte", rte), _cases("oracle", oracle)], ignore_index=True)
    levels = {
        n: density_rows(
            _cases("proposed_sub", rte - 0.4 * n + 0.1 * rng.normal(size=12), f"density-{n}"), n
        )  # fmt: skip
        for n in (1, 2, 4)
    }
    table, data = density_closures(main, levels, ["proposed_sub"])
    assert list(table["robots_per_situation"]) == [1, 2, 4] and (table["n_cases"] == 12).all()
    for n, row in zip((1, 2, 4), table.itertuples(), strict=True):
        frame = pd.concat([main, levels[n].assign(method="proposed_sub")], ignore_index=True)
        direct = draw_gap_closure(closure_data(frame, "proposed_sub"))
        assert row.gap_closure == pytest.approx(direct.estimate)
        assert row.gap_closure == pytest.approx(0.2 * n, abs=0.1)
    pooled = dose_response_table([data, data])
    assert list(pooled["draws"]) == [2, 2, 2]
    assert half_closure_level(pooled, "proposed_sub") == 4
    assert half_closure_level(pooled, "other") is None
