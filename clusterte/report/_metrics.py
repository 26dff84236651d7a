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

from clusterte.methods import METHODS

__all__ = [
    "EPISODE_COLUMNS",
    "EPISODE_KEYS",
    "METHOD_ORDER",
    "capability_recovered",
    "episode_metrics",
    "main_fraction",
    "prediction_error_by_index",
]

EPISODE_KEYS = ("test_set", "method", "case", "fleet_fraction")
REFERENCE = "reference"
#: Display order of the methods: the library's one list, :data:`clusterte.methods.METHODS`.
METHOD_ORDER = METHODS
EPISODE_COLUMNS = (
    "method",
    "case",
    "condition",
    "test_set",
    "fleet_fraction",
    "actions_per_target",
    "success_rate",
    "targets_reached",
    "targets_started",
    "collisions",
    "flips",
    "n_actions",
    "progress_per_action",
    "prediction_error",
)


def _order_methods(methods: Iterable[str]) -> list[str]:
    methods = list(dict.fromkeys(methods))
    known = [m for m in METHOD_ORDER if m in methods]
    return known + sorted(m for m in methods if m not in METHOD_ORDER)


def _order_test_sets(test_sets: Iterable[str]) -> list[str]:
    preferred = ("seen", "novel", REFERENCE)
    test_sets = list(dict.fromkeys(test_sets))
    return [t for t in preferred if t in test_sets] + sorted(
        t for t in test_sets if t not in preferred
    )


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


def _action_errors(actions: pd.DataFrame) -> pd.Series:
    """Euclidean (dx, dy) prediction error per action; NaN for invalid or non-finite rows."""
    err = np.hypot(
        actions["pred_dx"].astype(float) - actions["dx"].astype(float),
        actions["pred_dy"].astype(float) - actions["dy"].astype(float),
    )
    err = err.where(_to_bool(actions["valid"]) & np.isfinite(err))
    return err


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
    return {
        "condition": str(ep["condition"].iloc[0]) if "condition" in ep and len(ep) else "",
        "actions_per_target": float(cost.mean()),
        "success_rate": float(hit.mean()),
        "targets_reached": int(hit.sum()),
        "targets_started": int((n_per > 0).sum()),
        "collisions": int(_to_bool(ep["collision"]).sum()),
        "flips": int(_to_bool(ep["flipped"]).sum()) if "flipped" in ep else 0,
        "n_actions": len(ep),
        "progress_per_action": _mean(progress),
        "prediction_error": _mean(_action_errors(ep)),
    }


def episode_metrics(actions: pd.DataFrame, n_targets: int, max_actions: int) -> pd.DataFrame:
    """One row per episode ``(test_set, method, case, fleet_fraction)``.

    Columns: the keys, ``condition``, ``actions_per_target`` (missed or never-started targets
    cost ``max_actions``), ``success_rate``, ``targets_reached``, ``targets_started``,
    ``collisions``, ``flips``, ``n_actions``, ``progress_per_action`` (mean of
    ``distance_before - distance_after``) and ``prediction_error`` (mean over valid actions).

    Parameters
    ----------
    actions : DataFrame
        The actions frame: one row per executed action with ``step``, ``target_index``,
        ``reached``, ``collision``, ``distance_before``, ``distance_after``, ``pred_dx``,
        ``pred_dy``, ``dx``, ``dy``, ``valid`` (and optionally ``flipped``, ``condition``)
        plus the episode keys :data:`EPISODE_KEYS`.
    n_targets : int
        Targets per episode (``target_index`` in ``[0, n_targets)``).
    max_actions : int
        Action budget per target.

    Returns
    -------
    DataFrame
        One row per episode, columns :data:`EPISODE_COLUMNS`.

    Raises
    ------
    ValueError
        If ``n_targets`` or ``max_actions`` is < 1 or a ``target_index`` is out of range.
    """
    if n_targets < 1 or max_actions < 1:
        raise ValueError("n_targets and max_actions must be >= 1")
    rows = []
    if not actions.empty:
        for key, ep in actions.groupby(list(EPISODE_KEYS), sort=True, dropna=False):
            metrics = _one_episode(ep.sort_values("step"), n_targets, max_actions, key)
            rows.append(dict(zip(EPISODE_KEYS, key, strict=True)) | metrics)
    out = pd.DataFrame(rows, columns=list(EPISODE_COLUMNS))
    return out.reset_index(drop=True)


def capability_recovered(episodes: pd.DataFrame) -> pd.DataFrame:
    """``episodes`` plus ``reference_progress`` and ``capability_recovered``.

    ``capability_recovered`` = progress per action / the reference episode's progress per action
    on the same case (mean over reference episodes of the case if there are several).  NaN for
    reference rows, for cases without a reference, and where the reference progress is <= 0.

    Parameters
    ----------
    episodes : DataFrame
        Output of :func:`episode_metrics`.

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


def prediction_error_by_index(actions: pd.DataFrame) -> pd.DataFrame:
    """Mean prediction error of the executed action by action index (``step``).

    Columns ``method, test_set, action_index, error, n`` (``n`` = valid actions averaged); only
    the largest fleet fraction's episodes.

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
