"""Per-episode metrics from the actions frame, and the frame's conventions.

The *actions* frame has one row per executed action (see
:func:`clusterte.adapt.episode.run_episode`) plus the tags ``method``, ``test_set``,
``condition``, ``case`` and ``fleet_fraction``; the rules are in :mod:`clusterte.report`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import pandas as pd

from clusterte._angles import wrap_angle
from clusterte.methods import method_names
from clusterte.test_sets import LEFT_OUT, NOVEL, SEEN

__all__ = [
    "CALIBRATION_COLUMNS",
    "CALIBRATION_DIMS",
    "CASE_KEYS",
    "CONDITION_METRICS",
    "EPISODE_COLUMNS",
    "EPISODE_KEYS",
    "METHOD_ORDER",
    "by_condition",
    "calibration",
    "calibration_summary",
    "capability_recovered",
    "case_metrics",
    "episode_metrics",
    "main_fraction",
    "prediction_error_by_index",
    "probe_columns",
    "robot_metrics",
]

#: One test case under one method and fleet fraction (replicates averaged).
CASE_KEYS = ("test_set", "method", "case", "fleet_fraction")
#: One episode: a case run once with one planner seed (``replicate``).
EPISODE_KEYS = (*CASE_KEYS, "replicate")
REFERENCE = "reference"
#: Display order of the methods: the registry's (:func:`clusterte.methods.method_names`).
METHOD_ORDER = method_names()
EPISODE_COLUMNS = (
    "method",
    "case",
    "condition",
    "test_set",
    "fleet_fraction",
    "replicate",
    "actions_per_target",
    "actions_per_reached_target",
    "success_rate",
    "miss_rate",
    "targets_reached",
    "targets_started",
    "collisions",
    "flips",
    "n_actions",
    "progress_per_action",
    "prediction_error",
    "prediction_error_first5",
)
#: Prefix of the probe-set columns: ``probe_error_<n>``, the prediction error on the case's
#: fixed probe policies after ``n`` actions (:class:`clusterte.adapt.episode.ProbeSet`).
PROBE_PREFIX = "probe_error_"


def probe_columns(columns: Iterable[str]) -> list[str]:
    """The ``probe_error_<n>`` columns among ``columns``, by ``n``."""
    cols = [c for c in columns if c.startswith(PROBE_PREFIX) and c[len(PROBE_PREFIX) :].isdigit()]
    return sorted(cols, key=lambda c: int(c[len(PROBE_PREFIX) :]))


def _order_methods(methods: Iterable[str]) -> list[str]:
    methods = list(dict.fromkeys(methods))
    known = [m for m in METHOD_ORDER if m in methods]
    return known + sorted(m for m in methods if m not in METHOD_ORDER)


def _order_test_sets(test_sets: Iterable[str]) -> list[str]:
    preferred = (SEEN, NOVEL, REFERENCE)
    test_sets = list(dict.fromkeys(test_sets))
    rest = sorted(t for t in test_sets if t not in preferred and t != LEFT_OUT)
    # left_out last: enabling it leaves every other test set's numbers as they were
    return [t for t in preferred if t in test_sets] + rest + [LEFT_OUT] * (LEFT_OUT in test_sets)


def _fractions(df: pd.DataFrame) -> pd.Series:
    return pd.to_numeric(df["fleet_fraction"], errors="coerce").astype(float)


def main_fraction(df: pd.DataFrame) -> pd.DataFrame:
    """Rows of ``df`` whose ``fleet_fraction`` equals the largest fraction present.

    Parameters
    ----------
    df : DataFrame of n rows
        Actions or episodes; ``fleet_fraction`` may be numbers or numeric strings.

    Returns
    -------
    DataFrame
        A row subset (``df`` itself if it has no usable ``fleet_fraction``).
    """
    if "fleet_fraction" not in df.columns or df.empty:
        return df
    frac = _fractions(df)
    if frac.isna().all():
        return df
    return df[np.isclose(frac, frac.max())]


def _to_bool(s: pd.Series) -> np.ndarray:
    if s.dtype == bool:
        return s.to_numpy()
    if pd.api.types.is_numeric_dtype(s):
        return s.fillna(0).astype(float).to_numpy() != 0
    return s.astype(str).str.lower().isin(["true", "1", "yes"]).to_numpy()


def _with_replicate(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with a string ``replicate`` column (``"0"`` where missing: older frames)."""
    if "replicate" not in df.columns:
        return df.assign(replicate="0")
    rep = df["replicate"]
    return df.assign(replicate=rep.where(rep.notna(), "0").astype(str))


