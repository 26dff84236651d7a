"""Why a fleet prior falls short of the oracle, per situation (issue #23).

For each seen situation: how much the fleet saw of it (robots, actions and distinct policies
per robot), how far each method got (actions per target and the share of the rte-to-oracle gap
it closed), how good its prior was on the test robot's own outcomes (the probe error before any
action and after 10) and how sure its mixture was (the top component's weight after a few
actions).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from clusterte.methods import CONTROL, REFERENCE, methods_where

__all__ = ["WEIGHT_STEPS", "situation_diagnostics"]

#: Steps at which the mixture's top weight is read (``top_weight`` after that many actions).
WEIGHT_STEPS = (0, 5, 15)


def situation_diagnostics(
    cases: pd.DataFrame,
    actions: pd.DataFrame,
    fleet_steps: pd.DataFrame,
    fleet_situations: pd.DataFrame,
    methods: tuple[str, ...] | None = None,
    reference: str = REFERENCE,
    oracle: str = CONTROL,
    test_set: str = "seen",
) -> pd.DataFrame:
    """One row per (situation, method) of ``test_set``.

    Parameters
    ----------
    cases : DataFrame
        Case rows (:func:`~clusterte.report.case_metrics`): ``method, case, condition,
        test_set, fleet_fraction, actions_per_target`` and, with a probe set,
        ``probe_error_0``, ``probe_error_10``.
    actions : DataFrame
        The evaluation's action rows with ``method, case, condition, test_set,
        fleet_fraction, step, top_weight``.
    fleet_steps : DataFrame
        The fleet's step log: ``robot_id, experience_id, policy_id``.
    fleet_situations : DataFrame
        ``robot_id, situation`` of every fleet robot (ground truth, scoring only).
    methods : tuple of str, optional
        The methods diagnosed (each needs ``reference`` and ``oracle`` on the same cases);
        default: the registry's ``diagnosed`` methods.

    Returns
    -------
    DataFrame
        ``situation, method, cases, fleet_robots, fleet_actions_per_robot,
        fleet_policies_per_robot, apt_reference, apt_method, apt_oracle, gap_closure`` (NaN when
        the oracle does not beat the reference there), ``prior_error``, ``prior_error_reference``,
        ``error_after_10`` and ``top_weight_<n>`` for ``n`` in :data:`WEIGHT_STEPS`. Situations
        the fleet never met have ``fleet_robots`` 0.
    """
    if methods is None:
        methods = methods_where(lambda s: s.diagnosed)
    c = cases[cases["test_set"] == test_set]
    if c.empty:
        return pd.DataFrame()
    c = c[c["fleet_fraction"] == c["fleet_fraction"].max()]
    a = actions[(actions["test_set"] == test_set)]
    a = a[a["fleet_fraction"].astype(float) == float(c["fleet_fraction"].max())]
    per_exp = fleet_steps.groupby(["robot_id", "experience_id"]).agg(
        n_actions=("policy_id", "size"), n_policies=("policy_id", "nunique")
    )
    per_exp = per_exp.reset_index().merge(
        fleet_situations[["robot_id", "situation"]], on="robot_id"
    )
    fleet = per_exp.groupby("situation").agg(
        fleet_robots=("robot_id", "nunique"),
        fleet_actions_per_robot=("n_actions", "mean"),
        fleet_policies_per_robot=("n_policies", "mean"),
    )
    apt = c.pivot_table(index="case", columns="method", values="actions_per_target")
    situation_of = c.drop_duplicates("case").set_index("case")["condition"]
    rows = []
    for method in methods:
        if method not in apt or reference not in apt or oracle not in apt:
            continue
        for situation, idx in situation_of.groupby(situation_of).groups.items():
            sub = apt.loc[list(idx)]
            ref, met, orc = (float(sub[m].mean()) for m in (reference, method, oracle))
            gap = ref - orc
            mc = c[(c["method"] == method) & (c["condition"] == situation)]
            rc = c[(c["method"] == reference) & (c["condition"] == situation)]
            ma = a[(a["method"] == method) & (a["condition"] == situation)]
            row = {
                "situation": situation,
                "method": method,
                "cases": len(idx),
                "fleet_robots": int(fleet["fleet_robots"].get(situation, 0)),
                "fleet_actions_per_robot": float(
                    fleet["fleet_actions_per_robot"].get(situation, np.nan)
                ),
                "fleet_policies_per_robot": float(
                    fleet["fleet_policies_per_robot"].get(situation, np.nan)
                ),
                "apt_reference": ref,
                "apt_method": met,
                "apt_oracle": orc,
                "gap_closure": (ref - met) / gap if gap > 0 else np.nan,
                "prior_error": _mean(mc, "probe_error_0"),
                "prior_error_reference": _mean(rc, "probe_error_0"),
                "error_after_10": _mean(mc, "probe_error_10"),
            }
            for n in WEIGHT_STEPS:
                row[f"top_weight_{n}"] = _mean(ma[ma["step"] == n], "top_weight")
            rows.append(row)
    return pd.DataFrame(rows)


def _mean(frame: pd.DataFrame, column: str) -> float:
    if column not in frame or frame.empty:
        return float("nan")
    values = frame[column].to_numpy(float)
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
