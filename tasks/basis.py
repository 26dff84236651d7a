"""Task of the basis stage: the SVD basis of outcome shifts, scored on held-out conditions."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from prefect import task

from clusterte.basis import DIMS, Basis, fit_basis, projection_error
from clusterte.condition_outcomes import outcome_tensor
from clusterte.plotting import plt
from tasks.artifacts import BASIS_ARRAYS, STAGE_SUMMARY, BasisArtifact, ConditionOutcomes
from tasks.caching import STAGE_CACHE
from tasks.common import save_figure, write_json, write_npz, write_parquet

if TYPE_CHECKING:
    from clusterte.config import BasisConfig


@task(name="fit-basis", cache_policy=STAGE_CACHE, persist_result=True)
def fit_basis_task(
    conditions: ConditionOutcomes, settings: BasisConfig, out_dir: Path
) -> BasisArtifact:
    """The SVD basis of the train conditions' shifts, scored on the held-out conditions."""
    out = Path(out_dir)
    table = pd.read_parquet(conditions.outcomes)
    conds = pd.read_parquet(conditions.conditions)
    rep = conditions.repertoire.load()
    intact = rep[list(DIMS)].to_numpy()
    train = conds.loc[conds["split"] == "train", "condition_id"].tolist()
    held = conds.loc[conds["split"] == "heldout", "condition_id"].tolist()
    # Flips are data (a flipped rollout's measured displacement is an entry of A like any other);
    # only non-finite rollouts are missing entries, imputed by the basis fit.
    A, _ = outcome_tensor(table, train, len(rep))
    valid = np.isfinite(A).all(axis=2)
    basis = fit_basis(A, valid, intact, settings.rank, settings.explained_variance)
    write_npz(out / BASIS_ARRAYS, **basis.save_arrays())
    full = fit_basis(A, valid, intact, rank=min(len(train), len(rep)))
    summary = {
        "basis": str(out / BASIS_ARRAYS),
        "rank": basis.rank,
        "n_train": len(train),
        "n_heldout": len(held),
        "explained_variance": {
            d: float(basis.explained_variance[i, max(basis.rank - 1, 0)]) if basis.rank else 0.0
            for i, d in enumerate(DIMS)
        },
        "missing_fraction": float(1 - valid.mean()),
    }
    if held:
        H, _ = outcome_tensor(table, held, len(rep))
        hvalid = np.isfinite(H).all(axis=2)
        curve = projection_error(full, H, hvalid)
        write_parquet(
            pd.DataFrame(curve, columns=list(DIMS)).rename_axis("rank").reset_index(),
            out / "heldout_error.parquet",
        )
        # The curve uses the full-rank basis; the error at the chosen rank is the saved basis's own
        # (its vectors differ where missing rollouts were imputed at rank r).
        at_rank = projection_error(basis, H, hvalid)[basis.rank]
        summary["heldout_error_at_rank"] = {d: float(at_rank[i]) for i, d in enumerate(DIMS)}
        summary["heldout_error_curve"] = curve.tolist()
        summary["heldout_rmse_intact"] = {
            d: float(np.sqrt(np.nanmean(((H - intact[None])[..., i])[hvalid] ** 2)))
            for i, d in enumerate(DIMS)
        }
    save_figure(_scree(full, basis.rank, summary.get("heldout_error_curve")), out / "scree.png")
    write_json(summary, out / STAGE_SUMMARY)
    return BasisArtifact(out, out.name, basis.rank, summary)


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