def _observed(actions: pd.DataFrame) -> np.ndarray:
    """Rows whose outcome is data: ``valid`` or ``flipped`` (flips are measured displacements).

    Only a non-finite rollout (``valid`` and ``flipped`` both false) is left out; a frame without
    ``valid`` counts every row.
    """
    n = len(actions)
    valid = _to_bool(actions["valid"]) if "valid" in actions else np.ones(n, bool)
    flipped = _to_bool(actions["flipped"]) if "flipped" in actions else np.zeros(n, bool)
    return valid | flipped


def _action_errors(actions: pd.DataFrame) -> pd.Series:
    """Euclidean (dx, dy) prediction error per action; NaN for unobserved or non-finite rows."""
    err = np.hypot(
        actions["pred_dx"].astype(float) - actions["dx"].astype(float),
        actions["pred_dy"].astype(float) - actions["dy"].astype(float),
    )
    err = err.where(_observed(actions) & np.isfinite(err))
    return err


#: Actions the early prediction error (``prediction_error_first5``) averages over.
EARLY_ACTIONS = 5


def _mean(values) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def _one_episode(ep: pd.DataFrame, n_targets: int, max_actions: int, key) -> dict:
    idx = ep["target_index"].astype(int).to_numpy()
    if idx.size and (idx.min() < 0 or idx.max() >= n_targets):
        raise ValueError(f"target_index outside [0, {n_targets}) in episode {key!r}")
    reached = _to_bool(ep["reached"])
    n_per = np.bincount(idx, minlength=n_targets)
    hit = np.zeros(n_targets, bool)
    np.logical_or.at(hit, idx, reached)
    cost = np.where(hit, n_per, max_actions)
    progress = ep["distance_before"].astype(float) - ep["distance_after"].astype(float)
    success = float(hit.mean())
    probe = {}
    if "probe_error" in ep:
        scored = ep[np.isfinite(ep["probe_error"].astype(float))]
        probe = {
            f"{PROBE_PREFIX}{int(n)}": float(e)
            for n, e in zip(scored["step"], scored["probe_error"], strict=True)
        }
    return {
        "condition": str(ep["condition"].iloc[0]) if "condition" in ep and len(ep) else "",
        "actions_per_target": float(cost.mean()),
        "actions_per_reached_target": _mean(n_per[hit]),
        "success_rate": success,
        "miss_rate": 1.0 - success,
        "targets_reached": int(hit.sum()),
        "targets_started": int((n_per > 0).sum()),
        "collisions": int(_to_bool(ep["collision"]).sum()),
        "flips": int(_to_bool(ep["flipped"]).sum()) if "flipped" in ep else 0,
        "n_actions": len(ep),
        "progress_per_action": _mean(progress),
        "prediction_error": _mean(_action_errors(ep)),
        # episode_metrics hands over each episode in step order
        "prediction_error_first5": _mean(_action_errors(ep.head(EARLY_ACTIONS))),
        **probe,
    }


