"""Plots of a MAP-Elites run: the archive as a heat map, and coverage / QD-score curves."""

from __future__ import annotations

import numpy as np
import pandas as pd

from clusterte.plotting import plt


def archive_heatmap(
    repertoire: pd.DataFrame, centroids: np.ndarray, bounds, title: str = "repertoire"
):
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.scatter(centroids[:, 0], centroids[:, 1], s=6, c="0.85", label="empty niche")
    sc = ax.scatter(
        repertoire["dx"],
        repertoire["dy"],
        c=repertoire["fitness"],
        s=10,
        cmap="viridis",
        vmin=-np.pi,
        vmax=0,
    )
    fig.colorbar(sc, ax=ax, label="arc-following fitness (rad)")
    ax.set(
        xlim=bounds[0],
        ylim=bounds[1],
        xlabel="dx after 3 s (m)",
        ylabel="dy after 3 s (m)",
        title=title,
        aspect="equal",
    )
    ax.legend(loc="lower right", fontsize=7)
    return fig


def qd_curves(history: pd.DataFrame, random: dict | None = None):
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for ax, key, label in ((axes[0], "coverage", "coverage"), (axes[1], "qd_score", "QD score")):
        ax.plot(history["evaluations"], history[key], label="MAP-Elites")
        if random is not None:
            ax.axhline(
                random[key],
                color="C3",
                ls="--",
                label=f"random search ({random['evaluations']} evals)",
            )
        ax.set(xlabel="evaluations", ylabel=label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig
