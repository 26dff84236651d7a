"""Tasks of the condition-outcome and basis stages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import INPUTS, TASK_SOURCE

from clusterte.basis import DIMS, Basis, fit_basis, reconstruction_error
from clusterte.config import load_config
from clusterte.plotting import plt
from clusterte.sim.conditions import ConditionSpec
from clusterte.sim.evaluator import evaluate_batch
from tasks.common import save_figure, write_json, write_npz, write_parquet

CACHE = INPUTS - "dask_address" - "config_path" + TASK_SOURCE
PARAMS = [f"p{i:02d}" for i in range(36)]


def load_repertoire(path: str) -> pd.DataFrame:
    return pd.read_parquet(path)


@task(name="evaluate-condition", cache_policy=CACHE, persist_result=True, retries=1)
def evaluate_condition(
    config_path: str,
    sim_key: str,
    repertoire_path: str,
    repertoire_id: str,
    spec_json: str,
    out_path: str,
    dask_address: str | None = None,
) -> str:
    """The whole repertoire under one condition, from a reset: one Parquet file per condition."""
    cfg = load_config(config_path)
    spec = ConditionSpec.model_validate_json(spec_json)
    rep = load_repertoire(repertoire_path)
    get_run_logger().info("condition %s: %d policies", spec.name, len(rep))
    r = evaluate_batch(
        rep[PARAMS].to_numpy(),
        spec,
        cfg.sim.settings(),
        workers=cfg.workers,
        dask_address=dask_address,
    )
    df = pd.DataFrame({"policy_id": np.arange(len(rep), dtype=np.int64)})
    df["dx"], df["dy"], df["dyaw"] = r.outcomes[:, 0], r.outcomes[:, 1], r.outcomes[:, 2]
    df["flipped"], df["body_contact"], df["nonfinite"] = r.flipped, r.body_contact, r.nonfinite
    write_parquet(df, out_path)
    return out_path


def outcome_tensor(
    table: pd.DataFrame, condition_ids: list[str], K: int
) -> tuple[np.ndarray, np.ndarray]:
    """Long table -> outcomes (M, K, 3) and valid (M, K) in ``condition_ids`` order."""
    out = np.full((len(condition_ids), K, 3), np.nan)
    valid = np.zeros((len(condition_ids), K), bool)
    for m, cid in enumerate(condition_ids):
        part = table[table["condition_id"] == cid].sort_values("policy_id")
        out[m, part["policy_id"]] = part[list(DIMS)].to_numpy()
        valid[m, part["policy_id"]] = ~(part["flipped"] | part["nonfinite"]).to_numpy()
    return out, valid


@task(name="fit-basis", cache_policy=INPUTS + TASK_SOURCE, persist_result=True)
def fit_basis_task(
    outcomes_path: str,
    conditions_path: str,
    repertoire_path: str,
    rank: int | None,
    explained_variance: float,
    out_dir: str,
) -> dict:
    out = Path(out_dir)
    table = pd.read_parquet(outcomes_path)
    conds = pd.read_parquet(conditions_path)
    rep = load_repertoire(repertoire_path)
    intact = rep[list(DIMS)].to_numpy()
    train = conds.loc[conds["split"] == "train", "condition_id"].tolist()
    held = conds.loc[conds["split"] == "heldout", "condition_id"].tolist()
    A, valid = outcome_tensor(table, train, len(rep))
    basis = fit_basis(A, valid, intact, rank, explained_variance)
    write_npz(out / "basis.npz", **basis.save_arrays())
    full = fit_basis(A, valid, intact, rank=min(len(train), len(rep)))
    summary = {
        "basis": str(out / "basis.npz"),
        "rank": basis.rank,
        "n_train": len(train),
        "n_heldout": len(held),
        "explained_variance": {
            d: float(basis.explained_variance[i, max(basis.rank - 1, 0)]) if basis.rank else 0.0
            for i, d in enumerate(DIMS)
        },
        "invalid_fraction": float(1 - valid.mean()),
    }
    if held:
        H, hvalid = outcome_tensor(table, held, len(rep))
        curve = reconstruction_error(full, H, hvalid)
        write_parquet(
            pd.DataFrame(curve, columns=list(DIMS)).rename_axis("rank").reset_index(),
            out / "heldout_error.parquet",
        )
        # The curve uses the full-rank basis; the error at the chosen rank is the saved basis's own
        # (its vectors differ where invalid rollouts were imputed at rank r).
        at_rank = reconstruction_error(basis, H, hvalid)[basis.rank]
        summary["heldout_error_at_rank"] = {d: float(at_rank[i]) for i, d in enumerate(DIMS)}
        summary["heldout_error_curve"] = curve.tolist()
        summary["heldout_rmse_intact"] = {
            d: float(np.sqrt(np.nanmean(((H - intact[None])[..., i])[hvalid] ** 2)))
            for i, d in enumerate(DIMS)
        }
    save_figure(_scree(full, basis.rank, summary.get("heldout_error_curve")), out / "scree.png")
    write_json(summary, out / "summary.json")
    return summary


def _scree(full: Basis, rank: int, heldout_curve):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for i, d in enumerate(DIMS):
        axes[0].plot(
            np.arange(1, full.singular_values.shape[1] + 1),
            full.explained_variance[i],
            marker="o",
            ms=3,
            label=d,
        )
        if heldout_curve is not None:
            axes[1].plot(
                np.arange(len(heldout_curve)),
                np.asarray(heldout_curve)[:, i],
                marker="o",
                ms=3,
                label=d,
            )
    for ax in axes:
        ax.axvline(rank, color="k", ls=":", label=f"chosen r = {rank}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set(xlabel="number of basis vectors r", ylabel="explained variance (train conditions)")
    axes[1].set(
        xlabel="r", ylabel="held-out relative squared error", title="r = 0: intact outcome only"
    )
    fig.tight_layout()
    return fig