def episode_metrics(actions: pd.DataFrame, n_targets: int, max_actions: int) -> pd.DataFrame:
    """One row per episode ``(test_set, method, case, fleet_fraction, replicate)``.

    Columns: the keys, ``condition``, ``actions_per_target`` (missed or never-started targets
    cost ``max_actions``), ``actions_per_reached_target`` (mean actions over the reached targets;
    NaN if none), ``success_rate``, ``miss_rate`` (``1 - success_rate``), ``targets_reached``,
    ``targets_started``, ``collisions``, ``flips``, ``n_actions``, ``progress_per_action`` (mean
    of ``distance_before - distance_after``), ``prediction_error`` (mean over the observed
    actions: ``valid`` or ``flipped``, finite numbers) and ``prediction_error_first5`` (the same
    over the first :data:`EARLY_ACTIONS` actions: how good the prior was); both are on-policy
    (scored on the actions the method chose). With a ``probe_error`` column
    (:func:`~clusterte.adapt.episode.run_episode` with a probe set) also ``probe_error_<n>``
    per probed step ``n`` (NaN where an episode is shorter). A frame without ``replicate`` is
    one replicate, ``"0"``.

    Parameters
    ----------
    actions : DataFrame
        The actions frame: one row per executed action with ``step``, ``target_index``,
        ``reached``, ``collision``, ``distance_before``, ``distance_after``, ``pred_dx``,
        ``pred_dy``, ``dx``, ``dy``, ``valid`` (and optionally ``flipped``, ``condition``,
        ``replicate``) plus the case keys :data:`CASE_KEYS`.
    n_targets : int
        Targets per episode (``target_index`` in ``[0, n_targets)``).
    max_actions : int
        Action budget per target.

    Returns
    -------
    DataFrame
        One row per episode, columns :data:`EPISODE_COLUMNS`; average the replicates with
        :func:`case_metrics` before :func:`~clusterte.report.summarize`.

    Raises
    ------
    ValueError
        If ``n_targets`` or ``max_actions`` is < 1 or a ``target_index`` is out of range.
    """
    if n_targets < 1 or max_actions < 1:
        raise ValueError("n_targets and max_actions must be >= 1")
    rows = []
    if not actions.empty:
        actions = _with_replicate(actions)
        for key, ep in actions.groupby(list(EPISODE_KEYS), sort=True, dropna=False):
            metrics = _one_episode(ep.sort_values("step"), n_targets, max_actions, key)
            rows.append(dict(zip(EPISODE_KEYS, key, strict=True)) | metrics)
    probes = probe_columns({k for r in rows for k in r})
    out = pd.DataFrame(rows, columns=[*EPISODE_COLUMNS, *probes])
    return out.reset_index(drop=True)


#: The per-robot columns of a fleet's ``robots.parquet`` (:func:`robot_metrics`).
ROBOT_COLUMNS = ("actions_per_target", "success_rate", "collisions", "n_actions")


def robot_metrics(steps: pd.DataFrame, n_targets: int, max_actions: int) -> pd.DataFrame:
    """One row per fleet robot of a step log: ``robot_id``, :data:`ROBOT_COLUMNS` and
    ``progress_per_action``, the same definitions as :func:`episode_metrics` (a missed target
    costs ``max_actions``).

    Parameters
    ----------
    steps : DataFrame
        A fleet's step log (``robot_id`` plus the columns :func:`episode_metrics` reads).
    n_targets, max_actions : int
        As in :func:`episode_metrics`.

    Returns
    -------
    DataFrame
        Sorted by ``robot_id``.
    """
    rows = []
    for robot, g in steps.groupby("robot_id", sort=True):
        m = _one_episode(g.sort_values("step"), n_targets, max_actions, robot)
        rows.append(
            {"robot_id": robot, **{c: m[c] for c in ROBOT_COLUMNS}}
            | {"progress_per_action": m["progress_per_action"]}
        )
    return pd.DataFrame(rows, columns=["robot_id", *ROBOT_COLUMNS, "progress_per_action"])


def case_metrics(episodes: pd.DataFrame) -> pd.DataFrame:
    """Mean over replicates: one row per case ``(test_set, method, case, fleet_fraction)``.

    Every numeric column other than the keys (the metrics, and ``capability_recovered`` /
    ``reference_progress`` if present) is averaged over the case's replicates, skipping NaN (NaN
    only if every replicate is NaN); ``condition`` is kept; ``n_replicates`` counts the episodes
    averaged (summed if ``episodes`` already has ``n_replicates``, so case rows pass through).
    This is the level :func:`~clusterte.report.summarize` and
    :func:`~clusterte.report.paired_test` work on: a replicate is not an independent case.

    Parameters
    ----------
    episodes : DataFrame of n rows
        Output of :func:`episode_metrics` (optionally through :func:`capability_recovered`).

    Returns
    -------
    DataFrame
        One row per case: ``method, case, condition, test_set, fleet_fraction, n_replicates``
        then the averaged numeric columns in ``episodes``' order; sorted by the keys.
    """
    keys = list(CASE_KEYS)
    skip = set(keys) | {"replicate", "n_replicates", "condition"}
    numeric = [
        c
        for c in episodes.columns
        if c not in skip
        and (pd.api.types.is_numeric_dtype(episodes[c]) or pd.api.types.is_bool_dtype(episodes[c]))
    ]
    lead = ["method", "case", "condition", "test_set", "fleet_fraction", "n_replicates"]
    if episodes.empty:
        return pd.DataFrame(columns=lead + numeric)
    df = episodes.copy()
    if "condition" not in df.columns:
        df["condition"] = ""
    df["n_replicates"] = (
        pd.to_numeric(df["n_replicates"], errors="coerce").fillna(1) if "n_replicates" in df else 1
    )
    df[numeric] = df[numeric].astype(float)
    grouped = df.groupby(keys, sort=True, dropna=False)
    out = grouped[numeric].mean()
    out["condition"] = grouped["condition"].first()
    out["n_replicates"] = grouped["n_replicates"].sum().astype(int)
    out = out.reset_index()
    return out[lead + numeric].reset_index(drop=True)


def _duplicated_cases(df: pd.DataFrame) -> bool:
    keys = [k for k in CASE_KEYS if k in df.columns]
    return bool(df.duplicated(keys).any())


def capability_recovered(episodes: pd.DataFrame) -> pd.DataFrame:
    """``episodes`` plus ``reference_progress`` and ``capability_recovered``.

    ``capability_recovered`` = progress per action / the reference progress per action on the
    same case, the reference being the mean over the case's reference rows (its replicates on
    the episode level, its one averaged row on the case level, so either level works).  NaN for
    reference rows, for cases without a reference, and where the reference progress is <= 0.

    Parameters
    ----------
    episodes : DataFrame
        Output of :func:`episode_metrics` or :func:`case_metrics`.

    Returns
    -------
    DataFrame
        A copy with the two extra columns.
    """
    out = episodes.copy()
    is_ref = (out["test_set"] == REFERENCE).to_numpy()
    ref = out.loc[is_ref].groupby("case")["progress_per_action"].mean()
    ref_progress = out["case"].map(ref).astype(float)
    ref_progress[is_ref] = np.nan
    out["reference_progress"] = ref_progress
    ok = np.isfinite(ref_progress) & (ref_progress > 0)
    cap = out["progress_per_action"].astype(float) / ref_progress.where(ok)
    out["capability_recovered"] = cap.where(ok)
    return out


#: The per-situation metrics of :func:`by_condition`.
CONDITION_METRICS = (
    "actions_per_target",
    "actions_per_reached_target",
    "miss_rate",
    "flips",
    "prediction_error",
    "prediction_error_first5",
)


def by_condition(cases: pd.DataFrame) -> dict:
    """Per test set, condition and method: the mean metrics over cases (largest fleet fraction).

    ``{test_set: {condition: {method: {"actions_per_target", "actions_per_reached_target",
    "miss_rate", "flips", "prediction_error", "n_cases"}}}}``; means skip NaN (NaN if no finite
    value; :func:`~clusterte.report.summarize` turns it into None).  A metric column missing
    from ``cases`` gives NaN.

    Parameters
    ----------
    cases : DataFrame
        Output of :func:`case_metrics` (episode rows would weight a case by its replicates).

    Returns
    -------
    dict
        Ordered by test set, condition (sorted) and method (:data:`METHOD_ORDER`).
    """
    out: dict = {}
    df = main_fraction(cases)
    if df.empty:
        return out
    if "condition" not in df.columns:
        df = df.assign(condition="")
    df = df.assign(condition=df["condition"].fillna("").astype(str))
    for ts in _order_test_sets(df["test_set"].unique()):
        sub = df[df["test_set"] == ts]
        per_cond: dict = {}
        for cond in sorted(sub["condition"].unique()):
            sc = sub[sub["condition"] == cond]
            per_method: dict = {}
            for m in _order_methods(sc["method"].unique()):
                ep = sc[sc["method"] == m]
                entry = {
                    k: _mean(ep[k]) if k in ep.columns else math.nan for k in CONDITION_METRICS
                }
                entry["n_cases"] = int(ep["case"].nunique())
                per_method[m] = entry
            per_cond[cond] = per_method
        out[ts] = per_cond
    return out


#: Outcome dimensions :func:`calibration` checks (``dyaw`` only where ``pred_sd_dyaw`` exists).
CALIBRATION_DIMS = ("dx", "dy", "dyaw")
CALIBRATION_COLUMNS = ("test_set", "method", "dim", "rms_z", "mean_z", "within_2sd", "n")


def calibration(actions: pd.DataFrame) -> pd.DataFrame:
    """Calibration of the predicted outcome sd per test set, method and outcome dimension.

    For each observed action (``valid`` or ``flipped``, as for the prediction error) and
    dimension ``dim`` in :data:`CALIBRATION_DIMS`: ``z = (dim - pred_dim) / pred_sd_dim`` (the
    ``dyaw`` difference wrapped to ``[-pi, pi)`` first), over rows where ``z`` is finite and the
    sd positive; largest fleet fraction only.  A calibrated model has ``rms_z`` near 1 (and
    ``within_2sd`` near 0.95 for Gaussian errors); ``rms_z`` of 2 means the predicted sd is half
    the actual error.  A dimension whose ``pred_sd_<dim>`` column is missing (older frames: no
    ``dyaw`` calibration) is left out; so are groups without a finite ``z``.

    Parameters
    ----------
    actions : DataFrame
        The actions frame.

    Returns
    -------
    DataFrame
        Columns :data:`CALIBRATION_COLUMNS`: ``rms_z`` = sqrt(mean z^2), ``mean_z``,
        ``within_2sd`` (fraction with ``|z| <= 2``) and ``n`` (actions); one row per (test set,
        method, dim), in report order.
    """
    cols = list(CALIBRATION_COLUMNS)
    df = main_fraction(actions)
    needed = {"test_set", "method"}
    if df.empty or not needed <= set(df.columns):
        return pd.DataFrame(columns=cols)
    observed = _observed(df)
    z_by_dim = {}
    for dim in CALIBRATION_DIMS:
        if not {dim, f"pred_{dim}", f"pred_sd_{dim}"} <= set(df.columns):
            continue
        resid = df[dim].astype(float).to_numpy() - df[f"pred_{dim}"].astype(float).to_numpy()
        if dim == "dyaw":
            resid = wrap_angle(resid)
        sd = df[f"pred_sd_{dim}"].astype(float).to_numpy()
        with np.errstate(divide="ignore", invalid="ignore"):
            z = resid / sd
        z_by_dim[dim] = np.where(observed & np.isfinite(z) & (sd > 0), z, np.nan)
    rows = []
    ts_col, m_col = df["test_set"].to_numpy(), df["method"].to_numpy()
    for ts in _order_test_sets(df["test_set"].unique()):
        for m in _order_methods(df.loc[df["test_set"] == ts, "method"].unique()):
            sel = (ts_col == ts) & (m_col == m)
            for dim, z_all in z_by_dim.items():
                z = z_all[sel]
                z = z[np.isfinite(z)]
                if z.size == 0:
                    continue
                rows.append(
                    {
                        "test_set": ts,
                        "method": m,
                        "dim": dim,
                        "rms_z": float(np.sqrt(np.mean(z**2))),
                        "mean_z": float(z.mean()),
                        "within_2sd": float(np.mean(np.abs(z) <= 2)),
                        "n": int(z.size),
                    }
                )
    return pd.DataFrame(rows, columns=cols)


def calibration_summary(cal: pd.DataFrame) -> dict:
    """``{test_set: {method: {dim: rms_z}}}`` from :func:`calibration`'s frame.

    Parameters
    ----------
    cal : DataFrame
        Output of :func:`calibration`.

    Returns
    -------
    dict
        In the frame's row order (NaN kept; :func:`~clusterte.report.summarize` makes it None).
    """
    out: dict = {}
    for row in cal.itertuples(index=False):
        out.setdefault(str(row.test_set), {}).setdefault(str(row.method), {})[str(row.dim)] = float(
            row.rms_z
        )
    return out


def prediction_error_by_index(actions: pd.DataFrame) -> pd.DataFrame:
    """Mean prediction error of the executed action by action index (``step``).

    Columns ``method, test_set, action_index, error, n`` (``n`` = observed actions averaged:
    ``valid`` or ``flipped``, finite numbers); only the largest fleet fraction's episodes, every
    replicate.

    Parameters
    ----------
    actions : DataFrame
        The actions frame.

    Returns
    -------
    DataFrame
        One row per (method, test set, action index).
    """
    cols = ["method", "test_set", "action_index", "error", "n"]
    df = main_fraction(actions)
    if df.empty:
        return pd.DataFrame(columns=cols)
    df = df.assign(error=_action_errors(df), action_index=df["step"].astype(int))
    df = df[np.isfinite(df["error"])]
    out = (
        df.groupby(["method", "test_set", "action_index"], sort=True)["error"]
        .agg(error="mean", n="size")
        .reset_index()
    )
    return out[cols]
